r"""Non-quadratic cost terms (thesis §2.2, eqs (2.10)–(2.11); §3.7, eqs (3.13)–(3.15)).

A cost term maps an error array ``e`` (any shape) to **elementwise** penalty values of the same
shape; the caller sums them (and weights them, e.g. with B for the control term of (2.10), or with
Δt for a Riemann sum). Terms are small immutable :class:`equinox.Module` objects, so they are
pytrees: they can be passed through ``jax.jit`` / ``jax.vmap`` and their numeric parameters can be
arrays (swept or vmapped).

The thesis calls the parameters of these terms *format parameters*:

* ``A`` sets the **tolerated magnitude** of the error: ``|e| < A`` costs little (less than 1
  for the power term), ``|e| > A`` costs "drastically" more;
* ``alpha`` sets the **sharpness** of that transition: ``alpha = 1`` is proportional (a kink at
  0, "pure deviation prohibited"), ``alpha = 2`` quadratic, large ``alpha`` (6, 8) is almost a wall
  at ``|e| = A``. (``alpha < 1`` would penalise small deviations relatively more; the thesis
  mentions it, the power term allows it.)

Derivatives at zero error
-------------------------
Zero error happens whenever a state starts on its nominal, and the solvers need ∇Φ and ∇∇Φ there.
``|e/A|^alpha`` has a NaN Hessian at ``e = 0`` for ``alpha = 1`` and an infinite one for
``1 < alpha < 2``; a naive ``x ** p`` with ``x = 0`` gives NaN derivatives even where the true ones
are finite. Here:

* :class:`Power` smooths ``|s| → sqrt(s² + eps²)`` (documented bound below), or, with ``eps = 0``
  (allowed for ``alpha >= 2`` only), uses a guarded power whose first and second derivatives at 0
  are the exact ones;
* :class:`Tamed` needs no smoothing: its base ``e·tanh(e/W)/A ≈ e²/(W·A)`` is smooth, and the
  guarded power gives its exact first and second derivatives at 0.

Every term is tested for finite value, gradient and Hessian at ``e = 0`` for every ``alpha`` of the
thesis's experiment tables.
"""

from __future__ import annotations

import abc
from math import comb

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check, is_concrete

__all__ = ["CostTerm", "Power", "Tamed", "soft_sign"]

# Below this value the base of a guarded power is treated as 0. It only has to keep the
# derivatives of ``b**p`` (which contain ``b**(p - 2)``, p >= 0) far from overflow; the value
# error it causes is below ``_BASE_FLOOR`` (times a bounded factor), i.e. nothing in float64.
_BASE_FLOOR = 1e-100


# input checks (at the boundary, in ``__check_init__``: concrete values only, so a term built
# inside vmap, whose fields are tracers, is not checked; see banach._checks)
# ------------------------------------------------------------------------------------------------
def _require(cls_name: str, field: str, value, ok, allowed: str) -> None:
    """Raise ``ValueError`` naming ``field``, its ``value`` and what is ``allowed``."""
    check(cls_name, field, value, ok, allowed, traced=False)


# ------------------------------------------------------------------------------------------------
# safe elementary pieces
# ------------------------------------------------------------------------------------------------
def _guarded_power(b, p):
    r"""``b**p`` for ``b >= 0``, ``p >= 0``, with finite derivatives of all orders at ``b = 0``.

    Double-``where``: for ``b <= _BASE_FLOOR`` the result is the constant ``0**p`` (``1`` if
    ``p == 0``, else ``0``) with zero derivatives, and the power itself is only evaluated on a safe
    base. Used as a *factor* ``b(x) · b(x)**p = b**(1+p)`` with a base quadratic at its zero
    (``b ≈ c·x²``: ``s²`` in :class:`Power`, ``xi ≈ e²/(W·A)`` in :class:`Tamed`): then the first
    and second ``x``-derivatives at 0 are exact — ``0``, and ``b''(0)·0**p`` (``2c`` for
    ``p == 0``, ``0`` for ``p > 0``) — because the dropped derivatives of ``b**p`` are multiplied
    by ``b`` or ``b'``, both 0 there.
    """
    above = b > _BASE_FLOOR
    safe_b = jnp.where(above, b, 1.0)
    return jnp.where(above, safe_b**p, jnp.where(p == 0, 1.0, 0.0))


