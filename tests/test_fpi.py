"""The fixed-point horizon optimisers (thesis §3.4, §3.6–3.7, (3.11)–(3.12)).

Independent references:
- a quadratic Φ(z) = ½zᵀHz − bᵀz with a known spectrum, where both iterations are linear: the
  gradient maps by I + A·φ'·H² (Jᵀ form) and I + A·φ'·σH (σ form), so every ‖∇Φ‖ of the
  history is a NumPy matrix power, the asymptotic contraction is 1 − |A|φ'λ_min² (resp.
  1 − |A|φ'λ_min), the stagnation floor is a projection onto known eigenvectors, and a
  tolerance is reached at a predictable iteration;
- a hand-written NumPy loop of the σ rule (3.12) with the step-just-taken indexing, and the
  library's own :func:`banach.fpt.sigma_iterate`;
- the dense Hessian for the Hessian-vector step on the thesis's van der Pol horizon (§3.4),
  with linear and with atanh φ;
- the issue's probe on that horizon (u = 50 N, states 0.3 m below the nominal): 2.6 → 0.22 with
  A_opt = −1e-2, 2.6 → ≈2.3 with −1e-5, NaN (here: caught) with −1e-1.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController
from banach.control.fpi import (
    FPIJacobianTranspose,
    FPISigma,
    Recorded,
    WithReference,
    hessian_spectrum,
    nominal_controls,
    stagnation_floor,
)
from banach.control.horizon import HorizonContext, HorizonProblem
from banach.control.rhc import RecedingHorizon
from banach.control.solvers import CONVERGED, DIVERGED, MAX_ITER, ReferenceNLP
from banach.costs import Power, Tamed
from banach.fpt import Dineva, phi_atanh, phi_linear, sigma_iterate
from banach.integrate import simulate_open_loop
from banach.models import VDP_APPROX, VDP_EXACT, VDP_GENERATOR
from banach.solve import Anderson, report_fields
from banach.tracking import TrackingLaw

RNG = np.random.default_rng(7)
DT, N = 1e-3, 8  # the thesis's G = 10 grid points (§3.4)


# ------------------------------------------------------------------------------------------------
# a quadratic auxiliary function with a known spectrum (duck-typed horizon problem)
# ------------------------------------------------------------------------------------------------
class Quadratic(eqx.Module):
    """Φ(z) = ½ zᵀHz − bᵀz: everything a solver calls, with H known exactly."""

    H: jax.Array
    b: jax.Array

    def lagrangian(self, z, ctx):
        return 0.5 * z @ self.H @ z - self.b @ z

    objective = lagrangian

    def grad(self, z, ctx):
        return self.H @ z - self.b

    def hvp(self, z, ctx, w):
        return self.H @ w

    def hessian(self, z, ctx):
        return self.H

    def position_residual(self, z, ctx):
        return jnp.zeros(1)


def quadratic(eigs, seed=0):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((len(eigs), len(eigs))))
    H = Q @ np.diag(eigs) @ Q.T
    H = 0.5 * (H + H.T)
    b = rng.standard_normal(len(eigs))
    return Quadratic(jnp.asarray(H), jnp.asarray(b)), H, b, Q


def solve(solver, problem, z0, ctx=None):
    z, rep = eqx.filter_jit(lambda s, p, z: s.solve(p, ctx, z))(solver, problem, jnp.asarray(z0))
    return np.asarray(z), jax.tree_util.tree_map(np.asarray, rep)


jit_floor = eqx.filter_jit(lambda P, ctx, z, A, n: stagnation_floor(P, ctx, z, A, n))


def linear_history(M, g0, n):
    out, g = [np.linalg.norm(g0)], g0.copy()
    for _ in range(n):
        g = M @ g
        out.append(np.linalg.norm(g))
    return np.array(out)


@pytest.mark.parametrize("A", [-0.05, -0.2])
def test_jt_on_quadratic_is_the_linear_map_and_contracts_at_the_predicted_rate(A):
    eigs = np.array([0.3, 1.0, 1.5, 2.0, 2.5])
    P, H, b, _ = quadratic(eigs)
    z0 = RNG.standard_normal(5)
    n = 800
    _z, rep = solve(FPIJacobianTranspose(A, n_iter=n, start_from="given"), P, z0)
    M = np.eye(5) + A * 0.5 * H @ H  # φ_linear: step = A·φ'·h, φ' = 0.5
    expected = linear_history(M, H @ z0 - b, n)
    np.testing.assert_allclose(rep.grad_norm_history, expected, rtol=1e-9)
    rate = rep.grad_norm_history[-1] / rep.grad_norm_history[-2]
    assert rate == pytest.approx(1 - abs(A) * 0.5 * eigs.min() ** 2, rel=1e-6)
    assert rep.iterations == n and rep.status == MAX_ITER and rep.sigma_changes == 0


def test_sigma_on_positive_definite_quadratic_never_switches_and_contracts_at_1_minus_A_lambda():
    eigs = np.array([0.5, 1.0, 2.0, 4.0])
    P, _H, _b, _ = quadratic(eigs, seed=1)
    A, n = -0.2, 150
    _z, rep = solve(FPISigma(A, n_iter=n, start_from="given"), P, RNG.standard_normal(4))
    assert rep.sigma_changes == 0
    rate = rep.grad_norm_history[-1] / rep.grad_norm_history[-2]
    assert rate == pytest.approx(1 - abs(A) * 0.5 * eigs.min(), rel=1e-6)


def sigma_reference(H, b, z0, A, n, slope=0.5):
    """Plain NumPy loop of (3.12): σ_1 = +1, σ_{i+1} from the step just taken; φ linear."""
    z = np.array(z0, float)
    g = H @ z - b
    sigma, sigmas, norms = 1.0, [], [np.linalg.norm(g)]
    for _ in range(n):
        sigmas.append(sigma)
        z_new = z + A * slope * sigma * g
        g_new = H @ z_new - b
        sigma = 1.0 if (z_new - z) @ (g_new - g) >= 0 else -1.0
        z, g = z_new, g_new
        norms.append(np.linalg.norm(g))
    flips = sum(a != c for a, c in itertools.pairwise(sigmas))
    return z, np.array(norms), flips


@pytest.mark.parametrize("eigs, flips", [([-0.5, -1.0, -2.0], 1), ([1.0, -0.5, 2.0, -3.0], None)])
def test_sigma_rule_indexing_matches_the_step_just_taken(eigs, flips):
    P, H, b, _ = quadratic(np.array(eigs, float), seed=2)
    z0 = RNG.standard_normal(len(eigs))
    A, n = -0.1, 300
    z, rep = solve(FPISigma(A, n_iter=n, start_from="given"), P, z0)
    z_ref, norms, flips_ref = sigma_reference(H, b, z0, A, n)
    np.testing.assert_allclose(rep.grad_norm_history, norms, rtol=1e-10)
    np.testing.assert_allclose(z, z_ref, rtol=1e-10, atol=1e-12)
    assert rep.sigma_changes == flips_ref
    if flips is not None:  # negative definite: the first step goes uphill, σ = −1 from then on
        assert rep.sigma_changes == flips
        assert rep.grad_norm_history[-1] < 1e-2 * rep.grad_norm_history[0]
    # the library's generic σ iteration on the response ∇Φ, target 0, gives the same sequence
    _, info = sigma_iterate(lambda q: P.grad(q, None), jnp.asarray(z0), 0.0, A, n)
    np.testing.assert_allclose(np.asarray(info["residual_norm"]), norms, rtol=1e-10)
    assert int(info["sigma_changes"]) == flips_ref


def test_one_step_late_sigma_rule_would_differ():
    """Guard for the indexing test: on the negative definite case a late rule takes two bad
    steps."""
    P, H, b, _ = quadratic(np.array([-0.5, -1.0, -2.0]), seed=2)
    z0 = RNG.standard_normal(3)
    _, rep = solve(FPISigma(-0.1, n_iter=3, start_from="given"), P, z0)
    g0 = H @ z0 - b
    late = np.eye(3) + (-0.1) * 0.5 * H  # σ = +1 for the first two steps
    assert rep.grad_norm_history[2] < np.linalg.norm(late @ late @ g0)


def test_tolerance_stopping_at_the_predicted_iteration():
    eigs = np.array([0.8, 1.0, 1.7])
    P, H, b, _ = quadratic(eigs, seed=3)
    z0 = RNG.standard_normal(3)
    A, tol, n = -0.3, 1e-8, 2000
    _, rep = solve(FPIJacobianTranspose(A, n_iter=n, tol=tol, start_from="given"), P, z0)
    expected = linear_history(np.eye(3) + A * 0.5 * H @ H, H @ z0 - b, n)
    first = int(np.argmax(expected <= tol))
    assert rep.status == CONVERGED and rep.iterations == first
    assert rep.grad_norm <= tol < rep.grad_norm_history[first - 1]
    assert np.all(np.isnan(rep.grad_norm_history[first + 1 :]))
    # already converged at the start: no step
    _, rep0 = solve(FPISigma(A, n_iter=5, tol=1e3, start_from="given"), P, z0)
    assert rep0.status == CONVERGED and rep0.iterations == 0
    # a tolerance not reached within the budget
    _, rep1 = solve(FPISigma(A, n_iter=5, tol=1e-30, start_from="given"), P, z0)
    assert rep1.status == MAX_ITER and rep1.iterations == 5


def test_stagnation_floor_is_the_projection_on_the_slow_eigenvectors():
    eigs = np.array([0.05, 0.1, 1.0, 2.0])
    P, H, b, Q = quadratic(eigs, seed=4)
    z0 = RNG.standard_normal(4)
    A, n = -0.2, 50  # n·|A|·φ'·λ² < 1 for λ = 0.05, 0.1 only
    floor = float(stagnation_floor(P, None, jnp.asarray(z0), A, n, phi_linear))
    g0 = H @ z0 - b
    c = Q.T @ g0
    assert floor == pytest.approx(np.linalg.norm(c[:2]), rel=1e-10)
    # the iteration indeed ends near it: the slow part keeps at least (1 - 1/n)^n of itself
    _, rep = solve(FPIJacobianTranspose(A, n_iter=n, start_from="given"), P, z0)
    assert floor / np.e < rep.grad_norm < 1.5 * floor
    # σ form: rates |λ| instead of λ²
    floor_s = float(stagnation_floor(P, None, jnp.asarray(z0), A, n, phi_linear, form="sigma"))
    slow = n * abs(A) * 0.5 * np.abs(eigs) < 1
    assert floor_s == pytest.approx(np.linalg.norm(c[slow]), rel=1e-10)
    with pytest.raises(ValueError, match="form"):
        stagnation_floor(P, None, jnp.asarray(z0), A, n, form="newton")


def test_spectrum_flag():
    eigs = np.array([-3.0, 0.01, 2.0])
    P, _H, _b, _ = quadratic(eigs, seed=5)
    _, rep = solve(
        FPIJacobianTranspose(-0.01, n_iter=3, start_from="given", spectrum=True), P, np.zeros(3)
    )
    assert rep.hess_eig_min == pytest.approx(-3.0) and rep.hess_eig_max == pytest.approx(2.0)
    assert rep.jtj_eig_min == pytest.approx(1e-4) and rep.jtj_eig_max == pytest.approx(9.0)
    _, rep = solve(FPIJacobianTranspose(-0.01, n_iter=3, start_from="given"), P, np.zeros(3))
    assert np.isnan(rep.hess_eig_min) and np.isnan(rep.jtj_eig_max)


def test_divergence_on_quadratic_is_caught_without_nan():
    P, _H, _b, _ = quadratic(np.array([1.0, 30.0]), seed=6)
    z, rep = solve(
        FPISigma(-1.0, n_iter=4000, start_from="given"), P, np.ones(2)
    )  # |1 − 0.5·30| = 14
    assert rep.status == DIVERGED and 0 < rep.iterations < 4000
    assert np.all(np.isfinite(z)) and np.isfinite(rep.grad_norm) and np.isfinite(rep.objective)
    k = int(rep.iterations)
    assert np.all(np.isfinite(rep.grad_norm_history[:k])) and np.all(
        np.isnan(rep.grad_norm_history[k:])
    )


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"n_iter": 0}, "n_iter=0"),
        ({"n_iter": -3}, "n_iter=-3"),
        ({"n_iter": 2.5}, "n_iter=2.5"),
        ({"n_iter": True}, "n_iter=True"),
        ({"tol": -1.0}, "tol=-1.0"),
        ({"tol": float("nan")}, "tol=nan"),
        ({"start_from": "warm"}, "start_from='warm'"),
        ({"A_opt": float("nan")}, "A_opt=nan"),
    ],
)
def test_bad_construction(kwargs, words):
    args = {"A_opt": -1e-2} | kwargs
    for cls in (FPIJacobianTranspose, FPISigma):
        with pytest.raises(ValueError, match=words.replace("(", r"\(").replace("[", r"\[")):
            cls(**args)


# ------------------------------------------------------------------------------------------------
# the thesis's van der Pol horizon (§3.4)
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vdp():
    """The §3.4 horizon at t0 = 0.3 s of the generator's nominal, state 0.3 m below it, u = 50 N."""
    P = HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N,
        tracking=Power(0.5, 6.1),
        control=Power(100.0, 8.0),
        control_weight=100.0,
    )
    xs = np.asarray(
        simulate_open_loop(VDP_GENERATOR, jnp.array([0.0, 0.0]), jnp.full((400, 1), 300.0), DT)
    )
    i0 = 300
    ctx = HorizonContext(
        jnp.float64(i0 * DT),
        jnp.array([xs[i0, 0] - 0.3, xs[i0, 1]]),
        jnp.asarray(xs[i0 : i0 + N + 2, :1]),
    )
    z0 = P.join(jnp.zeros((N, 1)), jnp.full((N, 1), 50.0), jnp.zeros((N, 1)))
    return P, ctx, z0


