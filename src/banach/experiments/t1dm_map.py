"""Experiment ``t1dm-map`` — the T1DM robustness map: the virtual cohort's time in range over
(horizon length, tracking-cost scale A_1) of the insulin controller (thesis §2.2; beyond the
thesis: simglucose's UVa/Padova patients, issue 17).

The controller is the classic receding-horizon insulin controller of ``t1dm-simglucose``
(:func:`banach.simglucose.simglucose_rhc`; ``adaptive=true``: the adaptive one, at about the same
cost per day again — not part of the default map); its cost, in the thesis's notation (2.10)–(2.11),
is Σ|(G_N − G)/A_1|² + B·Σ|dose/A_2|² + |(G_N − G)_F/A_1|² with the dose the glucose fall the
step's insulin buys (CF per U). A_2 is held at its default (``A_2`` = 30 mg/dL), so A_1 alone
sets how much glucose error is worth how much insulin: a small A_1 doses hard for every mg/dL
off target, a large one lets glucose drift to save insulin. The other axis is the horizon length
(steps of the CGM's 3-min sample; the default 80 steps = 4 h, about the duration of insulin
action). Every point of the map is one patient's standard day (simglucose's meals 45, 70, 15,
80, 10 g at 7, 12, 16, 18, 23 h, the Dexcom CGM seeded with ``seed``, the Insulet pump) — the
library sweep target ``banach.simglucose:patient_day``, run by :func:`banach.sweep.run_sweep`
on worker processes (``spawn``, one per core; each compiles the controller once per horizon
length, the patients' numbers are data).

The cohort is the ten adolescents by default: at the default controller they are the cohort
with hypoglycaemia and time above range (the adults are at 98–100 % in range, a flat map);
``adults`` adds adults. Sizes: full mode 3 horizons (40, 80, 120 steps = 2, 4, 6 h) × 3 values
of A_1 (15, 30, 60 mg/dL) × 10 adolescents = 90 patient-days; quick mode the default and its
lower neighbour on each axis (40, 80 steps × 15, 30 mg/dL) × the first two adolescents × 12 h.
Their times: docs/performance-log.md, "The `t1dm-map` experiment".

Runs: ``map`` — the whole grid as one netCDF (per patient: dims horizon, A_1, patient; the
cohort's mean: dims horizon, A_1), its metrics the default and the best cell; and one run per
cell, ``horizon-80_A_1-30``, whose metrics are the cohort's means (and the worst patient's
minimum glucose). Figures: a heat map per metric (time in range, time below 70 mg/dL) with the
default cell marked and the best cell outlined. Claims (kind ``measured``): whether the default
cell lies within 1 percentage point of the best cell's time in range, whether the best cell
pays for its time in range with more time below 70 mg/dL, whether a steeper tracking term
(the smallest A_1) gives more time below 70 mg/dL than the flattest at the default horizon, and
the consensus hypoglycaemia targets (below 70 mg/dL < 4 %, below 54 mg/dL < 1 %) at the
default cell.
"""

from __future__ import annotations

import inspect
import math
import tempfile
import time

import numpy as np

from .. import plotting
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

TARGET = "banach.simglucose:patient_day"
#: the metrics of a patient's day the map keeps (the target's), and those of its cells
DAY_METRICS = (
    "time_in_range_pct",
    "time_below_70_pct",
    "time_below_54_pct",
    "time_above_180_pct",
    "mean_G",
    "min_G",
    "insulin_U_per_day",
    "fallbacks",
    "step_ms_median",
    "wall_s",
)
#: the figure's metrics: (metric, title, colour map, larger is better)
MAPPED = (
    ("time_in_range_pct", "time in range 70-180 mg/dL [%]", "viridis", True),
    ("time_below_70_pct", "time below 70 mg/dL [%]", "magma_r", False),
)
#: the international consensus targets (Battelino et al., Diabetes Care 2019) for time below
#: 70 and 54 mg/dL (%), set before any run
CONSENSUS_TBR70, CONSENSUS_TBR54 = 4.0, 1.0
#: "within a point": the default's time in range at most this below the best cell's (pp)
WITHIN = 1.0
#: quick mode's day (h): breakfast and lunch of the standard day
QUICK_HOURS = 12.0


def controller_defaults() -> tuple[int, float]:
    """(horizon, A_1) of :func:`banach.simglucose.simglucose_rhc`'s defaults: the cell the map
    marks."""
    from ..simglucose import simglucose_rhc

    sig = inspect.signature(simglucose_rhc).parameters
    return int(sig["horizon"].default), float(sig["glucose_scale"].default)


