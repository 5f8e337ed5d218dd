"""A structure-exploiting Newton solver for the horizon problem: :class:`RiccatiNewton`.

The same problem as :class:`~banach.control.solvers.ReferenceNLP` — Newton's method on the
reduced objective Ĵ(v) = objective(shoot(v), v) with the exact second-order reduced Hessian,
projected onto the box ``problem.control_bounds``, Armijo backtracking on Ĵ — but the Newton
step is computed stage by stage in O(N) instead of forming and factorising the dense N×N reduced
Hessian (O(N³)).

The multiple-shooting view of single shooting: the state of stage j is the *window* of the k
grid positions s_j = (q_j … q_{j+k−1}) (k the plant's order; s_0 the fixed points), and the
shooting recursion of :meth:`HorizonProblem.shoot` is s_{j+1} = F_j(s_j, v_j) (shift the window,
append q_{j+k} = Δt^k f̌ − Σ_{i<k} (−1)^{k−i} C(k, i) q_{j+i}). The objective is a sum of stage
terms ℓ_j(s_j, v_j) (control term on u_j = map(v_j); for j ≥ 1 the tracking term of q_{j+k−1}
and the soft state bound on x_j, a function of s_j) and a terminal ℓ_N(s_N). With the adjoint
costates μ_N = ∇ℓ_N, μ_j = ∇_s ℓ_j + A_jᵀμ_{j+1} (A_j = ∂F_j/∂s, B_j = ∂F_j/∂v) the reduced
gradient is g_j = ∇_v ℓ_j + B_jᵀμ_{j+1}, and the exact reduced Hessian is Zᵀ∇²L Z with L's
Hessian block diagonal over stages: Q_j = ∇²_{(s,v)}ℓ_j + Σ_i μ_{j+1,i} ∇²F_{j,i} (∇²ℓ_j and
∇²F_j by autodiff, ``vmap``-ed over the stages outside any scan; the contraction with μ inside the
backward pass). The reduced Newton step −(Zᵀ∇²L Z)⁻¹g is the solution of the stage-wise LQ problem
min Σ ½[δs; δv]ᵀQ_j[δs; δv] + g_jᵀδv, δs_{j+1} = A_jδs_j + B_jδv_j, δs_0 = 0, which one backward
Riccati recursion and one forward pass solve.

Non-convexity: the recursion needs every Q_uu = ∇²_vv + BᵀPB positive definite (equivalent to a
positive definite reduced Hessian). Where one is not, it is repaired in place by flooring the
absolute values of its eigenvalues at ``rel_floor``·max|eig| (n_u × n_u, cheap; for n_u = 1
|Q_uu| floored at 1e-300 — a relative floor of a 1 × 1 block is the block itself) — the step is
then the Newton step of a modified positive definite reduced Hessian, so a descent direction,
though not ReferenceNLP's eigenvalue repair of the whole matrix; at a strict local minimum both
take the exact Newton step. Bounds: the active set of the projected Newton method (as
ReferenceNLP): an active control leaves the LQ problem (δv = 0 there) and its direction is −g.

Supported: any plant order, the identity map (with or without ``control_bounds``) and
:class:`BoundedMap`, disturbance forecasts, soft state bounds, a terminal term, both constraint
forms; not ``control_block`` > 1 (one v shared by several stages), which raises. Not carried
over from ReferenceNLP: ``derivatives`` (custom exact derivatives), ``multipliers=False``,
``stall_rtol`` / ``halving_rtol`` (the round-off stopping rules) and the choice of ``repair``.

Speed (XLA:CPU, small N): the backward recursion is a ``scan`` whose body is tiny algebra, so
what costs is the number of kernels per stage, not the arithmetic. The stage's inputs are packed
into one row, its carry (μ, P, p) and its outputs into one vector each, and the stage products
are written as slices, products and sums (:func:`_mm`), which XLA fuses, instead of ``dot``
calls of a few elements each. The direction's forward pass and the rollout of the full step run
in one scan (:func:`rollout_along`); the costates of the last backward pass give the
multipliers, so the report needs no extra pass. docs/performance.md has the measurements.
"""

from __future__ import annotations

import math
from math import comb

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_f64, checker
from ..solve import AbstractIterativeSolver, iterate
from .horizon import HorizonContext, HorizonProblem
from .solvers import SolverReport, newton_termination, report_point


