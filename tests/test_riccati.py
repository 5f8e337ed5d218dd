"""RiccatiNewton (banach.control.riccati) against the dense reduced Newton method.

The reference is :class:`ReferenceNLP` on the same problem (its optimum, to 1e-10 relative in v
and in the objective) and the dense reduced Newton direction −H⁻¹g with H = ``jax.hessian`` of
Ĵ(v) = objective(shoot(v), v) — an independent second derivative through the shooting scan.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control import BoundedMap, RiccatiNewton, RiccatiReport
from banach.control.horizon import HorizonContext, HorizonProblem
from banach.control.riccati import newton_pass, rollout
from banach.control.solvers import CONVERGED, STALLED, ReferenceNLP, SolverReport
from banach.costs import Power
from banach.models import LTI_APPROX_UNDER, VDP_APPROX

DT = 1e-3
RTOL = 1e-10


def vdp(N, bounds=None, form="position", **kw):
    p = HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N,
        tracking=Power(0.5, 6.1),
        control=Power(100.0, 8.0),
        control_weight=100.0,
        control_bounds=bounds,
        constraint_form=form,
        **kw,
    )
    return p


def vdp_ctx(N, t0=0.3, x0=(0.2, -1.0), offset=0.8):
    t = t0 + DT * np.arange(N + 2)
    y = offset + 0.1 * np.sin(3 * t)
    return HorizonContext(jnp.asarray(t0), jnp.asarray(x0), jnp.asarray(y)[:, None])


def lti(N=20, bounds=None):
    return HorizonProblem(
        model=LTI_APPROX_UNDER,
        dt=DT,
        horizon=N,
        tracking=Power(1.1, 1.0),
        control=Power(5e-3, 2.0),
        terminal=Power(2.5e-2, 8.0),
        control_bounds=bounds,
    )


def lti_ctx(N=20, t0=0.25, x0=float(np.sin(np.pi * 0.25))):
    t = t0 + DT * np.arange(N + 1)
    return HorizonContext(jnp.asarray(t0), jnp.array([x0]), jnp.asarray(np.sin(np.pi * t))[:, None])


def start(p, u0):
    v0 = jnp.full((p.horizon, p.n_u), u0)
    return p.join(jnp.zeros((p.horizon, p.n)), v0, jnp.zeros((p.horizon, p.n)))


# the problem is an argument: bound *values* are data, so a bounded case reuses its compilation
_ric = eqx.filter_jit(lambda p, ctx, z0: RiccatiNewton().solve(p, ctx, z0))
_ref = eqx.filter_jit(lambda p, ctx, z0: ReferenceNLP().solve(p, ctx, z0))


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


INF = float("inf")
# family -> (problem with a box as data, its context, u0, boxes); "without" is the box (−∞, ∞):
# the same compilation as the binding box (bound values are data; the None path is vdp-N10's)
FAMILIES = {
    "vdp-N10": (lambda box: vdp(10, box), lambda: vdp_ctx(10), 50.0, [None]),
    "vdp-N20": (lambda box: vdp(20, box), lambda: vdp_ctx(20), 50.0, [(-INF, INF), (20.0, 33.0)]),
    "lti": (lambda box: lti(bounds=box), lambda: lti_ctx(), 0.0, [(-INF, INF), (-1.0, 0.00485)]),
}


def _check_same_optimum(p, ctx, u0):
    z0 = start(p, u0)
    zr, rr = _ref(p, ctx, z0)
    zc, rc = _ric(p, ctx, z0)
    assert isinstance(rc, RiccatiReport) and isinstance(rc, SolverReport)
    _, vr, lr = p.split(zr)
    _, vc, lc = p.split(zc)
    assert _rel(vc, vr) <= RTOL
    assert abs(float(rc.objective - rr.objective)) <= RTOL * abs(float(rr.objective))
    assert int(rc.status) == int(rr.status)
    # the positions are shot and the multipliers are the adjoint ones of the problem's form
    assert float(rc.constraint_residual) <= 1e-12
    assert _rel(lc, lr) <= 1e-9
    return vc, rc


@pytest.mark.parametrize("family", list(FAMILIES))
def test_same_optimum_as_reference(family):
    make_p, make_ctx, u0, boxes = FAMILIES[family]
    ctx = make_ctx()
    for box in boxes:
        p = make_p(box)
        v, rep = _check_same_optimum(p, ctx, u0)
        if box is not None and np.isfinite(box[1]):  # the box binds (vdP: on both sides)
            assert bool(jnp.any(v >= box[1])) and bool(jnp.all((v >= box[0]) & (v <= box[1])))
            if family.startswith("vdp"):
                assert bool(jnp.any(v <= box[0]))
        if family.startswith("vdp"):
            assert int(rep.status) == CONVERGED


def test_bounded_map_and_derivative_form():
    p = vdp(10, form="derivative", control_map=BoundedMap.from_bounds(-60.0, 60.0))
    v, rep = _check_same_optimum(p, vdp_ctx(10), 0.5)
    assert int(rep.status) == CONVERGED


def test_rollout_is_the_reduced_objective():
    for p, ctx in ((vdp(10), vdp_ctx(10)), (lti(), lti_ctx())):
        v = jnp.linspace(-3.0, 7.0, p.horizon)[:, None]
        f, S = rollout(p, ctx, v)
        q = p.shoot(v, ctx)
        z = p.join(q, v, jnp.zeros((p.horizon, p.n)))
        assert abs(float(f - p.objective(z, ctx))) <= 1e-13 * abs(float(f))
        np.testing.assert_allclose(S[1:, -p.n :], q, rtol=1e-14, atol=1e-14)


@eqx.filter_jit
def _dense_direction(p, ctx, v, active):
    """−H⁻¹g of Ĵ by jax.hessian through the shooting on the free controls, −g on the active
    bounds; and H's smallest eigenvalue."""

    def J(w):
        vv = w.reshape(v.shape)
        return p.objective(p.join(p.shoot(vv, ctx), vv, jnp.zeros((p.horizon, p.n))), ctx)

    w, act = v.ravel(), active.ravel()
    g, H = jax.grad(J)(w), jax.hessian(J)(w)
    Hf = jnp.where(act[:, None] | act[None, :], jnp.eye(w.size), H)
    d = jnp.where(act, -g, -jnp.linalg.solve(Hf, jnp.where(act, 0.0, g)))
    return d.reshape(v.shape), jnp.min(jnp.linalg.eigvalsh(H))