def soft_sign(e, W):
    r"""The "softened" sign of the thesis, ``tanh(e / W)`` (text before (3.14)).

    ``W > 0`` is the width of the transition (thesis: ``W = 0.1``, with ``W ≪ A``); ``|e| ≫ W``
    gives ``±1`` up to ``2·exp(-2|e|/W)``.
    """
    _require("soft_sign", "W", W, lambda v: v > 0, "a finite number > 0")
    return jnp.tanh(jnp.asarray(e) / W)


# ------------------------------------------------------------------------------------------------
# the interface
# ------------------------------------------------------------------------------------------------
class CostTerm(eqx.Module):
    """A cost term: error array ``e`` (any shape) → elementwise penalty, same shape.

    Concrete terms are small immutable modules; their ``__call__`` is jit/vmap/grad/hessian-safe,
    including at ``e = 0``. The caller sums (and weights) the elementwise values.
    """

    @abc.abstractmethod
    def __call__(self, e):
        """Elementwise penalty of the error ``e``; same shape as ``e``."""


# ------------------------------------------------------------------------------------------------
# power term (2.10)/(2.11)
# ------------------------------------------------------------------------------------------------
class Power(CostTerm):
    r"""Power penalty ``|e/A|^alpha`` of the thesis's cost (2.10)/(2.11).

    The tracking, control and terminal terms of (2.10)–(2.11) (T1DM; also the LTI example) are
    each ``|x/A_i|^{alpha_i}`` (the control term weighted by ``B`` outside this class). With
    ``s = e / A`` this class computes

    .. math::

        P_\varepsilon(s) = (s^2 + \varepsilon^2)^{\alpha/2} - \varepsilon^{\alpha},

    so ``P_eps(0) = 0``. ``eps`` is the smoothing **in scaled units**: the region
    ``|e| ≲ eps·A`` is the smoothed one. It makes the ``alpha = 1`` kink (LTI's ``A_1`` term)
    differentiable, with curvature ``1/(A²·eps)`` at ``e = 0``, and the infinite Hessian of
    ``1 < alpha < 2`` finite: in general ``d²P/de²(0) = alpha·eps^(alpha-2)/A²``.

    **Deviation bound** (``d(s) = P_eps(s) - |s|^alpha``), from the sub-/super-additivity of
    ``t ↦ t^{alpha/2}``:

    * ``alpha <= 2``: ``-eps^alpha <= d(s) <= 0`` for all ``s`` (``d → -eps^alpha`` as
      ``|s| → ∞`` for ``alpha < 2``, so the bound is sharp); relative to ``|s|^alpha`` it is at
      most ``(eps/|s|)^alpha``. With the default ``eps = 1e-6`` and ``alpha = 1`` that is an
      absolute ``1e-6`` (scaled units), i.e. ``1e-4`` relative at ``|s| = 1e-2``.
    * ``alpha >= 2``: ``0 <= d(s) <= (alpha/2)·eps²·(s² + eps²)^{alpha/2 - 1}``; relative to
      ``|s|^alpha`` at most ``(alpha/2)(eps/s)²(1 + (eps/s)²)^{alpha/2-1}``
      (``alpha = 2``: ``d ≡ 0``).

    ``eps = 0`` gives the exact ``|s|^alpha``; it is allowed only for ``alpha >= 2``, where the
    first and second derivatives at 0 are finite (computed as ``s²·(s²)^{alpha/2-1}`` with a
    guarded power, so they are exact: Hessian ``2/A²`` at 0 for ``alpha = 2``, ``0`` above).
    With ``eps > 0``, ``|s| <= eps`` is evaluated as ``eps^alpha·expm1((alpha/2)·log1p(s²/eps²))``
    (no cancellation; exactly 0 at ``s = 0``).

    Args:
        A: tolerated magnitude (format parameter), finite, ``> 0``.
        alpha: sharpness exponent (format parameter), finite, ``> 0``.
        eps: smoothing in scaled units, finite, ``>= 0`` (``0`` only for ``alpha >= 2``).

    Example:
        >>> import banach, jax.numpy as jnp
        >>> from banach.costs import Power
        >>> cost = Power(A=1.1, alpha=1.0)            # LTI tracking term
        >>> round(float(cost(jnp.array([2.2]))[0]), 6)   # |2.2/1.1|^1 - eps (bound above)
        1.999999
    """

    A: float
    alpha: float
    eps: float = 1e-6

    def __check_init__(self):
        name = type(self).__name__
        _require(name, "A", self.A, lambda v: v > 0, "a finite number > 0")
        _require(name, "alpha", self.alpha, lambda v: v > 0, "a finite number > 0")
        _require(name, "eps", self.eps, lambda v: v >= 0, "a finite number >= 0")
        if is_concrete(self.eps, self.alpha) and np.any(
            (np.asarray(self.eps) == 0) & (np.asarray(self.alpha) < 2)
        ):
            raise ValueError(
                f"{name}: eps=0 is allowed only for alpha >= 2 (|e/A|^alpha has an infinite or "
                f"NaN Hessian at e=0 below that); got eps={self.eps!r} with alpha={self.alpha!r}. "
                "Use eps > 0 (default 1e-6)."
            )

    def __call__(self, e):
        s = jnp.asarray(e) / self.A
        s2 = s * s
        alpha, eps = _static_scalar(self.alpha), _static_scalar(self.eps)
        if (
            alpha is not None
            and eps is not None
            and eps > 0
            and 2 <= alpha < 2 * (_SPLIT_MAX_N + 1)
        ):
            # known at trace time, alpha >= 2: the split form, integer part by multiplications
            # (below 2 there is no integer part to split off; the general form keeps its
            # correctly rounded pow, which the deviation bound's tests need to the ulp)
            return _split_smoothed_power(s2, eps * eps, alpha / 2)
        q = jnp.asarray(self.alpha, dtype=s.dtype) / 2
        if isinstance(self.eps, (int, float)) and self.eps > 0:  # known smoothed: one branch
            return _smoothed_power(s2, self.eps * self.eps, q)
        # eps may be 0 (alpha >= 2) or traced: |s|^alpha = s² · (s²)^(alpha/2 - 1) with a guarded
        # power, selected where eps == 0; the smoothed branch runs on a safe eps there, so the
        # discarded branch never produces NaN derivatives either.
        eps = jnp.asarray(self.eps, dtype=s.dtype)
        safe_eps = jnp.where(eps > 0, eps, 1.0)
        smoothed = _smoothed_power(s2, safe_eps * safe_eps, q)
        exact = s2 * _guarded_power(s2, jnp.maximum(q - 1, 0.0))
        return jnp.where(eps > 0, smoothed, exact)


