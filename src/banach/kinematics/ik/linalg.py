"""Small dense linear algebra of the IK solvers' inner loops (private).

Problems of a 12-row output and 2 … 16 joints: on CPU their cost is the number of XLA kernels,
not arithmetic, so products are written as broadcast sums (which fuse into their neighbours)
and the symmetric positive definite systems of DLS and LM are eliminated unrolled.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

#: XLA:CPU (jaxlib 0.10) runs the kernels of a compiled loop body one after the other only when
#: every buffer they touch has at most this many bytes (its thunk executor's
#: ``execute_sequential_buffer_threshold``, fixed, no flag); otherwise it runs them as a dataflow
#: graph over its thread pool, whose hand-offs cost more than kernels this small. The CPU
#: execution strategy (:class:`banach.kinematics.ik.SequentialCPU`) keeps its loops' buffers
#: below it.
SMALL_BYTES = 512


def all_finite(*trees) -> jax.Array:
    """Whether every floating-point entry of the trees is finite, as one scalar test:
    Σ 0·x is 0 when every x is finite and NaN as soon as one is ±inf or NaN (one small reduction
    per array leaf; integer leaves are not tested)."""
    leaves = [
        x
        for x in jax.tree_util.tree_leaves(trees)
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.inexact)
    ]
    return jnp.isfinite(sum((jnp.sum(0.0 * x) for x in leaves), jnp.zeros(())))


def tree_where(pred, a, b):
    """``a`` where ``pred`` else ``b``, leaf by leaf (two pytrees of one structure)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def residual_norm(x, x_target):
    """‖x − x_target‖ as √(Σ r²) (NaN for a non-finite x; no gradient guard: never
    differentiated)."""
    r = x - x_target
    return jnp.sqrt(jnp.sum(r * r))


def normal_equations(J, r):
    """(JᵀJ, Jᵀr) as broadcast products and sums, not ``dot``: on CPU XLA fuses these into the
    surrounding kernels, where tiny ``dot`` calls each cost a kernel launch."""
    return jnp.sum(J[:, :, None] * J[:, None, :], axis=0), jnp.sum(J * r[:, None], axis=0)


#: largest system :func:`spd_solve` eliminates in unrolled steps (code size grows like n)
UNROLL_MAX = 16


def spd_solve(A, b):
    """x = A⁻¹b for a symmetric positive definite A (n × n), e.g. JᵀJ + μI with μ > 0.

    For n ≤ ``UNROLL_MAX``: block Gauss–Jordan elimination of the augmented matrix [A | b]
    with 2 × 2 pivot blocks and no pivoting — for symmetric positive definite A every pivot
    block is itself positive definite (a Schur complement), as in a block Cholesky — unrolled,
    one rank-two update per block. With the pivot block P = [[a, c], [c₂, d]],

        P⁻¹ = adj(P)/det P = [[d, −c], [−c₂, a]] / (a·d − c·c₂),
        B ← B − C·(adj(P)·B[k:k+2])·(1/det P),   C = B[:, k:k+2] − I[:, k:k+2]

    (the rows k, k+1 become P⁻¹·B[k:k+2], the others are eliminated), with the products of the
    2 × 2 block written out as sums of two terms: per block one scalar kernel (the reciprocal)
    and one fused update.

    Accuracy: Gauss–Jordan is forward stable, not backward stable. The error of x is of the
    order κ(A)·ε like LAPACK's, but the residual ‖Ax − b‖ is not at round-off when A is ill
    conditioned. That suits a trial step that is accepted on the *measured* decrease of the
    residual (LM, DLS); it is not a general-purpose solver. A singular pivot block gives a
    non-finite result, which the solvers treat as a failed trial step. Larger n:
    ``jnp.linalg.solve``.
    """
    n = A.shape[-1]
    if n > UNROLL_MAX:
        return jnp.linalg.solve(A, b)
    # the augmented matrix [A | b] (n, n + 1), or A and b apart where [A | b] would be a
    # buffer above SMALL_BYTES (n ≥ 8): every column gets the same row operations, so the
    # arithmetic is the same either way
    if n * (n + 1) * A.dtype.itemsize <= SMALL_BYTES:
        Ms = [jnp.concatenate([A, b[:, None]], axis=1)]
    else:
        Ms = [A, b[:, None]]
    eye = np.eye(n)
    for k in range(0, n, 2):
        M = Ms[0]  # holds columns 0 … n − 1 (the pivots)
        if k + 1 < n:  # pivot block P = M[k:k+2, k:k+2]; rows k, k+1 become P⁻¹·M[k:k+2]
            a, c = M[k, k], M[k, k + 1]
            c2, d = M[k + 1, k], M[k + 1, k + 1]
            inv_det = 1.0 / (a * d - c * c2)
            C = M[:, k : k + 2] - eye[:, k : k + 2]
            new = []
            for B in Ms:  # adj(P)·B[k:k+2] row by row, then the rank-two update
                t0 = d * B[k] - c * B[k + 1]
                t1 = a * B[k + 1] - c2 * B[k]
                new.append(B - (C[:, 0:1] * t0[None] + C[:, 1:2] * t1[None]) * inv_det)
            Ms = new
        else:  # a last 1 × 1 pivot
            C, pivot = M[:, k : k + 1] - eye[:, k : k + 1], M[k, k]
            Ms = [B - C * (B[k] / pivot)[None, :] for B in Ms]
    return Ms[-1][:, -1]


def dls_direction(J, r, mu):
    """−Jᵀ(JJᵀ + μI)⁻¹r = −(JᵀJ + μI)⁻¹Jᵀr, solved in the smaller dimension (static choice)."""
    m, n = J.shape
    if m < n:
        JJt = jnp.sum(J[:, None, :] * J[None, :, :], axis=2)
        return -jnp.sum(J * spd_solve(JJt + mu * jnp.eye(m, dtype=J.dtype), r)[:, None], axis=0)
    JtJ, g = normal_equations(J, r)
    return -spd_solve(JtJ + mu * jnp.eye(n, dtype=J.dtype), g)