_direction = eqx.filter_jit(lambda p, ctx, v: RiccatiNewton().direction(p, ctx, v))
_gradient = eqx.filter_jit(lambda p, ctx, v: jax.grad(lambda w: rollout(p, ctx, w)[0])(v))


def test_direction_is_the_dense_reduced_newton_direction():
    """At points with a positive definite reduced Hessian, with and without active bounds."""
    ctx, solver = vdp_ctx(10), RiccatiNewton()
    ramp = jnp.linspace(35.0, 20.0, 10)[:, None]
    points = [(INF, ramp), (INF, ramp + 2.0), (INF, ramp - 4.0), (30.0, ramp.at[:3].set(30.0))]
    for hi, v in points:
        p = vdp(10, (-100.0, hi))
        active = solver._active(p, v, _gradient(p, ctx, v))
        assert (int(jnp.sum(active)) > 0) == (hi == 30.0)  # some bounds active at the last point
        d_dense, eig_min = _dense_direction(p, ctx, v, active)
        assert float(eig_min) > 0  # Newton needs no repair there
        np.testing.assert_allclose(_direction(p, ctx, v), d_dense, rtol=1e-9, atol=1e-12)


def test_vmap_over_contexts():
    p = vdp(10)
    ctxs = [vdp_ctx(10, t0=t0, x0=(x, -1.0)) for t0, x in ((0.3, 0.2), (0.5, 0.1), (0.1, 0.3))]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ctxs)
    z0 = start(p, 50.0)
    zb, rb = eqx.filter_jit(jax.vmap(lambda c: RiccatiNewton().solve(p, c, z0)))(batch)
    for i, ctx in enumerate(ctxs):
        z, r = _ric(p, ctx, z0)
        np.testing.assert_allclose(zb[i], z, rtol=1e-12, atol=1e-12)
        assert int(rb.status[i]) == int(r.status)
        assert float(rb.grad_norm[i]) <= 1e-8


