"""FPT-based adaptive tracking control (thesis §3.4, Figs 3.3–3.4).

References: a plain-Python-float loop written here (law, RFPT formula, approximate inverse, exact
response, Euler — the same arithmetic as the compiled scan); the non-adaptive loop; a hand-made
clip-only controller without back-calculation (for wind-up); per-element runs (for vmap).
Setting throughout: van der Pol, exact (Table 3.1) plant vs approximate model, Δt = 1e-3,
nominal x_N = 0.5 sin(2t).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController, nominal_derivatives, simulate_tracking
from banach.fpt import RFPT
from banach.models import VDP_APPROX, VDP_EXACT
from banach.tracking import TrackingLaw

DT = 1e-3
STEPS = 20_000
K_C, B_C, A_C = 1e5, -1.0, 5e-6
W = 2.0  # nominal 0.5 sin(W t)


def sin_nominal(T=STEPS):
    t = DT * np.arange(T)
    rows = [0.5 * np.sin(W * t), 0.5 * W * np.cos(W * t), -0.5 * W**2 * np.sin(W * t)]
    return jnp.asarray(np.stack(rows, axis=1)[:, :, None])  # (T, 3, 1)


@pytest.fixture(scope="module")
def run():
    """One jitted closed loop; recompiles only for a new controller structure."""
    return jax.jit(
        lambda controller, x0, nominal: simulate_tracking(controller, VDP_EXACT, x0, nominal, DT)
    )


@pytest.fixture(scope="module")
def nominal():
    return sin_nominal()


def rfpt(A_c=A_C):
    return RFPT(K_c=jnp.asarray(K_C), B_c=jnp.asarray(B_C), A_c=jnp.asarray(A_c))


# ------------------------------------------------------------------------------------------------
# the compiled loop against a plain-Python-float loop
# ------------------------------------------------------------------------------------------------
def python_reference(nominal, x0, lam, adaptive=True):
    """The adaptive loop (thesis §3.4) in Python floats: PID law (Λ³∫e + 3Λ²e + 3Λė),
    RFPT r_def = r_def' + (r_def' + K)·B·tanh(A(r_real' − r_des)) from the 2nd step on,
    u from the approximate inverse, r_real from the exact response, explicit Euler."""
    E = dict(m=1.0, k=100.0, b=1.2, d=1.0, c=0.5, e=2.0)  # Table 3.1, exact
    A = dict(m=2.0, k=130.0, b=1.5, d=1.3, c=0.8, e=1.5)  # Table 3.1, approximate
    q, qd = map(float, x0)
    integ = r_def_prev = r_real_prev = 0.0
    out = {k: [] for k in ("q", "qd", "u", "r_des", "r_def", "r_real")}
    for n, (xN, xdN, xddN) in enumerate(np.asarray(nominal)[:, :, 0].tolist()):
        e, ed = xN - q, xdN - qd
        r_des = xddN + (lam**3 * integ + 3 * lam**2 * e + 3 * lam * ed)
        integ = integ + DT * e
        if adaptive and n > 0:
            r_def = r_def_prev + (r_def_prev + K_C) * (B_C * math.tanh(A_C * (r_real_prev - r_des)))
        else:
            r_def = r_des
        u = (A["m"] * r_def + A["k"] * q + A["b"] * (q**2 - A["d"]) * qd + A["c"] * q**3) / A["e"]
        r_real = (-E["k"] * q - E["b"] * (q**2 - E["d"]) * qd - E["c"] * q**3 + E["e"] * u) / E["m"]
        q, qd = q + DT * qd, qd + DT * r_real
        r_def_prev, r_real_prev = r_def, r_real
        for k, v in zip(out, (q, qd, u, r_des, r_def, r_real)):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def thesis_run(run, nominal):
    law = TrackingLaw(3.0, order=2, integral=True)
    x0 = jnp.array([0.0, 0.0])
    xs, rec = run(AdaptiveController(VDP_APPROX, law, rfpt()), x0, nominal)
    return np.asarray(xs), jax.tree_util.tree_map(np.asarray, rec), x0


def test_matches_python_float_loop(thesis_run, nominal):
    xs, rec, x0 = thesis_run
    ref = python_reference(nominal, x0, lam=3.0)
    assert xs.shape == (STEPS + 1, 2) and rec.u.shape == (STEPS, 1)
    np.testing.assert_array_equal(xs[0], x0)
    tol = 1e-9
    for name, got, want in [
        ("q", xs[1:, 0], ref["q"]),
        ("qd", xs[1:, 1], ref["qd"]),
        ("u", rec.u[:, 0], ref["u"]),
        ("r_des", rec.r_des[:, 0], ref["r_des"]),
        ("r_def", rec.r_def[:, 0], ref["r_def"]),
        ("r_real", rec.r_real[:, 0], ref["r_real"]),
    ]:
        err = np.max(np.abs(got - want))
        assert err <= tol, f"{name}: max abs difference {err:.3e} > {tol}"
    # the reference is not trivial: the deformation really acts
    assert np.max(np.abs(ref["r_def"] - ref["r_des"])) > 1.0


def test_first_step_is_undeformed(thesis_run):
    _, rec, _ = thesis_run
    assert rec.r_def[0, 0] == rec.r_des[0, 0]  # r_def = r_des at the very first step
    assert rec.r_def[1, 0] != rec.r_des[1, 0]


def test_realised_response_approaches_desired_not_deformed(thesis_run):
    """Thesis Fig 3.3: after a transient r_real ≈ r_des, while r_def stays far from both."""
    _, rec, _ = thesis_run
    after = slice(1000, None)  # t ≥ 1 s
    gap_real = np.abs(rec.r_real - rec.r_des)[after]
    gap_def = np.abs(rec.r_def - rec.r_des)[after]
    scale = np.max(np.abs(rec.r_des[after]))  # ≈ 2–3 m/s²
    # measured: max |r_real − r_des| = 0.055, median |r_def − r_des| = 8.9 (scale ≈ 2.5)
    assert np.max(gap_real) < 0.1 * scale
    assert np.median(gap_real) < 0.02 * scale
    assert np.median(gap_def) > 1.0 * scale
    assert np.median(gap_def) > 100 * np.median(gap_real)


def test_adaptive_beats_non_adaptive(run, nominal, thesis_run):
    """Same PID law (Λ = 6), with and without the RFPT deformation (thesis Fig 3.4)."""
    law = TrackingLaw(6.0, order=2, integral=True)
    x0 = jnp.array([0.0, 0.0])
    rms = {}
    for name, deformation in (("adaptive", rfpt()), ("plain", None)):
        xs, _ = run(AdaptiveController(VDP_APPROX, law, deformation), x0, nominal)
        e = np.asarray(nominal[:, 0, 0]) - np.asarray(xs[:-1, 0])
        assert np.all(np.isfinite(e)), name
        rms[name] = np.sqrt(np.mean(e[2000:] ** 2))  # after 2 s
    # measured: 3.4e-4 vs 8.4e-2 (ratio ≈ 250); the brief asks ≥ 5, we keep a margin below measured
    assert rms["plain"] / rms["adaptive"] >= 50, rms
    assert rms["adaptive"] < 1e-3


def test_non_adaptive_equals_adaptive_false(run, nominal):
    """deformation=None and the deformation switched off (adaptive_from beyond the run) agree."""
    law = TrackingLaw(6.0, order=2, integral=True)
    x0 = jnp.array([0.1, 0.0])
    nom = nominal[:2000]
    xs_none, rec_none = jax.jit(lambda c: simulate_tracking(c, VDP_EXACT, x0, nom, DT))(
        AdaptiveController(VDP_APPROX, law, None)
    )
    xs_off, rec_off = jax.jit(
        lambda c: simulate_tracking(c, VDP_EXACT, x0, nom, DT, adaptive_from=10**6)
    )(AdaptiveController(VDP_APPROX, law, rfpt()))
    # different compiled programs: equal up to round-off (XLA may fuse differently)
    np.testing.assert_allclose(xs_none, xs_off, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(rec_none.r_def, rec_none.r_des)
    np.testing.assert_allclose(rec_off.r_def, rec_off.r_des, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# actuator limits and wind-up
# ------------------------------------------------------------------------------------------------
U_MAX = 40.0


class ClipOnly(AdaptiveController):
    """Hand-made variant: the same loop, u clipped, but *no* back-calculation (r_def kept)."""

    def control(self, t, x, nominal, state, dt, adaptive=True):
        r_des, integ = self.law.desired(nominal, x, state.integ, dt)
        deformed = self.deformation(state.r_def, state.r_real, r_des)
        r_def = jnp.where(jnp.logical_and(adaptive, state.primed), deformed, r_des)
        u = jnp.clip(self.model.inverse(t, x, r_def), *self.u_limits)
        return u, r_des, r_def, state._replace(r_def=r_def, integ=integ)


@pytest.fixture(scope="module")
def limit_runs():
    """A nominal with a bump (t ≈ 3.9 s) that needs |u| ≈ 56 N > U_MAX = 40 N; PD law Λ = 6
    (no integral, so only the deformation can wind up)."""
    T = 8000
    t = DT * np.arange(T + 2)
    x_nom = 0.5 * np.sin(W * t) + 0.8 * np.exp(-(((t - 3.93) / 0.3) ** 2))
    nom = nominal_derivatives(x_nom[:, None], DT, 2)
    law = TrackingLaw(6.0, order=2)
    x0 = jnp.array([0.0, 1.0])
    loop = jax.jit(lambda c: simulate_tracking(c, VDP_EXACT, x0, nom, DT))
    out = {}
    for name, c in (
        ("free", AdaptiveController(VDP_APPROX, law, rfpt())),
        ("limited", AdaptiveController(VDP_APPROX, law, rfpt(), u_limits=(-U_MAX, U_MAX))),
        ("clip_only", ClipOnly(VDP_APPROX, law, rfpt(), u_limits=(-U_MAX, U_MAX))),
    ):
        xs, rec = loop(c)
        e = np.asarray(nom[:, 0, 0]) - np.asarray(xs[:-1, 0])
        out[name] = dict(e=e, u=np.asarray(rec.u[:, 0]), r_def=np.asarray(rec.r_def[:, 0]))
    return out


def test_limits_are_respected(limit_runs):
    free, lim = limit_runs["free"], limit_runs["limited"]
    assert np.max(np.abs(free["u"])) > 1.3 * U_MAX  # the limits do bind (measured 55.8)
    assert np.all(lim["u"] >= -U_MAX) and np.all(lim["u"] <= U_MAX)
    assert np.sum(np.abs(lim["u"]) == U_MAX) > 100  # saturated for a while (measured 376 steps)
    assert np.all(np.isfinite(lim["e"]))


def test_no_wind_up(limit_runs):
    free, lim, naive = limit_runs["free"], limit_runs["limited"], limit_runs["clip_only"]
    # the deformed value stays on the scale of the unconstrained run (measured 22 vs 44) …
    assert np.max(np.abs(lim["r_def"])) <= np.max(np.abs(free["r_def"]))
    # … while without back-calculation it winds up (measured 5.2e3)
    assert np.max(np.abs(naive["r_def"])) > 50 * np.max(np.abs(lim["r_def"]))
    # it saturates for a shorter time (measured 376 vs 599 steps) …
    sat_lim, sat_naive = np.abs(lim["u"]) == U_MAX, np.abs(naive["u"]) == U_MAX
    assert sat_lim.sum() < 0.8 * sat_naive.sum()
    # … and tracks better once both have left saturation (until t = 5.5 s; measured Σ|e| ratio 0.57)
    window = slice(max(np.nonzero(sat_lim)[0][-1], np.nonzero(sat_naive)[0][-1]) + 1, 5500)
    assert np.sum(np.abs(lim["e"][window])) < 0.75 * np.sum(np.abs(naive["e"][window]))


def test_recovery_after_saturation(limit_runs):
    free, lim = limit_runs["free"], limit_runs["limited"]
    last_sat = np.nonzero(np.abs(lim["u"]) == U_MAX)[0][-1]  # measured t = 4.03 s
    n_recover = 1500  # measured: |e| ≤ 3e-3 from 1.33 s after the last saturated step
    after = lim["e"][last_sat + n_recover :]
    assert after.size > 1000
    level = np.max(
        np.abs(free["e"][last_sat + n_recover :])
    )  # the unconstrained loop's level (1.4e-3)
    assert np.max(np.abs(after)) <= 2.5 * level


def test_back_calculation_stores_model_response_of_clipped_input():
    """One control step: a saturated u stores r_def = f̌(x, u_clipped) for the next deformation."""
    law = TrackingLaw(6.0, order=2)
    c = AdaptiveController(VDP_APPROX, law, rfpt(), u_limits=(-U_MAX, U_MAX))
    x = jnp.array([0.2, -0.3])
    step = jax.jit(lambda nom: c.control(0.0, x, nom, c.init(), DT))
    u, r_des, r_def, new = step(jnp.array([[1.5], [0.0], [0.0]]))  # far away: needs a large force
    f_approx = 130.0 * 0.2 + 1.5 * (0.2**2 - 1.3) * -0.3 + 0.8 * 0.2**3  # Table 3.1, approximate
    assert float(u[0]) == U_MAX
    assert (2.0 * float(r_def[0]) + f_approx) / 1.5 > U_MAX  # the unclipped inverse
    # stored: f̌(x, u_max) = (e·u_max − f_approx)/m, the response the clipped input can give
    np.testing.assert_allclose(float(new.r_def[0]), (1.5 * U_MAX - f_approx) / 2.0, rtol=1e-14)
    # an unsaturated step keeps the deformed value itself
    u2, _, r_def2, new2 = step(jnp.array([[0.2], [-0.3], [0.0]]))
    assert abs(float(u2[0])) < U_MAX
    np.testing.assert_array_equal(new2.r_def, r_def2)


# ------------------------------------------------------------------------------------------------
# batched runs
# ------------------------------------------------------------------------------------------------
def test_vmap_over_rfpt_gain_matches_per_element_runs(run):
    A_cs = jnp.array([3e-6, 5e-6, 7e-6])  # contraction factors ≈ 0.2, −0.33, −0.87: all converge
    law = TrackingLaw(3.0, order=2, integral=True)
    x0 = jnp.array([0.0, 0.0])
    nom = sin_nominal(3000)
    loop = jax.jit(lambda c: simulate_tracking(c, VDP_EXACT, x0, nom, DT))

    def final(A_c):
        xs, rec = simulate_tracking(
            AdaptiveController(VDP_APPROX, law, rfpt(A_c)), VDP_EXACT, x0, nom, DT
        )
        return xs, rec.r_def

    xs_b, rdef_b = jax.jit(jax.vmap(final))(A_cs)
    assert xs_b.shape == (3, 3001, 2)
    for i, A_c in enumerate(A_cs):
        xs, rec = loop(AdaptiveController(VDP_APPROX, law, rfpt(A_c)))
        np.testing.assert_allclose(xs_b[i], xs, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rdef_b[i], rec.r_def, rtol=1e-12, atol=1e-10)
    # the runs differ (the parameter really was batched)
    assert float(jnp.max(jnp.abs(rdef_b[0] - rdef_b[2]))) > 1e-3
    # the per-element function compiled once for all three A_c values
    assert loop._cache_size() == 1
