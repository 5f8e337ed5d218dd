"""The classic and the adaptive receding-horizon loops (thesis §2.3, §3.4).

Per horizon: build the horizon context from the measured state, solve the horizon problem
with the *approximate* model, then drive the *exact* plant for ``apply_steps`` steps

- **classic RHC**: exert the optimised controls u_opt;
- **adaptive RHC** (the thesis's invention): track the optimised trajectory x_opt with the
  FPT-based adaptive controller (§3) instead — its desired derivative comes from x_opt, its
  deformation state carries over the horizon boundaries, and adaptivity is on from horizon
  ``adaptive_from`` (the thesis: the 2nd, i.e. index 1); before that the non-adaptive law runs.

``apply_steps = horizon`` is the thesis's scheme (the next horizon starts from the state measured
at the end of this one); ``apply_steps = 1`` is standard MPC (apply the first move and recede).
The next horizon's solver starts from the previous controls shifted by ``apply_steps``.

The whole run is one compiled function per *chunk* of horizons (``lax.scan`` over horizons, an
inner ``lax.scan`` over steps); the Python loop over chunks only reports progress.
A non-finite state or a diverged solver stops the run: the state freezes, ``valid`` turns False
and ``diverged_at`` says where — no NaN reaches the results.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..integrate import euler_step
from .._checks import check
from ..models.base import Plant
from ..solve import report_fields
from .adaptive import AdaptiveController
from .horizon import HorizonContext, HorizonProblem
from .solvers import DIVERGED


class _Carry(NamedTuple):
    x: jax.Array
    x_hat: jax.Array  # the controller's estimate of the state (= x without an observer)
    v_prev: jax.Array
    v_init: jax.Array  # the cold start of every horizon (warm_start=False)
    ad_state: tuple
    dead: jax.Array
    diverged_at: jax.Array  # (horizon, step, solver iteration or -1)


class RHCResult(NamedTuple):
    """Stacked results; per-step arrays are indexed by the step *ending* at ``t``.

    ``x``, ``x_opt``, ``y_ref`` are at time t (after the step); ``u`` (exerted), ``u_opt``
    (optimised) and the derivatives ``r_des``/``r_def``/``r_real`` belong to the step (t − Δt, t].
    For classic RHC ``r_des = r_def`` is the optimised derivative f̌(x_opt, u_opt).
    """

    t: np.ndarray
    y_ref: np.ndarray
    x: np.ndarray
    x_opt: np.ndarray
    u: np.ndarray
    u_opt: np.ndarray
    r_des: np.ndarray
    r_def: np.ndarray
    r_real: np.ndarray
    valid: np.ndarray
    horizon_index: np.ndarray
    step_in_horizon: np.ndarray
    reports: dict  # per horizon: the solver report's fields (banach.solve.report_fields) as arrays
    diverged_at: dict | None
    compile_s: float
    run_s: float


class OutputInjection(eqx.Module):
    """Observer that overwrites the measured state components of the estimate: x̂[index] ← y.

    The hidden states come from the approximate model run open loop on the exerted inputs (an
    output-injection observer with unit gain on the measured components, none on the others).
    """

    index: tuple[int, ...] = eqx.field(static=True)

    def correct(self, x_hat, y):
        return x_hat.at[jnp.asarray(self.index)].set(jnp.reshape(y, (len(self.index),)))


class RecedingHorizon(eqx.Module):
    """A receding-horizon loop: classic RHC when ``controller`` is None or ``adaptive`` is False,
    else adaptive RHC.

    ``adaptive`` and ``adaptive_from`` are data, not structure: a classic, an adaptive and a
    non-adaptive loop (``adaptive_from`` beyond the last horizon) that share a controller type
    compile to one executable (the classic one still runs the controller, unused).
    ``adaptive_from_time`` (static, default None: off) also holds the deformation off before that
    time, step by step — a switch-on at the same *time* for loops of different horizon lengths,
    where ``adaptive_from`` counts horizons. ``restart_adaptation`` (static, default False): restart
    the controller's adaptive state (:meth:`AdaptiveController.init`: the deformation's memory and
    the tracking law's integral) at every horizon start instead of carrying it over the horizon
    boundary — the thesis does not say which of the two it used (docs/decisions.md, "lti-rhc:
    the horizon claim is measured at the ends of the sweep"). Both are structure: a loop that
    does not use them compiles to the program it always had.

    ``observer`` (optional): what the controller knows of the state. None — the whole state is
    measured. Otherwise the controller keeps an estimate x̂, propagated with the *approximate*
    model under the exerted inputs, and each horizon starts from ``observer.correct(x̂, y)``
    with y the plant's measured output (e.g. :class:`OutputInjection`: only G is measurable in
    the T1DM patient).

    ``warm_start`` (data, default True): each horizon's solver starts from the previous
    horizon's controls shifted by ``apply_steps``; False starts every horizon cold from
    ``u_init`` (needed with the tanh map, whose flat tails stall a warm start at a bound).
    ``warm_roll`` (data, default False): fill the controls the shift vacates with the previous
    horizon's first ones (a rotation by ``apply_steps``) instead of repeating its last one. With
    ``apply_steps`` = horizon (the thesis's scheme) the shift keeps nothing, so the default
    starts every horizon from a constant (T1DM: mostly insulin 0, where the quartic control cost
    has no curvature: 3.6× the Newton iterations of `scenario1`); the rotation starts it from the
    previous horizon's optimal profile (the cells Excel's Solver would start from).
    """

    plant: Plant  # the exact (simulated) system
    problem: HorizonProblem  # built on the approximate model
    solver: eqx.Module
    controller: AdaptiveController | None = None
    adaptive: jax.Array = eqx.field(converter=lambda a: jnp.asarray(a, dtype=bool), default=True)
    apply_steps: int | None = eqx.field(static=True, default=None)
    adaptive_from: jax.Array = eqx.field(
        converter=lambda a: jnp.asarray(a, dtype=jnp.int64), default=1
    )
    adaptive_from_time: float | None = eqx.field(static=True, default=None)
    restart_adaptation: bool = eqx.field(static=True, default=False)
    step: Callable = eqx.field(static=True, default=euler_step)
    observer: eqx.Module | None = None
    warm_start: jax.Array = eqx.field(converter=lambda a: jnp.asarray(a, dtype=bool), default=True)
    warm_roll: jax.Array = eqx.field(converter=lambda a: jnp.asarray(a, dtype=bool), default=False)

    @property
    def M(self) -> int:
        return self.problem.horizon if self.apply_steps is None else self.apply_steps

    def __check_init__(self):
        N = self.problem.horizon
        if not 1 <= self.M <= N:
            raise ValueError(f"apply_steps={self.apply_steps}: must be in [1, horizon={N}]")
        if self.M % self.problem.control_block:
            raise ValueError(
                f"apply_steps={self.M}: must be a multiple of the problem's "
                f"control_block={self.problem.control_block}"
            )
        t_on = self.adaptive_from_time
        if t_on is not None and (
            isinstance(t_on, bool) or not isinstance(t_on, (int, float)) or t_on != t_on
        ):
            raise ValueError(
                f"RecedingHorizon: adaptive_from_time={t_on!r}: must be None or a number (s)"
            )
        if not isinstance(self.restart_adaptation, bool):
            raise TypeError(
                f"RecedingHorizon: restart_adaptation={self.restart_adaptation!r}: must be a bool"
            )

    def init(self, x0, u_init):
        """Initial carry: state x0 (also the controller's first estimate), controls guess u_init
        (shape (n_u,) or (N/control_block, n_u))."""
        P = self.problem
        u = jnp.broadcast_to(jnp.asarray(u_init, dtype=jnp.float64), (P.n_controls, P.n_u))
        ad = self.controller.init() if self.controller is not None else ()
        x0 = jnp.asarray(x0, dtype=jnp.float64)
        v = P.control_map.inverse(u)
        return _Carry(x0, x0, v, v, ad, jnp.array(False), jnp.array([-1, -1, -1]))

    def measured_state(self, carry: _Carry):
        """The state a horizon starts from: the true state, or the observer's estimate corrected
        by the measured output (``observer.correct(x_hat, plant.output(x))``)."""
        if self.observer is None:
            return carry.x
        return self.observer.correct(carry.x_hat, self.plant.output(carry.x))

    def horizon_step(self, carry: _Carry, h, y_nom_full):
        """One horizon: solve, then apply ``apply_steps`` steps to the exact plant."""
        P, M, k = self.problem, self.M, self.problem.order
        dt = P.dt
        i0 = h * M
        x_meas = self.measured_state(carry)
        ctx = HorizonContext(
            i0 * dt, x_meas, jax.lax.dynamic_slice_in_dim(y_nom_full, i0, P.horizon + k)
        )
        Mb = M // P.control_block  # whole control blocks applied
        fill = jnp.where(
            self.warm_roll, carry.v_prev[:Mb], jnp.repeat(carry.v_prev[-1:], Mb, axis=0)
        )
        v_guess = jnp.where(
            self.warm_start, jnp.concatenate([carry.v_prev[Mb:], fill]), carry.v_init
        )
        z0 = P.join(jnp.zeros((P.horizon, P.n)), v_guess, jnp.zeros((P.horizon, P.n)))
        z, rep = self.solver.solve(P, ctx, z0)
        states, u_opt, nominal = P.trajectory(z, ctx)
        adaptive_on = h >= self.adaptive_from
        ad_start = carry.ad_state
        if self.controller is not None and self.restart_adaptation:
            ad_start = self.controller.init()

        def inner(c, j):
            x, x_hat, ad = c
            t = (i0 + j) * dt
            u = u_opt[j]
            r_des = r_def = nominal[j, -1]
            if self.controller is not None:
                on = (
                    adaptive_on
                    if self.adaptive_from_time is None
                    else adaptive_on & (t >= self.adaptive_from_time)
                )
                u_ad, r_des_ad, r_def_ad, ad = self.controller.control(t, x, nominal[j], ad, dt, on)
                u, r_des, r_def = (
                    jnp.where(self.adaptive, a, b)
                    for a, b in ((u_ad, u), (r_des_ad, r_des), (r_def_ad, r_def))
                )
            r_real = self.plant.response(t, x, u)
            x_next = self.step(self.plant, t, x, u, dt)
            x_hat_next = x_next if self.observer is None else self.step(P.model, t, x_hat, u, dt)
            if self.controller is not None:
                ad = self.controller.observe(ad, r_real)
            y_ref = jax.lax.dynamic_index_in_dim(y_nom_full, i0 + j + 1, keepdims=False)
            return (x_next, x_hat_next, ad), (
                x_next,
                states[j + 1],
                u,
                r_des,
                r_def,
                r_real,
                y_ref,
                u_opt[j],
            )

        (x_end, x_hat_end, ad_end), out = jax.lax.scan(
            inner, (carry.x, x_meas, ad_start), jnp.arange(M)
        )
        xs = out[0]
        finite_steps = jnp.all(jnp.isfinite(xs), axis=1) & jnp.all(jnp.isfinite(out[2]), axis=1)
        solver_ok = (rep.status != DIVERGED) & jnp.all(jnp.isfinite(z))
        dead = carry.dead | ~(solver_ok & jnp.all(finite_steps))
        location = jnp.array(
            [
                h,
                jnp.where(solver_ok, jnp.argmin(finite_steps), 0),
                jnp.where(solver_ok, -1, rep.iterations),
            ]
        )
        _, v_opt, _ = P.split(z)

        def keep(new, old):
            return jax.tree_util.tree_map(lambda a, b: jnp.where(dead, b, a), new, old)

        new_carry = _Carry(
            keep(x_end, carry.x),
            keep(x_hat_end, carry.x_hat),
            keep(v_opt, carry.v_prev),
            carry.v_init,
            keep(ad_end, carry.ad_state),
            dead,
            jnp.where(dead & ~carry.dead, location, carry.diverged_at),
        )
        return new_carry, (out, ~dead, rep)

    def run(
        self,
        x0,
        y_nom_full,
        n_horizons: int,
        *,
        u_init=0.0,
        chunk: int | None = None,
        progress=None,
    ) -> RHCResult:
        """Run ``n_horizons`` horizons from x0 against the nominal output ``y_nom_full``.

        ``y_nom_full[i]`` is the nominal output at t_i = i·Δt (shape (T, n_y)); it is padded with
        its last value when shorter than the run needs. ``progress`` (optional) gets
        ``start(total, description)`` and ``advance(n)`` per chunk of horizons.
        """
        if (
            isinstance(n_horizons, bool)
            or not isinstance(n_horizons, (int, np.integer))
            or n_horizons < 1
        ):
            raise ValueError(
                f"RecedingHorizon.run: n_horizons={n_horizons!r}: must be an integer >= 1"
            )
        P, M = self.problem, self.M
        x0 = jnp.asarray(x0, dtype=jnp.float64)
        if x0.shape != (P.order * P.n,):
            raise ValueError(
                f"RecedingHorizon.run: x0 has shape {x0.shape}: must have shape "
                f"({P.order * P.n},), "
                f"the state [q, q', ...] of the order-{P.order} plant with {P.n} degree(s) of "
                "freedom"
            )
        x0 = check("RecedingHorizon.run", "x0", x0, allowed="finite (no NaN or inf entries)")
        size = min(n_horizons, chunk or max(1, n_horizons // 20))
        n_chunks = -(-n_horizons // size)
        need = n_chunks * size * M + P.horizon + P.order + 1
        y = jnp.asarray(y_nom_full, dtype=jnp.float64)
        if y.ndim == 1:
            y = y[:, None]
        if y.shape[0] < need:
            y = jnp.concatenate([y, jnp.repeat(y[-1:], need - y.shape[0], axis=0)])
        carry = self.init(x0, u_init)
        if progress is not None:
            progress.start(n_chunks, "horizons")
        outs, seconds = [], []
        for i in range(n_chunks):
            t0 = time.perf_counter()
            carry, out = _run_chunk(self, carry, jnp.asarray(i * size), y, size)
            jax.block_until_ready(carry)
            seconds.append(time.perf_counter() - t0)
            outs.append(out)
            if progress is not None:
                progress.advance(1)
        # the first call compiles (or finds the executable of an equal-structured loop)
        per_chunk = float(np.median(seconds[1:])) if n_chunks > 1 else 0.0
        compile_s = max(seconds[0] - per_chunk, 0.0)
        run_s = sum(seconds) - compile_s
        out = jax.tree_util.tree_map(
            lambda *a: np.concatenate([np.asarray(b) for b in a])[:n_horizons], *outs
        )
        (xs, x_opt, u, r_des, r_def, r_real, y_ref, u_opt), valid_h, rep = out
        T = n_horizons * M
        flat = lambda a: a.reshape((T,) + a.shape[2:])
        dv = np.asarray(carry.diverged_at)
        diverged_at = None
        if bool(carry.dead) and dv[0] < n_horizons:  # not in a padding horizon of the last chunk
            diverged_at = {
                "horizon": int(dv[0]),
                "step": int(dv[1]),
                "iteration": None if dv[2] < 0 else int(dv[2]),
            }
        return RHCResult(
            t=P.dt.item() * np.arange(1, T + 1),
            y_ref=flat(y_ref),
            x=flat(xs),
            x_opt=flat(x_opt),
            u=flat(u),
            u_opt=flat(u_opt),
            r_des=flat(r_des),
            r_def=flat(r_def),
            r_real=flat(r_real),
            valid=np.repeat(valid_h, M),
            horizon_index=np.repeat(np.arange(n_horizons), M),
            step_in_horizon=np.tile(np.arange(1, M + 1), n_horizons),
            reports={k: np.asarray(v) for k, v in report_fields(rep).items()},
            diverged_at=diverged_at,
            compile_s=compile_s,
            run_s=run_s,
        )


def scan_horizons(loop: RecedingHorizon, x0, y_nom_full, n_horizons: int, u_init=0.0):
    """The whole run as one pure function (jit- and vmap-able; e.g. ``eqx.filter_vmap`` over a
    batch of plants): (final carry, per-horizon outputs as :meth:`RecedingHorizon.run` stacks
    them). ``y_nom_full`` must cover n_horizons·M + N + k + 1 samples (no padding here)."""
    return jax.lax.scan(
        lambda c, h: loop.horizon_step(c, h, y_nom_full),
        loop.init(x0, u_init),
        jnp.arange(n_horizons),
    )


@eqx.filter_jit
def _run_chunk(loop: RecedingHorizon, carry, h_start, y_nom_full, size: int):
    """``size`` horizons from ``h_start``; loops of equal structure share one executable."""
    return jax.lax.scan(
        lambda c, h: loop.horizon_step(c, h, y_nom_full), carry, h_start + jnp.arange(size)
    )
