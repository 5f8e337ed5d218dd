"""Van der Pol oscillator (thesis §3.4, eq. 3.4, Table 3.1)."""

from __future__ import annotations


from .base import Plant, nonzero, parameter, positive


class VanDerPol(Plant):
    """ẍ = (−k x − b (x² − d) ẋ − c x³ + e u) / m (3.4).

    k, c > 0: a spring that strengthens with extension; b > 0: damping for x² > d and
    excitation for x² < d (x ≡ 0 is unstable); e: sensitivity to the control force u (N).
    State x = [x, ẋ].
    """

    order = 2
    m: float = parameter("VanDerPol", "m", positive, "a finite mass > 0")
    k: float = parameter("VanDerPol", "k")
    b: float = parameter("VanDerPol", "b")
    d: float = parameter("VanDerPol", "d")
    c: float = parameter("VanDerPol", "c")
    e: float = parameter(
        "VanDerPol", "e", nonzero, "a finite nonzero number (the inverse divides by e)"
    )

    def response(self, t, x, u):
        q, qd = x[:1], x[1:]
        return (-self.k * q - self.b * (q**2 - self.d) * qd - self.c * q**3 + self.e * u) / self.m

    def inverse(self, t, x, r):
        q, qd = x[:1], x[1:]
        return (self.m * r + self.k * q + self.b * (q**2 - self.d) * qd + self.c * q**3) / self.e


#: Table 3.1, "Exact" column: the simulated system.
VDP_EXACT = VanDerPol(m=1.0, k=100.0, b=1.2, d=1.0, c=0.5, e=2.0)
#: Table 3.1, "Approx." column: the controller's model.
VDP_APPROX = VanDerPol(m=2.0, k=130.0, b=1.5, d=1.3, c=0.8, e=1.5)
#: Table 3.1, "Traj. generator" column: makes the nominal trajectory (driven by F = 300 N).
VDP_GENERATOR = VanDerPol(m=3.0, k=140.0, b=2.0, d=3.0, c=0.6, e=1.0)
