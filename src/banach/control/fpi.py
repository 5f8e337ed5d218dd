"""Fixed-point horizon optimisers: drive ∇Φ → 0 by Dineva's transformation (thesis Ch. 3).

The thesis replaces the reduced-gradient (GRG) solution of the horizon problem by a fixed point
iteration on the gradient of the auxiliary function Φ(z) (3.2)/(3.5) (SPEC §4.3):

- :class:`FPIJacobianTranspose` — the "original algorithm" of §3.4: Dineva's step (2.12) on the
  Jᵀ-modified problem (3.11) with response ∇Φ(z), target 0 and J = ∇∇Φ, i.e.

      h_i = (∇∇Φ)ᵀ∇Φ(z_i) = ∇∇Φ(z_i)·∇Φ(z_i)       (∇∇Φ is symmetric),
      z_{i+1} = z_i + [φ(A_opt‖h_i‖ + ξ*) − ξ*]·h_i/‖h_i‖.

  h is one Hessian-vector product (:meth:`HorizonProblem.hvp`); the Hessian is never formed in
  the loop. Near a stationary point the error maps by I + φ'(ξ*)·A_opt·(∇∇Φ)², so A_opt < 0 (for
  φ' > 0) with |A_opt| < 2/(φ'(ξ*)·λ_max(JᵀJ)); directions with small eigenvalues μ of JᵀJ
  contract by only ≈ 1 − |A_opt|·φ'·μ per step ("stagnation", see :func:`stagnation_floor`).
- :class:`FPISigma` — the Jacobian-free variant of §3.6–3.7: the σ rule (3.12) on ∇Φ itself,

      h_i = σ_i·∇Φ(z_i),  z_{i+1} = dineva_step(z_i, h_i),
      σ_1 = +1,  σ_{i+1} = +1 if (z_{i+1} − z_i)ᵀ(∇Φ(z_{i+1}) − ∇Φ(z_i)) ≥ 0 else −1

  with the step *just taken* (SPEC §1.3); σ restarts at +1 in every horizon (every ``solve``).
  No Hessian in the loop: one gradient per iteration.

Both solvers have the interface of :class:`banach.control.solvers.ReferenceNLP`,
``solve(problem, ctx, z0) -> (z, FPIReport)``, with a fixed number of inner iterations
``n_iter`` (the thesis: 100 and 12) or, with ``tol``, stopping as soon as ‖∇Φ‖ ≤ tol. A
non-finite iterate is caught: the iteration stops at the last finite iterate and reports
``status = DIVERGED`` with the iteration at which it happened — no NaN leaves the solver.

The initial iterate of a horizon (``init``) is a stated choice (docs/decisions.md):
``"shoot"`` (default) keeps the controls of ``z0`` (the receding-horizon loop passes the previous
horizon's controls, starting from u_ini), shoots the positions from them with the approximate
model — the feasible start point the reference solver uses too — and sets λ = 0; ``"nominal"``
puts the positions on the nominal instead; ``"inverse"`` takes the controls that make the
approximate model follow the nominal (:func:`nominal_controls`) and shoots from them;
``"given"`` uses ``z0`` as it is.

**An FPI point is an approximate stationary point and generally not feasible** (SPEC §4.3): every
report carries the largest constraint residual beside the objective; compare objectives only
together with it (:func:`compare_with_reference`, :class:`WithReference`).
"""

from __future__ import annotations

import abc
from math import comb
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..fpt import Phi, dineva_step, phi_linear, sigma_rule
from ..models.base import as_f64
from .horizon import HorizonContext, HorizonProblem
from .solvers import CONVERGED, DIVERGED, MAX_ITER, ReferenceNLP, report_point

__all__ = [
    "INITS",
    "ComparedReport",
    "Comparison",
    "FPIJacobianTranspose",
    "FPIReport",
    "FPISigma",
    "FPISolver",
    "Recorded",
    "RecordedReport",
    "WithReference",
    "compare_with_reference",
    "hessian_spectrum",
    "nominal_controls",
    "stagnation_floor",
]

