"""Experiment ``vdp-fpi-rhc`` — thesis §3.4, Table 3.1, Figs 3.1–3.5.

Adaptive receding-horizon control of the van der Pol oscillator (3.4) whose horizon problem
(3.5) is solved by the fixed point iteration on ∇Φ in its Jᵀ form (the "original algorithm",
:class:`banach.control.fpi.FPIJacobianTranspose`): Δt = 1e-3 s, horizons of G = 10 grid points
(N = 8 control steps, 8 free positions, 8 controls, 8 multipliers), φ(ξ) = ξ/2 + 0.3, 100 inner
iterations, A_x = 0.5 m, α_x = 6.1, A_u = 100 N, α_u = 8, B_u = 100, no terminal term; the
optimised trajectory is tracked by the PD law ẍ_des = ẍ_opt + 2Λ(ẋ_opt − ẋ) + Λ²(x_opt − x),
Λ = 2 1/s, deformed by Dineva's transformation with A_dc = −0.5 from the 2nd horizon on.

Runs: ``aopt-1e-5`` (Fig 3.1), ``aopt-1e-2`` (Figs 3.2, 3.3, 3.5), ``aopt-1e-2-nonadaptive``
(Fig 3.4: the same law without deformation), and one run with the other convention for the
tracked derivative of x_opt (``opt_derivative``, see below). Every horizon of every run is also
solved by the reference NLP solver from the same start (batched, after the run), so the FPI point
is compared with the feasible optimum: objective gap, constraint residual, distance.

Choices the thesis leaves open (docs/decisions.md): the nominal is the trajectory
generator of Table 3.1 driven by F = 300 N from rest at x = 0 (it rises to 3.7 m at 0.39 s and
settles at 2.10 m in the damped region x² > d), the plant starts on it; 10 s simulated (quick:
1 s); u_ini = 50 N (the value §3.7 gives "with the same parameters"); each horizon's FPI starts
from the previous horizon's controls with the positions shot from them and λ = 0
(``init="shoot"``); the adaptive layer tracks x_opt with the grid's second difference as ẍ_opt
(``opt_derivative="differences"``; ``"model"`` is the approximate model's f̌(x_opt, u_opt)).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import plotting
from ..batch import batched
from ..control.adaptive import AdaptiveController
from ..control.fpi import (
    INITS,
    FPIJacobianTranspose,
    Recorded,
    compare_with_reference,
)
from ..control.horizon import HorizonContext, HorizonProblem
from ..control.rhc import RecedingHorizon, RHCResult
from ..control.solvers import STATUS_NAMES, ReferenceNLP
from ..costs import Power
from ..fpt import Dineva, phi_atanh, phi_linear
from ..integrate import get_integrator, simulate_open_loop
from ..models.vanderpol import VDP_APPROX, VDP_EXACT, VanDerPol
from ..solve import report_fields
from ..tracking import TrackingLaw
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

THESIS = "§3.4"
PHIS = {"linear": phi_linear, "atanh": phi_atanh}
DERIVATIVES = ("differences", "model")


# ------------------------------------------------------------------------------------------------
# pieces shared with vdp-sigma-rhc
# ------------------------------------------------------------------------------------------------
def generator_nominal(p: dict, n_steps: int) -> np.ndarray:
    """The nominal: Table 3.1's trajectory generator under the constant force F_gen (Euler, Δt).

    Returns the states (n_steps + 1, 2) from (x0_gen, v0_gen).
    """
    gen = VanDerPol(m=p["gen_m"], k=p["gen_k"], b=p["gen_b"], d=p["gen_d"], c=p["gen_c"], e=p["gen_e"])
    u = jnp.full((n_steps, 1), p["F_gen"], dtype=jnp.float64)
    return np.asarray(simulate_open_loop(gen, jnp.array([p["x0_gen"], p["v0_gen"]]), u, p["dt"]))


def generator_params() -> tuple[Param, ...]:
    return (
        Param("F_gen", 300.0, "N", "constant force driving the trajectory generator (§3.4)"),
        Param("x0_gen", 0.0, "m", "generator's initial position (not in the thesis; the plant starts here too)"),
        Param("v0_gen", 0.0, "m/s", "generator's initial velocity (not in the thesis)"),
        Param("gen_m", 3.0, "kg", "generator m (Table 3.1)", low=0, low_inclusive=False),
        Param("gen_k", 140.0, "N/m", "generator k (Table 3.1)"),
        Param("gen_b", 2.0, "N·s/m³", "generator b (Table 3.1)"),
        Param("gen_d", 3.0, "m²", "generator d (Table 3.1)"),
        Param("gen_c", 0.6, "N/m³", "generator c (Table 3.1)"),
        Param("gen_e", 1.0, "1", "generator e (Table 3.1)", exclude=(0.0,)),
    )


def f64(v):
    return jnp.asarray(v, dtype=jnp.float64)


def comparison_batch(problem, solver, rep: dict, reference: ReferenceNLP):
    """Every horizon of a run solved by ``reference`` from the FPI's start; a numpy dict.

    ``rep`` is an RHC run's stacked :class:`RecordedReport`. The horizons go through one
    compiled ``lax.map`` (:func:`banach.batch.batched` with ``chunk=1``: sequential, since a vmapped
    Newton solver compiles 3-4x longer); runs of equal structure and length share it (the
    problem's and solver's arrays are traced). Horizons after a divergence are frozen copies;
    callers mask them.
    """
    args = tuple(jnp.asarray(rep[k]) for k in ("t0", "x0", "y_nom", "z_start", "z"))
    t0 = time.perf_counter()
    fpi = (solver.A_opt, solver.n_iter, solver.phi, jnp.asarray(solver.uses_sigma))
    out = jax.tree_util.tree_map(np.asarray, report_fields(_compare(problem, fpi, reference, *args)))
    return out, time.perf_counter() - t0


def _compare_one(problem, fpi, reference, t0, x0, y_nom, z_start, z):
    A, n_iter, phi, sigma_form = fpi
    return compare_with_reference(problem, HorizonContext(t0, x0, y_nom), z_start, z, A, n_iter, phi,
                                  sigma_form, reference)


_compare = batched(_compare_one, in_axes=(None, None, None, 0, 0, 0, 0, 0), chunk=1)


def _rms(x) -> float:
    x = np.asarray(x)
    with np.errstate(over="ignore"):  # a run that blew up: x**2 overflows, its RMS is inf (a result)
        return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _med(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _max(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else float("nan")


def _ratio(a, b):
    return float(a / b) if np.isfinite(a) and np.isfinite(b) and b > 0 else None


def valid_horizons(r: RHCResult) -> np.ndarray:
    """Horizons whose every step is valid (before any divergence)."""
    H = r.reports["status"].shape[0]
    return r.valid.reshape(H, -1).all(axis=1)


def run_metrics(r: RHCResult, cmp: dict | None, valid_h: np.ndarray) -> dict:
    """The metrics of issue 4 for one FPI run (medians over the valid horizons)."""
    rep = {k: np.asarray(v)[valid_h] for k, v in r.reports.items()}
    cmp = None if cmp is None else {k: np.asarray(a)[valid_h] for k, a in cmp.items()}
    v = r.valid
    n = r.y_ref.shape[1]  # degrees of freedom: the RMS and max run over all of them
    x, x_opt, x_ref = r.x[v, :n], r.x_opt[v, :n], r.y_ref[v]
    first, last = rep["grad_norm_first"], rep["grad_norm"]
    out = {
        "grad_norm_first": _med(first),
        "grad_norm_last": _med(last),
        "grad_reduction": _med(first / last) if first.size else float("nan"),
        "grad_last_over_first": _med(last / first) if first.size else float("nan"),
        "constraint_residual_max": _max(rep["constraint_residual"]),
        "constraint_residual_median": _med(rep["constraint_residual"]),
        "tracking_rms": _rms(x_ref - x),
        "opt_tracking_rms": _rms(x_opt - x),
        "nominal_opt_max": _max(np.abs(x_ref - x_opt)),
        "nominal_opt_rms": _rms(x_ref - x_opt),
        "sigma_changes_total": float(np.sum(rep["sigma_changes"])) if first.size else float("nan"),
        "sigma_changes_max": _max(rep["sigma_changes"]),
        "u_max_abs": _max(np.abs(r.u[v])),
        "horizons": float(valid_h.size),
        "valid_horizons": float(valid_h.sum()),
        "compile_s": r.compile_s,
        "run_s": r.run_s,
    }
    if cmp is not None:
        n = np.sqrt(rep["z"].shape[1]) if rep["z"].ndim == 2 else 1.0
        out |= {
            "stagnation_floor": _med(cmp["stagnation_floor"]),
            "cost_gap_vs_reference": _med(cmp["objective_gap"]),
            "reference_nominal_max": _max(cmp["ref_nominal_distance"]),
            "fpi_nominal_max": _max(cmp["nominal_distance"]),
            "position_distance_median": _med(cmp["position_distance"]),
            "position_distance_max": _max(cmp["position_distance"]),
            "control_distance_median": _med(cmp["control_distance"]),
            "reference_grad_norm_max": _max(cmp["ref_grad_norm"]),
            "reference_optimal_fraction": float(np.mean(np.isin(cmp["ref_status"], (0, 2))))
            if np.size(cmp["ref_status"]) else float("nan"),  # no horizon compared: no mean (and no warning)
            "jtj_condition": _med(cmp["jtj_eig_min"] / cmp["jtj_eig_max"]),
            "jtj_eig_max_median": _med(cmp["jtj_eig_max"]),
            "hess_eig_min_median": _med(cmp["hess_eig_min"]),
            "hess_eig_max_median": _med(cmp["hess_eig_max"]),
            "grad_rms_per_component_first": _med(first / n),
            "grad_rms_per_component_last": _med(last / n),
        }
    return out


def run_dataset(r: RHCResult, cmp: dict | None, valid_h: np.ndarray, problem) -> xr.Dataset:
    """The tracking family (t) and the horizon-diagnostics family (horizon, iteration, node).

    A plant of several degrees of freedom adds the dimension ``dof`` to its per-step and per-node
    variables (OUTPUTS.md), and ``input`` to the controls when n_u differs from the DoF count.
    """
    v = r.valid
    rep = {k: np.asarray(a)[valid_h] for k, a in r.reports.items()}
    cmp = None if cmp is None else {k: np.asarray(a)[valid_h] for k, a in cmp.items()}
    H = int(valid_h.sum())
    N, n, n_u = problem.horizon, problem.n, problem.n_u
    in_dim = "dof" if n_u == n else "input"

    def cols(dims, a, dim="dof"):  # drop a single column; else name it
        return (dims, a[..., 0]) if a.shape[-1] == 1 else ((*dims, dim), a)

    a, b, _ = problem.sizes
    data = {
        "x_ref": (*cols(("t",), r.y_ref[v]), {"units": "m", "long_name": "nominal trajectory x_N"}),
        "x_opt": (*cols(("t",), r.x_opt[v, :n]), {"units": "m", "long_name": "optimised trajectory (FPI point's positions)"}),
        "x": (*cols(("t",), r.x[v, :n]), {"units": "m", "long_name": "realised trajectory"}),
        "xdot": (*cols(("t",), r.x[v, n:2 * n]), {"units": "m/s", "long_name": "realised velocity"}),
        "u": (*cols(("t",), r.u[v], in_dim), {"units": "N", "long_name": "exerted control force over (t - dt, t]"}),
        "u_opt": (*cols(("t",), r.u_opt[v], in_dim), {"units": "N", "long_name": "optimised control force (FPI point)"}),
        "xd2_des": (*cols(("t",), r.r_des[v]), {"units": "m/s^2", "long_name": "desired second derivative"}),
        "xd2_def": (*cols(("t",), r.r_def[v]), {"units": "m/s^2", "long_name": "deformed second derivative"}),
        "xd2_real": (*cols(("t",), r.r_real[v]), {"units": "m/s^2", "long_name": "realised second derivative"}),
        "horizon_index": ("t", r.horizon_index[v].astype(np.int32), {"units": "1"}),
        "grad_norm": (("horizon", "iteration"), np.nan_to_num(rep["grad_norm_history"], nan=-1.0),
                      {"units": "1", "long_name": "norm of grad Phi at each inner iteration (-1 after the last)"}),
        "grad_norm_first": ("horizon", rep["grad_norm_first"], {"units": "1", "long_name": "norm of grad Phi at the initial iterate"}),
        "grad_norm_final": ("horizon", rep["grad_norm"], {"units": "1", "long_name": "norm of grad Phi at the FPI point"}),
        "constraint_residual": ("horizon", rep["constraint_residual"], {"units": "m", "long_name": "largest |x_{j+2} - 2x_{j+1} + x_j - dt^2 f| at the FPI point"}),
        "cost": ("horizon", rep["objective"], {"units": "1", "long_name": "objective (no lambda terms) at the FPI point"}),
        "sigma_changes": ("horizon", rep["sigma_changes"].astype(np.int32), {"units": "1", "long_name": "sign changes of sigma in the inner iteration"}),
        "iterations": ("horizon", rep["iterations"].astype(np.int32), {"units": "1"}),
        "solver_status": ("horizon", rep["status"].astype(np.int32), {"units": "1", "long_name": "0 converged (tol), 1 iteration budget used, 3 diverged"}),
        "lambda_opt": (*cols(("horizon", "node"), rep["z"][:, a + b:].reshape(H, N, n)),
                       {"units": "1/m", "long_name": "Lagrange multipliers at the FPI point (position form)"}),
        "u_opt_horizon": (*cols(("horizon", "node"), rep["z"][:, a:a + b].reshape(H, b // n_u, n_u), in_dim),
                          {"units": "N", "long_name": "controls at the FPI point"}),
        "horizon_t0": ("horizon", rep["t0"], {"units": "s", "long_name": "start time of the horizon"}),
    }
    if cmp is not None:
        data |= {
            "eig_min": ("horizon", cmp["hess_eig_min"], {"units": "1", "long_name": "smallest eigenvalue of the Hessian of Phi at the FPI point"}),
            "eig_max": ("horizon", cmp["hess_eig_max"], {"units": "1", "long_name": "largest eigenvalue of the Hessian of Phi at the FPI point"}),
            "jtj_eig_min": ("horizon", cmp["jtj_eig_min"], {"units": "1", "long_name": "smallest eigenvalue of J^T J (J = Hessian of Phi) at the FPI point"}),
            "jtj_eig_max": ("horizon", cmp["jtj_eig_max"], {"units": "1", "long_name": "largest eigenvalue of J^T J at the FPI point"}),
            "stagnation_floor": ("horizon", cmp["stagnation_floor"], {"units": "1", "long_name": "norm of the slow part of grad Phi at the initial iterate (issue 4)"}),
            "nominal_distance": ("horizon", cmp["nominal_distance"], {"units": "m", "long_name": "max |x_N - x| over the free grid points, FPI point"}),
            "reference_cost": ("horizon", cmp["ref_objective"], {"units": "1", "long_name": "objective at the reference optimum (feasible)"}),
            "reference_grad_norm": ("horizon", cmp["ref_grad_norm"], {"units": "1"}),
            "reference_constraint_residual": ("horizon", cmp["ref_constraint_residual"], {"units": "m"}),
            "reference_status": ("horizon", cmp["ref_status"].astype(np.int32), {"units": "1", "long_name": "0 converged, 1 max_iter, 2 stalled at round-off, 3 diverged"}),
            "reference_nominal_distance": ("horizon", cmp["ref_nominal_distance"], {"units": "m", "long_name": "max |x_N - x| over the free grid points, reference optimum"}),
            "cost_gap": ("horizon", cmp["objective_gap"], {"units": "1", "long_name": "(cost_FPI - cost_ref)/|cost_ref|"}),
            "position_distance": ("horizon", cmp["position_distance"], {"units": "m", "long_name": "max |x_FPI - x_ref| on the grid"}),
            "control_distance": ("horizon", cmp["control_distance"], {"units": "N", "long_name": "max |u_FPI - u_ref|"}),
        }
    coords = {}
    if n > 1:
        coords["dof"] = ("dof", np.arange(n, dtype=np.int32), {"units": "1", "long_name": "degree of freedom"})
    if n_u > 1 and n_u != n:
        coords["input"] = ("input", np.arange(n_u, dtype=np.int32), {"units": "1", "long_name": "control input"})
    return xr.Dataset(data, coords=coords | {
        "t": ("t", r.t[v], {"units": "s"}),
        "horizon": ("horizon", np.arange(H, dtype=np.int32), {"units": "1"}),
        "iteration": ("iteration", np.arange(rep["grad_norm_history"].shape[1], dtype=np.int32), {"units": "1"}),
        "node": ("node", np.arange(N, dtype=np.int32), {"units": "1", "long_name": "control step j of the horizon"}),
    })


def evaluate_run(r: RHCResult, problem, solver, reference: ReferenceNLP):
    """Compare every horizon with the reference solver and build the run's result.

    Returns ``(RunResult, comparison, seconds of the comparison)``; the metric ``reference_s``
    holds the time of the comparison and of the metrics.
    """
    t0 = time.perf_counter()
    vh = valid_horizons(r)
    cmp, cmp_s = comparison_batch(problem, solver, r.reports, reference)
    status, where = diverged_summary(r, r.reports["status"])
    metrics = run_metrics(r, cmp, vh)
    metrics["reference_s"] = time.perf_counter() - t0
    ds = run_dataset(r, cmp, vh, problem)
    return RunResult(status=status, diverged_at=where, metrics=metrics, data=ds), cmp, cmp_s


def diverged_summary(r: RHCResult, rep_status: np.ndarray) -> tuple[str, dict | None]:
    if r.diverged_at is None:
        return "ok", None
    d = dict(r.diverged_at)
    h = d["horizon"]
    d["solver_status"] = STATUS_NAMES.get(int(rep_status[h]), "?")
    return "diverged", d


# ------------------------------------------------------------------------------------------------
# figures shared with vdp-sigma-rhc
# ------------------------------------------------------------------------------------------------
def fig_tracking(name: str, r: RHCResult, ds: xr.Dataset, path, title: str, thesis_fig: str | None,
                 eig: str = "jtj") -> dict:
    """Trajectories, differences, ‖∇Φ‖ over the inner iterations, and eigenvalues / σ changes."""
    jtj = eig == "jtj" and "jtj_eig_min" in ds
    fig, ax = plotting.grid(2, 2, title, twin=not jtj and "eig_min" in ds)  # σ changes on a twin axis
    t = ds["t"].values
    a = ax[0, 0]
    a.plot(t, ds["x_ref"], color=plotting.COLORS["nominal"], label="nominal")
    a.plot(t, ds["x_opt"], color=plotting.COLORS["optimised"], label="optimised")
    a.plot(t, ds["x"], "--", color=plotting.COLORS["realised"], label="realised")
    a.set(xlabel="t [s]", ylabel="x [m]", title="trajectories")
    a.legend(fontsize=8)
    a = ax[0, 1]
    a.plot(t, ds["x_ref"] - ds["x_opt"], color=plotting.COLORS["optimised"], label="nominal - optimised")
    a.plot(t, ds["x_opt"] - ds["x"], color=plotting.COLORS["realised"], label="optimised - realised")
    a.set(xlabel="t [s]", ylabel="difference [m]", title="differences")
    a.legend(fontsize=8)
    a = ax[1, 0]
    g = ds["grad_norm"].values
    g = np.where(g < 0, np.nan, g)
    H = g.shape[0]
    step = max(1, H // 25)
    for h in range(0, H, step):
        a.semilogy(np.arange(g.shape[1]), g[h], color="tab:blue", alpha=0.3, lw=0.8)
    if H:
        a.semilogy(np.arange(g.shape[1]), np.nanmedian(g, axis=0), color="k", lw=2, label="median over horizons")
    if "stagnation_floor" in ds and H:
        a.axhline(float(np.median(ds["stagnation_floor"])), color="tab:red", ls=":", label="median stagnation floor")
    a.set(xlabel="inner iteration", ylabel="||grad Phi||", title="reduction of ||grad Phi|| (every horizon)")
    a.legend(fontsize=8)
    a = ax[1, 1]
    th = ds["horizon_t0"].values
    if jtj:
        a.semilogy(th, ds["jtj_eig_max"], color="tab:red", label="max eig J^T J")
        a.semilogy(th, ds["jtj_eig_min"], color="tab:blue", label="min eig J^T J")
        a.set(xlabel="t [s]", ylabel="eigenvalue", title="eigenvalues of J^T J at the FPI point")
    elif "eig_min" in ds:
        a.plot(th, ds["eig_max"], color="tab:red", label="max eig Hessian")
        a.plot(th, ds["eig_min"], color="tab:blue", label="min eig Hessian")
        a.set(xlabel="t [s]", ylabel="eigenvalue", title="eigenvalues of the Hessian of Phi at the FPI point")
        b = a.twinx()
        b.step(th, ds["sigma_changes"], color="k", where="post", lw=0.8, label="sigma changes")
        b.set_ylabel("sigma changes")
        b.legend(fontsize=8, loc="lower right")
    a.legend(fontsize=8)
    plotting.save(fig, path)
    return {"file": path.name, "thesis_figure": thesis_fig,
            "caption": f"Run {name}: nominal, optimised and realised trajectories; their differences; "
                       "||grad Phi|| over the inner iterations of every horizon; eigenvalues at the FPI point."}


def fig_derivatives(name: str, ds: xr.Dataset, path, title: str, thesis_fig: str | None) -> dict:
    fig, ax = plotting.grid(2, 1, title, size=(11.0, 7.0))
    t = ds["t"].values
    for row, sl in enumerate((slice(None), _zoom(t))):
        a = ax[row, 0]
        for key, label, style in (("xd2_des", "desired", "-"), ("xd2_def", "deformed", ":"), ("xd2_real", "realised", "--")):
            a.plot(t[sl], ds[key].values[sl], style, color=plotting.COLORS[label], label=label, lw=1)
        a.set(xlabel="t [s]", ylabel="d2x/dt2 [m/s^2]", title="second time-derivatives" + (" (zoom)" if row else ""))
        a.legend(fontsize=8)
    plotting.save(fig, path)
    return {"file": path.name, "thesis_figure": thesis_fig,
            "caption": f"Run {name}: desired, deformed and realised second derivatives of the adaptive tracking (bottom: zoom)."}


def _zoom(t):
    if len(t) < 10:
        return slice(None)
    mid = len(t) // 2
    w = max(len(t) // 20, 5)
    return slice(mid - w, mid + w)


def fig_reference(result: ExperimentResult, names, path, title: str) -> dict:
    """Solver quality against the reference optimum (beyond the thesis; issue 4 item 4)."""
    fig, ax = plotting.grid(2, 2, title)
    ds_all = result.extra["datasets"]
    for name in names:
        ds = ds_all.get(name)
        if ds is None or "cost_gap" not in ds:
            continue
        th = ds["horizon_t0"].values
        ax[0, 0].plot(th, ds["cost"], label=f"{name}: FPI")
        ax[0, 0].plot(th, ds["reference_cost"], "--", label=f"{name}: reference")
        ax[0, 1].semilogy(th, ds["constraint_residual"], label=name)
        ax[1, 0].plot(th, ds["nominal_distance"], label=f"{name}: FPI")
        ax[1, 0].plot(th, ds["reference_nominal_distance"], "--", label=f"{name}: reference")
        ax[1, 1].plot(th, ds["position_distance"], label=name)
    ax[0, 0].set(xlabel="t [s]", ylabel="objective", title="objective: FPI point vs reference optimum", yscale="log")
    ax[0, 1].set(xlabel="t [s]", ylabel="residual [m]", title="constraint residual of the FPI point")
    ax[1, 0].set(xlabel="t [s]", ylabel="max |x_N - x| [m]", title="distance from the nominal on the grid")
    ax[1, 1].set(xlabel="t [s]", ylabel="max |x_FPI - x_ref| [m]", title="distance FPI point - reference optimum")
    for a in ax.ravel():
        a.legend(fontsize=7)
    plotting.save(fig, path)
    return {"file": path.name, "thesis_figure": None,
            "caption": "Beyond the thesis: each horizon's FPI point against the reference NLP optimum from the same "
                       "start — objectives, the FPI point's constraint residual, distances from the nominal and between the points."}


# ------------------------------------------------------------------------------------------------
# the experiment
# ------------------------------------------------------------------------------------------------
class VdpFpiRhc(Experiment):
    name = "vdp-fpi-rhc"
    thesis_section = "3.4"
    thesis_figures = ("3.1", "3.2", "3.3", "3.4", "3.5")
    summary = "Adaptive RHC of van der Pol with the horizon solved by the fixed point iteration on grad Phi (J^T form)"
    quick_note = "simulated time 1 s instead of 10 s (x 1/10); every other parameter unchanged"
    typical_seconds = 23  # a default (docs/performance.md, \"Experiment times\")
    key_metrics = ("grad_norm_last", "opt_tracking_rms", "nominal_opt_max", "constraint_residual_max")
    params = (
        Param("dt", 1e-3, "s", "time step (Euler)", low=0, low_inclusive=False, high=0.1),
        Param("horizon", 8, "steps", "control steps N per horizon; the thesis's G = N + 2 = 10 grid points "
              "(G < 3, i.e. N < 1, leaves no free point)", low=1, high=1000),
        Param("t_end", 10.0, "s", "simulated time (quick: x 1/10)", low=0, low_inclusive=False, high=1000),
        Param("n_iter", 100, "", "inner FPI iterations per horizon (thesis: 100)", low=1, high=100000),
        Param("tol", 0.0, "", "stop the inner iteration when ||grad Phi|| <= tol; 0 = always n_iter (the thesis)", low=0),
        Param("A_opt_small", -1e-5, "", "A_opt of run aopt-1e-5 (too slow, Fig 3.1)", exclude=(0.0,)),
        Param("A_opt", -1e-2, "", "A_opt of the aopt-1e-2 runs (Figs 3.2-3.5)", exclude=(0.0,)),
        Param("phi", "linear", "", "phi of (2.12): linear xi/2 + 0.3 (thesis) or atanh", choices=tuple(PHIS)),
        Param("A_dc", -0.5, "", "Dineva parameter of the adaptive tracking (§3.4)", exclude=(0.0,)),
        Param("Lambda", 2.0, "1/s", "PD tracking-law rate (§3.4)", low=0, low_inclusive=False),
        Param("A_x", 0.5, "m", "tracking-cost scale", low=0, low_inclusive=False),
        Param("alpha_x", 6.1, "", "tracking-cost exponent", low=0, low_inclusive=False),
        Param("A_u", 100.0, "N", "control-cost scale", low=0, low_inclusive=False),
        Param("alpha_u", 8.0, "", "control-cost exponent", low=0, low_inclusive=False),
        Param("B_u", 100.0, "", "control-cost weight", low=0),
        Param("cost_eps", 1e-6, "", "smoothing of |e/A| at zero error, in units of A", low=0, high=1e-2),
        Param("u_ini", 50.0, "N", "initial guess of the controls (first horizon; later: the previous horizon's)"),
        Param("init", "shoot", "", "initial iterate of each horizon: positions shot from the controls, on the nominal, "
              "or controls from the model's inverse on the nominal", choices=tuple(i for i in INITS if i != "given")),
        Param("opt_derivative", "differences", "", "x_opt's second derivative for the tracking law: the grid's second "
              "difference, or the approximate model f(x_opt, u_opt)", choices=DERIVATIVES),
        *generator_params(),
        Param("adaptive_from", 1, "horizon", "index of the first adaptive horizon (thesis: the 2nd = 1)", low=0),
        Param("integrator", "euler", "", "plant integrator", choices=("euler", "rk4")),
        Param("reference_max_iter", 50, "", "reference NLP solver: Newton iterations per horizon", low=1, high=1000),
        Param("cost_scale", 1.0, "", "factor on the running cost sums (1: the thesis; the Δt/2 check halves it: Riemann sums)", low=0, low_inclusive=False),
    )
    dt_steps = ("horizon",)
    decisions = ("vdp-fpi-rhc", "One loop, two small solver classes", "Jᵀ step by a Hessian-vector product",
                 "The initial iterate of a horizon: the controls given, positions shot, λ = 0 (`init=\"shoot\"`)",
                 "Stagnation floor and spectrum: a diagnostic after the run",
                 "What the adaptive layer tracks from an FPI point: the grid's second difference",
                 "Horizon lengths: G = N + 2")

    def check(self, params):
        for a in ("alpha_x", "alpha_u"):
            if params["cost_eps"] == 0 and params[a] < 2:
                raise BadInput(f"parameter cost_eps=0.0: allowed only when alpha_x and alpha_u are >= 2 "
                               f"(got {a}={params[a]!r}; |e/A|^alpha has no finite Hessian at 0 below 2)")
        steps = round(params["t_end"] / params["dt"])
        if steps < params["horizon"]:
            raise BadInput(f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                           f"(horizon·dt = {params['horizon'] * params['dt']:g} s)")

    # ------------------------------------------------------------------------------------
    def problem(self, p):
        return HorizonProblem(
            model=VDP_APPROX, dt=p["dt"], horizon=p["horizon"],
            tracking=Power(p["A_x"], p["alpha_x"], eps=p["cost_eps"]),
            control=Power(p["A_u"], p["alpha_u"], eps=p["cost_eps"]), control_weight=p["B_u"],
            difference_tracking=p["opt_derivative"] == "differences",
            running_cost_scale=p["cost_scale"])

    def plans(self, p):
        other = "model" if p["opt_derivative"] == "differences" else "difference"
        base = p["opt_derivative"] == "differences"
        return {  # name: (A_opt, adaptive, differences)
            "aopt-1e-5": (p["A_opt_small"], True, base),
            "aopt-1e-2": (p["A_opt"], True, base),
            "aopt-1e-2-nonadaptive": (p["A_opt"], False, base),
            f"aopt-1e-2-{other}-derivative": (p["A_opt"], True, not base),
        }

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 10 if quick else p["t_end"]
        N = p["horizon"]
        n_h = max(round(t_end / p["dt"]) // N, 1)
        nominal = generator_nominal(p, n_h * N + N + 4)
        x0 = nominal[0]
        tol, fpi_loop = p["tol"], "while" if p["tol"] > 0 else "scan"
        reference = ReferenceNLP(max_iter=p["reference_max_iter"])
        plans = self.plans(p)
        runs, raw, cmps, datasets = {}, {}, {}, {}
        compile_s = run_s = 0.0
        progress.start(len(plans), "vdp-fpi-rhc runs")
        for name, (A, adaptive, diff) in plans.items():
            problem = eqx.tree_at(lambda q: q.difference_tracking, self.problem(p), jnp.asarray(diff))
            solver = FPIJacobianTranspose(f64(A), phi=PHIS[p["phi"]], n_iter=p["n_iter"], tol=tol, loop=fpi_loop, start_from=p["init"])
            law = TrackingLaw(p["Lambda"], order=2)
            ctrl = AdaptiveController(VDP_APPROX, law, Dineva(f64(p["A_dc"]), PHIS[p["phi"]]))
            # the non-adaptive run: the same law with the deformation never switched on
            loop = RecedingHorizon(VDP_EXACT, problem, Recorded(solver), ctrl, adaptive=True,
                                   adaptive_from=p["adaptive_from"] if adaptive else n_h,
                                   step=get_integrator(p["integrator"]))
            r = loop.run(x0, nominal[:, :1], n_h, u_init=p["u_ini"])
            runs[name], cmp, cmp_s = evaluate_run(r, problem, solver, reference)
            compile_s += r.compile_s
            run_s += r.run_s + cmp_s
            raw[name], cmps[name], datasets[name] = r, cmp, runs[name].data
            progress.advance(1)
        return ExperimentResult(runs=runs, extra={"raw": raw, "cmp": cmps, "datasets": datasets, "plans": plans},
                                compile_s=compile_s, run_s=run_s)

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        slow, fast, nonad = m["aopt-1e-5"], m["aopt-1e-2"], m["aopt-1e-2-nonadaptive"]
        out = []
        fl = fast.get("stagnation_floor", float("nan"))
        r = _ratio(fast["grad_norm_last"], fl)
        out.append(claim(
            "aopt-1e-2-reaches-stagnation-floor",
            "A_opt = -1e-2: the median final ||grad Phi|| is within a factor 1.5 of the median stagnation floor; "
            "measured: max(final/floor, floor/final)",
            "§3.4, Figs 3.2 and 3.5", "||grad Psi|| went down from the value 15 to ≈0.13 ... the minimal eigenvalue is 0, "
            "therefore the theoretically expected occurrence of 'stagnation' was substantiated",
            None if r is None else max(r, 1 / r), "<=", 1.5,
            note=f"median ||grad Phi||: first {fast['grad_norm_first']:.3g}, last {fast['grad_norm_last']:.3g}, "
                 f"floor {fl:.3g} (thesis: 15 -> 0.13)"))
        rr = _ratio(fast["grad_reduction"], slow["grad_reduction"])
        out.append(claim(
            "aopt-1e-2-reduces-5x-more-than-1e-5",
            "the median reduction factor ||grad Phi||_first/||grad Phi||_last of A_opt = -1e-2 is at least 5x that of "
            "A_opt = -1e-5; measured: their ratio",
            "§3.4, Figs 3.1-3.2", "the internal iteration did not result in good improvement of grad Psi (-1e-5) ... "
            "went down from the value 15 to ≈0.13 (-1e-2)", rr, ">=", 5.0,
            note=f"median reduction factors: {fast['grad_reduction']:.3g} (-1e-2), {slow['grad_reduction']:.3g} (-1e-5)"))
        out.append(claim(
            "aopt-1e-5-barely-moves",
            "A_opt = -1e-5 barely moves ||grad Phi||: the median ||grad Phi||_last/||grad Phi||_first stays >= 0.5",
            "§3.4, Fig 3.1", "the internal iteration did not result in good improvement of grad Psi",
            slow["grad_last_over_first"], ">=", 0.5,
            note=f"median ||grad Phi||: first {slow['grad_norm_first']:.3g}, last {slow['grad_norm_last']:.3g}"))
        out.append(claim(
            "jtj-ill-conditioned",
            "A_opt = -1e-2: the median over horizons of lambda_min/lambda_max of J^T J at the FPI point is below 1e-6",
            "§3.4, Fig 3.5 (LHS)", "the minimal eigenvalue is 0", fast.get("jtj_condition"), "<", 1e-6,
            note=f"median lambda_max(J^T J) = {fast.get('jtj_eig_max_median', float('nan')):.3g}"))
        ra = _ratio(nonad["opt_tracking_rms"], fast["opt_tracking_rms"])
        out.append(claim(
            "adaptive-beats-nonadaptive",
            "A_opt = -1e-2: the realised trajectory follows x_opt more closely with the adaptive deformation than "
            "without; measured: RMS(x_opt - x) non-adaptive / adaptive",
            "§3.4, Fig 3.4", "without dynamic adaptivity ... the realized trajectory even does not approach the optimized one",
            ra, ">", 1.0,
            note=f"RMS(x_opt - x): adaptive {fast['opt_tracking_rms']:.3g} m, non-adaptive {nonad['opt_tracking_rms']:.3g} m"))
        ref_max = fast.get("reference_nominal_max", float("nan"))
        out.append(claim(
            "aopt-1e-2-x-opt-within-A_x",
            "A_opt = -1e-2: max |x_N - x_opt| over the run stays within A_x (reported with the FPI point's "
            "constraint residual and the feasible optimum's distance)",
            "§3.4, Fig 3.2", "the tracking error is practically kept under 0.5 m that is compatible with the setting A_x = 0.5 m",
            fast["nominal_opt_max"], "<=", params["A_x"],
            note=(f"max |x_N - x_opt| = {fast['nominal_opt_max']:.3g} m at a largest constraint residual of "
                  f"{fast['constraint_residual_max']:.3g} m (median {fast['constraint_residual_median']:.3g} m); "
                  f"the reference optimum of the same horizons stays up to {ref_max:.3g} m from the nominal on the grid "
                  f"(FPI point: {fast.get('fpi_nominal_max', float('nan')):.3g} m). The FPI point is infeasible: "
                  f"it is close to the nominal because it does not satisfy the dynamics; "
                  f"median objective gap to the optimum {fast.get('cost_gap_vs_reference', float('nan')):.3g}.")))
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, ds = result.extra["raw"], result.extra["datasets"]
        figs = [
            fig_tracking("aopt-1e-5", raw["aopt-1e-5"], ds["aopt-1e-5"], outdir / "tracking_aopt-1e-5.png",
                         "Trajectory tracking, A_opt = -1e-5 (thesis Fig 3.1)", "3.1"),
            fig_tracking("aopt-1e-2", raw["aopt-1e-2"], ds["aopt-1e-2"], outdir / "tracking_aopt-1e-2.png",
                         "Trajectory tracking, A_opt = -1e-2 (thesis Fig 3.2)", "3.2"),
            fig_derivatives("aopt-1e-2", ds["aopt-1e-2"], outdir / "derivatives_aopt-1e-2.png",
                            "Second derivatives of the adaptive tracking, A_opt = -1e-2 (thesis Fig 3.3)", "3.3"),
            fig_tracking("aopt-1e-2-nonadaptive", raw["aopt-1e-2-nonadaptive"], ds["aopt-1e-2-nonadaptive"],
                         outdir / "tracking_aopt-1e-2-nonadaptive.png",
                         "Trajectory tracking without dynamic adaptivity, A_opt = -1e-2 (thesis Fig 3.4)", "3.4"),
            self._fig_spectrum(ds["aopt-1e-2"], outdir / "eigenvalues_multipliers_aopt-1e-2.png"),
            fig_reference(result, ("aopt-1e-5", "aopt-1e-2"), outdir / "reference_comparison.png",
                          "FPI points against the reference optimum (beyond the thesis)"),
        ]
        other = next(n for n in ds if n.endswith("-derivative"))
        figs.append(fig_tracking(other, raw[other], ds[other], outdir / f"tracking_{other}.png",
                                 f"Trajectory tracking, run {other} (the other x_opt derivative convention)", None))
        return figs

    def _fig_spectrum(self, ds, path):
        fig, ax = plotting.grid(2, 2, "Eigenvalues of J^T J, multipliers and controls, A_opt = -1e-2 (thesis Fig 3.5)")
        th = ds["horizon_t0"].values
        ax[0, 0].semilogy(th, ds["jtj_eig_max"], color="tab:red", label="max")
        ax[0, 0].semilogy(th, ds["jtj_eig_min"], color="tab:blue", label="min")
        ax[0, 0].set(xlabel="t [s]", ylabel="eigenvalue of J^T J", title="eigenvalues of J^T J at the FPI point")
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].semilogy(th, ds["jtj_eig_min"] / ds["jtj_eig_max"], color="k")
        ax[0, 1].set(xlabel="t [s]", ylabel="min/max", title="condition lambda_min/lambda_max of J^T J")
        lam = ds["lambda_opt"].values
        for j in range(lam.shape[1]):
            ax[1, 0].plot(th, lam[:, j], lw=0.7)
        ax[1, 0].set(xlabel="t [s]", ylabel="lambda [1/m]", title="Lagrange multipliers (every node)")
        t = ds["t"].values
        ax[1, 1].plot(t, ds["u"], color=plotting.COLORS["realised"], lw=0.7, label="exerted u")
        ax[1, 1].plot(t, ds["u_opt"], color=plotting.COLORS["optimised"], label="u_opt (FPI)")
        ax[1, 1].set(xlabel="t [s]", ylabel="u [N]", title="control forces")
        ax[1, 1].legend(fontsize=8)
        plotting.save(fig, path)
        return {"file": path.name, "thesis_figure": "3.5",
                "caption": "Run aopt-1e-2: extreme eigenvalues of J^T J at each horizon's FPI point and their ratio; "
                           "the Lagrange multipliers and the control forces (optimised and exerted)."}


EXPERIMENT = VdpFpiRhc()
