"""Experiment ``rfpt-tune`` — tuning the RFPT loop by gradient through the closed loop (beyond
the thesis: issue 17, part 3; the thesis's parameters are those of §2.3.1, Table 2.3).

The closed loop is rfpt-map's (Tar's RFPT, ``banach.fpt.RFPT``, a P-type tracking law and the
approximate inverse of the LTI plant ẋ = −c x + d u (2.13)), run by :mod:`banach.tune` over a
*training* set of scenarios — model errors (ĉ/c, d̂/d) and references x_N = a·sin(2π f t),
drawn by :func:`banach.tune.sample_scenarios` — and scored on a *held-out* set drawn with
another seed. The tuned parameters are A_c (the RFPT gain) and Λ (the tracking law's rate), as
log values in the boxes ``A_c_low..A_c_high`` and ``Lambda_low..Lambda_high``; K_c = 1e4 and
B_c = −1 stay at Table 2.3's values (only the product A_c·(r + K_c) enters the RFPT's
contraction, so K_c is redundant with A_c). The metric is the mean over the scenarios of the
saturated RMS tracking error of :mod:`banach.tune` (a bounded, smooth penalty on divergence).

Three parameter sets are compared: the thesis's (A_c = 1.3e-4, Λ = 12 1/s), the result of
projected Adam on ``jax.grad`` of the loss (:func:`banach.tune.gradient_tune`), and that of
optuna's TPE (:func:`banach.tune.blackbox_tune`, seeded, the thesis's point as its first trial),
both given ``evaluations`` closed-loop evaluations of the training set and starting from the
thesis's point. Claims (docs/decisions.md, "rfpt-tune"): the gradient reaches TPE's best
training value within a fifth of the evaluations; the gradient-tuned parameters beat the
thesis's on the held-out set; ``jax.grad`` agrees with central differences of the same loop.
"""

from __future__ import annotations

import time

import numpy as np
import xarray as xr

from .. import plotting
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

RUNS = ("thesis", "gradient", "blackbox")
#: the claim's target: the gradient reaches the black-box best within this fraction of its budget
FRACTION = 0.2
#: the largest relative difference of jax.grad and central differences allowed
GRAD_RTOL = 1e-5
#: the central differences' step in θ = log p
FD_STEP = 1e-5


def _problem(p: dict):
    from ..tune import THESIS, RFPTTracking

    return RFPTTracking(
        A_c=THESIS["A_c"],
        Lambda=THESIS["Lambda"],
        K_c=THESIS["K_c"],
        B_c=THESIS["B_c"],
        dt=p["dt"],
        duration=p["duration"],
        error_scale=p["error_scale"],
        max_error=p["max_error"],
    )


def _space(p: dict):
    from ..tune import SearchSpace

    return SearchSpace(
        {"A_c": (p["A_c_low"], p["A_c_high"]), "Lambda": (p["Lambda_low"], p["Lambda_high"])}
    )


def _sizes(p: dict, quick: bool) -> dict:
    if quick:
        return {"n_train": 8, "n_heldout": 16, "evaluations": 25, "n_grid": 8}
    return {k: p[k] for k in ("n_train", "n_heldout", "evaluations", "n_grid")}