def test_bad_input_raises():
    p, ctx = vdp(10, control_block=2), vdp_ctx(10)
    with pytest.raises(ValueError, match="control_block=2"):
        RiccatiNewton().solve(p, ctx, start(p, 1.0))
    with pytest.raises(ValueError, match="must be a banach.control.HorizonProblem"):
        RiccatiNewton().solve(object(), ctx, None)
    with pytest.raises(ValueError, match="max_iter=0"):
        RiccatiNewton(max_iter=0)
    with pytest.raises(ValueError, match="max_halvings"):
        RiccatiNewton(max_halvings=-1)
    with pytest.raises(ValueError, match="gtol"):
        RiccatiNewton(gtol=-1.0)


def test_indefinite_stage_is_repaired_to_a_descent_direction():
    """A synthetic LQ stage problem with a negative curvature control (no horizon problem has
    one at the points above): the repaired direction descends and ``repaired`` says so; with
    positive curvature it is the exact Newton step of the dense reduced Hessian."""
    N, m = 4, 1
    rng = np.random.default_rng(0)
    JF = jnp.asarray(np.concatenate([np.full((N, 1, 1), 0.9), rng.normal(size=(N, 1, 1))], 2))
    HF = jnp.zeros((N, m, 2, 2))
    gl = jnp.asarray(rng.normal(size=(N, 2)))
    v, lo, hi = jnp.zeros((N, 1)), jnp.full((N, 1), -INF), jnp.full((N, 1), INF)
    for uu, want_repair in ((2.0, False), (-0.5, True)):
        HL = jnp.asarray(np.tile([[1.0, 0.0], [0.0, uu]], (N, 1, 1)))
        derivs = (JF, HF, gl, HL, jnp.zeros(m), jnp.eye(m))
        g, d, _, repaired = newton_pass(derivs, v, lo, hi, 1e-12)
        assert bool(repaired) == want_repair
        assert float(jnp.sum(g * d)) < 0
        if not want_repair:  # Z = [S; I] with S the sensitivity of s_1 … s_N to v
            A, B = np.asarray(JF[:, 0, 0]), np.asarray(JF[:, 0, 1])
            S = np.zeros((N + 1, N))
            for j in range(N):
                S[j + 1] = A[j] * S[j]
                S[j + 1, j] += B[j]
            H = S[:N].T @ S[:N] + uu * np.eye(N) + S[N:].T @ S[N:]  # ℓ_ss = 1, ℓ_N = ½s²
            np.testing.assert_allclose(d[:, 0], -np.linalg.solve(H, g[:, 0]), rtol=1e-12)


@pytest.mark.parametrize("solver", ["riccati", "reference"])
def test_a_stalled_end_above_tolerance_is_reported_as_stalled(solver):
    """gtol = 0 cannot be met in floating point: the iteration goes on until the Armijo search
    finds no decrease at Ĵ's round-off floor, and ends STALLED — not CONVERGED, not MAX_ITER —
    before its budget, reporting the (projected) gradient norm it stopped at (> 0 = gtol, above
    the tolerance) and that norm's history up to there."""
    p, ctx = vdp(10), vdp_ctx(10)
    s = (RiccatiNewton if solver == "riccati" else ReferenceNLP)(gtol=0.0, max_iter=200)
    _, rep = eqx.filter_jit(lambda s, p, c, z: s.solve(p, c, z))(s, p, ctx, start(p, 50.0))
    it = int(rep.iterations)
    assert int(rep.status) == STALLED and it < 200
    history = np.asarray(rep.grad_norm_history)
    assert np.all(np.isfinite(history[: it + 1])) and np.all(np.isnan(history[it + 1 :]))
    assert history[it] > 0.0 and float(rep.grad_norm) > 0.0
    # where it stalled, a reachable tolerance (1e-8) would have stopped: the round-off floor
    assert history[it] <= 1e-8
