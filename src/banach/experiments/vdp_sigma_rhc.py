"""Experiment ``vdp-sigma-rhc`` — thesis §3.7, Figs 3.14–3.19.

The Jacobian-free fixed point iteration on ∇Φ with sign switching (3.12)
(:class:`banach.control.fpi.FPISigma`) as the horizon solver of adaptive RHC for the van der Pol
oscillator of §3.4 (Table 3.1, same nominal), with the tamed tracking cost (3.14)
h(e) = log(1 + M·[e·tanh(e/W)/A_x]^α_x), A_x = 0.6 m, M = 0.6, W = 0.1 m, the control term
B_u·|u/A_u|^α_u (A_u = 100 N, α_u = 8, B_u = 100) of (3.5), u_ini = 50 N, φ(ξ) = ξ/2 + 0.3,
A_opt = −2.5e-2, 12 inner steps, horizons of G = 12 grid points (N = 10 control steps; and
G = 24, N = 22), tracking by the PD law (Λ = 2 1/s) deformed by Dineva's transformation with
A_track = −0.5 from the 2nd horizon on.

Runs: ``sigma-ax1.01``, ``sigma-ax1.8``, ``sigma-ax2``, ``sigma-ax6`` (Figs 3.14–3.17; the
thesis's "increased to 0.8" is 1.8), ``sigma-ax6-G24`` (Fig 3.18; its "doubled to G = 12" is
24), ``jt-ax2`` (Fig 3.19: the original Jᵀ algorithm at α_x = 2 with the same A_opt and budget),
and ``sigma-ax6-<other>-derivative`` (the other convention for x_opt's tracked derivative). Every
horizon is also solved by the reference NLP solver from the same start (after the run, batched).

Choices the thesis leaves open are those of ``vdp-fpi-rhc`` (docs/decisions.md),
plus: the tamed form (3.14) is applied to the tracking term only (the text introduces it for
x; the control term stays the power term of (3.5)); the cost's derivative is the exact one
(``soft_sign_derivative`` switches to the thesis's (3.15)).
"""

from __future__ import annotations

import itertools

import numpy as np

from .. import plotting
from ..control.fpi import (
    FPIJacobianTranspose,
    FPISigma,
    Recorded,
)
from ..control.adaptive import AdaptiveController
from ..control.horizon import HorizonProblem
from ..control.rhc import RecedingHorizon
from ..control.solvers import ReferenceNLP
from ..costs import Power, Tamed
from ..fpt import Dineva
from ..integrate import get_integrator
from ..models.vanderpol import VDP_APPROX, VDP_EXACT
from ..tracking import TrackingLaw
from .base import BadInput, Experiment, ExperimentResult, Param, claim
from .common import (
    PHIS,
    SIGMA_RHC_PARAMS,
    ratio,
    evaluate_run,
    f64,
    fig_derivatives,
    fig_reference,
    fig_tracking,
    generator_nominal,
    generator_params,
)

#: α_x of the σ runs (thesis §3.7; run names carry them)
ALPHAS = {"sigma-ax1.01": 1.01, "sigma-ax1.8": 1.8, "sigma-ax2": 2.0, "sigma-ax6": 6.0}
FIGS = {
    "sigma-ax1.01": "3.14",
    "sigma-ax1.8": "3.15",
    "sigma-ax2": "3.16",
    "sigma-ax6": "3.17",
    "sigma-ax6-G24": "3.18",
    "jt-ax2": "3.19",
}


