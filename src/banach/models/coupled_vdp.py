"""Two nonlinearly coupled van der Pol oscillators (our model for thesis §3.6 and its ref [A.6]).

The thesis names the system ("two coupled van der Pol oscillators", a 2-DoF, 2nd-order plant on
which the Jacobian-free FPI was "less successful") but gives neither the model nor its
parameters, and [A.6] was not found (in no public source we searched). This is our definition
(docs/decisions.md, "coupled-vdp-rhc"): two copies of the van der Pol oscillator (3.4), each
actuated by its own force, joined by a spring with a linear and a cubic part — the diffusive
coupling κ(x_j − x_i) of Rand & Holmes (1980) plus a hardening term γ(x_j − x_i)³ that makes the
coupling nonlinear:

    m_i ẍ_i = −k_i x_i − b_i (x_i² − d_i) ẋ_i − c_i x_i³
              + κ (x_j − x_i) + γ (x_j − x_i)³ + e_i u_i,        (i, j) ∈ {(1, 2), (2, 1)}.

The coupling force on oscillator 1 is minus that on oscillator 2 (Newton's third law: it
cancels in m_1ẍ_1 + m_2ẍ_2), it derives from the potential κΔ²/2 + γΔ⁴/4 of Δ = x_2 − x_1, and
with κ = γ = 0 the plant is two independent copies of (3.4). State x = [x_1, x_2, ẋ_1, ẋ_2],
input u = [u_1, u_2] (n_u = 2: square, so the adaptive layer's inverse model is exact).
"""

from __future__ import annotations

import jax.numpy as jnp

from .base import Plant, nonzero, parameter, positive


class CoupledVanDerPol(Plant):
    """Two van der Pol oscillators (3.4) coupled by κΔ + γΔ³, Δ = x_j − x_i (module docstring).

    ``m, k, b, d, c, e`` have one entry per oscillator (shape (2,)); ``kappa`` (N/m) and
    ``gamma`` (N/m³) are the coupling's linear and cubic stiffness.
    """

    order = 2
    n_dof = 2
    n_u = 2
    m: jnp.ndarray = parameter("CoupledVanDerPol", "m", positive, "finite masses > 0")
    k: jnp.ndarray = parameter("CoupledVanDerPol", "k")
    b: jnp.ndarray = parameter("CoupledVanDerPol", "b")
    d: jnp.ndarray = parameter("CoupledVanDerPol", "d")
    c: jnp.ndarray = parameter("CoupledVanDerPol", "c")
    e: jnp.ndarray = parameter(
        "CoupledVanDerPol", "e", nonzero, "finite nonzero numbers (the inverse divides by e)"
    )
    kappa: jnp.ndarray = parameter("CoupledVanDerPol", "kappa")
    gamma: jnp.ndarray = parameter("CoupledVanDerPol", "gamma")

    def __check_init__(self):
        for name in ("m", "k", "b", "d", "c", "e"):
            shape = jnp.shape(getattr(self, name))
            if shape not in ((), (2,)):
                raise ValueError(
                    f"CoupledVanDerPol: {name} must be a scalar or have shape (2,); got shape "
                    f"{shape}"
                )
        for name in ("kappa", "gamma"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(
                    f"CoupledVanDerPol: {name} must be a scalar; got shape "
                    f"{jnp.shape(getattr(self, name))}"
                )

    def coupling_force(self, q):
        """The coupling force on each oscillator, κΔ + γΔ³ with Δ = x_j − x_i (sums to 0)."""
        delta = q[::-1] - q
        return self.kappa * delta + self.gamma * delta**3

    def _free(self, q, qd):
        """m·ẍ without the input: the two oscillators' own forces plus the coupling."""
        own = -self.k * q - self.b * (q**2 - self.d) * qd - self.c * q**3
        return own + self.coupling_force(q)

    def response(self, t, x, u):
        q, qd = x[:2], x[2:]
        return (self._free(q, qd) + self.e * u) / self.m

    def inverse(self, t, x, r):
        q, qd = x[:2], x[2:]
        return (self.m * r - self._free(q, qd)) / self.e


#: Oscillators of Table 3.1, "Exact" column, both; coupling κ = 50 N/m, γ = 20 N/m³ (our choice).
COUPLED_VDP_EXACT = CoupledVanDerPol(
    m=1.0, k=100.0, b=1.2, d=1.0, c=0.5, e=2.0, kappa=50.0, gamma=20.0
)
#: Table 3.1, "Approx." column; coupling κ = 40 N/m, γ = 25 N/m³ (our choice: ≈ the same relative
#: error as the table's oscillator parameters).
COUPLED_VDP_APPROX = CoupledVanDerPol(
    m=2.0, k=130.0, b=1.5, d=1.3, c=0.8, e=1.5, kappa=40.0, gamma=25.0
)
#: Table 3.1, "Traj. generator" column; coupling κ = 60 N/m, γ = 15 N/m³ (our choice).
COUPLED_VDP_GENERATOR = CoupledVanDerPol(
    m=3.0, k=140.0, b=2.0, d=3.0, c=0.6, e=1.0, kappa=60.0, gamma=15.0
)
