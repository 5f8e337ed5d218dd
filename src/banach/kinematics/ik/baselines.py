"""The baselines: pseudo-inverse (4.1), damped least squares (4.2) and Levenberg–Marquardt."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._checks import as_f64, checker, positive
from .base import DEFAULT_TOL, AbstractIKSolver, tolerance
from .execution import AbstractExecution, default_execution
from .limits import check_bounds, limits_field
from .limits import limited
from .linalg import all_finite, dls_direction, spd_solve, tree_where
from .problem import (
    IKProblem,
    IKState,
    check_problem,
    moved_state,
    new_point,
    start_state,
)

__all__ = ["DampedLeastSquares", "LevenbergMarquardt", "PseudoInverse"]


class _Plain(AbstractIKSolver):
    """The common part of the solvers whose state is q and its pose alone (``aux = ()``): each
    inner step evaluates the model's Jacobian at q and the pose at the new q. With
    ``limits="clip"`` the start and every new q are projected onto the joint limits."""

    def check(self, problem, q0):
        n, m = check_problem(type(self).__name__, problem.kinematics, q0, problem.target, True)
        check_bounds(type(self).__name__, self.limits, problem.kinematics, n)
        return n, m

    def init(self, problem, ctx, q0):
        q0 = limited(self, problem, q0)
        return start_state(problem, q0, problem.kinematics.pose(q0), (), check_aux=False)

    def retarget(self, problem, state):
        return new_point(problem, state, state.aux)

    def move_to(self, problem, state, q):
        q = limited(self, problem, q)
        return new_point(
            problem,
            eqx.tree_at(lambda s: (s.q, s.x), state, (q, problem.kinematics.pose(q))),
            state.aux,
        )

    def moved(self, problem, state, q):
        """The state after the inner step to q (projected with ``limits="clip"``)."""
        q = limited(self, problem, q)
        return moved_state(problem, state, q, problem.kinematics.pose(q), (), checked=False)

    def finish(self, problem, ctx, state):
        return state

    def diagnostics(self, state):
        return {}


class PseudoInverse(_Plain):
    """Moore–Penrose pseudo-inverse iteration (4.1): q ← q − J⁺·(f(q) − x_target).

    J⁺ is the SVD pseudo-inverse, J = U·diag(s)·Vᵀ, J⁺ = V·diag(1/s_i for s_i > rcond·s_max, else
    0)·Uᵀ. The closed form Jᵀ(JJᵀ)⁻¹ of (4.1) is never used: with the 12-row output JJᵀ (12 × 12)
    has rank ≤ 6 and is always singular. ``rcond = 1e-10`` (relative to s_max) sits well above the
    round-off singular values of the redundant rows (≈ 1e-16·s_max) and below every genuine one
    away from a singularity; near a singularity the step grows like 1/σ_min until σ_min drops
    below rcond·s_max — the classical failure the FPT solvers avoid. Undamped Gauss–Newton:
    quadratic convergence at regular solutions.

    ``limits="clip"``: q ← P(q − J⁺·r), P the projection onto the joint limits
    (:mod:`banach.kinematics.ik.limits`); the start is projected too. Default ``"none"``. The
    projected Gauss–Newton step is no descent step in general: far from a solution the iteration
    can stall at the boundary (use :class:`LevenbergMarquardt`, whose projected steps are judged
    by their decrease).
    """

    rcond: jax.Array = eqx.field(
        converter=checker(
            "PseudoInverse", "rcond", lambda v: v >= 0, "a number >= 0", convert=as_f64
        ),
        default=1e-10,
    )
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("PseudoInverse")

    def step(self, problem, ctx, state):
        J = problem.kinematics.jacobian(state.q)
        U, s, Vt = jnp.linalg.svd(J, full_matrices=False)
        keep = s > self.rcond * s[0]
        s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
        q = state.q - Vt.T @ (s_inv * (U.T @ (state.x - problem.target)))
        return self.moved(problem, state, q)


class DampedLeastSquares(_Plain):
    """Damped least squares (4.2): q ← q − Jᵀ(JJᵀ + μI)⁻¹·(f(q) − x_target), fixed μ > 0.

    Evaluated in the smaller of the two dimensions ((JᵀJ + μI)⁻¹Jᵀ when m ≥ n; the same matrix).
    The fixed point is still f(q) = x_target (Jᵀr = 0), reached linearly with the rate
    μ/(σ_min² + μ); at a singularity the step stays bounded (≤ ‖r‖/(2√μ)). μ is in the units of
    JᵀJ (m² for position rows); default 1e-4.

    ``limits="clip"``: q ← P(q + Δq), P the projection onto the joint limits
    (:mod:`banach.kinematics.ik.limits`); the start is projected too. Default ``"none"``. As
    for :class:`PseudoInverse`, the projected step need not decrease the residual, and the
    iteration can stall at the boundary far from a solution.
    """

    damping: jax.Array = eqx.field(
        converter=checker(
            "DampedLeastSquares", "damping", positive, "a number > 0", convert=as_f64
        ),
        default=1e-4,
    )
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("DampedLeastSquares")

    def step(self, problem, ctx, state):
        J = problem.kinematics.jacobian(state.q)
        q = state.q + dls_direction(J, state.x - problem.target, self.damping)
        return self.moved(problem, state, q)


class _LMData(eqx.Module):
    """LM's part of the state: the damping μ, its growth factor ν and J at q (as the execution
    strategy's row blocks)."""

    mu: jax.Array
    nu: jax.Array
    J: tuple