class VdpSigmaRhc(Experiment):
    name = "vdp-sigma-rhc"
    thesis_section = "3.7"
    thesis_figures = ("3.14", "3.15", "3.16", "3.17", "3.18", "3.19")
    summary = (
        "Adaptive RHC of van der Pol with the Jacobian-free sigma-switching FPI on grad Phi "
        "(tamed costs)"
    )
    quick_note = "simulated time 1 s instead of 10 s (x 1/10); every other parameter unchanged"
    typical_seconds = 46  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("nominal_opt_max", "grad_norm_last", "opt_tracking_rms")
    params = (
        SIGMA_RHC_PARAMS["dt"],
        SIGMA_RHC_PARAMS["horizon"],
        Param(
            "horizon_long",
            22,
            "steps",
            "control steps of run sigma-ax6-G24 (G = 24)",
            low=1,
            high=1000,
        ),
        SIGMA_RHC_PARAMS["t_end"],
        SIGMA_RHC_PARAMS["n_iter"],
        SIGMA_RHC_PARAMS["tol"],
        SIGMA_RHC_PARAMS["A_opt"],
        SIGMA_RHC_PARAMS["phi"],
        SIGMA_RHC_PARAMS["A_track"],
        SIGMA_RHC_PARAMS["Lambda"],
        SIGMA_RHC_PARAMS["A_x"],
        SIGMA_RHC_PARAMS["M"],
        SIGMA_RHC_PARAMS["W"],
        Param(
            "soft_sign_derivative",
            False,
            "",
            "use the thesis's approximate derivative (3.15) instead of the exact one",
        ),
        SIGMA_RHC_PARAMS["A_u"],
        SIGMA_RHC_PARAMS["alpha_u"],
        SIGMA_RHC_PARAMS["B_u"],
        SIGMA_RHC_PARAMS["cost_eps"],
        SIGMA_RHC_PARAMS["u_ini"],
        SIGMA_RHC_PARAMS["init"],
        SIGMA_RHC_PARAMS["opt_derivative"],
        *generator_params(),
        SIGMA_RHC_PARAMS["adaptive_from"],
        SIGMA_RHC_PARAMS["integrator"],
        SIGMA_RHC_PARAMS["reference_max_iter"],
        SIGMA_RHC_PARAMS["cost_scale"],
    )
    dt_steps = ("horizon", "horizon_long")
    decisions = (
        "vdp-sigma-rhc",
        "σ rule: the step just taken, reset per horizon, flips counted between steps taken",
        "§3.7: tamed tracking term only, exact derivative, the Jᵀ comparison with the same budget",
        "The initial iterate of a horizon: the controls given, positions shot, λ = 0 "
        '(`init="shoot"`)',
        "Horizon lengths: G = N + 2",
    )

    def check(self, params):
        if params["cost_eps"] == 0 and params["alpha_u"] < 2:
            raise BadInput(
                "parameter cost_eps=0.0: allowed only when alpha_u >= 2 (got "
                f"alpha_u={params['alpha_u']!r}; "
                "|u/A_u|^alpha_u has no finite Hessian at 0 below 2)"
            )
        steps = round(params["t_end"] / params["dt"])
        longest = max(params["horizon"], params["horizon_long"])
        if steps < longest:
            raise BadInput(
                f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                f"(horizon·dt = {longest * params['dt']:g} s)"
            )

    # ------------------------------------------------------------------------------------
    def problem(self, p, horizon, alpha, differences):
        tracking = Tamed(
            f64(p["A_x"]),
            f64(alpha),
            f64(p["M"]),
            f64(p["W"]),
            soft_sign_derivative=p["soft_sign_derivative"],
        )
        return HorizonProblem(
            model=VDP_APPROX,
            dt=p["dt"],
            horizon=horizon,
            tracking=tracking,
            control=Power(p["A_u"], p["alpha_u"], eps=p["cost_eps"]),
            control_weight=p["B_u"],
            difference_tracking=differences,
            running_cost_scale=p["cost_scale"],
        )

    def plans(self, p):
        base = p["opt_derivative"] == "differences"
        other = "model" if base else "difference"
        N, NL = p["horizon"], p["horizon_long"]
        plans = {name: ("sigma", N, a, base) for name, a in ALPHAS.items()}
        plans["sigma-ax6-G24"] = ("sigma", NL, 6.0, base)
        plans["jt-ax2"] = ("jt", N, 2.0, base)
        plans[f"sigma-ax6-{other}-derivative"] = ("sigma", N, 6.0, not base)
        return plans

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 10 if quick else p["t_end"]
        steps = round(t_end / p["dt"])
        nominal = generator_nominal(p, steps + max(p["horizon"], p["horizon_long"]) + 4)
        x0 = nominal[0]
        tol, fpi_loop = p["tol"], "while" if p["tol"] > 0 else "scan"
        reference = ReferenceNLP(max_iter=p["reference_max_iter"])
        phi = PHIS[p["phi"]]
        plans = self.plans(p)
        runs, raw, cmps, datasets = {}, {}, {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "vdp-sigma-rhc runs")
        for name, (form, N, alpha, diff) in plans.items():
            problem = self.problem(p, N, alpha, diff)
            cls = FPISigma if form == "sigma" else FPIJacobianTranspose
            solver = cls(
                f64(p["A_opt"]),
                phi=phi,
                n_iter=p["n_iter"],
                tol=tol,
                loop=fpi_loop,
                start_from=p["init"],
            )
            ctrl = AdaptiveController(
                VDP_APPROX, TrackingLaw(p["Lambda"], order=2), Dineva(f64(p["A_track"]), phi)
            )
            loop = RecedingHorizon(
                VDP_EXACT,
                problem,
                Recorded(solver),
                ctrl,
                adaptive=True,
                adaptive_from=p["adaptive_from"],
                step_fn=get_integrator(p["integrator"]),
            )
            r = loop.run(x0, nominal[:, :1], max(steps // N, 1), u_init=p["u_ini"])
            runs[name], cmp, cmp_s = evaluate_run(r, problem, solver, reference)
            runs[name].metrics["alpha_x"] = alpha
            compile_s += r.compile_s
            run_s += r.run_s + cmp_s
            raw[name], cmps[name], datasets[name] = r, cmp, runs[name].data
            progress.advance(1)
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "cmp": cmps, "datasets": datasets, "plans": plans},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        A_x = params["A_x"]
        dev = {n: m[n]["nominal_opt_max"] for n in ALPHAS}
        devs = [dev[n] for n in ALPHAS]
        listing = ", ".join(
            f"alpha_x={a:g}: {dev[n]:.3g} m (residual {m[n]['constraint_residual_max']:.3g} m)"
            for n, a in ALPHAS.items()
        )
        out = []
        steps = [ratio(b, a) for a, b in itertools.pairwise(devs)]
        out.append(
            claim(
                "max-deviation-nonincreasing-in-alpha",
                "max |x_N - x_opt| does not increase with alpha_x (1.01, 1.8, 2, 6); measured: "
                "the largest ratio "
                "max|x_N - x_opt|(alpha_next)/max|x_N - x_opt|(alpha)",
                "§3.7, Figs 3.14-3.17",
                "to improve the optimized tracking alpha_x was increased ... considerable "
                "improvement",
                None if any(s is None for s in steps) else max(steps),
                "<=",
                1.0,
                note=listing,
            )
        )
        out.append(
            claim(
                "ax6-within-A_x",
                "alpha_x = 6 keeps max |x_N - x_opt| within A_x",
                "§3.7, Fig 3.17",
                "for alpha_x = 6.0 the controller is quite tolerant for the small tracking error "
                "in the "
                "range ±0.3 that ... does not allow the occurrence of higher tracking errors",
                dev["sigma-ax6"],
                "<=",
                A_x,
                note=listing,
            )
        )
        below = [dev[n] for n in ("sigma-ax1.01", "sigma-ax1.8", "sigma-ax2")]
        out.append(
            claim(
                "ax-below-6-exceed-A_x",
                "only alpha_x = 6 stays within A_x: every alpha_x < 6 exceeds it; measured: the "
                "smallest max |x_N - x_opt| "
                "of alpha_x = 1.01, 1.8, 2",
                "§3.7, Fig 3.16",
                "this parameter still allows considerable tracking error max. ±1.1 that is "
                "greater than A_x = 0.6",
                min(below) if all(np.isfinite(below)) else None,
                ">",
                A_x,
                note=listing,
            )
        )
        flips = m["sigma-ax6"]["sigma_changes_total"] + m["sigma-ax6-G24"]["sigma_changes_total"]
        out.append(
            claim(
                "ax6-no-sigma-changes",
                "the alpha_x = 6 runs (G = 12 and 24) need no change of sigma; measured: the "
                "total number of sigma changes",
                "§3.7, after Fig 3.19",
                "in the case of the really good results (Figs 3.17 and 3.18) the value of the "
                "parameter "
                "sigma was constant in the internal iteration",
                flips,
                "<=",
                0.0,
                note=f"sigma changes: G = 12 {m['sigma-ax6']['sigma_changes_total']:g}, G = 24 "
                f"{m['sigma-ax6-G24']['sigma_changes_total']:g}; every sigma run: "
                + ", ".join(
                    f"{n} {m[n]['sigma_changes_total']:g}" for n in m if n.startswith("sigma")
                ),
            )
        )
        g12, g24 = m["sigma-ax6"], m["sigma-ax6-G24"]
        out.append(
            claim(
                "G24-reduces-grad-more",
                "G = 24 reduces ||grad Phi|| more than G = 12 (alpha_x = 6): measured: median "
                "||grad Phi||_last/||grad Phi||_first "
                "of G = 24 over that of G = 12",
                "§3.7, Fig 3.18",
                "the higher grid-length resulted in more considerable reduction in |grad Phi|",
                ratio(g24["grad_last_over_first"], g12["grad_last_over_first"]),
                "<",
                1.0,
                note=f"median last/first: G = 12 {g12['grad_last_over_first']:.3g}, G = 24 "
                f"{g24['grad_last_over_first']:.3g}; "
                "median per-component RMS of the final grad Phi: G = 12 "
                f"{g12.get('grad_rms_per_component_last', float('nan')):.3g}, "
                f"G = 24 {g24.get('grad_rms_per_component_last', float('nan')):.3g}; max |x_N - "
                "x_opt|: "
                f"{g12['nominal_opt_max']:.3g} m, {g24['nominal_opt_max']:.3g} m",
            )
        )
        out.append(
            claim(
                "G24-per-component-rms-not-larger",
                "G = 24 vs 12 (alpha_x = 6) with the gradient's length taken out: the median "
                "per-component RMS of the final "
                "grad Phi (||grad Phi||/sqrt(dim z)) of G = 24 is not larger; measured: G = 24 "
                "over G = 12",
                "§3.7, Fig 3.18",
                "the doubled horizon length results about doubled number of the components of "
                "approximately "
                "the same values in grad Phi",
                ratio(
                    g24.get("grad_rms_per_component_last", float("nan")),
                    g12.get("grad_rms_per_component_last", float("nan")),
                ),
                "<=",
                1.0,
                note="median per-component RMS of the final grad Phi: G = 12 "
                f"{g12.get('grad_rms_per_component_last', float('nan')):.3g}, "
                f"G = 24 {g24.get('grad_rms_per_component_last', float('nan')):.3g}; of the "
                "first: G = 12 "
                f"{g12.get('grad_rms_per_component_first', float('nan')):.3g}, G = 24 "
                f"{g24.get('grad_rms_per_component_first', float('nan')):.3g}",
            )
        )
        sg, jt = m["sigma-ax2"], m["jt-ax2"]
        out.append(
            claim(
                "jt-lower-final-grad-than-sigma-ax2",
                "alpha_x = 2: the J^T form ends with a lower median ||grad Phi|| than the sigma "
                "form; measured: sigma over J^T",
                "§3.7, Fig 3.19",
                "the original algorithm provided more precise results",
                ratio(sg["grad_norm_last"], jt["grad_norm_last"]),
                ">",
                1.0,
                note=f"median final ||grad Phi||: sigma {sg['grad_norm_last']:.3g}, J^T "
                f"{jt['grad_norm_last']:.3g}; median max "
                "eig of J^T J at the FPI point: sigma run "
                f"{sg.get('jtj_eig_max_median', float('nan')):.3g}, "
                f"J^T run {jt.get('jtj_eig_max_median', float('nan')):.3g} (thesis: squares 16-36 "
                "and about 35)",
            )
        )
        out.append(
            claim(
                "jt-lower-rms-than-sigma-ax2",
                "alpha_x = 2: the J^T form tracks the nominal by x_opt more precisely; measured: "
                "RMS(x_N - x_opt) sigma over J^T",
                "§3.7, Fig 3.19",
                "the original algorithm provided more precise results",
                ratio(sg["nominal_opt_rms"], jt["nominal_opt_rms"]),
                ">",
                1.0,
                note=f"RMS(x_N - x_opt): sigma {sg['nominal_opt_rms']:.3g} m, J^T "
                f"{jt['nominal_opt_rms']:.3g} m",
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, ds = result.extra["raw"], result.extra["datasets"]
        figs = []
        for name, fig in FIGS.items():
            eig = "jtj" if name.startswith("jt") else "hess"
            figs.append(
                fig_tracking(
                    name,
                    raw[name],
                    ds[name],
                    outdir / f"tracking_{name}.png",
                    f"Run {name} (thesis Fig {fig})",
                    fig,
                    eig=eig,
                )
            )
        figs.append(
            fig_derivatives(
                "jt-ax2",
                ds["jt-ax2"],
                outdir / "derivatives_jt-ax2.png",
                "Second derivatives of the adaptive tracking, run jt-ax2 (thesis Fig 3.19, bottom)",
                "3.19",
            )
        )
        figs.append(self._fig_alpha(result, params, outdir / "alpha_sweep.png"))
        figs.append(
            fig_reference(
                result,
                ("sigma-ax2", "sigma-ax6", "jt-ax2"),
                outdir / "reference_comparison.png",
                "FPI points against the reference optimum (beyond the thesis)",
            )
        )
        other = next(n for n in ds if n.endswith("-derivative"))
        figs.append(
            fig_tracking(
                other,
                raw[other],
                ds[other],
                outdir / f"tracking_{other}.png",
                f"Run {other} (the other x_opt derivative convention)",
                None,
                eig="hess",
            )
        )
        return figs

    def _fig_alpha(self, result, params, path):
        m = {k: r.metrics for k, r in result.runs.items()}
        fig, ax = plotting.grid(1, 2, "Effect of alpha_x (sigma form, G = 12)", size=(11.0, 4.5))
        a = list(ALPHAS.values())
        ax[0, 0].plot(a, [m[n]["nominal_opt_max"] for n in ALPHAS], "o-", label="max |x_N - x_opt|")
        ax[0, 0].plot(
            a,
            [m[n]["constraint_residual_max"] for n in ALPHAS],
            "s--",
            label="largest constraint residual",
        )
        ax[0, 0].axhline(params["A_x"], color="k", ls=":", label="A_x")
        ax[0, 0].set(xlabel="alpha_x", ylabel="[m]", title="deviation of x_opt from the nominal")
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].plot(a, [m[n]["grad_last_over_first"] for n in ALPHAS], "o-")
        ax[0, 1].set(
            xlabel="alpha_x",
            ylabel="median ||grad Phi||_last/||grad Phi||_first",
            title="inner-iteration reduction",
        )
        plotting.save(fig, path)
        return {
            "file": path.name,
            "thesis_figure": None,
            "caption": "Largest deviation of the optimised trajectory from the nominal (with the "
            "FPI points' largest "
            "constraint residual) and the median reduction of ||grad Phi|| against alpha_x.",
        }


EXPERIMENT = VdpSigmaRhc()
