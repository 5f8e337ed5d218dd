"""An IK problem, the state of its iteration (and the updates every solver shares: at the start,
at a new trajectory point, after an inner step), its report, and the pose errors.

The problem is the kinematics and the target (:class:`IKProblem`): find q with
``kinematics.pose(q) = target``. The context ``ctx`` of the protocol (:mod:`banach.solve`) is
the joint vector the point started from — the previous point's result on a trajectory —, the
reference of the report's ``joint_step`` and of per-point post-processing.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ...fpt import safe_norm
from ..lie import geodesic_angle
from .kinematics import AbstractKinematics
from .linalg import all_finite, residual_norm, tree_where

__all__ = ["IKProblem", "IKReport", "IKState", "orientation_error", "pose_errors"]


def orientation_error(R_flat, R_target_flat):
    """Geodesic angle between two rotations given by their 9 entries (row-major), in [0, π].

    θ = acos((tr(R_tᵀR) − 1)/2) (thesis §4.2), evaluated by
    :func:`banach.kinematics.lie.geodesic_angle` (atan2 form: full relative precision at small
    angles, where the acos form bottoms out at ≈ 1e-8 rad, and near π; no acos of a number just
    outside [−1, 1] for slightly non-orthogonal measured entries; finite gradient at θ = 0).
    """
    return geodesic_angle(
        jnp.reshape(jnp.asarray(R_target_flat), (3, 3)), jnp.reshape(jnp.asarray(R_flat), (3, 3))
    )


def pose_errors(x, x_target):
    """Default error split ``(position error, orientation error)`` of a measured pose.

    For the 12-row output (9 rotation entries row-major, then 3 position entries; thesis §4.2):
    the position error ‖p − p_t‖ of rows 10–12 and the geodesic angle
    :func:`orientation_error` of rows 1–9. For any other output size: ‖x − x_t‖ and 0 (no
    orientation in the output). The choice is made from the static shape.
    """
    x = jnp.asarray(x)
    x_target = jnp.asarray(x_target)
    if x.shape[-1] == 12:
        return safe_norm(x[9:] - x_target[9:]), orientation_error(x[:9], x_target[:9])
    return safe_norm(x - x_target), jnp.zeros((), x.dtype)


class IKProblem(eqx.Module):
    """Find q with ``kinematics.pose(q) = target``; ``errors(x, target) -> (position error,
    orientation error)`` splits the report's error (default :func:`pose_errors`)."""

    kinematics: AbstractKinematics
    target: jax.Array
    errors: Any = eqx.field(static=True, default=pose_errors)

    def __check_init__(self):
        if not isinstance(self.kinematics, AbstractKinematics):
            raise TypeError(
                f"IKProblem: kinematics={type(self.kinematics).__name__}: must be a kinematics "
                "object "
                "(banach.kinematics.ik.Functions(f, jac), ChainKinematics(chain), or an "
                "AbstractKinematics)"
            )
        if not callable(self.errors):
            raise TypeError(
                f"IKProblem: errors={self.errors!r}: must be a callable (x, target) -> "
                "(position error, orientation error)"
            )


class IKState(eqx.Module):
    """The iterate of an IK solver: the joints q, the pose measured there x, its residual
    ‖x − target‖, the solver's own data ``aux``, the largest inner step of the point so far
    (max-abs and 2-norm) and whether a non-finite value appeared (then q, x are the last finite
    ones)."""

    q: jax.Array
    x: jax.Array
    residual: jax.Array
    aux: Any
    step_max: jax.Array
    step_norm: jax.Array
    diverged: jax.Array


def start_state(problem: IKProblem, q, x, aux, *, check_aux: bool) -> IKState:
    """The state at the start of a solve: ``diverged`` where the pose (with ``check_aux``: the
    whole state) is not finite there."""
    zero = jnp.zeros((), q.dtype)
    bad = ~(all_finite(q, x, aux) if check_aux else all_finite(q, x))
    return IKState(q, x, residual_norm(x, problem.target), aux, zero, zero, bad)


