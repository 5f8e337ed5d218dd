"""The horizon problem of receding-horizon control (thesis (2.8), (3.2), (3.5), (3.7)).

Over a horizon of ``N`` control *steps* at Δt a plant of order k has the grid positions
q_0 … q_{N+k-1}. The first k are fixed by the measured state (explicit Euler:
q_j = Σ_i C(j, i) Δt^i q^(i)(t_0), e.g. q_1 = q_0 + Δt·q̇_0; docs/decisions.md, "The fixed points of
a horizon come from the measured state by Euler"); the free variables are

    z = (q_k … q_{N+k-1},  v_0 … v_{N-1},  λ_0 … λ_{N-1})      (positions, controls, multipliers)

with the inputs u_j = map(v_j) (identity, or the bounded map u_bias + Δu·tanh v of (2.9)).
Constraint j ties q_j … q_{j+k} to the approximate model f̌ with forward differences,

    position form      c_j = Δ^k q_j − Δt^k f̌(t_j, x_j, u_j)                 (3.5)
    derivative form    c_j = f̌(t_j, x_j, u_j) − Δ^k q_j / Δt^k               (3.7; (2.8) up to sign)

where x_j = (q_j, Δq_j/Δt, …) is the state read off the grid. For k = 2 the thesis's "G grid
points" are G = N + 2 (its G = 10 has 8 controls, 8 free positions and 8 multipliers).

The objective (no λ terms) is

    w·Σ_{free j < last} h_x(y^N_j − y_j) + w·B Σ_j h_u(u_j) + h_T(y^N_last − y_last)

with w = ``running_cost_scale`` (1, the thesis, unless the Δt/2 check makes the sums Riemann sums)
with the running tracking term also on the last point when there is no terminal term — (2.8)
with its constant j = 0 term dropped, (3.5) and (3.7) exactly. y is the tracked output: for
first-order plants ``plant.output(q_j)`` (the state), for k ≥ 2 the position q_j. The
auxiliary function (Lagrangian) is Φ(z) = objective + Σ_j λ_jᵀ c_j; its gradient and Hessian come
from autodiff (:meth:`HorizonProblem.grad`, :meth:`HorizonProblem.hvp`).
"""

from __future__ import annotations

from math import comb
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import check, check_bounds, is_concrete
from ..costs import CostTerm
from ..models.base import Plant, as_f64


class HorizonContext(NamedTuple):
    """The data of one horizon: start time, measured state, nominal output on the grid, and the
    disturbance forecast (None: no disturbance; the model's response then takes three
    arguments)."""

    t0: jax.Array
    x0: jax.Array  # measured state at t0, shape (k·n,)
    y_nom: jax.Array  # nominal output at the N + k grid points, shape (N + k, n_y)
    d: jax.Array | None = None  # disturbance at the N steps, shape (N, n_d) (model.n_d > 0)


class IdentityMap(eqx.Module):
    """u = v."""

    def __call__(self, v):
        return v

    def inverse(self, u):
        return u


class BoundedMap(eqx.Module):
    """u = u_bias + Δu·tanh(v) (2.9; Δu = 1 in the thesis's literal form), u ∈ (u_bias − Δu,
    u_bias + Δu)."""

    u_bias: jax.Array = eqx.field(converter=as_f64)
    du: jax.Array = eqx.field(converter=as_f64)

    def __call__(self, v):
        return self.u_bias + self.du * jnp.tanh(v)

    @classmethod
    def from_bounds(cls, lo, hi) -> BoundedMap:
        """The map onto the open box (lo, hi): u_bias = (lo + hi)/2, Δu = (hi − lo)/2 (finite)."""
        lo, hi = as_f64(lo), as_f64(hi)
        if is_concrete(lo, hi):
            check("BoundedMap.from_bounds", "lo", lo)
            check("BoundedMap.from_bounds", "hi - lo", hi - lo, lambda v: v > 0, "finite and > 0")
        return cls((lo + hi) / 2, (hi - lo) / 2)

    def inverse(self, u):
        """v for a given u, clipped just inside the open range."""
        s = jnp.clip((u - self.u_bias) / self.du, -1 + 1e-12, 1 - 1e-12)
        return jnp.arctanh(s)


def _penalty(rho):
    """``state_penalty``'s converter: None, or a finite float64 >= 0."""
    if rho is None:
        return None
    return as_f64(
        check("HorizonProblem", "state_penalty", rho, lambda v: v >= 0, "a finite number >= 0")
    )