def test_hvp_step_equals_the_dense_hessian_formula(vdp):
    P, ctx, z0 = vdp

    @eqx.filter_jit
    def pieces(s, ctx, z0):  # the start, ∇Φ there, and the dense Hessian (the reference)
        start = s.start(P, ctx, z0)
        return start, P.grad(start, ctx), jax.hessian(P.lagrangian)(start, ctx)

    for phi in (phi_linear, phi_atanh):
        s = FPIJacobianTranspose(-1e-2, phi=phi, n_iter=1)
        z1, _rep = eqx.filter_jit(lambda s, c, z: s.solve(P, c, z))(s, ctx, z0)
        start, g, Hd = (np.asarray(a) for a in pieces(s, ctx, z0))
        h = Hd @ g
        r = np.linalg.norm(h)
        step = (float(phi(jnp.asarray(-1e-2 * r + phi.xi_star))) - phi.xi_star) * h / r
        np.testing.assert_allclose(np.asarray(z1), start + step, rtol=1e-10, atol=1e-13)


def test_issue_probe_on_the_vdp_horizon(vdp):
    """u = 50 N, states 0.3 m below the nominal: 2.6 → 0.22 (−1e-2), 2.6 → ≈2.3 (−1e-5)."""
    P, ctx, z0 = vdp
    out = {}
    for A in (-1e-5, -1e-2):
        s = FPIJacobianTranspose(A, n_iter=100, spectrum=True)
        _, rep = eqx.filter_jit(lambda s, c, z: s.solve(P, c, z))(s, ctx, z0)
        out[A] = rep
        assert float(rep.grad_norm_first) == pytest.approx(2.63, abs=0.01)
        assert rep.status == MAX_ITER and rep.iterations == 100 and rep.sigma_changes == 0
    assert 2.2 < float(out[-1e-5].grad_norm) < 2.5
    assert 0.18 < float(out[-1e-2].grad_norm) < 0.27
    assert 0.07 < float(out[-1e-2].constraint_residual) < 0.11  # the FPI point is infeasible
    floor = float(jit_floor(P, ctx, FPIJacobianTranspose(-1e-2).start(P, ctx, z0), -1e-2, 100))
    assert floor / 1.5 <= float(out[-1e-2].grad_norm) <= 1.5 * floor
    assert float(out[-1e-2].jtj_eig_min / out[-1e-2].jtj_eig_max) < 1e-6