class RfptTune(Experiment):
    name = "rfpt-tune"
    thesis_section = "2.3.1"
    thesis_figures = ()
    summary = (
        "RFPT tuning by jax.grad through the closed loop vs optuna's TPE and the thesis's "
        "parameters, on held-out model errors and references"
    )
    quick_note = (
        "8 training and 16 held-out scenarios, 25 evaluations per optimiser, an 8 x 8 landscape "
        "(instead of 16, 64, 100, 24 x 24)"
    )
    typical_seconds = 15  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("heldout_ratio",)
    decisions = ("rfpt-tune: the problem, the optimisers and the claims",)
    params = (
        Param("dt", 1e-3, "s", "time step (Euler)", low=0, low_inclusive=False, high=0.01),
        Param("duration", 2.0, "s", "simulated time per loop", low=0.01, high=100),
        Param("n_train", 16, "", "training scenarios (quick: 8)", low=1, high=10_000),
        Param("n_heldout", 64, "", "held-out scenarios (quick: 16)", low=1, high=10_000),
        Param("train_seed", 0, "", "seed of the training scenarios", low=0),
        Param("heldout_seed", 1, "", "seed of the held-out scenarios", low=0),
        Param("A_c_low", 1e-6, "s/m", "smallest A_c tuned", low=0, low_inclusive=False),
        Param("A_c_high", 1e-2, "s/m", "largest A_c tuned", low=0, low_inclusive=False),
        Param("Lambda_low", 1.0, "1/s", "smallest Λ tuned", low=0, low_inclusive=False),
        Param(
            "Lambda_high",
            50.0,
            "1/s",
            "largest Λ tuned (a bandwidth limit: Λ·dt <= 0.05)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "evaluations",
            100,
            "",
            "closed-loop evaluations of the training set per optimiser (quick: 25)",
            low=5,
            high=100_000,
        ),
        Param("learning_rate", 0.1, "", "Adam's step on θ = log p", low=0, low_inclusive=False),
        Param("sampler", "tpe", "", "optuna sampler", choices=("tpe", "random")),
        Param("seed", 0, "", "optuna sampler's seed", low=0),
        Param(
            "error_scale",
            1.0,
            "m",
            "saturation s of the per-step error (the divergence penalty)",
            low=0,
            low_inclusive=False,
        ),
        Param("max_error", 10.0, "m", "|x − x_N| above it: diverged", low=0, low_inclusive=False),
        Param("n_grid", 24, "", "landscape grid per axis, figure only (quick: 8)", low=2, high=200),
    )

    def check(self, params):
        for key in ("A_c", "Lambda"):
            lo, hi = params[f"{key}_low"], params[f"{key}_high"]
            if not lo < hi:
                raise BadInput(
                    f"parameter {key}_high={hi!r}: must exceed {key}_low={lo!r} (a range)"
                )
        from ..tune import THESIS

        for key in ("A_c", "Lambda"):
            lo, hi = params[f"{key}_low"], params[f"{key}_high"]
            if not lo <= THESIS[key] <= hi:
                raise BadInput(
                    f"parameter {key}_low={lo!r}, {key}_high={hi!r}: the range must hold the "
                    f"thesis's {key} = {THESIS[key]!r} (both optimisers start there)"
                )
        if round(params["duration"] / params["dt"]) < 8:
            raise BadInput(
                f"parameter duration={params['duration']!r}: must be at least 8 steps "
                f"dt = {params['dt']!r}"
            )
        if not params["max_error"] > params["error_scale"]:
            raise BadInput(
                f"parameter max_error={params['max_error']!r}: must exceed error_scale="
                f"{params['error_scale']!r}"
            )

    def plan(self, params: dict) -> list[str]:
        return list(RUNS)

    # ------------------------------------------------------------------------------------
    def run(self, params, quick, progress):
        from ..tune import (
            blackbox_tune,
            central_differences,
            gradient_tune,
            objective,
            sample_scenarios,
        )

        p, n = params, _sizes(params, quick)
        problem, space = _problem(p), _space(p)
        train = sample_scenarios(n["n_train"], p["train_seed"])
        heldout = sample_scenarios(n["n_heldout"], p["heldout_seed"])
        progress.start(5, "rfpt-tune: gradient, black box, held-out, gradient check, landscape")
        t0 = time.perf_counter()
        grad = gradient_tune(
            problem,
            train,
            space,
            evaluations=n["evaluations"],
            learning_rate=p["learning_rate"],
        )
        progress.advance()
        box = blackbox_tune(
            problem,
            train,
            space,
            evaluations=n["evaluations"],
            sampler=p["sampler"],
            seed=p["seed"],
        )
        progress.advance()
        thesis = problem.params()
        sets = {
            "thesis": {k: thesis[k] for k in space.names},
            "gradient": grad.params,
            "blackbox": box.params,
        }
        scores = {name: problem.metrics(q, heldout) for name, q in sets.items()}
        # the training losses, as the optimisers evaluated them (the thesis's: both first points)
        train_loss = {"thesis": float(grad.history[0]), "gradient": grad.loss, "blackbox": box.loss}
        progress.advance()

        # jax.grad against central differences of the same loop, at the thesis's point
        f = objective(problem, train, space)
        theta = space.to_theta(sets["thesis"])
        _, g = f.value_and_grad(theta)
        fd = central_differences(f.value, theta, FD_STEP)
        grad_rel = float(np.max(np.abs(g - fd)) / np.max(np.abs(fd)))
        # timing per evaluation (compiled): a gradient evaluation against a loss evaluation
        t_v = _timed(lambda: f.value(theta))
        t_g = _timed(lambda: f.value_and_grad(theta))
        progress.advance()

        # the landscape over the box (figure only): one vmap over the grid's points
        la = np.linspace(space.low[0], space.high[0], n["n_grid"])
        ll = np.linspace(space.low[1], space.high[1], n["n_grid"])
        landscape = _landscape(problem, train, space, la, ll)
        progress.advance()
        wall = time.perf_counter() - t0

        thesis_heldout = float(np.mean(scores["thesis"]["loss"]))
        reach = grad.evaluations_to(box.loss)
        runs = {}
        for name in RUNS:
            s = scores[name]
            metrics = {
                "train_loss": train_loss[name],
                "heldout_loss": float(np.mean(s["loss"])),
                "heldout_rms_error": float(np.mean(s["rms_error"])),
                "heldout_diverged_fraction": float(np.mean(s["diverged"])),
                "heldout_ratio": float(np.mean(s["loss"])) / thesis_heldout,
                "A_c": float(sets[name]["A_c"]),
                "Lambda": float(sets[name]["Lambda"]),
            }
            result = {"gradient": grad, "blackbox": box}.get(name)
            if result is not None:
                metrics["evaluations"] = float(result.evaluations)
                metrics["wall_s"] = float(result.wall_s)
            if name == "gradient":
                metrics["evaluations_to_blackbox_best"] = (
                    float(reach) if reach is not None else float("nan")
                )
            runs[name] = RunResult(
                status="ok", metrics=metrics, data=_dataset(name, s, heldout, result)
            )
        return ExperimentResult(
            runs=runs,
            extra={
                "landscape": (la, ll, landscape),
                "grad_rel_error": grad_rel,
                "time_value_s": t_v,
                "time_value_and_grad_s": t_g,
                "evaluations": n["evaluations"],
                "wall_s": wall,
            },
            run_s=wall,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        thesis, grad, box = (result.runs[n].metrics for n in RUNS)
        budget = result.extra.get("evaluations", params["evaluations"])
        reach = grad.get("evaluations_to_blackbox_best", float("nan"))
        g_train, b_train = grad.get("train_loss"), box.get("train_loss")
        if reach == reach:  # reached: the fraction of the budget it took
            fraction = reach / budget
            note = (
                f"the gradient reached the black box's best training loss {b_train:.4g} m "
                f"after {reach:.0f} of {budget} evaluations (its own best {g_train:.4g} m)"
            )
        elif g_train == g_train and b_train == b_train:  # not reached within the budget
            fraction = 1.0
            note = (
                f"not reached within the equal budget of {budget} evaluations (measured = 1): "
                f"best gradient training loss {g_train:.4g} m against the black box's "
                f"{b_train:.4g} m ({(g_train / b_train - 1):+.1%})"
            )
        else:
            fraction, note = None, ""
        t_v, t_g = result.extra.get("time_value_s"), result.extra.get("time_value_and_grad_s")
        if fraction is not None and t_v and t_g:
            note += (
                f"; one evaluation with its gradient takes {t_g / t_v:.1f}x the time of a loss "
                "evaluation alone (counted as one evaluation each, as the issue asks)"
            )
        if fraction is not None:
            note += (
                f"; Adam's learning rate {params['learning_rate']:g} was fixed before the "
                'comparison, and the count depends on it (docs/decisions.md, "rfpt-tune: the '
                'problem, the optimisers and the claims", gives the rates tried)'
            )
        ratio = grad.get("heldout_ratio")
        heldout_note = (
            f"held-out mean loss: thesis {thesis.get('heldout_loss', float('nan')):.4g} m, "
            f"gradient-tuned {grad.get('heldout_loss', float('nan')):.4g} m, black box "
            f"{box.get('heldout_loss', float('nan')):.4g} m; diverged fractions "
            f"{thesis.get('heldout_diverged_fraction', float('nan')):.3g}, "
            f"{grad.get('heldout_diverged_fraction', float('nan')):.3g}, "
            f"{box.get('heldout_diverged_fraction', float('nan')):.3g}"
        )
        ref = "§2.3.1, Table 2.3 (K_c, B_c, A_c, Λ)"
        says = "the hand-picked RFPT parameters K_c = 1e4, B_c = -1, A_c = 1.3e-4, Λ = 12 1/s"
        rel = result.extra.get("grad_rel_error")
        return [
            claim(
                "gradient-reaches-blackbox-best-in-a-fifth",
                "projected Adam on jax.grad through the closed loop reaches the best training "
                f"loss of optuna's {params['sampler'].upper()} (given the same budget of "
                f"closed-loop evaluations) within {FRACTION:g} of that budget; measured: the "
                "fraction of the budget the gradient needed",
                ref,
                says,
                fraction,
                "<=",
                FRACTION,
                note=note,
                kind="check",
            ),
            claim(
                "tuned-beats-thesis-heldout",
                "the gradient-tuned (A_c, Λ) give a lower mean loss than the thesis's on the "
                "held-out model errors and references; measured: tuned / thesis",
                ref,
                says,
                ratio,
                "<",
                1.0,
                note=heldout_note,
                kind="check",
            ),
            claim(
                "gradient-matches-central-differences",
                "jax.grad of the training loss through the closed loop agrees with central "
                f"differences (step {FD_STEP:g} in log p) at the thesis's point; measured: the "
                "largest difference relative to the largest component",
                ref,
                says,
                rel,
                "<=",
                GRAD_RTOL,
                note="the independent reference of the gradient (also in tests/test_tune.py)",
                kind="check",
            ),
        ]

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        if any(result.runs[n].data is None for n in RUNS) or "landscape" not in result.extra:
            return []
        return [_figure(result, params, outdir / "tuning.png")]


def _timed(fn, repeat: int = 5) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def _landscape(problem, train, space, log_A, log_L) -> np.ndarray:
    """The training loss on the grid (Λ, A_c) of log values: (len(log_L), len(log_A))."""
    from ..tune import objective

    f = objective(problem, train, space)  # the optimisers' compiled loss: nothing new compiles
    A, L = np.meshgrid(log_A, log_L)
    out = [f.value(np.array([a, l])) for a, l in zip(A.ravel(), L.ravel())]
    return np.asarray(out).reshape(A.shape)


def _dataset(name, scores, heldout, result) -> xr.Dataset:
    data = {
        "heldout_loss": ("scenario", scores["loss"], {"units": "m"}),
        "heldout_rms_error": ("scenario", scores["rms_error"], {"units": "m"}),
        "heldout_diverged": ("scenario", scores["diverged"].astype(np.int8), {"units": "1"}),
    }
    coords = {
        "scenario": ("scenario", np.arange(len(heldout)), {"units": "1"}),
        "d_ratio": ("scenario", heldout.d_ratio, {"units": "1"}),
        "c_ratio": ("scenario", heldout.c_ratio, {"units": "1"}),
        "amp": ("scenario", heldout.amp, {"units": "m"}),
        "freq": ("scenario", heldout.freq, {"units": "Hz"}),
    }
    if result is not None:
        coords["evaluation"] = (
            "evaluation",
            np.arange(1, result.evaluations + 1),
            {"units": "1"},
        )
        data["train_loss"] = ("evaluation", result.history, {"units": "m"})
        data["best_train_loss"] = ("evaluation", result.best_so_far, {"units": "m"})
        for j, k in enumerate(result.names):
            unit = {"A_c": "s/m", "Lambda": "1/s"}[k]
            data[f"{k}_tried"] = ("evaluation", result.history_params[:, j], {"units": unit})
    return xr.Dataset(data, coords=coords, attrs={"parameter_set": name})


def _figure(result, params, path):
    fig, ax = plotting.grid(
        1,
        3,
        "RFPT tuning: gradient through the closed loop vs black box",
        size=(16.5, 5.0),
        margins={"wspace": 0.75},
    )
    grad, box = result.runs["gradient"].data, result.runs["blackbox"].data
    thesis_m = result.runs["thesis"].metrics
    sampler = params["sampler"].upper()
    budget = result.extra["evaluations"]

    a = ax[0, 0]
    a.semilogy(grad["evaluation"], grad["best_train_loss"], color="C0", lw=1.6, label="gradient")
    a.semilogy(box["evaluation"], box["best_train_loss"], color="C1", lw=1.6, label=sampler)
    a.axhline(thesis_m["train_loss"], color="0.3", ls=":", lw=1, label="thesis (Table 2.3)")
    a.axhline(float(box["best_train_loss"][-1]), color="C1", ls="--", lw=0.8)
    a.axvline(FRACTION * budget, color="k", ls="--", lw=0.8, label=f"{FRACTION:g} of the budget")
    a.set(xlabel="closed-loop evaluations of the training set", ylabel="best training loss [m]")
    a.legend(fontsize=8)

    a = ax[0, 1]
    la, ll, land = result.extra["landscape"]
    a.pcolormesh(np.exp(la), np.exp(ll), np.log10(land), shading="nearest", cmap="viridis")
    levels = np.arange(np.floor(np.log10(land).min()), np.ceil(np.log10(land).max()) + 0.5, 0.5)
    lines = a.contour(
        np.exp(la), np.exp(ll), np.log10(land), levels=levels, colors="w", linewidths=0.5
    )
    a.clabel(lines, fontsize=6, fmt="%.1f")
    a.set_xscale("log")
    a.set_yscale("log")
    a.plot(
        grad["A_c_tried"],
        grad["Lambda_tried"],
        ".-",
        color="w",
        ms=3,
        lw=0.8,
        label="gradient path",
    )
    a.plot(box["A_c_tried"], box["Lambda_tried"], "x", color="C1", ms=4, label=f"{sampler} trials")
    a.plot([thesis_m["A_c"]], [thesis_m["Lambda"]], "o", color="r", ms=6, label="thesis")
    a.set(xlabel="A_c [s/m]", ylabel="Λ [1/s]", title="log10 training loss over the box")
    a.legend(fontsize=7, loc="lower left")

    a = ax[0, 2]
    labels = ("thesis", "gradient", sampler)
    values = [result.runs[n].data["heldout_loss"].values for n in RUNS]
    a.boxplot(values, showfliers=True)
    a.set_xticks([1, 2, 3], labels)
    a.set_yscale("log")
    for i, v in enumerate(values):
        a.plot([i + 1], [np.mean(v)], "D", color="k", ms=4)
    a.set(ylabel="held-out loss per scenario [m]", title="held-out scenarios (◆ mean)")
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Left: the best training loss after each closed-loop evaluation, projected "
        f"Adam on jax.grad (blue) and optuna's {sampler} (orange), both from the thesis's "
        "(A_c, Λ) (dotted: its loss); the dashed vertical line is a fifth of the budget. Middle: "
        "the training loss over the tuned box (colour and labelled contours: its log10, m) with "
        "both optimisers' points. Right: the loss of "
        "each held-out scenario for the three parameter sets (beyond the thesis).",
    }


EXPERIMENT = RfptTune()
