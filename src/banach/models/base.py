"""The plant interface (SPEC §2).

A plant is an immutable equinox module holding its parameters. Its state is
``x = [q, q̇, …, q^(k-1)]`` stacked into one vector for a plant of order ``k`` with
``n_dof`` degrees of freedom (first-order plants: ``x`` is the whole state). Every function
takes ``(t, x, u)`` in that order, everywhere in banach.

A user plant subclasses :class:`Plant`, sets ``order``, ``n_dof`` and ``n_u`` and writes
:meth:`Plant.response` (the highest time derivative). ``dynamics`` and — for plants affine in
``u`` — ``inverse`` follow automatically.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp


def as_f64(value):
    """Field converter: parameters become float64 arrays (no weak types, tracers allowed)."""
    return jnp.asarray(value, dtype=jnp.float64)


class Plant(eqx.Module):
    """Abstract plant ``q^(k) = f(t, x, u)``.

    Subclasses define the class variables ``order`` (k), ``n_dof`` (dimension of q) and
    ``n_u`` (number of inputs) and the method :meth:`response`.
    """

    order: ClassVar[int] = 1
    n_dof: ClassVar[int] = 1
    n_u: ClassVar[int] = 1

    @property
    def n_state(self) -> int:
        """Length of the state vector ``x`` (``order · n_dof``)."""
        return self.order * self.n_dof

    @abc.abstractmethod
    def response(self, t, x, u):
        """The highest derivative ``q^(k)`` — what the sensors of the adaptive loop observe."""

    def dynamics(self, t, x, u):
        """Continuous-time state derivative ``ẋ = (q̇, …, q^(k-1), q^(k))``."""
        if self.order == 1:
            return self.response(t, x, u)
        return jnp.concatenate([x[self.n_dof:], self.response(t, x, u)])

    def inverse(self, t, x, r):
        """Input ``u`` that makes the response equal ``r`` (the model inverse of the adaptive loop).

        The default is exact for plants affine in ``u``: ``u = B⁻¹ (r − f(t, x, 0))`` with
        ``B = ∂f/∂u`` by autodiff (square ``B`` required; least squares otherwise). Override for
        plants that are not affine in ``u``.
        """
        u0 = jnp.zeros(self.n_u, dtype=jnp.result_type(x))
        f0 = self.response(t, x, u0)
        B = jax.jacfwd(lambda u: self.response(t, x, u))(u0)
        rhs = jnp.asarray(r, dtype=f0.dtype) - f0
        if self.n_u == self.n_dof:
            return jnp.linalg.solve(B, rhs)
        return jnp.linalg.lstsq(B, rhs)[0]

    def output(self, x):
        """The tracked output y — by default the generalised coordinates ``q``."""
        return x[: self.n_dof]

    def position(self, x):
        """The generalised coordinates ``q`` (first ``n_dof`` entries of the state)."""
        return x[: self.n_dof]
