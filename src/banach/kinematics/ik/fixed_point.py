"""The fixed point transformation (FPT) solvers of thesis Chapter 4: Csanádi's Jᵀ form (3.11),
(4.6), the adaptive form with abstract rotations (4.3), (4.4)–(4.5), (4.11), and the
Jacobian-free σ form (3.12) of §4.4–4.5.

Sign rule (thesis §2.3, (2.12)): near the solution the Jᵀ-form error maps by I + φ'(ξ*)·A·JᵀJ with
JᵀJ positive semi-definite, so choose A·φ'(ξ*) < 0 and |A| < 2/(|φ'(ξ*)|·λ_max(JᵀJ));
:func:`suggest_A` picks A = −1/(φ'(ξ*)·λ_max).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._checks import as_f64, check, checker, nonzero, positive
from ...fpt import (
    Phi,
    abstract_rotation,
    augment,
    dineva_jt_step,
    dineva_step,
    phi_atanh,
    phi_linear,
    rotate,
    sigma_rule,
)
from ...fpt import safe_norm as _norm
from ...solve import AbstractFixedPointIteration
from ..lie import rotation_angle
from .base import DEFAULT_TOL, AbstractIKSolver, tolerance
from .execution import AbstractExecution, default_execution
from .limits import check_bounds, limited, limits_field
from .linalg import all_finite, tree_where
from .problem import check_problem, moved_state, new_point, start_state

__all__ = ["AdaptiveAbstractRotation", "FPTJacobianTranspose", "SigmaJacobianFree", "suggest_A"]

_A = checker(
    "FPT solver", "A", nonzero, "a finite number != 0 (A·φ'(ξ*) < 0 converges)", convert=as_f64
)


def suggest_A(J, phi: Phi = phi_linear, fraction: float = 1.0):
    """A for the Jᵀ-form FPT from the largest eigenvalue of JᵀJ (thesis (3.11), §4.2;
    docs/decisions.md, "ik-8axis: A from suggest_A at q_ini, φ_atanh").

        A = −fraction / (φ'(ξ*) · λ_max(JᵀJ)),    λ_max(JᵀJ) = σ_max(J)²

    Near the solution the Jᵀ-form error maps by I + φ'(ξ*)·A·JᵀJ, whose eigenvalues
    1 − fraction·λ_i/λ_max lie in (−1, 1) for 0 < fraction < 2 (convergence along every
    non-null direction; null directions stagnate). ``fraction = 1`` (the default) removes the
    stiffest mode in one step and leaves the asymptotic rate 1 − λ_min/λ_max = 1 − σ_min²/σ_max²;
    the rate-optimal constant would be fraction = 2λ_max/(λ_max + λ_min), which needs σ_min
    and is fragile near singularities. λ_max changes along a path: take J at a representative
    (or the stiffest expected) configuration, or keep fraction well below 2.

    Args:
        J: a Jacobian (m × n) at a representative configuration.
        phi: the map φ whose slope φ'(ξ*) the step uses.
        fraction: in (0, 2); checked when concrete.

    Returns:
        A (a scalar array), with the sign that makes A·φ'(ξ*) < 0.
    """
    check(
        "suggest_A",
        "fraction",
        fraction,
        lambda v: (v > 0) & (v < 2),
        "a number in (0, 2) (a convergent A)",
    )
    J = jnp.asarray(J)
    lam_max = jnp.linalg.norm(J, ord=2) ** 2
    return -fraction / (phi.slope * lam_max)


def _plain_move(problem, state, q):
    """The state moved to q: q, its pose, the residual; the rest kept. (The caller projects q
    onto the joint limits first where its ``limits`` say so.)"""
    return new_point(
        problem,
        eqx.tree_at(lambda s: (s.q, s.x), state, (q, problem.kinematics.pose(q))),
        state.aux,
    )


class FPTJacobianTranspose(AbstractIKSolver, AbstractFixedPointIteration):
    """Csanádi's inversion-free FPT in the Jᵀ form (thesis (3.11), (4.6)).

        h = Jᵀ(q)·(f(q) − x_target),   q ← q + [φ(A‖h‖ + ξ*) − ξ*]·h/‖h‖   (``dineva_jt_step``)

    Near a regular solution the error contracts linearly at the rate max_i |1 + A·φ'(ξ*)·λ_i|
    over the eigenvalues λ_i of JᵀJ, i.e. 1 − |A|·φ'·σ_min² when the slow mode dominates
    (A·φ' < 0, |A| < 2/(φ'·λ_max); see :func:`suggest_A`). Zero eigenvalues (singularities,
    redundancy) give stagnation along their directions, never large steps: with ``phi_atanh`` every
    inner step is bounded by ≈ 0.81 in norm whatever J does. With an approximate model Jacobian J̌
    the error maps by I + A·φ'·J̌ᵀJ, which still converges while the eigenvalues of J̌ᵀJ keep
    positive real parts (small mismatch). Csanádi's analysis of this form: on the 2-DoF arm L1 = L2
    = 1 with φ_atanh, A = −3 does not converge (λ_max(JᵀJ) up to 4 puts 1 + Aφ'λ below −1).

    A fixed-point iteration (:class:`banach.solve.AbstractFixedPointIteration`): ``map`` is the
    Dineva step from the state's q (the Jacobian at q, the pose already in the state),
    ``restart`` evaluates the pose at the new q. So ``banach.solve.Anderson`` accelerates it::

        problem = IKProblem(kinematics, x_target)
        q, report = iterate(Anderson(FPTJacobianTranspose(A, tol=1e-8)), problem, q0, q0, max_steps=1000)

    ``limits="clip"`` (default ``"none"``): the map is P∘G, P the projection onto the joint limits
    (:mod:`banach.kinematics.ik.limits`) — a fixed point of P∘G inside the box is one of G —, and
    the start and every point ``restart`` receives (an Anderson mix may leave the box) are
    projected too.
    """  # noqa: E501

    A: jax.Array = eqx.field(converter=_A, default=-1.0)
    phi: Phi = phi_atanh
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("FPTJacobianTranspose")

    def check(self, problem, q0):
        n, m = check_problem("FPTJacobianTranspose", problem.kinematics, q0, problem.target, True)
        check_bounds("FPTJacobianTranspose", self.limits, problem.kinematics, n)
        return n, m

    def init(self, problem, ctx, q0):
        q0 = limited(self, problem, q0)
        return start_state(problem, q0, problem.kinematics.pose(q0), (), check_aux=False)

    def map(self, problem, ctx, state):
        """G(q) = q + [φ(A‖h‖ + ξ*) − ξ*]·h/‖h‖, h = J(q)ᵀ(f(q) − x_target) (P∘G with
        ``limits="clip"``)."""
        return limited(
            self,
            problem,
            dineva_jt_step(
                state.q,
                state.x - problem.target,
                problem.kinematics.jacobian(state.q),
                self.A,
                self.phi,
            ),
        )

    def point(self, state):
        return state.q

    def restart(self, problem, ctx, state, z):
        z = limited(self, problem, z)
        return moved_state(problem, state, z, problem.kinematics.pose(z), (), checked=False)

    def retarget(self, problem, state):
        return new_point(problem, state, ())

    def move_to(self, problem, state, q):
        return _plain_move(problem, state, limited(self, problem, q))

    def finish(self, problem, ctx, state):
        return state

    def diagnostics(self, state):
        return {}


def _weights(name, n_name):
    def convert(w):
        if w is None:
            return None
        w = check(
            "AdaptiveAbstractRotation", name, w, lambda v: (v > 0) & (v <= 1), "weights in (0, 1]"
        )
        w = as_f64(w)
        if w.ndim != 1:
            raise ValueError(
                f"AdaptiveAbstractRotation: {name} has shape {w.shape}: must be the 1-D diagonal "
                f"of the weight matrix ({n_name} entries)"
            )
        return w

    return convert


class _Rotation(eqx.Module):
    """The adaptive solver's part of the state: the accumulated rotation 𝒩 ∈ O(n + 1) and the
    sum of the angles λ_a·ξ applied at the current point."""

    N: jax.Array
    xi: jax.Array


class AdaptiveAbstractRotation(AbstractIKSolver):
    """Adaptive FPT with an approximate Jacobian and abstract rotations ((4.3), (4.11)).

    **This is our reconstruction** (the thesis leaves it open; docs/decisions.md): the thesis
    gives the equation W·𝒩(n+1)·J̌ᵀ·F·x^N = W·𝒩(n+1)·J̌ᵀ·F·f(q), the primitive (4.4)–(4.5) and
    R_a = 100, λ_a = 5e-4, but not what the rotation acts on. What we built:

    *The step.* With J̌ = ``kinematics.jacobian(q)`` (the model) and f = ``kinematics.pose`` (the
    exact arm), g = J̌ᵀ·F·(f(q) − x_target) and

        h = W·T_𝒩(g),    q ← dineva_step(q, h, A, φ),

    where 𝒩 ∈ O(n + 1) is the accumulated stabilizing rotation (𝒩(0) = I) and T_𝒩 applies it
    through the abstract augmentation *on the unit layer*:

        T_𝒩(v) = ‖v‖ · first_n(𝒩 · augment(v/‖v‖, R_a)),    T_𝒩(0) = 0.

    T_𝒩 is positively homogeneous (T_𝒩(αv) = α·T_𝒩(v), α ≥ 0), T_I(v) = v, and T_𝒩(v) = 0 only
    for v = 0 (𝒩 is invertible and the buffer component of the unit layer is fixed): so the fixed
    points are exactly those of the plain Jᵀ iteration, J̌ᵀF(f(q) − x_target) = 0, whatever 𝒩 has
    learned. (Applying 𝒩 to augment(g, R_a) itself, with g in its own units and R_a = 100 ≫ ‖g‖,
    would add a constant offset ≈ R_a·𝒩₁₂ and move the fixed point away from the solution; and
    vectors of arbitrary units make R_a meaningless. On the unit layer R_a is dimensionless: it is
    measured in units of the vectors it holds, which must have norm ≤ 1 < R_a.)

    *The learning.* After the step Δq_n = q_{n+1} − q_n the pose change Δx_n = f(q_{n+1}) − f(q_n)
    is observed and mapped into the space of g, b_raw = J̌ᵀ·F·Δx_n (≈ J̌ᵀFJ·Δq_n with the true J),
    while the model predicts a_raw = J̌ᵀ·F·J̌·Δq_n — the direction of Δq_n mapped by the model's
    positive semi-definite normal matrix, which is the scaling that makes a_raw = b_raw (to second
    order in Δq_n) when the model is exact. In units of ‖b_raw‖:

        b = T_𝒩(b_raw)/‖b_raw‖ = first_n(𝒩·augment(b̂_raw)),
        a = a_raw/‖b_raw‖   (norm capped at 0.9·R_a),

    (e_a, e_b, ξ_n) = ``abstract_rotation(a, b, R_a)`` takes augment(b) — i.e. 𝒩·augment(b̂_raw),
    the observed change as the current rotation sees it — onto augment(a), and

        𝒩(n+1) = O_n(λ_a·ξ_n)·𝒩(n)

    moves it a fraction λ_a of the way. With λ_a = 1 the corrected observation of the step just
    taken equals the model's prediction: T_𝒩(n+1)(b_raw) = a_raw. The aim (thesis §4.2:
    "convergence is needed only for the initial direction"): in the corrected coordinates
    ĝ = T_𝒩(g) the observed error dynamics become the model's, ĝ ← (I + A·φ'·J̌ᵀFJ̌W)·ĝ along the
    directions that occur, which contract for A·φ' < 0 even when J̌ᵀFJ has eigenvalues with negative
    real parts (where the plain iteration fails). A step whose measured change is at round-off
    (‖Δx_n‖ ≤ 1e-12·(1 + ‖f(q_n)‖)) teaches nothing and leaves 𝒩 unchanged.

    *Properties.* λ_a = 0 is exactly the plain (weighted) FPT-Jᵀ with J̌. With the exact Jacobian
    b_raw − a_raw = O(‖Δq‖²) comes only from the curvature of f over the step, so the normalised
    ξ_n is O(‖Δq_n‖) and 𝒩 learns little (and whatever it learns cannot move the fixed point).
    𝒩 carries over from point to point of a trajectory (it is the learned model correction).
    With a large R_a the unit layer sits near the pole of the R_a-sphere and each rotation mostly
    shifts the unit vectors (T_𝒩(v) ≈ v + λ_a‖v‖(a − b), accumulated): a non-odd bias that can
    drift over thousands of steps; R_a of a few units gives rotations within ℝⁿ. The thesis's
    R_a = 100, λ_a = 5e-4 are the defaults. Measured (tests/kinematics/test_ik.py,
    docs/decisions.md): where J̌ᵀJ has eigenvalues with negative real parts
    and the plain iteration fails, R_a = 3, λ_a = 1 converges (planar 2-DoF, 80°/60° offsets:
    0 → 24 of 24 targets); the thesis values change nothing there, and on a 12-row arm at a
    large mismatch they do harm (0.85 → 0.19 success), while R_a = 3, λ_a = 1 stays close to
    plain (0.82).

    Args:
        A, phi: the Dineva step (A·φ'(ξ*) < 0; see :func:`suggest_A` with J̌).
        R_a: abstract radius, in units of the unit layer; must exceed 1.
        lam_a: the fraction λ_a of each learned rotation that is applied.
        F: diagonal of 𝓕 (m,), 0 < F_ii ≤ 1, or None for I (pose rows against position rows).
        W: diagonal of 𝓦 (n,), 0 < W_ii ≤ 1, or None for I (joint activity).
        limits: ``"clip"`` projects the start and every step's q onto the joint limits
            (:mod:`banach.kinematics.ik.limits`); the rotation learns from the projected step,
            the one the arm made. Default ``"none"``.
    """

    A: jax.Array = eqx.field(converter=_A, default=-1.0)
    phi: Phi = phi_atanh
    R_a: jax.Array = eqx.field(
        converter=checker(
            "AdaptiveAbstractRotation",
            "R_a",
            lambda v: v > 1.0,
            "a number > 1 (larger than the unit vectors it holds)",
            convert=as_f64,
        ),
        default=100.0,
    )
    lam_a: jax.Array = eqx.field(converter=as_f64, default=5e-4)
    F: jax.Array | None = eqx.field(converter=_weights("F", "m"), default=None)
    W: jax.Array | None = eqx.field(converter=_weights("W", "n"), default=None)
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("AdaptiveAbstractRotation")

    def check(self, problem, q0):
        n, m = check_problem(
            "AdaptiveAbstractRotation", problem.kinematics, q0, problem.target, True
        )
        check_bounds("AdaptiveAbstractRotation", self.limits, problem.kinematics, n)
        if self.F is not None and jnp.shape(self.F) != (m,):
            raise ValueError(
                f"AdaptiveAbstractRotation: F has shape {jnp.shape(self.F)}: must hold the {m} "
                "diagonal weights of the output rows"
            )
        if self.W is not None and jnp.shape(self.W) != (n,):
            raise ValueError(
                f"AdaptiveAbstractRotation: W has shape {jnp.shape(self.W)}: must hold the {n} "
                "diagonal weights of the joints"
            )
        return n, m

    def _T(self, N, v):
        """T_𝒩(v) = ‖v‖·first_n(𝒩·augment(v/‖v‖, R_a)); 0 at v = 0."""
        nv = _norm(v)
        pos = nv > 0
        unit = v / jnp.where(pos, nv, 1.0)
        w = (N @ augment(unit, self.R_a))[:-1]
        return jnp.where(pos, nv, 0.0) * w

    def init(self, problem, ctx, q0):
        q0 = limited(self, problem, q0)
        n = q0.shape[0]
        aux = _Rotation(jnp.eye(n + 1, dtype=q0.dtype), jnp.zeros((), q0.dtype))
        return start_state(problem, q0, problem.kinematics.pose(q0), aux, check_aux=False)

    def retarget(self, problem, state):
        return new_point(problem, state, _Rotation(state.aux.N, jnp.zeros((), state.q.dtype)))

    def move_to(self, problem, state, q):
        return _plain_move(problem, state, limited(self, problem, q))

    def finish(self, problem, ctx, state):
        return state

    def diagnostics(self, state):
        return {"xi": state.aux.xi, "rotation": rotation_angle(state.aux.N)}

    def step(self, problem, ctx, state):
        N = state.aux.N
        m = state.x.shape[0]
        n = state.q.shape[0]
        F = jnp.ones(m, state.x.dtype) if self.F is None else jnp.asarray(self.F, state.x.dtype)
        W = jnp.ones(n, state.q.dtype) if self.W is None else jnp.asarray(self.W, state.q.dtype)
        Jm = problem.kinematics.jacobian(state.q)
        JtF = Jm.T * F  # J̌ᵀ·F (n, m)
        g = JtF @ (state.x - problem.target)
        h = W * self._T(N, g)
        q = limited(self, problem, dineva_step(state.q, h, self.A, self.phi))
        x = problem.kinematics.pose(q)
        dq, dx = q - state.q, x - state.x  # the step taken (projected): what the model learns
        b_raw = JtF @ dx
        a_raw = JtF @ (Jm @ dq)
        nb = _norm(b_raw)
        learn = (_norm(dx) > 1e-12 * (1.0 + _norm(state.x))) & (nb > 0)
        s = 1.0 / jnp.where(nb > 0, nb, 1.0)
        b = (N @ augment(b_raw * s, self.R_a))[:-1]
        a = a_raw * s
        na = _norm(a)
        cap = 0.9 * self.R_a
        a = a * jnp.where(na > cap, cap / jnp.where(na > 0, na, 1.0), 1.0)
        e_a, e_b, xi = abstract_rotation(a, b, self.R_a)
        angle = jnp.where(learn, self.lam_a * xi, 0.0)
        # O_n(λ_a ξ_n)·𝒩 column by column (``rotate``: O is never formed)
        N_new = jax.vmap(lambda col: rotate(e_a, e_b, angle, col), in_axes=1, out_axes=1)(N)
        return moved_state(
            problem, state, q, x, _Rotation(N_new, state.aux.xi + angle), checked=False
        )


_SMOOTHING = ("per_point", "per_step", None)


class _Sigma(eqx.Module):
    """The σ solver's part of the state: the σ of the next step, the σ of the last step taken
    and the flips of σ counted at the current point."""

    sigma: jax.Array
    last_used: jax.Array
    flips: jax.Array


class SigmaJacobianFree(AbstractIKSolver):
    """Jacobian-free FPT with σ switching (thesis (3.12), §4.4–4.5).

        h_i = σ_i·(f(q_i) − x_target),   q_{i+1} = dineva_step(q_i, h_i, A, φ),
        σ_{i+1} = +1 if (q_{i+1} − q_i)ᵀ(f(q_{i+1}) − f(q_i)) ≥ 0 else −1   (``sigma_rule``)

    For square tasks only (dim q = dim x, e.g. the 2-DoF arm's planar position): ``check`` raises
    a ``ValueError`` naming both dimensions otherwise. No Jacobian is used (``Functions(f)``,
    without ``jac``, will do). σ resets to +1 at every trajectory point (a decision,
    docs/decisions.md). With φ_atanh every inner step has norm < 0.81 (the step factor is bounded to
    ≈ (−0.81, 0.29)).

    Joint-step smoothing (§4.4): Δq ← Δq_max·tanh(Δq/Δq_max) per component, Δq_max = ``dq_max``
    (8e-3 rad). ``smoothing='per_point'`` (default) applies it to the increment of a trajectory
    point, q_s = q_{s−1} + Δq_max·tanh((q_end − q_{s−1})/Δq_max) — the "joint speed" between grid
    points, so |q_s − q_{s−1}| < Δq_max for every joint — after the inner iterations;
    ``'per_step'`` applies it to every inner step instead (then the point's increment is bounded
    by n_iter·Δq_max); None: no smoothing. :meth:`solve` is one trajectory point, so with
    per-point smoothing a single solve also moves each joint by less than Δq_max (use
    ``smoothing=None`` for a free single-pose solve). σ changes are counted in the sequence of σ
    actually used by the point's steps (as :func:`banach.fpt.sigma_iterate` does).

    ``limits="clip"`` (default ``"none"``): the start and every inner step's q are projected onto
    the joint limits (:mod:`banach.kinematics.ik.limits`) before the pose is evaluated, so σ is
    judged on the step actually taken; per-point smoothing then moves each joint between two
    points of the box and stays in it. The projected σ step is no descent step: it reaches a
    solution on the boundary's side for a large enough |A| and can stall on the boundary for a
    small one (tests/kinematics/test_ik_limits.py).
    """

    A: jax.Array = eqx.field(converter=_A, default=-3.0)
    phi: Phi = phi_atanh
    dq_max: jax.Array = eqx.field(
        converter=checker("SigmaJacobianFree", "dq_max", positive, "a number > 0", convert=as_f64),
        default=8e-3,
    )
    smoothing: str | None = eqx.field(static=True, default="per_point")
    tol: jax.Array = eqx.field(converter=tolerance, default=DEFAULT_TOL, kw_only=True)
    execution: AbstractExecution = eqx.field(default_factory=default_execution, kw_only=True)
    limits: str = limits_field("SigmaJacobianFree")

    def __check_init__(self):
        if self.smoothing not in _SMOOTHING:
            raise ValueError(
                f"SigmaJacobianFree: smoothing={self.smoothing!r}: must be one of "
                f"{', '.join(map(repr, _SMOOTHING))}"
            )

    def check(self, problem, q0):
        n, m = check_problem("SigmaJacobianFree", problem.kinematics, q0, problem.target, False)
        if n != m:
            raise ValueError(
                f"SigmaJacobianFree needs a square task (dim q = dim x): dim q = {n} but "
                f"dim x = {m}; use FPTJacobianTranspose or AdaptiveAbstractRotation instead"
            )
        check_bounds("SigmaJacobianFree", self.limits, problem.kinematics, n)
        return n, m

    def _smooth(self, dq):
        return self.dq_max * jnp.tanh(dq / self.dq_max)

    def _fresh(self, dtype):
        one = jnp.ones((), dtype)
        return _Sigma(one, one, jnp.array(0))

    def init(self, problem, ctx, q0):
        q0 = limited(self, problem, q0)
        return start_state(
            problem, q0, problem.kinematics.pose(q0), self._fresh(q0.dtype), check_aux=False
        )

    def retarget(self, problem, state):
        return new_point(problem, state, self._fresh(state.q.dtype))

    def move_to(self, problem, state, q):
        return _plain_move(problem, state, limited(self, problem, q))

    def diagnostics(self, state):
        return {"sigma_changes": state.aux.flips}

    def step(self, problem, ctx, state):
        sigma, last_used = state.aux.sigma, state.aux.last_used
        q = dineva_step(state.q, sigma * (state.x - problem.target), self.A, self.phi)
        if self.smoothing == "per_step":
            q = state.q + self._smooth(q - state.q)
        q = limited(self, problem, q)
        x = problem.kinematics.pose(q)
        sigma_new = sigma_rule(q - state.q, x - state.x).astype(q.dtype)
        flips = state.aux.flips + (sigma != last_used).astype(state.aux.flips.dtype)
        return moved_state(problem, state, q, x, _Sigma(sigma_new, sigma, flips), checked=False)

    def finish(self, problem, ctx, state):
        """Per-point smoothing (``smoothing='per_point'``): q_s = q_{s−1} + Δq_max·tanh((q_end −
        q_{s−1})/Δq_max) with q_{s−1} = ``ctx``; a smoothed point where the pose is not finite
        is dropped (the point keeps q_end) and flagged ``diverged``."""
        if self.smoothing != "per_point":
            return state
        q = ctx + self._smooth(state.q - ctx)
        x = problem.kinematics.pose(q)
        ok = all_finite(q, x)
        smoothed = eqx.tree_at(lambda s: (s.q, s.x), state, (q, x))
        state = tree_where(ok, smoothed, state)
        return eqx.tree_at(lambda s: s.diverged, state, state.diverged | ~ok)
