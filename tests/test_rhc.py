"""The classic and adaptive receding-horizon loops (thesis §2.3.1).

Small LTI setting: Δt = 1e-3, horizon 10 steps, 20 horizons, the Table 2.3 cost. References: the
optimised trajectory itself (with no model error the classic loop must reproduce it), the classic
loop (for the adaptive loop switched off), the documented result layout, and the compile time
of the first run (for the sharing of one executable).

Loop structures (each compiles once, 3–7 s): classic (controller None), controller-carrying
(classic/adaptive by data, several parameter values), and standard MPC (apply_steps = 1).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController
from banach.control.horizon import HorizonProblem
from banach.control.rhc import RecedingHorizon
from banach.control.solvers import (
    CONVERGED,
    DIVERGED,
    STALLED,
    ReferenceNLP,
    SolverReport,
    report_point,
)
from banach.costs import Power
from banach.fpt import RFPT
from banach.models import LTI_APPROX_UNDER, LTI_EXACT, FirstOrderLTI, Plant
from banach.tracking import TrackingLaw

DT, N, H = 1e-3, 10, 20
T = N * H
# max_iter=30 (not the default) keeps these loop structures apart from other test files' loops,
# so the first run in this module really is the one that compiles
SOLVER = ReferenceNLP(max_iter=30)
X0 = np.array([0.0])
Y_NOM = np.sin(np.pi * DT * np.arange(T + 40))  # the nominal output at t_i = i·Δt


def problem(model):
    return HorizonProblem(
        model=model,
        dt=DT,
        horizon=N,
        tracking=Power(1.1, 1.0),
        control=Power(5e-3, 2.0),
        terminal=Power(2.5e-2, 8.0),
    )


def controller(model, B_c=-1.0):
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)
    return AdaptiveController(
        model, TrackingLaw(12.0, order=1), RFPT(K_c=f64(1e4), B_c=f64(B_c), A_c=f64(1.3e-4))
    )


def loop(plant, model, ctrl=True, adaptive=True, apply_steps=None):
    return RecedingHorizon(
        plant,
        problem(model),
        SOLVER,
        controller(model) if ctrl else None,
        adaptive=adaptive,
        apply_steps=apply_steps,
    )


@pytest.fixture(scope="module")
def classic():
    """controller=None: exact model = approximate model, and the under-estimated model."""
    return {
        "perfect": loop(LTI_EXACT, LTI_EXACT, ctrl=False).run(X0, Y_NOM, H),
        "under": loop(LTI_EXACT, LTI_APPROX_UNDER, ctrl=False).run(X0, Y_NOM, H),
    }


@pytest.fixture(scope="module")
def carrying():
    """One structure (a controller carried along), many values; the first run compiles."""
    out = {}
    out["off"] = loop(LTI_EXACT, LTI_APPROX_UNDER, adaptive=False).run(X0, Y_NOM, H)
    out["adaptive"] = loop(LTI_EXACT, LTI_APPROX_UNDER, adaptive=True).run(X0, Y_NOM, H)
    out["over"] = loop(LTI_EXACT, FirstOrderLTI(c=3.0, d=6.0), adaptive=True).run(X0, Y_NOM, H)
    # huge positive feedback: the measured state explodes (×6 per step) until the solver fails
    out["blowup"] = loop(FirstOrderLTI(c=-5000.0, d=5.0), LTI_APPROX_UNDER, adaptive=False).run(
        X0, Y_NOM, H
    )
    # so huge that the plant's state overflows inside the first horizon (solver still fine)
    out["overflow"] = loop(FirstOrderLTI(c=-1e40, d=5.0), LTI_APPROX_UNDER, adaptive=False).run(
        X0, Y_NOM, H
    )
    return out


@pytest.fixture(scope="module")
def mpc():
    return {
        "perfect": loop(LTI_EXACT, LTI_EXACT, adaptive=False, apply_steps=1).run(X0, Y_NOM, H),
        "adaptive": loop(LTI_EXACT, LTI_APPROX_UNDER, adaptive=True, apply_steps=1).run(
            X0, Y_NOM, H
        ),
    }


# ------------------------------------------------------------------------------------------------
def test_classic_without_model_error_reproduces_x_opt(classic):
    res = classic["perfect"]
    assert res.diverged_at is None and res.valid.all()
    np.testing.assert_allclose(res.x, res.x_opt, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(res.u, res.u_opt)  # classic: u_opt is exerted
    # the realised derivative is the optimised one (r_des = r_def = f̌(x_opt, u_opt))
    np.testing.assert_array_equal(res.r_des, res.r_def)
    np.testing.assert_allclose(res.r_real, res.r_des, rtol=1e-12, atol=1e-12)
    assert np.isin(res.reports["status"], [CONVERGED, STALLED]).all()
    assert np.max(res.reports["constraint_residual"]) <= 1e-10


def test_classic_with_model_error_drifts_within_each_horizon(classic):
    res = classic["under"]
    err = np.abs(res.x - res.x_opt)[:, 0].reshape(H, N)
    # the error restarts at each horizon (the next one starts from the measured state) and grows
    assert np.all(err[:, -1] > err[:, 0])
    assert np.max(err) > 1e-4


def test_adaptive_off_equals_classic(classic, carrying):
    # two executables (with and without the controller) round differently; the Newton solver
    # stops at the objective's round-off floor (terminal term ~1e7), which turns 1e-16 differences
    # into up to ~1e-9 relative ones (measured 6.4e-10)
    off, ref = carrying["off"], classic["under"]
    for name in ("x", "x_opt", "u", "u_opt"):
        np.testing.assert_allclose(
            getattr(off, name), getattr(ref, name), rtol=1e-8, atol=1e-12, err_msg=name
        )
    np.testing.assert_allclose(off.reports["objective"], ref.reports["objective"], rtol=1e-8)


def test_adaptive_tracks_x_opt_better(carrying):
    """Thesis §2.3.1 (Fig 2.12): adaptive RHC follows x_opt much better than classic RHC."""
    rms = {
        k: np.sqrt(np.mean((carrying[k].x - carrying[k].x_opt)[N:] ** 2))
        for k in ("off", "adaptive")
    }
    assert rms["off"] / rms["adaptive"] >= 5, rms  # measured ≈ 19
    assert carrying["adaptive"].valid.all() and carrying["over"].valid.all()


def test_result_layout_and_time_convention(carrying):
    res = carrying["adaptive"]
    np.testing.assert_allclose(res.t, DT * np.arange(1, T + 1), rtol=1e-15)  # t starts at Δt
    for name in ("x", "x_opt", "u", "u_opt", "r_des", "r_def", "r_real", "y_ref"):
        assert getattr(res, name).shape == (T, 1), name
    for name in ("valid", "horizon_index", "step_in_horizon"):
        assert getattr(res, name).shape == (T,), name
    np.testing.assert_array_equal(res.horizon_index, np.repeat(np.arange(H), N))
    np.testing.assert_array_equal(res.step_in_horizon, np.tile(np.arange(1, N + 1), H))
    # y_ref is the nominal at t (after the step)
    np.testing.assert_allclose(res.y_ref[:, 0], Y_NOM[1 : T + 1], rtol=0, atol=0)
    # reports per horizon
    for k in (
        "iterations",
        "grad_norm_first",
        "grad_norm",
        "objective",
        "constraint_residual",
        "status",
    ):
        assert res.reports[k].shape == (H,), k
    assert res.reports["grad_norm_history"].shape == (H, SOLVER.max_iter + 1)
    assert res.compile_s >= 0 and res.run_s > 0


def test_standard_mpc(mpc):
    res = mpc["perfect"]
    assert res.x.shape == (H, 1) and res.u.shape == (H, 1)
    np.testing.assert_allclose(res.t, DT * np.arange(1, H + 1), rtol=1e-15)
    np.testing.assert_array_equal(res.horizon_index, np.arange(H))
    np.testing.assert_array_equal(res.step_in_horizon, np.ones(H, dtype=int))
    np.testing.assert_allclose(res.x, res.x_opt, rtol=0, atol=1e-10)  # no model error
    np.testing.assert_allclose(res.y_ref[:, 0], Y_NOM[1 : H + 1], rtol=0, atol=0)
    ad = mpc["adaptive"]
    assert ad.valid.all() and ad.x.shape == (H, 1) and np.all(np.isfinite(ad.x))


def test_bad_apply_steps():
    with pytest.raises(ValueError, match="apply_steps=11"):
        loop(LTI_EXACT, LTI_EXACT, apply_steps=11)
    with pytest.raises(ValueError, match="n_horizons=0"):
        loop(LTI_EXACT, LTI_EXACT, ctrl=False).run(X0, Y_NOM, 0)


@pytest.mark.parametrize("name,where", [("blowup", "solver"), ("overflow", "state")])
def test_divergence_is_reported(name, where, carrying):
    res = carrying[name]
    d = res.diverged_at
    assert d is not None and set(d) == {"horizon", "step", "iteration"}
    h = d["horizon"]
    assert 0 <= h < H and 0 <= d["step"] < N
    # valid until the diverged horizon, False from it on
    valid_h = res.valid.reshape(H, N)
    assert valid_h[:h].all() and not valid_h[h:].any()
    assert np.all(np.isfinite(res.x[res.valid])) and np.all(np.isfinite(res.u[res.valid]))
    assert not np.isnan(res.x[res.valid]).any()
    if (
        where == "solver"
    ):  # the measured state grew ×6 per step until the horizon problem overflowed
        assert h >= 1 and d["iteration"] is not None
        assert np.max(np.abs(res.x[res.valid])) > 1e10
    else:  # the plant overflowed inside horizon 0 at the reported step (0-based), solver fine
        assert h == 0 and d["iteration"] is None
        raw = res.x[:N, 0]  # the recorded (invalid) states of that horizon
        assert np.all(np.isfinite(raw[: d["step"]])) and not np.isfinite(raw[d["step"]])


def test_equal_structures_share_one_compilation(carrying):
    first, later = (
        carrying["off"],
        [carrying[k] for k in ("adaptive", "over", "blowup", "overflow")],
    )
    # the first run compiled, or loaded its executable from the persistent compilation cache that
    # the CLI tests switch on in this worker (≈ 0.4 s); either way a later run that recompiled
    # would cost about as much, so the bound is relative
    assert first.compile_s > 0.0
    for res in later:
        assert res.compile_s < 0.1 * first.compile_s, (res.compile_s, first.compile_s)


# ------------------------------------------------------------------------------------------------
# a run whose last chunk is only partly used
# ------------------------------------------------------------------------------------------------
class ShootOnly(eqx.Module):
    """A trivial horizon "solver" (the interface only): the feasible point of the start controls.
    Cheap to compile, so this structural test does not pay for another Newton solver."""

    def solve(self, problem, ctx, z0):
        _, v, _ = problem.split(z0)
        z = problem.feasible_point(v, ctx)
        gn, obj, res = report_point(problem, ctx, z)
        status = jnp.where(jnp.isfinite(obj) & jnp.isfinite(gn), CONVERGED, DIVERGED)
        return z, SolverReport(
            iterations=jnp.array(0),
            grad_norm_first=gn,
            grad_norm=gn,
            grad_norm_history=gn[None],
            objective=obj,
            constraint_residual=res,
            status=status,
        )


class FailsLater(Plant):
    """ẋ = −x + u until t_bad, NaN from then on (a plant that breaks at a chosen time)."""

    t_bad: float = 1.0

    def response(self, t, x, u):
        return -x + u + jnp.where(t >= self.t_bad, jnp.nan, 0.0)


def test_divergence_after_the_last_requested_horizon_is_not_reported():
    n_short = 2
    p = HorizonProblem(
        model=FirstOrderLTI(c=1.0, d=1.0),
        dt=DT,
        horizon=n_short,
        tracking=Power(1.0, 2.0),
        control=Power(1.0, 2.0),
    )
    # 4 horizons requested in chunks of 3: the 2nd chunk runs horizons 3, 4, 5; the plant breaks at
    # the start of horizon 4, which the run was not asked for
    plant = FailsLater(t_bad=4 * n_short * DT - DT / 2)
    res = RecedingHorizon(plant, p, ShootOnly()).run(X0, Y_NOM, 4, chunk=3)
    assert res.x.shape == (4 * n_short, 1) and res.valid.all()
    assert np.all(np.isfinite(res.x))
    assert res.diverged_at is None, res.diverged_at  # fails: {'horizon': 4, 'step': 0, ...}


def test_output_injection_observer():
    """With the model equal to the plant the observer's estimate is the true state (the loop
    gives the same run as full-state feedback); with a mismatched patient it does not."""
    from banach.estimation import OutputInjection
    from banach.models.t1dm import T1DM, Meals

    model = T1DM(meals=Meals.periodic(5.0, 5.0, 10.0, 240.0, 400.0))
    P = HorizonProblem(
        model=model,
        dt=1.0,
        horizon=10,
        tracking=Power(5.0, 4.0),
        control=Power(2.0, 4.0),
        terminal=Power(5.0, 4.0),
        control_bounds=(0.0, 20.0),
    )
    solver = ReferenceNLP(derivatives="shooting")
    x0, u_ss = model.steady_state(jnp.asarray(90.0))
    y = np.full((80, 1), 90.0)
    full = RecedingHorizon(model, P, solver).run(x0, y, 6, u_init=float(u_ss))
    obs = RecedingHorizon(model, P, solver, observer=OutputInjection((4,))).run(
        x0, y, 6, u_init=float(u_ss)
    )
    np.testing.assert_allclose(obs.x, full.x, rtol=1e-12)
    # a patient more sensitive to insulin: the observer's hidden states (X, I, ...) are the
    # model's, so its run differs from full-state feedback on the same patient (same executables)
    patient = eqx.tree_at(lambda m: m.p3, model, model.p3 * 1.3)
    full_p = RecedingHorizon(patient, P, solver).run(x0, y, 6, u_init=float(u_ss))
    obs_p = RecedingHorizon(patient, P, solver, observer=OutputInjection((4,))).run(
        x0, y, 6, u_init=float(u_ss)
    )
    np.testing.assert_allclose(obs_p.x[:10], full_p.x[:10], rtol=1e-12)  # the first horizon: x̂ = x
    assert np.max(np.abs(obs_p.u - full_p.u)) > 1e-3
    assert np.max(np.abs(obs_p.x[:, 4] - full_p.x[:, 4])) > 1e-4  # measured 5.3e-4 mg/dL in 60 min


@pytest.mark.parametrize("apply_steps", [None, 4])
def test_warm_roll_rotates_the_previous_controls(apply_steps):
    """warm_start shifts the previous controls by apply_steps; the vacated tail repeats the last
    one (default) or, with warm_roll, holds the previous horizon's first controls (a rotation).
    ShootOnly exerts its start, so the exerted inputs show the guesses."""
    p = HorizonProblem(
        model=FirstOrderLTI(c=1.0, d=1.0),
        dt=DT,
        horizon=8,
        tracking=Power(1.0, 2.0),
        control=Power(1.0, 2.0),
    )
    u0 = np.arange(1.0, 9.0)[:, None]
    M = 8 if apply_steps is None else apply_steps
    shift = RecedingHorizon(FirstOrderLTI(c=1.0, d=1.0), p, ShootOnly(), apply_steps=apply_steps)
    roll = RecedingHorizon(
        FirstOrderLTI(c=1.0, d=1.0), p, ShootOnly(), apply_steps=apply_steps, warm_roll=True
    )
    a, b = (loop.run(X0, Y_NOM, 3, u_init=u0).u[:, 0] for loop in (shift, roll))
    shifted, rolled = [u0[:, 0]], [u0[:, 0]]  # the guesses; the first horizon's is u_init's
    for _ in range(3):
        shifted.append(np.concatenate([shifted[-1][M:], np.repeat(shifted[-1][-1], M)]))
        rolled.append(np.roll(rolled[-1], -M))
    np.testing.assert_array_equal(a, np.concatenate([g[:M] for g in shifted[1:]]))
    np.testing.assert_array_equal(b, np.concatenate([g[:M] for g in rolled[1:]]))


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"dt": -1e-3}, "dt=-0.001"),
        ({"dt": float("nan")}, "dt=nan"),
        ({"horizon": 0}, "horizon=0"),
        ({"horizon": 2.0}, "horizon=2.0"),
        ({"control_weight": -1.0}, "control_weight=-1.0"),
        ({"running_cost_scale": 0.0}, "running_cost_scale=0.0"),
        ({"control_block": 2}, "HorizonProblem: control_block=2: must be >= 1 and divide"),
        ({"constraint_form": "x"}, "HorizonProblem: constraint_form='x'"),
        ({"tracking": 3.0}, r"HorizonProblem: tracking=3.0: must be a cost term"),
        ({"terminal": "quadratic"}, r"HorizonProblem: terminal='quadratic': must be a cost term"),
        ({"model": "lti"}, "HorizonProblem: model=str: must be a banach.models.Plant"),
    ],
)
def test_bad_horizon_problem(kwargs, words):
    args = (
        dict(
            model=LTI_APPROX_UNDER,
            dt=1e-3,
            horizon=5,
            tracking=Power(1.1, 1.0),
            control=Power(5e-3, 2.0),
        )
        | kwargs
    )
    with pytest.raises((ValueError, TypeError), match=words):
        HorizonProblem(**args)


def test_bad_run_arguments():
    P = HorizonProblem(
        model=LTI_APPROX_UNDER,
        dt=1e-3,
        horizon=5,
        tracking=Power(1.1, 1.0),
        control=Power(5e-3, 2.0),
    )
    loop = RecedingHorizon(LTI_EXACT, P, ShootOnly())
    y = np.zeros((40, 1))
    for x0, words in (([0.0, 0.0], r"x0 has shape \(2,\)"), ([np.nan], "x0=nan")):
        with pytest.raises(ValueError, match=words):
            loop.run(x0, y, 2)
    with pytest.raises(ValueError, match="n_horizons=0"):
        loop.run([0.0], y, 0)
    # a reference shorter than the run is an error, not the last value held for the rest
    with pytest.raises(ValueError, match=r"y_nom_full has shape \(40, 1\): must be \(T, n_y\) "):
        loop.run([0.0], y, 9)
    assert loop.run([0.0], y, 8).valid.all()  # 8 horizons of 5 steps: the look-ahead is padded


def test_adaptive_from_time_and_restart_adaptation():
    """The deformation stays off before ``adaptive_from_time`` (r_def = r_des, step by step, also
    inside a horizon), and with ``restart_adaptation`` each horizon's first step is non-adaptive
    (the deformation has no previous pair), while the carried state deforms it."""

    def run(**kw):
        lp = RecedingHorizon(
            LTI_EXACT,
            problem(LTI_APPROX_UNDER),
            SOLVER,
            controller(LTI_APPROX_UNDER),
            adaptive_from=0,
            **kw,
        )
        return lp.run(X0, Y_NOM, H)

    t_on = 1.5 * N * DT  # in the middle of the second horizon
    timed = run(adaptive_from_time=t_on)
    before = timed.t <= t_on
    np.testing.assert_array_equal(timed.r_def[before], timed.r_des[before])
    assert np.any(timed.r_def[~before] != timed.r_des[~before])
    carried, restarted = run(), run(restart_adaptation=True)
    first = restarted.step_in_horizon == 1
    np.testing.assert_array_equal(restarted.r_def[first], restarted.r_des[first])
    assert np.any(carried.r_def[first][1:] != carried.r_des[first][1:])
    assert np.any(restarted.r_def[~first] != restarted.r_des[~first])
    with pytest.raises(ValueError, match="adaptive_from_time=nan"):
        RecedingHorizon(
            LTI_EXACT, problem(LTI_APPROX_UNDER), SOLVER, adaptive_from_time=float("nan")
        )
    with pytest.raises(TypeError, match="restart_adaptation=1"):
        RecedingHorizon(LTI_EXACT, problem(LTI_APPROX_UNDER), SOLVER, restart_adaptation=1)


def test_plot_rhc_draws_a_library_run(carrying, tmp_path):
    """The plotting helper for results produced in Python: three panels, every curve as long as
    the valid part of the run; the layout is checked by conftest's wrapped save."""
    import banach.plotting as bp

    res = carrying["adaptive"]
    fig = bp.plot_rhc(res, title="LTI adaptive RHC")
    axes = fig.axes
    assert len(axes) == 3
    n = int(np.sum(res.valid))
    assert all(len(line.get_xdata()) == n for ax in axes for line in ax.get_lines())
    np.testing.assert_array_equal(axes[1].get_lines()[0].get_ydata(), (res.x_opt - res.x)[:, 0])
    bp.save(fig, tmp_path / "rhc.png")
    assert (tmp_path / "rhc.png").stat().st_size > 10_000
    blown = bp.plot_rhc(carrying["blowup"])
    assert len(blown.axes[0].get_lines()[0].get_xdata()) == int(np.sum(carrying["blowup"].valid))
    bp.plt.close(blown)
    with pytest.raises(ValueError, match=r"plot_rhc: coordinate=3: must be an int in \[0, 1\)"):
        bp.plot_rhc(res, coordinate=3)
    with pytest.raises(TypeError, match="plot_rhc: result=dict"):
        bp.plot_rhc({})


def test_plotting_leaves_the_backend_to_the_user():
    """Importing the plotting helpers keeps the user's matplotlib backend (a notebook's inline
    one); only the command line chooses the headless Agg."""
    import os
    import subprocess
    import sys

    code = "import banach.plotting, matplotlib; print(matplotlib.get_backend())"
    env = dict(os.environ, MPLBACKEND="svg")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "svg"
    code = "import banach.cli, matplotlib; print(matplotlib.get_backend())"
    env.pop("MPLBACKEND")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().lower() == "agg"