class LevenbergMarquardt(AbstractIKSolver):
    """DLS with adaptive damping (Levenberg–Marquardt, Nielsen's damping update).

    Each inner iteration is one trial step Δq = −(JᵀJ + μI)⁻¹Jᵀr (Levenberg's μI, not
    Marquardt's μ·diag(JᵀJ): diag(JᵀJ) vanishes at some singular poses, and μI keeps the step
    invariant under rotations of the joint space). The gain ratio
    ρ = (‖r‖² − ‖r_new‖²)/(Δqᵀ(μΔq − Jᵀr)) (actual over predicted decrease of ‖r‖², with the
    *measured* residual) decides: ρ > 0 accepts the step and sets
    μ ← μ·max(1/3, 1 − (2ρ − 1)³), ν ← 2; otherwise the step is rejected (q unchanged) and
    μ ← μ·ν, ν ← 2ν (Nielsen 1999; Madsen, Nielsen & Tingleff 2004, §3.2). So the residual of the
    measured arm never increases, also with an approximate Jacobian. Start μ₀ = τ·max
    diag(JᵀJ), τ = ``tau``; μ is kept in [1e-12, 1e12]·max diag(JᵀJ) and ν ≤ 2⁴⁰ (so a long run
    of rejections at the round-off floor stays finite). At a new trajectory point μ carries over
    (warm) and ν resets. A rejected trial counts as an iteration. Pose and Jacobian are evaluated
    together (``kinematics.pose_and_jacobian``) at every trial point.

    A trial is accepted only where q_new, x_new and J_new are finite, and μ, ν stay clipped: a
    finite state stays finite, so the whole state is checked once, at the start.

    ``limits="clip"`` (projected LM; default ``"none"``): the start is projected onto the joint
    limits, and the trial point is q_new = P(q + Δq), P the projection
    (:mod:`banach.kinematics.ik.limits`); the gain ratio uses the predicted decrease of the step
    actually taken, d = q_new − q: pred = ‖r‖² − ‖r + Jd‖² = −2dᵀJᵀr − dᵀJᵀJd (equal to the
    formula above where nothing is clipped). So every iterate lies within the limits and the
    residual still never increases. A step whose projection vanishes (a joint at its limit and
    the step pushing outward) is rejected and μ grows: the step turns towards −Jᵀr, whose
    projection moves the free joints. At a point where the projected gradient vanishes the
    solve stalls (a local solution on the boundary): random restarts
    (:func:`banach.kinematics.ik.solve_with_restarts`) are the remedy.
    """

    tau: jax.Array = eqx.field(
        converter=checker("LevenbergMarquardt", "tau", positive, "a number > 0", convert=as_f64),
        default=1e-3,
    )
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("LevenbergMarquardt")

    def check(self, problem, q0):
        n, m = check_problem("LevenbergMarquardt", problem.kinematics, q0, problem.target, True)
        check_bounds("LevenbergMarquardt", self.limits, problem.kinematics, n)
        return n, m

    def init(self, problem, ctx, q0):
        q0 = limited(self, problem, q0)
        x, J = problem.kinematics.pose_and_jacobian(q0)
        mu = self.tau * jnp.max(jnp.sum(J * J, axis=0))
        return start_state(
            problem,
            q0,
            x,
            _LMData(mu, jnp.asarray(2.0, q0.dtype), self.execution.carry_jacobian(J)),
            check_aux=True,
        )

    def retarget(self, problem, state):
        return new_point(
            problem, state, eqx.tree_at(lambda a: a.nu, state.aux, jnp.asarray(2.0, state.q.dtype))
        )

    def move_to(self, problem, state, q):
        q = limited(self, problem, q)
        x, J = problem.kinematics.pose_and_jacobian(q)
        moved = eqx.tree_at(lambda s: (s.q, s.x), state, (q, x))
        return new_point(
            problem, moved, eqx.tree_at(lambda a: a.J, state.aux, self.execution.carry_jacobian(J))
        )

    def finish(self, problem, ctx, state):
        return state

    def diagnostics(self, state):
        return {}

    def step(self, problem: IKProblem, ctx, state: IKState):
        mu, nu, J = state.aux.mu, state.aux.nu, state.aux.J
        r = state.x - problem.target
        JtJ, g = self.execution.normal_equations(J, r)
        n = state.q.shape[0]
        dq = -spd_solve(JtJ + mu * jnp.eye(n, dtype=r.dtype), g)
        q_new = state.q + dq
        if self.limits != "none":
            q_new = limited(self, problem, q_new)
            dq = q_new - state.q
        x_new, J_new = problem.kinematics.pose_and_jacobian(q_new)
        J_new = self.execution.carry_jacobian(J_new)
        r_new = x_new - problem.target
        actual = jnp.sum(r * r) - jnp.sum(r_new * r_new)
        if self.limits == "none":
            pred = jnp.sum(dq * (mu * dq - g))  # = ‖r‖² − ‖r + JΔq‖² ≥ 0
        else:  # the projected step: no longer the LM equation's solution
            pred = -(2.0 * jnp.sum(dq * g) + dq @ (JtJ @ dq))
        rho = actual / jnp.where(pred > 0, pred, 1.0)
        # ρ > 0 (not NaN, not −inf) needs a finite ``actual``, hence a finite x_new (it holds
        # ‖x_new − x_target‖²), and pred > 0 with ρ > 0 a finite ``pred``, hence a finite Δq:
        # only the new Jacobian needs its own test
        accept = (pred > 0) & (rho > 0) & all_finite(J_new)
        scale = jnp.max(jnp.diagonal(JtJ))
        mu_acc = mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        mu_new = jnp.where(accept, mu_acc, mu * nu)
        mu_new = jnp.clip(mu_new, 1e-12 * scale, 1e12 * scale)
        nu_new = jnp.where(accept, 2.0, jnp.minimum(2.0 * nu, 2.0**40))  # μ hits its cap first
        q, x, J = tree_where(accept, (q_new, x_new, J_new), (state.q, state.x, J))
        return moved_state(problem, state, q, x, _LMData(mu_new, nu_new, J), checked=True)
