"""Solvers for the horizon problem (SPEC §4.3). Every solver has the same interface:
``solver.solve(problem, ctx, z0) -> (z, SolverReport)``.

:class:`ReferenceNLP` is the reference solver that really reaches the optimum (the thesis used
Excel's GRG): *single shooting with a modified Newton method*. The positions are eliminated by
simulating the approximate model, q = shoot(v), so every iterate is feasible, and Newton's
method runs on the reduced objective Ĵ(v) = objective(shoot(v), v) with its exact autodiff
Hessian. A positive definite Hessian is factorised by Cholesky; one that is not (or is nearly
singular) is repaired by taking the absolute values of its eigenvalues (floored at
``rel_floor``·max|eig|), and an Armijo backtracking line search makes
every step descend. At the end the multipliers come from the adjoint equations ∂Φ/∂q = 0, so the
reported ‖∇Φ‖ is the full gradient of the auxiliary function — equal to the reduced gradient
‖∇Ĵ‖ up to round-off, because ∂Φ/∂λ (the constraints) and ∂Φ/∂q vanish there.

Kinks: the cost terms are smooth by construction (:class:`banach.costs.Power` smooths |s| to
√(s² + ε²), so the α = 1 term of the LTI cost has curvature 1/(A²ε) at zero error instead of a
kink); the solver solves that smoothed problem.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .horizon import HorizonContext, HorizonProblem

#: SolverReport.status codes
CONVERGED, MAX_ITER, STALLED, DIVERGED = 0, 1, 2, 3
STATUS_NAMES = {CONVERGED: "converged", MAX_ITER: "max_iter", STALLED: "stalled", DIVERGED: "diverged"}


class SolverReport(NamedTuple):
    """What every horizon solver reports (SPEC §4.3)."""

    iterations: jax.Array
    grad_norm_first: jax.Array  # ‖∇Φ‖ at the start point
    grad_norm: jax.Array  # ‖∇Φ‖ at the end point
    grad_norm_history: jax.Array  # per iteration (max_iter + 1,), NaN after the last
    objective: jax.Array  # cost without the λ terms
    constraint_residual: jax.Array  # max |Δ^k q − Δt^k f̌| (state units)
    status: jax.Array  # CONVERGED | MAX_ITER | STALLED | DIVERGED


def report_point(problem: HorizonProblem, ctx: HorizonContext, z):
    """(‖∇Φ‖, objective, largest constraint residual) at z."""
    return (jnp.linalg.norm(problem.grad(z, ctx)), problem.objective(z, ctx),
            jnp.max(jnp.abs(problem.position_residual(z, ctx))))


def reduced_derivatives(problem: HorizonProblem, ctx: HorizonContext, v):
    """Value, gradient and Hessian of the reduced objective Ĵ(v) = objective(shoot(v), v).

    From the full-space derivatives of Φ (vectorised code, no differentiation through the
    shooting scan): with C = ∂c/∂(q, v) = [C_q C_v], the adjoint multipliers λ = −C_q⁻ᵀ ∂J/∂q,
    the sensitivity S = dq/dv = −C_q⁻¹ C_v and Z = [S; I]:  ∇Ĵ = ∂J/∂v + C_vᵀλ  and
    ∇²Ĵ = Zᵀ ∇²_{(q,v)}Φ(q, v, λ) Z — the exact second-order reduced Hessian.
    """
    a, b, _ = problem.sizes
    q = problem.shoot(v, ctx)
    lam0 = jnp.zeros((problem.horizon, problem.n))
    z = problem.join(q, v, lam0)
    C = jax.jacfwd(lambda zz: jnp.ravel(problem.constraints(zz, ctx)))(z)
    C_q, C_v = C[:, :a], C[:, a:a + b]
    f, g = jax.value_and_grad(problem.objective)(z, ctx)
    # C_q is block lower triangular with a nonsingular diagonal (HorizonProblem.multipliers)
    lam = jax.scipy.linalg.solve_triangular(C_q.T, -g[:a], lower=False)
    z = problem.join(q, v, lam.reshape(lam0.shape))
    H = jax.hessian(problem.lagrangian)(z, ctx)[: a + b, : a + b]
    Z = jnp.concatenate([-jax.scipy.linalg.solve_triangular(C_q, C_v, lower=True), jnp.eye(b)])
    return f, g[a:a + b] + C_v.T @ lam, Z.T @ H @ Z


def sensitivity_derivatives(problem: HorizonProblem, ctx: HorizonContext, v):
    """Value, gradient and exact Hessian of Ĵ(v) = objective(shoot(v), v), differentiating
    through the shooting scan only to first order.

    One reverse pass gives Ĵ, ∇Ĵ and the adjoint multipliers λ = −dĴ/d(residual)
    (:meth:`HorizonProblem.shoot` with a constraint residual); one forward pass with one tangent
    per control gives the sensitivity S = dq/dv. With Z = [S; I] the exact reduced Hessian is
    ∇²Ĵ = Zᵀ ∇²_{(q,v)}Φ(q, v, λ) Z (as in :func:`reduced_derivatives`), computed as the Hessian
    of δv ↦ Φ(q + S δv, v + δv, λ) at 0 — a function without a scan (Φ is vectorised over the
    grid), so the second-order pass never runs through the sequential recursion. Returns
    (f, ∇Ĵ, ∇²Ĵ) with v flattened.
    """
    a, b, _ = problem.sizes
    shape = v.shape
    zero_r = jnp.zeros((problem.horizon, problem.n))

    def reduced(vflat, r):
        vv = vflat.reshape(shape)
        q = problem.shoot(vv, ctx, r)
        return problem.objective(problem.join(q, vv, zero_r), ctx), q

    vflat = v.ravel()
    (f, q), (g, g_r) = jax.value_and_grad(reduced, argnums=(0, 1), has_aux=True)(vflat, zero_r)
    S = jax.jacfwd(lambda w: jnp.ravel(problem.shoot(w.reshape(shape), ctx)))(vflat)  # (a, b)
    z = problem.join(q, vflat, -g_r)
    zeros_lam = jnp.zeros(a)

    def phi(dv):
        return problem.lagrangian(z + jnp.concatenate([S @ dv, dv, zeros_lam]), ctx)

    return f, g, jax.hessian(phi)(jnp.zeros(b))


#: how :class:`ReferenceNLP` computes ∇Ĵ and ∇²Ĵ (its ``derivatives``, besides an object)
_DERIVATIVES = ("adjoint", "shooting", "sensitivity")
#: what :class:`ReferenceNLP` replaces a Hessian that Cholesky rejects by (its ``repair``)
_REPAIRS = ("eigh", "shift")


class ReferenceNLP(eqx.Module):
    """Single shooting + eigenvalue-modified Newton with Armijo backtracking.

    Stops when ‖∇Ĵ(v)‖ ≤ ``gtol`` (converged), when no step along the Newton direction lowers Ĵ
    any more (stalled: Ĵ has reached its round-off floor, ≈ 1e-16·|Ĵ| — the attainable optimum
    in float64, which for large objectives can leave ‖∇Ĵ‖ above an absolute ``gtol``), after ``max_iter`` iterations,
    or when a non-finite value appears (diverged). With ``stall_rtol`` > 0 (default 0: off) it
    also stops as stalled, without searching, when the Newton decrement on the free variables,
    −Σ_free g_i d_i = g_Fᵀ H_F⁻¹ g_F (twice the decrease the repaired quadratic model predicts),
    is ≤ ``stall_rtol``·|Ĵ|: no step in the free variables can then gain more than a few ulps of
    Ĵ, so ``stall_rtol`` ≈ 1e-15 saves the last iterations and the futile ``max_halvings``
    evaluations at the floor. (The decrease of the *projected* step, −∇Ĵᵀ(P(v + d) − v), is not
    a safe test: a free variable at a bound whose Newton step points outwards is clipped, the
    projected step can then be no descent at all, and T1DM `scenario2-long` stopped far from
    its optimum with it.) With ``halving_rtol`` > 0 (default 0: off) the Armijo search also
    gives up (a failed search: stalled) once the step length s has shrunk so far that the gain the
    quadratic model predicts for it, s·g_Fᵀ H_F⁻¹ g_F, is ≤ ``halving_rtol``·|Ĵ|: a step that
    can gain only a few ulps of Ĵ is not searched for through the remaining ``max_halvings``.
    That matters under ``vmap``, where one problem's futile search at the floor makes the whole
    batch evaluate Ĵ 40 more times (T1DM cohort: see ``T1dmRhc._loop``).

    ``derivatives`` chooses how ∇Ĵ and ∇²Ĵ are computed: ``"adjoint"`` (default) assembles them
    from the full-space derivatives of Φ (:func:`reduced_derivatives`: dense in the N·n
    positions, cheap to compile); ``"shooting"`` differentiates Ĵ through the shooting scan
    (forward-over-reverse, cost ∝ N_u·N·n instead of (N·n)³) — the choice for long horizons of
    many-state plants (T1DM: 7 states × 180 steps); ``"sensitivity"`` differentiates the scan to
    first order only (:func:`sensitivity_derivatives`: adjoint multipliers from one reverse pass,
    dq/dv from one forward pass, then the Hessian of the scan-free Φ along Z = [dq/dv; I]) —
    the same exact Hessian, faster for short horizons (T1DM 10 steps: 1.09 → 0.93 ms per
    horizon), slower for long ones (180 steps: 8.5 → 9.8 ms). ``derivatives`` may also be a
    problem-specific object with ``value(problem, ctx, v)`` (Ĵ, for the line search) and
    ``value_grad_hessian(problem, ctx, v)`` ((Ĵ, ∇Ĵ, ∇²Ĵ)), v flattened — e.g. derivatives that
    exploit the plant's structure (:class:`banach.experiments.t1dm_rhc.T1dmShooting`); it must
    give the same Ĵ and its exact derivatives, so the iteration is the same.

    ``repair`` chooses what a Hessian that Cholesky rejects is replaced by: ``"eigh"`` (default)
    the eigenvalue modification above; ``"shift"`` H + τI with the Gershgorin bound
    τ = max(0, max_i(Σ_{j≠i}|H_ij| − H_ii)) + ``rel_floor``·max_i|H_ii| (diagonally dominant, so
    positive definite; Nocedal & Wright §3.4, "adding a multiple of the identity"), factorised by
    a second Cholesky. Both make every step a descent direction and leave the optimum alone; they
    differ only on the iterations whose Hessian is indefinite. Under ``vmap`` (a batch of
    problems) the two branches of the test both run for every problem, so ``"eigh"`` costs a
    batched ``eigh`` per iteration (T1DM cohort, 18 × 18: 28–37 µs per patient against ≈ 3 µs
    for a Cholesky and its solve, measured at 50 and 100 patients); ``"shift"`` costs a second
    Cholesky.

    ``lower``/``upper`` (data, default ∓∞) box the control variables v (use them with the
    identity control map for bounded inputs): the iteration is then Bertsekas's *projected
    Newton* method — the variables at a bound whose gradient points outwards form the active
    set, the Newton step acts on the others, the Armijo search runs along the projection
    P(v + s·d), and "converged" means a projected gradient ‖P(v − ∇Ĵ) − v‖ ≤ ``gtol``. With
    infinite bounds the active set is empty and this is the plain method above.

    ``multipliers`` (default True): return the solution with its adjoint multipliers and report
    the full ‖∇Φ‖ there (:meth:`HorizonProblem.feasible_point`: a dense Jacobian of the
    constraints and a triangular solve, O((N·n)²)). False returns λ = 0 and reports the
    (projected) reduced gradient ‖∇Ĵ‖ — the same number at a feasible point up to round-off —
    for loops that use only the positions and controls (T1DM: 35 → 13 ms per 180-step horizon).
    """

    max_iter: int = eqx.field(static=True, default=50)
    gtol: float = eqx.field(static=True, default=1e-10)
    rel_floor: float = eqx.field(static=True, default=1e-12)
    max_halvings: int = eqx.field(static=True, default=40)
    stall_rtol: float = eqx.field(static=True, default=0.0)
    halving_rtol: float = eqx.field(static=True, default=0.0)
    derivatives: object = eqx.field(static=True, default="adjoint")
    multipliers: bool = eqx.field(static=True, default=True)
    repair: str = eqx.field(static=True, default="eigh")
    lower: jax.Array = eqx.field(converter=lambda a: jnp.asarray(a, dtype=jnp.float64), default=-jnp.inf)
    upper: jax.Array = eqx.field(converter=lambda a: jnp.asarray(a, dtype=jnp.float64), default=jnp.inf)

    def __check_init__(self):
        custom = all(callable(getattr(self.derivatives, a, None)) for a in ("value", "value_grad_hessian"))
        if not custom and self.derivatives not in _DERIVATIVES:
            allowed = ", ".join(map(repr, _DERIVATIVES))
            raise ValueError(f"derivatives={self.derivatives!r}: must be one of {allowed}, or an object "
                             "with value(problem, ctx, v) and value_grad_hessian(problem, ctx, v)")
        if self.repair not in _REPAIRS:
            raise ValueError(f"repair={self.repair!r}: must be one of {', '.join(map(repr, _REPAIRS))}")

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        _, v0, _ = problem.split(z0)
        shape = v0.shape

        custom = not isinstance(self.derivatives, str)

        def reduced(vflat):
            if custom:
                return self.derivatives.value(problem, ctx, vflat)
            v = vflat.reshape(shape)
            z = problem.join(problem.shoot(v, ctx), v, jnp.zeros((problem.horizon, problem.n)))
            return problem.objective(z, ctx)

        def derivatives(vflat):
            if custom:
                return self.derivatives.value_grad_hessian(problem, ctx, vflat)
            if self.derivatives == "shooting":
                f, g = jax.value_and_grad(reduced)(vflat)
                return f, g, jax.hessian(reduced)(vflat)
            if self.derivatives == "sensitivity":
                return sensitivity_derivatives(problem, ctx, vflat.reshape(shape))
            return reduced_derivatives(problem, ctx, vflat.reshape(shape))

        def modified_newton(g, H):
            if self.repair == "shift":
                diag = jnp.diag(H)
                radius = jnp.sum(jnp.abs(H), axis=1) - jnp.abs(diag)
                tau = jnp.maximum(jnp.max(radius - diag), 0.0) + self.rel_floor * jnp.max(jnp.abs(diag)) + 1e-300
                L = jnp.linalg.cholesky(H + tau * jnp.eye(g.size))
                return -jax.scipy.linalg.cho_solve((L, True), g)
            w, Q = jnp.linalg.eigh(H)
            a = jnp.abs(w)
            a = jnp.maximum(a, self.rel_floor * jnp.max(a) + 1e-300)
            return -Q @ ((Q.T @ g) / a)

        lo = jnp.broadcast_to(self.lower, shape).ravel()
        hi = jnp.broadcast_to(self.upper, shape).ravel()

        def project(v):
            return jnp.clip(v, lo, hi)

        def projected_gradient_norm(v, g):
            return jnp.linalg.norm(project(v - g) - v)

        def active_set(v, g):
            return ((v <= lo) & (g > 0)) | ((v >= hi) & (g < 0))

        def newton_direction(v, g, H):
            # projected Newton: the active bounds leave the Newton system (identity rows), so
            # their step is −g (pointing outwards, undone by the projection)
            active = active_set(v, g)
            both = active[:, None] | active[None, :]
            H = jnp.where(both, jnp.where(jnp.eye(g.size, dtype=bool), 1.0, 0.0), H)
            # Cholesky when H is positive definite (the usual case, ~10x cheaper than eigh)
            L = jnp.linalg.cholesky(H)
            pd = jnp.all(jnp.isfinite(L)) & (jnp.min(jnp.diag(L)) > jnp.sqrt(self.rel_floor) * jnp.max(jnp.diag(L)))
            return jax.lax.cond(pd, lambda: -jax.scipy.linalg.cho_solve((L, True), g),
                                lambda: modified_newton(g, H))

        def line_search(v, f, g, d):
            def armijo(s, f_new):
                return f_new <= f + 1e-4 * (g @ (project(v + s * d) - v))

            if self.halving_rtol > 0:  # the full step's predicted gain, and the floor it is held to
                gain, floor = decrement(v, g, d), self.halving_rtol * jnp.abs(f)

            def cond(c):
                s, f_new, k = c
                go = jnp.logical_and(k < self.max_halvings, ~armijo(s, f_new))
                if self.halving_rtol > 0:  # the step's predicted gain is at Ĵ's round-off floor
                    go = go & (s * gain > floor)
                return go

            def body(c):
                s, _, k = c
                s = s / 2
                return s, reduced(project(v + s * d)), k + 1

            s, f_new, k = jax.lax.while_loop(cond, body, (1.0, reduced(project(v + d)), 0))
            return s, f_new, armijo(s, f_new)

        hist0 = jnp.full(self.max_iter + 1, jnp.nan)

        def cond(c):
            return c[5] < 0

        def decrement(v, g, d):
            # the Newton decrement on the free variables, g_Fᵀ H_FF⁻¹ g_F (≥ 0: H is positive
            # definite after the repair)
            return -jnp.sum(jnp.where(active_set(v, g), 0.0, g * d))

        def at_floor(v, f, g, d):
            return decrement(v, g, d) <= self.stall_rtol * jnp.abs(f)

        def body(c):
            v, f, g, d, it, status, hist = c
            s, f_new, ok = line_search(v, f, g, d)
            v_new = jnp.where(ok, project(v + s * d), v)
            f_new, g_new, H_new = derivatives(v_new)
            d_new = newton_direction(v_new, g_new, H_new)
            gn = projected_gradient_norm(v_new, g_new)
            it = it + 1
            hist = hist.at[it].set(gn)
            stalled = ~ok | ~(f_new < f)
            if self.stall_rtol > 0:
                stalled = stalled | at_floor(v_new, f_new, g_new, d_new)
            status = jnp.where(~jnp.isfinite(f_new) | ~jnp.isfinite(gn), DIVERGED,
                     jnp.where(gn <= self.gtol, CONVERGED,
                     jnp.where(stalled, STALLED,
                     jnp.where(it >= self.max_iter, MAX_ITER, -1))))
            return v_new, f_new, g_new, d_new, it, status, hist

        v = project(v0.ravel())
        f, g, H = derivatives(v)
        d = newton_direction(v, g, H)
        gn0 = projected_gradient_norm(v, g)
        floor0 = at_floor(v, f, g, d) if self.stall_rtol > 0 else False
        status0 = jnp.where(~jnp.isfinite(f) | ~jnp.isfinite(gn0), DIVERGED,
                            jnp.where(gn0 <= self.gtol, CONVERGED, jnp.where(floor0, STALLED, -1)))
        hist0 = hist0.at[0].set(gn0)
        v, f, g, d, it, status, hist = jax.lax.while_loop(
            cond, body, (v, f, g, d, jnp.array(0), status0, hist0))
        v = v.reshape(shape)
        if self.multipliers:
            z = problem.feasible_point(v, ctx)
            gn, obj, res = report_point(problem, ctx, z)
        else:  # the shot point with λ = 0; ‖∇Φ‖ reported as the (projected) reduced gradient
            z = problem.join(problem.shoot(v, ctx), v, jnp.zeros((problem.horizon, problem.n)))
            gn, obj = jnp.linalg.norm(project(v.ravel() - g) - v.ravel()), f
            res = jnp.max(jnp.abs(problem.position_residual(z, ctx)))
        # at the (feasible) start point ‖∇Φ‖ with adjoint multipliers equals ‖∇Ĵ(v0)‖
        return z, SolverReport(it, gn0, gn, hist, obj, res, status)