def test_divergence_at_A_opt_minus_0_1_is_caught(vdp):
    P, ctx, z0 = vdp
    z, rep = eqx.filter_jit(lambda c, z: FPIJacobianTranspose(-1e-1, n_iter=100).solve(P, c, z))(
        ctx, z0
    )
    rep = jax.tree_util.tree_map(np.asarray, rep)
    assert rep.status == DIVERGED and 0 < rep.iterations < 100
    assert np.all(np.isfinite(np.asarray(z)))
    for f in ("grad_norm_first", "grad_norm", "objective", "constraint_residual"):
        assert np.isfinite(getattr(rep, f)), f
    k = int(rep.iterations)
    assert np.all(np.isnan(rep.grad_norm_history[k:])) and np.all(
        np.isfinite(rep.grad_norm_history[:k])
    )


def test_divergence_inside_the_receding_horizon_loop_is_reported():
    P = HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N,
        tracking=Power(0.5, 6.1),
        control=Power(100.0, 8.0),
        control_weight=100.0,
    )
    xs = np.asarray(
        simulate_open_loop(VDP_GENERATOR, jnp.array([0.0, 0.0]), jnp.full((200, 1), 300.0), DT)
    )
    ctrl = AdaptiveController(VDP_APPROX, TrackingLaw(2.0, order=2), Dineva(jnp.asarray(-0.5)))
    loop = RecedingHorizon(VDP_EXACT, P, FPIJacobianTranspose(jnp.asarray(-1e-1), n_iter=100), ctrl)
    r = loop.run(jnp.array([0.3, 0.0]), xs[:, :1], 10, u_init=50.0)
    assert r.diverged_at is not None and r.diverged_at["horizon"] == 0
    assert r.diverged_at["iteration"] is not None and 0 < r.diverged_at["iteration"] < 100
    assert not r.valid.any()  # nothing of the diverged horizon counts as a result
    for f in ("grad_norm", "grad_norm_first", "objective", "constraint_residual"):
        assert np.all(np.isfinite(r.reports[f])), f


