"""Experiment ``t1dm-simglucose`` — beyond the thesis: §2.2's insulin controller on simglucose.

simglucose's virtual patients (the UVa/Padova 2008 simulator, the ``t1dm`` extra) are an
independent plant; the controller knows only what a clinic knows of each patient
(:mod:`banach.simglucose`). Ten adults and ten adolescents (three each with ``--quick``) live
simglucose's standard day — a ``CustomScenario`` from midnight, 45, 70, 15, 80, 10 g at 7, 12,
16, 18, 23 h, one day, the Dexcom CGM with a fixed seed, the Insulet pump — under three
controllers:

- ``bb`` — simglucose's own basal–bolus controller ``BBController`` (the baseline);
- ``banach`` — the classic receding-horizon controller :func:`banach.simglucose.simglucose_rhc`;
- ``banach-adaptive`` — the same with the thesis's adaptive tracker (``adaptive=True``).

Runs: one per controller and patient, named ``<controller>_<patient>`` with the ``#`` left out
(``banach_adolescent007``); each run's netCDF holds the day's traces, its metrics the patient's
clinical numbers (:func:`banach.clinical.glucose_metrics` of the blood glucose, the insulin a day,
the controller's median time per step). The ``cohort`` block of ``summary.json`` holds, per cohort
and controller, the mean, median, 5th and 95th percentile and worst patient of each metric
(``<cohort>_<controller>_<metric>``). Claims (kind ``check``, this project's targets): per cohort
banach's time in range at least BB's, its time below 70 mg/dL at most BB's + 1 percentage point,
below 54 mg/dL at most BB's; the adaptive against the classic RHC is reported as ``measured``.

simglucose is pure Python: the runs go to a pool of worker processes (``spawn``, one per core,
at most one per run), each of which compiles the banach step once per controller structure for
all its patients (docs/decisions.md, "simglucose: The controller (`simglucose_rhc`)").
"""

from __future__ import annotations

import math
import time

import numpy as np

from .. import clinical, plotting
from ..jobs import run_speed_flags
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

#: the three controllers, in the order of the tables
CONTROLLERS = ("bb", "banach", "banach-adaptive")
LABELS = {"bb": "BB", "banach": "banach RHC", "banach-adaptive": "banach adaptive RHC"}
COLORS = {"bb": "0.35", "banach": "tab:blue", "banach-adaptive": "tab:purple"}
#: the cohorts the claims are about (children run when ``patients`` names them)
COHORTS = ("adult", "adolescent")
#: the standard day as the ``meals`` parameter writes it (hours after midnight:grams)
STANDARD_MEALS = "7:45,12:70,16:15,18:80,23:10"
#: the CGM's sample (min): one controller step, one row of the traces
SAMPLE_MIN = 3.0
#: each patient's numbers (summary.json run metrics; the cohort block summarises them)
GLUCOSE_METRICS = (
    "time_in_range_pct",
    "time_below_70_pct",
    "time_below_54_pct",
    "time_above_180_pct",
    "time_above_250_pct",
    "mean_G",
    "sd_G",
    "cv_G_pct",
    "min_G",
    "max_G",
    "lbgi",
    "hbgi",
)
RUN_METRICS = GLUCOSE_METRICS + (
    "insulin_U_per_day",
    "step_ms_median",
    "step_ms_max",
    "fallbacks",
    "pump_zero_pct",
    "solver_iterations_median",
    "solver_iterations_max",
    "wall_s",
    "cpu_s",
)
#: the metrics for which larger is better (the worst patient is the minimum)
_HIGHER_IS_BETTER = ("time_in_range_pct", "min_G")


def run_name(controller: str, patient: str) -> str:
    """The run of ``controller`` on ``patient``: ``banach_adolescent007`` (run names are file
    names: no ``#``)."""
    return f"{controller}_{patient.replace('#', '')}"


def cohort_of(patient: str) -> str:
    """``adult``, ``adolescent`` or ``child``."""
    return patient.split("#", 1)[0]