class HorizonProblem(eqx.Module):
    """Build Φ(z) from the approximate model and the cost terms; inspect it before solving.

    Parameters: ``model`` (approximate plant), ``dt``, ``horizon`` (N control steps),
    ``tracking`` (h_x), ``control`` (h_u) with weight ``control_weight`` (B), ``terminal``
    (h_T or None), ``control_map``, ``constraint_form`` ("position" or "derivative"), and
    ``difference_tracking`` (data, default False): what :meth:`trajectory` gives the adaptive
    layer as x_opt's highest derivative (see there), and ``running_cost_scale`` (data, default
    1): a factor on the two running sums of the objective (tracking and control), not on the
    terminal term. The Δt/2 reliability check (thesis §1.3, ``banach run NAME --dt-check``) sets it
    to Δt/Δt₀ = 1/2, so that each sum is a Riemann sum in units of the original step and halving
    Δt does not re-weight the running terms against the terminal one and the constraints.
    ``control_block`` (static, default 1) is *input blocking*: each free control v_b holds for
    ``control_block`` consecutive steps, so a long prediction horizon has N/``control_block``
    control variables (the standard MPC device for long horizons; h_u still sums every step).

    Bounds (docs/guide/solvers.md, "Bounds"; docs/decisions.md, "Control bounds: one place, the
    problem"). ``control_bounds``
    (default None: unbounded) is the one place for box bounds on the inputs, a pair ``(lo, hi)``
    broadcastable to (n_u,) (±inf: no bound on that side): hard bounds, which
    :class:`~banach.control.solvers.ReferenceNLP` keeps by projected Newton on v (so they need the
    identity ``control_map``; with a :class:`BoundedMap` the map bounds u itself, and giving both
    is an error: build the map from the bounds with :meth:`BoundedMap.from_bounds` instead). The
    FPI solvers refuse them. ``state_bounds`` (default None) are soft bounds ``(lo, hi)``
    broadcastable to (k·n,) on the grid states x_1 … x_N (:meth:`grid_states`, the measured x_0
    excluded): the objective gains the quadratic hinge

        w·ρ·Σ_{j=1..N} Σ_i max(0, x_j,i − hi_i)² + max(0, lo_i − x_j,i)²

    with ρ = ``state_penalty`` (data, ≥ 0; required with ``state_bounds``) and w =
    ``running_cost_scale``, so every solver sees them through Φ. The presence of either is static
    structure (None adds no operation); their values are data.
    """

    model: Plant
    tracking: CostTerm
    control: CostTerm
    dt: jax.Array = eqx.field(converter=as_f64)
    horizon: int = eqx.field(static=True)
    control_weight: jax.Array = eqx.field(converter=as_f64, default=1.0)
    terminal: CostTerm | None = None
    control_map: eqx.Module = IdentityMap()
    constraint_form: str = eqx.field(static=True, default="position")
    control_block: int = eqx.field(static=True, default=1)
    difference_tracking: jax.Array = eqx.field(
        converter=lambda d: jnp.asarray(d, dtype=bool), default=False
    )
    running_cost_scale: jax.Array = eqx.field(converter=as_f64, default=1.0)
    control_bounds: tuple | None = eqx.field(
        converter=lambda b: check_bounds("HorizonProblem", "control_bounds", b, "(n_u,)"),
        default=None,
    )
    state_bounds: tuple | None = eqx.field(
        converter=lambda b: check_bounds("HorizonProblem", "state_bounds", b, "(n_state,)"),
        default=None,
    )
    state_penalty: jax.Array | None = eqx.field(converter=lambda r: _penalty(r), default=None)

    def __check_init__(self):
        if not isinstance(self.model, Plant):
            raise TypeError(
                f"HorizonProblem: model={type(self.model).__name__}: must be a banach.models.Plant"
            )
        for name in ("tracking", "control", "terminal"):
            term = getattr(self, name)
            if not callable(term) and not (name == "terminal" and term is None):
                raise TypeError(
                    f"HorizonProblem: {name}={term!r}: must be a cost term (a banach.costs."
                    "CostTerm such as Power(A, alpha), or a callable e -> elementwise penalty)"
                    + (" or None" if name == "terminal" else "")
                )
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"HorizonProblem: horizon={self.horizon!r}: must be an integer >= 1")
        if is_concrete(self.dt, self.control_weight, self.running_cost_scale):
            for name, ok, allowed in (
                ("dt", lambda v: v > 0, "a finite time step > 0"),
                ("control_weight", lambda v: v >= 0, "a finite number >= 0"),
                ("running_cost_scale", lambda v: v > 0, "a finite number > 0"),
            ):
                check("HorizonProblem", name, getattr(self, name), ok, allowed)
        if self.control_block < 1 or self.horizon % self.control_block:
            raise ValueError(
                f"HorizonProblem: control_block={self.control_block}: must be >= 1 and divide "
                f"horizon={self.horizon}"
            )
        if self.constraint_form not in ("position", "derivative"):
            raise ValueError(
                f"HorizonProblem: constraint_form={self.constraint_form!r}: must be 'position' or "
                "'derivative'"
            )
        for name, n in (("control_bounds", self.model.n_u), ("state_bounds", self.order * self.n)):
            b = getattr(self, name)
            shapes = () if b is None else (jnp.shape(b[0]), jnp.shape(b[1]))
            if any(s not in ((), (1,), (n,)) for s in shapes):
                raise ValueError(
                    f"HorizonProblem: {name} has shapes lo {shapes[0]}, hi {shapes[1]}: must be "
                    f"broadcastable to ({n},) ({'n_u' if name[0] == 'c' else 'n_state = k·n'})"
                )
        if self.control_bounds is not None and not isinstance(self.control_map, IdentityMap):
            raise ValueError(
                "HorizonProblem: control_bounds with control_map="
                f"{type(self.control_map).__name__}: give the input bounds once — control_bounds "
                "with the identity map (a box, kept by ReferenceNLP's projected Newton), or "
                "control_map=BoundedMap.from_bounds(lo, hi) (the tanh map (2.9), which bounds u "
                "by itself) without control_bounds"
            )
        if self.state_bounds is not None and self.state_penalty is None:
            raise ValueError(
                "HorizonProblem: state_bounds without state_penalty: the soft state bounds need "
                "their weight, state_penalty=ρ (a finite number >= 0)"
            )

    # ---- layout -------------------------------------------------------------------------
    @property
    def order(self) -> int:
        return self.model.order

    @property
    def n(self) -> int:
        return self.model.n_dof

    @property
    def n_u(self) -> int:
        return self.model.n_u

    @property
    def n_controls(self) -> int:
        """Number of free control vectors v_b: N / ``control_block``."""
        return self.horizon // self.control_block

    @property
    def sizes(self) -> tuple[int, int, int]:
        """Numbers of free positions (N·n), controls (N/block·n_u) and multipliers (N·n)."""
        N = self.horizon
        return N * self.n, self.n_controls * self.n_u, N * self.n

    @property
    def size(self) -> int:
        return sum(self.sizes)

    def split(self, z):
        """z -> (q_free (N, n), v (N/block, n_u), λ (N, n))."""
        a, b, _ = self.sizes
        N = self.horizon
        return (
            z[:a].reshape(N, self.n),
            z[a : a + b].reshape(self.n_controls, self.n_u),
            z[a + b :].reshape(N, self.n),
        )

    def join(self, q_free, v, lam):
        return jnp.concatenate([jnp.ravel(q_free), jnp.ravel(v), jnp.ravel(lam)])

    def controls(self, v):
        """The inputs u_0 … u_{N−1} (shape (N, n_u)) of the free controls v: map, then blocks."""
        return jnp.repeat(self.control_map(v), self.control_block, axis=0)

    # ---- grid ---------------------------------------------------------------------------
    def fixed_points(self, x0):
        """q_0 … q_{k-1} from the measured state by explicit Euler (docs/decisions.md)."""
        k, n = self.order, self.n
        derivs = x0.reshape(k, n)
        return jnp.stack(
            [sum(comb(j, i) * self.dt**i * derivs[i] for i in range(j + 1)) for j in range(k)]
        )

    def grid(self, q_free, ctx: HorizonContext):
        """All N + k grid positions."""
        return jnp.concatenate([self.fixed_points(ctx.x0), q_free])

    def grid_states(self, q):
        """States x_j = (q_j, Δq_j/Δt, …, Δ^{k-1}q_j/Δt^{k-1}) for j = 0 … N, shape (N + 1, k·n)."""
        k, N = self.order, self.horizon
        rows, diff = [q[: N + 1]], q
        for i in range(1, k):
            diff = jnp.diff(diff, axis=0)
            rows.append(diff[: N + 1] / self.dt**i)
        return jnp.concatenate(rows, axis=1)

    def _kth_difference(self, q):
        """Δ^k q_j for j = 0 … N − 1."""
        k = self.order
        return sum((-1) ** (k - i) * comb(k, i) * q[i : i + self.horizon] for i in range(k + 1))

    def forecast(self, ctx: HorizonContext):
        """``ctx.d`` checked against the model: None, or shape (N, n_d) (a disturbance per step)."""
        if ctx.d is not None and (
            self.model.n_d == 0 or jnp.shape(ctx.d) != (self.horizon, self.model.n_d)
        ):
            raise ValueError(
                f"HorizonContext: d has shape {jnp.shape(ctx.d)}: must be None or have shape "
                f"({self.horizon}, {self.model.n_d}) = (N, n_d), the disturbance at each step "
                f"({type(self.model).__name__} has n_d={self.model.n_d})"
            )
        return ctx.d

    def responses(self, q, u, ctx: HorizonContext):
        """f̌(t_j, x_j, u_j[, d_j]) for j = 0 … N − 1 (shape (N, n))."""
        ts = ctx.t0 + self.dt * jnp.arange(self.horizon)
        xs = self.grid_states(q)[: self.horizon]
        d = self.forecast(ctx)
        if d is None:
            return jax.vmap(self.model.response)(ts, xs, u)
        return jax.vmap(self.model.respond)(ts, xs, u, d)

    def outputs(self, q):
        """Tracked output at every grid point."""
        if self.order == 1:
            return jax.vmap(self.model.output)(q)
        return q

    # ---- the functions of z -------------------------------------------------------------
    def constraints(self, z, ctx: HorizonContext):
        """c_j in the chosen form, shape (N, n)."""
        q_free, v, _ = self.split(z)
        q = self.grid(q_free, ctx)
        f = self.responses(q, self.controls(v), ctx)
        d = self._kth_difference(q)
        if self.constraint_form == "position":
            return d - self.dt**self.order * f
        return f - d / self.dt**self.order

    def position_residual(self, z, ctx: HorizonContext):
        """The position-form residual Δ^k q_j − Δt^k f̌ in the state's units, whatever the form."""
        c = self.constraints(z, ctx)
        return c if self.constraint_form == "position" else -c * self.dt**self.order

    def objective(self, z, ctx: HorizonContext):
        """The cost without the λ terms."""
        q_free, v, _ = self.split(z)
        q = self.grid(q_free, ctx)
        err = (ctx.y_nom - self.outputs(q))[self.order :]
        u = self.controls(v)
        w = self.running_cost_scale
        if self.terminal is None:
            track = w * jnp.sum(self.tracking(err))
        else:
            track = w * jnp.sum(self.tracking(err[:-1])) + jnp.sum(self.terminal(err[-1]))
        cost = track + w * self.control_weight * jnp.sum(self.control(u))
        if self.state_bounds is None:
            return cost
        return cost + w * self.state_penalty * jnp.sum(self._state_excess(q) ** 2)

    def _state_excess(self, q):
        """max(0, x_j − hi) + max(0, lo − x_j) for j = 1 … N, shape (N, k·n)."""
        lo, hi = self.state_bounds
        x = self.grid_states(q)[1:]
        return jnp.maximum(x - hi, 0.0) + jnp.maximum(lo - x, 0.0)

    def state_violation(self, z, ctx: HorizonContext):
        """The largest violation of ``state_bounds`` on the grid states x_1 … x_N (0 without)."""
        if self.state_bounds is None:
            return jnp.zeros(())
        q_free, _, _ = self.split(z)
        return jnp.max(self._state_excess(self.grid(q_free, ctx)))

    def lagrangian(self, z, ctx: HorizonContext):
        """The auxiliary function Φ(z) (3.2)/(3.5)."""
        _, _, lam = self.split(z)
        return self.objective(z, ctx) + jnp.sum(lam * self.constraints(z, ctx))

    def grad(self, z, ctx: HorizonContext):
        """∇Φ(z) by autodiff."""
        return jax.grad(self.lagrangian)(z, ctx)

    def hvp(self, z, ctx: HorizonContext, w):
        """∇∇Φ(z)·w without forming the Hessian (forward-over-reverse)."""
        return jax.jvp(lambda zz: self.grad(zz, ctx), (z,), (w,))[1]

    def hessian(self, z, ctx: HorizonContext):
        """∇∇Φ(z) as a dense matrix (diagnostics; the solvers use :meth:`hvp`)."""
        return jax.hessian(self.lagrangian)(z, ctx)

    # ---- feasible points ----------------------------------------------------------------
    def shoot(self, v, ctx: HorizonContext, residual=None):
        """Free positions that satisfy every constraint for the controls v (single shooting).

        ``residual`` (optional, shape (N, n)): solve c_j = residual_j instead of c_j = 0 (in the
        chosen constraint form). At residual = 0, d objective(shoot(v, ·), v)/d residual = −λ, the
        adjoint multipliers (:meth:`multipliers`) — one reverse pass through the scan instead of
        a dense triangular solve (:func:`banach.control.solvers.sensitivity_derivatives`).
        """
        k, dt = self.order, self.dt
        u = self.controls(v)
        ts = ctx.t0 + dt * jnp.arange(self.horizon)
        xs, eps_scale = (ts, u, self.forecast(ctx)), None
        if residual is not None:  # position form: Δ^k q = Δt^k f + r; derivative: Δt^k (f − r)
            xs = xs + (residual,)
            eps_scale = 1.0 if self.constraint_form == "position" else -(dt**k)

        def body(window, tu):
            t, uj, dj = tu[0], tu[1], tu[2]
            derivs = [window[0]]
            diff = window
            for i in range(1, k):
                diff = jnp.diff(diff, axis=0)
                derivs.append(diff[0] / dt**i)
            f = self.model.respond(t, jnp.concatenate(derivs), uj, dj)
            # Δ^k q_j = Δt^k f  solved for q_{j+k}
            q_next = dt**k * f - sum((-1) ** (k - i) * comb(k, i) * window[i] for i in range(k))
            if eps_scale is not None:
                q_next = q_next + eps_scale * tu[3]
            return jnp.concatenate([window[1:], q_next[None]]), q_next

        _, q_free = jax.lax.scan(body, self.fixed_points(ctx.x0), xs)
        return q_free

    def multipliers(self, q_free, v, ctx: HorizonContext):
        """λ that makes ∂Φ/∂q = 0 at (q_free, v): the adjoint of the constraints.

        C_q = ∂c/∂q_free is block lower triangular (c_j involves q_j … q_{j+k}, and q_{j+k} only
        through Δ^k q_j, so its diagonal blocks are ±I or ±I/Δt^k): C_qᵀλ = −∂J/∂q is one
        triangular solve, O((N·n)²) instead of a dense LU's O((N·n)³).
        """
        lam0 = jnp.zeros((self.horizon, self.n))
        z0 = self.join(q_free, v, lam0)
        a = self.sizes[0]
        g_q = jax.grad(self.objective)(z0, ctx)[:a]
        C_q = jax.jacfwd(lambda qq: jnp.ravel(self.constraints(self.join(qq, v, lam0), ctx)))(
            q_free
        )
        C_q = C_q.reshape(a, a)
        return jax.scipy.linalg.solve_triangular(C_q.T, -g_q, lower=False).reshape(
            self.horizon, self.n
        )

    def feasible_point(self, v, ctx: HorizonContext):
        """z with the positions shot from v and the adjoint multipliers."""
        q_free = self.shoot(v, ctx)
        return self.join(q_free, v, self.multipliers(q_free, v, ctx))

    # ---- what the RHC loops need --------------------------------------------------------
    def trajectory(self, z, ctx: HorizonContext):
        """(x_opt at steps 0 … N (N + 1, k·n), u_opt (N, n_u), nominal for tracking (N, k + 1, n)).

        The tracking nominal holds x_opt, its forward-difference derivatives and, as the
        highest derivative, ẍ_opt,j = f̌(x_j, (x_{j+1} − x_j)/Δt, u_j) (docs/decisions.md, "What the
        adaptive RHC tracks") — or, with ``difference_tracking``, the grid's k-th difference Δ^k
        q_j/Δt^k. The two agree at a feasible point; an FPI point is not feasible and its controls
        hardly leave their start, so f̌ then describes the model under the initial controls, not the
        optimised positions (docs/decisions.md, "What the adaptive layer tracks from an FPI point").
        """
        q_free, v, _ = self.split(z)
        q = self.grid(q_free, ctx)
        u = self.controls(v)
        states = self.grid_states(q)
        f = self.responses(q, u, ctx)
        f = jnp.where(self.difference_tracking, self._kth_difference(q) / self.dt**self.order, f)
        nominal = jnp.concatenate(
            [states[: self.horizon].reshape(self.horizon, self.order, self.n), f[:, None, :]],
            axis=1,
        )
        return states, u, nominal
