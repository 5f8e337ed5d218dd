"""Experiment ``lti-rhc`` — thesis §2.3.1, Table 2.3, Figs 2.11–2.15.

Classic versus adaptive receding-horizon control of the first-order LTI plant
ẋ = −c x + d u (2.13): exact (c_E, d_E) = (2, 5), approximate models under-estimated (1, 4)
("simulation series 1") and over-estimated (3, 6) ("series 2"), Δt = 1e-3 s, horizons of 20
steps, the non-quadratic cost Σ|(x_N − x)/A_1|^α1 + Σ|u/A_2|^α2 + |(x_N − x)_F/A_3|^α3 and Tar's
RFPT (K_c, B_c, A_c) with a first-order kinematic tracking law (Λ = 12 1/s).

Choices the thesis leaves open (docs/decisions.md, "lti-rhc"): the reference
x_ref(t) = a·sin(2π f t) with a = 1 m, f = 0.5 Hz from x(0) = 0; 2 s simulated (quick: 0.5 s);
the P-type tracking law ẋ_des = ẋ_opt + Λ(x_opt − x); adaptivity from the 2nd horizon (as the
thesis does in Ch. 3); the horizon problem solved to its optimum by the reference NLP solver.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from ..control.adaptive import AdaptiveController
from ..control.horizon import HorizonProblem
from ..control.rhc import RecedingHorizon, RHCResult
from ..control.solvers import CONVERGED, STALLED, ReferenceNLP
from ..costs import Power
from ..fpt import RFPT
from ..integrate import get_integrator
from ..models.lti import FirstOrderLTI
from ..tracking import TrackingLaw
from .. import plotting
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim
from .common import f64, ratio

THESIS = "§2.3.1"


def _sweep(text: str) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        values = []
    if len(values) < 2 or any(v < 1 for v in values) or len(set(values)) != len(values):
        raise BadInput(
            f"parameter sweep_horizons={text!r}: must be at least two distinct "
            "positive integers separated by commas, e.g. '10,20,40,80'"
        )
    return sorted(values)


class LtiRhc(Experiment):
    name = "lti-rhc"
    thesis_section = "2.3.1"
    thesis_figures = ("2.11", "2.12", "2.13", "2.14", "2.15")
    summary = "Classic vs adaptive (RFPT) receding-horizon control of a first-order LTI plant"
    quick_note = "simulated time 0.5 s instead of 2 s (x 1/4); every other parameter unchanged"
    typical_seconds = 36  # a default (docs/performance.md, "Experiment times")
    key_metrics = (
        "rms_opt_classic_under",
        "rms_opt_adaptive_under",
        "rms_opt_classic_over",
        "rms_opt_adaptive_over",
    )
    params = (
        Param("dt", 1e-3, "s", "time step (Euler)", low=0, low_inclusive=False, high=0.1),
        Param("horizon", 20, "steps", "horizon length in control steps", low=1, high=10000),
        Param(
            "t_end",
            2.0,
            "s",
            "simulated time (quick: x 1/4)",
            low=0,
            low_inclusive=False,
            high=1000,
        ),
        Param("Lambda", 12.0, "1/s", "tracking-law rate Λ (Table 2.3)", low=0, low_inclusive=False),
        Param(
            "tracking_law",
            "P",
            "",
            "first-order law: P (ẋ_opt + Λe) or PI (ẋ_opt + 2Λe + Λ²∫e)",
            choices=("P", "PI"),
        ),
        Param("K_c", 1e4, "m/s", "RFPT offset (Table 2.3)", low=0, low_inclusive=False),
        Param("A_c", 1.3e-4, "s/m", "RFPT gain (Table 2.3)", low=0, low_inclusive=False),
        Param("B_c", -1.0, "", "RFPT sign (Table 2.3)", choices=(-1.0, 1.0)),
        Param("A_1", 1.1, "m", "tracking-cost scale (Table 2.3)", low=0, low_inclusive=False),
        Param("alpha_1", 1.0, "", "tracking-cost exponent", low=0, low_inclusive=False),
        Param("A_2", 5e-3, "N", "control-cost scale", low=0, low_inclusive=False),
        Param("alpha_2", 2.0, "", "control-cost exponent", low=0, low_inclusive=False),
        Param("A_3", 2.5e-2, "m", "terminal-cost scale", low=0, low_inclusive=False),
        Param(
            "alpha_3",
            8.0,
            "",
            "terminal-cost exponent (printed as a second 'α_2' in Table 2.3)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "cost_eps",
            1e-6,
            "",
            "smoothing of |e/A| at zero error, in units of A",
            low=0,
            low_inclusive=False,
            high=1e-2,
        ),
        Param("c_exact", 2.0, "1/s", "exact plant c_E", low=0, low_inclusive=False),
        Param("d_exact", 5.0, "m/(s·N)", "exact plant d_E", low=0, low_inclusive=False),
        Param("c_under", 1.0, "1/s", "under-estimated model c_A", low=0, low_inclusive=False),
        Param("d_under", 4.0, "m/(s·N)", "under-estimated model d_A", low=0, low_inclusive=False),
        Param("c_over", 3.0, "1/s", "over-estimated model c_A", low=0, low_inclusive=False),
        Param("d_over", 6.0, "m/(s·N)", "over-estimated model d_A", low=0, low_inclusive=False),
        Param("ref_amplitude", 1.0, "m", "reference x_ref = a·sin(2πft)", low=0),
        Param("ref_frequency", 0.5, "Hz", "reference frequency f", low=0),
        Param("x0", 0.0, "m", "initial state"),
        Param(
            "adaptive_from",
            1,
            "horizon",
            "index of the first adaptive horizon (thesis: the 2nd = 1)",
            low=0,
        ),
        Param(
            "mpc", False, "", "standard MPC: apply only the first move of each horizon and recede"
        ),
        Param("integrator", "euler", "", "plant integrator", choices=("euler", "rk4")),
        Param("sweep_horizons", "10,20,40,80", "steps", "horizon lengths of the horizon sweep"),
        Param(
            "sweep_adaptive_from_s",
            0.01,
            "s",
            "the sweep's adaptive runs switch the deformation on at this time, "
            "the same for every N (default: the shortest horizon's 2nd horizon)",
            low=0,
        ),
        Param(
            "max_iter",
            50,
            "",
            "reference NLP solver: Newton iterations per horizon",
            low=1,
            high=1000,
        ),
        Param(
            "cost_scale",
            1.0,
            "",
            "factor on the running cost sums (1: the thesis; the Δt/2 check halves it: Riemann "
            "sums)",
            low=0,
            low_inclusive=False,
        ),
    )
    dt_steps = ("horizon",)
    decisions = (
        "lti-rhc: reference, simulated time, tracking law, adaptivity start",
        "lti-rhc: the horizon claim is measured at the ends of the sweep",
        "The reference NLP solver: single shooting with eigenvalue-modified Newton",
        "Which grid points carry the running tracking term",
        "What the adaptive RHC tracks",
        "The first step and the switch-on",
    )

    def halve_dt(self, params):
        """Δt/2: also the horizon sweep's lengths double (the same horizon durations)."""
        half = dict(
            params, sweep_horizons=",".join(str(2 * n) for n in _sweep(params["sweep_horizons"]))
        )
        return super().halve_dt(half)

    def check(self, params):
        _sweep(params["sweep_horizons"])
        steps = round(params["t_end"] / params["dt"])
        if steps < params["horizon"]:
            raise BadInput(
                f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                f"(horizon·dt = {params['horizon'] * params['dt']:g} s)"
            )

    # ------------------------------------------------------------------------------------
    def _loop(
        self, p, approx, horizon, adaptive, K_c=None, A_c=None, from_time=None, restart=False
    ):
        problem = HorizonProblem(
            model=approx,
            dt=p["dt"],
            horizon=horizon,
            tracking=Power(p["A_1"], p["alpha_1"], eps=p["cost_eps"]),
            control=Power(p["A_2"], p["alpha_2"], eps=p["cost_eps"]),
            terminal=Power(p["A_3"], p["alpha_3"], eps=p["cost_eps"]),
            running_cost_scale=p["cost_scale"],
        )
        # classic and adaptive loops share one structure (and one compiled executable): the
        # classic loop carries the controller with adaptive=False
        law = TrackingLaw(p["Lambda"], order=1, integral=p["tracking_law"] == "PI")
        rfpt = RFPT(
            K_c=f64(p["K_c"] if K_c is None else K_c),
            B_c=f64(p["B_c"]),
            A_c=f64(p["A_c"] if A_c is None else A_c),
        )
        exact = FirstOrderLTI(c=p["c_exact"], d=p["d_exact"])
        return RecedingHorizon(
            exact,
            problem,
            ReferenceNLP(max_iter=p["max_iter"]),
            AdaptiveController(approx, law, rfpt),
            adaptive=adaptive,
            apply_steps=1 if p["mpc"] else None,
            adaptive_from=p["adaptive_from"] if from_time is None else 0,
            adaptive_from_time=None if from_time is None else float(from_time),
            restart_adaptation=restart,
            step_fn=get_integrator(p["integrator"]),
        )

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 4 if quick else p["t_end"]
        n_steps = max(round(t_end / p["dt"]), p["horizon"])
        sweep = _sweep(p["sweep_horizons"])
        t = np.arange(n_steps + max(sweep + [p["horizon"]]) + 3) * p["dt"]
        x_ref = p["ref_amplitude"] * np.sin(2 * np.pi * p["ref_frequency"] * t)
        under = FirstOrderLTI(c=p["c_under"], d=p["d_under"])
        over = FirstOrderLTI(c=p["c_over"], d=p["d_over"])
        plans = {
            "classic-under": (under, p["horizon"], False, {}),
            "adaptive-under": (under, p["horizon"], True, {}),
            "classic-over": (over, p["horizon"], False, {}),
            "adaptive-over": (over, p["horizon"], True, {}),
            "adaptive-under-Kc1e2": (under, p["horizon"], True, {"K_c": 1e2, "A_c": 1.3e-2}),
            "adaptive-under-Kc1e3": (under, p["horizon"], True, {"K_c": 1e3, "A_c": 1.3e-3}),
        }
        # the sweep switches adaptivity on at one time for every N, and runs both conventions for
        # the adaptive state at a horizon start: carried over (as the other runs) and restarted
        on = {"from_time": p["sweep_adaptive_from_s"]}
        for n in sweep:
            plans[f"sweep-classic-under-N{n}"] = (under, n, False, {})
            plans[f"sweep-adaptive-under-N{n}"] = (under, n, True, on)
            plans[f"sweep-adaptive-restarted-under-N{n}"] = (under, n, True, on | {"restart": True})
        runs, raw = {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "lti-rhc runs")
        for name, (approx, horizon, adaptive, options) in plans.items():
            loop = self._loop(p, approx, horizon, adaptive, **options)
            res = loop.run(np.array([p["x0"]]), x_ref, max(n_steps // loop.M, 1))
            compile_s += res.compile_s
            run_s += res.run_s
            raw[name] = res
            runs[name] = RunResult(
                status="ok" if res.diverged_at is None else "diverged",
                diverged_at=res.diverged_at,
                metrics=_metrics(res, horizon if not p["mpc"] else 1),
                data=_dataset(res, adaptive),
            )
            progress.advance(1)
        return ExperimentResult(
            runs=runs, extra={"raw": raw, "sweep": sweep}, compile_s=compile_s, run_s=run_s
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        out = []
        ref = "§2.3.1, Figs 2.12 and 2.15"
        says = (
            "due to the modeling errors the classic RHC works with increasing tracking error "
            "within a bounded horizon, while the adaptive version, after producing little "
            "transients, well tracks the optimized trajectory"
        )
        for s, label in (
            ("under", "under-estimated model, series 1"),
            ("over", "over-estimated model, series 2"),
        ):
            out.append(
                claim(
                    f"adaptive-beats-classic-{s}",
                    f"RMS(x_opt - x) of classic RHC is at least 5x that of adaptive RHC ({label})",
                    ref,
                    says,
                    ratio(m[f"classic-{s}"]["rms_opt"], m[f"adaptive-{s}"]["rms_opt"]),
                    ">=",
                    5.0,
                )
            )
            out.append(
                claim(
                    f"classic-error-grows-within-horizon-{s}",
                    "classic RHC: RMS(x_opt - x) over the second half of the horizons exceeds "
                    f"that over the first half ({label}); measured: their ratio",
                    ref,
                    says,
                    ratio(
                        m[f"classic-{s}"]["rms_opt_second_half"],
                        m[f"classic-{s}"]["rms_opt_first_half"],
                    ),
                    ">",
                    1.0,
                )
            )
        kc = [
            m[k]["rms_opt"]
            for k in ("adaptive-under", "adaptive-under-Kc1e2", "adaptive-under-Kc1e3")
        ]
        out.append(
            claim(
                "rfpt-robust-to-Kc-Ac",
                "adaptive RMS(x_opt - x) of (K_c, A_c) = (1e4, 1.3e-4), (1e2, 1.3e-2), (1e3, "
                "1.3e-3) agree within a factor 2; measured: max/min",
                "§2.3.1, last paragraph",
                "for the alternative adaptive parameter settings quite similar results were "
                "obtained",
                ratio(max(kc), min(kc)) if all(np.isfinite(kc)) else None,
                "<=",
                2.0,
                kind="check",
                note="a check, not a test of the thesis's statement: the three settings share "
                "K_c·A_c = 1.3, "
                "the product that sets the RFPT's correction near its fixed point, so they agree "
                "by arithmetic",
            )
        )
        sweep = result.extra["sweep"]
        says_h = (
            "in contrast to the traditional RHC, in which decreasing horizon length improves the "
            "tracking precision, in my case some increase in the horizon length improves the "
            "precision"
        )
        a = [m[f"sweep-adaptive-under-N{n}"]["rms_opt"] for n in sweep]
        r = [m[f"sweep-adaptive-restarted-under-N{n}"]["rms_opt"] for n in sweep]
        c = [m[f"sweep-classic-under-N{n}"]["rms_opt"] for n in sweep]
        t_on = params["sweep_adaptive_from_s"]
        for cid, label, v, other in (
            (
                "adaptive-longer-horizon-more-precise",
                "the adaptive state carried over horizon boundaries",
                a,
                "restarted at every horizon start (the other convention: claim "
                "adaptive-longer-horizon-more-precise-restarted)",
            ),
            (
                "adaptive-longer-horizon-more-precise-restarted",
                "the adaptive state restarted at every horizon start",
                r,
                "carried over the boundaries (claim adaptive-longer-horizon-more-precise)",
            ),
        ):
            out.append(
                claim(
                    cid,
                    f"adaptive RHC ({label}; adaptivity on from t = {t_on:g} s for every N): the "
                    "longest horizon "
                    f"(N={sweep[-1]}) tracks x_opt more precisely than the shortest "
                    f"(N={sweep[0]}); "
                    f"measured: RMS(N={sweep[0]})/RMS(N={sweep[-1]})",
                    "Chapter 2 introduction",
                    says_h,
                    ratio(v[0], v[-1]),
                    ">",
                    1.0,
                    note="RMS(x_opt - x) by horizon: "
                    + ", ".join(f"N={n}: {x:.3g} m" for n, x in zip(sweep, v))
                    + "; the thesis does not say whether its adaptive state was carried over or "
                    f"{other}",
                )
            )
        out.append(
            claim(
                "classic-shorter-horizon-more-precise",
                f"classic RHC: the shortest horizon (N={sweep[0]}) tracks x_opt more precisely "
                f"than the longest (N={sweep[-1]}); measured: RMS(N={sweep[-1]})/RMS(N={sweep[0]})",
                "Chapter 2 introduction",
                says_h,
                ratio(c[-1], c[0]),
                ">",
                1.0,
                note="RMS(x_opt - x) by horizon: "
                + ", ".join(f"N={n}: {v:.3g} m" for n, v in zip(sweep, c)),
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw: dict[str, RHCResult] = result.extra["raw"]
        figs = []
        for series, (s, fig_traj, fig_err, fig_u) in enumerate(
            (("under", "2.11", "2.12", "2.13"), ("over", "2.14", "2.15", None)), start=1
        ):
            c, a = raw[f"classic-{s}"], raw[f"adaptive-{s}"]
            figs.append(
                _fig_trajectories(c, a, outdir / f"trajectories_series{series}.png", series)
            )
            figs[-1].update(thesis_figure=fig_traj)
            figs.append(_fig_errors(c, a, outdir / f"errors_series{series}.png", series))
            figs[-1].update(thesis_figure=fig_err)
            if fig_u:
                figs.append(_fig_forces(c, a, outdir / f"forces_series{series}.png", series))
                figs[-1].update(thesis_figure=fig_u)
        figs.append(_fig_sweep(result, outdir / "horizon_sweep.png"))
        return figs


def _rms(x):
    x = np.asarray(x)
    with np.errstate(
        over="ignore"
    ):  # a run that blew up: x**2 overflows, its RMS is inf (a result)
        return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _metrics(r: RHCResult, horizon: int) -> dict:
    v = r.valid
    e = (r.x_opt - r.x)[v, 0]
    pos = r.step_in_horizon[v]
    ok = np.isin(r.reports["status"], (CONVERGED, STALLED))
    return {
        "rms_opt": _rms(e),
        "rms_ref": _rms((r.y_ref - r.x)[v, 0]),
        "rms_opt_first_half": _rms(e[pos <= horizon // 2]),
        "rms_opt_second_half": _rms(e[pos > horizon // 2]),
        "max_abs_u": float(np.max(np.abs(r.u[v]))) if v.any() else float("nan"),
        "solver_optimal_fraction": float(np.mean(ok)),
        "solver_grad_norm_max": float(np.max(r.reports["grad_norm"])),
        "solver_constraint_residual_max": float(np.max(r.reports["constraint_residual"])),
        "solver_iterations_max": float(np.max(r.reports["iterations"])),
        "horizons": float(len(r.reports["status"])),
        "compile_s": r.compile_s,
        "run_s": r.run_s,
    }


def _dataset(r: RHCResult, adaptive: bool) -> xr.Dataset:
    v = r.valid
    t = r.t[v]
    data = {
        "x_ref": (
            "t",
            r.y_ref[v, 0],
            {"units": "m", "long_name": "nominal (reference) trajectory"},
        ),
        "x_opt": ("t", r.x_opt[v, 0], {"units": "m", "long_name": "optimised trajectory"}),
        "x": ("t", r.x[v, 0], {"units": "m", "long_name": "realised trajectory"}),
        "u": (
            "t",
            r.u[v, 0],
            {"units": "N", "long_name": "exerted control force over (t - dt, t]"},
        ),
        "u_opt": ("t", r.u_opt[v, 0], {"units": "N", "long_name": "optimised control force"}),
        "horizon_index": ("t", r.horizon_index[v], {"units": "1"}),
    }
    if adaptive:
        data |= {
            "xd1_des": ("t", r.r_des[v, 0], {"units": "m/s", "long_name": "desired dx/dt"}),
            "xd1_def": ("t", r.r_def[v, 0], {"units": "m/s", "long_name": "deformed dx/dt"}),
            "xd1_real": ("t", r.r_real[v, 0], {"units": "m/s", "long_name": "realised dx/dt"}),
        }
    rep = r.reports
    data |= {
        "grad_norm": (
            ("horizon", "iteration"),
            np.nan_to_num(rep["grad_norm_history"], nan=-1.0),
            {
                "units": "1",
                "long_name": "reduced-gradient norm per Newton iteration (-1 after the last)",
            },
        ),
        "grad_norm_final": (
            "horizon",
            rep["grad_norm"],
            {"units": "1", "long_name": "norm of grad Phi at the solution"},
        ),
        "constraint_residual": ("horizon", rep["constraint_residual"], {"units": "m"}),
        "cost": (
            "horizon",
            rep["objective"],
            {"units": "1", "long_name": "objective without the lambda terms"},
        ),
        "iterations": ("horizon", rep["iterations"], {"units": "1"}),
        "solver_status": (
            "horizon",
            rep["status"],
            {"units": "1", "long_name": "0 converged, 1 max_iter, 2 stalled, 3 diverged"},
        ),
    }
    return xr.Dataset(
        data,
        coords={
            "t": ("t", t, {"units": "s"}),
            "horizon": ("horizon", np.arange(rep["status"].shape[0]), {"units": "1"}),
            "iteration": (
                "iteration",
                np.arange(rep["grad_norm_history"].shape[1]),
                {"units": "1"},
            ),
        },
    )


def _zoom(r: RHCResult):
    """A window of about two and a half horizons in the middle of the run."""
    t = r.t[r.valid]
    width = 2.5 * (r.step_in_horizon.max()) * (r.t[1] - r.t[0]) if len(r.t) > 1 else 1.0
    return plotting.zoom_window(t, t[len(t) // 2] if len(t) else 0.0, width)


def _fig_trajectories(c: RHCResult, a: RHCResult, path, series):
    fig, ax = plotting.grid(
        2,
        2,
        f"Trajectory tracking, simulation series {series} (thesis Fig "
        f"{'2.11' if series == 1 else '2.14'})",
    )
    for col, (r, label) in enumerate(((c, "classic RHC"), (a, "adaptive RHC"))):
        v = r.valid
        for row, mask in enumerate((np.ones(v.sum(), bool), _zoom(r))):
            axx = ax[row, col]
            t = r.t[v][mask]
            axx.plot(
                t, r.y_ref[v, 0][mask], color=plotting.COLORS["nominal"], label="nominal (x_ref)"
            )
            axx.plot(
                t,
                r.x_opt[v, 0][mask],
                color=plotting.COLORS["optimised"],
                label="optimised (x_opt)",
            )
            axx.plot(
                t, r.x[v, 0][mask], "--", color=plotting.COLORS["realised"], label="realised (x)"
            )
            axx.set(xlabel="t [s]", ylabel="x [m]", title=label + (" (zoom)" if row else ""))
        ax[0, col].legend(fontsize=8)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "caption": "Reference, optimised and realised trajectories of classic (left) and "
        f"adaptive (right) RHC, series {series}; bottom: zoom.",
    }


def _fig_errors(c: RHCResult, a: RHCResult, path, series):
    fig, ax = plotting.grid(
        2,
        2,
        f"Tracking errors x_opt - x, simulation series {series} (thesis Fig "
        f"{'2.12' if series == 1 else '2.15'})",
    )
    for col, (r, label) in enumerate(((c, "classic RHC"), (a, "adaptive RHC"))):
        v = r.valid
        for row, mask in enumerate((np.ones(v.sum(), bool), _zoom(r))):
            axx = ax[row, col]
            axx.plot(r.t[v][mask], (r.x_opt - r.x)[v, 0][mask], color=plotting.COLORS["realised"])
            axx.set(
                xlabel="t [s]", ylabel="x_opt - x [m]", title=label + (" (zoom)" if row else "")
            )
    plotting.save(fig, path)
    return {
        "file": path.name,
        "caption": "Tracking error of the optimised trajectory, classic (left) and adaptive "
        f"(right), series {series}; bottom: zoom.",
    }


def _fig_forces(c: RHCResult, a: RHCResult, path, series):
    fig, ax = plotting.grid(
        2, 2, f"Control forces and derivatives, simulation series {series} (thesis Fig 2.13)"
    )
    vc, va = c.valid, a.valid
    ax[0, 0].plot(c.t[vc], c.u[vc, 0], color=plotting.COLORS["optimised"])
    ax[0, 0].set(xlabel="t [s]", ylabel="u [N]", title="classic RHC: exerted u = u_opt")
    ax[0, 1].plot(a.t[va], a.u_opt[va, 0], color=plotting.COLORS["optimised"], label="u_opt")
    ax[0, 1].plot(
        a.t[va], a.u[va, 0], "--", color=plotting.COLORS["realised"], label="u_ad (exerted)"
    )
    ax[0, 1].set(xlabel="t [s]", ylabel="u [N]", title="adaptive RHC")
    ax[0, 1].legend(fontsize=8)
    m = _zoom(a)
    ax[1, 0].plot(a.t[va][m], a.u_opt[va, 0][m], color=plotting.COLORS["optimised"], label="u_opt")
    ax[1, 0].plot(a.t[va][m], a.u[va, 0][m], "--", color=plotting.COLORS["realised"], label="u_ad")
    ax[1, 0].set(xlabel="t [s]", ylabel="u [N]", title="adaptive RHC (zoom)")
    ax[1, 0].legend(fontsize=8)
    t = a.t[va][m]
    for key, name, style in (
        ("r_des", "desired", "-"),
        ("r_def", "deformed", ":"),
        ("r_real", "realised", "--"),
    ):
        ax[1, 1].plot(t, getattr(a, key)[va, 0][m], style, color=plotting.COLORS[name], label=name)
    ax[1, 1].set(xlabel="t [s]", ylabel="dx/dt [m/s]", title="adaptive RHC: derivatives (zoom)")
    ax[1, 1].legend(fontsize=8)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "caption": "Control forces of classic and adaptive RHC, and the desired, deformed and "
        "realised derivatives of the adaptive loop (zoom).",
    }


def _fig_sweep(result: ExperimentResult, path):
    sweep = result.extra["sweep"]
    fig, ax = plotting.grid(1, 1, "Horizon sweep (under-estimated model)", size=(6.5, 4.5))
    for kind, color in (
        ("classic", plotting.COLORS["optimised"]),
        ("adaptive", plotting.COLORS["realised"]),
    ):
        rms = [result.runs[f"sweep-{kind}-under-N{n}"].metrics["rms_opt"] for n in sweep]
        ax[0, 0].loglog(sweep, rms, "o-", color=color, label=f"{kind} RHC")
    ax[0, 0].set(xlabel="horizon [steps]", ylabel="RMS(x_opt - x) [m]")
    ax[0, 0].legend()
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "RMS tracking error of the optimised trajectory against the horizon length "
        "(beyond the thesis: its Chapter 2 remark tested).",
    }


EXPERIMENT = LtiRhc()