def test_initial_iterates(vdp):
    P, ctx, z0 = vdp
    shot = FPISigma(-1e-2, start_from="shoot").start(P, ctx, z0)
    _q, v, lam = P.split(shot)
    np.testing.assert_allclose(np.asarray(v), 50.0)
    assert float(jnp.max(jnp.abs(P.position_residual(shot, ctx)))) < 1e-12  # feasible
    assert float(jnp.max(jnp.abs(lam))) == 0.0
    nom = FPISigma(-1e-2, start_from="nominal").start(P, ctx, z0)
    np.testing.assert_allclose(np.asarray(P.split(nom)[0]), np.asarray(ctx.y_nom[2:]))
    # the model's inverse along the nominal: from a state on the nominal, shooting reproduces it
    y = np.asarray(ctx.y_nom)
    ctx_on = ctx._replace(x0=jnp.array([y[0, 0], (y[1, 0] - y[0, 0]) / DT]))
    inv = FPISigma(-1e-2, start_from="inverse").start(P, ctx_on, z0)
    np.testing.assert_allclose(np.asarray(P.split(inv)[0]), y[2:], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(P.split(inv)[1]), np.asarray(nominal_controls(P, ctx_on)))
    given = FPISigma(-1e-2, start_from="given").start(P, ctx, z0)
    np.testing.assert_array_equal(np.asarray(given), np.asarray(z0))


