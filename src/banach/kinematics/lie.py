"""Rotations and homogeneous matrices of serial chains (thesis §4.2, (4.7)–(4.16)).

Everything here is a pure JAX function of single (unbatched) arguments — ``jax.vmap`` for
batches — jit- and grad-safe, float64 under ``import banach``.

Contents
--------
- so(3): :func:`hat` (the generator G(e) printed before (4.13)) and :func:`vee`.
- SO(3): :func:`rodrigues` O(e, θ) (4.13), :func:`so3_exp` and :func:`so3_log` (rotation
  vectors, safe at 0 and at π), :func:`rotation_angle` and :func:`geodesic_angle` (the
  orientation error acos((tr(R_Nᵀ R) − 1)/2), evaluated without acos),
  :func:`rotation_xyz` (O1(φ1)O2(φ2)O3(φ3) about the workshop axes, Table 4.1).
- SE(3): :func:`homogeneous` H(e, r, q) (4.7), :func:`homogeneous_derivative` dH/dq (4.14),
  :func:`homogeneous_inverse` (4.14), :func:`joint_tangent` dH/dq·H⁻¹ (4.14),
  :func:`transport_tangent` P·T·P⁻¹ (4.16) and :func:`tangent_blocks` (Ω, v).

Convention of a joint (thesis (4.7), (4.14)): the homogeneous matrix of joint i is

    revolute:   H(e, r, q) = [[O(e, q), r], [0ᵀ, 1]]       (rotate about e, then shift by r)
    prismatic:  H(e, r, q) = [[I, r + q·e], [0ᵀ, 1]]

so the rotation axis of joint i passes through the origin of its own frame, which lies at r in
the frame of joint i − 1. All axes and shifts are expressed in the frames of the home position
q = 0, where every frame is parallel to the workshop frame.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..fpt import safe_norm as _safe_norm

__all__ = [
    "JOINT_TYPES",
    "hat",
    "vee",
    "rodrigues",
    "mat3",
    "matvec3",
    "so3_exp",
    "so3_log",
    "rotation_angle",
    "geodesic_angle",
    "rotation_xyz",
    "homogeneous",
    "homogeneous_derivative",
    "homogeneous_inverse",
    "joint_tangent",
    "transport_tangent",
    "tangent_blocks",
]

#: The joint types a chain may hold (``joint_type`` arguments are Python strings, static).
JOINT_TYPES = ("revolute", "prismatic")


def _check_joint_type(joint_type: str) -> None:
    if joint_type not in JOINT_TYPES:
        raise ValueError(f"joint_type must be one of {JOINT_TYPES}, got joint_type={joint_type!r}")


def _check_leading(where: str, name: str, x, shape: tuple) -> None:
    """A static (trace-time, free) check of the leading dimensions of ``x``."""
    if tuple(x.shape[: len(shape)]) != shape:
        raise ValueError(
            f"{where}: {name} has shape {x.shape}: its leading dimensions must be {shape}"
        )


# --------------------------------------------------------------------------------------------
# so(3) and SO(3)
# --------------------------------------------------------------------------------------------


def hat(w):
    """The skew matrix of w: hat(w)·x = w × x (the generator G(e) printed before (4.13)).

    G(e) = e1·[[0,0,0],[0,0,−1],[0,1,0]] + e2·[[0,0,1],[0,0,0],[−1,0,0]]
           + e3·[[0,−1,0],[1,0,0],[0,0,0]].
    """
    w = jnp.asarray(w)
    _check_leading("hat", "w", w, (3,))
    z = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([z, -w[2], w[1]]),
            jnp.stack([w[2], z, -w[0]]),
            jnp.stack([-w[1], w[0], z]),
        ]
    )


def vee(S):
    """The vector of a skew matrix (inverse of :func:`hat`); of a general 3×3 matrix, the vector
    of its skew part (S − Sᵀ)/2."""
    S = jnp.asarray(S)
    _check_leading("vee", "S", S, (3, 3))
    return 0.5 * jnp.stack([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def rodrigues(axis, angle):
    """O(e, θ) = exp(θ·G(e)) = I + sin θ·G + (1 − cos θ)·G², the Rodrigues formula (4.13).

    ``axis`` must be a unit vector (not checked: this runs inside compiled loops). With
    G² = e eᵀ − I (the thesis's matrix [[e1² − 1, e1e2, …]]) it is evaluated as
    cos θ·I + sin θ·G + (1 − cos θ)·e eᵀ, elementwise (no matrix product: on CPU, XLA's small
    dot kernels cost more than the arithmetic), with 1 − cos θ = 2 sin²(θ/2) so that small
    angles keep full relative precision.
    """
    axis = jnp.asarray(axis)
    if axis.shape != (3,):
        raise ValueError(f"rodrigues: axis has shape {axis.shape}: must have shape (3,)")
    v = 2 * jnp.sin(angle / 2) ** 2
    eye = jnp.eye(3, dtype=axis.dtype)
    return (1 - v) * eye + jnp.sin(angle) * hat(axis) + v * (axis[:, None] * axis[None, :])


def mat3(A, B):
    """A·B for 3×3 matrices as a broadcast sum (fuses on CPU, unlike a tiny ``dot``)."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def matvec3(A, x):
    """A·x for a 3×3 matrix as a broadcast sum (see :func:`mat3`)."""
    return jnp.sum(A * x[None, :], axis=1)


def so3_exp(w):
    """exp(hat(w)): the rotation by |w| about w/|w|; identity for w = 0, with finite gradients.

    Uses sin θ/θ and (1 − cos θ)/θ² with their Taylor series below θ = 1e-4 (error < 1e-17).
    """
    w = jnp.asarray(w)
    th = _safe_norm(w)
    small = th < 1e-4
    ts = jnp.where(small, 1.0, th)
    a = jnp.where(small, 1 - th**2 / 6, jnp.sin(ts) / ts)
    b = jnp.where(small, 0.5 - th**2 / 24, 2 * jnp.sin(ts / 2) ** 2 / ts**2)
    W = hat(w)
    return jnp.eye(3, dtype=W.dtype) + a * W + b * mat3(W, W)


def rotation_angle(R):
    """The rotation angle θ ∈ [0, π] of an orthogonal matrix R (k × k), by atan2.

        θ = atan2(‖R − Rᵀ‖_F/(2√2), (tr R − (k − 2))/2)

    For a 3×3 rotation this is atan2(|vee(R)|, (tr R − 1)/2) — equal to acos((tr R − 1)/2)
    for an exact rotation, but accurate to round-off at both ends: acos loses half
    the digits near θ = 0 (acos(1 − θ²/2) is 0 for θ < 1e-8) and near π. In k dimensions it is
    exactly |ξ| for a rotation by ξ in one plane (e.g. one abstract rotation (4.5), where
    tr R = k − 2 + 2 cos ξ and ‖R − Rᵀ‖_F = 2√2·|sin ξ|); for a product of plane rotations it
    is the root-sum-square of the principal angles to first order (used for the accumulated
    stabilizing rotation 𝒩 of the adaptive IK solver, Fig 4.6). Finite gradient at R = I.
    This is the one implementation of an angle of a rotation in banach:
    :func:`geodesic_angle` and the IK reports use it.
    """
    R = jnp.asarray(R)
    k = R.shape[-1]
    s = _safe_norm(R - R.T) / (2.0 * np.sqrt(2.0))
    c = 0.5 * (jnp.trace(R) - (k - 2))
    return jnp.arctan2(s, c)


def geodesic_angle(R_a, R_b):
    """The geodesic distance on SO(3): the angle of R_aᵀ·R_b (the orientation error
    acos((tr(R_Nᵀ R) − 1)/2), evaluated by :func:`rotation_angle`)."""
    return rotation_angle(mat3(jnp.asarray(R_a).T, jnp.asarray(R_b)))


def _angle_parts(R):
    """(s, c, θ) with s = vee(R) (= sin θ·axis), c = cos θ = (tr R − 1)/2, θ = rotation_angle."""
    return vee(R), 0.5 * (jnp.trace(R) - 1.0), rotation_angle(R)


def so3_log(R):
    """The rotation vector w (|w| = θ ∈ [0, π]) with so3_exp(w) = R; safe near 0 and near π.

    - θ < π/2 (cos θ > 0): w = θ/sin θ · vee(R) (series 1 + θ²/6 below θ = 1e-4); exact
      gradients at the identity (d log = identity there).
    - θ ≥ π/2: the axis from the symmetric part, (R + Rᵀ)/2 − cos θ·I = (1 − cos θ)·a aᵀ (its
      largest column, normalized), with the sign making aᵀ·vee(R) ≥ 0 — well conditioned up to
      θ = π, where vee(R) → 0 and the first formula loses all precision. At θ = π exactly both
      ±π·a are logarithms; the one returned is then determined by round-off.
    """
    R = jnp.asarray(R)
    s, c, th = _angle_parts(R)
    ns = _safe_norm(s)
    # Branch 1: generic and small angles.
    small = th < 1e-4
    f = jnp.where(small, 1.0 + th**2 / 6, th / jnp.where(ns > 0, ns, 1.0))
    w_small = f * s
    # Branch 2: large angles, axis from the symmetric part.
    B = 0.5 * (R + R.T) - c * jnp.eye(3, dtype=R.dtype)
    k = jnp.argmax(jnp.diagonal(B))
    col = B[:, k]
    ncol = _safe_norm(col)
    a = col / jnp.where(ncol > 0, ncol, 1.0)
    a = jnp.where(jnp.vdot(a, s) < 0, -a, a)
    w_large = th * a
    return jnp.where(c > 0, w_small, w_large)


def rotation_xyz(phi):
    """O = O1(φ1)·O2(φ2)·O3(φ3): rotations about the workshop axes X1, X2, X3 (Table 4.1).

    The thesis's exact 8-axis arm has e^(i) = O^(i)·ě^(i) with this O (angles twice the
    printed numbers).
    """
    phi = jnp.asarray(phi)
    eye = jnp.eye(3, dtype=phi.dtype)
    O12 = mat3(rodrigues(eye[0], phi[0]), rodrigues(eye[1], phi[1]))
    return mat3(O12, rodrigues(eye[2], phi[2]))


# --------------------------------------------------------------------------------------------
# SE(3): homogeneous matrices of joints and their tangents
# --------------------------------------------------------------------------------------------


def _block(O, t):
    top = jnp.concatenate([O, t[:, None]], axis=1)
    bottom = jnp.concatenate([jnp.zeros((1, 3), O.dtype), jnp.ones((1, 1), O.dtype)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def homogeneous(axis, shift, q, joint_type: str = "revolute"):
    """The homogeneous matrix H(e, r, q) ∈ SE(3) of one joint (4.7), (4.14).

    revolute: [[O(e, q), r], [0ᵀ, 1]] with O by Rodrigues (4.13);
    prismatic: [[I, r + q·e], [0ᵀ, 1]].
    """
    _check_joint_type(joint_type)
    axis = jnp.asarray(axis)
    shift = jnp.asarray(shift, dtype=axis.dtype)
    if joint_type == "revolute":
        return _block(rodrigues(axis, q), shift)
    return _block(jnp.eye(3, dtype=axis.dtype), shift + q * axis)


def homogeneous_derivative(axis, shift, q, joint_type: str = "revolute"):
    """dH/dq (4.14): [[dO/dq, 0], [0ᵀ, 0]] with dO/dq = G·O (revolute); [[0, e], [0ᵀ, 0]]
    (prismatic)."""
    _check_joint_type(joint_type)
    axis = jnp.asarray(axis)
    zero = jnp.zeros((4, 4), dtype=axis.dtype)
    if joint_type == "revolute":
        return zero.at[:3, :3].set(hat(axis) @ rodrigues(axis, q))
    return zero.at[:3, 3].set(axis)


def homogeneous_inverse(H):
    """H⁻¹ = [[Oᵀ, −Oᵀ·L], [0ᵀ, 1]] for H = [[O, L], [0ᵀ, 1]] (4.14), O orthogonal."""
    H = jnp.asarray(H)
    Ot = H[:3, :3].T
    return _block(Ot, -Ot @ H[:3, 3])


def joint_tangent(axis, shift, q, joint_type: str = "revolute"):
    """The tangent dH/dq·H⁻¹ ∈ se(3) at the identity (4.14).

    revolute: [[Ω, −Ω·r], [0ᵀ, 0]] with Ω = dO/dq·O⁻¹ = G(e), independent of q;
    prismatic: [[0, e], [0ᵀ, 0]].
    """
    _check_joint_type(joint_type)
    axis = jnp.asarray(axis)
    shift = jnp.asarray(shift, dtype=axis.dtype)
    zero = jnp.zeros((4, 4), dtype=axis.dtype)
    if joint_type == "revolute":
        Om = hat(axis)
        return zero.at[:3, :3].set(Om).at[:3, 3].set(-Om @ shift)
    return zero.at[:3, 3].set(axis)


def transport_tangent(P, T):
    """P·T·P⁻¹: a tangent at the identity carried by the group element P (4.16).

    In (4.16) the i-th tangent of the chain is T_i = P_{i−1}·(dH_i/dq_i·H_i⁻¹)·P_{i−1}⁻¹ with
    P_{i−1} = H^(1)⋯H^(i−1); the result is again in se(3).
    """
    return jnp.asarray(P) @ jnp.asarray(T) @ homogeneous_inverse(P)


def tangent_blocks(T):
    """(Ω, v) of a tangent T = [[Ω, v], [0ᵀ, 0]] ∈ se(3): Ω skew (3×3), v ∈ ℝ³.

    For the end pose (R, p) of a chain, ∂R/∂q_i = Ω_i·R and ∂p/∂q_i = Ω_i·p + v_i — the
    Jacobian's columns are these, not the raw entries of T (a literal reading of the thesis's
    "arrange the entries in 12 rows", §4.2.1, is off by up to 14 on the 8-axis arm).
    """
    T = jnp.asarray(T)
    return T[:3, :3], T[:3, 3]