def _nonnegative(name: str):
    return checker("RiccatiNewton", name, lambda v: v >= 0, "a finite number >= 0", convert=as_f64)


class RiccatiReport(SolverReport):
    """:class:`SolverReport` plus ``repaired``: whether the last Newton direction needed the
    eigenvalue repair of a stage's Q_uu (a reduced Hessian that was not positive definite)."""

    repaired: jax.Array


class Backward(eqx.Module):
    """What the backward pass leaves for a forward pass: the reduced gradient ``g`` (N, n_u),
    the feedback gains ``K`` (N, n_u, m) and feedforward steps ``kff`` (N, n_u) of the LQ
    problem, the active bounds ``act`` (N, n_u), the costates μ_1 … μ_N ``mus`` (N, m) and
    whether a stage's Q_uu was ``repaired``."""

    g: jax.Array
    K: jax.Array
    kff: jax.Array
    act: jax.Array
    mus: jax.Array
    repaired: jax.Array


class _RiccatiState(eqx.Module):
    v: jax.Array  # (N, n_u)
    S: jax.Array  # the windows s_0 … s_N (N + 1, k·n)
    f: jax.Array
    back: Backward  # the backward pass at v (gradient, gains, active set, costates)
    JF: jax.Array  # ∂F_j/∂(s, v) at (S, v), for the next forward pass
    gn: jax.Array
    stalled: jax.Array


# ---- the stage-wise view of the horizon problem ----------------------------------------------
def check_problem(problem: HorizonProblem, who: str = "RiccatiNewton"):
    """Raise ValueError for a problem the stage-wise solver does not support."""
    if not isinstance(problem, HorizonProblem):
        raise ValueError(
            f"{who}: problem is a {type(problem).__name__}: must be a banach.control.HorizonProblem"
        )
    if problem.control_block != 1:
        raise ValueError(
            f"{who}: problem.control_block={problem.control_block}: only 1 is supported (each "
            "stage its own control); input blocking couples stages through one v — use "
            "ReferenceNLP for it"
        )


def _window_states(problem, s):
    """x = (q_0, Δq_0/Δt, …) of a window s (k, n), flattened (k·n,) (HorizonProblem.grid_states)."""
    derivs, diff = [s[0]], s
    for i in range(1, problem.order):
        diff = jnp.diff(diff, axis=0)
        derivs.append(diff[0] / problem.dt**i)
    return jnp.concatenate(derivs)


def _dynamics(problem, t, s, v, d):
    """F_j: the next window (k·n,) from the window s (k·n,) and the control v_j (n_u,)."""
    k, n, dt = problem.order, problem.n, problem.dt
    w = s.reshape(k, n)
    f = problem.model.respond(t, _window_states(problem, w), problem.control_map(v), d)
    q_next = dt**k * f - sum((-1) ** (k - i) * comb(k, i) * w[i] for i in range(k))
    return jnp.concatenate([w[1:], q_next[None]]).ravel()


def _output(problem, q):
    return problem.model.output(q) if problem.order == 1 else q


def _state_term(problem, s):
    """w·ρ·Σ excess² of the grid state of window s (0 without state bounds)."""
    if problem.state_bounds is None:
        return 0.0
    lo, hi = problem.state_bounds
    x = _window_states(problem, s.reshape(problem.order, problem.n))
    excess = jnp.maximum(x - hi, 0.0) + jnp.maximum(lo - x, 0.0)
    return problem.running_cost_scale * problem.state_penalty * jnp.sum(excess**2)


def _stage_cost(problem, j, s, v, y):
    """ℓ_j(s_j, v_j): control term; for j ≥ 1 the tracking of q_{j+k−1} (y its nominal) and the
    soft state bound on x_j."""
    k, n, w = problem.order, problem.n, problem.running_cost_scale
    cost = w * problem.control_weight * jnp.sum(problem.control(problem.control_map(v)))
    q_last = s.reshape(k, n)[-1]
    later = w * jnp.sum(problem.tracking(y - _output(problem, q_last))) + _state_term(problem, s)
    return cost + jnp.where(j >= 1, later, 0.0)


def _terminal_cost(problem, s, y):
    """ℓ_N(s_N): the tracking (or terminal) term of the last grid point and the state bound."""
    k, n = problem.order, problem.n
    err = y - _output(problem, s.reshape(k, n)[-1])
    if problem.terminal is None:
        track = problem.running_cost_scale * jnp.sum(problem.tracking(err))
    else:
        track = jnp.sum(problem.terminal(err))
    return track + _state_term(problem, s)