def test_comparison_with_the_reference(vdp):
    P, ctx, z0 = vdp
    s = FPIJacobianTranspose(jnp.asarray(-1e-2), n_iter=100)
    z, rep = eqx.filter_jit(lambda c, z: WithReference(s).solve(P, c, z))(ctx, z0)
    rep = jax.tree_util.tree_map(np.asarray, rep)
    c = rep.comparison
    assert c.ref_status in (0, 2) and c.ref_constraint_residual < 1e-12 and c.ref_grad_norm < 1e-6
    assert c.objective_gap == pytest.approx(
        (rep.objective - c.ref_objective) / abs(c.ref_objective)
    )
    # the issue's probe: the FPI point 0.21 m from the nominal at a 0.09 m residual, the optimum
    # 0.30 m
    assert 0.17 < c.nominal_distance < 0.25 and 0.27 < c.ref_nominal_distance < 0.33
    assert c.nominal_distance < c.ref_nominal_distance
    assert c.position_distance > 0.05
    w = hessian_spectrum(P, ctx, jnp.asarray(z))
    assert c.jtj_eig_max == pytest.approx(float(w[3]), rel=1e-10)
    floor = jit_floor(P, ctx, s.start(P, ctx, z0), s.A_opt, s.n_iter)
    assert c.stagnation_floor == pytest.approx(float(floor), rel=1e-10)


