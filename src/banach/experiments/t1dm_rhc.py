"""Experiment ``t1dm-rhc`` — thesis §2.2, Tables 2.1–2.2, Figs 2.1–2.10.

Receding-horizon insulin control of the type-1-diabetes patient model (2.1)–(2.7) with the
non-quadratic cost (2.10)–(2.11): Σ|(G_N − G)/A_1|^α1 + B·Σ|u/A_2|^α2 + |(G_N − G)_F/A_3|^α3,
G_N = 90 mg/dL, Δt = 1 min, horizons of 10 steps applied whole (200 horizons = 2000 min), meals
of 5 min every 240 min from t = 60 (scenario 1: 5 g/min, scenario 2: 10 g/min).

Runs (docs/output.md, "t1dm-rhc"; choices in docs/decisions.md, "t1dm-rhc: …"):

- ``scenario1``, ``scenario2`` — the thesis's setting (10-step horizon), reported as measured;
- ``scenario1-long``, ``scenario2-long`` — the long-prediction variants: ``long_horizon`` steps
  (180 min) predicted with inputs blocked in ``block`` -minute pieces, the first 10 min applied;
  the clinical claims are asserted on these;
- each of the four also ``-unannounced``: the controller's model sees no meals;
- ``scenario1-literal``, ``scenario2-literal`` — the thesis's literal map u = u_bias + tanh v
  (u within u_bias ± 1);
- ``scenario1-literal-dL``, ``scenario2-literal-dL`` — the same with V_I in dL (×10) in patient and
  model, the hypothesis under which the literal map would match what the thesis reports
  (docs/decisions.md, "t1dm-rhc: the literal map and the V_I-in-dL hypothesis").

Insulin is bounded to [0, 2·u_bias] (literal: [u_bias − 1, u_bias + 1]): by default as box
constraints solved by the reference solver's projected Newton (``control_map=box``), optionally
through the thesis's tanh map (2.9), u = u_bias·(1 + tanh v). The controller measures G only; the
other six states come from its model run on the exerted insulin (an output-injection observer).
``cohort`` > 0 adds a virtual cohort: patients with p1, p2, p3, n, τ_D, τ_S each scaled by
exp(U(ln 0.7, ln 1.3)) (seeded), all simulated in one batched run under the nominal controller.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import clinical, plotting
from ..control.rhc import RHCResult
from ..control.solvers import CONVERGED, STALLED
from ..control.t1dm import (
    COHORT_PARAMS,
    COHORT_RANGE,
    cohort_bytes,
    cohort_factors,
    cohort_runs,
    insulin_bounds,
    t1dm_controller,
)
from ..costs import Power
from ..models.t1dm import STATE_NAMES, STATE_UNITS, T1DM, Meals
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

THESIS = "§2.2.1"
#: cohort metrics summarised in summary.json's cohort block
COHORT_METRICS = (
    "time_in_range_pct",
    "time_below_70_pct",
    "time_above_180_pct",
    "min_G",
    "max_G",
    "mean_G",
    "cv_G_pct",
    "lbgi",
    "hbgi",
    "total_insulin_U",
    "premeal_max_dev",
)
#: the metrics for which larger is better (the worst patient is the minimum)
_HIGHER_IS_BETTER = ("time_in_range_pct", "min_G")


def _max_cohort_gib() -> float:  # the batched cohort run may use a third of this machine's memory
    from ..jobs import memory_gib  # (8 GiB where /proc/meminfo cannot be read)

    total = memory_gib()
    return 8.0 if total is None else total / 3


_MEAL_KEYS = ("start", "duration", "rate")


def _scenario_params(k: int, rate, A1, a1, A2, a2, A3, a3, u_bias) -> tuple[Param, ...]:
    s = f"s{k}_"
    pos = {"low": 0, "low_inclusive": False}
    return (
        Param(
            s + "rate",
            rate,
            "g/min",
            f"scenario {k}: carbohydrate rate of each meal",
            low=0,
            high=1000,
        ),
        Param(s + "A1", A1, "mg/dL", f"scenario {k}: tracking-cost scale A_1 (Table 2.2)", **pos),
        Param(s + "alpha1", a1, "", f"scenario {k}: tracking-cost exponent α_1", low=1, high=20),
        Param(s + "A2", A2, "mU/min", f"scenario {k}: control-cost scale A_2", **pos),
        Param(s + "alpha2", a2, "", f"scenario {k}: control-cost exponent α_2", low=1, high=20),
        Param(s + "A3", A3, "mg/dL", f"scenario {k}: terminal-cost scale A_3", **pos),
        Param(s + "alpha3", a3, "", f"scenario {k}: terminal-cost exponent α_3", low=1, high=20),
        Param(
            s + "u_bias", u_bias, "mU/min", f"scenario {k}: u_bias of the insulin map (2.9)", **pos
        ),
    )


class T1dmRhc(Experiment):
    name = "t1dm-rhc"
    thesis_section = "2.2"
    thesis_figures = tuple(f"2.{i}" for i in range(1, 11))
    summary = (
        "Receding-horizon insulin control of a type 1 diabetic patient (modified minimal model)"
    )
    quick_note = (
        "simulated time 600 min instead of 2000 (60 horizons instead of 200: meals 1-3); every "
        "other parameter unchanged"
    )
    typical_seconds = 62  # a default (docs/performance.md, "Experiment times")
    key_metrics = (
        "mean_G_scenario1_long",
        "mean_G_scenario2_long",
        "min_G_scenario1_long",
        "min_G_scenario2_long",
        "mean_G_scenario1",
        "mean_G_scenario2",
    )
    dt_steps = ("horizon", "long_horizon", "long_apply", "block")
    decisions = (
        "t1dm-rhc: the thesis's 10-step horizon and the long-prediction variants",
        "t1dm-rhc: insulin bounds as box constraints (projected Newton)",
        "t1dm-rhc: what the controller knows (announced meals, output-injection observer)",
        "t1dm-rhc: the literal map and the V_I-in-dL hypothesis",
        "t1dm-rhc: exact Hessian from first-order sensitivities on short horizons",
        "t1dm-rhc: solver speed — rotated warm start and a relative stall test",
        "t1dm-rhc: the virtual cohort",
        "t1dm-rhc: the cohort's solver — derivatives from the model's structure, batch-major",
        "t1dm-rhc: the cohort's chunks run in one thread per core",
        "Which grid points carry the running tracking term",
    )
    params = (
        Param("dt", 1.0, "min", "time step (Euler)", low=0, low_inclusive=False, high=10),
        Param(
            "t_end",
            2000.0,
            "min",
            "simulated time (quick: 600)",
            low=0,
            low_inclusive=False,
            high=100000,
        ),
        Param(
            "horizon", 10, "steps", "the thesis's horizon (steps; applied whole)", low=1, high=1000
        ),
        Param(
            "long_horizon",
            180,
            "steps",
            "long-prediction variants: predicted steps",
            low=1,
            high=2000,
        ),
        Param(
            "long_apply",
            10,
            "steps",
            "long-prediction variants: steps applied per horizon",
            low=1,
            high=2000,
        ),
        Param(
            "block",
            10,
            "steps",
            "long-prediction variants: input blocking (steps per free insulin value)",
            low=1,
            high=2000,
        ),
        Param("G_N", 90.0, "mg/dL", "nominal (reference) blood glucose", low=20, high=400),
        Param(
            "G_0",
            90.0,
            "mg/dL",
            "initial glucose (the patient at rest under the insulin that holds it)",
            low=40,
            high=250,
        ),
        Param("meal_first", 60.0, "min", "start of the first meal", low=0),
        Param("meal_period", 240.0, "min", "time between meal starts", low=0, low_inclusive=False),
        Param(
            "meal_duration",
            5.0,
            "min",
            "duration of each meal (window [start, start + duration))",
            low=0,
            low_inclusive=False,
        ),
        *_scenario_params(1, 5.0, 5.0, 4.0, 2.0, 4.0, 5.0, 4.0, 10.0),
        *_scenario_params(2, 10.0, 1.0, 4.0, 15.0, 6.0, 5.0, 4.0, 50.0),
        Param(
            "meals",
            "",
            "",
            "meals replacing both scenarios' schedules: a JSON list of "
            '{"start": min, "duration": min, "rate": g/min} (empty: the thesis schedule)',
        ),
        Param("B", 1.0, "", "control-term weight B of (2.10) (Table 2.2 gives none)", low=0),
        Param(
            "control_map",
            "box",
            "",
            "insulin bounds: box (projected Newton on u) or tanh (the map (2.9), u_bias·(1 + tanh "
            "v))",
            choices=("box", "tanh"),
        ),
        Param(
            "V_I_factor",
            10.0,
            "",
            "the literal-dL runs: factor on V_I (10: V_I read in dL)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "max_iter",
            100,
            "",
            "reference NLP solver: Newton iterations per horizon",
            low=1,
            high=1000,
        ),
        Param(
            "cost_scale",
            1.0,
            "",
            "factor on the running cost sums (the Δt/2 check halves it: Riemann sums)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "cohort", 0, "patients", "virtual cohort size (0: none; --cohort N)", low=0, high=100000
        ),
        Param("seed", 0, "", "cohort random seed (--seed S)", low=0, high=2**31 - 1),
        Param(
            "cohort_scenario",
            1,
            "",
            "the scenario the cohort runs (its long-prediction variant, announced meals)",
            choices=(1, 2),
        ),
    )

    def check(self, p):
        for name in ("horizon", "long_horizon"):
            if p[name] * p["dt"] > p["t_end"]:
                raise BadInput(
                    f"parameter {name}={p[name]!r}: the horizon ({p[name] * p['dt']:g} min) "
                    f"must not exceed t_end={p['t_end']:g} min"
                )
        if p["long_apply"] > p["long_horizon"]:
            raise BadInput(
                f"parameter long_apply={p['long_apply']!r}: must be <= "
                f"long_horizon={p['long_horizon']}"
            )
        if p["long_horizon"] % p["block"] or p["long_apply"] % p["block"]:
            raise BadInput(
                f"parameter block={p['block']!r}: must divide long_horizon={p['long_horizon']} "
                f"and long_apply={p['long_apply']}"
            )
        _parse_meals(p["meals"])
        gib = _cohort_bytes(p) / 2**30
        if gib > (limit := _max_cohort_gib()):
            raise BadInput(
                f"parameter cohort={p['cohort']!r}: the batched run would need about {gib:.0f} GiB "
                f"(more than {limit:.0f} GiB, a third of this machine's memory); use fewer "
                "patients, "
                "a shorter t_end or a shorter long_horizon"
            )

    # ------------------------------------------------------------------------------------
    def patient(self, p, k: int, announced: bool = True, V_I_factor: float = 1.0) -> T1DM:
        """Scenario k's patient under parameters ``p`` (resolved): meals as data, the thesis
        schedule over t_end and two horizons or the ``meals`` parameter's; ``announced=False``
        zeroes their rate (same shape: the unannounced controller's model); V_I × ``V_I_factor``."""
        t_need = p["t_end"] + (p["long_horizon"] + p["horizon"] + 2) * p["dt"]
        given = _parse_meals(p["meals"])
        if given is None:
            meals = Meals.periodic(
                p[f"s{k}_rate"], p["meal_duration"], p["meal_first"], p["meal_period"], t_need
            )
        else:
            meals = Meals(*(np.array([m[key] for m in given], dtype=float) for key in _MEAL_KEYS))
        if not announced:
            meals = Meals(meals.start, meals.duration, jnp.zeros_like(meals.rate))
        return T1DM(meals=meals, V_I_per_kg=T1DM().V_I_per_kg * V_I_factor)

    def _loop(
        self,
        p,
        k: int,
        long: bool,
        announced: bool,
        literal: bool = False,
        V_I_factor: float = 1.0,
        cohort: bool = False,
    ):
        """The run's loop (:func:`banach.control.t1dm.t1dm_controller` with scenario k's cost and
        bounds) and its insulin bounds. ``cohort``: the loop a batch of patients runs — the same
        horizon problem and iteration, ``derivatives="structured"`` (:class:`T1dmShooting`,
        batch-major under ``vmap``; an indefinite Hessian repaired by a diagonal shift instead of
        ``eigh``: under ``vmap`` both repairs run on every iteration, and a batched ``eigh`` costs
        more than the Hessian; no Armijo halving below Ĵ's round-off floor: under ``vmap`` one
        patient's futile search at the floor costs the whole batch up to 40 evaluations of Ĵ;
        1.7× faster, the closed loops within 1.3e-7 mg/dL, docs/performance.md)."""
        ub = p[f"s{k}_u_bias"]
        u_range = 1.0 if literal else None
        box = p["control_map"] == "box"
        # short horizons: first-order sensitivities + the scan-free Hessian of Φ (same iterates,
        # ~15 % faster at 10 steps); long ones: the Hessian through the scan (faster at 180 steps)
        if cohort and box:  # T1dmShooting needs the identity map (box bounds)
            derivatives = "structured"
        else:
            derivatives = "shooting" if long else "sensitivity"
        loop = t1dm_controller(
            self.patient(p, k, True, V_I_factor),
            self.patient(p, k, announced, V_I_factor),
            dt=p["dt"],
            horizon=p["long_horizon"] if long else p["horizon"],
            apply_steps=p["long_apply"] if long else None,
            block=p["block"] if long else 1,
            tracking=Power(p[f"s{k}_A1"], p[f"s{k}_alpha1"]),
            control=Power(p[f"s{k}_A2"], p[f"s{k}_alpha2"]),
            terminal=Power(p[f"s{k}_A3"], p[f"s{k}_alpha3"]),
            control_weight=p["B"],
            running_cost_scale=p["cost_scale"],
            u_bias=ub,
            u_range=u_range,
            control_map=p["control_map"],
            derivatives=derivatives,
            max_iter=p["max_iter"],
        )
        return loop, insulin_bounds(ub, u_range)

    def _start(self, p, patient: T1DM):
        """The resting state at G_0 and the insulin u_ss that holds it."""
        x0, u_ss = patient.steady_state(jnp.asarray(p["G_0"]))
        return x0, float(u_ss)

    def plan(self, p) -> dict:
        """Run name -> (scenario, long, announced, literal, V_I factor)."""
        plans = {}
        for long in (False, True):
            for k in (1, 2):
                for announced in (True, False):
                    name = (
                        f"scenario{k}{'-long' if long else ''}{'' if announced else '-unannounced'}"
                    )
                    plans[name] = (k, long, announced, False, 1.0)
        for k in (1, 2):
            plans[f"scenario{k}-literal"] = (k, False, True, True, 1.0)
            plans[f"scenario{k}-literal-dL"] = (k, False, True, True, p["V_I_factor"])
        return plans

    def run(self, params, quick, progress):
        p = params
        t_end = min(600.0, p["t_end"]) if quick else p["t_end"]
        plans = self.plan(p)
        runs, raw = {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans) + (1 if p["cohort"] else 0), "t1dm-rhc runs")
        for name, (k, long, announced, literal, vf) in plans.items():
            loop, bounds = self._loop(p, k, long, announced, literal, vf)
            x0, u_ss = self._start(p, loop.plant)
            n_h = max(round(t_end / p["dt"]) // loop.M, 1)
            y_nom = np.full((n_h * loop.M + loop.problem.horizon + 3, 1), p["G_N"])
            u_init = (
                float(np.clip(u_ss, *bounds))
                if p["control_map"] == "box"
                else float(np.mean(bounds))
            )
            res = loop.run(x0, y_nom, n_h, u_init=u_init)
            compile_s += res.compile_s
            run_s += res.run_s
            raw[name] = (res, loop.plant, bounds)
            runs[name] = RunResult(
                status="ok" if res.diverged_at is None else "diverged",
                diverged_at=res.diverged_at,
                metrics=clinical_metrics(res, loop.plant, bounds, p),
                data=_dataset(res, loop.plant),
            )
            progress.advance(1)
        cohort = None
        extra = {"raw": raw, "t_end": t_end}
        if p["cohort"]:
            t0 = time.perf_counter()
            cohort, extra["cohort"] = self._cohort(p, t_end, progress)
            run_s += time.perf_counter() - t0
            progress.advance(1)
        return ExperimentResult(
            runs=runs, extra=extra, compile_s=compile_s, run_s=run_s, cohort=cohort
        )

    # ------------------------------------------------------------------------------------
    def cohort_factors(self, n: int, seed: int) -> np.ndarray:
        """(n, 6) factors exp(U(ln 0.7, ln 1.3)) on COHORT_PARAMS, from numpy's PCG64 with
        ``seed`` (:func:`banach.control.t1dm.cohort_factors`)."""
        return cohort_factors(n, seed, *COHORT_RANGE)

    def _cohort(self, p, t_end, progress):
        return self.cohort_run(p, t_end, self.cohort_factors(p["cohort"], p["seed"]), progress)

    def cohort_run(self, p, t_end, factors, progress=None):
        """The cohort of ``p`` over ``t_end`` min: patients with the given (n, 6) factors on
        COHORT_PARAMS under the nominal controller (:func:`banach.control.t1dm.cohort_runs`: chunks
        of COHORT_CHUNK patients, one thread per core). Returns (summary.json's cohort block,
        {"G", "u", "ok", "factors", "metrics"} per patient)."""
        k = p["cohort_scenario"]
        loop, bounds = self._loop(p, k, True, True, cohort=True)
        nominal = loop.plant
        x0, u_ss = self._start(p, nominal)  # patients start at the nominal resting state
        n_h = max(round(t_end / p["dt"]) // loop.M, 1)
        y_nom = jnp.full((n_h * loop.M + loop.problem.horizon + 3, 1), p["G_N"])

        n = len(factors)
        t0 = time.perf_counter()
        xs, us, _, dead, _ = cohort_runs(
            loop, factors, x0, y_nom, n_h, float(np.clip(u_ss, *bounds)), progress=progress
        )
        seconds = time.perf_counter() - t0
        xs = xs.reshape(n, -1, 7)
        us = us.reshape(n, -1)
        ok = ~dead
        G = xs[..., 4]
        metrics = clinical.glucose_metrics(G) | clinical.insulin_metrics(us, p["dt"], *bounds)
        metrics["premeal_max_dev"] = _premeal_dev(G, p, t_end, p["dt"])
        summary = {}
        for name in COHORT_METRICS:
            v = np.asarray(metrics[name], dtype=float)[ok]
            if v.size == 0 or not np.all(np.isfinite(v)):
                summary[name] = {"median": None, "p5": None, "p95": None, "worst": None}
                continue
            worst = np.min(v) if name in _HIGHER_IS_BETTER else np.max(v)
            summary[name] = {
                "median": float(np.median(v)),
                "p5": float(np.percentile(v, 5)),
                "p95": float(np.percentile(v, 95)),
                "worst": float(worst),
            }
        block = {
            "n": n,
            "seed": p["seed"],
            "scenario": f"scenario{k}-long",
            "factor_range": list(COHORT_RANGE),
            "varied": list(COHORT_PARAMS),
            "diverged": int(np.sum(~ok)),
            "seconds_incl_compile": seconds,
            "metrics": summary,
        }
        return block, {"G": G, "u": us, "ok": ok, "factors": factors, "metrics": metrics}

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        out = []
        says = (
            "the BG level is inside the predefined range - no hypo- and hyper-glycemia occurred; "
            "the BG level approaches [oscillates around] the reference G_N"
        )
        for run, how in (
            ("scenario1-long", "asserted"),
            ("scenario2-long", "asserted"),
            ("scenario1", "thesis setting, reported as measured"),
            ("scenario2", "thesis setting, reported as measured"),
        ):
            k = run[8]
            ref = f"§2.2.1.{k}, Fig {'2.4' if k == '1' else '2.9'}"
            note = (
                ""
                if "long" in run
                else (
                    "the 10-step horizon: insulin moves G by ~4e-4 mg/dL per unit inside "
                    "the horizon, so the optimiser mostly minimises insulin (docs/decisions.md)"
                )
            )
            kind = "thesis" if "long" in run else "measured"
            # at the thesis's 10-step horizon scenario1 gives almost no insulin: no hypoglycaemia is
            # then a property of that setting, not of the controller (a check)
            hypo_kind, hypo_note = (
                ("check", "a check: " + note) if run == "scenario1" else (kind, note)
            )
            out.append(
                claim(
                    f"{run}-no-hypoglycaemia",
                    f"{run} ({how}): G never below 70 mg/dL; measured: min G [mg/dL]",
                    ref,
                    says,
                    m[run]["min_G"],
                    ">=",
                    70.0,
                    note=hypo_note,
                    kind=hypo_kind,
                )
            )
            out.append(
                claim(
                    f"{run}-in-range",
                    f"{run} ({how}): G within 70-180 mg/dL for the whole run; measured: time in "
                    "range [%]",
                    ref,
                    says,
                    m[run]["time_in_range_pct"],
                    ">=",
                    100.0,
                    note=note,
                    kind=kind,
                )
            )
            premeal = m[run]["premeal_max_dev"]
            premeal_note = note
            if run == "scenario2-long":
                premeal_note = _premeal_dip_note(m[run], params)
            out.append(
                claim(
                    f"{run}-premeal-90",
                    f"{run} ({how}): pre-meal G of meals 3-8 within 90 ± 10 mg/dL; measured: max "
                    "|G(meal start) - 90| [mg/dL] over the meals simulated",
                    ref,
                    says,
                    premeal,
                    "<=",
                    10.0,
                    kind=kind,
                    note=premeal_note
                    if premeal is not None and np.isfinite(premeal)
                    else "no meal 3-8 inside the simulated time",
                )
            )
        for k in (1, 2):
            out += _literal_claims(
                k, m[f"scenario{k}-literal"], m[f"scenario{k}-literal-dL"], params
            )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw = result.extra["raw"]
        figs = []
        numbers = {1: ("2.1", "2.2", "2.3", "2.4", "2.5"), 2: ("2.6", "2.7", "2.8", "2.9", "2.10")}
        for k, nums in numbers.items():
            runs = {
                label: raw[name]
                for label, name in (
                    ("thesis horizon", f"scenario{k}"),
                    ("long prediction", f"scenario{k}-long"),
                )
            }
            figs += _scenario_figures(runs, params, outdir, k, nums)
        figs.append(_fig_overview(raw, params, outdir / "glucose_all_runs.png"))
        if "cohort" in result.extra:
            figs.append(
                _fig_cohort(
                    result.extra["cohort"],
                    result.cohort,
                    params,
                    result.extra["t_end"],
                    outdir / "cohort_glucose.png",
                )
            )
        return figs


def _range(x: dict) -> str:
    return f"{x['min_G']:.1f}-{x['max_G']:.1f} mg/dL"


def _literal_claims(k: int, lit: dict, dl: dict, params) -> list[dict]:
    """Scenario k under the thesis's literal map u = u_bias + tanh v (insulin in u_bias ± 1), with
    V_I in L (Table 2.1) and in dL (the hypothesis): one claim each (ids of scenario 1 unsuffixed,
    as before scenario 2 ran)."""
    ub = params[f"s{k}_u_bias"]
    suffix = "" if k == 1 else f"-scenario{k}"
    fig = "Fig 2.4" if k == 1 else "Figs 2.6, 2.9-2.10"
    says = (
        "the controller is able to administer the insulin in accordance to (2.9)-(2.11) where "
        "u_i = u_bias + tanh(v_i)"
        if k == 1
        else "the controller was able to deal with the situation and realized appropriate "
        "control action - without domain violation from the determined u_bias point of view; "
        "the BG level oscillated around the reference"
    )

    def pinned(x):
        return (
            f"insulin at a bound {x['at_insulin_bound_pct']:.1f} % of the run (mean "
            f"{x['u_mean']:.2f} mU/min, bounds {x['u_min']:g}-{x['u_max']:g}), solver iterations "
            f"per horizon at most {x['solver_iterations_max']:.0f}"
        )

    def resting(x):
        return (
            f"resting G under the literal bounds: {x['resting_G_at_upper']:.1f} - "
            f"{x['resting_G_at_lower']:.1f} mg/dL"
        )

    hypo_note = (
        f"{resting(lit)}; G {_range(lit)}, time in range {lit['time_in_range_pct']:.3g} %; "
        + pinned(lit)
        + f" (u_bias - 1 = {ub - 1:g} is the lower bound)"
    )
    dl_note = (
        "a check: the insulin is pinned at its bounds and the solver takes (almost) no "
        f"iteration, so G stays near its resting value and follows the meals; {resting(dl)}; "
        f"G {_range(dl)}; " + pinned(dl)
    )
    if k == 2:
        dl_note += (
            f". What it means for the thesis's scenario-2 figures: in dL the literal map rests "
            f"the patient in range at u_bias - 1 = {ub - 1:g} mU/min, so Fig 2.9's in-range G "
            "needs no control action at all — but the controller is then inert (a constant "
            "insulin at its lower bound, no iteration), which is not Fig 2.6's insulin ('the "
            "dynamics of it is significantly different', 'the higher frequency of the control "
            "signal') nor G 'oscillating around the reference' through insulin (Fig 2.10); in L "
            "(the other claim) it is hypoglycaemia. Neither reading of (2.9) reproduces the "
            "scenario-2 figures; the box-bounded runs (insulin in [0, 2 u_bias]) are the ones "
            "that control"
        )
    return [
        claim(
            f"literal-map-hypoglycaemia{suffix}",
            f"scenario{k}-literal: with u = u_bias + tanh v (insulin within u_bias ± 1 = "
            f"{ub - 1:g}-{ub + 1:g} mU/min) G falls below 70 mg/dL; measured: min G [mg/dL]",
            "§2.2.1, (2.9); docs/decisions.md, t1dm-rhc: the literal map",
            says,
            lit["min_G"],
            "<",
            70.0,
            kind="measured",
            note=hypo_note,
        ),
        claim(
            f"literal-map-dL-in-range{suffix}",
            f"scenario{k}-literal-dL (V_I × {params['V_I_factor']:g}, the dL hypothesis): G "
            "stays within 70-180 mg/dL; measured: time in range [%]",
            f"§2.2.1, {fig}; docs/decisions.md, t1dm-rhc: the literal map",
            "the BG level is inside the predefined range - no hypo- and hyper-glycemia occurred",
            dl["time_in_range_pct"],
            ">=",
            100.0,
            kind="check",
            note=dl_note,
        ),
    ]


def _premeal_dip_note(x: dict, params) -> str:
    """scenario2-long's pre-meal deviation, explained: the periodic pre-meal dip of the optimum."""
    return (
        f"G at the starts of meals 3-8: {x['premeal_G_min']:.2f}-{x['premeal_G_max']:.2f} mg/dL, "
        "the same at every meal (a periodic dip, repeating every "
        f"{params['meal_period']:g} min); with the meals announced and "
        f"{params['long_horizon']:g} min predicted, the controller raises insulin ahead of each "
        f"meal (mean {x['premeal_u_mean']:.1f} mU/min over the hour before a meal start, against "
        f"{x['u_mean']:.1f} mU/min over the run and {x['u_rest_at_G_N']:.1f} mU/min that holds "
        f"G_N at rest), a pre-bolus that lowers G before the meal to cut its peak (max G "
        f"{x['max_G']:.1f} mg/dL) under the steep tracking term (A_1 = {params['s2_A1']:g} mg/dL, "
        f"alpha_1 = {params['s2_alpha1']:g}); the solver reports an optimum (converged, or "
        f"stalled at round-off) in {100 * x['solver_optimal_fraction']:.0f} % of the horizons, "
        "so the dip is what the cost (2.10) asks for over this prediction, not a solver "
        "failure; the thesis's 90 ± 10 before meals is not a term of that cost"
    )


def _parse_meals(text: str) -> list[dict] | None:
    """The ``meals`` parameter: None (the thesis schedule) or a validated list of meals."""
    import json
    import math

    if not text.strip():
        return None
    try:
        meals = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadInput(
            f"parameter meals={text!r}: not JSON ({e.msg}); expected a list of "
            '{"start": min, "duration": min, "rate": g/min}'
        ) from None
    if not isinstance(meals, list) or not meals:
        raise BadInput(f"parameter meals={text!r}: must be a non-empty JSON list of meals")
    for i, m in enumerate(meals):
        if not isinstance(m, dict) or set(m) != set(_MEAL_KEYS):
            raise BadInput(
                f"parameter meals: meal {i} = {json.dumps(m)} must be an object with exactly "
                "the keys start, duration, rate"
            )
        for key in _MEAL_KEYS:
            x = m[key]
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise BadInput(f"parameter meals: meal {i} {key}={x!r} must be a finite number")
        if m["start"] < 0 or m["duration"] <= 0 or m["rate"] < 0:
            raise BadInput(
                f"parameter meals: meal {i} = {json.dumps(m)} needs start >= 0, duration > 0 "
                "and rate >= 0 (min, min, g/min)"
            )
    return meals


def _cohort_bytes(p) -> float:
    """Memory of the cohort run (:func:`banach.control.t1dm.cohort_bytes`: chunks of
    COHORT_CHUNK patients, one running per core)."""
    return cohort_bytes(p["cohort"], p["t_end"] / p["dt"], p["long_horizon"], p["block"])


def _meal_starts(p, t_end):
    given = _parse_meals(p["meals"])
    if given is not None:
        return np.sort([m["start"] for m in given if m["start"] < t_end])
    return np.arange(p["meal_first"], t_end, p["meal_period"])


def _premeal_dev(G, p, t_end, dt):
    """max |G(t_k) − 90| over meals 3–8 inside the run (G at each meal's start; NaN if none).

    ``G[..., i]`` is the glucose at t = (i + 1)·Δt; works on a cohort axis too.
    """
    starts = _meal_starts(p, t_end)[2:8]
    idx = [round(s / dt) - 1 for s in starts if 0 <= round(s / dt) - 1 < G.shape[-1]]
    if not idx:
        return float("nan") if G.ndim == 1 else np.full(G.shape[0], np.nan)
    out = np.max(np.abs(G[..., idx] - 90.0), axis=-1)
    return float(out) if np.ndim(out) == 0 else out


def _premeal_profile(G, u, p, t_end, dt) -> dict:
    """G at the starts of meals 3–8 inside the run (min, max) and the mean insulin over the hour
    before each of those starts (NaN where no such meal lies inside the run)."""
    starts = _meal_starts(p, t_end)[2:8]
    idx = [round(s / dt) - 1 for s in starts if 0 <= round(s / dt) - 1 < len(G)]
    hour = max(round(60.0 / dt), 1)
    if not idx:
        return dict.fromkeys(("premeal_G_min", "premeal_G_max", "premeal_u_mean"), float("nan"))
    before = np.concatenate([u[max(i + 1 - hour, 0) : i + 1] for i in idx])
    return {
        "premeal_G_min": float(np.min(G[idx])),
        "premeal_G_max": float(np.max(G[idx])),
        "premeal_u_mean": float(np.mean(before)),
    }


def clinical_metrics(r: RHCResult, plant: T1DM, bounds, p) -> dict:
    """A run's metrics (summary.json): the clinical ones of its valid steps (NaN when there is
    none or G <= 0), the pre-meal deviation and profile, resting G at the insulin bounds, the
    resting insulin that holds G_N and the solver's."""
    v = r.valid
    G = r.x[v, 4]
    t_end = r.t[-1]
    # a run that blew up has G so large that its SD overflows to inf: that is its result
    with np.errstate(over="ignore", invalid="ignore"):
        if G.size and np.all(G > 0):
            out = clinical.glucose_metrics(G) | clinical.insulin_metrics(
                r.u[v, 0], p["dt"], *bounds
            )
        else:
            # no valid step (diverged at once) or G <= 0: the same metrics (claims read them), NaN
            out = dict.fromkeys(
                clinical.glucose_metrics(np.ones(1))
                | clinical.insulin_metrics(np.ones(1), p["dt"], *bounds),
                float("nan"),
            )
    ok = np.isin(r.reports["status"], (CONVERGED, STALLED))
    out |= _premeal_profile(G, r.u[v, 0], p, t_end, p["dt"])
    out |= {
        "premeal_max_dev": _premeal_dev(G, p, t_end, p["dt"]) if G.size else float("nan"),
        "u_mean": float(np.mean(r.u[v, 0])) if G.size else float("nan"),
        "u_rest_at_G_N": float(plant.steady_state(jnp.asarray(p["G_N"]))[1]),
        "final_G": float(G[-1]) if G.size else float("nan"),
        "resting_G_at_lower": float(plant.resting_glucose(max(bounds[0], 0.0))),
        "resting_G_at_upper": float(plant.resting_glucose(bounds[1])),
        "u_min": float(bounds[0]),
        "u_max": float(bounds[1]),
        "solver_optimal_fraction": float(np.mean(ok)),
        "solver_iterations_median": float(np.median(r.reports["iterations"])),
        "solver_iterations_max": float(np.max(r.reports["iterations"])),
        "solver_constraint_residual_max": float(np.max(r.reports["constraint_residual"])),
        "horizons": float(len(r.reports["status"])),
        "compile_s": r.compile_s,
        "run_s": r.run_s,
    }
    return out


def _dataset(r: RHCResult, plant: T1DM) -> xr.Dataset:
    v = r.valid
    t = r.t[v]
    data = {
        name: ("t", r.x[v, i], {"units": unit})
        for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS))
    }
    data |= {
        "G_ref": (
            "t",
            r.y_ref[v, 0],
            {"units": "mg/dL", "long_name": "nominal (reference) glucose G_N"},
        ),
        "G_opt": (
            "t",
            r.x_opt[v, 4],
            {"units": "mg/dL", "long_name": "optimised (predicted) glucose"},
        ),
        "u": (
            "t",
            r.u[v, 0],
            {"units": "mU/min", "long_name": "insulin infusion over (t - dt, t]"},
        ),
        "d": (
            "t",
            np.asarray(
                jax.vmap(plant.meals)(jnp.asarray(t - (t[1] - t[0] if len(t) > 1 else 1.0)))
            ),
            {"units": "g/min", "long_name": "carbohydrate intake over (t - dt, t]"},
        ),
        "horizon_index": ("t", r.horizon_index[v], {"units": "1"}),
    }
    rep = r.reports
    data |= {
        "cost": (
            "horizon",
            rep["objective"],
            {"units": "1", "long_name": "objective without the lambda terms"},
        ),
        "iterations": ("horizon", rep["iterations"], {"units": "1"}),
        "grad_norm_final": (
            "horizon",
            rep["grad_norm"],
            {"units": "1", "long_name": "projected reduced-gradient norm at the solution"},
        ),
        "solver_status": (
            "horizon",
            rep["status"],
            {"units": "1", "long_name": "0 converged, 1 max_iter, 2 stalled, 3 diverged"},
        ),
    }
    return xr.Dataset(
        data,
        coords={
            "t": ("t", t, {"units": "min"}),
            "horizon": ("horizon", np.arange(rep["status"].shape[0]), {"units": "1"}),
        },
    )