def parse_meals(text: str) -> tuple[tuple[float, float], ...]:
    """The ``meals`` parameter, ``"7:45,12:70"`` (hours after the start:grams), as ((hours,
    grams), ...); :class:`BadInput` naming the meal for anything else (a negative or non-finite
    number, a missing colon). An empty string is a day without meals."""
    out = []
    if not isinstance(text, str):
        raise BadInput(f"parameter meals={text!r}: must be a string 'hours:grams,...'")
    for i, item in enumerate(x.strip() for x in text.split(",") if x.strip()):
        hours, sep, grams = item.partition(":")
        try:
            h, g = float(hours), float(grams)
        except ValueError:
            h = g = math.nan
        if not sep or not (math.isfinite(h) and math.isfinite(g)):
            raise BadInput(
                f"parameter meals: meal {i} = {item!r}: must be hours:grams, two finite numbers "
                "(e.g. 7:45)"
            )
        if h < 0 or g < 0:
            raise BadInput(
                f"parameter meals: meal {i} = {item!r}: hours and grams must be >= 0 (hours after "
                "the start of the day, grams of carbohydrate)"
            )
        out.append((h, g))
    return tuple(out)


def _patients(p, quick: bool) -> tuple[str, ...]:
    """The patients of a run: the ``patients`` parameter, else the first ``adults`` adults and
    ``adolescents`` adolescents (quick: at most three of each)."""
    from ..simglucose import ADOLESCENTS, ADULTS, PATIENTS

    given = [x.strip() for x in p["patients"].split(",") if x.strip()]
    if given:
        for name in given:
            if name not in PATIENTS:
                raise BadInput(
                    f"parameter patients: {name!r} is not one of simglucose's virtual patients "
                    "(adolescent#001 … adolescent#010, adult#001 … adult#010, child#001 … "
                    "child#010)"
                )
        dup = sorted({n for n in given if given.count(n) > 1})
        if dup:
            raise BadInput(f"parameter patients: {', '.join(dup)} named twice")
        return tuple(given)
    n_ad, n_ado = p["adults"], p["adolescents"]
    if quick:
        n_ad, n_ado = min(n_ad, 3), min(n_ado, 3)
    return ADULTS[:n_ad] + ADOLESCENTS[:n_ado]


# ------------------------------------------------------------------------------ the worker side
#: controller structures this worker process has compiled (its first run of each pays it)
_COMPILED: set = set()


class _TimedPolicy:
    """A simglucose controller (BB) whose ``policy`` calls are timed, as banach's steps are."""

    def __init__(self, controller):
        self.controller = controller
        self.seconds: list[float] = []

    def reset(self):
        self.controller.reset()
        self.seconds = []

    def policy(self, observation, reward, done, **info):
        tic = time.perf_counter()
        action = self.controller.policy(observation, reward, done, **info)
        self.seconds.append(time.perf_counter() - tic)
        return action


def _worker_init(cache_dir, min_compile_s) -> None:
    """A worker starts as its parent: float64, the parent's persistent compilation cache. The
    least-squares inverse of the adaptive tracker (one insulin input, seven states) is the
    design, not news: its warning is silenced (it would be one line on stderr per worker)."""
    import warnings

    import jax

    import banach  # noqa: F401  (float64)
    from banach.models.base import LeastSquaresInverseWarning

    warnings.filterwarnings("ignore", category=LeastSquaresInverseWarning)
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)