def _smoothed_power(s2, eps2, q):
    r"""``(s² + eps²)^q − eps^{2q}`` for ``eps > 0``, without cancellation near ``s = 0``.

    For ``s² <= eps²`` it is evaluated as ``eps^{2q}·expm1(q·log1p(s²/eps²))`` (relative accuracy
    in the smoothed region, exactly 0 at ``s = 0``); above, directly. Both branches are smooth
    and finite everywhere, so the ``where`` passes finite derivatives from either side.
    """
    r = s2 / eps2
    near = eps2**q * jnp.expm1(q * jnp.log1p(r))
    far = (s2 + eps2) ** q - eps2**q
    return jnp.where(r <= 1, near, far)


#: the largest integer part n of alpha/2 that :func:`_split_smoothed_power` expands into n
#: multiplications (above it the general form, one ``pow``)
_SPLIT_MAX_N = 16


def _static_scalar(value):
    """``value`` as a Python float when it is known at trace time and a scalar (a Python or
    NumPy number, or a concrete 0-d array), else None (a tracer, or an array of parameters)."""
    if isinstance(value, jax.core.Tracer):
        return None
    v = np.asarray(value)
    if v.ndim != 0 or not np.issubdtype(v.dtype, np.number):
        return None
    return float(v)


def _split_smoothed_power(s2, eps2, q):
    r"""``(s² + eps²)^q − eps^{2q}`` for Python floats ``q >= 1``, ``eps2 > 0``: the same value as
    :func:`_smoothed_power` (to a few ulp), with far fewer transcendental functions.

    With ``q = n + f`` (n = ⌊q⌋, 0 <= f < 1) and ``r = s²/eps²``,

    .. math::

        (s^2+\varepsilon^2)^q - \varepsilon^{2q} = \varepsilon^{2f}\left[P_n\,(1 + m) +
        \varepsilon^{2n} m\right], \quad P_n = \sum_{k=1}^{n} \binom{n}{k}\varepsilon^{2(n-k)}
        s^{2k}, \quad m = \operatorname{expm1}(f\operatorname{log1p}(r)),

    where ``P_n = (s² + eps²)^n − eps^{2n}`` is a polynomial in ``s²`` (Horner; for integer q,
    e.g. alpha = 8, the whole term) and ``m = (1 + r)^f − 1``. Every term is ``>= 0``: no
    cancellation anywhere (``P_n``, ``m`` and the value are exactly 0 at ``s = 0``), one ``log1p``
    and one ``expm1`` for non-integer q and none for integer q, against a ``pow`` of each branch
    (value, first and second derivative: three more) in the general form. XLA:CPU compiles a
    float64 ``pow`` and ``log`` (also inside ``log1p``) to one scalar C-library call per element
    (≈ 14 and 6–8 ns measured here; ``exp``, ``expm1``, ``tanh`` are inline polynomials, a
    multiplication < 0.5 ns): they dominated the batched FPI solves (docs/performance.md,
    fpi-solve). Overflow sets in where ``(s² + eps²)^q`` itself overflows (``P_n`` has no ``r^n``).
    """
    n = int(np.floor(q))
    f = q - n
    acc = jnp.ones_like(s2)  # C(n, n)
    for k in range(n - 1, 0, -1):
        acc = comb(n, k) * eps2 ** (n - k) + s2 * acc
    pn = s2 * acc
    if f == 0:
        return pn
    m = jnp.expm1(f * jnp.log1p(s2 / eps2))
    return eps2**f * (pn * (m + 1.0) + eps2**n * m)