def _numbers(name: str, text: str, kind, low) -> list:
    try:
        values = [kind(s) for s in text.split(",") if s.strip()]
    except ValueError:
        values = []
    if not values or any(not (math.isfinite(v) and v >= low) for v in values):
        values = []
    if not values or len(set(values)) != len(values):
        what = "integers >= 1 (steps)" if kind is int else "numbers > 0 (mg/dL)"
        raise BadInput(
            f"parameter {name}={text!r}: must be distinct {what} separated by commas, "
            f"e.g. {'40,80,120' if kind is int else '15,30,60'}"
        )
    return sorted(values)


def axes(params: dict, quick: bool) -> tuple[list[int], list[float]]:
    """The map's horizons and A_1 values; quick: the default and its lower neighbour (the upper
    one where the default is the smallest) on each axis."""
    horizons = _numbers("horizons", params["horizons"], int, 1)
    scales = _numbers("A_1s", params["A_1s"], float, 1e-9)
    if not quick:
        return horizons, scales
    h0, a0 = controller_defaults()
    return _near(horizons, h0), _near(scales, a0)


def _near(values: list, default) -> list:
    if default not in values or len(values) < 2:
        return values[:2]
    i = values.index(default)
    return sorted([values[i], values[i - 1] if i > 0 else values[i + 1]])


def patients(params: dict, quick: bool) -> tuple[str, ...]:
    """The first ``adolescents`` adolescents and ``adults`` adults (quick: at most two of each)."""
    from ..simglucose import ADOLESCENTS, ADULTS

    n_ado, n_ad = params["adolescents"], params["adults"]
    if quick:
        n_ado, n_ad = min(n_ado, 2), min(n_ad, 2)
    return ADOLESCENTS[:n_ado] + ADULTS[:n_ad]


def cell_name(horizon: int, A_1: float) -> str:
    """The run of one cell: ``horizon-80_A_1-30``."""
    return f"horizon-{horizon}_A_1-{A_1:g}"