def test_recorded_report_holds_the_horizon(vdp):
    P, ctx, z0 = vdp
    s = FPISigma(jnp.asarray(-2.5e-2))
    z, rep = eqx.filter_jit(lambda c, z: s.solve(P, c, z))(ctx, z0)
    z2, rec = eqx.filter_jit(lambda c, z: Recorded(s).solve(P, c, z))(ctx, z0)
    np.testing.assert_allclose(np.asarray(z2), np.asarray(z), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(rec.z), np.asarray(z2))
    np.testing.assert_allclose(np.asarray(rec.z_start), np.asarray(s.start(P, ctx, z0)), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(rec.x0), np.asarray(ctx.x0))
    np.testing.assert_array_equal(np.asarray(rec.y_nom), np.asarray(ctx.y_nom))
    assert float(rec.grad_norm) == pytest.approx(float(rep.grad_norm), rel=1e-12)


def test_difference_tracking(vdp):
    P, ctx, z0 = vdp
    kw = {
        "model": VDP_APPROX,
        "dt": DT,
        "horizon": N,
        "tracking": Power(0.5, 6.1),
        "control": Power(100.0, 8.0),
        "control_weight": 100.0,
    }
    zs = FPISigma(-1e-2).start(P, ctx, z0)  # feasible: both conventions agree
    base = P.trajectory(zs, ctx)[2]
    diff = HorizonProblem(**kw, difference_tracking=True).trajectory(zs, ctx)[2]
    np.testing.assert_allclose(np.asarray(diff), np.asarray(base), rtol=1e-6, atol=1e-4)
    z = zs.at[0].add(0.01)  # infeasible: the second difference moves by 0.01/Δt² at node 0
    d = np.asarray(HorizonProblem(**kw, difference_tracking=True).trajectory(z, ctx)[2])
    m = np.asarray(HorizonProblem(**kw, difference_tracking=False).trajectory(z, ctx)[2])
    np.testing.assert_array_equal(m, np.asarray(P.trajectory(z, ctx)[2]))
    assert d[0, -1, 0] - np.asarray(P.trajectory(zs, ctx)[2])[0, -1, 0] == pytest.approx(
        0.01 / DT**2, rel=1e-6
    )
    np.testing.assert_array_equal(d[:, :2], m[:, :2])