# ------------------------------------------------------------------------------------------------
# tamed term (3.14), optional (3.15) derivative
# ------------------------------------------------------------------------------------------------
def _xi(e, A, W):
    """The base of (3.14)/(3.15): ``xi = e·tanh(e/W)/A >= 0`` (≈ ``e²/(W·A)`` near 0)."""
    return e * jnp.tanh(e / W) / A


def _tamed_exact(e, A, alpha, M, W):
    r"""``log(1 + M·xi^alpha)`` with ``xi^alpha = xi · xi^(alpha-1)`` guarded at ``xi = 0``."""
    xi = _xi(e, A, W)
    return jnp.log1p(M * xi * _guarded_power(xi, alpha - 1))


def _tamed_soft_slope(e, A, alpha, M, W):
    r"""The approximate derivative (3.15).

    ``tanh(e/W)·M·alpha·xi^(alpha-1)/A / (1 + M·xi^alpha)``, with ``xi^(alpha-1)`` guarded at 0.
    """
    xi = _xi(e, A, W)
    g = _guarded_power(xi, alpha - 1)  # xi^(alpha-1)
    return jnp.tanh(e / W) * M * alpha * g / A / (1 + M * xi * g)


@jax.custom_jvp
def _tamed_soft(e, A, alpha, M, W):
    return _tamed_exact(e, A, alpha, M, W)


@_tamed_soft.defjvp
def _tamed_soft_jvp(primals, tangents):
    e, A, alpha, M, W = primals
    de, dA, dalpha, dM, dW = tangents
    # Exact sensitivities to the parameters (e held fixed); (3.15) for the sensitivity to e.
    value, d_params = jax.jvp(
        lambda A_, a_, M_, W_: _tamed_exact(e, A_, a_, M_, W_),
        (A, alpha, M, W),
        (dA, dalpha, dM, dW),
    )
    return value, d_params + _tamed_soft_slope(e, A, alpha, M, W) * de