_STYLES = {
    "thesis horizon": ("-", plotting.COLORS["realised"]),
    "long prediction": ("-", plotting.COLORS["optimised"]),
}


def _scenario_figures(runs, p, outdir, k, nums):
    """Figures like the thesis's for scenario k: (meal, insulin), (D1, D2), (S1, S2), G, (I, X)."""
    figs = []
    any_r = next(iter(runs.values()))[0]
    t = any_r.t

    # meal input and insulin, whole run and the 0-40 min zoom (Fig 2.1 / 2.6)
    fig, ax = plotting.grid(
        2, 2, f"Scenario {k}: carbohydrate intake and insulin (thesis Fig {nums[0]})"
    )
    plant = next(iter(runs.values()))[1]
    d = np.asarray(jax.vmap(plant.meals)(jnp.asarray(t - p["dt"])))
    zoom = t <= 40
    for row, mask in enumerate((np.ones_like(t, bool), zoom)):
        ax[row, 0].step(t[mask], d[mask], where="pre", color=plotting.COLORS["nominal"])
        ax[row, 0].set(
            xlabel="t [min]",
            ylabel="d [g/min]",
            title="meal input" + (" (0-40 min)" if row else ""),
        )
        for label, (r, _, _) in runs.items():
            m = r.valid & mask
            colour = _STYLES[label][1]
            if row:  # the excerpt, sample by sample
                ax[row, 1].step(r.t[m], r.u[m, 0], where="pre", color=colour, label=label)
                continue
            # the whole run per horizon — its mean rate and its range — since a profile that
            # repeats every horizon would fill the axes as a solid block
            h = r.horizon_index[m]
            if not len(h):
                continue
            starts = np.flatnonzero(np.r_[True, np.diff(h) != 0])
            u, t0 = r.u[m, 0], r.t[m][starts] - p["dt"]
            lo, hi = np.minimum.reduceat(u, starts), np.maximum.reduceat(u, starts)
            mean = np.add.reduceat(u, starts) / np.diff(np.r_[starts, len(u)])
            ax[row, 1].fill_between(t0, lo, hi, step="post", color=colour, alpha=0.25, lw=0)
            ax[row, 1].step(t0, mean, where="post", color=colour, label=f"{label} (mean, range)")
        ax[row, 1].set(
            xlabel="t [min]",
            ylabel="u [mU/min]",
            title="insulin per horizon" if not row else "insulin (0-40 min)",
        )
    if ax[0, 1].get_legend_handles_labels()[0]:  # a run diverged at once draws nothing
        ax[0, 1].legend(fontsize=8)
    path = outdir / f"scenario{k}_meals_insulin.png"
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": nums[0],
            "caption": f"Scenario {k}: meal input d(t) and the insulin of the thesis-horizon and "
            "long-prediction runs — top: each horizon's mean rate and range over the run; bottom: "
            "0-40 min, sample by sample.",
        }
    )

    for num, (a, b), title, stem in (
        (nums[1], (0, 1), "glucose absorption", "absorption_glucose"),
        (nums[2], (2, 3), "insulin absorption", "absorption_insulin"),
        (nums[4], (6, 5), "blood insulin and insulin action", "insulin_action"),
    ):
        fig, ax = plotting.grid(1, 2, f"Scenario {k}: {title} (thesis Fig {num})", size=(11.0, 4.0))
        for col, i in enumerate((a, b)):
            for label, (r, _, _) in runs.items():
                ax[0, col].plot(r.t[r.valid], r.x[r.valid, i], color=_STYLES[label][1], label=label)
            ax[0, col].set(
                xlabel="t [min]",
                ylabel=f"{STATE_NAMES[i]} [{STATE_UNITS[i]}]",
                title=STATE_NAMES[i],
            )
        ax[0, 0].legend(fontsize=8)
        path = outdir / f"scenario{k}_{stem}.png"
        plotting.save(fig, path)
        figs.append(
            {
                "file": path.name,
                "thesis_figure": num,
                "caption": f"Scenario {k}: {title} states {STATE_NAMES[a]} and {STATE_NAMES[b]}, "
                "thesis horizon vs long prediction.",
            }
        )

    fig, ax = plotting.grid(
        1, 1, f"Scenario {k}: blood glucose (thesis Fig {nums[3]})", size=(11.0, 4.5)
    )
    _glucose_axes(ax[0, 0], p)
    for label, (r, _, _) in runs.items():
        ax[0, 0].plot(r.t[r.valid], r.x[r.valid, 4], color=_STYLES[label][1], label=label)
    ax[0, 0].legend(fontsize=8)
    path = outdir / f"scenario{k}_glucose.png"
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": nums[3],
            "caption": f"Scenario {k}: blood glucose G with the 70-180 mg/dL band and the "
            "reference G_N, thesis horizon vs long prediction.",
        }
    )
    return figs