def simulate(task) -> dict:
    """One run (in a worker process): ``task = (controller, patient, hours, meals, seed)``.
    Returns the patient's traces and metrics, or ``{"error": ...}`` when the simulation failed
    (the run is then reported as diverged, nothing raised)."""
    controller, patient, hours, meals, seed = task
    from .. import simglucose as bs

    out = {"controller": controller, "patient": patient}
    tic, cpu = time.perf_counter(), time.process_time()
    try:
        if controller == "bb":
            from simglucose.controller.basal_bolus_ctrller import BBController

            ctrl = _TimedPolicy(BBController())
            history, ctrl = bs.run_patient(patient, ctrl, hours=hours, meals=meals, seed=seed)
            seconds = np.asarray(ctrl.seconds)
            record = {}
            fallbacks = 0
        else:
            history, ctrl = bs.run_patient(patient, controller, hours=hours, meals=meals, seed=seed)
            record = {k: np.asarray(v) for k, v in ctrl.record.items()}
            seconds = record["seconds"]
            fallbacks = len(ctrl.fallbacks)
            out["fallback_reasons"] = sorted({r for _, _, r in ctrl.fallbacks})[:5]
    except Exception as exc:  # noqa: BLE001 - a failed simulation is a result (diverged)
        lines = [ln for ln in str(exc).splitlines() if ln.strip()] or [""]
        out["error"] = f"{type(exc).__name__}: {lines[0].strip()}"[:300]
        out["wall_s"] = time.perf_counter() - tic
        return out
    out["wall_s"] = time.perf_counter() - tic
    out["cpu_s"] = time.process_time() - cpu
    first = controller not in _COMPILED
    _COMPILED.add(controller)
    out["compile_s"] = float(seconds[0]) if first and seconds.size else 0.0
    t = np.asarray((history.index - history.index[0]).total_seconds() / 60.0, dtype=float)
    out["trace"] = {
        "t": t,
        "BG": history.BG.to_numpy(dtype=float),
        "CGM": history.CGM.to_numpy(dtype=float),
        "CHO": history.CHO.to_numpy(dtype=float),
        "insulin": history.insulin.to_numpy(dtype=float),
        "step_s": seconds,
    }
    if record:
        for key in ("u_ctrl", "iterations", "solver_status"):
            out["trace"][key] = record[key]
    out["fallbacks"] = fallbacks
    return out


def _metrics(sim: dict) -> tuple[str, dict | None, dict]:
    """(status, diverged_at, metrics) of one simulation's result."""
    nan = dict.fromkeys(RUN_METRICS, math.nan)
    if "error" in sim:
        return "diverged", {"reason": sim["error"]}, nan | {"wall_s": sim["wall_s"]}
    tr = sim["trace"]
    bg = tr["BG"]
    bad = np.flatnonzero(~(np.isfinite(bg) & (bg > 0)))
    if bad.size:
        where = {"t_min": float(tr["t"][bad[0]]), "reason": "non-finite or non-positive BG"}
        return "diverged", where, nan | {"wall_s": sim["wall_s"]}
    m = {k: float(v) for k, v in clinical.glucose_metrics(bg).items() if k in GLUCOSE_METRICS}
    days = (tr["t"][-1] - tr["t"][0]) / 1440.0 if len(bg) > 1 else math.nan
    # insulin (U/min) is the mean rate over each sample; the last row has none (NaN)
    m["insulin_U_per_day"] = float(np.nansum(tr["insulin"]) * SAMPLE_MIN / days)
    s = tr["step_s"][1:] if tr["step_s"].size > 1 else tr["step_s"]  # the first one compiles
    m["step_ms_median"] = 1e3 * float(np.median(s)) if s.size else math.nan
    m["step_ms_max"] = 1e3 * float(np.max(s)) if s.size else math.nan
    m["fallbacks"] = float(sim["fallbacks"])
    pump = tr["insulin"][np.isfinite(tr["insulin"])]
    m["pump_zero_pct"] = 100.0 * float(np.mean(pump == 0.0)) if pump.size else math.nan
    it = tr.get("iterations")
    it = None if it is None else it[it >= 0]
    m["solver_iterations_median"] = float(np.median(it)) if it is not None and it.size else math.nan
    m["solver_iterations_max"] = float(np.max(it)) if it is not None and it.size else math.nan
    m["wall_s"] = sim["wall_s"]
    m["cpu_s"] = sim["cpu_s"]
    return "ok", None, m