#: the initial-iterate choices of the FPI solvers
INITS = ("shoot", "nominal", "inverse", "given")


class FPIReport(NamedTuple):
    """What an FPI solver reports per horizon (a superset of :class:`SolverReport`).

    ``grad_norm_history[i]`` is ‖∇Φ(z_i)‖ for i = 0 … ``iterations`` (NaN after the last one);
    ``grad_norm_first``/``grad_norm`` are ‖∇Φ‖ at the initial iterate and at the returned point.
    ``objective`` is the cost without the λ terms and ``constraint_residual``
    max|Δ^k q − Δt^k f̌| (state units) at the returned point. ``sigma_changes`` counts the flips
    of σ between consecutive steps (always 0 for the Jᵀ form). The four spectrum fields are the
    extreme eigenvalues of ∇∇Φ and of JᵀJ = (∇∇Φ)² at the returned point when the solver was
    built with ``spectrum=True``, NaN otherwise.
    """

    iterations: jax.Array
    grad_norm_first: jax.Array
    grad_norm: jax.Array
    grad_norm_history: jax.Array
    objective: jax.Array
    constraint_residual: jax.Array
    status: jax.Array  # CONVERGED (tol reached) | MAX_ITER (budget used) | DIVERGED
    sigma_changes: jax.Array
    hess_eig_min: jax.Array
    hess_eig_max: jax.Array
    jtj_eig_min: jax.Array
    jtj_eig_max: jax.Array


# ------------------------------------------------------------------------------------------------
# diagnostics (dense; never in a solver loop)
# ------------------------------------------------------------------------------------------------
def hessian_spectrum(problem: HorizonProblem, ctx: HorizonContext, z):
    """(λ_min, λ_max) of ∇∇Φ(z) and (μ_min, μ_max) of JᵀJ = (∇∇Φ)² — dense, diagnostics only.

    ∇∇Φ is symmetric, so eig(JᵀJ) = eig(∇∇Φ)² (SPEC §4.3).
    """
    w = jnp.linalg.eigvalsh(problem.hessian(z, ctx))
    mu = w * w
    return w[0], w[-1], jnp.min(mu), jnp.max(mu)


def stagnation_floor(problem: HorizonProblem, ctx: HorizonContext, z0, A, n_iter: int,
                     phi: Phi = phi_linear, form: str = "jt"):
    """The part of ∇Φ(z₀) an FPI budget cannot remove: ‖P·g₀‖ (issue 4's definition).

    g₀ = ∇Φ(z₀) at the horizon's initial iterate z₀ and P the orthogonal projector onto the
    eigenvectors of J(z₀)ᵀJ(z₀) = ∇∇Φ(z₀)² whose eigenvalues μ satisfy
    ``n_iter·|A|·φ'(ξ*)·μ < 1``: along those the linearised Jᵀ iteration, which multiplies the
    component by (1 − |A|φ'μ) per step, keeps more than (1 − 1/n)^n ≈ e⁻¹ of it after n_iter
    steps — it cannot move them in its budget. ``form="sigma"`` uses the σ iteration's rates
    |eig ∇∇Φ| in place of μ (the floor of a σ run; the issue's definition is ``"jt"``).
    Dense Hessian and ``eigh``: a diagnostic.
    """
    if form not in ("jt", "sigma"):
        raise ValueError(f"form={form!r}: must be 'jt' or 'sigma'")
    return _floor(problem.grad(z0, ctx), problem.hessian(z0, ctx), A, n_iter, phi, form == "sigma")


def _floor(g0, H0, A, n_iter, phi: Phi, sigma):
    """‖P g₀‖ from the gradient and the dense Hessian at z₀; ``sigma`` may be a traced bool."""
    w, Q = jnp.linalg.eigh(H0)
    rate = jnp.where(sigma, jnp.abs(w), w * w)
    slow = n_iter * jnp.abs(A) * phi.slope * rate < 1.0
    return jnp.linalg.norm(jnp.where(slow, Q.T @ g0, 0.0))


