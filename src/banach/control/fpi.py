"""Fixed-point horizon optimisers: drive ∇Φ → 0 by Dineva's transformation (thesis Ch. 3).

The thesis replaces the reduced-gradient (GRG) solution of the horizon problem by a fixed point
iteration on the gradient of the auxiliary function Φ(z) (3.2)/(3.5):

- :class:`FPIJacobianTranspose` — the "original algorithm" of §3.4: Dineva's step (2.12) on the
  Jᵀ-modified problem (3.11) with response ∇Φ(z), target 0 and J = ∇∇Φ, i.e.

      h_i = (∇∇Φ)ᵀ∇Φ(z_i) = ∇∇Φ(z_i)·∇Φ(z_i)       (∇∇Φ is symmetric),
      z_{i+1} = z_i + [φ(A_opt‖h_i‖ + ξ*) − ξ*]·h_i/‖h_i‖.

  h is one Hessian-vector product (a linearisation of ∇Φ); the Hessian is never formed in
  the loop. Near a stationary point the error maps by I + φ'(ξ*)·A_opt·(∇∇Φ)², so A_opt < 0 (for
  φ' > 0) with |A_opt| < 2/(φ'(ξ*)·λ_max(JᵀJ)); directions with small eigenvalues μ of JᵀJ
  contract by only ≈ 1 − |A_opt|·φ'·μ per step ("stagnation", see :func:`stagnation_floor`).
- :class:`FPISigma` — the Jacobian-free variant of §3.6–3.7: the σ rule (3.12) on ∇Φ itself,

      h_i = σ_i·∇Φ(z_i),  z_{i+1} = dineva_step(z_i, h_i),
      σ_1 = +1,  σ_{i+1} = +1 if (z_{i+1} − z_i)ᵀ(∇Φ(z_{i+1}) − ∇Φ(z_i)) ≥ 0 else −1

  with the step *just taken*; σ restarts at +1 in every horizon (every ``solve``).
  No Hessian in the loop: one gradient per iteration.

Both solvers are iterations on the protocol of :mod:`banach.solve` and have the interface of
:class:`banach.control.solvers.ReferenceNLP`, ``solve(problem, ctx, z0) -> (z, FPIReport)``,
with a budget of ``n_iter`` inner iterations (the thesis: 100 and 12) and, with ``tol`` > 0,
stopping as soon as ‖∇Φ‖ ≤ tol. A non-finite iterate is caught: the iteration stops at the last
finite iterate and reports ``status = DIVERGED`` with the iteration at which it happened — no
NaN leaves the solver.

The initial iterate of a horizon (``start_from``) is a stated choice (docs/decisions.md):
``"shoot"`` (default) keeps the controls of ``z0`` (the receding-horizon loop passes the previous
horizon's controls, starting from u_ini), shoots the positions from them with the approximate
model — the feasible start point the reference solver uses too — and sets λ = 0; ``"nominal"``
puts the positions on the nominal instead; ``"inverse"`` takes the controls that make the
approximate model follow the nominal (:func:`nominal_controls`) and shoots from them;
``"given"`` uses ``z0`` as it is.

Bounds: the problem's soft ``state_bounds`` are part of Φ, so the FPI solvers see them through
∇Φ like any cost term. Its hard ``control_bounds`` they refuse (``ValueError``): the iteration
drives ∇Φ → 0, and at an optimum with an active bound ∇Φ ≠ 0 (docs/decisions.md, "State
bounds: a soft penalty"); bound the inputs by the tanh map (``BoundedMap``) instead, or use
:class:`ReferenceNLP`.

**An FPI point is an approximate stationary point and generally not feasible**: every
report carries the largest constraint residual beside the objective; compare objectives only
together with it (:func:`compare_with_reference`, :class:`WithReference`).
"""

from __future__ import annotations

import abc
import dataclasses
from math import comb
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from ..fpt import Phi, dineva_step, phi_linear, sigma_rule
from .._checks import as_f64, checker
from .horizon import HorizonContext, HorizonProblem
from ..solve import RUNNING, AbstractFixedPointIteration, iterate
from .solvers import CONVERGED, DIVERGED, ReferenceNLP, SolverReport, report_point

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