class Tamed(CostTerm):
    r"""Tamed penalty (3.14): ``h(e) = log(1 + M·[e·tanh(e/W)/A]^alpha)``.

    The thesis (§3.7, van der Pol) "bounds" the power term by a logarithm and replaces
    ``|e| = e·sign(e)`` by ``e·tanh(e/W)`` (the soft sign, ``0 < W ≪ A``), so that

    .. math::

        \xi = \frac{e \tanh(e/\mathcal{W})}{A}, \qquad h(e) = \log(1 + \mathcal{M}\xi^{\alpha}).

    ``xi >= 0`` for every real ``e``; ``h`` grows like ``alpha·log|e/A|`` for large errors
    (``M > 0`` keeps it treatable there) and ``xi ≈ e²/(W·A)`` is smooth at 0. Format parameters:
    ``A`` the tolerated magnitude, ``alpha`` the sharpness (thesis: ``A_x = 0.6``,
    ``alpha_x = 6``), ``M = 0.6`` and ``W = 0.1`` "experimentally chosen".

    **Derivatives at 0** are exact: ``dh/de(0) = 0``; ``d²h/de²(0) = 2M/(W·A)`` for
    ``alpha = 1`` and ``0`` for ``alpha > 1`` (``xi^alpha ~ e^{2 alpha}``). They are computed
    without smoothing: for ``alpha = 1`` no power at all, for ``alpha > 1`` a double-``where``
    guarded ``xi^(alpha-1)`` (exact here because the true derivatives vanish).

    **soft_sign_derivative** (static): if ``True``, the derivative of the term with respect to
    ``e`` is the thesis's approximation (3.15) instead of the exact one (values are unchanged):

    .. math::

        \frac{dh}{de} \approx \tanh(e/\mathcal{W})\,
        \frac{\mathcal{M}\alpha\,\xi^{\alpha-1} A^{-1}}{1 + \mathcal{M}\xi^{\alpha}}.

    This is an *approximation* of the derivative, not the derivative: it drops the
    ``(e/W)·sech²(e/W)`` part of ``d(e·tanh(e/W))/de``, so its relative difference from the exact
    derivative is ``u·sech²u / (tanh u + u·sech²u)`` with ``u = |e|/W`` — independent of ``A``,
    ``M`` and ``alpha``: 49.3 % at ``e = 0.02``, 35.5 % at ``0.1``, 2.89 % at ``0.3``
    (``W = 0.1``), and below 8.3e-8 for ``|e| >= 10·W``. Its second derivative is the autodiff
    derivative of the (3.15) expression (the ``custom_jvp`` tangent rule is itself
    differentiable): finite everywhere,
    ``M/(W·A)`` at 0 for ``alpha = 1`` (half the exact curvature) and ``0`` for ``alpha > 1``.
    Derivatives with respect to the parameters stay exact. Default ``False``: the solvers use the
    exact gradient ((3.15) approximates the derivative of (3.14), it is not
    its derivative); ``True`` reproduces the thesis.

    Args:
        A: tolerated magnitude, finite, ``> 0``.
        alpha: sharpness exponent, finite, ``>= 1``.
        M: log-argument weight, finite, ``> 0`` (thesis 0.6).
        W: soft-sign width, finite, ``> 0`` (thesis 0.1).
        soft_sign_derivative: use (3.15) as the derivative (static field).
    """

    A: float
    alpha: float
    M: float = 0.6
    W: float = 0.1
    soft_sign_derivative: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        name = type(self).__name__
        _require(name, "A", self.A, lambda v: v > 0, "a finite number > 0")
        _require(name, "alpha", self.alpha, lambda v: v >= 1, "a finite number >= 1")
        _require(name, "M", self.M, lambda v: v > 0, "a finite number > 0")
        _require(name, "W", self.W, lambda v: v > 0, "a finite number > 0")

    def __call__(self, e):
        e = jnp.asarray(e)
        dtype = jnp.result_type(e, float)
        e = e.astype(dtype)
        params = tuple(jnp.asarray(p, dtype=dtype) for p in (self.A, self.alpha, self.M, self.W))
        if self.soft_sign_derivative:
            e_b, *params_b = jnp.broadcast_arrays(e, *params)
            return _tamed_soft(e_b, *params_b)
        alpha = _static_scalar(self.alpha)
        if alpha is not None and alpha.is_integer() and alpha <= _SPLIT_MAX_N:
            # known integer alpha: xi^alpha by multiplications (``integer_pow``), no ``pow``
            # call; its derivatives at xi = 0 are the exact ones without a guard
            A, _, M, W = params
            xi = _xi(e, A, W)
            return jnp.log1p(M * jax.lax.integer_pow(xi, int(alpha)))
        return _tamed_exact(e, *params)