def new_point(problem: IKProblem, state: IKState, aux) -> IKState:
    """``state`` at the start of a new trajectory point: the residual to the new target, the
    inner-step maxima reset, the solver data ``aux``."""
    zero = jnp.zeros((), state.q.dtype)
    return IKState(
        state.q, state.x, residual_norm(state.x, problem.target), aux, zero, zero, state.diverged
    )


def moved_state(problem: IKProblem, state: IKState, q, x, aux, *, checked: bool) -> IKState:
    """The state after an inner step to q (pose x, data aux). ``checked``: the step is known to
    keep the state finite (it rejects non-finite trials itself); otherwise a step to a non-finite
    q, x or aux is rejected — the state stays, ``diverged`` is raised."""
    if checked:
        ok = jnp.array(True)
    else:
        ok = all_finite(q, x, aux)
        q, x, aux = tree_where(ok, (q, x, aux), (state.q, state.x, state.aux))
    d = q - state.q  # finite: a non-finite step is never taken
    return IKState(
        q,
        x,
        residual_norm(x, problem.target),
        aux,
        jnp.maximum(state.step_max, jnp.max(jnp.abs(d))),
        jnp.maximum(state.step_norm, jnp.sqrt(jnp.sum(d * d))),
        state.diverged | ~ok,
    )


class IKReport(eqx.Module):
    """Per trajectory point (a leading axis S in ``track``; scalars in ``solve``).

    ``status`` is the point's :class:`banach.solve.Result` (CONVERGED: residual ≤ tol, MAX_ITER:
    budget used, DIVERGED: a non-finite value, here or at an earlier point); ``diverged`` the
    same flag as a bool.
    """

    q: jax.Array  # joint values after the point
    x: jax.Array  # measured pose at q
    pos_err: jax.Array  # position error (see pose_errors)
    ori_err: jax.Array  # orientation error, geodesic angle [rad] (0 without orientation rows)
    residual: jax.Array  # ‖f(q) − x_target‖ over all rows
    joint_step: jax.Array  # max_i |q_i − q_i(previous point)| (solve: relative to q0)
    inner_step_max: jax.Array  # largest max-abs joint change of one inner iteration
    inner_step_norm_max: jax.Array  # largest 2-norm ‖Δq‖ of one inner iteration
    iterations: jax.Array  # inner iterations used (int)
    status: jax.Array  # banach.solve.Result code (int)
    sigma_changes: jax.Array  # σ flips in the point's inner iterations (σ solver; else 0)
    xi: jax.Array  # sum of the abstract-rotation angles λ_a·ξ_n of the point (adaptive; else 0)
    rotation: jax.Array  # angle of the accumulated 𝒩 after the point (adaptive; else 0)
    diverged: jax.Array  # bool: a non-finite value appeared (here or at an earlier point)


def check_problem(where, kinematics: AbstractKinematics, q0, x_target, needs_jacobian: bool):
    """Shape checks at the boundary (static, so they work under jit). Returns (n, m)."""
    q0 = jnp.asarray(q0)
    if q0.ndim != 1:
        raise ValueError(f"{where}: q0 has shape {q0.shape}: must be a 1-D joint vector")
    n = q0.shape[0]
    x_shape = jax.eval_shape(kinematics.pose, q0).shape
    if len(x_shape) != 1:
        raise ValueError(
            f"{where}: kinematics.pose(q) has shape {x_shape}: must be a 1-D pose vector"
        )
    m = x_shape[0]
    if jnp.shape(x_target)[-1:] != (m,):
        raise ValueError(
            f"{where}: x_target has shape {jnp.shape(x_target)}: must have {m} entries "
            "(the size of kinematics.pose(q))"
        )
    if needs_jacobian:
        if not kinematics.has_jacobian:
            raise ValueError(
                f"{where}: kinematics has no Jacobian (jac=None): this solver needs "
                f"jac(q) -> J of shape ({m}, {n})"
            )
        j_shape = jax.eval_shape(kinematics.jacobian, q0).shape
        if j_shape != (m, n):
            raise ValueError(
                f"{where}: kinematics.jacobian(q) has shape {j_shape}: must be (m, n) = ({m}, {n})"
            )
    return n, m