class FPIReport(SolverReport):
    """What an FPI solver reports per horizon: the :class:`SolverReport` fields, and

    ``sigma_changes`` (the flips of σ between consecutive steps; always 0 for the Jᵀ form) and
    the extreme eigenvalues of ∇∇Φ and of JᵀJ = (∇∇Φ)² at the returned point
    (``hess_eig_min/max``, ``jtj_eig_min/max``) when the solver was built with
    ``spectrum=True``, NaN otherwise. ``status`` is CONVERGED (tol reached), MAX_ITER (budget
    used) or DIVERGED (a rejected step; ``iterations`` is its index).
    """

    sigma_changes: jax.Array
    hess_eig_min: jax.Array
    hess_eig_max: jax.Array
    jtj_eig_min: jax.Array
    jtj_eig_max: jax.Array


def _extend(report, cls, **fields):
    """``report`` as the subclass ``cls`` with the added ``fields`` (by name)."""
    return cls(**{f.name: getattr(report, f.name) for f in dataclasses.fields(report)}, **fields)


# ------------------------------------------------------------------------------------------------
# diagnostics (dense; never in a solver loop)
# ------------------------------------------------------------------------------------------------
def hessian_spectrum(problem: HorizonProblem, ctx: HorizonContext, z):
    """(λ_min, λ_max) of ∇∇Φ(z) and (μ_min, μ_max) of JᵀJ = (∇∇Φ)² — dense, diagnostics only.

    ∇∇Φ is symmetric, so eig(JᵀJ) = eig(∇∇Φ)².
    """
    w = jnp.linalg.eigvalsh(problem.hessian(z, ctx))
    mu = w * w
    return w[0], w[-1], jnp.min(mu), jnp.max(mu)


def stagnation_floor(
    problem: HorizonProblem,
    ctx: HorizonContext,
    z0,
    A,
    n_iter: int,
    phi: Phi = phi_linear,
    form: str = "jt",
):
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
    """Control variables v_j with f̌(x_N,j, u(v_j)) = Δ^k y_N,j/Δt^k: the model's inverse on the
    nominal.

    States and k-th differences of ``ctx.y_nom`` on the grid, the approximate model's
    ``inverse``, mapped back through ``problem.control_map.inverse``. Needs the tracked output to
    be the position (plants of order ≥ 2).
    """
    if problem.control_block != 1:
        raise ValueError(
            f"nominal_controls: control_block={problem.control_block}: needs one control per step "
            "(1)"
        )
    k, N = problem.order, problem.horizon
    y = jnp.asarray(ctx.y_nom, dtype=jnp.float64).reshape(N + k, problem.n)
    states = problem.grid_states(y)[:N]
    acc = sum((-1) ** (k - i) * comb(k, i) * y[i : i + N] for i in range(k + 1)) / problem.dt**k
    ts = ctx.t0 + problem.dt * jnp.arange(N)
    if ctx.d is None:
        u = jax.vmap(problem.model.inverse)(ts, states, acc)
    else:
        u = jax.vmap(problem.model.inverse)(ts, states, acc, ctx.d)
    return problem.control_map.inverse(u.reshape(N, problem.n_u))


# ------------------------------------------------------------------------------------------------
# the solvers
# ------------------------------------------------------------------------------------------------
class _FPIState(eqx.Module):
    """The iterate of an FPI solver: z, ∇Φ(z), the error h of the next step, σ, ‖∇Φ(z)‖,
    whether the last step was accepted (finite), the σ flips counted so far and whether the
    next step flips σ."""

    z: jax.Array
    g: jax.Array
    h: jax.Array
    sigma: jax.Array
    gn: jax.Array
    finite: jax.Array
    flips: jax.Array
    flip_next: jax.Array


