"""Experiment ``rfpt-map`` — the RFPT's convergence region, measured and predicted (thesis §2.3,
Table 2.3; beyond the thesis: the map it did not draw).

Tar's RFPT (``banach.fpt.RFPT``) drives the first-order LTI plant ẋ = −c x + d u (2.13) along
x_N = a·sin(ω t), with a P-type tracking law and a model whose gain is d̂ = ``model_error``·d.
Every point of a grid over (A_c, K_c) and the model-error factor is one closed loop
(``banach.sweep:rfpt_lti_tracking``, run by :func:`banach.sweep.run_sweep` as a batched target:
one ``vmap`` of ``simulate_tracking`` per task). Measured per loop: divergence, and the RMS of
the fixed point's residual ẋ_real − ẋ_des over the last quarter of the run ("converged": not
diverged and that residual ≤ ``residual_tol``).

Two predictions from the deformation's derivative, made from the parameters and the nominal
alone (no simulation):

- **Contraction** (Banach's theorem as §2.3 uses it): with the model's inverse
  u = (r + c x)/d̂ the plant realises ẋ = −c x + (d/d̂)(r + c x), so ∂ẋ_real/∂r_def = 1/model_error
  and the RFPT's derivative at its fixed point is G' = 1 + B_c·A_c·(r* + K_c)/model_error
  (:func:`banach.fpt.rfpt_contraction_factor`), r* = model_error·(ẋ_N + c x_N) − c x_N the
  deformed value that realises the nominal. ``contraction`` = max |G'| over the nominal; the
  iteration is locally convergent where it is < 1.
- **Moving target** (Chapter 6: one step of Banach's iteration per control step — is it fast
  enough to keep pace?): linearised, the residual h_n = ẋ_real,n−1 − ẋ_des,n that the
  deformation sees obeys h_{n+1} = G'·h_n + δ_n with δ_n = −Δẋ_des,n + b_n per step
  (b_n = (1/model_error − 1)·c·Δx_n, the model error's drift), so the recorded residual
  ẋ_real,n − ẋ_des,n = h_{n+1} + Δẋ_des,n settles not at 0 but at the lag
  (b_n − G'·Δẋ_des,n)/(1 − G') (its RMS over the last quarter, on the nominal), after the
  transient |G'|^n·|h_0| from the first step's residual h_0 = (1/model_error − 1)(ẋ_N + c x_N)(0).
  ``predicted_residual`` = lag + the transient left when the last quarter begins; predicted
  converged: contraction < 1 and predicted_residual ≤ ``residual_tol``.

The claims count the loops where each prediction and the simulation agree
(docs/decisions.md, "rfpt-map").
"""

from __future__ import annotations

import math
import tempfile
import time

import numpy as np
import xarray as xr

from .. import plotting
from ..fpt import rfpt_contraction_factor
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

TARGET = "banach.sweep:rfpt_lti_tracking"
#: the agreement a prediction must reach over the map (19 loops in 20)
AGREEMENT = 0.95
#: the largest fraction of loops with a repulsive fixed point (contraction >= 1) that may converge
EXPANDING_CONVERGED = 0.01
#: outcome classes of the map figure
OUTCOMES = ("converged", "bounded, not converged", "diverged")


def _model_errors(text: str) -> list[float]:
    try:
        values = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        values = []
    if not values or any(not (np.isfinite(v) and v > 0) for v in values):
        values = []
    if not values or len(set(values)) != len(values):
        raise BadInput(
            f"parameter model_errors={text!r}: must be distinct positive numbers (d̂/d) "
            "separated by commas, e.g. '0.5,0.8,1,1.25,2'"
        )
    return sorted(values)


def run_name(model_error: float) -> str:
    """The run of one model-error factor: ``model-error-0.8``."""
    return f"model-error-{model_error:g}"