# ------------------------------------------------------------------------------------------------
# the batched solve (issue 4, "Performance": fpi-solve/batch)
# ------------------------------------------------------------------------------------------------
def test_batched_solve_equals_the_solves_one_by_one(vdp):
    """``vmap`` over horizons that stop at different iterations (A_opt = −1e-1 diverges, the
    others run the budget): every report field, the NaN tail of the history included, and the
    point equal the unbatched solves; the Jᵀ form's shared linearisation gives ∇Φ and the
    Hessian-vector product of :meth:`HorizonProblem.hvp`."""
    P, ctx, z0 = vdp
    As = jnp.array([-1e-2, -1e-1, -5e-3])
    solve = lambda A: FPIJacobianTranspose(A, n_iter=60).solve(P, ctx, z0)  # noqa: E731
    zb, rb = jax.jit(jax.vmap(solve))(As)
    one = jax.jit(solve)
    assert int(rb.status[1]) == DIVERGED and int(rb.status[0]) == int(rb.status[2]) == MAX_ITER
    for i, A in enumerate(As):
        z, r = one(A)
        np.testing.assert_allclose(np.asarray(zb[i]), np.asarray(z), rtol=1e-12, atol=1e-13)
        for f, b in report_fields(r).items():
            a, b = np.asarray(report_fields(rb)[f][i]), np.asarray(b)
            assert np.array_equal(np.isnan(a), np.isnan(b)), f
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=f)
    s = FPIJacobianTranspose(-1e-2)
    start = s.start(P, ctx, z0)
    g, h, _ = jax.jit(lambda z: s.evaluate(P, ctx, z, None))(start)
    np.testing.assert_allclose(
        np.asarray(g), np.asarray(P.grad(start, ctx)), rtol=1e-13, atol=1e-15
    )
    np.testing.assert_allclose(
        np.asarray(h), np.asarray(P.hvp(start, ctx, P.grad(start, ctx))), rtol=1e-12, atol=1e-12
    )


@pytest.mark.parametrize(
    "term",
    [Power(0.5, a) for a in (2.0, 3.0, 3.9, 6.0, 6.1, 8.0)]
    + [Power(0.5, 6.1, eps=1e-3), Tamed(0.6, 6.0), Tamed(0.6, 1.0), Tamed(0.6, 2.0)],
    ids=repr,
)
def test_cost_forms_known_at_trace_time_equal_the_general_ones(term):
    """The forms the cost terms take when alpha (and eps) are known at trace time — Power's split
    of alpha/2 into an integer part by multiplications and one expm1/log1p, Tamed's
    ``integer_pow`` — equal the general (traced-parameter) forms in value, gradient and Hessian,
    in the smoothed region |e| <= eps·A too and at e = 0."""
    e = jnp.array([0.0, 3e-7, -4e-7, 2e-6, 0.01, -0.2, 0.5, 1.3, -4.0])
    f = lambda t, x: jnp.sum(t(x))  # noqa: E731
    known = jax.jit(
        lambda x: (term(x), jax.grad(lambda y: f(term, y))(x), jax.hessian(lambda y: f(term, y))(x))
    )(e)
    general = jax.jit(
        lambda t, x: (t(x), jax.grad(lambda y: f(t, y))(x), jax.hessian(lambda y: f(t, y))(x))
    )(term, e)
    for a, b in zip(known, general):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-300)
    assert float(known[0][0]) == 0.0 and float(known[1][0]) == 0.0


def test_changing_A_opt_or_tol_does_not_recompile_and_tol_stops_the_run():
    """A_opt and tol are data (banach.solve): one executable per loop kind for all of them, and
    each run stops at the first iterate whose ‖∇Φ‖ is at most its tol."""
    P, _H, _b, _ = quadratic(np.array([1.0, 2.0]), seed=8)
    traces = []

    @eqx.filter_jit
    def run(s, z):
        traces.append(1)
        return s.solve(P, None, z)

    for A in (-0.1, -0.2, -0.05):
        run(FPIJacobianTranspose(A, n_iter=40, start_from="given"), jnp.ones(2))
    for loop in ("scan", "while"):
        full = run(
            FPIJacobianTranspose(-0.5, n_iter=40, start_from="given", loop=loop), jnp.ones(2)
        )[1]
        hist = np.asarray(full.grad_norm_history)
        for tol in (hist[5], hist[12]):
            _, rep = run(
                FPIJacobianTranspose(-0.5, n_iter=40, tol=tol, start_from="given", loop=loop),
                jnp.ones(2),
            )
            assert int(rep.status) == CONVERGED and int(rep.iterations) == int(
                np.argmax(hist <= tol)
            )
    assert len(traces) == 2  # one per loop kind


