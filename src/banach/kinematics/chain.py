"""Serial chains: forward kinematics, 12-row and 6-row Jacobians, the thesis arms (thesis §4.2,
(4.7)–(4.16), Table 4.1).

A :class:`SerialChain` is the product of homogeneous matrices of the thesis (4.7),

    [r; 1] = B · H^(1)(q_1) ⋯ H^(n)(q_n) · [r̃; 1],

with H^(i) = [[O(e^(i), q_i), r^(i)], [0ᵀ, 1]] for a revolute joint (Rodrigues (4.13)) and
[[I, r^(i) + q_i·e^(i)], [0ᵀ, 1]] for a prismatic one, an optional constant base transform B
and a constant tool transform (rotation R̃ and point r̃) in the last frame. Axes e^(i) and
shifts r^(i) are expressed in the home position q = 0, where all frames are parallel to the
base frame — the thesis's columns of E and R in (4.8)–(4.10). Every URDF chain can be written
this way (the rotations of the joint origins are pushed through to the tool, see
:func:`banach.kinematics.chain_from_urdf`).

The output f(q) ∈ ℝ¹² (thesis §4.2.1: "the 12 rows") is the end link's rotation R, row-major (rows
1–9, the "pose"), followed by its location p (rows 10–12). Its Jacobian comes from the SE(3)
tangents T_i = P_{i−1}·(dH_i/dq_i·H_i⁻¹)·P_{i−1}⁻¹ = [[Ω_i, v_i], [0ᵀ, 0]] (4.14)–(4.16) through

    ∂vec(R)/∂q_i = vec(Ω_i·R),    ∂p/∂q_i = Ω_i·p + v_i,

not through T_i's raw entries, which the literal reading of the thesis's "arrange the entries in
12 rows" would give (off by up to ≈16 over random poses of the 8-axis arm). The 6-D task form —
position error and rotation-vector error with the 6×n geometric Jacobian — is offered beside it.

Also here: the thesis's 8-axis arm in its canonical ((4.8)–(4.9)) and exact ((4.10), Table 4.1)
forms, planar 2-DoF arms with their square position task, and calibration perturbations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from banach._checks import as_f64 as _f64
from banach._checks import check, is_concrete, show
from banach.kinematics.lie import (
    JOINT_TYPES,
    _safe_norm,
    geodesic_angle,
    hat,
    mat3,
    matvec3,
    rodrigues,
    rotation_xyz,
    so3_log,
)

__all__ = [
    "SerialChain",
    "pose_output",
    "split_output",
    "EIGHT_AXIS_AXES",
    "EIGHT_AXIS_ANGLES",
    "eight_axis_shifts",
    "eight_axis_canonical",
    "eight_axis_exact",
    "planar_2dof",
    "planar_position",
    "planar_jacobian",
    "planar_critical_distance",
    "perturb",
    "perturbed",
]


#: joints per group of :meth:`SerialChain._kinematics_prefix`: a group's (g, 3, 3) float64
#: rotations stay ≤ 512 B, the size up to which XLA:CPU runs a loop body's kernels in sequence
#: (``banach.kinematics.ik.SMALL_BYTES``)
_PREFIX_GROUP = 7


def _is_rotation(M):
    """Entrywise: MᵀM = I to 1e-9 and det M > 0 (a traced check of a rotation matrix)."""
    return (jnp.abs(M.T @ M - jnp.eye(3)) <= 1e-9) & (jnp.linalg.det(M) > 0)


def _select(mask, a, b):
    """``jnp.where(mask, a, b)`` for a static NumPy ``mask``, without the select where the mask
    is constant (all revolute joints, say): XLA:CPU keeps such a constant mask in a loop body
    as a broadcast, one kernel per use and iteration."""
    mask = np.asarray(mask)
    if mask.all() or not mask.any():
        x = a if mask.all() else b
        shape = np.broadcast_shapes(mask.shape, np.shape(a), np.shape(b))
        return jnp.broadcast_to(x, shape)
    return jnp.where(mask, a, b)


def _cross(a, b):
    """Column-wise cross products of (3, n) arrays (b may broadcast), elementwise ops only."""
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


# Rotating axes by O1(φ1)O2(φ2)O3(φ3): compiled once (also inlined when called under jit).
_rotate_axes = jax.jit(jax.vmap(lambda phi, e: matvec3(rotation_xyz(phi), e)))


def pose_output(R, p):
    """The 12-vector f = [R row-major (9); p (3)] of a pose (thesis §4.2.1) — e.g. a target."""
    return jnp.concatenate([jnp.reshape(R, (9,)), jnp.asarray(p)])


def split_output(x):
    """(R (3, 3), p (3,)) of a 12-vector output; the inverse of :func:`pose_output`."""
    x = jnp.asarray(x)
    return jnp.reshape(x[:9], (3, 3)), x[9:12]


class SerialChain(eqx.Module):
    """An open kinematic chain of revolute and prismatic joints (thesis (4.7), §4.2.1).

    Fields (float64 arrays unless said otherwise):

    - ``axes`` (n, 3): unit joint axes e^(i) in the home position (columns of E in (4.8)).
    - ``shifts`` (n, 3): r^(i), the origin of frame i in frame i − 1 (columns of R in (4.9)).
    - ``tool_point`` (3,): r̃, the end point in the last frame.
    - ``tool_rotation`` (3, 3): the end link's orientation in the last frame (default I).
    - ``base_rotation`` (3, 3), ``base_position`` (3,): the base transform B (default I, 0).
    - ``lower``, ``upper`` (n,): joint limits, kept as data (default ∓inf; not enforced here).
    - ``joint_types`` (static tuple of ``"revolute"`` / ``"prismatic"``) and ``joint_names``
      (static tuple of str): the structure. Chains of one structure share compiled code
      (e.g. the canonical and the exact 8-axis arm, or perturbed copies of an arm).

    All methods are pure functions of ``q`` (n,), jit- and vmap-able; the module itself is a
    pytree, so a chain can be passed through ``jax.jit`` or vmapped over (e.g. perturbed arms).
    """

    axes: jax.Array
    shifts: jax.Array
    tool_point: jax.Array
    tool_rotation: jax.Array
    base_rotation: jax.Array
    base_position: jax.Array
    lower: jax.Array
    upper: jax.Array
    joint_types: tuple[str, ...] = eqx.field(static=True)
    joint_names: tuple[str, ...] = eqx.field(static=True)

    def __init__(
        self,
        axes,
        shifts,
        tool_point=(0.0, 0.0, 0.0),
        joint_types=None,
        *,
        tool_rotation=None,
        base_rotation=None,
        base_position=None,
        lower=None,
        upper=None,
        joint_names=None,
    ):
        axes = _f64(axes)
        shifts = _f64(shifts)
        if axes.ndim != 2 or axes.shape[1] != 3 or axes.shape[0] < 1:
            raise ValueError(f"axes must have shape (n, 3) with n >= 1, got shape {axes.shape}")
        n = axes.shape[0]
        if shifts.shape != (n, 3):
            raise ValueError(f"shifts must have shape ({n}, 3) like axes, got {shifts.shape}")
        if joint_types is None:
            joint_types = ("revolute",) * n
        joint_types = tuple(str(t) for t in joint_types)
        if len(joint_types) != n:
            raise ValueError(f"joint_types must have {n} entries, got {len(joint_types)}")
        for i, t in enumerate(joint_types):
            if t not in JOINT_TYPES:
                raise ValueError(f"joint_types[{i}] must be one of {JOINT_TYPES}, got {t!r}")
        if joint_names is None:
            joint_names = tuple(f"q{i + 1}" for i in range(n))
        joint_names = tuple(str(s) for s in joint_names)
        if len(joint_names) != n:
            raise ValueError(f"joint_names must have {n} entries, got {len(joint_names)}")

        eye = jnp.eye(3, dtype=jnp.float64)
        tool_point = _f64(tool_point)
        tool_rotation = eye if tool_rotation is None else _f64(tool_rotation)
        base_rotation = eye if base_rotation is None else _f64(base_rotation)
        base_position = jnp.zeros(3) if base_position is None else _f64(base_position)
        lower = jnp.full(n, -jnp.inf) if lower is None else jnp.broadcast_to(_f64(lower), (n,))
        upper = jnp.full(n, jnp.inf) if upper is None else jnp.broadcast_to(_f64(upper), (n,))
        for label, v, shape in (
            ("tool_point", tool_point, (3,)),
            ("tool_rotation", tool_rotation, (3, 3)),
            ("base_rotation", base_rotation, (3, 3)),
            ("base_position", base_position, (3,)),
        ):
            if v.shape != shape:
                raise ValueError(f"{label} must have shape {shape}, got {v.shape}")

        where = "SerialChain"
        for label, v in (
            ("axes", axes),
            ("shifts", shifts),
            ("tool_point", tool_point),
            ("tool_rotation", tool_rotation),
            ("base_rotation", base_rotation),
            ("base_position", base_position),
        ):
            check(where, label, v, None, "finite (no NaN or inf entries)", traced=False)
        if is_concrete(axes, tool_rotation, base_rotation, lower, upper):
            norms = np.linalg.norm(np.asarray(axes), axis=1)
            bad = np.nonzero(np.abs(norms - 1.0) > 1e-9)[0]
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"{where}: axes[{i}]={np.asarray(axes[i]).tolist()} (joint {joint_names[i]!r}) "
                    f"has norm {norms[i]!r}: must be a unit vector"
                )
            for label, M in (("tool_rotation", tool_rotation), ("base_rotation", base_rotation)):
                M = np.asarray(M)
                if not (np.allclose(M.T @ M, np.eye(3), atol=1e-9) and np.linalg.det(M) > 0):
                    raise ValueError(
                        f"{where}: {label} must be a rotation matrix, got {M.tolist()}"
                    )
            lo, up = np.asarray(lower), np.asarray(upper)
            bad = np.nonzero(np.isnan(lo) | np.isnan(up) | (lo > up))[0]
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"{where}: joint {joint_names[i]!r} (index {i}) has limits "
                    f"lower={show(lo[i])}, "
                    f"upper={show(up[i])}: must be numbers (±inf allowed, not NaN) with lower <= "
                    "upper"
                )
        else:  # built from traced values: the same conditions, checked at run time
            shifts = check(where, "shifts", shifts, None, "finite")
            tool_point = check(where, "tool_point", tool_point, None, "finite")
            base_position = check(where, "base_position", base_position, None, "finite")
            axes = check(
                where,
                "axes",
                axes,
                lambda a: jnp.abs(jnp.linalg.norm(a, axis=1, keepdims=True) - 1.0) <= 1e-9,
                "finite unit vectors",
            )
            tool_rotation = check(
                where, "tool_rotation", tool_rotation, _is_rotation, "a rotation matrix"
            )
            base_rotation = check(
                where, "base_rotation", base_rotation, _is_rotation, "a rotation matrix"
            )
            # the limits are data that few methods read: their run-time check rides on the axes
            axes = eqx.error_if(
                axes,
                jnp.any(jnp.isnan(lower) | jnp.isnan(upper) | (lower > upper)),
                f"{where}: lower, upper: must be joint limits with lower <= upper, not NaN "
                "(checked at run time)",
            )

        self.axes = axes
        self.shifts = shifts
        self.tool_point = tool_point
        self.tool_rotation = tool_rotation
        self.base_rotation = base_rotation
        self.base_position = base_position
        self.lower = lower
        self.upper = upper
        self.joint_types = joint_types
        self.joint_names = joint_names

    # ----------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        """n, the number of joints (length of q)."""
        return len(self.joint_types)

    def _check_q(self, q):
        q = _f64(q)
        if q.shape != (self.n_joints,):
            raise ValueError(
                f"q must have shape ({self.n_joints},) (one entry per joint of the chain), "
                f"got {q.shape}"
            )
        return q

    def _kinematics(self, q):
        """End pose (R, p) and, in the base frame, the joint axes W (3, n) and the origins
        O (3, n) of the joint frames (points on the axes), one column per joint.

        The product (4.7) unrolled joint by joint, with 3×3 products as broadcast sums: on CPU
        this runs about twice as fast as batching the joint rotations (slices of a batch
        break XLA's fusion) and five times as fast as tiny ``dot`` kernels.
        """
        q = self._check_q(q)
        R, p = self.base_rotation, self.base_position
        omegas, points = [], []
        for i, kind in enumerate(self.joint_types):
            o = p + matvec3(R, self.shifts[i])  # origin of frame i: a point on joint i's axis
            e = matvec3(R, self.axes[i])  # joint i's axis in the base frame
            omegas.append(e)
            points.append(o)
            if kind == "revolute":
                R = mat3(R, rodrigues(self.axes[i], q[i]))
                p = o
            else:
                p = o + q[i] * e
        p_end = p + matvec3(R, self.tool_point)
        R_end = mat3(R, self.tool_rotation)
        return R_end, p_end, jnp.stack(omegas, axis=1), jnp.stack(points, axis=1)

    def _kinematics_prefix(self, q):
        """The same as :meth:`_kinematics`, with the product (4.7) as prefix products.

        All joint rotations at once, B folded into the first, then the partial products
        P_i = B·O_1⋯O_i by ⌈log₂ n⌉ batched 3×3 products (Hillis–Steele: P_i ← P_{i−d}·P_i for
        i ≥ d, d = 1, 2, 4, …), and the origins o_i as masked sums of the shifts P_{i−1}·r^(i)
        (and q_j·ω_j of the prismatic joints j < i). Joints go in groups of at most
        ``_PREFIX_GROUP`` (each (g, 3, 3) array ≤ 512 B, see ``banach.kinematics.ik.SMALL_BYTES``),
        a group starting from the last product of the one before. About half the kernels of the
        joint-by-joint product, the same values up to the association of the products
        (≈ 1e-15). Faster in a sequential loop on CPU (``AbstractIKSolver.track`` under the CPU
        strategy, the points one after the other), slower under ``vmap`` (B × (n, 3, 3) broadcast
        products): so ``track`` evaluates :meth:`_output_and_jacobian_prefix`, while ``solve``
        (vmapped over targets by users) and every public method keep :meth:`_kinematics`.
        """
        q = self._check_q(q)
        rev_all = np.asarray([t == "revolute" for t in self.joint_types])
        eye = np.eye(3)
        Ws, Os = [], []
        R, o_last = self.base_rotation, None  # P before the group; the origin before it
        for i0 in range(0, self.n_joints, _PREFIX_GROUP):
            sl = slice(i0, i0 + _PREFIX_GROUP)
            a, r, qg, rev = self.axes[sl], self.shifts[sl], q[sl], rev_all[sl]
            g = a.shape[0]
            # joint rotations O(e_i, q_i) (Rodrigues, as lie.rodrigues), I for prismatic joints
            s = _select(rev, jnp.sin(qg), 0.0)[:, None, None]
            v = _select(rev, 2 * jnp.sin(qg / 2) ** 2, 0.0)[:, None, None]
            z = jnp.zeros(g, a.dtype)
            G = jnp.stack(
                [
                    jnp.stack([z, -a[:, 2], a[:, 1]], -1),
                    jnp.stack([a[:, 2], z, -a[:, 0]], -1),
                    jnp.stack([-a[:, 1], a[:, 0], z], -1),
                ],
                1,
            )  # hat(e_i) (g, 3, 3)
            P = (1 - v) * eye + s * G + v * (a[:, :, None] * a[:, None, :])
            P = jnp.concatenate([mat3(R, P[0])[None], P[1:]])
            d = 1
            while d < g:  # inclusive prefix products P_i = B·O_1⋯O_i
                left = jnp.concatenate([jnp.broadcast_to(eye, (d, 3, 3)), P[:-d]])
                P = jnp.sum(left[:, :, :, None] * P[:, None, :, :], axis=2)
                d *= 2
            P_prev = jnp.concatenate([R[None], P[:-1]])  # P_{i−1} (g, 3, 3)
            # the axes in the base frame W = P_{i−1}·e^(i) and the rotated shifts U = P_{i−1}·r^(i)
            W = jnp.sum(P_prev * a[:, None, :], axis=2)
            U = jnp.sum(P_prev * r[:, None, :], axis=2)
            if not rev.all():  # a prismatic joint j moves every later origin by q_j·ω_j
                U = U + jnp.concatenate(
                    [jnp.zeros_like(W[:1]), (_select(rev, 0.0, qg)[:, None] * W)[:-1]]
                )
            if i0 == 0:
                start = self.base_position
            else:  # the last origin of the group before (moved by its joint if prismatic)
                start = o_last if rev_all[i0 - 1] else o_last + q[i0 - 1] * Ws[-1][-1]
            O = start + jnp.sum(np.tril(np.ones((g, g)))[:, :, None] * U[None], axis=1)  # (g, 3)
            Ws.append(W)
            Os.append(O)
            R, o_last = P[-1], O[-1]
        p = o_last if rev_all[-1] else o_last + q[-1] * Ws[-1][-1]
        # the tool transform (R̃, r̃)
        return (
            mat3(R, self.tool_rotation),
            p + matvec3(R, self.tool_point),
            jnp.concatenate(Ws).T,
            jnp.concatenate(Os).T,
        )

    def forward(self, q):
        """Forward kinematics (4.7): the end link's rotation R (3, 3) and location p (3,)."""
        R, p, _, _ = self._kinematics(q)
        return R, p

    def position(self, q):
        """The end point p(q) (3,) — rows 10–12 of :meth:`output`."""
        return self.forward(q)[1]

    def output(self, q):
        """f(q) ∈ ℝ¹²: R row-major (rows 1–9, the pose), then p (rows 10–12) (thesis §4.2.1)."""
        return pose_output(*self.forward(q))

    def joint_points(self, q):
        """Points for drawing the arm (n + 2, 3): base, the origin of each frame, end point."""
        _, p, _, O = self._kinematics(q)
        return jnp.concatenate([self.base_position[None], O.T, p[None]])

    def _revolute_mask(self):
        return np.asarray([t == "revolute" for t in self.joint_types])[None, :]

    def tangents(self, q):
        """The SE(3) tangents T_i = P_{i−1}(dH_i/dq_i·H_i⁻¹)P_{i−1}⁻¹ as blocks (Ω, v).

        Ω (n, 3, 3), v (n, 3); (4.14)–(4.16) with P_0 = B: revolute Ω_i = hat(ω_i),
        v_i = −Ω_i·o_i, where ω_i is joint i's axis and o_i the origin of frame i (a point of
        the axis), both in the base frame; prismatic Ω_i = 0, v_i = ω_i. The tool transform
        does not enter the tangents.
        """
        _, _, W, O = self._kinematics(q)
        rev = self._revolute_mask()
        w = _select(rev, W, 0.0)
        v = _select(rev, -_cross(W, O), W)
        return jax.vmap(hat)(w.T), v.T

    def _columns(self, q, kinematics=None):
        """(∂vec(R)/∂q (9, n), ∂p/∂q (3, n), angular velocities (3, n)) from the tangents
        (``kinematics``: :meth:`_kinematics` at q, when already evaluated)."""
        R, p, W, O = self._kinematics(q) if kinematics is None else kinematics
        rev = self._revolute_mask()
        w = _select(rev, W, 0.0)
        dp = _select(rev, _cross(W, p[:, None] - O), W)  # Ω_i·p + v_i = ω_i × (p − o_i)
        # row-major vec(Ω_i·R): entry (a, b) is (ω_i × R[:, b])_a — all nine rows as one
        # broadcast cross product (3, 3, n) (fewer, larger fused kernels than row by row)
        dR = jnp.reshape(_cross(w[:, None, :], R[:, :, None]), (9, w.shape[1]))
        return dR, dp, w

    def jacobian(self, q):
        """The 12×n Jacobian of :meth:`output`, analytic from the tangents (4.14)–(4.16).

        Column i: [vec(Ω_i·R); Ω_i·p + v_i] with (Ω_i, v_i) = :meth:`tangents`, since
        ∂(P_n·G)/∂q_i = T_i·P_n·G for the constant tool transform G. Rank ≤ 6.
        """
        dR, dp, _ = self._columns(q)
        return jnp.concatenate([dR, dp], axis=0)

    def output_and_jacobian(self, q):
        """(:meth:`output`, :meth:`jacobian`) at q from one forward-kinematics pass — the same
        values as the two calls, which each run the pass (faster than the two: see
        docs/performance.md, ik-work-precision). The IK solvers evaluate it through
        ``banach.kinematics.ik.ChainKinematics(chain)``."""
        kin = self._kinematics(q)
        dR, dp, _ = self._columns(q, kin)
        return pose_output(kin[0], kin[1]), jnp.concatenate([dR, dp], axis=0)

    def _output_and_jacobian_prefix(self, q):
        """:meth:`output_and_jacobian` from :meth:`_kinematics_prefix` (equal to round-off):
        the variant ``AbstractIKSolver.track`` uses on CPU (``ChainKinematics.sequential()``).

        For n > 7 joints the rotation columns vec(Ω_i·R) are formed as nine (n,) rows, not as
        one (3, 3, n) cross product: that array would exceed 512 B and keep XLA:CPU from
        running the solver's loop body in sequence (the same products either way)."""
        R, p, W, O = kin = self._kinematics_prefix(q)
        if self.n_joints <= _PREFIX_GROUP:
            dR, dp, _ = self._columns(q, kin)
        else:
            w = _select(self._revolute_mask(), W, 0.0)
            dp = _select(self._revolute_mask(), _cross(W, p[:, None] - O), W)
            # row 3a + b: (ω × R[:, b])_a
            dR = jnp.stack(
                [
                    w[(a + 1) % 3] * R[(a + 2) % 3, b] - w[(a + 2) % 3] * R[(a + 1) % 3, b]
                    for a in range(3)
                    for b in range(3)
                ]
            )
        return pose_output(R, p), jnp.concatenate([dR, dp], axis=0)

    def jacobian_autodiff(self, q):
        """The 12×n Jacobian of :meth:`output` by forward-mode autodiff (``jax.jacfwd``)."""
        return jax.jacfwd(self.output)(_f64(q))

    def jacobian6(self, q):
        """The 6×n geometric Jacobian: rows 1–3 ∂p/∂q, rows 4–6 the joints' angular velocities
        ω_i (base frame; 0 for prismatic joints). It is the derivative of :meth:`task6_error`
        at zero error."""
        _, dp, w = self._columns(q)
        return jnp.concatenate([dp, w], axis=0)

    def task6_error(self, q, R_target, p_target):
        """The 6-D task error e(q) = [p(q) − p_t; log(R(q)·R_tᵀ)] (position, rotation vector).

        The rotation vector is in the base frame (:func:`banach.kinematics.so3_log`, safe near 0
        and π), so ∂e/∂q = :meth:`jacobian6` where e = 0. Same sign convention as the 12-row
        residual f(q) − x_target.
        """
        R, p = self.forward(q)
        return jnp.concatenate([p - _f64(p_target), so3_log(mat3(R, _f64(R_target).T))])

    def pose_errors(self, q, R_target, p_target):
        """(‖p(q) − p_t‖, the geodesic angle between R_t and R(q)): the reported errors.

        Both with finite gradients at zero error."""
        R, p = self.forward(q)
        return _safe_norm(p - _f64(p_target)), geodesic_angle(_f64(R_target), R)


# --------------------------------------------------------------------------------------------
# The thesis's 8-axis arm (§4.2, (4.8)–(4.10), Table 4.1)
# --------------------------------------------------------------------------------------------

_S2, _S3 = 1 / np.sqrt(2.0), 1 / np.sqrt(3.0)

#: Ě (4.8): the canonical axes, one column per joint (3, 8).
EIGHT_AXIS_AXES = np.array(
    [
        [0, 0, 0, _S2, _S2, 0, _S3, _S3],
        [0, 1, 1, 0, 0, 1, _S3, -_S3],
        [1, 0, 0, -_S2, _S2, 0, _S3, _S3],
    ],
    dtype=np.float64,
)

#: Table 4.1 with its "2×" applied: (φ1, φ2, φ3) [rad] per axis (8, 3), rotations about X1, X2, X3.
EIGHT_AXIS_ANGLES = 2.0 * np.array(
    [
        [0.10, 0.09, 0.08],
        [0.02, 0.02, 0.00],
        [0.02, 0.03, 0.07],
        [0.08, 0.06, 0.04],
        [0.05, 0.01, 0.07],
        [0.03, 0.01, 0.06],
        [0.06, 0.06, 0.08],
        [0.04, 0.01, 0.10],
    ],
    dtype=np.float64,
)


def eight_axis_shifts(L1, L2, L3):
    """The shift matrix (3, 8) of (4.9)/(4.10), one column per joint.

    Rows: [0, L1, L1, L1, L3, L3, L1, L3], [0, 0, 0, 0, 0, L3, −L2, L2],
    [L1, 0, 0, L2, L3, 0, L3, −L1]. (The thesis's text of (4.9) lost one entry of the second
    row; it is restored by analogy with (4.10).)
    """
    L1, L2, L3 = float(L1), float(L2), float(L3)
    return np.array(
        [
            [0, L1, L1, L1, L3, L3, L1, L3],
            [0, 0, 0, 0, 0, L3, -L2, L2],
            [L1, 0, 0, L2, L3, 0, L3, -L1],
        ],
        dtype=np.float64,
    )


def eight_axis_canonical(L1=1.0, L2=1.5, L3=2.0, tool_point=(2.5, 2.5, 2.5)) -> SerialChain:
    """The approximate ("canonical") 8-axis arm of §4.2: axes Ě (4.8), shifts Ř (4.9) with
    Ľ1 = 1.0, Ľ2 = 1.5, Ľ3 = 2.0 m and r̃ = [2.5, 2.5, 2.5] m; H^(i) uses the i-th columns."""
    return SerialChain(
        EIGHT_AXIS_AXES.T,
        eight_axis_shifts(L1, L2, L3).T,
        tool_point,
    )


def eight_axis_exact(
    L1=1.2, L2=1.8, L3=2.2, tool_point=(2.6, 2.4, 2.3), angles=EIGHT_AXIS_ANGLES
) -> SerialChain:
    """The exact 8-axis arm of §4.2: shifts R (4.10) with L1 = 1.2, L2 = 1.8, L3 = 2.2 m,
    r̃ = [2.6, 2.4, 2.3] m, and axes e^(i) = O1(φ1)O2(φ2)O3(φ3)·ě^(i) with Table 4.1's angles
    (twice the printed numbers, :data:`EIGHT_AXIS_ANGLES`): axis errors of 1.8°–15.4°.
    A larger mismatch for probes: e.g. ``eight_axis_exact(angles=5 * EIGHT_AXIS_ANGLES)``."""
    angles = np.asarray(angles, dtype=np.float64)
    axes = _rotate_axes(_f64(angles), _f64(EIGHT_AXIS_AXES.T))
    return SerialChain(axes, eight_axis_shifts(L1, L2, L3).T, tool_point)


# --------------------------------------------------------------------------------------------
# Planar 2-DoF arms (§4.4–4.5)
# --------------------------------------------------------------------------------------------


def planar_2dof(L1=1.0, L2=1.0) -> SerialChain:
    """A planar 2-DoF arm in the X1–X2 plane: two revolute joints about X3 at the origin and at
    (L1, 0, 0), end point (L2, 0, 0) in the last frame, so that
    p = (L1 cos q1 + L2 cos(q1 + q2), L1 sin q1 + L2 sin(q1 + q2), 0)."""
    return SerialChain(
        [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
        [[0.0, 0.0, 0.0], [float(L1), 0.0, 0.0]],
        [float(L2), 0.0, 0.0],
    )


def planar_position(chain: SerialChain, q):
    """The square task of a planar arm: the end point's (x1, x2) (2,)."""
    return chain.position(q)[:2]


def planar_jacobian(chain: SerialChain, q):
    """The 2×2 Jacobian of :func:`planar_position` (rows 1–2 of :meth:`SerialChain.jacobian6`).

    For :func:`planar_2dof`, det J = L1·L2·sin q2: zero where |p| = |L1 − L2| or L1 + L2.
    """
    return chain.jacobian6(q)[:2]


def planar_critical_distance(x, L1, L2):
    """Distance of a planar point x (2,) from the nearest critical point of a 2-DoF arm.

    The critical set (det J = 0) is the two circles |x| = |L1 − L2| and |x| = L1 + L2, so the
    distance is min(||x| − |L1 − L2||, ||x| − (L1 + L2)|). Works on batches (..., 2).
    """
    r = jnp.linalg.norm(jnp.asarray(x), axis=-1)
    return jnp.minimum(jnp.abs(r - jnp.abs(L1 - L2)), jnp.abs(r - (L1 + L2)))


# --------------------------------------------------------------------------------------------
# Calibration errors
# --------------------------------------------------------------------------------------------


def perturb(chain: SerialChain, axis_angles=None, length_scales=1.0, tool_point=None):
    """A chain with calibration errors given deterministically (the pattern of Table 4.1).

    - ``axis_angles`` (n, 3) or (3,): each axis becomes O1(φ1)O2(φ2)O3(φ3)·e^(i), rotations
      about the base axes X1, X2, X3 (:func:`banach.kinematics.rotation_xyz`); None: unchanged.
    - ``length_scales`` scalar or (n,): shift r^(i) becomes s_i·r^(i).
    - ``tool_point``: a replacement r̃ (None keeps it).

    Jit/vmap-able (arrays in, chain out).
    """
    n = chain.n_joints
    axes = chain.axes
    if axis_angles is not None:
        phi = jnp.broadcast_to(_f64(axis_angles), (n, 3))
        axes = _rotate_axes(phi, axes)
    scales = jnp.broadcast_to(_f64(length_scales), (n,))
    shifts = chain.shifts * scales[:, None]
    new_tool = chain.tool_point if tool_point is None else _f64(tool_point)
    if new_tool.shape != (3,):
        raise ValueError(f"tool_point must have shape (3,), got {new_tool.shape}")
    return eqx.tree_at(lambda c: (c.axes, c.shifts, c.tool_point), chain, (axes, shifts, new_tool))


def perturbed(chain: SerialChain, key, axis_angle_std=0.0, length_std=0.0, tool_std=0.0):
    """A randomly miscalibrated copy of ``chain`` (for the comparison experiments).

    φ ~ N(0, axis_angle_std²) per axis and workshop direction (rad) as in :func:`perturb`;
    shifts scaled by 1 + length_std·N(0, 1) per joint; r̃ scaled componentwise by
    1 + tool_std·N(0, 1). The thesis's exact arm is of this size: the doubled Table 4.1
    angles have an RMS of 0.12 rad, and L1, L2, L3 are 20 %, 20 %, 10 % longer (RMS 0.17).
    """
    k1, k2, k3 = jax.random.split(key, 3)
    n = chain.n_joints
    phi = axis_angle_std * jax.random.normal(k1, (n, 3), dtype=jnp.float64)
    scales = 1.0 + length_std * jax.random.normal(k2, (n,), dtype=jnp.float64)
    tool = chain.tool_point * (1.0 + tool_std * jax.random.normal(k3, (3,), dtype=jnp.float64))
    return perturb(chain, phi, scales, tool)