class T1dmMap(Experiment):
    name = "t1dm-map"
    thesis_section = "2.2"
    thesis_figures = ()
    summary = (
        "Beyond the thesis: the RHC insulin controller's cohort time in range and hypoglycaemia "
        "over (horizon length, tracking-cost scale A_1) on simglucose's virtual adolescents"
    )
    quick_note = (
        "a 2 × 2 map (the default and its lower neighbour on each axis: horizons 40, 80 steps, "
        "A_1 15, 30 mg/dL) on the first two adolescents (and adults), 12 h instead of 24"
    )
    typical_seconds = 380  # a default (docs/performance.md, "Experiment times")
    key_metrics = ()
    dt_param = None  # the step is the CGM's sample (3 min): see halve_dt
    decisions = (
        "simglucose: The controller (`simglucose_rhc`)",
        "simglucose: Worker processes and nested parallelism",
    )
    params = (
        Param(
            "horizons",
            "40,80,120",
            "steps",
            "horizon lengths, comma-separated (steps of the CGM's 3 min; the default 80 = 4 h)",
        ),
        Param(
            "A_1s",
            "15,30,60",
            "mg/dL",
            "tracking-cost scales A_1 of (2.10), comma-separated (the default 30)",
        ),
        Param(
            "A_2",
            30.0,
            "mg/dL",
            "the insulin term's scale A_2, held fixed (glucose fall whose dose costs 1)",
            low=0,
            low_inclusive=False,
        ),
        Param("adolescents", 10, "patients", "adolescent#001 … (quick: at most 2)", low=0, high=10),
        Param("adults", 0, "patients", "adult#001 … (quick: at most 2)", low=0, high=10),
        Param(
            "adaptive",
            False,
            "",
            "the adaptive RHC (the thesis's FPT tracker on the optimised trajectory) instead of "
            "the classic one, the same cost",
        ),
        Param("hours", 24.0, "h", "simulated time (quick: at most 12)", low=0, low_inclusive=False),
        Param("seed", 1, "", "seed of the Dexcom CGM's noise (fixed)", low=0, high=2**31 - 1),
    )

    def check(self, params) -> None:
        h, a = axes(params, False)
        h0, a0 = controller_defaults()
        if h0 not in h or a0 not in a:
            raise BadInput(
                f"parameters horizons={params['horizons']!r}, A_1s={params['A_1s']!r}: must "
                f"include the controller's defaults (horizon {h0}, A_1 {a0:g}): the map "
                "compares every cell with them"
            )
        if params["hours"] > 240:
            raise BadInput(f"parameter hours={params['hours']!r}: must be at most 240 (10 days)")
        if not patients(params, True):
            raise BadInput(
                f"parameters adolescents={params['adolescents']} and adults={params['adults']}: "
                "no patient to run (at least one of them must be >= 1)"
            )
        try:
            import simglucose  # noqa: F401
        except ImportError:
            from ..simglucose import EXTRA

            raise BadInput(
                f"experiment {self.name!r} needs simglucose, which is not installed: {EXTRA}"
            ) from None

    def halve_dt(self, params):
        """No Δt/2 check: the controller's step is the Dexcom CGM's fixed 3-min sample and the
        plant is simglucose's ODE under its own error-controlled solver (as t1dm-simglucose)."""
        raise BadInput(
            f"experiment {self.name!r} has no Δt/2 check: its step is the CGM's 3-min sample and "
            "simglucose integrates the patient with its own error-controlled solver"
        )

    def plan(self, params, quick: bool = False) -> list[str]:
        """The runs: ``map`` and one per cell."""
        h, a = axes(params, quick)
        return ["map"] + [cell_name(x, y) for x in h for y in a]

    def sweep(self, params: dict, quick: bool):
        """The :class:`banach.sweep.Sweep` of the map: axes horizon, A_1, patient (the patient
        fastest: a task is one patient's day)."""
        from ..sweep import Sweep

        from ..jobs import cpu_count

        h, a = axes(params, quick)
        hours = min(params["hours"], QUICK_HOURS) if quick else params["hours"]
        who = list(patients(params, quick))
        # a worker compiles the controller once per horizon it meets: with no more horizons than
        # workers, a task is a whole horizon's row (one compilation per worker); else one
        # patient-day per task (the days at the longest horizon cost most: balance first)
        row = len(a) * len(who)
        per_task = row if len(h) <= cpu_count() else 1
        return Sweep(
            target=TARGET,
            axes={"horizon": h, "A_1": a, "patient": who},
            fixed={
                "A_2": float(params["A_2"]),
                "hours": float(hours),
                "cgm_seed": int(params["seed"]),
                "adaptive": bool(params["adaptive"]),
            },
            metrics=DAY_METRICS,
            points_per_task=per_task,
        )

    # ------------------------------------------------------------------------------------
    def run(self, params, quick, progress):
        from ..jobs import cpu_count
        from ..sweep import run_sweep

        sweep = self.sweep(params, quick)
        n = sweep.n_tasks()
        workers = max(1, min(cpu_count(), n))
        days = sweep.n_points()
        progress.start(n, f"t1dm-map: {days} patient-days in {n} tasks ({workers} processes)")
        seen = [0]

        def advance(done, total, running, failed):
            if done > seen[0]:
                progress.advance(done - seen[0])
                seen[0] = done

        from ..cli import QUICK_XLA_FLAGS
        from ..jobs import run_speed_flags

        tic = time.perf_counter()
        # the workers compile for run speed (a day is hundreds of calls of one step; the quick
        # flags make it ≈ 3× slower); they start at the first tasks, inside run_sweep
        with (
            run_speed_flags(QUICK_XLA_FLAGS),
            tempfile.TemporaryDirectory(prefix="banach-t1dm-map-") as store,
        ):
            result = run_sweep(
                sweep, store, executor="processes", workers=workers, progress=advance
            )
        wall = time.perf_counter() - tic
        grid = map_dataset(result.table, sweep)
        runs = {"map": RunResult(metrics=map_metrics(grid), data=grid)} | cell_runs(grid)
        errors = grid["error"].values
        return ExperimentResult(
            runs=runs,
            extra={
                "wall_s": wall,
                "workers": workers,
                "days": days,
                "failed": int(np.sum(errors != "")),
                "days_wall_s": float(np.nansum(grid["wall_s"].values)),
            },
            run_s=wall,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        h0, a0 = controller_defaults()
        default = result.runs.get(cell_name(h0, a0))
        cells = {n: r for n, r in result.runs.items() if n != "map"}
        ok = {n: r for n, r in cells.items() if r.status == "ok"}

        def val(run, key):
            return math.nan if run is None else run.metrics.get(key, math.nan)

        dead = sorted(n for n, r in cells.items() if r.status != "ok")
        best = None
        if ok and not dead:
            best = max(sorted(ok), key=lambda n: val(ok[n], "time_in_range_pct"))
        d_tir = d_tbr = math.nan
        note_best = "could not be evaluated: " + (
            f"cell(s) {', '.join(dead)} had a failed patient-day" if dead else "no cell ran"
        )
        if best is not None and default is not None:
            d_tir = val(ok[best], "time_in_range_pct") - val(default, "time_in_range_pct")
            d_tbr = val(ok[best], "time_below_70_pct") - val(default, "time_below_70_pct")
            grid = result.runs["map"].data if "map" in result.runs else None
            n = "the" if grid is None else grid["patient"].size
            note_best = (
                f"cohort means over {n} patients; best cell {best}: TIR "
                f"{val(ok[best], 'time_in_range_pct'):.2f} %, "
                f"below 70 {val(ok[best], 'time_below_70_pct'):.2f} %; default "
                f"{cell_name(h0, a0)}: TIR {val(default, 'time_in_range_pct'):.2f} %, below 70 "
                f"{val(default, 'time_below_70_pct'):.2f} %; ties go to the first cell in name "
                "order"
            )
        # the steepest against the flattest tracking term at the default horizon
        scales = sorted(
            {float(n.split("_A_1-")[1]) for n in cells if n.startswith(f"horizon-{h0}_")}
        )
        steep = flat = None
        if len(scales) >= 2:
            steep = cells.get(cell_name(h0, scales[0]))
            flat = cells.get(cell_name(h0, scales[-1]))
        d_steep = math.nan
        note_steep = "could not be evaluated: fewer than two values of A_1"
        if steep is not None and flat is not None:
            if steep.status == "ok" and flat.status == "ok":
                d_steep = val(steep, "time_below_70_pct") - val(flat, "time_below_70_pct")
                note_steep = (
                    f"horizon {h0}: A_1 = {scales[0]:g} mg/dL below 70 "
                    f"{val(steep, 'time_below_70_pct'):.2f} %, TIR "
                    f"{val(steep, 'time_in_range_pct'):.2f} %; A_1 = {scales[-1]:g} mg/dL below "
                    f"70 {val(flat, 'time_below_70_pct'):.2f} %, TIR "
                    f"{val(flat, 'time_in_range_pct'):.2f} %"
                )
            else:
                note_steep = "could not be evaluated: a patient-day of those cells failed"
        dflt_ok = default is not None and default.status == "ok"
        note_dflt = (
            f"cell {cell_name(h0, a0)}, cohort means; consensus targets (Battelino et al., "
            "Diabetes Care 2019), set before any run"
            if dflt_ok
            else "could not be evaluated: the default cell had a failed patient-day"
        )
        ref = "§2.2, (2.10)–(2.11) (beyond the thesis: simglucose's UVa/Padova patients)"
        says = "the RHC keeps blood glucose in range with no hypoglycaemia (§2.2.1)"
        tbr70 = val(default, "time_below_70_pct") if dflt_ok else math.nan
        tbr54 = val(default, "time_below_54_pct") if dflt_ok else math.nan
        return [
            claim(
                "default-within-1-of-best-tir",
                f"the default controller (horizon {h0} steps, A_1 = {a0:g} mg/dL) lies within "
                f"{WITHIN:g} percentage point of the map's best cohort-mean time in range "
                "70-180 mg/dL; measured: best − default [percentage points]",
                ref,
                says,
                d_tir,
                "<=",
                WITHIN,
                note=note_best,
                kind="measured",
            ),
            claim(
                "best-tir-cell-no-more-hypo",
                "the cell with the best cohort-mean time in range has no more time below 70 mg/dL "
                "than the default; measured: best cell − default [percentage points]",
                ref,
                says,
                d_tbr,
                "<=",
                0.0,
                note=note_best,
                kind="measured",
            ),
            claim(
                "steeper-tracking-more-hypo",
                "at the default horizon, the steepest tracking term (the smallest A_1) gives at "
                "least as much time below 70 mg/dL as the flattest (the largest A_1); measured: "
                "smallest − largest A_1 [percentage points]",
                "§2.2, (2.10) (the tracking term's scale A_1)",
                "the weights of the cost terms set the trade-off between tracking and the "
                "control effort",
                d_steep,
                ">=",
                0.0,
                note=note_steep,
                kind="measured",
            ),
            claim(
                "default-tbr70-below-consensus",
                f"the default cell's cohort-mean time below 70 mg/dL is below the consensus "
                f"target of {CONSENSUS_TBR70:g} %; measured: time below 70 mg/dL [%]",
                ref,
                says,
                tbr70,
                "<",
                CONSENSUS_TBR70,
                note=note_dflt,
                kind="measured",
            ),
            claim(
                "default-tbr54-below-consensus",
                f"the default cell's cohort-mean time below 54 mg/dL is below the consensus "
                f"target of {CONSENSUS_TBR54:g} %; measured: time below 54 mg/dL [%]",
                ref,
                says,
                tbr54,
                "<",
                CONSENSUS_TBR54,
                note=note_dflt,
                kind="measured",
            ),
        ]

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        grid = result.runs["map"].data if "map" in result.runs else None
        if grid is None:
            return []
        return [
            _fig_map(grid, key, title, cmap, better, outdir / f"map_{key}.png")
            for key, title, cmap, better in MAPPED
        ]


# ------------------------------------------------------------------------------------ the grid
_UNITS = {
    "time_in_range_pct": "%",
    "time_below_70_pct": "%",
    "time_below_54_pct": "%",
    "time_above_180_pct": "%",
    "mean_G": "mg/dL",
    "min_G": "mg/dL",
    "insulin_U_per_day": "U/day",
    "fallbacks": "1",
    "step_ms_median": "ms",
    "wall_s": "s",
}


def map_dataset(table, sweep):
    """The sweep's tidy table as the map: per patient ``<metric>`` (horizon, A_1, patient) and
    ``error`` ('' where the day ran), the cohort's mean ``cohort_<metric>`` (horizon, A_1; NaN
    where a patient's day failed: its mean is unknown, not better) and worst minimum glucose
    ``cohort_min_G``."""
    import xarray as xr

    h = [int(v) for v in sweep.axes["horizon"].points()]
    a = [float(v) for v in sweep.axes["A_1"].points()]
    pts = [str(v) for v in sweep.axes["patient"].points()]
    shape = (len(h), len(a), len(pts))
    rows = {
        (int(r.horizon), float(r.A_1), str(r.patient)): r for r in table.itertuples(index=False)
    }
    data = {}
    for m in DAY_METRICS:
        v = np.full(shape, np.nan)
        for i, x in enumerate(h):
            for j, y in enumerate(a):
                for k, p in enumerate(pts):
                    r = rows.get((x, y, p))
                    v[i, j, k] = np.nan if r is None else float(getattr(r, m))
        data[m] = (("horizon", "A_1", "patient"), v, {"units": _UNITS[m]})
    err = np.full(shape, "", dtype=object)
    for i, x in enumerate(h):
        for j, y in enumerate(a):
            for k, p in enumerate(pts):
                r = rows.get((x, y, p))
                e = "missing" if r is None else getattr(r, "error", None)
                err[i, j, k] = "" if e is None or (isinstance(e, float) and math.isnan(e)) else e
    data["error"] = (("horizon", "A_1", "patient"), err.astype(str), {"units": "1"})
    failed = err != ""
    for m in DAY_METRICS:
        v = np.where(failed, np.nan, data[m][1])
        mean = np.where(failed.any(axis=2), np.nan, np.nanmean(np.where(failed, 0.0, v), axis=2))
        data[f"cohort_{m}"] = (("horizon", "A_1"), mean, {"units": _UNITS[m]})
    worst = np.where(
        failed.any(axis=2), np.nan, np.min(np.where(failed, np.inf, data["min_G"][1]), axis=2)
    )
    data["cohort_worst_min_G"] = (("horizon", "A_1"), worst, {"units": "mg/dL"})
    return xr.Dataset(
        data,
        coords={
            "horizon": ("horizon", np.asarray(h), {"units": "steps of 3 min"}),
            "A_1": ("A_1", np.asarray(a), {"units": "mg/dL"}),
            "patient": ("patient", np.asarray(pts), {"units": "1"}),
        },
        attrs={"sweep_target": TARGET},
    )


def cell_runs(grid) -> dict:
    """One run per cell of the map: the cohort means as metrics; a cell with a failed
    patient-day is diverged, ``diverged_at`` naming the patients and the first one's error."""
    runs = {}
    for h in grid["horizon"].values.tolist():
        for a in grid["A_1"].values.tolist():
            cell = grid.sel(horizon=h, A_1=a)
            bad = [(str(p), str(e)) for p, e in zip(cell["patient"].values, cell["error"].values)]
            bad = [(p, e) for p, e in bad if e]
            where = {"patients": [p for p, _ in bad], "reason": bad[0][1]} if bad else None
            runs[cell_name(h, a)] = RunResult(
                status="diverged" if bad else "ok", diverged_at=where, metrics=_cell_metrics(cell)
            )
    return runs


def _cell_metrics(cell) -> dict:
    out = {m: float(cell[f"cohort_{m}"]) for m in DAY_METRICS}
    out["worst_min_G"] = float(cell["cohort_worst_min_G"])
    out["patients"] = float(cell["patient"].size)
    return out


def map_metrics(grid) -> dict:
    """The default and the best cell (cohort means) as the ``map`` run's metrics."""
    h0, a0 = controller_defaults()
    tir = grid["cohort_time_in_range_pct"].values
    out = {}
    if (h0 in grid["horizon"].values) and (a0 in grid["A_1"].values):
        d = grid.sel(horizon=h0, A_1=a0)
        for m in ("time_in_range_pct", "time_below_70_pct", "time_below_54_pct"):
            out[f"default_{m}"] = float(d[f"cohort_{m}"])
    if np.isfinite(tir).any():
        i, j = np.unravel_index(np.nanargmax(tir), tir.shape)
        out["best_horizon"] = float(grid["horizon"].values[i])
        out["best_A_1"] = float(grid["A_1"].values[j])
        for m in ("time_in_range_pct", "time_below_70_pct", "time_below_54_pct"):
            out[f"best_{m}"] = float(grid[f"cohort_{m}"].values[i, j])
    out["days"] = float(grid["error"].size)
    out["failed_days"] = float(np.sum(grid["error"].values != ""))
    return out


def _fig_map(grid, key, title, cmap, better, path) -> dict:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    h0, a0 = controller_defaults()
    v = grid[f"cohort_{key}"].values
    hs, As = grid["horizon"].values, grid["A_1"].values
    n = grid["patient"].size
    fig, ax = plotting.grid(1, 1, f"Cohort mean {title} ({n} patients)", size=(7.5, 5.6))
    a = ax[0, 0]
    finite = v[np.isfinite(v)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi - lo < 1.0:  # a flat map: a range of one point around it, not noise stretched
        lo, hi = (lo + hi) / 2 - 0.5, (lo + hi) / 2 + 0.5
    mesh = a.pcolormesh(
        np.arange(As.size), np.arange(hs.size), v, cmap=cmap, vmin=lo, vmax=hi, shading="nearest"
    )
    for i in range(hs.size):
        for j in range(As.size):
            text = "failed" if not np.isfinite(v[i, j]) else f"{v[i, j]:.1f}"
            a.text(
                j, i, text, ha="center", va="center", fontsize=9, color="w", path_effects=_outline()
            )
    if np.isfinite(v).any():
        best = np.nanargmax(v) if better else np.nanargmin(v)
        bi, bj = np.unravel_index(best, v.shape)
        a.add_patch(Rectangle((bj - 0.5, bi - 0.5), 1, 1, fill=False, ec="c", lw=2.5))
    if h0 in hs and a0 in As:
        di, dj = int(np.flatnonzero(hs == h0)[0]), int(np.flatnonzero(As == a0)[0])
        a.plot(dj, di - 0.32, marker="*", ms=13, color="r", mec="w")
    a.set_xticks(np.arange(As.size), [f"{x:g}" for x in As])
    a.set_yticks(np.arange(hs.size), [f"{x:d} ({x * 3 / 60:g} h)" for x in hs])
    a.set(xlabel="tracking-cost scale A_1 [mg/dL]", ylabel="horizon [steps of 3 min]")
    fig.colorbar(mesh, ax=a, label=title)
    handles = [
        Line2D([], [], marker="*", ms=11, color="r", mec="w", ls="", label="default controller"),
        Line2D([], [], color="c", lw=2.5, label="best cell"),
    ]
    a.legend(handles=handles, fontsize=8, loc="upper right", framealpha=0.8)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": f"Beyond the thesis: the cohort's mean {title} over the horizon length and "
        "the tracking-cost scale A_1 of (2.10) (the insulin term's scale A_2 fixed), one "
        "simglucose day per patient and cell; the red star marks simglucose_rhc's defaults, "
        "the cyan square the best cell.",
    }


def _outline():
    import matplotlib.patheffects as pe

    return [pe.withStroke(linewidth=2, foreground="k")]


EXPERIMENT = T1dmMap()