def nominal(p: dict):
    """(x_N, ẋ_N) on the loop's grid: x_N at steps 0…T, ẋ_N its forward differences (T,)."""
    steps = int(round(p["duration"] / p["dt"]))
    t = p["dt"] * np.arange(steps + 1)
    x = p["amp"] * np.sin(p["omega"] * t)
    return x, np.diff(x) / p["dt"]


def predict(p: dict, model_error: float, A_c, K_c) -> dict:
    """The two predictions of the module docstring for one model-error factor, on arrays of
    A_c and K_c (broadcast together): ``G`` (the signed G' of largest modulus over the nominal),
    ``contraction`` (its modulus), ``lag`` and ``transient`` (m/s), ``predicted_residual``
    (m/s), ``predicted_contractive`` and ``predicted_converged`` (bool)."""
    if not (
        isinstance(model_error, (int, float)) and math.isfinite(model_error) and model_error > 0
    ):
        raise ValueError(f"predict: model_error={model_error!r}: must be a finite number > 0 (d̂/d)")
    A_c, K_c = np.broadcast_arrays(np.asarray(A_c, float), np.asarray(K_c, float))
    for name, v in (("A_c", A_c), ("K_c", K_c)):
        if not np.all(np.isfinite(v) & (v > 0)):
            raise ValueError(f"predict: {name}={v!r}: must be finite numbers > 0")
    x, xd = nominal(p)
    c, me = p["c"], model_error
    steps = xd.shape[0]
    late = steps - steps // 4  # as rfpt_lti_tracking's late window
    r_star = me * (xd + c * x[:-1]) - c * x[:-1]
    # G' is affine in r*: its extremes over the nominal are at the extremes of r*
    ends = [
        rfpt_contraction_factor(K_c, p["B_c"], A_c, 1.0 / me, r)
        for r in (r_star.min(), r_star.max())
    ]
    G = np.where(np.abs(ends[0]) >= np.abs(ends[1]), ends[0], ends[1])
    contraction = np.abs(G)
    # per step n of the late window: Δẋ_des,n = ẋ_N,n+1 − ẋ_N,n and the model error's drift
    # b_n = (1/model_error − 1)·c·(x_N,n − x_N,n−1)
    step_des = np.diff(xd)[late:]
    drift = (1.0 / me - 1.0) * c * np.diff(x)[late - 1 : steps - 2]
    h0 = abs((1.0 / me - 1.0) * (xd[0] + c * x[0]))
    contractive = contraction < 1
    with np.errstate(divide="ignore", over="ignore", invalid="ignore", under="ignore"):
        # the recorded residual ẋ_real,n − ẋ_des,n = h_{n+1} + Δẋ_des,n settles at
        # (drift − G'·Δẋ_des)/(1 − G'): its RMS over the late window, from three moments
        mb, mbd, md = (float(np.mean(v)) for v in (drift**2, drift * step_des, step_des**2))
        square = np.maximum(mb - 2 * G * mbd + G**2 * md, 0.0)
        lag = np.where(G < 1, np.sqrt(square) / np.where(G < 1, 1 - G, 1.0), np.inf)
        transient = np.where(contractive, np.power(contraction, late) * h0, np.inf)
    residual = lag + transient
    return {
        "G": G,
        "contraction": contraction,
        "lag": lag,
        "transient": transient,
        "predicted_residual": residual,
        "predicted_contractive": contractive,
        "predicted_converged": contractive & (residual <= p["residual_tol"]),
    }


#: units of the map's variables (every variable of a run's dataset has one)
UNITS = {
    "rms_error": "m",
    "late_residual": "m/s",
    "late_error": "m",
    "diverged": "1",
    "diverged_at": "s",
    "converged": "1",
    "contraction": "1",
    "G": "1",
    "lag": "m/s",
    "transient": "m/s",
    "predicted_residual": "m/s",
    "predicted_contractive": "1",
    "predicted_converged": "1",
}


