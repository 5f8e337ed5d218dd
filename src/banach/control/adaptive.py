"""FPT-based adaptive tracking control (SPEC §3; thesis §2.3, §3.4).

One control step at Δt:

1. the kinematic tracking law gives the *desired* highest derivative r_des from the nominal
   (x_N, ẋ_N, …) and the measured state;
2. a fixed point transformation (RFPT §1.4 or Dineva §1.1) *deforms* it, using the deformed
   value and the *realised* response of the previous step: r_def = G(r_def_prev, r_real_prev, r_des);
3. the approximate model's inverse turns r_def into the control force u;
4. the exact plant moves; its realised highest derivative is observed for the next step.

Without a deformation (``deformation=None`` or ``adaptive=False``) the same law drives the
approximate inverse directly: the non-adaptive controller the thesis compares against (Fig 3.4).

Actuator limits and wind-up: with ``u_limits = (u_min, u_max)`` the input is clipped; the deformation state then
stores the response the *approximate model* predicts for the clipped input (back-calculation),
so the fixed-point iteration continues from the value the actuator could realise instead of
integrating an unreachable one.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..integrate import euler_step
from ..models.base import Plant
from ..tracking import TrackingLaw


class AdaptiveState(NamedTuple):
    """What the adaptive loop carries from step to step."""

    r_def: jax.Array  # previous deformed value
    r_real: jax.Array  # previous realised (observed) response
    integ: jax.Array  # ∫(x_N − x) dt of the tracking law
    primed: jax.Array  # bool: a previous (r_def, r_real) pair exists


class StepRecord(NamedTuple):
    """Per-step signals of the adaptive loop (SPEC §3: desired, deformed, realised)."""

    u: jax.Array
    r_des: jax.Array
    r_def: jax.Array
    r_real: jax.Array


class AdaptiveController(eqx.Module):
    """Tracking law + FPT deformation + approximate inverse model.

    ``deformation`` is any callable ``(r_def_prev, r_real_prev, r_des) -> r_def`` (e.g.
    :class:`banach.fpt.RFPT`, :class:`banach.fpt.Dineva`); ``None`` gives the non-adaptive loop.
    """

    model: Plant
    law: TrackingLaw
    deformation: eqx.Module | None = None
    u_limits: tuple[float, float] | None = eqx.field(static=True, default=None)

    def init(self) -> AdaptiveState:
        n = self.model.n_dof
        zeros = jnp.zeros(n, dtype=jnp.float64)
        return AdaptiveState(zeros, zeros, self.law.init(n), jnp.array(False))

    def control(self, t, x, nominal, state: AdaptiveState, dt, adaptive=True):
        """Steps 1–3: returns ``(u, r_des, r_def, state)``; ``state`` awaits :meth:`observe`.

        ``nominal`` is (x_N, ẋ_N, …, x_N^(k)) stacked as shape (k + 1, n_dof);
        ``adaptive`` (a bool, may be traced) switches the deformation on.
        """
        r_des, integ = self.law.desired(nominal, x, state.integ, dt)
        if self.deformation is None:
            r_def = r_des
        else:
            deformed = self.deformation(state.r_def, state.r_real, r_des)
            r_def = jnp.where(jnp.logical_and(adaptive, state.primed), deformed, r_des)
        u = self.model.inverse(t, x, r_def)
        r_eff = r_def
        if self.u_limits is not None:
            u_raw, u = u, jnp.clip(u, *self.u_limits)
            # anti-windup: remember the deformed value the clipped input corresponds to
            r_eff = jnp.where(u != u_raw, self.model.response(t, x, u), r_def)
        return u, r_des, r_def, state._replace(r_def=r_eff, integ=integ)

    def observe(self, state: AdaptiveState, r_real) -> AdaptiveState:
        """Step 4: store the realised response for the next deformation."""
        return state._replace(r_real=r_real, primed=jnp.array(True))


def nominal_derivatives(x_nom, dt, order):
    """Stack x_N and its forward-difference derivatives up to ``order``.

    ``x_nom`` has shape (T + order, n); returns (T, order + 1, n) with
    ``out[j, i] = Δ^i x_N[j] / Δt^i`` — consistent with the Euler discretisation.
    """
    x_nom = jnp.asarray(x_nom, dtype=jnp.float64)
    T = x_nom.shape[0] - order
    rows = [x_nom[:T]]
    diff = x_nom
    for i in range(1, order + 1):
        diff = jnp.diff(diff, axis=0)
        rows.append(diff[:T] / dt**i)
    return jnp.stack(rows, axis=1)


def simulate_tracking(controller: AdaptiveController, plant: Plant, x0, nominal, dt,
                      *, adaptive_from: int = 0, t0=0.0, step=euler_step):
    """Run the adaptive (or non-adaptive) closed loop over the whole nominal, in one ``lax.scan``.

    ``nominal`` has shape (T, k + 1, n_dof) (see :func:`nominal_derivatives`); the deformation is
    active from step ``adaptive_from`` on. Returns ``(x, StepRecord)`` with ``x`` of shape
    (T + 1, n_state) (initial state first) and per-step records of length T.
    """
    x0 = jnp.asarray(x0, dtype=jnp.float64)

    def body(carry, inputs):
        x, state = carry
        n, nom = inputs
        t = t0 + n * dt
        u, r_des, r_def, state = controller.control(t, x, nom, state, dt, n >= adaptive_from)
        r_real = plant.response(t, x, u)
        x_next = step(plant, t, x, u, dt)
        return (x_next, controller.observe(state, r_real)), (x_next, StepRecord(u, r_des, r_def, r_real))

    steps = jnp.arange(nominal.shape[0])
    _, (xs, rec) = jax.lax.scan(body, (x0, controller.init()), (steps, nominal))
    return jnp.concatenate([x0[None], xs]), rec