def _stage_data(problem, ctx):
    """(stage indices, times, nominal of each stage's tracked point, disturbance) for j < N."""
    N, k = problem.horizon, problem.order
    js = jnp.arange(N)
    ts = ctx.t0 + problem.dt * js
    # stage j tracks grid point j + k − 1 (unused at j = 0); the terminal stage tracks N + k − 1
    ys = ctx.y_nom[k - 1 : N + k - 1]
    return js, ts, ys, problem.forecast(ctx)


def rollout(problem: HorizonProblem, ctx: HorizonContext, v):
    """(Ĵ(v), windows s_0 … s_N (N + 1, k·n)) by the stage recursion (= objective(shoot(v)))."""
    js, ts, ys, d = _stage_data(problem, ctx)
    s0 = problem.fixed_points(ctx.x0).ravel()

    def body(carry, xs):
        s, cost = carry
        j, t, y, vj, dj = xs
        cost = cost + _stage_cost(problem, j, s, vj, y)
        return (_dynamics(problem, t, s, vj, dj), cost), s

    (sN, cost), S = jax.lax.scan(body, (s0, jnp.zeros(())), (js, ts, ys, v, d))
    cost = cost + _terminal_cost(problem, sN, ctx.y_nom[-1])
    return cost, jnp.concatenate([S, sN[None]])


def rollout_along(problem: HorizonProblem, ctx: HorizonContext, v, back: Backward, JF, ds0=None):
    """The forward pass of the direction d and the rollout of the full step P(v + d) from
    ``ctx.x0`` in one scan: (d (N, n_u), Ĵ(P(v + d)), its windows (N + 1, k·n)) — the same
    numbers as :func:`forward_pass` (from ``ds0``) followed by :func:`rollout`, one sequential
    pass instead of two."""
    js, ts, ys, dist = _stage_data(problem, ctx)
    s0 = problem.fixed_points(ctx.x0).ravel()
    lo, hi = _bounds(problem)
    m = s0.shape[0]
    ds0 = jnp.zeros(m) if ds0 is None else ds0

    def body(carry, xs):
        ds, s, cost = carry
        j, t, y, vj, dj, K_j, k_j, act_j, g_j, J_j, lo_j, hi_j = xs
        du = K_j @ ds + k_j
        step = jnp.where(act_j, -g_j, du)
        vt = jnp.clip(vj + step, lo_j, hi_j)
        cost = cost + _stage_cost(problem, j, s, vt, y)
        ds = J_j[:, :m] @ ds + J_j[:, m:] @ du
        return (ds, _dynamics(problem, t, s, vt, dj), cost), (step, s)

    xs = (js, ts, ys, v, dist, back.K, back.kff, back.act, back.g, JF, lo, hi)
    (_, sN, cost), (d, S) = jax.lax.scan(body, (ds0, s0, jnp.zeros(())), xs)
    cost = cost + _terminal_cost(problem, sN, ctx.y_nom[-1])
    return d, cost, jnp.concatenate([S, sN[None]])


def _bounds(problem):
    """The box of v broadcast to (N, n_u): the problem's ``control_bounds``, ∓∞ without them."""
    shape = (problem.horizon, problem.n_u)
    box = problem.control_bounds
    lo, hi = (-jnp.inf, jnp.inf) if box is None else box
    return jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape)


def stage_derivatives(problem: HorizonProblem, ctx: HorizonContext, S, v):
    """The stage derivatives at windows S (N + 1, k·n) and controls v (N, n_u), vectorised over
    the stages (no scan): ∂F_j/∂(s, v) (N, m, m + n_u), ∇²F_j (N, m, m + n_u, m + n_u), ∇ℓ_j,
    ∇²ℓ_j, and the terminal ∇ℓ_N, ∇²ℓ_N (m = k·n)."""
    js, ts, ys, d = _stage_data(problem, ctx)
    m = S.shape[1]
    SV = jnp.concatenate([S[:-1], v], 1)

    def F(t, dj, sv):
        return _dynamics(problem, t, sv[:m], sv[m:], dj)

    def ell(j, y, sv):
        return _stage_cost(problem, j, sv[:m], sv[m:], y)

    def G(j, t, y, dj, sv):  # (ℓ_j, F_j): one derivative pass for both
        return jnp.concatenate([ell(j, y, sv)[None], F(t, dj, sv)])

    jac = jax.jacfwd(G, argnums=4)
    JG = jax.vmap(jac)(js, ts, ys, d, SV)
    HG = jax.vmap(jax.jacfwd(jac, argnums=4))(js, ts, ys, d, SV)
    JF, HF, gl, HL = JG[:, 1:], HG[:, 1:], JG[:, 0], HG[:, 0]

    def term(s):
        return _terminal_cost(problem, s, ctx.y_nom[-1])

    return JF, HF, gl, HL, jax.grad(term)(S[-1]), jax.hessian(term)(S[-1])