def nominal_controls(problem: HorizonProblem, ctx: HorizonContext):
    """Control variables v_j with f̌(x_N,j, u(v_j)) = Δ^k y_N,j/Δt^k: the model's inverse on the nominal.

    States and k-th differences of ``ctx.y_nom`` on the grid, the approximate model's
    ``inverse``, mapped back through ``problem.control_map.inverse``. Needs the tracked output to
    be the position (plants of order ≥ 2).
    """
    if problem.control_block != 1:
        raise ValueError(f"nominal_controls: control_block={problem.control_block}: needs one control per step (1)")
    k, N = problem.order, problem.horizon
    y = jnp.asarray(ctx.y_nom, dtype=jnp.float64).reshape(N + k, problem.n)
    states = problem.grid_states(y)[:N]
    acc = sum((-1) ** (k - i) * comb(k, i) * y[i: i + N] for i in range(k + 1)) / problem.dt**k
    ts = ctx.t0 + problem.dt * jnp.arange(N)
    u = jax.vmap(problem.model.inverse)(ts, states, acc)
    return problem.control_map.inverse(u.reshape(N, problem.n_u))


# ------------------------------------------------------------------------------------------------
# the solvers
# ------------------------------------------------------------------------------------------------
class FPISolver(eqx.Module):
    """Common loop of the FPI solvers: Dineva steps (2.12) on a direction built from ∇Φ.

    Fields: ``A_opt`` (the adaptive parameter; a float64 array, so runs differing only in it
    share one compiled executable), ``phi`` (φ of (2.12)), ``n_iter`` (the inner-iteration
    budget, static), ``tol`` (static: None = always ``n_iter`` iterations, as the thesis; a
    number = stop as soon as ‖∇Φ‖ ≤ tol, status CONVERGED), ``init`` (static, one of
    :data:`INITS`), ``spectrum`` (static: also report the extreme eigenvalues of ∇∇Φ and JᵀJ at
    the returned point, with a dense Hessian — off the hot path, default off).
    """

    A_opt: jax.Array = eqx.field(converter=as_f64)
    phi: Phi = phi_linear
    n_iter: int = eqx.field(static=True, default=100)
    tol: float | None = eqx.field(static=True, default=None)
    init: str = eqx.field(static=True, default="shoot")
    spectrum: bool = eqx.field(static=True, default=False)

    #: the σ variant (3.12) flips the sign of the step; the Jᵀ form does not
    uses_sigma: ClassVar[bool] = False

    def __check_init__(self):
        if isinstance(self.n_iter, bool) or not isinstance(self.n_iter, int) or self.n_iter < 1:
            raise ValueError(f"n_iter={self.n_iter!r}: must be an integer >= 1")
        if self.tol is not None:
            t = self.tol
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t < float("inf"):
                raise ValueError(f"tol={t!r}: must be None or a finite number > 0")
        if self.init not in INITS:
            raise ValueError(f"init={self.init!r}: must be one of {', '.join(INITS)}")
        if not isinstance(self.A_opt, jax.core.Tracer):
            a = jnp.asarray(self.A_opt)
            if a.shape != () or not bool(jnp.isfinite(a)):
                shown = float(a) if a.shape == () else self.A_opt
                raise ValueError(f"A_opt={shown!r}: must be a finite scalar")

    @property
    def form(self) -> str:
        """'sigma' or 'jt': the rates the stagnation floor uses (see :func:`stagnation_floor`)."""
        return "sigma" if self.uses_sigma else "jt"

    @abc.abstractmethod
    def direction(self, problem: HorizonProblem, ctx: HorizonContext, z, g, sigma):
        """The error h of Dineva's step at z (g = ∇Φ(z), σ the current sign)."""

    # ---- the start point ----------------------------------------------------------------
    def start(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """The initial iterate of the horizon (see ``init``)."""
        z0 = jnp.asarray(z0, dtype=jnp.float64)
        if self.init == "given":
            return z0
        _, v, _ = problem.split(z0)
        lam = jnp.zeros((problem.horizon, problem.n), dtype=jnp.float64)
        if self.init == "inverse":
            v = nominal_controls(problem, ctx)
        if self.init == "nominal":
            k = problem.order
            q = jnp.asarray(ctx.y_nom, dtype=jnp.float64)[k:].reshape(problem.horizon, problem.n)
        else:
            q = problem.shoot(v, ctx)
        return problem.join(q, v, lam)

    # ---- the iteration ------------------------------------------------------------------
    def _done(self, gn):
        return jnp.asarray(False) if self.tol is None else gn <= self.tol

    def grad_and_direction(self, problem: HorizonProblem, ctx: HorizonContext, z, sigma):
        """(∇Φ(z), h) at z: the gradient and the error of the step from z (see :meth:`direction`).

        One call per iteration, both at the same point, so a direction that differentiates ∇Φ
        can share its evaluation (:class:`FPIJacobianTranspose`).
        """
        g = problem.grad(z, ctx)
        return g, self.direction(problem, ctx, z, g, sigma)

    def iterate(self, problem: HorizonProblem, ctx: HorizonContext, z):
        """Inner iterations from z: ``(z, g, iterations, status, history, σ flips)``.

        One Dineva step per iteration; a step whose result or gradient is not finite is
        rejected and stops the iteration with status DIVERGED (``iterations`` is then the index
        of the failed step). With ``tol`` a ``while_loop`` stops early; without, a ``scan`` of
        exactly ``n_iter`` steps.

        The carry holds the direction h of the *next* step besides z and ∇Φ(z): each iteration
        takes the step, then evaluates ∇Φ and h at the new point together
        (:meth:`grad_and_direction`: for FPI-Jᵀ one linearisation of ∇Φ, where a Hessian-vector
        product at the old point would evaluate ∇Φ a second time). The same steps in the same
        order; the last iteration's h goes unused. Without ``tol`` the history is the scan's
        per-iteration output (NaN for the iterations a stopped horizon skips), not a carried
        array updated at a traced index — under ``vmap`` that was a scatter and a select of the
        whole (batch, n_iter + 1) array every iteration.
        """
        n = self.n_iter
        g, h = self.grad_and_direction(problem, ctx, z, jnp.asarray(1.0))
        gn0 = jnp.linalg.norm(g)
        finite0 = jnp.all(jnp.isfinite(z)) & jnp.isfinite(gn0)
        status0 = jnp.where(~finite0, DIVERGED, jnp.where(self._done(gn0), CONVERGED, -1))

        def step(c):
            z, g, h, sigma, it, status, flips = c
            z_new = dineva_step(z, h, self.A_opt, self.phi)
            if self.uses_sigma:
                g_new = problem.grad(z_new, ctx)
                sigma_new = sigma_rule(z_new - z, g_new - g)
                h_new = self.direction(problem, ctx, z_new, g_new, sigma_new)
            else:
                sigma_new = sigma
                g_new, h_new = self.grad_and_direction(problem, ctx, z_new, sigma)
            gn = jnp.linalg.norm(g_new)
            finite = jnp.all(jnp.isfinite(z_new)) & jnp.isfinite(gn)
            it = it + 1
            done = self._done(gn)
            if self.uses_sigma:
                # a flip counts when the next step is taken with the other sign
                flips = flips + jnp.where(finite & (it < n) & ~done & (sigma_new != sigma), 1, 0)
            status = jnp.where(~finite, DIVERGED,
                     jnp.where(done, CONVERGED,
                     jnp.where(it >= n, MAX_ITER, -1)))
            keep = lambda new, old: jnp.where(finite, new, old)
            c = (keep(z_new, z), keep(g_new, g), keep(h_new, h), keep(sigma_new, sigma), it, status, flips)
            return c, jnp.where(finite, gn, jnp.nan)

        carry = (z, g, h, jnp.asarray(1.0), jnp.array(0), status0, jnp.array(0))
        if self.tol is None:
            def body(c, _):
                # after a rejected step (or a non-finite start) the carry stays as it is
                return jax.lax.cond(c[5] < 0, step, lambda c: (c, jnp.asarray(jnp.nan)), c)

            carry, recorded = jax.lax.scan(body, carry, None, length=n)
            hist = jnp.concatenate([gn0[None], recorded])
        else:
            def body_tol(ch):
                c, hist = ch
                c, gn = step(c)
                return c, hist.at[c[4]].set(gn)

            hist0 = jnp.full(n + 1, jnp.nan).at[0].set(gn0)
            carry, hist = jax.lax.while_loop(lambda ch: ch[0][5] < 0, body_tol, (carry, hist0))
        z, g, _, _, it, status, flips = carry
        return z, g, it, status, hist, flips

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """Drive ∇Φ towards 0 from the initial iterate of ``init``; returns ``(z, FPIReport)``."""
        z, _, it, status, hist, flips = self.iterate(problem, ctx, self.start(problem, ctx, z0))
        gn, obj, res = report_point(problem, ctx, z)
        nan = jnp.asarray(jnp.nan)
        spec = hessian_spectrum(problem, ctx, z) if self.spectrum else (nan,) * 4
        return z, FPIReport(it, hist[0], gn, hist, obj, res, status, flips, *spec)


class FPIJacobianTranspose(FPISolver):
    """FPI-Jᵀ, the thesis's "original algorithm" (§3.4, (3.11); SPEC §4.3).

    Dineva's step (2.12) with h = ∇∇Φ(z)·∇Φ(z) (one Hessian-vector product), target 0. Thesis
    settings (§3.4): φ(ξ) = ξ/2 + 0.3, A_opt ∈ {−1e-5, −1e-2}, 100 inner iterations. With φ
    linear the step is z ← z + (A_opt/2)·∇∇Φ∇Φ, a gradient step on ½‖∇Φ‖² with step |A_opt|/2;
    it is stable while |A_opt|·φ'(ξ*)·λ_max(JᵀJ) < 2 (A_opt = −1e-1 diverges on the vdP horizon).

    Example:
        >>> solver = FPIJacobianTranspose(-1e-2, n_iter=100)        # doctest: +SKIP
        >>> z, report = solver.solve(problem, ctx, z0)               # doctest: +SKIP
    """

    def direction(self, problem, ctx, z, g, sigma):
        return problem.hvp(z, ctx, g)

    def grad_and_direction(self, problem, ctx, z, sigma):
        """∇Φ(z) and h = ∇∇Φ(z)·∇Φ(z) from one linearisation of ∇Φ at z (``jax.linearize``:
        the gradient is its primal output, the Hessian-vector product its tangent map) — what
        :meth:`direction` gives, without evaluating ∇Φ twice (:meth:`HorizonProblem.hvp` is this
        forward-over-reverse product). A subclass that overrides :meth:`direction`, or a problem
        with its own ``hvp``, gets the generic gradient, then :meth:`direction`."""
        if type(self).direction is not FPIJacobianTranspose.direction or \
                getattr(type(problem), "hvp", None) is not HorizonProblem.hvp:
            return super().grad_and_direction(problem, ctx, z, sigma)
        g, hvp = jax.linearize(lambda zz: problem.grad(zz, ctx), z)
        return g, hvp(g)


class FPISigma(FPISolver):
    """FPI-σ, the Jacobian-free sign-switching variant (§3.6–3.7, (3.12); SPEC §1.3, §4.3).

    Dineva's step with h = σ·∇Φ(z): σ starts at +1 in every horizon and is set after each step
    from the step just taken, σ = +1 if Δzᵀ Δ∇Φ ≥ 0 else −1. One gradient per iteration, no
    Hessian. Locally a direction with eigenvalue w of ∇∇Φ contracts by |1 + A·φ'·σ·w|: one sign
    of w at a time. Thesis settings (§3.7): φ linear, A_opt = −2.5e-2, 12 inner iterations.
    ``sigma_changes`` counts the sign flips between consecutive steps.
    """

    uses_sigma: ClassVar[bool] = True
    n_iter: int = eqx.field(static=True, default=12)

    def direction(self, problem, ctx, z, g, sigma):
        return sigma * g


# ------------------------------------------------------------------------------------------------
# solver quality against the reference NLP solver (issue 4, item 4)
# ------------------------------------------------------------------------------------------------
class Comparison(NamedTuple):
    """An FPI point against the reference optimum from the same start, with its diagnostics.

    ``stagnation_floor`` (‖P g₀‖ at the FPI's initial iterate, :func:`stagnation_floor` with the
    solver's own form), ``hess_eig_min/max`` and ``jtj_eig_min/max`` (extreme eigenvalues of ∇∇Φ
    and JᵀJ at the FPI point), ``nominal_distance`` (max |y_N − y| over the free grid points of
    the FPI point, output units), and for the reference (:class:`ReferenceNLP`, which reaches the
    feasible optimum): ``ref_*`` (objective, ‖∇Φ‖, constraint residual, status, iterations,
    distance from the nominal); ``objective_gap`` = (J_FPI − J_ref)/|J_ref| (negative when the
    infeasible FPI point "beats" the optimum — read it with the FPI's constraint residual),
    ``position_distance`` (max |q_FPI − q_ref|) and ``control_distance`` (max |u_FPI − u_ref|).
    """

    stagnation_floor: jax.Array
    hess_eig_min: jax.Array
    hess_eig_max: jax.Array
    jtj_eig_min: jax.Array
    jtj_eig_max: jax.Array
    nominal_distance: jax.Array
    ref_objective: jax.Array
    ref_grad_norm: jax.Array
    ref_constraint_residual: jax.Array
    ref_status: jax.Array
    ref_iterations: jax.Array
    ref_nominal_distance: jax.Array
    objective_gap: jax.Array
    position_distance: jax.Array
    control_distance: jax.Array


def compare_with_reference(problem: HorizonProblem, ctx: HorizonContext, z_start, z, A, n_iter: int,
                           phi: Phi = phi_linear, sigma_form=False,
                           reference: ReferenceNLP | None = None) -> Comparison:
    """Solve the horizon with ``reference`` from ``z_start`` and compare with the FPI point ``z``.

    ``z_start`` is the FPI's initial iterate (``solver.start(problem, ctx, z0)``): with
    ``init="shoot"`` its controls are the ones the reference starts from and its positions the
    ones the reference shoots, so both solvers start at the same point. ``A``, ``n_iter``,
    ``phi`` and ``sigma_form`` are the FPI solver's (A_opt, budget, φ, σ variant — a bool that
    may be an array, so the σ and Jᵀ runs of one horizon length share one compiled comparison);
    they define the stagnation floor. The objective gap, the FPI point's constraint residual
    (in its report) and the distance between the two points go together (SPEC §4.3). Two dense
    Hessians (at z_start and z, in one vmapped trace) and a reference solve (``reference``,
    default ``ReferenceNLP()``): a diagnostic, to be mapped over the horizons of a run after it.
    """
    zs = jnp.stack([z_start, z])
    g0 = problem.grad(z_start, ctx)
    H = jax.vmap(lambda zz: problem.hessian(zz, ctx))(zs)
    floor = _floor(g0, H[0], A, n_iter, phi, sigma_form)
    w = jnp.linalg.eigvalsh(H[1])
    spec = (w[0], w[-1], jnp.min(w * w), jnp.max(w * w))
    reference = ReferenceNLP() if reference is None else reference
    z_ref, ref = reference.solve(problem, ctx, z_start)
    q, v, _ = problem.split(z)
    q_ref, v_ref, _ = problem.split(z_ref)
    obj = problem.objective(z, ctx)
    gap = (obj - ref.objective) / jnp.maximum(jnp.abs(ref.objective), 1e-300)
    y, y_ref = problem.outputs(problem.grid(q, ctx)), problem.outputs(problem.grid(q_ref, ctx))
    k = problem.order
    return Comparison(
        floor, *spec, jnp.max(jnp.abs(ctx.y_nom[k:] - y[k:])),
        ref.objective, ref.grad_norm, ref.constraint_residual, ref.status, ref.iterations,
        jnp.max(jnp.abs(ctx.y_nom[k:] - y_ref[k:])), gap, jnp.max(jnp.abs(y - y_ref)),
        jnp.max(jnp.abs(problem.control_map(v) - problem.control_map(v_ref))))


class ComparedReport(NamedTuple):
    """:class:`FPIReport` (the FPI solve) followed by :class:`Comparison` (``cmp_`` prefix on the
    fields both have: the spectrum at the FPI point)."""

    iterations: jax.Array
    grad_norm_first: jax.Array
    grad_norm: jax.Array
    grad_norm_history: jax.Array
    objective: jax.Array
    constraint_residual: jax.Array
    status: jax.Array
    sigma_changes: jax.Array
    hess_eig_min: jax.Array
    hess_eig_max: jax.Array
    jtj_eig_min: jax.Array
    jtj_eig_max: jax.Array
    stagnation_floor: jax.Array
    cmp_hess_eig_min: jax.Array
    cmp_hess_eig_max: jax.Array
    cmp_jtj_eig_min: jax.Array
    cmp_jtj_eig_max: jax.Array
    nominal_distance: jax.Array
    ref_objective: jax.Array
    ref_grad_norm: jax.Array
    ref_constraint_residual: jax.Array
    ref_status: jax.Array
    ref_iterations: jax.Array
    ref_nominal_distance: jax.Array
    objective_gap: jax.Array
    position_distance: jax.Array
    control_distance: jax.Array


class WithReference(eqx.Module):
    """An FPI solver that also solves each horizon with the reference solver, inside the loop.

    ``solve(problem, ctx, z0) -> (z_FPI, ComparedReport)``: a drop-in solver for
    :class:`RecedingHorizon` (the loop goes on with the FPI point). Costly (the reference solve
    and two dense Hessians per horizon, and their compile time); the experiments record the
    horizons with :class:`Recorded` instead and compare afterwards, batched
    (:func:`compare_with_reference` under ``vmap``) — the same numbers.
    """

    solver: FPISolver
    reference: ReferenceNLP = ReferenceNLP()

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        s = self.solver
        start = s.start(problem, ctx, z0)
        z, rep = s.solve(problem, ctx, z0)
        cmp = compare_with_reference(problem, ctx, start, z, s.A_opt, s.n_iter, s.phi, s.uses_sigma, self.reference)
        return z, ComparedReport(*rep, *cmp)


class RecordedReport(NamedTuple):
    """:class:`FPIReport` plus what a later, batched comparison needs: the horizon's context
    (``t0``, ``x0``, ``y_nom``), the FPI's initial iterate ``z_start`` and its result ``z``."""

    iterations: jax.Array
    grad_norm_first: jax.Array
    grad_norm: jax.Array
    grad_norm_history: jax.Array
    objective: jax.Array
    constraint_residual: jax.Array
    status: jax.Array
    sigma_changes: jax.Array
    hess_eig_min: jax.Array
    hess_eig_max: jax.Array
    jtj_eig_min: jax.Array
    jtj_eig_max: jax.Array
    t0: jax.Array
    x0: jax.Array
    y_nom: jax.Array
    z_start: jax.Array
    z: jax.Array


class Recorded(eqx.Module):
    """Wrap an FPI solver so that its report records the horizon (see :class:`RecordedReport`).

    The receding-horizon loop stacks every report field per horizon, so after a run
    ``HorizonContext(rep["t0"], rep["x0"], rep["y_nom"])``, ``rep["z_start"]`` and ``rep["z"]``
    feed :func:`compare_with_reference` under ``vmap``.
    """

    solver: FPISolver

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        start = self.solver.start(problem, ctx, z0)
        z, rep = self.solver.solve(problem, ctx, z0)
        return z, RecordedReport(*rep, jnp.asarray(ctx.t0, dtype=jnp.float64), ctx.x0, ctx.y_nom, start, z)