class RfptMap(Experiment):
    name = "rfpt-map"
    thesis_section = "2.3"
    thesis_figures = ()
    summary = (
        "RFPT convergence region over (A_c, K_c) and the model error: >= 10^4 closed loops, "
        "measured vs the contraction predicted from the FPT's derivative"
    )
    quick_note = "12 x 12 values of (A_c, K_c) per model error instead of 40 x 40 (x 1/11)"
    typical_seconds = 10  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("agreement_contraction", "agreement_moving_target", "converged_fraction")
    decisions = ("rfpt-map: the closed loops, the predictions and the claims",)
    params = (
        Param("dt", 1e-3, "s", "time step (Euler)", low=0, low_inclusive=False, high=0.01),
        Param("duration", 2.0, "s", "simulated time per loop", low=0.01, high=100),
        Param("Lambda", 6.0, "1/s", "P-type tracking-law rate Λ", low=0, low_inclusive=False),
        Param("c", 2.0, "1/s", "plant c (thesis §2.3.1: c_E = 2)", low=0),
        Param("d", 5.0, "m/(s·N)", "plant d (thesis §2.3.1: d_E = 5)", low=0, low_inclusive=False),
        Param("amp", 0.5, "m", "nominal amplitude a", low=0, low_inclusive=False),
        Param("omega", 2.0, "rad/s", "nominal angular frequency ω", low=0, low_inclusive=False),
        Param("B_c", -1.0, "", "RFPT sign (Table 2.3)", choices=(-1.0, 1.0)),
        Param("A_c_low", 1e-6, "s/m", "smallest A_c", low=0, low_inclusive=False),
        Param("A_c_high", 1e-1, "s/m", "largest A_c", low=0, low_inclusive=False),
        Param("n_A", 40, "", "A_c values, log-spaced (quick: 12)", low=2, high=1000),
        Param("K_c_low", 1e1, "m/s", "smallest K_c", low=0, low_inclusive=False),
        Param("K_c_high", 1e5, "m/s", "largest K_c", low=0, low_inclusive=False),
        Param("n_K", 40, "", "K_c values, log-spaced (quick: 12)", low=2, high=1000),
        Param(
            "model_errors",
            "0.5,0.67,0.8,1,1.25,1.5,2",
            "",
            "model-error factors d̂/d, comma-separated",
        ),
        Param(
            "residual_tol",
            0.05,
            "m/s",
            "converged: late RMS of ẋ_real − ẋ_des at most this (5 % of a·ω)",
            low=0,
            low_inclusive=False,
        ),
        Param("max_error", 10.0, "m", "|x − x_N| above it: diverged", low=0, low_inclusive=False),
        Param(
            "points_per_task",
            400,
            "",
            "closed loops per sweep task (one vmap call)",
            low=1,
            high=100_000,
        ),
    )

    def check(self, params):
        _model_errors(params["model_errors"])
        for key in ("A_c", "K_c"):
            lo, hi = params[f"{key}_low"], params[f"{key}_high"]
            if not lo < hi:
                raise BadInput(
                    f"parameter {key}_high={hi!r}: must exceed {key}_low={lo!r} (a range)"
                )
        if round(params["duration"] / params["dt"]) < 8:
            raise BadInput(
                f"parameter duration={params['duration']!r}: must be at least 8 steps "
                f"dt = {params['dt']!r}"
            )

    # ------------------------------------------------------------------------------------
    def sweep(self, params: dict, quick: bool):
        """The :class:`banach.sweep.Sweep` of the map (axes model_error, K_c, A_c)."""
        from ..sweep import Range, Sweep

        p = params
        n_A, n_K = (12, 12) if quick else (p["n_A"], p["n_K"])
        fixed = {
            k: float(p[k]) for k in ("dt", "duration", "Lambda", "c", "d", "amp", "omega", "B_c")
        }
        return Sweep(
            target=TARGET,
            axes={
                "model_error": _model_errors(p["model_errors"]),
                "K_c": Range(p["K_c_low"], p["K_c_high"], n_K, log=True),
                "A_c": Range(p["A_c_low"], p["A_c_high"], n_A, log=True),
            },
            fixed={**fixed, "max_error": float(p["max_error"]), "x0": 0.0},
            metrics=("rms_error", "diverged", "diverged_at", "late_residual", "late_error"),
            points_per_task=int(p["points_per_task"]),
        )

    def plan(self, params: dict) -> list[str]:
        """The runs: one per model-error factor."""
        return [run_name(me) for me in _model_errors(params["model_errors"])]

    def run(self, params, quick, progress):
        from ..sweep import run_sweep

        sweep = self.sweep(params, quick)
        n_tasks = sweep.n_tasks()
        progress.start(n_tasks, f"rfpt-map: {sweep.n_points()} closed loops")
        seen = [0]

        def advance(done, total, running, failed):
            if done > seen[0]:
                progress.advance(done - seen[0])
                seen[0] = done

        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="banach-rfpt-map-") as store:
            result = run_sweep(sweep, store, progress=advance)
        wall = time.perf_counter() - t0
        if result.failed:
            first = result.table["error"].dropna().iloc[0]
            raise RuntimeError(f"rfpt-map: {result.failed} closed loops failed (first: {first})")
        ds = result.dataset
        runs = {}
        for me in ds["model_error"].values.tolist():
            runs[run_name(me)] = _run(params, ds.sel(model_error=me), me)
        return ExperimentResult(
            runs=runs,
            extra={"loops": sweep.n_points(), "wall_s": wall},
            run_s=wall,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        runs = [result.runs[n] for n in self.plan(params)]

        def total(key):
            return float(sum(r.metrics[key] for r in runs))

        n = total("loops")
        expanding = total("expanding")

        def share(count, of):
            return count / of if of > 0 else None

        ref = "§2.3 (Banach's fixed point theorem, (2.12)); Table 2.3 (K_c, B_c, A_c)"
        says = "the sequence created by the contractive map ... converges to the unique fixed point"
        tol = params["residual_tol"]
        measured_note = (
            f"{n:.0f} closed loops over (A_c, K_c) and {len(runs)} model-error factors; "
            f"converged: not diverged and late RMS(ẋ_real − ẋ_des) <= {tol:g} m/s"
        )
        return [
            claim(
                "contraction-predicts-divergence",
                "where the RFPT's derivative predicts a contraction (max |G'| < 1 over the "
                "nominal) the closed loop does not diverge, and where it does not, the loop "
                f"diverges, in at least {AGREEMENT:.0%} of the loops; measured: the fraction "
                "that agrees",
                ref,
                says,
                share(total("agree_bounded"), n),
                ">=",
                AGREEMENT,
                note=measured_note,
                kind="measured",
            ),
            claim(
                "contraction-predicts-convergence",
                "the contraction criterion alone (max |G'| < 1) predicts which loops converge to "
                f"the tolerance within the run, in at least {AGREEMENT:.0%} of the loops; "
                "measured: the fraction that agrees",
                ref,
                says,
                share(total("agree_contraction"), n),
                ">=",
                AGREEMENT,
                note=measured_note
                + "; Banach's theorem is asymptotic: where |G'| is just below 1 the loop "
                "adapts too slowly to keep pace with the moving target (Chapter 6's question)",
                kind="measured",
            ),
            claim(
                "moving-target-predicts-convergence",
                "the linearised moving-target prediction (contraction, and the lag "
                "(b − G'·Δẋ_des)/(1 − G') plus the transient |G'|^n·|h_0| within the "
                "tolerance) predicts "
                f"which loops converge, in at least {AGREEMENT:.0%} of the loops; measured: the "
                "fraction that agrees",
                "Chapter 6 (one step of Banach's iteration per control step)",
                "is the convergence of this method fast enough for keeping pace with the "
                "dynamics ...? Such a question cannot be generally answered, and abundant "
                "simulation studies have to be executed",
                share(total("agree_moving_target"), n),
                ">=",
                AGREEMENT,
                note=measured_note,
                kind="measured",
            ),
            claim(
                "repulsive-fixed-point-never-converges",
                "of the loops whose fixed point is repulsive (max |G'| >= 1) at most "
                f"{EXPANDING_CONVERGED:.0%} converge; measured: the fraction that converged",
                ref,
                says,
                share(total("expanding_converged"), expanding),
                "<=",
                EXPANDING_CONVERGED,
                note=f"{expanding:.0f} loops with max |G'| >= 1",
                kind="check",
            ),
        ]

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        names = self.plan(params)
        data = [(n, result.runs[n].data) for n in names if result.runs[n].data is not None]
        if not data:
            return []
        return [
            _fig_map(data, params, outdir / "convergence_map.png"),
            _fig_residual(data, params, outdir / "residual_prediction.png"),
        ]


def _run(p: dict, ds: xr.Dataset, model_error: float) -> RunResult:
    """One model error's map: the measured metrics, the predictions, their agreement."""
    A, K = np.meshgrid(ds["A_c"].values, ds["K_c"].values)  # (K_c, A_c), as the sweep's order
    pred = predict(p, model_error, A, K)
    diverged = ds["diverged"].values == 1.0
    residual = ds["late_residual"].values
    converged = ~diverged & (residual <= p["residual_tol"])  # NaN (diverged) compares False
    contractive = pred["predicted_contractive"]
    expanding = ~contractive
    metrics = {
        "loops": float(diverged.size),
        "diverged_fraction": float(diverged.mean()),
        "converged_fraction": float(converged.mean()),
        "predicted_contractive_fraction": float(contractive.mean()),
        "agreement_bounded": float(np.mean(contractive == ~diverged)),
        "agreement_contraction": float(np.mean(contractive == converged)),
        "agreement_moving_target": float(np.mean(pred["predicted_converged"] == converged)),
        "agree_bounded": float(np.sum(contractive == ~diverged)),
        "agree_contraction": float(np.sum(contractive == converged)),
        "agree_moving_target": float(np.sum(pred["predicted_converged"] == converged)),
        "expanding": float(expanding.sum()),
        "expanding_converged": float(np.sum(expanding & converged)),
    }
    dims = ("K_c", "A_c")
    out = {}
    for k in ("rms_error", "late_residual", "late_error", "diverged", "diverged_at"):
        out[k] = (dims, ds[k].values, {"units": UNITS[k]})
    out["converged"] = (dims, converged.astype(np.int8), {"units": "1"})
    for k, v in pred.items():
        v = v.astype(np.int8) if v.dtype == bool else np.where(np.isfinite(v), v, np.nan)
        out[k] = (dims, v, {"units": UNITS[k]})
    data = xr.Dataset(
        out,
        coords={
            "K_c": ("K_c", ds["K_c"].values, {"units": "m/s"}),
            "A_c": ("A_c", ds["A_c"].values, {"units": "s/m"}),
        },
        attrs={"model_error": float(model_error)},
    )
    status = "ok"  # divergent loops are the map's data, not a failure of the run
    return RunResult(status=status, metrics=metrics, data=data)


def _outcome(ds: xr.Dataset) -> np.ndarray:
    return np.where(ds["diverged"].values == 1.0, 2, np.where(ds["converged"].values == 1, 0, 1))


def _fig_map(data, params, path):
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cols = 4
    rows = -(-(len(data) + 1) // cols)
    fig, ax = plotting.grid(
        rows,
        cols,
        "RFPT convergence map: measured outcome, predicted boundaries",
        size=(13.0, 3.3 * rows + 1.0),
        margins={"wspace": 0.9, "hspace": 0.8},
    )
    colors = ["#4c9f50", "#f2c14e", "#c0392b"]
    cmap = ListedColormap(colors)
    for i, (name, ds) in enumerate(data):
        a = ax.flat[i]
        la, lk = np.log10(ds["A_c"].values), np.log10(ds["K_c"].values)
        a.pcolormesh(la, lk, _outcome(ds), cmap=cmap, vmin=-0.5, vmax=2.5, shading="nearest")
        a.contour(la, lk, ds["contraction"].values, levels=[1.0], colors="k", linewidths=1.4)
        a.contour(
            la,
            lk,
            ds["predicted_converged"].values.astype(float),
            levels=[0.5],
            colors="k",
            linewidths=1.2,
            linestyles="--",
        )
        miss = ds["predicted_converged"].values != ds["converged"].values
        A, K = np.meshgrid(la, lk)
        a.plot(A[miss], K[miss], "x", color="k", ms=3, mew=0.7)
        me = ds.attrs["model_error"]
        agree = float(np.mean(~miss))
        a.set(
            xlabel="log10 A_c [s/m]",
            ylabel="log10 K_c [m/s]",
            title=f"d̂/d = {me:g}: moving-target agreement {agree:.1%}",
        )
        a.title.set_fontsize(9)
    legend_ax = ax.flat[len(data)]
    legend_ax.axis("off")
    handles = [Patch(color=c, label=o) for c, o in zip(colors, OUTCOMES)]
    handles += [
        Line2D([], [], color="k", lw=1.4, label="max |G'| = 1 (contraction boundary)"),
        Line2D([], [], color="k", lw=1.2, ls="--", label="moving-target prediction boundary"),
        Line2D([], [], color="k", ls="", marker="x", ms=4, label="prediction and loop disagree"),
    ]
    legend_ax.legend(handles=handles, loc="center", fontsize=8, frameon=False)
    for a in ax.flat[len(data) + 1 :]:
        a.axis("off")
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Measured outcome of every closed loop over (A_c, K_c), one panel per "
        "model-error factor d̂/d (green: converged to "
        f"{params['residual_tol']:g} m/s; yellow: bounded, not converged; red: diverged); solid: "
        "the contraction boundary max |G'| = 1 predicted from the RFPT's derivative; dashed: "
        "the boundary of the moving-target prediction; x: loops where that prediction and the "
        "simulation disagree (beyond the thesis).",
    }


def _fig_residual(data, params, path):
    fig, ax = plotting.grid(1, 1, "Late residual: simulated vs predicted", size=(7.0, 5.5))
    a = ax[0, 0]
    tol = params["residual_tol"]
    cmap = plotting.plt.get_cmap("viridis")
    lo, hi = np.inf, 0.0
    n_div = 0
    for i, (name, ds) in enumerate(data):
        ok = ds["diverged"].values == 0.0
        n_div += int((~ok).sum())
        pr = ds["predicted_residual"].values[ok]
        me = ds["late_residual"].values[ok]
        keep = np.isfinite(pr) & np.isfinite(me) & (pr > 0) & (me > 0)
        if keep.any():
            lo, hi = (
                min(lo, pr[keep].min(), me[keep].min()),
                max(hi, pr[keep].max(), me[keep].max()),
            )
        a.loglog(
            pr[keep],
            me[keep],
            ".",
            ms=2,
            color=cmap(i / max(len(data) - 1, 1)),
            label=f"d̂/d = {ds.attrs['model_error']:g}",
        )
    if hi > 0 and np.isfinite(lo):
        a.plot([lo, hi], [lo, hi], color="0.3", lw=1, label="simulated = predicted")
    a.axhline(tol, color="k", ls=":", lw=1, label=f"tolerance {tol:g} m/s")
    a.axvline(tol, color="k", ls=":", lw=1)
    a.set(
        xlabel="predicted lag + transient [m/s]",
        ylabel="simulated late RMS(ẋ_real − ẋ_des) [m/s]",
        title=f"loops that did not diverge ({n_div} diverged, not shown)",
    )
    a.legend(fontsize=7, markerscale=4, loc="upper left")
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "The fixed point's late residual of every loop that did not diverge against "
        "the linearised moving-target prediction (the lag (b − G'·Δẋ_des)/(1 − G') plus the "
        "transient left); "
        "points in the lower-left quadrant of the dotted lines converged and were predicted to "
        "(beyond the thesis).",
    }


EXPERIMENT = RfptMap()