def _mm(a, b):
    """a @ b for the tiny stage matrices as slices, products and sums — no ``dot`` and no
    reduction, so XLA:CPU fuses the whole stage's algebra into a few kernels (module
    docstring)."""
    out = a[:, 0:1] * b[0:1, :]
    for k in range(1, a.shape[1]):
        out = out + a[:, k : k + 1] * b[k : k + 1, :]
    return out


def _mv(a, x):
    """a @ x as slices, products and sums (see :func:`_mm`)."""
    out = a[:, 0] * x[0]
    for k in range(1, a.shape[1]):
        out = out + a[:, k] * x[k]
    return out


def _pack(arrays):
    """Stage-wise arrays (N, …) as one (N, L) array and the shapes to unpack a row."""
    N = arrays[0].shape[0]
    return jnp.concatenate([a.reshape(N, -1) for a in arrays], 1), [a.shape[1:] for a in arrays]


def _unpack(row, shapes):
    out, i = [], 0
    for shape in shapes:
        size = math.prod(shape)
        out.append(row[i : i + size].reshape(shape))
        i += size
    return out


def _solve_uu(Quu, rhs, rel_floor):
    """(Q̃_uu⁻¹ rhs, whether Q_uu was repaired): Q̃_uu = Q_uu where it is positive definite,
    else its eigenvalues' absolute values floored at ``rel_floor``·max|eig| (as ReferenceNLP's
    ``eigh`` repair, on the stage's n_u × n_u block). n_u = 1 without a LAPACK call."""
    if Quu.shape == (1, 1):
        q = Quu[0, 0]
        a = jnp.maximum(jnp.abs(q), 1e-300)
        return rhs / a, q <= jnp.sqrt(rel_floor) * a
    w, V = jnp.linalg.eigh(Quu)
    a = jnp.abs(w)
    a = jnp.maximum(a, rel_floor * jnp.max(a) + 1e-300)
    bad = jnp.min(w) <= jnp.sqrt(rel_floor) * jnp.max(a)
    return V @ ((V.T @ rhs) / (a[:, None] if rhs.ndim == 2 else a)), bad


