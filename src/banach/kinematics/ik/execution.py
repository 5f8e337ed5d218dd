"""How the IK loops are laid out for a backend: the execution strategies.

The arithmetic of a solver is the same under every strategy (up to the association of sums
of products, i.e. round-off); what a strategy decides is the *shape* of what the compiled loops
carry and how the points of a trajectory are looped over:

- :class:`SequentialCPU` (the default on CPU): XLA:CPU runs a loop body's kernels one after the
  other — without the hand-offs of its dataflow executor, which cost more than kernels of this
  size — only while every buffer of the body has at most :data:`SMALL_BYTES` bytes (see
  :mod:`banach.kinematics.ik.linalg`). So LM carries its Jacobian as row blocks of at most that
  size, :meth:`~banach.kinematics.ik.AbstractIKSolver.track` runs the points in chunks whose
  per-point buffers are that small, and a chain evaluates pose and Jacobian together by prefix
  products (:meth:`AbstractKinematics.sequential`), fewer kernels per evaluation.
- :class:`Plain` (the default on other backends): the Jacobian as one array, ``lax.scan`` over
  the points, the kinematics as given.

``tests/kinematics/test_chain.py`` checks on CPU that every LM loop body of :class:`SequentialCPU`
with more than 8 kernels has no buffer above :data:`SMALL_BYTES` (and that one of
:class:`Plain`'s has both).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .kinematics import AbstractKinematics
from .linalg import SMALL_BYTES, normal_equations

__all__ = ["SMALL_BYTES", "AbstractExecution", "Plain", "SequentialCPU", "default_execution"]


class AbstractExecution(eqx.Module):
    """An execution strategy of the IK loops (see the module docstring)."""

    @abc.abstractmethod
    def carry_jacobian(self, J) -> tuple:
        """J (m × n) as the tuple of row blocks a loop carries (stacked, they are J)."""

    @abc.abstractmethod
    def normal_equations(self, blocks: tuple, r) -> tuple[jax.Array, jax.Array]:
        """(JᵀJ, Jᵀr) of J given as :meth:`carry_jacobian`'s blocks: Σ_b (J_bᵀJ_b, J_bᵀr_b)."""

    @abc.abstractmethod
    def track_kinematics(self, kinematics: AbstractKinematics) -> AbstractKinematics:
        """The kinematics a trajectory's sequential loop evaluates."""

    @abc.abstractmethod
    def scan_points(self, point, carry, x_targets):
        """``lax.scan(point, carry, x_targets)``'s stacked outputs (a dict of arrays with leading
        axis S), where ``point(carry, x_target) -> (carry, fields)``."""


def _blockwise_normal_equations(blocks, r):
    JtJ, g, k = 0.0, 0.0, 0
    for B in blocks:
        a, b = normal_equations(B, r[k : k + B.shape[0]])
        JtJ, g, k = JtJ + a, g + b, k + B.shape[0]
    return JtJ, g


class SequentialCPU(AbstractExecution):
    """Loops whose buffers stay at most :data:`SMALL_BYTES` bytes, so that XLA:CPU runs their
    kernels in sequence (the default on CPU)."""

    def carry_jacobian(self, J):
        """Row blocks of at most :data:`SMALL_BYTES` bytes each (one row per block where a single
        row is larger)."""
        m, n = J.shape
        rows = max(1, SMALL_BYTES // (J.dtype.itemsize * n))
        return tuple(J[i : i + rows] for i in range(0, m, rows))

    def normal_equations(self, blocks, r):
        return _blockwise_normal_equations(blocks, r)

    def track_kinematics(self, kinematics):
        """:meth:`AbstractKinematics.sequential` (for a chain: prefix-product forward
        kinematics)."""
        return kinematics.sequential()

    def scan_points(self, point, carry, x_targets):
        """Points in chunks of K: a ``scan`` over chunks of a ``fori_loop`` over K points.

        Every buffer of the per-point body (the chunk's targets and results) stays at most
        :data:`SMALL_BYTES`; the per-chunk body has so few kernels that XLA:CPU runs it in
        sequence too despite its larger buffers (at most 8 kernels, its other rule). Per point, x
        goes into a (K, m) buffer, q and the scalar fields (as floats: integers and flags
        exactly) into one (K, n + F) buffer, both carried from chunk to chunk. The padded points
        after the last target repeat it, with whatever budget ``point`` gives them; they are
        dropped."""
        S, m = x_targets.shape
        dtype = x_targets.dtype
        shapes = jax.eval_shape(lambda: point(carry, x_targets[0])[1])
        kinds = {k: v.dtype for k, v in shapes.items() if k not in ("q", "x")}
        n_q = shapes["q"].shape[0]
        width = n_q + len(kinds)
        K = max(1, SMALL_BYTES // (dtype.itemsize * max(m, width)))
        C = -(-S // K)
        xt = jnp.concatenate([x_targets, jnp.broadcast_to(x_targets[-1:], (C * K - S, m))])

        def chunk(a, x_chunk):
            def one(j, a):
                carry, (QF, X) = a
                carry, fields = point(carry, jax.lax.dynamic_index_in_dim(x_chunk, j, 0, False))
                row = jnp.concatenate(
                    [fields["q"]] + [fields[k].astype(dtype)[None] for k in kinds]
                )
                return carry, (
                    jax.lax.dynamic_update_index_in_dim(QF, row, j, 0),
                    jax.lax.dynamic_update_index_in_dim(X, fields["x"], j, 0),
                )

            a = jax.lax.fori_loop(0, K, one, a)
            return a, a[1]

        bufs = (jnp.zeros((K, width), dtype), jnp.zeros((K, m), dtype))
        _, (QF, X) = jax.lax.scan(chunk, (carry, bufs), xt.reshape(C, K, m))
        QF = QF.reshape(C * K, width)[:S]
        fields = {"q": QF[:, :n_q], "x": X.reshape(C * K, m)[:S]}
        fields.update((k, QF[:, n_q + i].astype(kind)) for i, (k, kind) in enumerate(kinds.items()))
        return fields


class Plain(AbstractExecution):
    """The loops as written: J as one array, ``lax.scan`` over the points, the kinematics as
    given (the default on backends other than CPU)."""

    def carry_jacobian(self, J):
        return (J,)

    def normal_equations(self, blocks, r):
        return _blockwise_normal_equations(blocks, r)

    def track_kinematics(self, kinematics):
        return kinematics

    def scan_points(self, point, carry, x_targets):
        return jax.lax.scan(point, carry, x_targets)[1]


def default_execution() -> AbstractExecution:
    """:class:`SequentialCPU` when JAX's default backend is the CPU, else :class:`Plain`."""
    return SequentialCPU() if jax.default_backend() == "cpu" else Plain()
