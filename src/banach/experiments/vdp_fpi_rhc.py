"""Experiment ``vdp-fpi-rhc`` — thesis §3.4, Table 3.1, Figs 3.1–3.5.

Adaptive receding-horizon control of the van der Pol oscillator (3.4) whose horizon problem
(3.5) is solved by the fixed point iteration on ∇Φ in its Jᵀ form (the "original algorithm",
:class:`banach.control.fpi.FPIJacobianTranspose`): Δt = 1e-3 s, horizons of G = 10 grid points
(N = 8 control steps, 8 free positions, 8 controls, 8 multipliers), φ(ξ) = ξ/2 + 0.3, 100 inner
iterations, A_x = 0.5 m, α_x = 6.1, A_u = 100 N, α_u = 8, B_u = 100, no terminal term; the
optimised trajectory is tracked by the PD law ẍ_des = ẍ_opt + 2Λ(ẋ_opt − ẋ) + Λ²(x_opt − x),
Λ = 2 1/s, deformed by Dineva's transformation with A_dc = −0.5 from the 2nd horizon on.

Runs: ``aopt-1e-5`` (Fig 3.1), ``aopt-1e-2`` (Figs 3.2, 3.3, 3.5), ``aopt-1e-2-nonadaptive``
(Fig 3.4: the same law without deformation), and one run with the other convention for the
tracked derivative of x_opt (``opt_derivative``, see below). Every horizon of every run is also
solved by the reference NLP solver from the same start (batched, after the run), so the FPI point
is compared with the feasible optimum: objective gap, constraint residual, distance.

Choices the thesis leaves open (docs/decisions.md): the nominal is the trajectory
generator of Table 3.1 driven by F = 300 N from rest at x = 0 (it rises to 3.7 m at 0.39 s and
settles at 2.10 m in the damped region x² > d), the plant starts on it; 10 s simulated (quick:
1 s); u_ini = 50 N (the value §3.7 gives "with the same parameters"); each horizon's FPI starts
from the previous horizon's controls with the positions shot from them and λ = 0
(``init="shoot"``); the adaptive layer tracks x_opt with the grid's second difference as ẍ_opt
(``opt_derivative="differences"``; ``"model"`` is the approximate model's f̌(x_opt, u_opt)).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import plotting
from ..control.adaptive import AdaptiveController
from ..control.fpi import (
    FPIJacobianTranspose,
    Recorded,
)
from ..control.horizon import HorizonProblem
from ..control.rhc import RecedingHorizon
from ..control.solvers import DIVERGED, ReferenceNLP
from ..costs import Power
from ..fpt import Dineva
from ..integrate import get_integrator
from ..models.vanderpol import VDP_APPROX, VDP_EXACT
from ..tracking import TrackingLaw
from .base import BadInput, Experiment, ExperimentResult, Param, claim
from .common import (
    FPI_RHC_PARAMS,
    PHIS,
    _med,
    evaluate_run,
    f64,
    fig_derivatives,
    fig_reference,
    fig_tracking,
    generator_nominal,
    generator_params,
    plot_envelope,
    plot_excerpt,
    ratio,
    reduction,
    resolve_batch,
    valid_horizons,
)

THESIS = "§3.4"

#: the runs whose recorded horizons are solved again with both A_opt (the paired comparison)
PAIRED_RUNS = ("aopt-1e-5", "aopt-1e-2")
#: displaced starts: every free grid point e above the nominal, e = 0, 0.01, ..., 0.6 m, on this
#: many recorded horizons of run aopt-1e-2 spread over the run
DISPLACEMENTS = np.round(np.arange(0.0, 0.6001, 0.01), 2)
DISPLACED_HORIZONS = 20


class VdpFpiRhc(Experiment):
    name = "vdp-fpi-rhc"
    thesis_section = "3.4"
    thesis_figures = ("3.1", "3.2", "3.3", "3.4", "3.5")
    summary = (
        "Adaptive RHC of van der Pol with the horizon solved by the fixed point iteration on "
        "grad Phi (J^T form)"
    )
    quick_note = "simulated time 1 s instead of 10 s (x 1/10); every other parameter unchanged"
    typical_seconds = 23  # a default (docs/performance.md, "Experiment times")
    key_metrics = (
        "grad_norm_last",
        "opt_tracking_rms",
        "nominal_opt_max",
        "constraint_residual_max",
    )
    params = (
        FPI_RHC_PARAMS["dt"],
        Param(
            "horizon",
            8,
            "steps",
            "control steps N per horizon; the thesis's G = N + 2 = 10 grid points "
            "(G < 3, i.e. N < 1, leaves no free point)",
            low=1,
            high=1000,
        ),
        FPI_RHC_PARAMS["t_end"],
        FPI_RHC_PARAMS["n_iter"],
        FPI_RHC_PARAMS["tol"],
        Param(
            "A_opt_small", -1e-5, "", "A_opt of run aopt-1e-5 (too slow, Fig 3.1)", exclude=(0.0,)
        ),
        Param("A_opt", -1e-2, "", "A_opt of the aopt-1e-2 runs (Figs 3.2-3.5)", exclude=(0.0,)),
        FPI_RHC_PARAMS["phi"],
        Param("A_dc", -0.5, "", "Dineva parameter of the adaptive tracking (§3.4)", exclude=(0.0,)),
        Param("Lambda", 2.0, "1/s", "PD tracking-law rate (§3.4)", low=0, low_inclusive=False),
        Param("A_x", 0.5, "m", "tracking-cost scale", low=0, low_inclusive=False),
        Param("alpha_x", 6.1, "", "tracking-cost exponent", low=0, low_inclusive=False),
        FPI_RHC_PARAMS["A_u"],
        FPI_RHC_PARAMS["alpha_u"],
        FPI_RHC_PARAMS["B_u"],
        Param(
            "cost_eps",
            1e-6,
            "",
            "smoothing of |e/A| at zero error, in units of A",
            low=0,
            high=1e-2,
        ),
        Param(
            "u_ini",
            50.0,
            "N",
            "initial guess of the controls (first horizon; later: the previous horizon's)",
        ),
        FPI_RHC_PARAMS["init"],
        FPI_RHC_PARAMS["opt_derivative"],
        *generator_params(),
        FPI_RHC_PARAMS["adaptive_from"],
        FPI_RHC_PARAMS["integrator"],
        FPI_RHC_PARAMS["reference_max_iter"],
        FPI_RHC_PARAMS["cost_scale"],
    )
    dt_steps = ("horizon",)
    decisions = (
        "vdp-fpi-rhc",
        "One loop, two small solver classes",
        "Jᵀ step by a Hessian-vector product",
        "The initial iterate of a horizon: the controls given, positions shot, λ = 0 "
        '(`init="shoot"`)',
        "Stagnation floor and spectrum: a diagnostic after the run",
        "What the adaptive layer tracks from an FPI point: the grid's second difference",
        "Horizon lengths: G = N + 2",
    )

    def check(self, params):
        for a in ("alpha_x", "alpha_u"):
            if params["cost_eps"] == 0 and params[a] < 2:
                raise BadInput(
                    f"parameter cost_eps=0.0: allowed only when alpha_x and alpha_u are >= 2 "
                    f"(got {a}={params[a]!r}; |e/A|^alpha has no finite Hessian at 0 below 2)"
                )
        steps = round(params["t_end"] / params["dt"])
        if steps < params["horizon"]:
            raise BadInput(
                f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                f"(horizon·dt = {params['horizon'] * params['dt']:g} s)"
            )

    # ------------------------------------------------------------------------------------
    def problem(self, p):
        return HorizonProblem(
            model=VDP_APPROX,
            dt=p["dt"],
            horizon=p["horizon"],
            tracking=Power(p["A_x"], p["alpha_x"], eps=p["cost_eps"]),
            control=Power(p["A_u"], p["alpha_u"], eps=p["cost_eps"]),
            control_weight=p["B_u"],
            difference_tracking=p["opt_derivative"] == "differences",
            running_cost_scale=p["cost_scale"],
        )

    def plans(self, p):
        other = "model" if p["opt_derivative"] == "differences" else "difference"
        base = p["opt_derivative"] == "differences"
        return {  # name: (A_opt, adaptive, differences)
            "aopt-1e-5": (p["A_opt_small"], True, base),
            "aopt-1e-2": (p["A_opt"], True, base),
            "aopt-1e-2-nonadaptive": (p["A_opt"], False, base),
            f"aopt-1e-2-{other}-derivative": (p["A_opt"], True, not base),
        }

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 10 if quick else p["t_end"]
        N = p["horizon"]
        n_h = max(round(t_end / p["dt"]) // N, 1)
        nominal = generator_nominal(p, n_h * N + N + 4)
        x0 = nominal[0]
        tol, fpi_loop = p["tol"], "while" if p["tol"] > 0 else "scan"
        reference = ReferenceNLP(max_iter=p["reference_max_iter"])
        plans = self.plans(p)
        runs, raw, cmps, datasets = {}, {}, {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "vdp-fpi-rhc runs")
        for name, (A, adaptive, diff) in plans.items():
            problem = eqx.tree_at(
                lambda q: q.difference_tracking, self.problem(p), jnp.asarray(diff)
            )
            solver = FPIJacobianTranspose(
                f64(A),
                phi=PHIS[p["phi"]],
                n_iter=p["n_iter"],
                tol=tol,
                loop=fpi_loop,
                start_from=p["init"],
            )
            law = TrackingLaw(p["Lambda"], order=2)
            ctrl = AdaptiveController(VDP_APPROX, law, Dineva(f64(p["A_dc"]), PHIS[p["phi"]]))
            # the non-adaptive run: the same law with the deformation never switched on
            loop = RecedingHorizon(
                VDP_EXACT,
                problem,
                Recorded(solver),
                ctrl,
                adaptive=True,
                adaptive_from=p["adaptive_from"] if adaptive else n_h,
                step_fn=get_integrator(p["integrator"]),
            )
            r = loop.run(x0, nominal[:, :1], n_h, u_init=p["u_ini"])
            runs[name], cmp, cmp_s = evaluate_run(r, problem, solver, reference)
            compile_s += r.compile_s
            run_s += r.run_s + cmp_s
            raw[name], cmps[name], datasets[name] = r, cmp, runs[name].data
            progress.advance(1)
        paired, paired_s = self.paired(p, raw)
        run_s += paired_s
        for name, metrics in paired["metrics"].items():
            runs[name].metrics |= metrics
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "cmp": cmps, "datasets": datasets, "plans": plans, "paired": paired},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def paired(self, p, raw):
        """The recorded horizons of runs aopt-1e-5 and aopt-1e-2 solved again from their recorded
        starts with both A_opt, and displaced starts solved with A_opt (one batched call).

        The two closed loops see different horizons (the −1e-2 loop starts every horizon at the
        stagnation floor), so their reduction factors are not a comparison of the two A_opt;
        re-solving the same horizons from the same starts is. The displaced starts put every free
        grid point ``e`` (:data:`DISPLACEMENTS`) above the nominal (controls as recorded, λ = 0)
        on :data:`DISPLACED_HORIZONS` recorded horizons of aopt-1e-2: starts with the thesis's
        ‖∇Φ‖₀ ≈ 15 among them. Returns ``({"metrics": run -> metrics, "items": per item arrays:
        set, A name, offset e, and resolve_batch's fields}, seconds)``.
        """
        A = {"A_opt": p["A_opt"], "A_opt_small": p["A_opt_small"]}
        solver = FPIJacobianTranspose(  # the runs' solver, as in run()
            f64(p["A_opt"]),
            phi=PHIS[p["phi"]],
            n_iter=p["n_iter"],
            tol=p["tol"],
            loop="while" if p["tol"] > 0 else "scan",
        )
        problem = self.problem(p)
        keys = ("t0", "x0", "y_nom", "z_start")
        parts, which, a_name, offset = [], [], [], []
        for name in PAIRED_RUNS:
            vh = valid_horizons(raw[name])
            rec = [np.asarray(raw[name].reports[k])[vh] for k in keys]
            for a in A:
                parts.append((*rec, np.full(int(vh.sum()), A[a])))
                which += [name] * int(vh.sum())
                a_name += [a] * int(vh.sum())
                offset += [np.nan] * int(vh.sum())
        vh = np.flatnonzero(valid_horizons(raw["aopt-1e-2"]))
        spread = np.linspace(0, max(vh.size - 1, 0), DISPLACED_HORIZONS).round().astype(int)
        pick = vh[np.unique(spread)] if vh.size else vh
        t0, x0, y, z = (np.asarray(raw["aopt-1e-2"].reports[k])[pick] for k in keys)
        a, b, _ = problem.sizes
        for e in DISPLACEMENTS if pick.size else ():
            zd = z.copy()
            zd[:, :a] = y[:, problem.order :].reshape(pick.size, a) + e
            zd[:, a + b :] = 0.0
            parts.append((t0, x0, y, zd, np.full(pick.size, p["A_opt"])))
            which += ["displaced"] * pick.size
            a_name += ["A_opt"] * pick.size
            offset += [float(e)] * pick.size
        which, a_name, offset = np.array(which), np.array(a_name), np.array(offset)
        fields = ("grad_first", "grad_last", "status", "stability", "control_move")
        if parts:
            cols = [np.concatenate([q[i] for q in parts]) for i in range(5)]
            out, secs = resolve_batch(problem, solver, cols[4], *cols[:4])
        else:  # no valid horizon in either run
            out, secs = {f: np.zeros(0) for f in fields}, 0.0
        red = reduction(out["grad_first"], out["grad_last"], out["status"])
        div = out["status"] == DIVERGED
        metrics = {}
        for name in PAIRED_RUNS:
            m = metrics.setdefault(name, {})
            for a in A:
                sel = (which == name) & (a_name == a)
                m[f"paired_grad_reduction_{a}"] = _med(red[sel])
                m[f"paired_diverged_fraction_{a}"] = (
                    float(np.mean(div[sel])) if sel.any() else float("nan")
                )
        d = which == "displaced"
        g0 = np.where(d, out["grad_first"], np.nan)

        def at(values, mask, largest):
            """``values`` at the displaced start of largest (smallest) ‖∇Φ‖₀ within ``mask``."""
            mask = mask & d & np.isfinite(g0)
            if not mask.any():
                return float("nan")
            i = np.flatnonzero(mask)
            return float(values[i[np.argmax(g0[i]) if largest else np.argmin(g0[i])]])

        metrics["aopt-1e-2"] |= {
            "displaced_grad_first_max_finite": at(out["grad_first"], ~div, True),
            "displaced_grad_last_at_max_finite": at(out["grad_last"], ~div, True),
            "displaced_stability_at_max_finite": at(out["stability"], ~div, True),
            "displaced_grad_first_min_diverged": at(out["grad_first"], div, False),
            "displaced_stability_at_min_diverged": at(out["stability"], div, False),
            "displaced_offset_min_diverged": at(offset, div, False),
            "displaced_diverged_fraction": float(np.mean(div[d])) if d.any() else float("nan"),
        }
        items = {"set": which, "A": a_name, "offset": offset, **out, "reduction": red}
        return {"metrics": metrics, "items": items}, secs

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        slow, fast, nonad = m["aopt-1e-5"], m["aopt-1e-2"], m["aopt-1e-2-nonadaptive"]
        out = []
        fl = fast.get("stagnation_floor", float("nan"))
        r = ratio(fast["grad_norm_last"], fl)
        out.append(
            claim(
                "aopt-1e-2-reaches-stagnation-floor",
                "A_opt = -1e-2: the median final ||grad Phi|| is within a factor 1.5 of the "
                "median stagnation floor; "
                "measured: max(final/floor, floor/final)",
                "§3.4, Figs 3.2 and 3.5",
                "||grad Psi|| went down from the value 15 to ≈0.13 ... the minimal eigenvalue is "
                "0, "
                "therefore the theoretically expected occurrence of 'stagnation' was substantiated",
                None if r is None else max(r, 1 / r),
                "<=",
                1.5,
                note=f"median ||grad Phi||: first {fast['grad_norm_first']:.3g}, last "
                f"{fast['grad_norm_last']:.3g}, "
                f"floor {fl:.3g} (thesis: 15 -> 0.13)",
            )
        )
        # the paired comparison: the same recorded horizons (run aopt-1e-5's), the same starts
        pr = ratio(slow["paired_grad_reduction_A_opt"], slow["paired_grad_reduction_A_opt_small"])
        own = ratio(fast["paired_grad_reduction_A_opt"], fast["paired_grad_reduction_A_opt_small"])
        says = (
            "the internal iteration did not result in good improvement of grad Psi (-1e-5) ... "
            "went down from the value 15 to ≈0.13 (-1e-2)"
        )
        out.append(
            claim(
                "aopt-1e-2-reduces-5x-more-than-1e-5",
                "on the same horizons from the same starts (every recorded horizon of run "
                "aopt-1e-5, solved again with each A_opt), the median reduction factor "
                "||grad Phi||_first/||grad Phi||_last of A_opt = -1e-2 is at least 5x that of "
                "A_opt = -1e-5 (a diverged solve counts as no reduction); measured: their ratio",
                "§3.4, Figs 3.1-3.2",
                says,
                pr,
                ">=",
                5.0,
                note=f"paired medians on aopt-1e-5's horizons: "
                f"{slow['paired_grad_reduction_A_opt']:.3g} (-1e-2, "
                f"{slow['paired_diverged_fraction_A_opt']:.3g} of the solves diverged) against "
                f"{slow['paired_grad_reduction_A_opt_small']:.3g} (-1e-5); on aopt-1e-2's own "
                f"horizons, which start at the stagnation floor: "
                f"{fast['paired_grad_reduction_A_opt']:.3g} against "
                f"{fast['paired_grad_reduction_A_opt_small']:.3g} (ratio "
                f"{own if own is not None else float('nan'):.3g}). The closed loops' own "
                "medians (different horizons): claim "
                "aopt-1e-2-reduces-5x-more-than-1e-5-closed-loop.",
            )
        )
        rr = ratio(fast["grad_reduction"], slow["grad_reduction"])
        out.append(
            claim(
                "aopt-1e-2-reduces-5x-more-than-1e-5-closed-loop",
                "each closed loop over its own horizons: the median reduction factor "
                "||grad Phi||_first/||grad Phi||_last of run aopt-1e-2 is at least 5x that of run "
                "aopt-1e-5; measured: their ratio",
                "§3.4, Figs 3.1-3.2",
                says,
                rr,
                ">=",
                5.0,
                kind="measured",
                note=f"median reduction factors: {fast['grad_reduction']:.3g} (-1e-2), "
                f"{slow['grad_reduction']:.3g} (-1e-5). The loops see different horizons: the "
                "-1e-2 loop starts every horizon at the stagnation floor (median ||grad Phi||_0 "
                f"{fast['grad_norm_first']:.3g}, floor {fast.get('stagnation_floor', np.nan):.3g}"
                f"), the -1e-5 loop at {slow['grad_norm_first']:.3g}; the paired claim "
                "aopt-1e-2-reduces-5x-more-than-1e-5 compares the two A_opt on the same horizons.",
            )
        )
        g15 = fast["displaced_grad_first_max_finite"]
        out.append(
            claim(
                "aopt-1e-2-from-15-to-0.13",
                "A_opt = -1e-2 can start a horizon at ||grad Phi|| = 15 (and drive it towards "
                "0.13): measured: the largest ||grad Phi||_0 of the displaced starts (every free "
                "grid point e = 0 ... 0.6 m above the nominal, on 20 recorded horizons of run "
                "aopt-1e-2) from which the iteration stays finite",
                "§3.4, Fig 3.2",
                "||grad Psi|| went down from the value 15 to ≈0.13",
                g15,
                ">=",
                15.0,
                note=f"the largest finite start ||grad Phi||_0 = {g15:.3g} ends at "
                f"{fast['displaced_grad_last_at_max_finite']:.3g} (|A_opt| phi' "
                f"lambda_max(J^T J) = {fast['displaced_stability_at_max_finite']:.3g} at the "
                "start); the smallest diverging start has ||grad Phi||_0 = "
                f"{fast['displaced_grad_first_min_diverged']:.3g} (e = "
                f"{fast['displaced_offset_min_diverged']:.3g} m), |A_opt| phi' lambda_max(J^T J) "
                f"= {fast['displaced_stability_at_min_diverged']:.3g} against the linear "
                "stability limit 2; "
                f"{fast['displaced_diverged_fraction']:.3g} of the displaced starts diverge. The "
                "closed loop's horizons start at a median "
                f"{fast['grad_norm_first']:.3g} and end at {fast['grad_norm_last']:.3g} (the "
                "stagnation floor: the controls' gradient).",
            )
        )
        out.append(
            claim(
                "aopt-1e-5-barely-moves",
                "A_opt = -1e-5 barely moves ||grad Phi||: the median ||grad Phi||_last/||grad "
                "Phi||_first stays >= 0.5",
                "§3.4, Fig 3.1",
                "the internal iteration did not result in good improvement of grad Psi",
                slow["grad_last_over_first"],
                ">=",
                0.5,
                note=f"median ||grad Phi||: first {slow['grad_norm_first']:.3g}, last "
                f"{slow['grad_norm_last']:.3g}",
            )
        )
        out.append(
            claim(
                "jtj-ill-conditioned",
                "A_opt = -1e-2: the median over horizons of lambda_min/lambda_max of J^T J at the "
                "FPI point is below 1e-6",
                "§3.4, Fig 3.5 (LHS)",
                "the minimal eigenvalue is 0",
                fast.get("jtj_condition"),
                "<",
                1e-6,
                note="median lambda_max(J^T J) = "
                f"{fast.get('jtj_eig_max_median', float('nan')):.3g}",
            )
        )
        ra = ratio(nonad["opt_tracking_rms"], fast["opt_tracking_rms"])
        out.append(
            claim(
                "adaptive-beats-nonadaptive",
                "A_opt = -1e-2: the realised trajectory follows x_opt more closely with the "
                "adaptive deformation than "
                "without; measured: RMS(x_opt - x) non-adaptive / adaptive",
                "§3.4, Fig 3.4",
                "without dynamic adaptivity ... the realized trajectory even does not approach "
                "the optimized one",
                ra,
                ">",
                1.0,
                note=f"RMS(x_opt - x): adaptive {fast['opt_tracking_rms']:.3g} m, non-adaptive "
                f"{nonad['opt_tracking_rms']:.3g} m",
            )
        )
        ref_max = fast.get("reference_nominal_max", float("nan"))
        out.append(
            claim(
                "aopt-1e-2-x-opt-within-A_x",
                "A_opt = -1e-2: max |x_N - x_opt| over the run stays within A_x (reported with "
                "the FPI point's "
                "constraint residual and the feasible optimum's distance)",
                "§3.4, Fig 3.2",
                "the tracking error is practically kept under 0.5 m that is compatible with the "
                "setting A_x = 0.5 m",
                fast["nominal_opt_max"],
                "<=",
                params["A_x"],
                note=(
                    f"max |x_N - x_opt| = {fast['nominal_opt_max']:.3g} m at a largest constraint "
                    "residual of "
                    f"{fast['constraint_residual_max']:.3g} m (median "
                    f"{fast['constraint_residual_median']:.3g} m); "
                    f"the reference optimum of the same horizons stays up to {ref_max:.3g} m from "
                    "the nominal on the grid "
                    f"(FPI point: {fast.get('fpi_nominal_max', float('nan')):.3g} m). The FPI "
                    "point is infeasible: "
                    f"it is close to the nominal because it does not satisfy the dynamics; "
                    "median objective gap to the optimum "
                    f"{fast.get('cost_gap_vs_reference', float('nan')):.3g}."
                ),
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, ds = result.extra["raw"], result.extra["datasets"]
        figs = [
            fig_tracking(
                "aopt-1e-5",
                raw["aopt-1e-5"],
                ds["aopt-1e-5"],
                outdir / "tracking_aopt-1e-5.png",
                "Trajectory tracking, A_opt = -1e-5 (thesis Fig 3.1)",
                "3.1",
            ),
            fig_tracking(
                "aopt-1e-2",
                raw["aopt-1e-2"],
                ds["aopt-1e-2"],
                outdir / "tracking_aopt-1e-2.png",
                "Trajectory tracking, A_opt = -1e-2 (thesis Fig 3.2)",
                "3.2",
            ),
            fig_derivatives(
                "aopt-1e-2",
                ds["aopt-1e-2"],
                outdir / "derivatives_aopt-1e-2.png",
                "Second derivatives of the adaptive tracking, A_opt = -1e-2 (thesis Fig 3.3)",
                "3.3",
            ),
            fig_tracking(
                "aopt-1e-2-nonadaptive",
                raw["aopt-1e-2-nonadaptive"],
                ds["aopt-1e-2-nonadaptive"],
                outdir / "tracking_aopt-1e-2-nonadaptive.png",
                "Trajectory tracking without dynamic adaptivity, A_opt = -1e-2 (thesis Fig 3.4)",
                "3.4",
            ),
            self._fig_spectrum(ds["aopt-1e-2"], outdir / "eigenvalues_multipliers_aopt-1e-2.png"),
            fig_reference(
                result,
                ("aopt-1e-5", "aopt-1e-2"),
                outdir / "reference_comparison.png",
                "FPI points against the reference optimum (beyond the thesis)",
            ),
        ]
        other = next(n for n in ds if n.endswith("-derivative"))
        figs.append(
            fig_tracking(
                other,
                raw[other],
                ds[other],
                outdir / f"tracking_{other}.png",
                f"Trajectory tracking, run {other} (the other x_opt derivative convention)",
                None,
            )
        )
        return figs

    def _fig_spectrum(self, ds, path):
        fig, ax = plotting.grid(
            3,
            2,
            "Eigenvalues of J^T J, multipliers and controls, A_opt = -1e-2 (thesis Fig 3.5)",
            size=(11.0, 10.0),
        )
        th = ds["horizon_t0"].values
        ax[0, 0].semilogy(th, ds["jtj_eig_max"], color="tab:red", label="max")
        ax[0, 0].semilogy(th, ds["jtj_eig_min"], color="tab:blue", label="min")
        ax[0, 0].set(
            xlabel="t [s]",
            ylabel="eigenvalue of J^T J",
            title="eigenvalues of J^T J at the FPI point",
        )
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].semilogy(th, ds["jtj_eig_min"] / ds["jtj_eig_max"], color="k")
        ax[0, 1].set(
            xlabel="t [s]", ylabel="min/max", title="condition lambda_min/lambda_max of J^T J"
        )
        lam = ds["lambda_opt"].values
        for j in range(lam.shape[1]):
            ax[1, 0].plot(th, lam[:, j], lw=0.7)
        ax[1, 0].set(
            xlabel="t [s]", ylabel="lambda [1/m]", title="Lagrange multipliers (every node)"
        )
        t = ds["t"].values
        h = ds["horizon_index"].values
        forces = [
            (ds["u"].values, "exerted u", "-", plotting.COLORS["realised"]),
            (ds["u_opt"].values, "u_opt (FPI)", "--", plotting.COLORS["optimised"]),
        ]
        plot_envelope(ax[1, 1], t, h, forces)
        ax[1, 1].set(xlabel="t [s]", ylabel="u [N]", title="control forces: envelope")
        n = plot_excerpt(ax[2, 0], t, h, forces)
        ax[2, 0].set(
            xlabel="t [s]",
            ylabel="u [N]",
            title=f"control forces: {n} horizons in the middle of the run",
        )
        n0 = plot_excerpt(ax[2, 1], t, h, forces, at="start")
        ax[2, 1].set(
            xlabel="t [s]", ylabel="u [N]", title=f"control forces: the first {n0} horizons"
        )
        plotting.save(fig, path)
        return {
            "file": path.name,
            "thesis_figure": "3.5",
            "caption": "Run aopt-1e-2: extreme eigenvalues of J^T J at each horizon's FPI point "
            "and their ratio; the Lagrange multipliers; the control forces (optimised and "
            "exerted) as their range within each horizon over the run, and sample by sample "
            "over three horizons in the middle of the run and the first three.",
        }


EXPERIMENT = VdpFpiRhc()