def backward_pass(derivs, v, lo, hi, rel_floor) -> Backward:
    """The adjoint costates, the reduced gradient, the active set and the Riccati recursion of
    the stage-wise LQ problem, in one backward scan (module docstring)."""
    JF, HF, gl, HL, gN, HN = derivs
    m = gN.shape[0]
    N, nu = v.shape
    eye = jnp.eye(nu)
    # one input row, one carry and one output row per stage: the scan body then touches few
    # buffers and its algebra fuses into few kernels (module docstring, "Speed")
    # J and Jᵀ both (no transpose in the body); stages in reverse order (no index arithmetic)
    X, shapes = _pack([JF, jnp.swapaxes(JF, 1, 2), HF, gl, HL, v, lo, hi])
    X = X[::-1]
    carry_shapes = [(m,), (m, m), (m,), (1,)]

    def back(c, row):
        mu, P, p, rep = _unpack(c, carry_shapes)  # μ_{j+1}, P_{j+1}, p_{j+1}
        J_j, JT, HF_j, gl_j, HL_j, v_j, lo_j, hi_j = _unpack(row, shapes)
        # with J = [A B]: [∇_s; ∇_v](ℓ_j + μᵀF_j), Jᵀp and the stage Hessian Q + JᵀPJ, each in
        # one product instead of one per block
        r = gl_j + _mv(JT, mu)
        w = _mv(JT, p)
        Q = HL_j + _mm(JT, _mm(P, J_j))
        for i in range(m):
            Q = Q + mu[i] * HF_j[i]
        g_j = r[m:]
        act = ((v_j <= lo_j) & (g_j > 0)) | ((v_j >= hi_j) & (g_j < 0))
        Qss, Qus, Quu = Q[:m, :m], Q[m:, :m], Q[m:, m:]
        qu = g_j + w[m:]
        Quu = jnp.where(act[:, None] | act[None, :], eye, Quu)
        Qus = jnp.where(act[:, None], 0.0, Qus)
        qu = jnp.where(act, 0.0, qu)
        sol, bad = _solve_uu(Quu, jnp.concatenate([Qus, qu[:, None]], 1), rel_floor)
        K, kff = -sol[:, :m], -sol[:, m]
        P_new = Qss + _mm(Qus.T, K)
        p_new = w[:m] + _mv(Qus.T, kff)
        rep = jnp.maximum(rep, bad.astype(rep.dtype))
        c_new = jnp.concatenate([r[:m], ((P_new + P_new.T) / 2).ravel(), p_new, rep])
        out = jnp.concatenate([K.ravel(), kff, g_j, act.astype(kff.dtype), mu])
        return c_new, out

    c0 = jnp.concatenate([gN, HN.ravel(), jnp.zeros(m + 1)])
    c, out = jax.lax.scan(back, c0, X)
    out = out[::-1]
    K, kff, g, act, mus = (
        a.reshape((N,) + s)
        for a, s in zip(
            jnp.split(out, np.cumsum([nu * m, nu, nu, nu])[:4].tolist(), axis=1),
            [(nu, m), (nu,), (nu,), (nu,), (m,)],
        )
    )
    return Backward(g, K, kff, act > 0.5, mus, c[-1] > 0.5)


def forward_pass(back: Backward, JF, ds0=None):
    """The direction of the LQ problem from the initial window deviation ``ds0`` (m,) (None: 0,
    the Newton step of the reduced problem): δv_j = K_j δs_j + k_j, δs_{j+1} = A_j δs_j +
    B_j δv_j; on an active bound −g (projected Newton)."""
    m = JF.shape[1]

    def fwd(ds, xs):
        K_j, k_j, J_j = xs
        du = K_j @ ds + k_j
        return J_j[:, :m] @ ds + J_j[:, m:] @ du, du

    ds0 = jnp.zeros(m) if ds0 is None else ds0
    _, du = jax.lax.scan(fwd, ds0, (back.K, back.kff, JF))
    return jnp.where(back.act, -back.g, du)


def newton_pass(derivs, v, lo, hi, rel_floor):
    """One backward pass (adjoint costates, reduced gradient, active set, Riccati recursion) and
    one forward pass (the direction). Returns (∇Ĵ (N, n_u), direction (N, n_u), costates
    μ_1 … μ_N (N, m), whether a stage's Q_uu was repaired). On an active bound δv = 0 in the
    LQ problem and the direction is −g (projected Newton)."""
    back = backward_pass(derivs, v, lo, hi, rel_floor)
    return back.g, forward_pass(back, derivs[0]), back.mus, back.repaired


