"""Real-time iteration (banach.control.rti) in the stepping receding-horizon controller.

References: RiccatiNewton's exact reduced Newton direction (one RTI step is one full Newton
step), the step solved afresh at the measured state (the feedback phase agrees with it to
second order in the prediction error), the fully converged controller's closed loop (RTI stays
close to it: the measured bounds below), and :meth:`RecedingHorizon.run` for the split loop an
external simulator drives.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control import (
    HorizonContext,
    HorizonProblem,
    RealTimeIteration,
    RecedingHorizon,
    ReferenceNLP,
    RiccatiNewton,
    compiled_commit,
    compiled_prepare,
    compiled_step,
)
from banach.control.solvers import CONVERGED, DIVERGED, MAX_ITER, STALLED
from banach.costs import Power
from banach.integrate import euler_step
from banach.models import VDP_APPROX, VDP_EXACT

DT = 1e-3
AMPLITUDE = 0.3
INF = float("inf")


def problem(N, bounds=None):
    """The vdP horizon of benchmarks/rti.py: quartic tracking, quadratic control."""
    return HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N,
        tracking=Power(0.01, 4.0),
        control=Power(50.0, 2.0),
        control_bounds=bounds,
    )


def nominal(steps, N):
    t = DT * np.arange(steps + 3 * N)
    return (AMPLITUDE * np.sin(2 * np.pi * t))[:, None]


X0 = np.array([0.05, 2 * np.pi * AMPLITUDE])  # 0.05 m off the nominal, its velocity


def context(N, t0=0.2, x0=(0.55, 1.0)):
    t = t0 + DT * np.arange(N + 2)
    y = AMPLITUDE * np.sin(2 * np.pi * t)[:, None]
    return HorizonContext(jnp.asarray(t0), jnp.asarray(x0), jnp.asarray(y))


def start(p, v):
    v = jnp.broadcast_to(jnp.asarray(v, dtype=jnp.float64), (p.horizon, p.n_u))
    return p.join(jnp.zeros((p.horizon, p.n)), v, jnp.zeros((p.horizon, p.n)))


_rti = eqx.filter_jit(lambda s, p, ctx, z0: s.solve(p, ctx, z0))
_direction = eqx.filter_jit(lambda p, ctx, v: RiccatiNewton().direction(p, ctx, v))
_feedback = eqx.filter_jit(lambda s, p, ctx, z0, x: s.feedback(p, s.prepare(p, ctx, z0), x))


@pytest.mark.parametrize("bounds", [None, (-INF, 600.0)], ids=["free", "box"])
def test_one_step_is_the_full_newton_step(bounds):
    p, ctx = problem(10, bounds), context(10)
    hi = INF if bounds is None else bounds[1]
    v0 = jnp.linspace(400.0, 700.0, 10)[:, None]
    z, rep = _rti(RealTimeIteration(), p, ctx, start(p, v0))
    v = p.split(z)[1]
    v0 = jnp.clip(v0, -INF, hi)  # the start is projected onto the box first
    want = jnp.clip(v0 + _direction(p, ctx, v0), -INF, hi)
    np.testing.assert_allclose(v, want, rtol=1e-13, atol=1e-12)
    if bounds is not None:
        assert bool(jnp.any(v == 600.0))  # the box binds
    # the returned point: positions shot from v, objective and residual of that point
    q = p.shoot(v, ctx)
    np.testing.assert_allclose(p.split(z)[0], q, rtol=1e-13, atol=1e-13)
    assert abs(float(rep.objective - p.objective(z, ctx))) <= 1e-12 * abs(float(rep.objective))
    assert float(rep.constraint_residual) <= 1e-13
    assert int(rep.status) == MAX_ITER and int(rep.iterations) == 1
    # two iterations: two full Newton steps
    z2, rep2 = _rti(RealTimeIteration(iterations=2), p, ctx, start(p, v0))
    want2 = jnp.clip(want + _direction(p, ctx, want), -INF, hi)
    np.testing.assert_allclose(p.split(z2)[1], want2, rtol=1e-12, atol=1e-11)
    assert int(rep2.iterations) == 2 and np.isnan(float(rep2.grad_norm_history[-1]))
    assert float(rep2.grad_norm) < float(rep2.grad_norm_first)  # the 2nd started nearer


def test_converged_point_is_kept_and_reported_converged():
    p, ctx = problem(10), context(10)
    z_opt, r_opt = eqx.filter_jit(lambda p, c, z: RiccatiNewton().solve(p, c, z))(
        p, ctx, start(p, 500.0)
    )
    assert int(r_opt.status) == CONVERGED
    z, rep = _rti(RealTimeIteration(gtol=1e-8), p, ctx, z_opt)
    np.testing.assert_allclose(p.split(z)[1], p.split(z_opt)[1], rtol=1e-10)
    assert int(rep.status) == CONVERGED
    # the multipliers are the adjoint ones (RiccatiNewton's at the optimum)
    np.testing.assert_allclose(p.split(z)[2], p.split(z_opt)[2], rtol=1e-6, atol=1e-9)


def test_feedback_is_the_step_at_the_measured_state_to_second_order():
    """Prepared at the optimum for x_pred, fed back with the measured x_pred + δ: the step is
    the Newton step prepared at the measured state up to O(δ²) (the initial value embedding is
    its first-order model; away from an optimum the two also differ by O(δ·‖∇Ĵ‖), the change
    of the Hessian); with δ = 0 it is that step."""
    p, ctx = problem(10), context(10)
    z0 = eqx.filter_jit(lambda p, c, z: RiccatiNewton().solve(p, c, z))(p, ctx, start(p, 500.0))[0]
    s = RealTimeIteration()
    x_pred = ctx.x0
    exact = _rti(s, p, ctx, z0)[0]
    np.testing.assert_allclose(_feedback(s, p, ctx, z0, x_pred)[0], exact, rtol=0, atol=1e-13)
    errors = []
    for delta in (1e-3, 1e-4):
        x = x_pred + delta * jnp.array([1.0, -20.0])
        fed = p.split(_feedback(s, p, ctx, z0, x)[0])[1]
        fresh = p.split(_rti(s, p, ctx._replace(x0=x), z0)[0])[1]
        moved = float(jnp.max(jnp.abs(fresh - p.split(exact)[1])))
        errors.append(float(jnp.max(jnp.abs(fed - fresh))))
        assert errors[-1] < 1e-2 * moved  # far closer than the step moved
    assert errors[0] / errors[1] > 30  # O(δ²): ≈ 100 per decade


def _run(N, solver, steps=1000):
    loop = RecedingHorizon(VDP_EXACT, problem(N), solver, apply_steps=1)
    return loop.run(X0, nominal(steps, N), steps, chunk=steps)


def test_closed_loop_stays_close_to_the_converged_one():
    """vdP, N = 20, 1000 samples, exact plant against the approximate model. Measured
    (docs/performance-log.md): RTI's position within 1.5e-4 m of the converged loop's
    (1.4e-5 m after the first 0.1 s), its tracking RMS 0.09 % above; two Newton steps per
    sample within 1.5e-6 m. The bounds are about twice those."""
    conv = _run(20, RiccatiNewton(max_iter=50))
    first = RiccatiNewton(max_iter=50)
    rti = _run(20, RealTimeIteration(first=first))
    rti2 = _run(20, RealTimeIteration(iterations=2, first=first))
    assert conv.valid.all() and rti.valid.all() and rti2.valid.all()
    assert np.all(conv.reports["status"] != DIVERGED)
    assert np.all(np.isin(rti.reports["status"][1:], (CONVERGED, MAX_ITER)))
    assert conv.reports["iterations"].mean() > 1.5  # a converged solve is not one step here
    dq = np.abs(rti.x[:, 0] - conv.x[:, 0])
    assert dq.max() <= 3e-4 and dq[100:].max() <= 3e-5
    assert np.max(np.abs(rti2.x[:, 0] - conv.x[:, 0])) <= 3e-6
    rms = lambda r: float(np.sqrt(np.mean((r.x[:, 0] - r.y_ref[:, 0]) ** 2)))  # noqa: E731
    assert rms(rti) <= 1.005 * rms(conv)
    # the first horizon is first's solve to its tolerance (or round-off floor), the later ones
    # one step each
    assert int(rti.reports["status"][0]) in (CONVERGED, STALLED)
    assert rti.reports["iterations"][0] > 1
    assert np.all(rti.reports["iterations"][1:] == 1)


def test_external_loop_with_separate_preparation_is_the_simulated_loop(compilations):
    """feedback = step(commit=False), then commit the input, then prepare the next sample: the
    same inputs and states as run(), which prepares each horizon at the prediction too."""
    N, n = 10, 60
    loop = RecedingHorizon(
        VDP_EXACT, problem(N), RealTimeIteration(first=RiccatiNewton(max_iter=50)), apply_steps=1
    )
    y = nominal(n, N)
    res = loop.run(X0, y, n, chunk=n)
    ctrl = eqx.tree_at(lambda c: c.plant, loop, None, is_leaf=lambda a: a is None)
    feedback, commit, prepare = compiled_step(ctrl), compiled_commit(ctrl), compiled_prepare(ctrl)

    def drive(steps):
        state, x, us, xs = ctrl.init(X0), jnp.asarray(X0), [], []
        for k in range(steps):
            u, state, _ = feedback(state, k * DT, x, y[k : k + N + 2], commit=False)
            state = commit(state, k * DT, u)
            state = prepare(state, (k + 1) * DT, y[k + 1 : k + N + 3])
            x = euler_step(VDP_EXACT, k * DT, x, u, DT)
            us.append(np.asarray(u))
            xs.append(np.asarray(x))
        return np.array(us), np.array(xs)

    drive(2)
    before = compilations.count
    us, xs = drive(n)
    assert compilations.count == before, "the loop runs on the phases compiled once"
    np.testing.assert_allclose(us, res.u, rtol=0, atol=1e-9 * np.abs(res.u).max())
    np.testing.assert_allclose(xs, res.x, rtol=0, atol=1e-12)


def test_bad_input():
    with pytest.raises(ValueError, match="iterations=0"):
        RealTimeIteration(iterations=0)
    with pytest.raises(ValueError, match="gtol"):
        RealTimeIteration(gtol=-1.0)
    with pytest.raises(TypeError, match="first="):
        RealTimeIteration(first=object())
    with pytest.raises(TypeError, match="first="):
        RealTimeIteration(first=RealTimeIteration())
    p, ctx = problem(10, None), context(10)
    s = RealTimeIteration()
    prep = s.prepare(p, ctx, start(p, 0.0))
    with pytest.raises(ValueError, match=r"x0 has shape \(3,\)"):
        s.feedback(p, prep, jnp.zeros(3))
    blocked = HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=10,
        tracking=Power(0.01, 4.0),
        control=Power(50.0, 2.0),
        control_block=2,
    )
    with pytest.raises(ValueError, match="control_block=2"):
        s.solve(blocked, ctx, start(blocked, 0.0))
    plain = RecedingHorizon(None, p, ReferenceNLP(), apply_steps=1)
    with pytest.raises(TypeError, match="RealTimeIteration"):
        plain.prepare(plain.init(X0), 0.0, nominal(0, 10)[:12])
    with pytest.raises(TypeError, match="RealTimeIteration"):
        compiled_prepare(plain)
    rhc = RecedingHorizon(None, p, s, apply_steps=1)
    with pytest.raises(ValueError, match="reference has shape"):
        rhc.prepare(rhc.init(X0), 0.0, np.zeros((5, 1)))
    with pytest.raises(TypeError, match="controller="):
        compiled_prepare(object())


def test_vmap_over_contexts():
    p = problem(10)
    ctxs = [context(10, x0=(x, 1.0)) for x in (0.5, 0.55, 0.6)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ctxs)
    z0 = start(p, 500.0)
    zb, _ = eqx.filter_jit(jax.vmap(lambda c: RealTimeIteration().solve(p, c, z0)))(batch)
    for i, ctx in enumerate(ctxs):
        np.testing.assert_allclose(zb[i], _rti(RealTimeIteration(), p, ctx, z0)[0], rtol=1e-12)


def test_with_an_observer_the_preparation_uses_its_prediction():
    """Only q measured (output injection): RTI prepares at the observer's predicted estimate.
    Measured: within 3.7e-4 m of the converged loop over 300 samples (N = 10); bound 1e-3."""
    from banach.estimation import OutputInjection

    N, n = 10, 300
    runs = {}
    for name, s in (
        ("conv", RiccatiNewton(max_iter=50)),
        ("rti", RealTimeIteration(first=RiccatiNewton(max_iter=50))),
    ):
        loop = RecedingHorizon(
            VDP_EXACT, problem(N), s, apply_steps=1, observer=OutputInjection((0,))
        )
        runs[name] = loop.run(X0, nominal(n, N), n, chunk=n)
        assert runs[name].valid.all()
    assert np.max(np.abs(runs["rti"].x[:, 0] - runs["conv"].x[:, 0])) <= 1e-3
    # the controller state after a commit holds the observer's prediction as x_pred
    ctrl = RecedingHorizon(
        None, problem(N), RealTimeIteration(), apply_steps=1, observer=OutputInjection((0,))
    )
    state = ctrl.begin(ctrl.init(X0), 0.0, X0[:1])
    state = ctrl.commit(state, 0.0, jnp.array([2.0]))
    np.testing.assert_array_equal(state.x_pred, state.estimate.x)
    np.testing.assert_allclose(
        state.x_pred, euler_step(VDP_APPROX, 0.0, jnp.asarray(X0), jnp.array([2.0]), DT), rtol=1e-15
    )