def _dataset(sim: dict):
    import xarray as xr

    tr = sim["trace"]
    n = len(tr["t"])

    def per_step(key, units, long_name, fill=math.nan):
        v = np.full(n, fill, dtype=float)
        x = np.asarray(tr[key], dtype=float)
        v[: min(n, x.size)] = x[:n]
        return ("t", v, {"units": units, "long_name": long_name})

    data = {
        "BG": ("t", tr["BG"], {"units": "mg/dL", "long_name": "blood glucose (simglucose)"}),
        "CGM": ("t", tr["CGM"], {"units": "mg/dL", "long_name": "CGM reading (Dexcom model)"}),
        "CHO": (
            "t",
            tr["CHO"],
            {"units": "g/min", "long_name": "carbohydrate intake over the next sample"},
        ),
        "insulin": (
            "t",
            tr["insulin"],
            {"units": "U/min", "long_name": "insulin delivered over the next sample (pump)"},
        ),
        "step_s": per_step("step_s", "s", "controller time of the step at t"),
    }
    if "u_ctrl" in tr:
        data["u_ctrl"] = per_step("u_ctrl", "U/min", "insulin rate the controller asked for")
        data["iterations"] = per_step("iterations", "1", "horizon solver iterations (-1: none)")
        data["solver_status"] = per_step(
            "solver_status", "1", "0 converged, 1 max_iter, 2 stalled, 3 diverged, -1 no step"
        )
    return xr.Dataset(data, coords={"t": ("t", tr["t"], {"units": "min"})})


def cohort_table(runs: dict, patients, metrics=RUN_METRICS) -> dict:
    """``{(cohort, controller): {metric: {"mean", "median", "p5", "p95", "worst", "n"}}}`` over
    the cohort's patients; a statistic is None (NaN) when a patient's run has none (a diverged
    run makes its cohort's numbers unknown, not better)."""
    out = {}
    for cohort in sorted({cohort_of(p) for p in patients} | set(COHORTS)):
        names = [p for p in patients if cohort_of(p) == cohort]
        for c in CONTROLLERS:
            stats = {}
            for m in metrics:
                v = np.array(
                    [runs[run_name(c, p)].metrics.get(m, math.nan) for p in names], dtype=float
                )
                if v.size == 0 or not np.all(np.isfinite(v)):
                    stats[m] = dict.fromkeys(("mean", "median", "p5", "p95", "worst"), math.nan)
                else:
                    stats[m] = {
                        "mean": float(np.mean(v)),
                        "median": float(np.median(v)),
                        "p5": float(np.percentile(v, 5)),
                        "p95": float(np.percentile(v, 95)),
                        "worst": float(np.min(v) if m in _HIGHER_IS_BETTER else np.max(v)),
                    }
                stats[m]["n"] = int(v.size)
            out[(cohort, c)] = stats
    return out


def _workers(n_tasks: int) -> int:
    from ..jobs import cpu_count

    return max(1, min(cpu_count(), n_tasks))