class RiccatiNewton(AbstractIterativeSolver):
    """Single shooting + projected Newton on Ĵ(v) with the Newton step from a Riccati recursion.

    The iteration of :class:`~banach.control.solvers.ReferenceNLP` (same stopping rule: the
    projected gradient ‖P(v − ∇Ĵ) − v‖ ≤ ``gtol``; STALLED when the Armijo search finds no
    decrease in ``max_halvings`` halvings), with the exact reduced Newton direction computed in
    O(N) (module docstring). ``solve(problem, ctx, z0) -> (z, RiccatiReport)``; z holds the
    positions shot from the final controls and the adjoint multipliers of the problem's
    constraint form, so ``grad_norm`` is the full ‖∇Φ‖.
    """

    max_iter: int = eqx.field(static=True, default=50)
    gtol: jax.Array = eqx.field(converter=_nonnegative("gtol"), default=1e-10)
    rel_floor: jax.Array = eqx.field(converter=_nonnegative("rel_floor"), default=1e-12)
    max_halvings: int = eqx.field(static=True, default=40)

    def __check_init__(self):
        for name, low in (("max_iter", 1), ("max_halvings", 0)):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, int) or n < low:
                raise ValueError(f"RiccatiNewton: {name}={n!r}: must be an integer >= {low}")

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        check_problem(problem)
        return iterate(self, problem, ctx, z0, max_steps=self.max_iter, loop="while")

    # ---- pieces ---------------------------------------------------------------------------
    @staticmethod
    def _bounds(problem):
        return _bounds(problem)

    def _project(self, problem, v):
        lo, hi = self._bounds(problem)
        return jnp.clip(v, lo, hi)

    def _active(self, problem, v, g):
        lo, hi = self._bounds(problem)
        return ((v <= lo) & (g > 0)) | ((v >= hi) & (g < 0))

    def _point(self, problem, ctx, v, S):
        """(backward pass, ∂F/∂(s, v), projected gradient norm) at v (windows S)."""
        lo, hi = self._bounds(problem)
        derivs = stage_derivatives(problem, ctx, S, v)
        back = backward_pass(derivs, v, lo, hi, self.rel_floor)
        gn = jnp.linalg.norm(self._project(problem, v - back.g) - v)
        return back, derivs[0], gn

    def direction(self, problem: HorizonProblem, ctx: HorizonContext, v):
        """The projected Newton direction at controls v (N, n_u) (diagnostics and tests)."""
        check_problem(problem)
        v = jnp.asarray(v).reshape(problem.horizon, problem.n_u)
        back, JF, _ = self._point(problem, ctx, v, rollout(problem, ctx, v)[1])
        return forward_pass(back, JF)

    # ---- the protocol -----------------------------------------------------------------------
    def init(self, problem: HorizonProblem, ctx: HorizonContext, z0) -> _RiccatiState:
        check_problem(problem)
        _, v0, _ = problem.split(z0)
        v = self._project(problem, v0)
        f, S = rollout(problem, ctx, v)
        back, JF, gn = self._point(problem, ctx, v, S)
        return _RiccatiState(v, S, f, back, JF, gn, jnp.zeros((), bool))

    def step(self, problem, ctx, state: _RiccatiState) -> _RiccatiState:
        v, f, g = state.v, state.f, state.back.g
        # the direction's forward pass and the full step's rollout together
        d, f_full, S_full = rollout_along(problem, ctx, v, state.back, state.JF)
        trial = lambda s: self._project(problem, v + s * d)  # noqa: E731

        def armijo(s, f_new):
            return f_new <= f + 1e-4 * jnp.sum(g * (trial(s) - v))

        def cond(c):
            s, f_new, _, k = c
            return (k < self.max_halvings) & ~armijo(s, f_new)

        def body(c):
            s, _, _, k = c
            return (s / 2, *rollout(problem, ctx, trial(s / 2)), k + 1)

        s, f_new, S_new, _ = jax.lax.while_loop(cond, body, (1.0, f_full, S_full, 0))
        ok = armijo(s, f_new)
        v_new = jnp.where(ok, trial(s), v)
        S = jnp.where(ok, S_new, state.S)
        f2 = jnp.where(ok, f_new, f)
        back, JF, gn2 = self._point(problem, ctx, v_new, S)
        stalled = ~ok | ~(f2 < f)
        return _RiccatiState(v_new, S, f2, back, JF, gn2, stalled)

    def terminate(self, problem, ctx, state: _RiccatiState):
        return newton_termination(state.f, state.gn, state.stalled, self.gtol)

    def monitor(self, state: _RiccatiState):
        return state.gn

    def postprocess(self, problem, ctx, state: _RiccatiState, iterations, result, history):
        v, S, mus = state.v, state.S, state.back.mus
        k, n = problem.order, problem.n
        q_free = S[1:].reshape(problem.horizon, k, n)[:, -1]
        # c_pos,j = q_{j+k} − F_j,last: λ_pos,j = −μ_{j+1},last; derivative form c = −c_pos/Δt^k
        lam = -mus.reshape(problem.horizon, k, n)[:, -1]
        if problem.constraint_form == "derivative":
            lam = -(problem.dt**k) * lam
        z = problem.join(q_free, v, lam)
        gn, obj, res = report_point(problem, ctx, z)
        return z, RiccatiReport(
            iterations=iterations,
            grad_norm_first=history[0],
            grad_norm=gn,
            grad_norm_history=history,
            objective=obj,
            constraint_residual=res,
            status=result,
            repaired=state.back.repaired,
        )
