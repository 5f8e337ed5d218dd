"""Real-time iteration for the stepping receding-horizon controller: :class:`RealTimeIteration`.

A converged solve per sample costs tens of Newton iterations; the real-time iteration (Diehl,
Bock & Schlöder, SIAM J. Control Optim. 43, 2005; acados's ``SQP_RTI``) takes *one* Newton step
(or a fixed few) per sample from the previous sample's solution shifted by one step, and lets
the closed loop do the rest of the converging: the problem changes little from one sample to
the next, so the shifted solution is a good start and one step of Newton's method contracts the
distance to the moving optimum quadratically. The step is split in two:

- **preparation** (:meth:`RealTimeIteration.prepare`), before the measurement arrives: roll the
  shifted controls out from the *predicted* state, evaluate the stage derivatives there and run
  the backward Riccati recursion of :class:`~banach.control.RiccatiNewton` — everything but the
  measured state;
- **feedback** (:meth:`RealTimeIteration.feedback`), when the measurement x̂ arrives: the initial
  window of the horizon moves by δs_0 = s_0(x̂) − s_0(x_pred), and the LQ problem of the
  preparation, solved with that initial value (the forward pass δv_j = K_j δs_j + k_j,
  δs_{j+1} = A_j δs_j + B_j δv_j — the Riccati recursion's feedback law), gives the step; the
  new controls, projected onto ``control_bounds``, are rolled out from x̂. This is the Newton
  (SQP) step of the problem with the measured initial state at the predicted linearisation
  point ("initial value embedding"): the adjoint costates make the linear terms on δs vanish, so
  the reduced LQ problem of the preparation is the full-space QP with δs_0 as its initial value.

With ``iterations`` > 1 the feedback phase takes further full Newton steps at the measured
state (each a whole derivative pass, backward recursion and rollout). No line search: the full
step is taken, as in acados's RTI, so RTI is for a closed loop started near a solution
(``first``: a converging solver for the samples without a preparation, the first one of a
loop among them).

:class:`~banach.control.RecedingHorizon` drives it: ``step``/``plan`` use a preparation when one
is ready, and otherwise solve by ``first`` or, without it, prepare at the measured state (then
δs_0 = 0: one Newton step at the measurement); :meth:`RecedingHorizon.prepare` prepares the
next sample from the observer's (or the model's) one-step prediction.
docs/guide/external-loop.md shows a loop that calls the two phases separately.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import as_f64, checker
from .horizon import HorizonContext, HorizonProblem
from .riccati import (
    Backward,
    RiccatiReport,
    _bounds,
    backward_pass,
    check_problem,
    rollout,
    rollout_along,
    stage_derivatives,
)
from .solvers import CONVERGED, DIVERGED, MAX_ITER


def _nonnegative(name: str):
    return checker(
        "RealTimeIteration", name, lambda v: v >= 0, "a finite number >= 0", convert=as_f64
    )


class RTIPreparation(eqx.Module):
    """What the preparation phase leaves for the feedback phase: the horizon's data ``ctx``
    with the predicted state as ``ctx.x0``, the linearisation point (controls ``v`` (N, n_u),
    windows ``S`` (N + 1, k·n), reduced objective ``f``), the backward pass there (``back``:
    gradient, gains, active set, costates), the stage Jacobians ``JF``, the projected gradient
    norm ``gn`` and whether it is ``ready`` (a feedback consumes it)."""

    ctx: HorizonContext
    v: jax.Array
    S: jax.Array
    f: jax.Array
    back: Backward
    JF: jax.Array
    gn: jax.Array
    ready: jax.Array


class RealTimeIteration(eqx.Module):
    """The real-time iteration (module docstring): ``iterations`` full Newton steps per sample
    (the first from a preparation), each step RiccatiNewton's exact reduced Newton direction
    (O(N), projected onto ``control_bounds``), without a line search.

    - ``prepare(problem, ctx, z0) -> RTIPreparation``: linearise and factorise at the controls
      of ``z0`` rolled out from ``ctx.x0`` (the predicted state);
    - ``feedback(problem, preparation, x0) -> (z, RiccatiReport)``: the step for the measured
      state ``x0`` (shape (k·n,)) and, for ``iterations`` > 1, the further steps;
    - ``solve(problem, ctx, z0)``: both at ``ctx.x0`` (the solver interface of the horizon
      solvers: a receding-horizon loop without a separate preparation).

    ``first`` (optional): a converging solver (e.g. :class:`~banach.control.RiccatiNewton`)
    for a :class:`~banach.control.RecedingHorizon` sample without a ready preparation
    (:meth:`solve_first`) — the first sample of a loop, where no previous solution exists to
    start from and full Newton steps without a line search need not converge (and every sample
    of a loop that never calls :meth:`RecedingHorizon.prepare`).

    The report: ``grad_norm_first`` is the projected reduced gradient norm ‖P(v − ∇Ĵ) − v‖ at
    the preparation's point; ``grad_norm`` and the history's last entry the same at the *last
    linearisation point* (RTI does not evaluate derivatives at the point it returns: that is the
    next sample's preparation, at the shifted point); ``status`` CONVERGED when that norm is
    ≤ ``gtol`` (the step only polished a solution), DIVERGED at a non-finite value, else
    MAX_ITER (the fixed budget of steps is used up, as always for RTI); ``objective`` and
    ``constraint_residual`` are those of the returned point, whose multipliers come from the
    last linearisation's costates.
    """

    iterations: int = eqx.field(static=True, default=1)
    gtol: jax.Array = eqx.field(converter=_nonnegative("gtol"), default=1e-10)
    rel_floor: jax.Array = eqx.field(converter=_nonnegative("rel_floor"), default=1e-12)
    first: eqx.Module | None = None

    def __check_init__(self):
        n = self.iterations
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"RealTimeIteration: iterations={n!r}: must be an integer >= 1")
        if self.first is not None and (
            isinstance(self.first, RealTimeIteration)
            or not callable(getattr(self.first, "solve", None))
        ):
            raise TypeError(
                f"RealTimeIteration: first={self.first!r}: must be None or a converging horizon "
                "solver with solve(problem, ctx, z0) (e.g. RiccatiNewton())"
            )

    def solve_first(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """A horizon without a preparation: solved by ``first`` (to convergence) when given, else
        :meth:`solve`; the report in this solver's report structure (``grad_norm_history``:
        ``first``'s ‖∇Φ‖ at its start and end, then NaN; ``iterations`` ``first``'s count)."""
        if self.first is None:
            return self.solve(problem, ctx, z0)
        z, rep = self.first.solve(problem, ctx, z0)
        history = jnp.full(self.iterations + 1, jnp.nan)
        history = history.at[0].set(rep.grad_norm_first).at[1].set(rep.grad_norm)
        return z, RiccatiReport(
            iterations=jnp.asarray(rep.iterations),
            grad_norm_first=rep.grad_norm_first,
            grad_norm=rep.grad_norm,
            grad_norm_history=history,
            objective=rep.objective,
            constraint_residual=rep.constraint_residual,
            status=rep.status,
            repaired=jnp.asarray(getattr(rep, "repaired", False)),
        )

    def _linearise(self, problem, ctx, v, S):
        lo, hi = _bounds(problem)
        derivs = stage_derivatives(problem, ctx, S, v)
        back = backward_pass(derivs, v, lo, hi, self.rel_floor)
        gn = jnp.linalg.norm(jnp.clip(v - back.g, lo, hi) - v)
        return back, derivs[0], gn

    def prepare(self, problem: HorizonProblem, ctx: HorizonContext, z0) -> RTIPreparation:
        """The preparation phase at the controls of ``z0`` (positions and multipliers ignored)
        rolled out from ``ctx.x0`` — the state predicted for the coming sample."""
        check_problem(problem, "RealTimeIteration")
        _, v0, _ = problem.split(z0)
        lo, hi = _bounds(problem)
        v = jnp.clip(v0, lo, hi)
        f, S = rollout(problem, ctx, v)
        back, JF, gn = self._linearise(problem, ctx, v, S)
        return RTIPreparation(ctx, v, S, f, back, JF, gn, jnp.array(True))

    def feedback(self, problem: HorizonProblem, preparation: RTIPreparation, x0):
        """The feedback phase for the measured state ``x0`` (k·n,): ``(z, RiccatiReport)``."""
        check_problem(problem, "RealTimeIteration")
        prep = preparation
        x0 = jnp.asarray(x0, dtype=jnp.float64)
        if x0.shape != prep.ctx.x0.shape:
            raise ValueError(
                f"RealTimeIteration.feedback: x0 has shape {x0.shape}: must have shape "
                f"{prep.ctx.x0.shape}, the measured state [q, q', ...]"
            )
        ctx = prep.ctx._replace(x0=x0)
        lo, hi = _bounds(problem)
        ds0 = problem.fixed_points(x0).ravel() - prep.S[0]
        d, f, S = rollout_along(problem, ctx, prep.v, prep.back, prep.JF, ds0)
        v = jnp.clip(prep.v + d, lo, hi)
        history, back = [prep.gn], prep.back
        for _ in range(self.iterations - 1):
            back, JF, gn = self._linearise(problem, ctx, v, S)
            history.append(gn)
            d, f, S = rollout_along(problem, ctx, v, back, JF)
            v = jnp.clip(v + d, lo, hi)
        k, n, N = problem.order, problem.n, problem.horizon
        q_free = S[1:].reshape(N, k, n)[:, -1]
        # c_pos,j = q_{j+k} − F_j,last: λ_pos,j = −μ_{j+1},last (RiccatiNewton.postprocess)
        lam = -back.mus.reshape(N, k, n)[:, -1]
        if problem.constraint_form == "derivative":
            lam = -(problem.dt**k) * lam
        z = problem.join(q_free, v, lam)
        gn = history[-1]
        finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(z)) & jnp.isfinite(gn)
        status = jnp.where(~finite, DIVERGED, jnp.where(gn <= self.gtol, CONVERGED, MAX_ITER))
        return z, RiccatiReport(
            iterations=jnp.array(self.iterations),
            grad_norm_first=prep.gn,
            grad_norm=gn,
            grad_norm_history=jnp.stack(history + [jnp.asarray(jnp.nan)]),
            objective=f,
            constraint_residual=jnp.max(jnp.abs(problem.position_residual(z, ctx))),
            status=status,
            repaired=back.repaired,
        )

    def solve(self, problem: HorizonProblem, ctx: HorizonContext, z0):
        """Prepare and feed back at ``ctx.x0``: ``iterations`` Newton steps from the controls
        of ``z0`` without a line search — ``(z, RiccatiReport)``."""
        return self.feedback(problem, self.prepare(problem, ctx, z0), ctx.x0)
