"""Experiment ``duffing-fpi-rhc`` — thesis §3.5, Table 3.2, Figs 3.6–3.13.

Adaptive receding-horizon control of the Duffing oscillator (3.6) m q̈ = −k q − l q³ − b q̇ + u
whose horizon problem — the auxiliary function (3.7) in its *acceleration* form
c_j = f̌(q_j, (q_{j+1} − q_j)/Δt, u_j) − (q_{j+2} − 2q_{j+1} + q_j)/Δt² (the library's
``constraint_form="derivative"``; (3.7) writes q̇_i, q̇_i³ where (3.6b) has q_i, q_i³ — we use
(3.6b)) — is solved by the fixed point iteration on ∇Φ in its Jᵀ form
(:class:`banach.control.fpi.FPIJacobianTranspose`, the "original algorithm" of §3.4).

Thesis settings (§3.5.1): horizons of G = 6 grid points (N = 4 control steps: free positions
q_3 … q_6, controls u_1 … u_4, 4 multipliers), every cost term tamed as (3.14)
h(e) = log(1 + M·[e·tanh(e/W)/A]^α) with W = 1e-6, the control term with A_u = 1 N, α_u = 3,
B_u = 1, u_ini = 10 N, 100 inner iterations, the optimised trajectory tracked by the PD law
q̈_des = q̈_opt + 2Λ(q̇_opt − q̇) + Λ²(q_opt − q) with Λ = 1 1/s, deformed by Dineva's
transformation (2.12) with A_track ∈ {−3 "fast", −0.3 "slow"} from the 2nd horizon on.

Runs: ``duffing-{fast,slow}-{loose,strict}-{sharp,soft}`` — A_track ∈ {−3, −0.3},
A_x ∈ {0.1 m, 0.05 m}, α_x ∈ {6, 2} (Figs 3.6 … 3.13 in the thesis's order). The eight runs
differ only in data (A_track, A_x, α_x are float64 arrays), so they share one compiled loop and
one compiled reference comparison. Every horizon is also solved by the reference NLP solver from
the FPI's start (after the run, batched), as in ``vdp-fpi-rhc``.

Choices the thesis leaves open (docs/decisions.md, "duffing-fpi-rhc"): Δt = 1e-3 s and φ(ξ) =
ξ/2 + 0.3 (those of §3.4/§3.7); M = 0.6 (§3.7); the terminal term of (3.7) is the tamed term with
the run's A_x and α_x (A_T = A_x, α_T = α_x); A_opt = −1e-13, inside the stability bound
|A_opt|·φ'·λ_max(JᵀJ) < 2 of this form (λ_max(∇∇Φ) ≈ 3.5e6 from the 1/Δt² multiplier rows, so
the bound is |A_opt| < 3.3e-13); the nominal is Table 3.2's generator driven by a constant
force F_gen = 10 N from rest at q = 0 (the §3.4 analogue: a constant force; its size is the
scale the thesis's A_x, A_u and u_ini imply), the plant starting there too; 10 s simulated
(quick: 1 s); the initial iterate and the tracked derivative as in ``vdp-fpi-rhc``
(``init="shoot"``, ``opt_derivative="differences"``).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax.numpy as jnp
import numpy as np

from .. import plotting
from ..control.adaptive import AdaptiveController
from ..control.fpi import FPIJacobianTranspose, Recorded
from ..control.horizon import HorizonProblem
from ..control.rhc import RecedingHorizon
from ..control.solvers import DIVERGED, ReferenceNLP
from ..costs import Tamed
from ..fpt import Dineva
from ..integrate import get_integrator, simulate_open_loop
from ..models.duffing import DUFFING_APPROX, DUFFING_EXACT, Duffing
from ..tracking import TrackingLaw
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim
from .common import FPI_RHC_PARAMS as FPI_PARAMS
from .common import (
    PHIS,
    _max,
    _med,
    _rms,
    evaluate_run,
    f64,
    fig_reference,
    fig_tracking,
    monotone_decrease,
    resolve_batch,
    valid_horizons,
)

#: the three varied settings (§3.5.1): name part -> value
SPEEDS = {"fast": "A_track_fast", "slow": "A_track_slow"}
TOLERANCES = {"loose": "A_x_loose", "strict": "A_x_strict"}
SHARPNESS = {"sharp": "alpha_x_sharp", "soft": "alpha_x_soft"}
#: run -> thesis figure, in the thesis's order (Figs 3.6–3.13)
RUNS = tuple(f"duffing-{s}-{t}-{a}" for s, t, a in itertools.product(SPEEDS, TOLERANCES, SHARPNESS))
FIGS = {name: f"3.{6 + i}" for i, name in enumerate(RUNS)}


#: the approach claim's bound: the RMS error of the last half at most a fifth of the first tenth's
APPROACH_BOUND = 0.2
#: the gradient claim's bound: in every run at least half the horizons' ||grad Phi|| falls at every
#: inner iteration
MONOTONE_BOUND = 0.5

#: the probes: whether any form, Δt or stable A_opt lets the iteration move the controls.
#: constraint form of the horizon problem: (3.7)'s acceleration form, (3.5)'s position form
PROBE_FORMS = {"acceleration": "derivative", "position": "position"}
#: time steps, as multiples of the run's Δt (name part -> factor)
PROBE_DT = {"dt": 1.0, "10dt": 10.0}
#: A_opt as fractions of the stability bound 2/(phi' lambda_max(J^T J)) at the starts: the
#: largest stable setting tried, and one beyond the bound
PROBE_FRACTIONS = {"stable": 0.9, "beyond": 1.5}
#: horizons per probe, spread over the simulated time, each from the nominal with u = u_ini
PROBE_HORIZONS = 25
#: the probes' cost settings (the run names' tracking parts): tolerance, sharpness
PROBE_SETTINGS = tuple(f"{t}-{a}" for t, a in itertools.product(TOLERANCES, SHARPNESS))
PROBES = tuple(f"probe-{f}-{d}" for f in PROBE_FORMS for d in PROBE_DT)


def approach_ratios(r, n_dof: int = 1) -> dict:
    """RMS of the nominal-minus-optimised and nominal-minus-realised errors over the first tenth
    and over the last half of a run's valid steps, and their ratios (last half / first tenth).

    The Duffing claim of §3.5.1 ("gradually track and meet the nominal one after exhibiting an
    initial jump"), made measurable: a ratio ≤ 1/5 means the error fell to a fifth.
    """
    v = r.valid
    x_ref, x_opt, x = r.y_ref[v], r.x_opt[v, :n_dof], r.x[v, :n_dof]
    T = x.shape[0]
    head, tail = slice(0, max(T // 10, 1)), slice(T // 2, T)
    out = {}
    for key, est in (("opt", x_opt), ("real", x)):
        e = x_ref - est
        first, last = _rms(e[head]), _rms(e[tail])
        out[f"{key}_error_rms_first_tenth"] = first
        out[f"{key}_error_rms_last_half"] = last
        out[f"{key}_approach_ratio"] = last / first if T >= 2 and first > 0 else float("nan")
    return out


def control_movement(r, problem, u_ini: float) -> dict:
    """How far the iteration moved the controls, from a run's recorded horizons (valid only):
    ``control_move_max`` = max |u_opt − u_ini| over every FPI point's controls [N],
    ``control_step_max`` = the largest change of a control within one horizon, max |u_FPI −
    u_start| [N] (each horizon starts from the previous one's controls), and
    ``grad_monotone_fraction``: the fraction of horizons whose ‖∇Φ‖ falls at every inner
    iteration (:func:`banach.experiments.common.monotone_decrease`)."""
    vh = valid_horizons(r)
    z, z0 = (np.asarray(r.reports[k])[vh] for k in ("z", "z_start"))
    a, b, _ = problem.sizes
    u, u0 = z[:, a : a + b], z0[:, a : a + b]  # the identity control map
    mono = monotone_decrease(np.asarray(r.reports["grad_norm_history"])[vh])
    return {
        "control_move_max": _max(np.abs(u - u_ini)),
        "control_step_max": _max(np.abs(u - u0)),
        "grad_monotone_fraction": float(np.mean(mono)) if mono.size else float("nan"),
    }


class DuffingFpiRhc(Experiment):
    name = "duffing-fpi-rhc"
    thesis_section = "3.5"
    thesis_figures = tuple(FIGS.values())
    summary = (
        "Adaptive RHC of the Duffing oscillator, horizon (3.7) solved by the fixed point "
        "iteration on grad Phi (J^T form)"
    )
    quick_note = "simulated time 1 s instead of 10 s (x 1/10); every other parameter unchanged"
    typical_seconds = 47  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("grad_norm_last", "opt_tracking_rms", "tracking_rms", "nominal_opt_max")
    dt_steps = ("horizon",)
    #: headings of docs/decisions.md
    decisions = (
        "One loop, two small solver classes",
        "Jᵀ step by a Hessian-vector product",
        "The initial iterate of a horizon: the controls given, positions shot, λ = 0 "
        '(`init="shoot"`)',
        "Stagnation floor and spectrum: a diagnostic after the run",
        "What the adaptive layer tracks from an FPI point: the grid's second difference",
        "Horizon lengths: G = N + 2",
        "duffing-fpi-rhc: Δt, grid, φ, M and the simulated time",
        "duffing-fpi-rhc: every cost term tamed, the terminal term with the run's A_x and α_x",
        "duffing-fpi-rhc: A_opt = −1e-13, from the stability bound of the acceleration form",
        "duffing-fpi-rhc: the nominal — the generator under a constant 10 N from rest",
        "duffing-fpi-rhc: the eight runs are data of one executable",
        "duffing-fpi-rhc: the claims — what reproduces and why not",
    )
    params = (
        Param(
            "dt",
            1e-3,
            "s",
            "time step (Euler; not in §3.5, that of §3.4/3.7)",
            low=0,
            low_inclusive=False,
            high=0.1,
        ),
        Param(
            "horizon",
            4,
            "steps",
            "control steps N per horizon; the thesis's G = N + 2 = 6 grid points "
            "(G < 3, i.e. N < 1, leaves no free point)",
            low=1,
            high=1000,
        ),
        FPI_PARAMS["t_end"],
        FPI_PARAMS["n_iter"],
        FPI_PARAMS["tol"],
        Param(
            "A_opt",
            -1e-13,
            "",
            "adaptive parameter of the optimisation (not in §3.5: inside the stability bound "
            "2/(phi' lambda_max(J^T J)) = 3.3e-13 of the acceleration form)",
            exclude=(0.0,),
        ),
        FPI_PARAMS["phi"],
        Param(
            "constraint_form",
            "acceleration",
            "",
            "the horizon problem's constraints: (3.7)'s acceleration form (§3.5) or (3.5)'s "
            "position form (not in §3.5; its stability bound on A_opt depends on the cost "
            "setting, see the probe runs)",
            choices=tuple(PROBE_FORMS),
        ),
        Param(
            "A_track_fast",
            -3.0,
            "",
            "Dineva parameter of the 'fast' dynamic tracking (§3.5.1)",
            exclude=(0.0,),
        ),
        Param(
            "A_track_slow",
            -0.3,
            "",
            "Dineva parameter of the 'slow' dynamic tracking (§3.5.1)",
            exclude=(0.0,),
        ),
        Param("Lambda", 1.0, "1/s", "PD tracking-law rate (§3.5.1)", low=0, low_inclusive=False),
        Param(
            "A_x_loose",
            0.1,
            "m",
            "tracking-cost scale of 'loose' tracking (§3.5.1)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "A_x_strict",
            0.05,
            "m",
            "tracking-cost scale of 'strict' tracking (§3.5.1)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "alpha_x_sharp", 6.0, "", "tracking-cost exponent of 'sharp' tracking (§3.5.1)", low=1
        ),
        Param("alpha_x_soft", 2.0, "", "tracking-cost exponent of 'soft' tracking (§3.5.1)", low=1),
        Param(
            "A_T_ratio",
            1.0,
            "",
            "terminal term's A_T as a multiple of the run's A_x (not in §3.5)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "alpha_T",
            0.0,
            "",
            "terminal term's exponent; 0 = the run's alpha_x (not in §3.5)",
            low=0,
        ),
        Param(
            "M",
            0.6,
            "",
            "tamed-term weight M of (3.14) (not in §3.5; §3.7's value)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "W",
            1e-6,
            "m",
            "soft-sign width W of (3.14) (§3.5.1: w = 1e-6)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "soft_sign_derivative",
            False,
            "",
            "use the thesis's approximate derivative (3.15) instead of the exact one",
        ),
        Param("A_u", 1.0, "N", "control-cost scale (§3.5.1)", low=0, low_inclusive=False),
        Param("alpha_u", 3.0, "", "control-cost exponent (§3.5.1)", low=1),
        Param("B_u", 1.0, "", "control-cost weight (§3.5.1)", low=0),
        FPI_PARAMS["cost_scale"],
        Param(
            "u_ini",
            10.0,
            "N",
            "initial guess of the controls (§3.5.1; later horizons: the previous horizon's)",
        ),
        FPI_PARAMS["init"],
        FPI_PARAMS["opt_derivative"],
        Param("F_gen", 10.0, "N", "constant force driving the trajectory generator (not in §3.5)"),
        Param(
            "x0_gen",
            0.0,
            "m",
            "generator's initial position (not in §3.5; the plant starts here too)",
        ),
        Param("v0_gen", 0.0, "m/s", "generator's initial velocity (not in §3.5)"),
        Param("gen_m", 0.9, "kg", "generator m (Table 3.2)", low=0, low_inclusive=False),
        Param("gen_k", 90.0, "N/m", "generator k (Table 3.2)"),
        Param("gen_l", 0.4, "N/m³", "generator l (Table 3.2)"),
        Param("gen_b", 0.7, "N·s/m", "generator b (Table 3.2)"),
        FPI_PARAMS["adaptive_from"],
        FPI_PARAMS["integrator"],
        FPI_PARAMS["reference_max_iter"],
    )

    def check(self, params):
        if 0 < params["alpha_T"] < 1:
            raise BadInput(
                f"parameter alpha_T={params['alpha_T']!r}: must be 0 (the run's alpha_x) or >= 1 "
                "(the tamed term (3.14) needs alpha >= 1)"
            )
        steps = round(params["t_end"] / params["dt"])
        if steps < params["horizon"]:
            raise BadInput(
                f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                f"(horizon·dt = {params['horizon'] * params['dt']:g} s)"
            )

    # ------------------------------------------------------------------------------------
    def nominal(self, p, n_steps: int) -> np.ndarray:
        """Table 3.2's generator under the constant force F_gen (Euler, Δt): states (n_steps + 1,
        2)."""
        gen = Duffing(m=p["gen_m"], k=p["gen_k"], l=p["gen_l"], b=p["gen_b"])
        u = jnp.full((n_steps, 1), p["F_gen"], dtype=jnp.float64)
        return np.asarray(
            simulate_open_loop(gen, jnp.array([p["x0_gen"], p["v0_gen"]]), u, p["dt"])
        )

    def plans(self, p):
        """run -> (A_track, A_x, α_x), every value from the parameters."""
        return {
            f"duffing-{s}-{t}-{a}": (p[SPEEDS[s]], p[TOLERANCES[t]], p[SHARPNESS[a]])
            for s, t, a in itertools.product(SPEEDS, TOLERANCES, SHARPNESS)
        }

    def problem(self, p, A_x, alpha_x):
        """The horizon problem (3.7) with tamed tracking, control and terminal terms (3.14)."""

        def tamed(A, alpha):
            return Tamed(
                f64(A),
                f64(alpha),
                f64(p["M"]),
                f64(p["W"]),
                soft_sign_derivative=p["soft_sign_derivative"],
            )

        return HorizonProblem(
            model=DUFFING_APPROX,
            dt=p["dt"],
            horizon=p["horizon"],
            tracking=tamed(A_x, alpha_x),
            control=tamed(p["A_u"], p["alpha_u"]),
            control_weight=p["B_u"],
            terminal=tamed(p["A_T_ratio"] * A_x, p["alpha_T"] or alpha_x),
            constraint_form=PROBE_FORMS[p["constraint_form"]],
            difference_tracking=p["opt_derivative"] == "differences",
            running_cost_scale=p["cost_scale"],
        )

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 10 if quick else p["t_end"]
        N = p["horizon"]
        n_h = max(round(t_end / p["dt"]) // N, 1)
        nominal = self.nominal(p, n_h * N + N + 4)
        tol, fpi_loop = p["tol"], "while" if p["tol"] > 0 else "scan"
        reference = ReferenceNLP(max_iter=p["reference_max_iter"])
        phi = PHIS[p["phi"]]
        solver = FPIJacobianTranspose(
            f64(p["A_opt"]),
            phi=phi,
            n_iter=p["n_iter"],
            tol=tol,
            loop=fpi_loop,
            start_from=p["init"],
        )
        plans = self.plans(p)
        runs, raw, datasets = {}, {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "duffing-fpi-rhc runs")
        for name, (A_track, A_x, alpha_x) in plans.items():
            problem = self.problem(p, A_x, alpha_x)
            ctrl = AdaptiveController(
                DUFFING_APPROX, TrackingLaw(p["Lambda"], order=2), Dineva(f64(A_track), phi)
            )
            loop = RecedingHorizon(
                DUFFING_EXACT,
                problem,
                Recorded(solver),
                ctrl,
                adaptive=True,
                adaptive_from=p["adaptive_from"],
                step_fn=get_integrator(p["integrator"]),
            )
            r = loop.run(nominal[0], nominal[:, :1], n_h, u_init=p["u_ini"])
            runs[name], _, cmp_s = evaluate_run(r, problem, solver, reference)
            runs[name].metrics |= approach_ratios(r) | control_movement(r, problem, p["u_ini"])
            runs[name].metrics |= {
                "A_track": A_track,
                "A_x": A_x,
                "alpha_x": alpha_x,
                "nominal_max_abs": _max(np.abs(r.y_ref[r.valid])),
            }
            compile_s += r.compile_s
            run_s += r.run_s + cmp_s
            raw[name], datasets[name] = r, runs[name].data
            progress.advance(1)
        probes, probe_s = self.probes(p, t_end)
        runs |= probes
        run_s += probe_s
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "datasets": datasets, "plans": plans},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def probes(self, p, t_end):
        """Can any form, Δt or stable A_opt make the Jᵀ iteration move the controls? Horizon
        solves, not closed loops: :data:`PROBE_HORIZONS` horizons spread over ``t_end``, each
        starting on the nominal (at that Δt) from u = u_ini with the positions shot and λ = 0 —
        the runs' first horizon — for every form (:data:`PROBE_FORMS`), time step
        (:data:`PROBE_DT`) and cost setting (:data:`PROBE_SETTINGS`), solved with the run's
        A_opt and with A_opt at fractions of the stability bound (:data:`PROBE_FRACTIONS`).
        Returns ``({probe: RunResult with metrics only}, seconds)``.
        """
        N, phi = p["horizon"], PHIS[p["phi"]]
        solver = FPIJacobianTranspose(  # the runs' solver, as in run()
            f64(p["A_opt"]),
            phi=phi,
            n_iter=p["n_iter"],
            tol=p["tol"],
            loop="while" if p["tol"] > 0 else "scan",
        )
        out, secs = {}, 0.0
        for (fname, form), (dname, factor) in itertools.product(
            PROBE_FORMS.items(), PROBE_DT.items()
        ):
            q = dict(p, dt=p["dt"] * factor)
            n_steps = max(round(t_end / q["dt"]), N)
            nominal = self.nominal(q, n_steps + N + 2)
            starts = np.unique(np.linspace(0, n_steps - N, PROBE_HORIZONS).round().astype(int))
            t0 = starts * q["dt"]
            x0 = nominal[starts]
            y = np.stack([nominal[k : k + N + 2, :1] for k in starts])
            m = {"dt": q["dt"], "horizons": float(starts.size)}
            for setting in PROBE_SETTINGS:
                tol, sharp = setting.split("-")
                problem = dataclasses.replace(
                    self.problem(q, p[TOLERANCES[tol]], p[SHARPNESS[sharp]]),
                    constraint_form=form,
                )
                # the runs' first iterate: u = u_ini, positions shot from it, λ = 0
                z0 = np.zeros((starts.size, sum(problem.sizes)))
                z0[:, problem.sizes[0] : problem.sizes[0] + problem.sizes[1]] = p["u_ini"]
                ones = np.ones(starts.size)
                run, s1 = resolve_batch(
                    problem, solver, p["A_opt"] * ones, t0, x0, y, z0, start_from="shoot"
                )
                lam = run["stability"] / (abs(p["A_opt"]) * phi.slope)  # lambda_max(J^T J) at z0
                bound = 2.0 / (phi.slope * float(np.max(lam)))
                m[f"{setting}_A_opt_bound"] = bound
                m[f"{setting}_control_move_at_run_A_opt"] = _max(run["control_move"])
                secs += s1
                for fr, frac in PROBE_FRACTIONS.items():
                    r, s2 = resolve_batch(
                        problem, solver, -frac * bound * ones, t0, x0, y, z0, start_from="shoot"
                    )
                    secs += s2
                    div = r["status"] == DIVERGED
                    m[f"{setting}_diverged_fraction_{fr}"] = float(np.mean(div))
                    if fr == "stable":
                        ok = ~div
                        m[f"{setting}_control_move_{fr}"] = _max(r["control_move"][ok])
                        m[f"{setting}_grad_reduction_{fr}"] = _med(
                            r["grad_first"][ok] / r["grad_last"][ok]
                        )
            m["control_move_max_stable"] = _max(
                [m[f"{s}_control_move_stable"] for s in PROBE_SETTINGS]
            )
            out[f"probe-{fname}-{dname}"] = RunResult(status="ok", metrics=m)
        return out, secs

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        diverged = [n for n, r in result.runs.items() if r.status != "ok"]
        # a diverged run is a result: its metrics cover the horizons before the divergence
        why = (
            f"runs diverged (status and diverged_at in runs): {', '.join(diverged)}; a claim is "
            "not evaluated "
            f"when a run has no valid horizon. "
            if diverged
            else ""
        )
        out = []

        def worst(key):
            vals = [m[n][key] for n in RUNS]
            return None if not all(np.isfinite(vals)) else max(vals)

        def worst_low(key):
            vals = [m[n][key] for n in RUNS]
            return None if not all(np.isfinite(vals)) else min(vals)

        listing = "; ".join(
            f"{n.removeprefix('duffing-')}: {m[n]['grad_monotone_fraction']:.4g} "
            f"({m[n]['grad_norm_first']:.4g} -> {m[n]['grad_norm_last']:.4g}, max |u_opt - "
            f"u_ini| {m[n]['control_move_max']:.2g} N)"
            for n in RUNS
        )
        moves = [m[n]["control_move_max"] for n in RUNS]
        frozen = params["constraint_form"] == "acceleration" and _max(moves) < 1e-6
        probes = "; ".join(
            f"{n.removeprefix('probe-')}: {m[n]['control_move_max_stable']:.2g} N" for n in PROBES
        )
        out.append(
            claim(
                "grad-decreases-within-horizons",
                "in every run ||grad Phi|| decreases over the inner iteration: the smallest (over "
                "the 8 runs) fraction of horizons whose ||grad Phi|| falls at every one of the "
                f"{params['n_iter']} inner iterations is at least {MONOTONE_BOUND:g}",
                "§3.5.1, Figs 3.6-3.13",
                "The gradient trajectories are decreasing with a consistent form, whereas in some "
                "cases such gradients decrease with an irregular and not consistent form",
                worst_low("grad_monotone_fraction"),
                ">=",
                MONOTONE_BOUND,
                note=why
                + "fraction of monotone horizons per run (median ||grad Phi|| first -> last, "
                "control movement): "
                + listing
                + ". "
                + (
                    "What falls is the positions' and multipliers' part of grad Phi: the controls "
                    "stay at u_ini (the acceleration form's control directions move by "
                    "n_iter |A_opt| phi' mu ~ 5e-15 per horizon), so the FPI point is the "
                    "feasible point shot from u_ini. "
                    if frozen
                    else ""
                )
                + "The largest control movement in a horizon at 0.9 x the "
                "stability bound, per probe (form, time step): " + probes + ".",
            )
        )
        for key, what, says in (
            (
                "opt",
                "optimised",
                'the "optimized" and "realized" trajectories gradually track and meet the '
                '"nominal" one after exhibiting an initial jump',
            ),
            (
                "real",
                "realised",
                'the "optimized" and "realized" trajectories gradually track and meet the '
                '"nominal" one after exhibiting an initial jump',
            ),
        ):
            per = "; ".join(
                f"{n.removeprefix('duffing-')}: {m[n][f'{key}_error_rms_first_tenth']:.3g} m -> "
                f"{m[n][f'{key}_error_rms_last_half']:.3g} m"
                for n in RUNS
            )
            out.append(
                claim(
                    f"{key}-approaches-nominal",
                    f"in every run the {what} trajectory approaches the nominal after the initial "
                    f"jump: RMS(x_N - x_{key}) "
                    "over the last half of the run is at most a fifth of that over the first "
                    "tenth; measured: the largest "
                    f"ratio over the 8 runs",
                    "§3.5.1, Figs 3.6-3.13",
                    says,
                    worst(f"{key}_approach_ratio"),
                    "<=",
                    APPROACH_BOUND,
                    note=why
                    + f"RMS error first tenth -> last half per run: {per}. The FPI point's "
                    "largest constraint residual: "
                    + ", ".join(f"{m[n]['constraint_residual_max']:.3g} m" for n in RUNS)
                    + f"; nominal max |x_N| {m[RUNS[0]]['nominal_max_abs']:.3g} m.",
                )
            )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, ds = result.extra["raw"], result.extra["datasets"]
        figs = []
        for name, fig in FIGS.items():
            words = name.removeprefix("duffing-").replace("-", ", ")
            figs.append(
                fig_tracking(
                    name,
                    raw[name],
                    ds[name],
                    outdir / f"tracking_{name}.png",
                    f"Duffing, {words} tracking (thesis Fig {fig})",
                    fig,
                )
            )
        figs.append(self._fig_approach(result, outdir / "approach.png"))
        figs.append(
            fig_reference(
                result,
                (RUNS[0], RUNS[-1]),
                outdir / "reference_comparison.png",
                "FPI points against the reference optimum (beyond the thesis)",
            )
        )
        return figs

    def _fig_approach(self, result, path):
        """The claim's own number per run — RMS over the last half / RMS over the first tenth —
        as bars on a linear axis from 0, with the claim's bound: a ratio that fails it (0.86
        against ≤ 0.2) looks like one (no truncated or log axis on a ratio claim)."""
        m = {k: r.metrics for k, r in result.runs.items()}
        fig, ax = plotting.grid(
            1,
            2,
            "Approach to the nominal: RMS error of the last half / of the first tenth of each run",
            size=(12.0, 5.0),
            margins={"bottom": 1.3},
        )  # the runs' names, rotated
        names = [n for n in RUNS if n in m]  # the closed-loop runs (no probe)
        xs = np.arange(len(names))
        for a, key, what in (
            (ax[0, 0], "opt", "nominal - optimised"),
            (ax[0, 1], "real", "nominal - realised"),
        ):
            ratio = np.array([m[n][f"{key}_approach_ratio"] for n in names], dtype=float)
            ok = np.isfinite(ratio)  # a run without valid steps has no bar, never a NaN one
            holds = ok & (ratio <= APPROACH_BOUND)
            for sel, colour, label in (
                (holds, "tab:green", "holds"),
                (ok & ~holds, "tab:red", "fails"),
            ):
                if np.any(sel):
                    a.bar(xs[sel], ratio[sel], 0.6, color=colour, label=label)
            a.axhline(APPROACH_BOUND, color="k", ls="--", lw=1, label="the claim's bound 0.2")
            # headroom above the bars for the legend
            a.set_ylim(0.0, max(1.35 * float(np.max(ratio[ok], initial=0.0)), 0.3))
            a.set_xticks(
                xs, [n.removeprefix("duffing-") for n in names], rotation=45, ha="right", fontsize=7
            )
            a.set(ylabel="RMS last half / RMS first tenth", title=what)
            a.legend(fontsize=8, loc="upper right", ncol=3)
        plotting.save(fig, path)
        return {
            "file": path.name,
            "thesis_figure": None,
            "caption": "Per run, the RMS of the nominal-minus-optimised and nominal-minus-realised "
            "errors over the last half of the run divided by that over the first tenth, on a "
            "linear axis from 0; the claim: at most 0.2 in every run (dashed).",
        }


EXPERIMENT = DuffingFpiRhc()
