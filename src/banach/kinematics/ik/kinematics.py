"""What an IK solver evaluates: an explicit kinematics object.

A kinematics object gives, at joint values q,

- ``pose(q) -> x``: the pose *measured on the arm the solver drives* (the 12-row output of a
  serial chain — 9 rotation entries row-major, then 3 position entries —, a planar 2-vector,
  anything 1-D);
- ``jacobian(q) -> J`` (m × n): the Jacobian of the model the controller *knows* (the exact one,
  or an approximate "canonical" one); the Jacobian-free solver never calls it;
- ``pose_and_jacobian(q) -> (x, J)``: both at once (one forward-kinematics pass for a chain);
- ``sequential()``: the variant to evaluate where the evaluations run one after the other
  (a trajectory on CPU, see :mod:`banach.kinematics.ik.execution`);
- ``bounds()``: the joint limits ``(lower, upper)`` (n,) each, or ``None`` (no limits known) —
  what a solver with ``limits="clip"`` projects onto (:mod:`banach.kinematics.ik.limits`).

The solvers use exactly what the object gives: two objects that compute the same functions give
the same numerics, whatever the functions are (bound methods of a chain or lambdas around them).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._checks import is_concrete, show
from ..chain import SerialChain

__all__ = ["AbstractKinematics", "ChainKinematics", "Functions"]


class AbstractKinematics(eqx.Module):
    """The pose, the Jacobian and both together at joint values q (see the module docstring)."""

    @abc.abstractmethod
    def pose(self, q) -> jax.Array:
        """The measured pose x (m,) at q (n,)."""

    @abc.abstractmethod
    def jacobian(self, q) -> jax.Array:
        """The model's Jacobian (m, n) at q."""

    @abc.abstractmethod
    def pose_and_jacobian(self, q) -> tuple[jax.Array, jax.Array]:
        """``(pose(q), jacobian(q))``."""

    @abc.abstractmethod
    def sequential(self) -> AbstractKinematics:
        """The same functions, in the form to evaluate in a sequential loop."""

    @property
    @abc.abstractmethod
    def has_jacobian(self) -> bool:
        """Whether :meth:`jacobian` is defined."""

    def bounds(self) -> tuple[jax.Array, jax.Array] | None:
        """The joint limits ``(lower, upper)``, each (n,) (±inf: no bound on that side), or
        ``None`` when the kinematics knows none (the default)."""
        return None


def _bounds(where, lower, upper, names=None):
    """``(lower, upper)`` as float64 arrays of one shape, checked: NaN or lower > upper raises
    ``ValueError`` naming the joint (at run time, through ``equinox.error_if``, when traced)."""
    if lower is None and upper is None:
        return None, None
    if lower is None or upper is None:
        raise ValueError(
            f"{where}: lower={lower!r}, upper={upper!r}: give both joint limits or neither"
        )
    lower = jnp.asarray(lower, dtype=jnp.float64)
    upper = jnp.asarray(upper, dtype=jnp.float64)
    if lower.ndim != 1 or lower.shape != upper.shape:
        raise ValueError(
            f"{where}: lower has shape {lower.shape}, upper {upper.shape}: must be two 1-D "
            "arrays of one entry per joint"
        )
    if is_concrete(lower, upper):
        lo, up = np.asarray(lower), np.asarray(upper)
        bad = np.nonzero(np.isnan(lo) | np.isnan(up) | (lo > up))[0]
        if bad.size:
            i = int(bad[0])
            joint = f"joint {names[i]!r} (index {i})" if names else f"joint {i}"
            raise ValueError(
                f"{where}: {joint} has limits lower={show(lo[i])}, upper={show(up[i])}: must be "
                "numbers (±inf allowed, not NaN) with lower <= upper"
            )
    else:
        lower = eqx.error_if(
            lower,
            jnp.any(jnp.isnan(lower) | jnp.isnan(upper) | (lower > upper)),
            f"{where}: lower, upper: must be joint limits with lower <= upper, not NaN "
            "(checked at run time)",
        )
    return lower, upper


class Functions(AbstractKinematics):
    """Kinematics from two functions: ``f(q) -> x`` (the measured pose) and ``jac(q) -> J`` (the
    model's Jacobian; ``None`` for the Jacobian-free solver). ``pose_and_jacobian`` calls both;
    ``sequential()`` is itself. The functions may be equinox modules (their arrays are then data
    of the compiled solver: arms that differ only in parameters share one executable).

    ``lower``, ``upper`` (optional, both or neither): the joint limits, 1-D of one entry per
    joint (±inf: no bound on that side), returned by :meth:`bounds`; NaN or lower > upper raises
    ``ValueError`` naming the joint (its index).
    """

    f: object
    jac: object = None
    lower: jax.Array | None = None
    upper: jax.Array | None = None

    def __init__(self, f, jac=None, lower=None, upper=None):
        if not callable(f):
            raise TypeError(f"Functions: f={f!r}: must be a callable q -> x (the measured pose)")
        if jac is not None and not callable(jac):
            raise TypeError(
                f"Functions: jac={jac!r}: must be a callable q -> J (m × n) or None "
                "(Jacobian-free solvers only)"
            )
        self.f = f
        self.jac = jac
        self.lower, self.upper = _bounds("Functions", lower, upper)

    def bounds(self):
        return None if self.lower is None else (self.lower, self.upper)

    def pose(self, q):
        return self.f(q)

    def jacobian(self, q):
        if self.jac is None:
            raise ValueError("Functions: jac=None: this solver needs jac(q) -> J of shape (m, n)")
        return self.jac(q)

    def pose_and_jacobian(self, q):
        return self.pose(q), self.jacobian(q)

    def sequential(self):
        return self

    @property
    def has_jacobian(self) -> bool:
        return self.jac is not None


class ChainKinematics(AbstractKinematics):
    """A :class:`banach.kinematics.SerialChain`'s 12-row output and its analytic Jacobian
    (the exact-model case: the pose is measured on the same chain whose Jacobian is used).

    ``pose_and_jacobian`` is :meth:`SerialChain.output_and_jacobian` (one joint-by-joint pass,
    equal to the two separate calls), or with ``prefix=True`` the prefix-product form
    ``SerialChain._output_and_jacobian_prefix`` (equal to round-off, fewer kernels; what
    ``sequential()`` gives). ``pose`` and ``jacobian`` alone are always the joint-by-joint ones.
    For a pose measured on another arm than the model, use :class:`Functions`
    (``Functions(exact.output, model.jacobian)``).
    """

    chain: SerialChain
    prefix: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if not isinstance(self.chain, SerialChain):
            raise TypeError(
                f"ChainKinematics: chain={type(self.chain).__name__}: must be a "
                "banach.kinematics.SerialChain (for other functions use Functions(f, jac))"
            )
        if not isinstance(self.prefix, bool):
            raise TypeError(f"ChainKinematics: prefix={self.prefix!r}: must be True or False")

    def pose(self, q):
        return self.chain.output(q)

    def jacobian(self, q):
        return self.chain.jacobian(q)

    def pose_and_jacobian(self, q):
        if self.prefix:
            return self.chain._output_and_jacobian_prefix(q)
        return self.chain.output_and_jacobian(q)

    def sequential(self):
        return ChainKinematics(self.chain, prefix=True)

    def bounds(self):
        """The chain's ``lower``, ``upper`` (checked by :class:`SerialChain`, naming the joint)."""
        return self.chain.lower, self.chain.upper

    @property
    def has_jacobian(self) -> bool:
        return True