class T1dmSimglucose(Experiment):
    name = "t1dm-simglucose"
    thesis_section = "2.2"
    thesis_figures = ()
    summary = (
        "Beyond the thesis: the RHC insulin controller (classic and adaptive) against "
        "simglucose's basal-bolus controller on its virtual adults and adolescents"
    )
    quick_note = (
        "three adults and three adolescents instead of ten each (the first three of each); "
        "the same day and every other parameter unchanged"
    )
    typical_seconds = 250  # a default (docs/performance.md, "Experiment times")
    key_metrics = ()
    dt_param = None  # the step is the CGM's sample (3 min): see halve_dt
    decisions = (
        "simglucose: The dependency",
        "simglucose: Clinical data only",
        "simglucose: The mapping onto the thesis's model (`personalised_model`)",
        "simglucose: The controller (`simglucose_rhc`)",
        "simglucose: The adapter (`BanachController`)",
        "simglucose: Measured on the standard day",
        "simglucose: The experiment `t1dm-simglucose`",
        "simglucose: Worker processes and nested parallelism",
        "simglucose: The patient's parameters in a namespace (`virtual_patient`)",
        "simglucose: The adolescents' hypoglycaemia — a harder predicted-glucose bound and a "
        "predictive suspend change nothing",
    )
    params = (
        Param("adults", 10, "patients", "adults adult#001 … (quick: at most 3)", low=0, high=10),
        Param(
            "adolescents",
            10,
            "patients",
            "adolescents adolescent#001 … (quick: at most 3)",
            low=0,
            high=10,
        ),
        Param(
            "patients",
            "",
            "",
            "comma-separated virtual patients replacing adults/adolescents (e.g. "
            "adult#001,child#002; empty: the cohorts)",
        ),
        Param(
            "meals",
            STANDARD_MEALS,
            "",
            "the day's meals as hours:grams after midnight, comma-separated (simglucose's "
            "standard day)",
        ),
        Param("hours", 24.0, "h", "simulated time", low=0, low_inclusive=False, high=240),
        Param("seed", 1, "", "seed of the Dexcom CGM's noise (fixed)", low=0, high=2**31 - 1),
    )

    def check(self, p) -> None:
        parse_meals(p["meals"])
        try:
            import simglucose  # noqa: F401
        except ImportError:
            from ..simglucose import EXTRA

            raise BadInput(
                f"experiment {self.name!r} needs simglucose, which is not installed: {EXTRA}"
            ) from None
        for quick in (False, True):
            if not _patients(p, quick):
                raise BadInput(
                    f"parameters adults={p['adults']} and adolescents={p['adolescents']} with "
                    "patients='': no patient to run (at least one of them must be >= 1)"
                )

    def halve_dt(self, params):
        """No Δt/2 check: the controller's step is the Dexcom CGM's fixed 3-min sample (the
        adapter refuses another), and the plant is simglucose's ODE, integrated by its own
        error-controlled dopri5, not by banach's Δt."""
        raise BadInput(
            f"experiment {self.name!r} has no Δt/2 check: its step is the CGM's 3-min sample and "
            "simglucose integrates the patient with its own error-controlled solver"
        )

    def plan(self, params, quick: bool = False) -> dict:
        """Run name -> (controller, patient)."""
        return {
            run_name(c, patient): (c, patient)
            for patient in _patients(params, quick)
            for c in CONTROLLERS
        }

    # ------------------------------------------------------------------------------------
    def run(self, params, quick, progress):
        import jax

        p = params
        plan = self.plan(p, quick)
        patients = _patients(p, quick)
        meals = parse_meals(p["meals"])
        # the slowest controllers first, BB (the cheapest) fills the gaps at the end
        order = sorted(plan.items(), key=lambda kv: -CONTROLLERS.index(kv[1][0]))
        tasks = [(c, patient, p["hours"], meals, p["seed"]) for _, (c, patient) in order]
        workers = _workers(len(tasks))
        progress.start(len(tasks), f"t1dm-simglucose runs ({workers} processes)")
        from ..cli import QUICK_XLA_FLAGS

        init = (
            jax.config.jax_compilation_cache_dir,
            jax.config.jax_persistent_cache_min_compile_time_secs,
        )
        sims = {}
        tic = time.perf_counter()
        # worker processes even for one (a single core): the runs compile for run speed and
        # leave this process's JAX, warnings and environment as they were
        import multiprocessing as mp

        with run_speed_flags(QUICK_XLA_FLAGS):
            pool = mp.get_context("spawn").Pool(workers, _worker_init, init)
        with pool:
            for sim in pool.imap_unordered(simulate, tasks, chunksize=1):
                sims[run_name(sim["controller"], sim["patient"])] = sim
                progress.advance(1)
        wall = time.perf_counter() - tic
        runs = {}
        for name in plan:  # in plan order (patient by patient), not in the order they finished
            sim = sims[name]
            status, where, metrics = _metrics(sim)
            runs[name] = RunResult(
                status=status,
                diverged_at=where,
                metrics=metrics,
                data=None if status != "ok" else _dataset(sim),
            )
        table = cohort_table(runs, patients)
        block = {
            "n": len(patients),
            "seed": p["seed"],
            "patients": list(patients),
            "controllers": list(CONTROLLERS),
            "diverged": sum(r.status != "ok" for r in runs.values()),
            "metrics": {
                f"{cohort}_{c}_{m}": {k: v for k, v in stats.items() if k != "n"}
                for (cohort, c), table_c in table.items()
                if table_c[RUN_METRICS[0]]["n"]
                for m, stats in table_c.items()
            },
        }
        compile_s = sum(s.get("compile_s", 0.0) for s in sims.values())
        fallbacks = {n: s["fallback_reasons"] for n, s in sims.items() if s.get("fallback_reasons")}
        extra = {
            "patients": patients,
            "wall_s": wall,
            "workers": workers,
            "fallbacks": fallbacks,
            "cpu_s": sum(s.get("cpu_s", 0.0) for s in sims.values()),
        }
        return ExperimentResult(
            runs=runs,
            extra=extra,
            cohort=block,
            compile_s=compile_s,
            run_s=max(wall - compile_s / workers, 0.0),
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        runs = result.runs
        patients = result.extra.get("patients") or tuple(
            dict.fromkeys(patient for _, patient in self.plan(params).values())
        )
        table = cohort_table(runs, patients)
        out = []
        cohorts = sorted({cohort_of(p) for p in patients} | set(COHORTS), key=_cohort_order)

        def mean(cohort, c, m):
            return table[(cohort, c)][m]["mean"]

        def note(cohort, metric, controllers):
            n = table[(cohort, "bb")][metric]["n"]
            if n == 0:
                return f"no {cohort} was run"
            dead = [
                run_name(c, p)
                for p in patients
                if cohort_of(p) == cohort
                for c in controllers
                if runs[run_name(c, p)].status != "ok"
            ]
            if dead:
                return f"could not be evaluated: run(s) {', '.join(dead)} diverged"
            vals = ", ".join(f"{LABELS[c]} {mean(cohort, c, metric):.2f}" for c in controllers)
            lows = {"time_below_70_pct": 70.0, "time_below_54_pct": 54.0}
            if metric not in lows:
                return f"cohort means of {n} patients: {vals}"
            return f"cohort means of {n} patients: {vals}" + _lows(
                runs, [p for p in patients if cohort_of(p) == cohort], controllers, lows[metric]
            )

        ref = "§2.2 (beyond the thesis: simglucose's UVa/Padova patients)"
        says = "the RHC keeps blood glucose in range with no hypoglycaemia (§2.2.1)"
        pair = ("bb", "banach")
        for cohort in cohorts:
            tir = mean(cohort, "banach", "time_in_range_pct") - mean(
                cohort, "bb", "time_in_range_pct"
            )
            tbr70 = mean(cohort, "banach", "time_below_70_pct") - mean(
                cohort, "bb", "time_below_70_pct"
            )
            tbr54 = mean(cohort, "banach", "time_below_54_pct") - mean(
                cohort, "bb", "time_below_54_pct"
            )
            out += [
                claim(
                    f"{cohort}-tir-at-least-bb",
                    f"{cohort}s: banach RHC's time in range 70-180 mg/dL (cohort mean) is at least "
                    "BB's; measured: banach − BB [percentage points]",
                    ref,
                    says,
                    tir,
                    ">=",
                    0.0,
                    note=note(cohort, "time_in_range_pct", pair),
                    kind="check",
                ),
                claim(
                    f"{cohort}-tbr70-within-1-of-bb",
                    f"{cohort}s: banach RHC's time below 70 mg/dL (cohort mean) is at most BB's "
                    "+ 1 percentage point; measured: banach − BB [percentage points]",
                    ref,
                    says,
                    tbr70,
                    "<=",
                    1.0,
                    note=note(cohort, "time_below_70_pct", pair),
                    kind="check",
                ),
                claim(
                    f"{cohort}-tbr54-at-most-bb",
                    f"{cohort}s: banach RHC's time below 54 mg/dL (cohort mean) is at most BB's; "
                    "measured: banach − BB [percentage points]",
                    ref,
                    says,
                    tbr54,
                    "<=",
                    0.0,
                    note=note(cohort, "time_below_54_pct", pair),
                    kind="check",
                ),
            ]
            both = ("banach", "banach-adaptive")
            d_tir = mean(cohort, "banach-adaptive", "time_in_range_pct") - mean(
                cohort, "banach", "time_in_range_pct"
            )
            d_tbr = mean(cohort, "banach-adaptive", "time_below_54_pct") - mean(
                cohort, "banach", "time_below_54_pct"
            )
            out += [
                claim(
                    f"{cohort}-adaptive-tir-at-least-classic",
                    f"{cohort}s: the adaptive RHC's time in range (cohort mean) is at least the "
                    "classic RHC's; measured: adaptive − classic [percentage points]",
                    "§2.3.1, Fig 2.12",
                    "the adaptive version of the RHC tracks the optimised trajectory better than "
                    "the classic one when the model is inexact",
                    d_tir,
                    ">=",
                    0.0,
                    note=note(cohort, "time_in_range_pct", both),
                    kind="measured",
                ),
                claim(
                    f"{cohort}-adaptive-tbr54-at-most-classic",
                    f"{cohort}s: the adaptive RHC's time below 54 mg/dL (cohort mean) is at most "
                    "the classic RHC's; measured: adaptive − classic [percentage points]",
                    "§2.3.1, Fig 2.12",
                    "the adaptive version of the RHC tracks the optimised trajectory better than "
                    "the classic one when the model is inexact",
                    d_tbr,
                    "<=",
                    0.0,
                    note=note(cohort, "time_below_54_pct", both),
                    kind="measured",
                ),
            ]
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        patients = result.extra["patients"]
        cohorts = [c for c in sorted({cohort_of(p) for p in patients}, key=_cohort_order)]
        return [
            _fig_traces(result.runs, patients, cohorts, params, outdir / "glucose_traces.png"),
            _fig_agp(result.runs, patients, cohorts, params, outdir / "glucose_percentiles.png"),
            _fig_tir(result.runs, patients, cohorts, outdir / "time_in_range.png"),
        ]


def _lows(runs: dict, patients, controllers, level: float) -> str:
    """Who is below ``level`` mg/dL, for how long, how low, and whether the pump still gave
    insulin then (the share of those samples with a pump rate > 0): where the pump was already
    off, the insulin that caused the low was given before it."""
    parts = []
    for c in controllers:
        for p in patients:
            ds = runs[run_name(c, p)].data
            if ds is None:
                continue
            bg, pump = ds["BG"].values, ds["insulin"].values
            low = np.isfinite(bg) & (bg < level)
            if not low.any():
                continue
            parts.append(
                f"{LABELS[c]} {p}: {100 * low.mean():.1f} % below {level:g} (min "
                f"{np.nanmin(bg):.0f} mg/dL, pump on in {100 * np.mean(pump[low] > 0):.0f} % of "
                "those samples)"
            )
    if not parts:
        return f"; no patient below {level:g} mg/dL"
    return "; " + "; ".join(parts)


def _cohort_order(cohort: str) -> int:
    order = (*COHORTS, "child")
    return order.index(cohort) if cohort in order else len(order)


def _band(ax) -> None:
    ax.axhspan(
        clinical.TARGET_LOW,
        clinical.TARGET_HIGH,
        color="tab:green",
        alpha=0.12,
        lw=0,
        label="70-180 mg/dL",
    )
    ax.axhline(clinical.LEVEL2_LOW, color="tab:red", lw=0.8, ls=":", label="54 mg/dL")


def _same_y(ax) -> None:
    """One glucose scale along each row (a cohort): the controllers compare at a glance."""
    for row in ax:
        lo = min(a.get_ylim()[0] for a in row)
        hi = max(a.get_ylim()[1] for a in row)
        for a in row:
            a.set_ylim(lo, hi)


def _hours(ds) -> np.ndarray:
    return ds["t"].values / 60.0


def _fig_traces(runs, patients, cohorts, params, path) -> dict:
    fig, ax = plotting.grid(
        len(cohorts),
        len(CONTROLLERS),
        "Blood glucose of every patient",
        size=(13.0, 3.4 * len(cohorts) + 1.4),
    )
    for i, cohort in enumerate(cohorts):
        names = [p for p in patients if cohort_of(p) == cohort]
        for j, c in enumerate(CONTROLLERS):
            a = ax[i, j]
            _band(a)
            dead = 0
            for patient in names:
                r = runs[run_name(c, patient)]
                if r.data is None:
                    dead += 1
                    continue
                a.plot(_hours(r.data), r.data["BG"].values, color=COLORS[c], lw=0.7, alpha=0.6)
            a.set(
                xlabel="time of day [h]",
                ylabel="BG [mg/dL]",
                title=f"{cohort}s ({len(names)}): {LABELS[c]}",
            )
            if dead:
                a.text(
                    0.98,
                    0.95,
                    f"{dead} run(s) diverged",
                    transform=a.transAxes,
                    ha="right",
                    va="top",
                    color="tab:red",
                    fontsize=8,
                )
            if i == 0 and j == 0:
                a.legend(fontsize=7, loc="upper left")
    _same_y(ax)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Beyond the thesis: blood glucose of every simulated patient over the day "
        f"(meals {params['meals']} h:g), per cohort and controller, with the 70-180 mg/dL band.",
    }