def _glucose_axes(ax, p):
    ax.axhspan(70, 180, color="0.92", label="70-180 mg/dL")
    ax.axhline(p["G_N"], color=plotting.COLORS["nominal"], lw=1, label=f"G_N = {p['G_N']:g}")
    ax.set(xlabel="t [min]", ylabel="G [mg/dL]")


def _fig_overview(raw, p, path):
    fig, ax = plotting.grid(
        1, 1, "Blood glucose of every run", size=(13.0, 5.0), margins={"right": 2.6}
    )
    _glucose_axes(ax[0, 0], p)
    for name, (r, _, _) in raw.items():  # the literal-map runs dashed (colours repeat after 10)
        ls = "--" if "literal" in name else "-"
        ax[0, 0].plot(r.t[r.valid], r.x[r.valid, 4], ls, lw=1, label=name)
    ax[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Blood glucose of all runs (thesis horizon, long prediction, unannounced "
        "meals; dashed: the literal map, with V_I in L and in dL, both scenarios).",
    }


def _fig_cohort(data, block, p, t_end, path):
    G = data["G"][data["ok"]]
    t = p["dt"] * np.arange(1, G.shape[1] + 1)
    fig, ax = plotting.grid(
        1,
        1,
        f"Virtual cohort ({block['n']} patients, seed {block['seed']}, {block['scenario']})",
        size=(11.0, 5.0),
    )
    _glucose_axes(ax[0, 0], p)
    if G.size:
        ax[0, 0].fill_between(
            t, G.min(0), G.max(0), color=plotting.COLORS["optimised"], alpha=0.2, label="min-max"
        )
        ax[0, 0].fill_between(
            t,
            *np.percentile(G, [5, 95], axis=0),
            color=plotting.COLORS["optimised"],
            alpha=0.4,
            label="5-95 %",
        )
        ax[0, 0].plot(t, np.median(G, 0), color=plotting.COLORS["realised"], label="median")
    ax[0, 0].legend(fontsize=8)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Glucose envelopes of the virtual cohort under the nominal controller (median, "
        "5-95 %, min-max).",
    }


EXPERIMENT = T1dmRhc()
