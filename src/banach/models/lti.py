"""First-order LTI plant (thesis §2.3.1, eq. 2.13): ẋ = −c·x + d·u."""

from __future__ import annotations


from .base import Plant, nonzero, parameter


class FirstOrderLTI(Plant):
    """ẋ = −c x + d u (2.13); x in m, u in N, c in 1/s, d in m/(s·N).

    Physically a small mass on a linear spring in a viscous fluid whose acceleration phase
    is neglected (thesis §2.3.1).
    """

    c: float = parameter("FirstOrderLTI", "c")
    d: float = parameter(
        "FirstOrderLTI", "d", nonzero, "a finite nonzero number (the inverse divides by d)"
    )

    def response(self, t, x, u):
        return -self.c * x + self.d * u

    def inverse(self, t, x, r):
        return (r + self.c * x) / self.d


#: The simulated system, thesis §2.3.1: c_E = 2 1/s, d_E = 5 m/(s·N).
LTI_EXACT = FirstOrderLTI(c=2.0, d=5.0)
#: Under-estimated approximate model ("simulation series 1"): (c_A, d_A) = (1, 4).
LTI_APPROX_UNDER = FirstOrderLTI(c=1.0, d=4.0)
#: Over-estimated approximate model ("simulation series 2"): (c_A, d_A) = (3, 6).
LTI_APPROX_OVER = FirstOrderLTI(c=3.0, d=6.0)