def _fig_agp(runs, patients, cohorts, params, path) -> dict:
    """Ambulatory-glucose-profile style: the median, 25-75 % and 5-95 % of the cohort's blood
    glucose at each time of day (the patients' samples pooled)."""
    fig, ax = plotting.grid(
        len(cohorts),
        len(CONTROLLERS),
        "Glucose percentiles per cohort (AGP style)",
        size=(13.0, 3.4 * len(cohorts) + 1.4),
    )
    for i, cohort in enumerate(cohorts):
        names = [p for p in patients if cohort_of(p) == cohort]
        for j, c in enumerate(CONTROLLERS):
            a = ax[i, j]
            _band(a)
            data = [runs[run_name(c, p)].data for p in names]
            ok = [d for d in data if d is not None]
            if ok:
                n = min(len(d["t"]) for d in ok)
                G = np.stack([d["BG"].values[:n] for d in ok])
                h = _hours(ok[0])[:n]
                q = np.percentile(G, [5, 25, 50, 75, 95], axis=0)
                a.fill_between(h, q[0], q[4], color=COLORS[c], alpha=0.15, lw=0, label="5-95 %")
                a.fill_between(h, q[1], q[3], color=COLORS[c], alpha=0.35, lw=0, label="25-75 %")
                a.plot(h, q[2], color=COLORS[c], lw=1.5, label="median")
            if len(ok) < len(data):
                a.text(
                    0.98,
                    0.95,
                    f"{len(data) - len(ok)} run(s) diverged",
                    transform=a.transAxes,
                    ha="right",
                    va="top",
                    color="tab:red",
                    fontsize=8,
                )
            a.set(
                xlabel="time of day [h]",
                ylabel="BG [mg/dL]",
                title=f"{cohort}s ({len(ok)}): {LABELS[c]}",
            )
            if ok and i == 0:
                a.legend(fontsize=7, loc="upper left")
    _same_y(ax)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Beyond the thesis: percentiles (5, 25, 50, 75, 95 %) of the cohort's blood "
        "glucose at each time of the day, per controller, with the 70-180 mg/dL band.",
    }


def _fig_tir(runs, patients, cohorts, path) -> dict:
    fig, ax = plotting.grid(
        len(cohorts),
        1,
        "Time in range 70-180 mg/dL per patient",
        size=(11.0, 3.2 * len(cohorts) + 1.4),
    )
    width = 0.8 / len(CONTROLLERS)
    for i, cohort in enumerate(cohorts):
        a = ax[i, 0]
        names = [p for p in patients if cohort_of(p) == cohort]
        x = np.arange(len(names))
        for j, c in enumerate(CONTROLLERS):
            v = [runs[run_name(c, p)].metrics.get("time_in_range_pct", math.nan) for p in names]
            a.bar(x + (j - 1) * width, v, width, color=COLORS[c], label=LABELS[c])
        a.set_xticks(x, [p.split("#")[1] for p in names])
        a.set(xlabel=f"{cohort} #", ylabel="TIR [%]", title=f"{cohort}s", ylim=(0, 105))
        a.legend(fontsize=7, loc="lower left", ncol=len(CONTROLLERS))
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Beyond the thesis: each patient's time in range 70-180 mg/dL under BB, the "
        "classic and the adaptive banach RHC (a missing bar: the run diverged).",
    }


EXPERIMENT = T1dmSimglucose()
