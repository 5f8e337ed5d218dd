"""Joint limits in the IK solvers: the ``limits`` option and the box helpers.

The bounds come from the kinematics object (:meth:`AbstractKinematics.bounds
<banach.kinematics.ik.AbstractKinematics.bounds>`): a :class:`~banach.kinematics.ik.ChainKinematics`
has its chain's ``lower``/``upper`` (read from the URDF for a robot of
:mod:`banach.kinematics.robots`), a :class:`~banach.kinematics.ik.Functions` the ``lower``/``upper``
it was given. A solver's ``limits`` (static) says what it does with them:

- ``"none"`` (the default): nothing; the iteration is the unconstrained one (the thesis's);
- ``"clip"``: every iterate is projected onto the box [lower, upper], P(q)_i = min(max(q_i,
  lower_i), upper_i): the start q0 once, then every trial point of an inner step (for
  Levenberg–Marquardt the projected step is judged by its own predicted decrease, see
  :class:`~banach.kinematics.ik.LevenbergMarquardt`). Every q the solver reports then lies in the
  box. An infinite bound is no bound (P leaves that side open).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["LIMITS", "limits_option", "project", "within_limits"]

#: the values of a solver's ``limits`` option
LIMITS = ("none", "clip")


def limits_option(where: str):
    """The field converter of a solver's ``limits``: one of :data:`LIMITS`."""

    def convert(value):
        if not isinstance(value, str) or value not in LIMITS:
            raise ValueError(
                f"{where}: limits={value!r}: must be one of {', '.join(map(repr, LIMITS))}"
            )
        return value

    return convert


def limits_field(where: str):
    """A solver's ``limits`` field: static, keyword-only, default ``"none"``."""
    return eqx.field(static=True, default="none", kw_only=True, converter=limits_option(where))


def limited(solver, problem, q) -> jax.Array:
    """q projected onto the joint limits when ``solver.limits == "clip"``, q itself with
    ``"none"``."""
    return q if solver.limits == "none" else project(problem.kinematics, q)


def check_bounds(where: str, limits: str, kinematics, n: int) -> None:
    """Static check at a solve's boundary: with ``limits="clip"`` the kinematics must have bounds
    of n entries."""
    if limits == "none":
        return
    bounds = kinematics.bounds()
    if bounds is None:
        raise ValueError(
            f"{where}: limits={limits!r} needs joint limits from the kinematics: "
            f"{type(kinematics).__name__} has none (pass Functions(f, jac, lower=..., upper=...), "
            "or use ChainKinematics(chain) with the chain's limits)"
        )
    for name, b in zip(("lower", "upper"), bounds):
        if jnp.shape(b) != (n,):
            raise ValueError(
                f"{where}: kinematics' {name} bounds have shape {jnp.shape(b)}: must be ({n},) "
                "(one per joint)"
            )


def project(kinematics, q) -> jax.Array:
    """P(q): q clipped to the kinematics' box [lower, upper] (q itself without bounds)."""
    bounds = kinematics.bounds()
    if bounds is None:
        return q
    return jnp.clip(q, bounds[0], bounds[1])


def within_limits(kinematics, q) -> jax.Array:
    """Whether every joint of q lies in [lower, upper] (True without bounds); ``q`` (..., n)."""
    bounds = kinematics.bounds()
    if bounds is None:
        return jnp.ones(jnp.shape(q)[:-1], bool)
    return jnp.all((q >= bounds[0]) & (q <= bounds[1]), axis=-1)