class FPISolver(AbstractFixedPointIteration):
    """Common iteration of the FPI solvers: Dineva steps (2.12) on a direction built from ∇Φ.

    An iteration on the protocol of :mod:`banach.solve`. Fields: ``A_opt`` (the adaptive
    parameter, data), ``phi`` (φ of (2.12)), ``n_iter`` (the inner-iteration budget, static),
    ``tol`` (data, default 0: stop as soon as ‖∇Φ‖ ≤ tol, status CONVERGED; 0 runs the whole
    budget, as the thesis), ``loop`` (static: ``"scan"``, default, runs ``n_iter`` iterations and
    skips those after termination; ``"while"`` stops at termination — the same iterates),
    ``start_from`` (static, one of :data:`INITS`), ``spectrum`` (static: also report the extreme
    eigenvalues of ∇∇Φ and JᵀJ at the returned point, with a dense Hessian — off the hot path,
    default off).

    One Dineva step per iteration; a step whose result or gradient is not finite is rejected
    and ends the iteration with status DIVERGED (``iterations`` is then the index of the failed
    step). The state holds the error h of the *next* step besides z and ∇Φ(z): each iteration
    takes the step, then evaluates ∇Φ and h at the new point together (:meth:`evaluate`).
    """

    A_opt: jax.Array = eqx.field(converter=as_f64)
    phi: Phi = phi_linear
    n_iter: int = eqx.field(static=True, default=100)
    tol: jax.Array = eqx.field(
        converter=checker(
            "FPISolver",
            "tol",
            lambda v: v >= 0,
            "a finite number >= 0 (0: always the whole budget n_iter)",
            convert=as_f64,
        ),
        default=0.0,
    )
    loop: str = eqx.field(static=True, default="scan")
    start_from: str = eqx.field(static=True, default="shoot")
    spectrum: bool = eqx.field(static=True, default=False)

    #: the σ variant (3.12) flips the sign of the step; the Jᵀ form does not
    uses_sigma: ClassVar[bool] = False

    def __check_init__(self):
        if isinstance(self.n_iter, bool) or not isinstance(self.n_iter, int) or self.n_iter < 1:
            raise ValueError(f"n_iter={self.n_iter!r}: must be an integer >= 1")
        if self.start_from not in INITS:
            raise ValueError(f"start_from={self.start_from!r}: must be one of {', '.join(INITS)}")
        if self.loop not in ("scan", "while"):
            raise ValueError(f"loop={self.loop!r}: must be 'scan' or 'while'")
        if not isinstance(self.A_opt, jax.core.Tracer):
            a = jnp.asarray(self.A_opt)
            if a.shape != () or not bool(jnp.isfinite(a)):
                shown = float(a) if a.shape == () else self.A_opt
                raise ValueError(f"A_opt={shown!r}: must be a finite scalar")

    @property
    def budget(self) -> int:
        """The iteration budget :meth:`solve` runs with (``n_iter``)."""
        return self.n_iter

    @property
    def form(self) -> str:
        """'sigma' or 'jt': the rates the stagnation floor uses (see :func:`stagnation_floor`)."""
        return "sigma" if self.uses_sigma else "jt"

    @abc.abstractmethod
    def evaluate(self, problem: HorizonProblem, ctx: HorizonContext, z, previous: _FPIState | None):
        """``(∇Φ(z), h, σ)`` at z: the gradient, the error of the step from z and its sign;
        ``previous`` is the state the step to z started from (None at the first iterate)."""

    # ---- the start point ----------------------------------------------------------------
    def start(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """The initial iterate of the horizon (see ``start_from``)."""
        if getattr(problem, "control_bounds", None) is not None:  # duck-typed problems too
            raise ValueError(
                f"{type(self).__name__}: the problem has control_bounds: the FPI solvers do not "
                "keep hard bounds (they drive ∇Φ → 0, which an active bound prevents); bound the "
                "inputs by control_map=BoundedMap.from_bounds(lo, hi) instead, or solve with "
                "ReferenceNLP"
            )
        z0 = jnp.asarray(z0, dtype=jnp.float64)
        if self.start_from == "given":
            return z0
        _, v, _ = problem.split(z0)
        lam = jnp.zeros((problem.horizon, problem.n), dtype=jnp.float64)
        if self.start_from == "inverse":
            v = nominal_controls(problem, ctx)
        if self.start_from == "nominal":
            k = problem.order
            q = jnp.asarray(ctx.y_nom, dtype=jnp.float64)[k:].reshape(problem.horizon, problem.n)
        else:
            q = problem.shoot(v, ctx)
        return problem.join(q, v, lam)

    # ---- the protocol ------------------------------------------------------------------------
    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """Drive ∇Φ towards 0 from the initial iterate of ``start_from``; returns ``(z,
        FPIReport)``."""
        return iterate(self, problem, ctx, z0, max_steps=self.n_iter, loop=self.loop)

    def init(self, problem: HorizonProblem, ctx: HorizonContext, z0) -> _FPIState:
        z = self.start(problem, ctx, z0)
        g, h, sigma = self.evaluate(problem, ctx, z, None)
        gn = jnp.linalg.norm(g)
        finite = jnp.all(jnp.isfinite(z)) & jnp.isfinite(gn)
        return _FPIState(z, g, h, sigma, gn, finite, jnp.array(0), jnp.array(False))

    def step(self, problem: HorizonProblem, ctx: HorizonContext, state: _FPIState) -> _FPIState:
        return self.restart(problem, ctx, state, self.map(problem, ctx, state))

    def map(self, problem: HorizonProblem, ctx: HorizonContext, state: _FPIState):
        """The fixed-point map at the state's iterate: Dineva's step (2.12) z + ψ(‖h‖)·h."""
        return dineva_step(state.z, state.h, self.A_opt, self.phi)

    def point(self, state: _FPIState):
        return state.z

    def restart(
        self, problem: HorizonProblem, ctx: HorizonContext, state: _FPIState, z
    ) -> _FPIState:
        """The state at the new iterate z reached from ``state``: ∇Φ and h there; a non-finite
        z or gradient is rejected (the state stays, ``finite`` False)."""
        # a flip counts when the next step is taken with the other sign: this one
        flips = state.flips + jnp.where(state.flip_next, 1, 0)
        g, h, sigma = self.evaluate(problem, ctx, z, state)
        gn = jnp.linalg.norm(g)
        finite = jnp.all(jnp.isfinite(z)) & jnp.isfinite(gn)
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        return _FPIState(
            keep(z, state.z),
            keep(g, state.g),
            keep(h, state.h),
            keep(sigma, state.sigma),
            keep(gn, state.gn),
            finite,
            flips,
            finite & (sigma != state.sigma),
        )

    def terminate(self, problem: HorizonProblem, ctx: HorizonContext, state: _FPIState):
        status = jnp.where(
            ~state.finite, DIVERGED, jnp.where(state.gn <= self.tol, CONVERGED, RUNNING)
        )
        return status != RUNNING, status

    def monitor(self, state: _FPIState):
        return jnp.where(state.finite, state.gn, jnp.nan)

    def postprocess(
        self,
        problem: HorizonProblem,
        ctx: HorizonContext,
        state: _FPIState,
        iterations,
        result,
        history,
    ):
        z = state.z
        gn, obj, res = report_point(problem, ctx, z)
        nan = jnp.asarray(jnp.nan)
        w = hessian_spectrum(problem, ctx, z) if self.spectrum else (nan,) * 4
        return z, FPIReport(
            iterations=iterations,
            grad_norm_first=history[0],
            grad_norm=gn,
            grad_norm_history=history,
            objective=obj,
            constraint_residual=res,
            status=result,
            sigma_changes=state.flips,
            hess_eig_min=w[0],
            hess_eig_max=w[1],
            jtj_eig_min=w[2],
            jtj_eig_max=w[3],
        )


class FPIJacobianTranspose(FPISolver):
    """FPI-Jᵀ, the thesis's "original algorithm" (§3.4, (3.11)).

    Dineva's step (2.12) with h = ∇∇Φ(z)·∇Φ(z), target 0: ∇Φ(z) and h from one linearisation
    of ∇Φ at z (``jax.linearize``: the gradient is its primal output, the Hessian-vector product
    its tangent map — the Hessian is never formed). Thesis settings (§3.4): φ(ξ) = ξ/2 + 0.3,
    A_opt ∈ {−1e-5, −1e-2}, 100 inner iterations. With φ linear the step is
    z ← z + (A_opt/2)·∇∇Φ∇Φ, a gradient step on ½‖∇Φ‖² with step |A_opt|/2; it is stable while
    |A_opt|·φ'(ξ*)·λ_max(JᵀJ) < 2 (A_opt = −1e-1 diverges on the vdP horizon).

    Example:
        >>> solver = FPIJacobianTranspose(-1e-2, n_iter=100)        # doctest: +SKIP
        >>> z, report = solver.solve(problem, ctx, z0)               # doctest: +SKIP
    """

    def evaluate(self, problem, ctx, z, previous):
        g, hvp = jax.linearize(lambda zz: problem.grad(zz, ctx), z)
        return g, hvp(g), jnp.asarray(1.0)


class FPISigma(FPISolver):
    """FPI-σ, the Jacobian-free sign-switching variant (§3.6–3.7, (3.12)).

    Dineva's step with h = σ·∇Φ(z): σ starts at +1 in every horizon and is set after each step
    from the step just taken, σ = +1 if Δzᵀ Δ∇Φ ≥ 0 else −1. One gradient per iteration, no
    Hessian. Locally a direction with eigenvalue w of ∇∇Φ contracts by |1 + A·φ'·σ·w|: one sign
    of w at a time. Thesis settings (§3.7): φ linear, A_opt = −2.5e-2, 12 inner iterations.
    ``sigma_changes`` counts the sign flips between consecutive steps.
    """

    uses_sigma: ClassVar[bool] = True
    n_iter: int = eqx.field(static=True, default=12)

    def evaluate(self, problem, ctx, z, previous):
        g = problem.grad(z, ctx)
        sigma = jnp.asarray(1.0) if previous is None else sigma_rule(z - previous.z, g - previous.g)
        return g, sigma * g, sigma


# ------------------------------------------------------------------------------------------------
# solver quality against the reference NLP solver (issue 4, item 4)
# ------------------------------------------------------------------------------------------------
class Comparison(eqx.Module):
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


def compare_with_reference(
    problem: HorizonProblem,
    ctx: HorizonContext,
    z_start,
    z,
    A,
    n_iter: int,
    phi: Phi = phi_linear,
    sigma_form=False,
    reference: ReferenceNLP | None = None,
) -> Comparison:
    """Solve the horizon with ``reference`` from ``z_start`` and compare with the FPI point ``z``.

    ``z_start`` is the FPI's initial iterate (``solver.start(problem, ctx, z0)``): with
    ``start_from="shoot"`` its controls are the ones the reference starts from and its positions the
    ones the reference shoots, so both solvers start at the same point. ``A``, ``n_iter``,
    ``phi`` and ``sigma_form`` are the FPI solver's (A_opt, budget, φ, σ variant — a bool that
    may be an array, so the σ and Jᵀ runs of one horizon length share one compiled comparison);
    they define the stagnation floor. The objective gap, the FPI point's constraint residual
    (in its report) and the distance between the two points go together. Two dense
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
        stagnation_floor=floor,
        hess_eig_min=spec[0],
        hess_eig_max=spec[1],
        jtj_eig_min=spec[2],
        jtj_eig_max=spec[3],
        nominal_distance=jnp.max(jnp.abs(ctx.y_nom[k:] - y[k:])),
        ref_objective=ref.objective,
        ref_grad_norm=ref.grad_norm,
        ref_constraint_residual=ref.constraint_residual,
        ref_status=ref.status,
        ref_iterations=ref.iterations,
        ref_nominal_distance=jnp.max(jnp.abs(ctx.y_nom[k:] - y_ref[k:])),
        objective_gap=gap,
        position_distance=jnp.max(jnp.abs(y - y_ref)),
        control_distance=jnp.max(jnp.abs(problem.control_map(v) - problem.control_map(v_ref))),
    )


class ComparedReport(FPIReport):
    """:class:`FPIReport` (the FPI solve) and, as ``comparison``, its :class:`Comparison` with
    the reference solve of the same horizon."""

    comparison: Comparison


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
        cmp = compare_with_reference(
            problem, ctx, start, z, s.A_opt, s.n_iter, s.phi, s.uses_sigma, self.reference
        )
        return z, _extend(rep, ComparedReport, comparison=cmp)


class RecordedReport(FPIReport):
    """:class:`FPIReport` plus what a later, batched comparison needs: the horizon's context
    (``t0``, ``x0``, ``y_nom``), the FPI's initial iterate ``z_start`` and its result ``z``."""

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
        return z, _extend(
            rep,
            RecordedReport,
            t0=jnp.asarray(ctx.t0, dtype=jnp.float64),
            x0=ctx.x0,
            y_nom=ctx.y_nom,
            z_start=start,
            z=z,
        )
