"""Experiment ``ik-2dof-jacobian-free`` — thesis §4.4–4.5, Figs 4.11–4.16.

Jacobian-free FPT with σ switching (:class:`SigmaJacobianFree`) on planar 2-DoF arms: the square
task x = (x1, x2) of the end point, the nominal fixed here (the thesis prints none),
q1_N(s) = (π/2)·sin(2πs), q2_N(s) = π·sin³(2πs) on s ∈ [0, 1] (10⁴ points), φ_atanh with
D = 0.3, A = −3, 15 inner steps (and 200), with and without the joint-step smoothing
Δq ← Δq_max·tanh(Δq/Δq_max), Δq_max = 8e-3 rad, applied to the per-point increment. Runs:
``L1.0-raw`` (L2 = 1, no smoothing), ``L1.0-smooth``, ``L1.5-smooth`` (L2 = 1.5), ``L0.5-smooth``
(L2 = 0.5), ``L0.5-smooth-200`` (200 inner steps) and ``L1.0-jacobian`` (the FPT-Jᵀ solution with
the exact Jacobian, A = suggest_A(J(q_N(0)), φ_atanh), 15 inner steps, no smoothing).

L1 = 1 m in every run ("L1.5" names L2). Measured and reported, not asserted: the fraction of
points with a position error > 1 cm and their distance from the nearest critical point (the
circles |x| = |L1 − L2| and |x| = L1 + L2), σ changes per point. Asserted: smoothing limits every
per-point joint step to Δq_max; 200 inner steps lower the median error below that of 15.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import plotting
from ..fpt import phi_atanh
from ..kinematics.chain import (
    planar_2dof,
    planar_critical_distance,
    planar_jacobian,
    planar_position,
)
from ..kinematics.ik import (
    FPTJacobianTranspose,
    Functions,
    SigmaJacobianFree,
    suggest_A,
)
from ..solve import report_fields
from .base import Experiment, ExperimentResult, Param, RunResult, claim
from .common import _excerpt, fill_envelope, ratio

RUNS = ("L1.0-raw", "L1.0-smooth", "L1.5-smooth", "L0.5-smooth", "L0.5-smooth-200", "L1.0-jacobian")


class _Planar(eqx.Module):
    """x(q) of a planar arm as a pytree callable, so arms of other lengths share one compile."""

    chain: object

    def __call__(self, q):
        return planar_position(self.chain, q)


class _PlanarJac(eqx.Module):
    chain: object

    def __call__(self, q):
        return planar_jacobian(self.chain, q)


def nominal(s):
    """The fixed nominal: q1_N = (π/2)·sin(2πs), q2_N = π·sin³(2πs) (rad)."""
    w = np.sin(2 * np.pi * np.asarray(s))
    return np.stack([0.5 * np.pi * w, np.pi * w**3], axis=-1)


class Ik2DofJacobianFree(Experiment):
    name = "ik-2dof-jacobian-free"
    thesis_section = "4.5"
    thesis_figures = ("4.11", "4.12", "4.13", "4.14", "4.15", "4.16")
    summary = "Jacobian-free FPT-σ IK of planar 2-DoF arms, with and without joint-step smoothing"
    quick_note = (
        "s in [0, 0.1] on the full grid step 1e-4 (1001 instead of 10001 points); every "
        "other parameter unchanged"
    )
    typical_seconds = 13  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("pos_err_median", "frac_err_gt_1cm")
    params = (
        Param(
            "points",
            10001,
            "",
            "grid points on s in [0, s_end] (thesis 10^4)",
            low=2,
            high=10_000_000,
        ),
        Param(
            "s_end",
            1.0,
            "1",
            "last s (quick: x 1/10, same step)",
            low=0,
            low_inclusive=False,
            high=100,
        ),
        Param("L1", 1.0, "m", "first link length (every run)", low=0, low_inclusive=False),
        Param("A", -3.0, "1", "Dineva gain of the σ solver (thesis)", high=0, high_inclusive=False),
        Param(
            "dq_max",
            8e-3,
            "rad",
            "joint-step smoothing Δq_max (per point)",
            low=0,
            low_inclusive=False,
        ),
        Param("n_iter", 15, "", "inner steps per point (thesis)", low=1, high=100000),
        Param(
            "n_iter_long",
            200,
            "",
            "inner steps of run L0.5-smooth-200 (thesis)",
            low=1,
            high=100000,
        ),
        Param(
            "err_threshold",
            0.01,
            "m",
            "position error counted as a failure (1 cm)",
            low=0,
            low_inclusive=False,
        ),
        Param(
            "A_jacobian_fraction",
            1.0,
            "1",
            "run L1.0-jacobian: A = suggest_A(J(q_N(0)), φ_atanh, fraction)",
            low=0,
            low_inclusive=False,
            high=2,
            high_inclusive=False,
        ),
    )
    dt_param = None  # the s step is s_end / (points - 1)
    decisions = (
        'ik-2dof-jacobian-free: runs and what "L" names',
        "ik-2dof-jacobian-free: smoothing per point, L1.0-jacobian's A",
        "ik-2dof-jacobian-free: what is asserted and what is reported",
        "Jacobian-free σ solver: smoothing per point by default; solve is one point",
        "Planar 2-DoF arms",
    )

    def halve_dt(self, params):
        """The s step halves (the Δt/2 check of thesis §1.3, for IK): twice the intervals on the
        same s range; the per-point joint-step limit Δq_max halves with it (the same limit per unit
        of s). A and the inner step counts are unchanged."""
        return self.resolve(
            dict(params, points=2 * (params["points"] - 1) + 1, dq_max=params["dq_max"] / 2)
        )

    def step_size(self, params):
        return params["s_end"] / (params["points"] - 1)

    def run(self, params, quick, progress):
        p = params
        step = p["s_end"] / (p["points"] - 1)
        S = (p["points"] - 1) // 10 + 1 if quick else p["points"]
        s = np.arange(S) * step
        q_nom = nominal(s)
        plans = {  # name: (L2, solver kind, n_iter)
            "L1.0-raw": (1.0, "raw", p["n_iter"]),
            "L1.0-smooth": (1.0, "smooth", p["n_iter"]),
            "L1.5-smooth": (1.5, "smooth", p["n_iter"]),
            "L0.5-smooth": (0.5, "smooth", p["n_iter"]),
            "L0.5-smooth-200": (0.5, "smooth", p["n_iter_long"]),
            "L1.0-jacobian": (1.0, "jacobian", p["n_iter"]),
        }
        runs, raw = {}, {}
        compile_s = run_s = 0.0
        seen = set()
        progress.start(len(plans), "ik-2dof-jacobian-free runs")
        for name, (L2, kind, n_iter) in plans.items():
            chain = planar_2dof(p["L1"], L2)
            f, jac = _Planar(chain), _PlanarJac(chain)
            x_nom = np.asarray(jax.vmap(f)(jnp.asarray(q_nom)))
            if kind == "jacobian":
                A = float(
                    suggest_A(jac(jnp.asarray(q_nom[0])), phi_atanh, p["A_jacobian_fraction"])
                )
                solver = FPTJacobianTranspose(A=A, phi=phi_atanh, tol=0.0)
                jac_arg = jac
            else:
                A = p["A"]
                solver = SigmaJacobianFree(
                    A=A,
                    phi=phi_atanh,
                    dq_max=p["dq_max"],
                    smoothing="per_point" if kind == "smooth" else None,
                    tol=0.0,
                )
                jac_arg = None
            t0 = time.perf_counter()
            qs, rep = solver.track(Functions(f, jac_arg), q_nom[0], x_nom, n_iter)
            qs.block_until_ready()
            dt = time.perf_counter() - t0
            if kind in seen:
                run_s += dt
            else:
                compile_s += dt  # first run of a structure includes its compile
                seen.add(kind)
            rep = {k: np.asarray(v) for k, v in report_fields(rep).items()}
            crit = np.asarray(planar_critical_distance(x_nom, p["L1"], L2))
            raw[name] = dict(rep, x_nom=x_nom, crit=crit, L2=L2, kind=kind, n_iter=n_iter, A=A)
            diverged = bool(rep["diverged"][-1])
            runs[name] = RunResult(
                status="diverged" if diverged else "ok",
                diverged_at={"s": float(s[np.argmax(rep["diverged"])])} if diverged else None,
                metrics=_metrics(rep, crit, p) | {"L2": L2, "A": A, "n_iter": float(n_iter)},
                data=_dataset(
                    s, q_nom, x_nom, rep, crit, p["L1"], L2, kind, A, n_iter, p["dq_max"]
                ),
            )
            progress.advance(1)
        return ExperimentResult(
            runs=runs, extra={"raw": raw, "s": s, "q_nom": q_nom}, compile_s=compile_s, run_s=run_s
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        dq = params["dq_max"]
        smooth = [k for k in RUNS if "smooth" in k]
        worst = max(m[k]["joint_step_max"] for k in smooth)
        out = [
            claim(
                "smoothing-bounds-joint-step",
                "with per-point smoothing every per-point joint step is at most Δq_max (all "
                "smoothed "
                "runs); measured: the largest per-point joint step / Δq_max",
                "§4.4, Figs 4.12-4.13",
                "the smoothing limits the joint speed between grid points",
                worst / dq,
                "<=",
                1.0 + 1e-9,
                kind="check",
                note="largest per-point joint step by run: "
                + ", ".join(f"{k}: {m[k]['joint_step_max']:.4g} rad" for k in smooth)
                + f"; unsmoothed L1.0-raw: {m['L1.0-raw']['joint_step_max']:.4g} rad",
            )
        ]
        a, b = m["L0.5-smooth-200"]["pos_err_median"], m["L0.5-smooth"]["pos_err_median"]
        out.append(
            claim(
                "more-inner-steps-lower-median-error",
                "L2 = 0.5, smoothed: the median position error with 200 inner steps is below that "
                "with "
                "15; measured: median(200)/median(15)",
                "§4.5, Figs 4.15-4.16",
                "increasing the number of inner iterations improves the precision",
                ratio(a, b),
                "<",
                1.0,
                note=f"median position error: 200 steps {a:.4g} m, 15 steps {b:.4g} m",
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, s, q_nom = result.extra["raw"], result.extra["s"], result.extra["q_nom"]
        figs = []
        figs += _comparison_figures(raw, s, q_nom, params, outdir)
        fig_no = {
            "L1.0-raw": None,
            "L1.0-smooth": None,
            "L1.5-smooth": "4.15",
            "L0.5-smooth": "4.15",
            "L0.5-smooth-200": "4.16",
            "L1.0-jacobian": None,
        }
        for name in RUNS:
            r = raw[name]
            path = outdir / f"run_{name}.png"
            fig, ax = plotting.grid(
                2,
                2,
                f"Run {name}: L1 = {params['L1']:g} m, L2 = {r['L2']:g} m, "
                f"{r['n_iter']} inner steps"
                + (f" (cf. thesis Fig {fig_no[name]})" if fig_no[name] else ""),
                twin=True,
            )
            for j in range(2):
                ax[0, 0].plot(
                    s,
                    q_nom[:, j],
                    color=plotting.COLORS["nominal"],
                    lw=1,
                    label="nominal" if j == 0 else None,
                )
                ax[0, 0].plot(s, r["q"][:, j], "--", lw=1, label=f"q{j + 1} realised")
            ax[0, 0].set(xlabel="s [1]", ylabel="q [rad]", title="joint coordinates")
            ax[0, 0].legend(fontsize=7)
            for c in range(2):
                ax[0, 1].plot(
                    s,
                    r["x_nom"][:, c],
                    color=plotting.COLORS["nominal"],
                    lw=1,
                    label="nominal" if c == 0 else None,
                )
                fill_envelope(
                    ax[0, 1],
                    s,
                    r["x"][:, c],
                    _blocks(len(s)),
                    plotting.COLORS["realised"],
                    "realised (min-max per block)" if c == 0 else None,
                    0.5,
                )
            ax[0, 1].set(xlabel="s [1]", ylabel="x1, x2 [m]", title="end point (envelope)")
            ax[0, 1].legend(fontsize=7)
            ax[1, 0].semilogy(
                s,
                np.maximum(r["pos_err"], 1e-16),
                color=plotting.COLORS["realised"],
                lw=1,
                label="position error",
            )
            ax[1, 0].semilogy(
                s,
                np.maximum(r["crit"], 1e-16),
                color=plotting.COLORS["nominal"],
                lw=1,
                label="distance to critical set",
            )
            ax[1, 0].axhline(params["err_threshold"], ls=":", color="k")
            ax[1, 0].set(
                xlabel="s [1]",
                ylabel="[m]",
                title="error and distance to the nearest critical point",
            )
            ax[1, 0].legend(fontsize=7)
            ax[1, 1].plot(s, r["sigma_changes"], lw=0.8, label="σ changes per point")
            ax2 = ax[1, 1].twinx()
            ax2.plot(s, r["joint_step"], color="tab:orange", lw=0.8, label="joint step")
            ax2.set_ylabel("joint step [rad]")
            ax[1, 1].set(
                xlabel="s [1]", ylabel="σ changes [1]", title="σ changes and per-point joint step"
            )
            plotting.save(fig, path)
            figs.append(
                {
                    "file": path.name,
                    "thesis_figure": fig_no[name],
                    "caption": f"Run {name}: joints, end point (the realised range within "
                    f"each block of {_block_length(len(s))} points), error against the distance "
                    "to the nearest critical point, σ changes and joint step per point.",
                }
            )
        return figs


def _comparison_figures(raw, s, q_nom, params, outdir):
    """Figs 4.11-4.14: the L1 = L2 = 1 m runs side by side (J solution, raw σ, smoothed σ)."""
    trio = (
        ("L1.0-jacobian", "with J (FPT-Jᵀ)"),
        ("L1.0-raw", "σ, no smoothing"),
        ("L1.0-smooth", "σ, smoothed"),
    )
    figs = []
    path = outdir / "joints_L1.0.png"
    fig, ax = plotting.grid(
        1,
        3,
        "Joint coordinates, L1 = L2 = 1 m: generating (nominal) and computed (thesis Fig 4.11)",
        size=(14, 4.5),
    )
    for c, (name, label) in enumerate(trio):
        for j in range(2):
            ax[0, c].plot(
                s,
                q_nom[:, j],
                color=plotting.COLORS["nominal"],
                lw=1,
                label="nominal" if j == 0 else None,
            )
            ax[0, c].plot(s, raw[name]["q"][:, j], "--", lw=1, label=f"q{j + 1} computed")
        ax[0, c].set(xlabel="s [1]", ylabel="q [rad]", title=label)
    ax[0, 0].legend(fontsize=7)
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": "4.11",
            "caption": "Generating and computed joint coordinates: with J, σ without and with "
            "smoothing.",
        }
    )
    path = outdir / "cartesian_L1.0.png"
    fig, ax = plotting.grid(
        2,
        3,
        "End point x1, x2, L1 = L2 = 1 m: nominal and realised (thesis Fig 4.12)",
        size=(14, 8.0),
    )
    blocks = _blocks(len(s))
    sl = _excerpt_window(raw["L1.0-raw"]["joint_step"])
    for c, (name, label) in enumerate(trio):
        for k, colour in enumerate((plotting.COLORS["realised"], plotting.COLORS["optimised"])):
            x = raw[name]["x"][:, k]
            ax[0, c].plot(s, raw[name]["x_nom"][:, k], color=plotting.COLORS["nominal"], lw=1)
            fill_envelope(
                ax[0, c], s, x, blocks, colour, f"x{k + 1} realised (min-max per block)", 0.5
            )
            ax[1, c].plot(s[sl], raw[name]["x_nom"][sl, k], color=plotting.COLORS["nominal"], lw=1)
            ax[1, c].plot(
                s[sl], x[sl], ".--", color=colour, ms=4, lw=0.8, label=f"x{k + 1} realised"
            )
        ax[0, c].set(xlabel="s [1]", ylabel="x [m]", title=f"{label}: envelope")
        ax[1, c].set(
            xlabel="s [1]",
            ylabel="x [m]",
            title=f"{label}: {sl.stop - sl.start} points, one by one",
        )
    ax[0, 0].plot([], [], color=plotting.COLORS["nominal"], lw=1, label="nominal")
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].legend(fontsize=7)
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": "4.12",
            "caption": "Nominal and realised end-point coordinates of the three L1 = L2 = 1 m "
            f"runs — top: the realised range within each block of {_block_length(len(s))} "
            "points over the run (the unsmoothed σ solution jumps from point to point: drawn "
            "point by point it fills the axes); bottom: the points around the unsmoothed run's "
            "largest per-point joint step, one by one.",
        }
    )
    path = outdir / "errors_L1.0.png"
    fig, ax = plotting.grid(
        1,
        3,
        "Position error and distance to the critical set, L1 = L2 = 1 m (thesis Fig 4.13)",
        size=(14, 4.5),
    )
    for c, (name, label) in enumerate(trio):
        ax[0, c].semilogy(
            s,
            np.maximum(raw[name]["pos_err"], 1e-16),
            color=plotting.COLORS["realised"],
            lw=1,
            label="position error",
        )
        ax[0, c].semilogy(
            s,
            np.maximum(raw[name]["crit"], 1e-16),
            color=plotting.COLORS["nominal"],
            lw=1,
            label="distance to critical set",
        )
        ax[0, c].axhline(params["err_threshold"], ls=":", color="k")
        ax[0, c].set(xlabel="s [1]", ylabel="[m]", title=label)
    ax[0, 0].legend(fontsize=7)
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": "4.13",
            "caption": "Position error against s with the nominal's distance from the nearest "
            "critical point; dotted: 1 cm.",
        }
    )
    path = outdir / "sigma_changes.png"
    fig, ax = plotting.grid(
        2,
        1,
        "σ changes per point, L1 = L2 = 1 m: top no smoothing, bottom smoothed (thesis Fig 4.14)",
        size=(10, 6),
    )
    for r, name in enumerate(("L1.0-raw", "L1.0-smooth")):
        ax[r, 0].plot(s, raw[name]["sigma_changes"], lw=0.8)
        ax[r, 0].set(xlabel="s [1]", ylabel="σ changes [1]", title=name)
    plotting.save(fig, path)
    figs.append(
        {
            "file": path.name,
            "thesis_figure": "4.14",
            "caption": "Number of σ sign changes in each point's 15 inner steps, without (top) "
            "and with (bottom) smoothing.",
        }
    )
    return figs


#: envelopes over the run show about this many blocks of consecutive points
ENVELOPE_BLOCKS = 200
#: points in the figures' excerpt
EXCERPT_POINTS = 40


def _block_length(n: int) -> int:
    return max(1, n // ENVELOPE_BLOCKS)


def _blocks(n: int) -> np.ndarray:
    """Block index of each of n points: blocks of :func:`_block_length` consecutive points."""
    return np.arange(n) // _block_length(n)


def _excerpt_window(joint_step) -> slice:
    """EXCERPT_POINTS consecutive points centred on the largest per-point joint step."""
    js = np.asarray(joint_step)
    start = min(max(int(np.argmax(js)) - EXCERPT_POINTS // 2, 0), max(len(js) - EXCERPT_POINTS, 0))
    return _excerpt(np.arange(len(js)), EXCERPT_POINTS, start)


def _metrics(rep, crit, p) -> dict:
    bad = rep["pos_err"] > p["err_threshold"]
    return {
        "pos_err_median": float(np.median(rep["pos_err"])),
        "pos_err_max": float(np.max(rep["pos_err"])),
        "frac_err_gt_1cm": float(np.mean(bad)),
        "crit_dist_of_failures_median": float(np.median(crit[bad])) if bad.any() else float("nan"),
        "crit_dist_of_failures_max": float(np.max(crit[bad])) if bad.any() else float("nan"),
        "crit_dist_median": float(np.median(crit)),
        "joint_step_max": float(np.max(rep["joint_step"])),
        "sigma_changes_max": float(np.max(rep["sigma_changes"])),
        "sigma_changes_mean": float(np.mean(rep["sigma_changes"])),
        "inner_iterations_total": float(np.sum(rep["iterations"])),
        "points": float(len(crit)),
    }


def _dataset(s, q_nom, x_nom, rep, crit, L1, L2, kind, A, n_iter, dq_max) -> xr.Dataset:
    data = {
        "q": (
            ("s", "joint"),
            rep["q"],
            {"units": "rad", "long_name": "joint coordinates after each point"},
        ),
        "q_nominal": (
            ("s", "joint"),
            q_nom,
            {"units": "rad", "long_name": "nominal joints (fixed, not the thesis's)"},
        ),
        "x_nom": (("s", "row"), x_nom, {"units": "m", "long_name": "nominal end point (x1, x2)"}),
        "x": (("s", "row"), rep["x"], {"units": "m", "long_name": "achieved end point"}),
        "pos_err": ("s", rep["pos_err"], {"units": "m", "long_name": "position error"}),
        "ori_err": (
            "s",
            rep["ori_err"],
            {"units": "rad", "long_name": "orientation error (0: planar position task)"},
        ),
        "joint_step": (
            "s",
            rep["joint_step"],
            {"units": "rad", "long_name": "max_i |q_i(s) - q_i(previous s)|"},
        ),
        "inner_step_max": (
            "s",
            rep["inner_step_max"],
            {"units": "rad", "long_name": "largest inner joint step of the point"},
        ),
        "inner_iterations": ("s", rep["iterations"], {"units": "1"}),
        "sigma_changes": (
            "s",
            rep["sigma_changes"],
            {"units": "1", "long_name": "σ changes in the point's inner steps"},
        ),
        "rotation_angle": (
            "s",
            rep["rotation"],
            {"units": "rad", "long_name": "abstract rotation (0: not used)"},
        ),
        "critical_distance": (
            "s",
            crit,
            {"units": "m", "long_name": "distance of x_nom from the nearest critical point"},
        ),
    }
    ds = xr.Dataset(
        data,
        coords={
            "s": ("s", s, {"units": "1", "long_name": "path parameter"}),
            "joint": ("joint", np.arange(1, 3), {"units": "1"}),
            "row": ("row", np.arange(2), {"units": "1"}),
        },
    )
    ds.attrs.update(
        L1_m=L1,
        L2_m=L2,
        solver=kind,
        A=A,
        n_iter=n_iter,
        dq_max_rad=dq_max,
        smoothing="per_point" if kind == "smooth" else "none",
    )
    return ds


EXPERIMENT = Ik2DofJacobianFree()
