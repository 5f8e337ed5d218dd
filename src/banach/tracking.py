"""Kinematic tracking laws (thesis §2.3, §3.4; Kósi's FPTControl.jl ``KB``): the *desired* highest
derivative.

With the tracking error e = x_N − x (nominal minus realised), a law of order r prescribes
the error dynamics (d/dt + Λ)^r e = 0 (PD type) or (d/dt + Λ)^(r+1) ∫e = 0 (PID type):

    PD:   x_des^(r) = x_N^(r) + Σ_{k=0}^{r-1} C(r, k)   Λ^(r-k)   e^(k)
    PID:  x_des^(r) = x_N^(r) + Σ_{k=0}^{r}   C(r+1, k) Λ^(r+1-k) e^(k-1),   e^(-1) = ∫e dt

Order 1: P  ẋ_des = ẋ_N + Λ e;   PI  ẋ_des = ẋ_N + 2Λ e + Λ² ∫e.
Order 2: PD ẍ_des = ẍ_N + 2Λ ė + Λ² e (thesis §3.7);  PID ẍ_des = ẍ_N + 3Λ ė + 3Λ² e + Λ³ ∫e.
"""

from __future__ import annotations

from math import comb

import equinox as eqx
import jax.numpy as jnp

from ._checks import as_f64, checker, positive
from .integrate import check_dt


class TrackingLaw(eqx.Module):
    """A PD- or PID-type kinematic tracking law of order ``order`` with rate Λ (1/s).

    State in, state out: :meth:`init` gives the integral of the error (zeros), :meth:`desired`
    returns the desired highest derivative and the updated integral. ``Lambda`` must be a
    finite rate > 0 (the error decays like exp(−Λt); checked at construction, with
    ``equinox.error_if`` when built from a traced value), ``order`` an int >= 1.
    """

    Lambda: float = eqx.field(
        converter=checker(
            "TrackingLaw", "Lambda", positive, "a finite rate > 0 (1/s)", convert=as_f64
        )
    )
    order: int = eqx.field(static=True, default=1)
    integral: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if not isinstance(self.order, int) or isinstance(self.order, bool) or self.order < 1:
            raise ValueError(f"TrackingLaw: order={self.order!r}: must be an integer >= 1")
        if not isinstance(self.integral, bool):
            raise TypeError(f"TrackingLaw: integral={self.integral!r}: must be True or False")

    def init(self, n_dof: int):
        """The error integral ∫e dt at the start (zeros)."""
        return jnp.zeros(n_dof, dtype=jnp.float64)

    def desired(self, nominal, x, integ, dt):
        """Desired highest derivative.

        ``nominal`` holds x_N, ẋ_N, …, x_N^(r) stacked as shape (r + 1, n_dof); ``x`` is the
        measured state [q, …, q^(r-1)]; ``integ`` the running ∫e (updated by explicit Euler
        with the current error *after* use). Returns ``(x_des^(r), integ_next)``.
        """
        dt = check_dt("TrackingLaw.desired", dt, traced=False)
        r, lam = self.order, self.Lambda
        n = nominal.shape[-1]
        if nominal.ndim != 2 or nominal.shape[0] != r + 1 or jnp.shape(x) != (r * n,):
            raise ValueError(
                f"TrackingLaw.desired: nominal has shape {nominal.shape} and x shape "
                f"{jnp.shape(x)}: "
                f"an order-{r} law needs nominal of shape ({r + 1}, n_dof) and x of shape ({r} * "
                "n_dof,)"
            )
        errors = nominal[:r] - x.reshape(r, n)  # e, ė, …, e^(r-1)
        if self.integral:
            terms = [comb(r + 1, 0) * lam ** (r + 1) * integ]
            terms += [comb(r + 1, k + 1) * lam ** (r - k) * errors[k] for k in range(r)]
        else:
            terms = [comb(r, k) * lam ** (r - k) * errors[k] for k in range(r)]
        return nominal[r] + sum(terms), integ + dt * errors[0]
