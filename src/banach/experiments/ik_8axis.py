"""Experiment ``ik-8axis`` — thesis §4.2, Figs 4.3–4.10.

Adaptive inverse kinematics of the thesis's 8-axis arm with an approximate Jacobian: the nominal
trajectory comes from the *canonical* (approximate) model moving q1 only (the X3 axis, so the
tool point's X3 coordinate stays constant); the solver :class:`AdaptiveAbstractRotation` uses the
canonical model's Jacobian J̌ in its step and the pose *measured on the exact arm* (Table 4.1's
axis errors, the exact lengths and r̃) in its residual, with R_a = 100, λ_a = 5e-4, 60 inner
steps for the first 10 points then 10. Three runs: ``identity`` (𝓕 = 𝓦 = I), ``pose-half``
(𝓕_ii = 0.5 for the 9 rotation rows) and ``block-q7q8`` (𝓦_77 = 𝓦_88 = 0.01).

Choices the thesis leaves open (docs/decisions.md): q_ini =
(0, 0.3, −0.4, 0.5, 0.2, −0.3, 0.4, 0.1) rad, q1_N(s) = q1_ini + Δq1·s with Δq1 = 1 rad on
s ∈ [0, 1] in steps of 1e-3, the solver starting at q_ini (so the first point carries the whole
model mismatch), A = suggest_A(J̌(q_ini), φ_atanh) (fraction 1 of the stability bound).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import plotting
from ..fpt import phi_atanh
from ..kinematics.chain import eight_axis_canonical, eight_axis_exact
from ..kinematics.ik import AdaptiveAbstractRotation, Functions, suggest_A
from ..solve import report_fields
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim
from .common import ratio

RUNS = ("identity", "pose-half", "block-q7q8")
ROW_UNITS = "1 (rows 0-8: rotation entries, row-major), m (rows 9-11: position)"


def _q_ini(text: str) -> np.ndarray:
    try:
        q = np.array([float(v) for v in text.split(",") if v.strip()], dtype=np.float64)
    except ValueError:
        q = np.zeros(0)
    if q.shape != (8,) or not np.all(np.isfinite(q)):
        raise BadInput(
            f"parameter q_ini={text!r}: must be 8 finite joint angles in rad separated "
            "by commas, e.g. '0,0.3,-0.4,0.5,0.2,-0.3,0.4,0.1'"
        )
    return q


class Ik8Axis(Experiment):
    name = "ik-8axis"
    thesis_section = "4.2"
    thesis_figures = ("4.3", "4.4", "4.5", "4.6", "4.7", "4.8", "4.9", "4.10")
    summary = "Adaptive IK (approximate Jacobian + abstract rotations) of the 8-axis arm"
    quick_note = (
        "s in [0, 0.25] instead of [0, 1] (251 instead of 1001 points, same step); "
        "every other parameter unchanged"
    )
    typical_seconds = 7  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("pos_err_median", "ori_err_median")
    params = (
        Param(
            "s_step",
            1e-3,
            "1",
            "step of the path parameter s",
            low=0,
            low_inclusive=False,
            high=0.1,
        ),
        Param("s_end", 1.0, "1", "last s (quick: x 1/4)", low=0, low_inclusive=False, high=100),
        Param(
            "dq1",
            1.0,
            "rad",
            "q1_N(s) = q1_ini + dq1·s (the only joint the nominal moves)",
            low=-10,
            high=10,
        ),
        Param(
            "q_ini",
            "0,0.3,-0.4,0.5,0.2,-0.3,0.4,0.1",
            "rad",
            "initial joints (also the nominal's start)",
        ),
        Param(
            "A_fraction",
            1.0,
            "1",
            "A = suggest_A(J̌(q_ini), φ_atanh, fraction)",
            low=0,
            low_inclusive=False,
            high=2,
            high_inclusive=False,
        ),
        Param(
            "R_a",
            100.0,
            "1",
            "abstract radius (thesis), units of the unit layer",
            low=1,
            low_inclusive=False,
        ),
        Param(
            "lam_a",
            5e-4,
            "1",
            "fraction λ_a of each abstract rotation applied (thesis)",
            low=0,
            high=1,
        ),
        Param("n_iter", 10, "", "inner steps per point after the first n_first", low=1, high=10000),
        Param(
            "n_iter_first", 60, "", "inner steps for the first n_first points", low=1, high=10000
        ),
        Param(
            "n_first", 10, "", "number of points with n_iter_first inner steps", low=0, high=100000
        ),
        Param(
            "F_pose",
            0.5,
            "1",
            "𝓕_ii of the 9 rotation rows in run pose-half",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param(
            "W_block",
            0.01,
            "1",
            "𝓦_77 = 𝓦_88 in run block-q7q8",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param(
            "s_relax",
            0.1,
            "1",
            "s at which the relaxation claim reads the position error",
            low=0,
            low_inclusive=False,
        ),
    )
    dt_param = "s_step"  # the Δt/2 check halves the s step (thesis §1.3's check, for IK) ...
    dt_steps = ("n_first",)  # ... and doubles the count of start-up points (the same s range)
    decisions = (
        "ik-8axis: q_ini, the nominal and the start",
        "ik-8axis: A from suggest_A at q_ini, φ_atanh",
        "ik-8axis: thesis R_a = 100, λ_a = 5e-4 kept; what we observe",
        "ik-8axis: how the three claims are measured",
        "ik-8axis: quick mode",
        "Adaptive FPT with abstract rotations: what we built (our reconstruction)",
        "The thesis's 8-axis arm",
    )

    def check(self, params):
        _q_ini(params["q_ini"])
        if params["s_relax"] > params["s_end"] / 4:
            raise BadInput(
                f"parameter s_relax={params['s_relax']!r}: must be at most s_end/4 = "
                f"{params['s_end'] / 4:g} (so that the quick run reaches it)"
            )

    def run(self, params, quick, progress):
        p = params
        s_end = p["s_end"] / 4 if quick else p["s_end"]
        S = round(s_end / p["s_step"]) + 1
        s = np.arange(S) * p["s_step"]
        q_ini = _q_ini(p["q_ini"])
        q_nom = np.tile(q_ini, (S, 1))
        q_nom[:, 0] += p["dq1"] * s
        canon, exact = eight_axis_canonical(), eight_axis_exact()
        f_model, f_meas, jac = canon.output, exact.output, canon.jacobian
        x_nom = np.asarray(jax.vmap(f_model)(jnp.asarray(q_nom)))
        A = float(suggest_A(jac(jnp.asarray(q_ini)), phi_atanh, p["A_fraction"]))
        ones12, ones8 = np.ones(12), np.ones(8)
        F_half = ones12.copy()
        F_half[:9] = p["F_pose"]
        W_block = ones8.copy()
        W_block[6:8] = p["W_block"]
        plans = {
            "identity": (ones12, ones8),
            "pose-half": (F_half, ones8),
            "block-q7q8": (ones12, W_block),
        }
        init_err = float(np.linalg.norm(np.asarray(f_meas(jnp.asarray(q_ini)))[9:] - x_nom[0, 9:]))
        runs, raw = {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "ik-8axis runs")
        for k, (name, (F, W)) in enumerate(plans.items()):
            solver = AdaptiveAbstractRotation(
                A=A, phi=phi_atanh, R_a=p["R_a"], lam_a=p["lam_a"], F=F, W=W, tol=0.0
            )
            t0 = time.perf_counter()
            qs, rep = solver.track(
                Functions(f_meas, jac), q_ini, x_nom, p["n_iter"], p["n_iter_first"], p["n_first"]
            )
            qs.block_until_ready()
            dt = time.perf_counter() - t0
            if k == 0:
                compile_s += dt  # the first run includes the compile (one structure for all)
            else:
                run_s += dt
            rep = {f: np.asarray(v) for f, v in report_fields(rep).items()}
            raw[name] = rep
            diverged = bool(rep["diverged"][-1])
            runs[name] = RunResult(
                status="diverged" if diverged else "ok",
                diverged_at={"s": float(s[np.argmax(rep["diverged"])])} if diverged else None,
                metrics=_metrics(rep, s, p, init_err) | {"A": A},
                data=_dataset(s, q_nom, x_nom, rep, F, W, A),
            )
            progress.advance(1)
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "s": s, "q_nom": q_nom, "x_nom": x_nom, "A": A},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        raw = result.extra["raw"]
        out = []
        i = m["identity"]
        out.append(
            claim(
                "initial-error-relaxes",
                f"run identity: position error at s = {params['s_relax']:g} is at most 0.1 x the "
                "error "
                "at s = 0 (after the first point's inner steps); measured: their ratio",
                "§4.2, Figs 4.3-4.5",
                "the initial error caused by the r̃ mismatch relaxes",
                ratio(i["pos_err_at_s_relax"], i["pos_err_s0"]),
                "<=",
                0.1,
                note=f"position error at s = 0: {i['pos_err_s0']:.4g} m (before any step: "
                f"{i['pos_err_initial']:.4g} m); at s = {params['s_relax']:g}: "
                f"{i['pos_err_at_s_relax']:.4g} m",
            )
        )
        out.append(
            claim(
                "pose-half-degrades-orientation",
                "median orientation error (geodesic angle) with F_ii = 0.5 on the 9 rotation rows "
                "is "
                "larger than with F = I; measured: median(pose-half)/median(identity)",
                "§4.2, Figs 4.7-4.8",
                "reducing the weight of the pose rows degrades the orientation",
                ratio(m["pose-half"]["ori_err_median"], i["ori_err_median"]),
                ">",
                1.0,
                note=f"median orientation error: identity {i['ori_err_median']:.4g} rad, pose-half "
                f"{m['pose-half']['ori_err_median']:.4g} rad",
            )
        )
        rng_i = np.ptp(raw["identity"]["q"][:, 6:8], axis=0)
        rng_b = np.ptp(raw["block-q7q8"]["q"][:, 6:8], axis=0)
        q_ratio = float(np.max(rng_b / rng_i)) if np.all(rng_i > 0) else None
        out.append(
            claim(
                "small-W-blocks-q7-q8",
                "with W_77 = W_88 = 0.01 the range (max - min over s) of q7 and of q8 is at most "
                "0.1 x "
                "its range in the W = I run; measured: the larger of the two ratios",
                "§4.2, Figs 4.9-4.10",
                "small W_ii values block the motion of the given joints",
                q_ratio,
                "<=",
                0.1,
                note=f"ranges W = I: q7 {rng_i[0]:.4g}, q8 {rng_i[1]:.4g} rad; W small: q7 "
                f"{rng_b[0]:.4g}, q8 {rng_b[1]:.4g} rad",
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, s = result.extra["raw"], result.extra["s"]
        q_nom, x_nom = result.extra["q_nom"], result.extra["x_nom"]
        figs = []
        # Figs 4.3, 4.7, 4.9: nominal and realised tool position and orientation error per run
        for name, fig_no in (("identity", "4.3"), ("pose-half", "4.7"), ("block-q7q8", "4.9")):
            path = outdir / f"tracking_{name}.png"
            fig, ax = plotting.grid(
                1,
                4,
                f"Tool position, nominal vs realised, and orientation error (run {name}; thesis "
                f"Fig {fig_no})",
                size=(15, 4),
            )
            for c in range(3):
                ax[0, c].plot(s, x_nom[:, 9 + c], color=plotting.COLORS["nominal"], label="nominal")
                ax[0, c].plot(
                    s,
                    raw[name]["x"][:, 9 + c],
                    "--",
                    color=plotting.COLORS["realised"],
                    label="realised",
                )
                ax[0, c].set(xlabel="s [1]", ylabel=f"X{c + 1} [m]")
            ax[0, 3].plot(s, raw[name]["ori_err"], color=plotting.COLORS["realised"])
            ax[0, 3].set(xlabel="s [1]", ylabel="orientation error [rad]")
            ax[0, 0].legend(fontsize=8)
            plotting.save(fig, path)
            figs.append(
                {
                    "file": path.name,
                    "thesis_figure": fig_no,
                    "caption": "Nominal (canonical model) and realised (exact arm) tool position "
                    f"and the geodesic orientation error, run {name}.",
                }
            )
        # errors of every run
        path = outdir / "errors.png"
        fig, ax = plotting.grid(
            1,
            2,
            "Position and orientation errors, all runs (thesis Figs 4.4, 4.7, 4.9)",
            size=(12, 4.5),
        )
        for name in RUNS:
            ax[0, 0].semilogy(s, np.maximum(raw[name]["pos_err"], 1e-16), label=name)
            ax[0, 1].semilogy(s, np.maximum(raw[name]["ori_err"], 1e-16), label=name)
        ax[0, 0].set(xlabel="s [1]", ylabel="position error [m]")
        ax[0, 1].set(xlabel="s [1]", ylabel="orientation error (geodesic) [rad]")
        ax[0, 0].legend(fontsize=8)
        plotting.save(fig, path)
        figs.append(
            {
                "file": path.name,
                "thesis_figure": "4.4",
                "caption": "Position error and geodesic orientation error against s, all runs.",
            }
        )
        # joints of each run
        for name, fig_no in (("identity", "4.5"), ("pose-half", "4.8"), ("block-q7q8", None)):
            path = outdir / f"joints_{name}.png"
            fig, ax = plotting.grid(
                1,
                1,
                f"Joint coordinates, run {name}" + (f" (thesis Fig {fig_no})" if fig_no else ""),
                size=(8, 5),
            )
            for j in range(8):
                ax[0, 0].plot(s, raw[name]["q"][:, j], label=f"q{j + 1}")
            ax[0, 0].plot(s, q_nom[:, 0], ":", color=plotting.COLORS["nominal"], label="q1 nominal")
            ax[0, 0].set(xlabel="s [1]", ylabel="q [rad]")
            ax[0, 0].legend(fontsize=7, ncol=3)
            plotting.save(fig, path)
            figs.append(
                {
                    "file": path.name,
                    "thesis_figure": fig_no,
                    "caption": f"Joint coordinates of run {name} (solid) and the nominal q1 "
                    "(dotted).",
                }
            )
        # abstract rotation
        path = outdir / "rotation.png"
        fig, ax = plotting.grid(
            1, 1, "Angle of the accumulated stabilizing rotation N (thesis Fig 4.6)", size=(8, 4.5)
        )
        for name in RUNS:
            ax[0, 0].plot(s, raw[name]["rotation"], label=name)
        ax[0, 0].set(xlabel="s [1]", ylabel="rotation angle of N [rad]")
        ax[0, 0].legend(fontsize=8)
        plotting.save(fig, path)
        figs.append(
            {
                "file": path.name,
                "thesis_figure": "4.6",
                "caption": "Angle 2·asin(‖N − I‖_F/(2√2)) of the learned rotation after each "
                "point.",
            }
        )
        # q7, q8 comparison
        path = outdir / "q7q8_block.png"
        fig, ax = plotting.grid(
            1, 2, "q7 and q8 with W = I and W_77 = W_88 = 0.01 (thesis Fig 4.10)", size=(12, 4.5)
        )
        for c, j in enumerate((6, 7)):
            ax[0, c].plot(s, raw["identity"]["q"][:, j], label="W = I")
            ax[0, c].plot(s, raw["block-q7q8"]["q"][:, j], "--", label="W_77 = W_88 = 0.01")
            ax[0, c].set(xlabel="s [1]", ylabel=f"q{j + 1} [rad]")
        ax[0, 0].legend(fontsize=8)
        plotting.save(fig, path)
        figs.append(
            {
                "file": path.name,
                "thesis_figure": "4.10",
                "caption": "q7 and q8 in runs identity and block-q7q8.",
            }
        )
        return figs


def _metrics(rep, s, p, init_err) -> dict:
    i_relax = round(p["s_relax"] / p["s_step"])
    return {
        "pos_err_initial": init_err,
        "pos_err_s0": float(rep["pos_err"][0]),
        "pos_err_at_s_relax": float(rep["pos_err"][i_relax]),
        "pos_err_median": float(np.median(rep["pos_err"])),
        "pos_err_max_after_relax": float(np.max(rep["pos_err"][i_relax:])),
        "ori_err_median": float(np.median(rep["ori_err"])),
        "ori_err_max": float(np.max(rep["ori_err"])),
        "joint_step_max": float(np.max(rep["joint_step"])),
        "rotation_angle_final": float(rep["rotation"][-1]),
        "q7_range": float(np.ptp(rep["q"][:, 6])),
        "q8_range": float(np.ptp(rep["q"][:, 7])),
        "inner_iterations_total": float(np.sum(rep["iterations"])),
        "points": float(len(s)),
    }


def _dataset(s, q_nom, x_nom, rep, F, W, A) -> xr.Dataset:
    data = {
        "q": (
            ("s", "joint"),
            rep["q"],
            {"units": "rad", "long_name": "joint coordinates after each point"},
        ),
        "q_nominal": (
            ("s", "joint"),
            q_nom,
            {"units": "rad", "long_name": "nominal joints (canonical model)"},
        ),
        "x_nom": (
            ("s", "row"),
            x_nom,
            {"units": ROW_UNITS, "long_name": "nominal 12-row output of the canonical model"},
        ),
        "x": (
            ("s", "row"),
            rep["x"],
            {"units": ROW_UNITS, "long_name": "achieved output measured on the exact arm"},
        ),
        "pos_err": ("s", rep["pos_err"], {"units": "m", "long_name": "position error |p - p_nom|"}),
        "ori_err": (
            "s",
            rep["ori_err"],
            {"units": "rad", "long_name": "orientation error, geodesic angle"},
        ),
        "joint_step": (
            "s",
            rep["joint_step"],
            {"units": "rad", "long_name": "max_i |q_i(s) - q_i(previous s)|"},
        ),
        "inner_iterations": ("s", rep["iterations"], {"units": "1"}),
        "sigma_changes": (
            "s",
            rep["sigma_changes"],
            {"units": "1", "long_name": "σ changes (0: no σ in this solver)"},
        ),
        "rotation_angle": (
            "s",
            rep["rotation"],
            {"units": "rad", "long_name": "angle of the accumulated stabilizing rotation N"},
        ),
        "xi_sum": (
            "s",
            rep["xi"],
            {"units": "rad", "long_name": "sum of the abstract-rotation angles λ_a·ξ of the point"},
        ),
        "F_diag": (
            "row",
            np.asarray(F),
            {"units": "1", "long_name": "diagonal of the row weights F"},
        ),
        "W_diag": (
            "joint",
            np.asarray(W),
            {"units": "1", "long_name": "diagonal of the joint weights W"},
        ),
    }
    ds = xr.Dataset(
        data,
        coords={
            "s": ("s", s, {"units": "1", "long_name": "path parameter"}),
            "joint": ("joint", np.arange(1, 9), {"units": "1"}),
            "row": ("row", np.arange(12), {"units": "1"}),
        },
    )
    ds.attrs["A"] = A
    return ds


EXPERIMENT = Ik8Axis()