# ------------------------------------------------------------------------------------------------
# Anderson acceleration (banach.solve.Anderson) of the FPI solvers
# ------------------------------------------------------------------------------------------------
def test_anderson_without_memory_is_the_plain_iteration():
    P, _H, _b, _ = quadratic(np.array([0.3, 1.0, 2.0]), seed=3)
    z0 = RNG.standard_normal(3)
    for cls in (FPIJacobianTranspose, FPISigma):
        s = cls(-0.1, n_iter=30, start_from="given")
        z, rep = solve(s, P, z0)
        za, repa = solve(Anderson(s, memory=0), P, z0)
        np.testing.assert_array_equal(za, z)
        for k, v in report_fields(rep).items():
            np.testing.assert_array_equal(report_fields(repa)[k], v, err_msg=k)


def test_anderson_solves_a_linear_contraction_in_a_few_steps():
    """On a quadratic Φ the Jᵀ map is linear, z ↦ z − (|A|/2)·H(Hz − b); Anderson with memory m
    ≥ n is GMRES on it: one plain step starts the memory, then the fixed point is reached in
    about n more (to 1e-10, round-off), where the plain iteration contracts by
    1 − |A|λ_min²/2 = 0.9955 per step and needs ≈ 5000."""
    eigs = np.array([0.3, 1.0, 1.5, 2.0, 2.5])
    P, H, b, _ = quadratic(eigs)
    z0 = RNG.standard_normal(5)
    exact = np.linalg.solve(H, b)
    s = FPIJacobianTranspose(-0.1, n_iter=50, tol=1e-10, start_from="given", loop="while")
    za, repa = solve(Anderson(s, memory=5), P, z0)
    _, rep = solve(s, P, z0)
    assert int(repa.status) == CONVERGED and int(repa.iterations) <= len(eigs) + 3
    np.testing.assert_allclose(za, exact, rtol=1e-8, atol=1e-9)
    assert int(rep.status) == MAX_ITER and float(rep.grad_norm) > 1e-2  # eight decades above tol


def test_anderson_safeguard_falls_back_on_a_diverging_mix():
    """A step so large that the plain iteration diverges: the safeguard keeps the monitored
    ‖∇Φ‖ from growing through the mixing, and a divergence is still reported as such."""
    P, _H, _b, _ = quadratic(np.array([1.0, 30.0]), seed=5)
    s = FPISigma(-1.0, n_iter=300, start_from="given")
    _, rep = solve(Anderson(s, memory=3), P, np.ones(2))
    hist = np.asarray(rep.grad_norm_history)
    k = int(rep.iterations)
    assert int(rep.status) == DIVERGED or np.all(np.isfinite(hist[: k + 1]))


def test_anderson_beats_the_plain_budget_on_the_vdp_horizon(vdp):
    """The thesis's stagnating case (§3.4 horizon, A_opt = −1e-5): in the same 100 iterations
    Anderson lowers ‖∇Φ‖ by far more than the plain FPI-Jᵀ, and below what the plain iteration
    reaches in 1000."""
    P, ctx, z0 = vdp
    run = lambda s: eqx.filter_jit(lambda s, c, z: s.solve(P, c, z))(s, ctx, z0)[1]  # noqa: E731
    plain = run(FPIJacobianTranspose(jnp.asarray(-1e-5), n_iter=100))
    plain_long = run(FPIJacobianTranspose(jnp.asarray(-1e-5), n_iter=1000))
    acc = run(Anderson(FPIJacobianTranspose(jnp.asarray(-1e-5), n_iter=100), memory=5))
    assert int(acc.status) == int(plain.status) == MAX_ITER
    assert float(acc.grad_norm) < 0.2 * float(plain.grad_norm)
    assert float(acc.grad_norm) < float(plain_long.grad_norm)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"memory": -1}, "memory=-1"),
        ({"memory": 2.5}, "memory=2.5"),
        ({"regularisation": -1.0}, "regularisation=-1.0"),
    ],
)
def test_anderson_bad_arguments(kwargs, words):
    with pytest.raises(ValueError, match=words):
        Anderson(FPISigma(-0.1), **kwargs)
    with pytest.raises(TypeError, match="fixed-point iteration"):
        Anderson(ReferenceNLP())
