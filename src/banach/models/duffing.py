"""Duffing oscillator (thesis §3.5, eq. 3.6, Table 3.2)."""

from __future__ import annotations


from .base import Plant, parameter, positive


class Duffing(Plant):
    """m q̈ = −k q − l q³ − b q̇ + u (3.6a). State x = [q, q̇]."""

    order = 2
    m: float = parameter("Duffing", "m", positive, "a finite mass > 0")
    k: float = parameter("Duffing", "k")
    l: float = parameter("Duffing", "l")  # noqa: E741 (the thesis's name)
    b: float = parameter("Duffing", "b")

    def response(self, t, x, u):
        q, qd = x[:1], x[1:]
        return (-self.k * q - self.l * q**3 - self.b * qd + u) / self.m

    def inverse(self, t, x, r):
        q, qd = x[:1], x[1:]
        return self.m * r + self.k * q + self.l * q**3 + self.b * qd


#: Table 3.2, "Exact" column.
DUFFING_EXACT = Duffing(m=1.0, k=100.0, l=0.5, b=1.2)
#: Table 3.2, "Approximate" column.
DUFFING_APPROX = Duffing(m=1.2, k=120.0, l=0.6, b=1.5)
#: Table 3.2, "Traj. Generators" column.
DUFFING_GENERATOR = Duffing(m=0.9, k=90.0, l=0.4, b=0.7)
