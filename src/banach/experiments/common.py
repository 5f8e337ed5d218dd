"""What several experiments share: the fixed-point RHC runs' evaluation (metrics, datasets,
reference comparisons), their figures, the van der Pol generator nominal, small statistics, and
the parameters two experiments declare alike (:data:`FPI_RHC_PARAMS`: §3.4's, for vdp-fpi-rhc
and duffing-fpi-rhc; :data:`SIGMA_RHC_PARAMS`: §3.7's, for vdp-sigma-rhc and coupled-vdp-rhc).

Used by vdp-fpi-rhc, vdp-sigma-rhc, duffing-fpi-rhc and coupled-vdp-rhc (thesis Ch. 3); imports
only the library and :mod:`banach.experiments.base`.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import plotting
from .._checks import as_f64
from ..batch import batched
from ..control.fpi import INITS, compare_with_reference
from ..control.horizon import HorizonContext
from ..control.rhc import RHCResult
from ..control.solvers import DIVERGED, STATUS_NAMES, ReferenceNLP
from ..fpt import phi_atanh, phi_linear
from ..integrate import simulate_open_loop
from ..models.vanderpol import VanDerPol
from ..solve import report_fields
from .base import ExperimentResult, Param, RunResult


PHIS = {"linear": phi_linear, "atanh": phi_atanh}
DERIVATIVES = ("differences", "model")


# ------------------------------------------------------------------------------------------------
# pieces shared with vdp-sigma-rhc
# ------------------------------------------------------------------------------------------------
def generator_nominal(p: dict, n_steps: int) -> np.ndarray:
    """The nominal: Table 3.1's trajectory generator under the constant force F_gen (Euler, Δt).

    Returns the states (n_steps + 1, 2) from (x0_gen, v0_gen).
    """
    gen = VanDerPol(
        m=p["gen_m"], k=p["gen_k"], b=p["gen_b"], d=p["gen_d"], c=p["gen_c"], e=p["gen_e"]
    )
    u = jnp.full((n_steps, 1), p["F_gen"], dtype=jnp.float64)
    return np.asarray(simulate_open_loop(gen, jnp.array([p["x0_gen"], p["v0_gen"]]), u, p["dt"]))


def generator_params() -> tuple[Param, ...]:
    return (
        Param("F_gen", 300.0, "N", "constant force driving the trajectory generator (§3.4)"),
        Param(
            "x0_gen",
            0.0,
            "m",
            "generator's initial position (not in the thesis; the plant starts here too)",
        ),
        Param("v0_gen", 0.0, "m/s", "generator's initial velocity (not in the thesis)"),
        Param("gen_m", 3.0, "kg", "generator m (Table 3.1)", low=0, low_inclusive=False),
        Param("gen_k", 140.0, "N/m", "generator k (Table 3.1)"),
        Param("gen_b", 2.0, "N·s/m³", "generator b (Table 3.1)"),
        Param("gen_d", 3.0, "m²", "generator d (Table 3.1)"),
        Param("gen_c", 0.6, "N/m³", "generator c (Table 3.1)"),
        Param("gen_e", 1.0, "1", "generator e (Table 3.1)", exclude=(0.0,)),
    )


f64 = as_f64  # the one float64 converter (banach._checks)


#: vdp-fpi-rhc's parameters (§3.4) that duffing-fpi-rhc or vdp-sigma-rhc declare alike (names,
#: defaults, units, ranges)
FPI_RHC_PARAMS = {
    "dt": Param("dt", 1e-3, "s", "time step (Euler)", low=0, low_inclusive=False, high=0.1),
    "A_u": Param("A_u", 100.0, "N", "control-cost scale", low=0, low_inclusive=False),
    "alpha_u": Param("alpha_u", 8.0, "", "control-cost exponent", low=0, low_inclusive=False),
    "B_u": Param("B_u", 100.0, "", "control-cost weight", low=0),
    "t_end": Param(
        "t_end",
        10.0,
        "s",
        "simulated time (quick: x 1/10)",
        low=0,
        low_inclusive=False,
        high=1000,
    ),
    "n_iter": Param(
        "n_iter", 100, "", "inner FPI iterations per horizon (thesis: 100)", low=1, high=100000
    ),
    "tol": Param(
        "tol",
        0.0,
        "",
        "stop the inner iteration when ||grad Phi|| <= tol; 0 = always n_iter (the thesis)",
        low=0,
    ),
    "phi": Param(
        "phi",
        "linear",
        "",
        "phi of (2.12): linear xi/2 + 0.3 (thesis) or atanh",
        choices=tuple(PHIS),
    ),
    "cost_scale": Param(
        "cost_scale",
        1.0,
        "",
        "factor on the running cost sums (1: the thesis; the Δt/2 check halves it: Riemann sums)",
        low=0,
        low_inclusive=False,
    ),
    "init": Param(
        "init",
        "shoot",
        "",
        "initial iterate of each horizon: positions shot from the controls, on the nominal, "
        "or controls from the model's inverse on the nominal",
        choices=tuple(i for i in INITS if i != "given"),
    ),
    "opt_derivative": Param(
        "opt_derivative",
        "differences",
        "",
        "x_opt's second derivative for the tracking law: the grid's second "
        "difference, or the approximate model f(x_opt, u_opt)",
        choices=DERIVATIVES,
    ),
    "adaptive_from": Param(
        "adaptive_from",
        1,
        "horizon",
        "index of the first adaptive horizon (thesis: the 2nd = 1)",
        low=0,
    ),
    "integrator": Param("integrator", "euler", "", "plant integrator", choices=("euler", "rk4")),
    "reference_max_iter": Param(
        "reference_max_iter",
        50,
        "",
        "reference NLP solver: Newton iterations per horizon",
        low=1,
        high=1000,
    ),
}


#: vdp-sigma-rhc's parameters (§3.7) that coupled-vdp-rhc shares (names, defaults, units,
#: ranges)
SIGMA_RHC_PARAMS = {
    "dt": FPI_RHC_PARAMS["dt"],
    "horizon": Param(
        "horizon",
        10,
        "steps",
        "control steps N per horizon; the thesis's G = N + 2 = 12 grid points "
        "(G < 3, i.e. N < 1, leaves no free point)",
        low=1,
        high=1000,
    ),
    "t_end": FPI_RHC_PARAMS["t_end"],
    "n_iter": Param(
        "n_iter",
        12,
        "",
        "inner FPI iterations per horizon (thesis N_I = 12)",
        low=1,
        high=100000,
    ),
    "tol": FPI_RHC_PARAMS["tol"],
    "A_opt": Param(
        "A_opt", -2.5e-2, "", "adaptive parameter of the optimisation (§3.7)", exclude=(0.0,)
    ),
    "phi": FPI_RHC_PARAMS["phi"],
    "A_track": Param(
        "A_track", -0.5, "", "Dineva parameter of the adaptive tracking (§3.7)", exclude=(0.0,)
    ),
    "Lambda": Param(
        "Lambda", 2.0, "1/s", "PD tracking-law rate (§3.7)", low=0, low_inclusive=False
    ),
    "A_x": Param(
        "A_x",
        0.6,
        "m",
        "tracking-cost scale of the tamed term (3.14)",
        low=0,
        low_inclusive=False,
    ),
    "M": Param("M", 0.6, "", "tamed-term weight M (3.14)", low=0, low_inclusive=False),
    "W": Param("W", 0.1, "m", "soft-sign width W (3.14)", low=0, low_inclusive=False),
    "A_u": FPI_RHC_PARAMS["A_u"],
    "alpha_u": FPI_RHC_PARAMS["alpha_u"],
    "B_u": FPI_RHC_PARAMS["B_u"],
    "cost_eps": Param(
        "cost_eps", 1e-6, "", "smoothing of |u/A_u| at zero, in units of A_u", low=0, high=1e-2
    ),
    "cost_scale": FPI_RHC_PARAMS["cost_scale"],
    "u_ini": Param(
        "u_ini",
        50.0,
        "N",
        "initial guess of the controls (§3.7; later horizons: the previous horizon's)",
    ),
    "init": Param(
        "init",
        "shoot",
        "",
        "initial iterate of each horizon (see vdp-fpi-rhc)",
        choices=tuple(i for i in INITS if i != "given"),
    ),
    "opt_derivative": FPI_RHC_PARAMS["opt_derivative"],
    "adaptive_from": Param(
        "adaptive_from",
        1,
        "horizon",
        "index of the first adaptive horizon (the 2nd = 1)",
        low=0,
    ),
    "integrator": FPI_RHC_PARAMS["integrator"],
    "reference_max_iter": FPI_RHC_PARAMS["reference_max_iter"],
}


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
    out = jax.tree_util.tree_map(
        np.asarray, report_fields(_compare(problem, fpi, reference, *args))
    )
    return out, time.perf_counter() - t0


def _compare_one(problem, fpi, reference, t0, x0, y_nom, z_start, z):
    A, n_iter, phi, sigma_form = fpi
    return compare_with_reference(
        problem, HorizonContext(t0, x0, y_nom), z_start, z, A, n_iter, phi, sigma_form, reference
    )


_compare = batched(_compare_one, in_axes=(None, None, None, 0, 0, 0, 0, 0), chunk=1)


def resolve_batch(
    problem, solver, A, t0, x0, y_nom, z0, start_from: str = "given"
) -> tuple[dict, float]:
    """Horizons solved again by ``solver`` from the given starts, one A_opt per item; numpy dict.

    The paired comparison of two solver settings on the same recorded horizons from the same
    starts (a closed loop run with each setting sees different horizons). ``solver`` is an FPI
    solver whose ``A_opt`` is replaced by each item's ``A`` (shape (B,), finite, non-zero) and
    whose ``start_from`` is replaced: by default every item starts at its own ``z0`` (B, dim z) —
    pass a recorded ``z_start`` to repeat the run's solve — or, with ``start_from`` another of
    the solvers' start rules (e.g. ``"shoot"``), at the initial iterate that rule builds from
    ``z0`` (inside the compiled call). ``t0``, ``x0``, ``y_nom``: the
    horizons' contexts, leading axis B. Returns ``(out, seconds)``; ``out`` holds per item
    ``grad_first`` (‖∇Φ(z0)‖), ``grad_last`` (at the returned point), ``status`` (the solver's:
    3 = diverged), ``stability`` (|A|·φ'(ξ*)·λ_max(JᵀJ) at the initial iterate — the linearised Jᵀ
    iteration is stable below 2) and ``control_move`` (max |u − u₀| over the horizon's controls,
    u₀ those of the initial iterate). One
    compiled ``lax.map`` (:func:`banach.batch.batched` with ``chunk=1``: a dense ``eigh`` per
    item) for every call of equal shapes; A and the problem's arrays are traced.
    """
    A = np.asarray(A, dtype=float)
    B = np.shape(z0)[0] if np.ndim(z0) == 2 else None
    if B is None or A.shape != (B,):
        raise ValueError(
            f"resolve_batch: A has shape {A.shape} and z0 {np.shape(z0)}: need z0 of shape "
            "(B, dim z) and one A per item, shape (B,)"
        )
    bad = ~np.isfinite(A) | (A == 0)
    if bad.any():
        raise ValueError(
            f"resolve_batch: A={float(A[bad][0])!r} (item {int(np.flatnonzero(bad)[0])}): every A "
            "must be finite and non-zero"
        )
    for name, a in (("t0", t0), ("x0", x0), ("y_nom", y_nom)):
        if np.shape(a)[:1] != (B,):
            raise ValueError(
                f"resolve_batch: {name} has shape {np.shape(a)}: its leading axis must be the "
                f"batch, {B} items (as z0)"
            )
    if start_from not in INITS:
        raise ValueError(
            f"resolve_batch: start_from={start_from!r} must be one of {', '.join(INITS)}"
        )
    given = dataclasses.replace(solver, start_from=start_from)
    args = tuple(jnp.asarray(a, dtype=jnp.float64) for a in (A, t0, x0, y_nom, z0))
    t = time.perf_counter()
    out = jax.tree_util.tree_map(np.asarray, _resolve(problem, given, *args))
    return out, time.perf_counter() - t


def _resolve_one(problem, solver, A, t0, x0, y_nom, z0):
    ctx = HorizonContext(t0, x0, y_nom)
    s = eqx.tree_at(lambda q: q.A_opt, solver, A)
    start = s.start(problem, ctx, z0)
    z, rep = s.solve(problem, ctx, z0)
    w = jnp.linalg.eigvalsh(problem.hessian(start, ctx))
    u0, u = (problem.control_map(problem.split(zz)[1]) for zz in (start, z))
    return {
        "grad_first": rep.grad_norm_first,
        "grad_last": rep.grad_norm,
        "status": rep.status,
        "stability": jnp.abs(A) * s.phi.slope * jnp.max(w * w),
        "control_move": jnp.max(jnp.abs(u - u0)),
    }


_resolve = batched(_resolve_one, in_axes=(None, None, 0, 0, 0, 0, 0), chunk=1)


def reduction(first, last, status) -> np.ndarray:
    """Per item ‖∇Φ‖_first/‖∇Φ‖_last, 0 where the solve diverged (status 3: ∇Φ grew without
    bound — no reduction)."""
    first, last = np.asarray(first, dtype=float), np.asarray(last, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = first / last
    return np.where(np.asarray(status) == DIVERGED, 0.0, r)


def monotone_decrease(history) -> np.ndarray:
    """Per horizon (rows of ``history``: ‖∇Φ‖ at each inner iteration, NaN or −1 after the last):
    True where ‖∇Φ‖ falls at every iteration — each value at most the previous one, exactly (no
    tolerance) — and ends below its start."""
    g = np.asarray(history, dtype=float)
    if g.ndim != 2:
        raise ValueError(
            f"monotone_decrease: history has shape {g.shape}: must be (horizons, iterations)"
        )
    g = np.where(g < 0, np.nan, g)
    with np.errstate(invalid="ignore"):
        d = np.diff(g, axis=1)
        rises = np.any(d > 0, axis=1)  # NaN comparisons are False: the unused tail never rises
    first = g[:, 0] if g.shape[1] else np.full(g.shape[0], np.nan)
    last = np.array([row[np.isfinite(row)][-1] if np.isfinite(row).any() else np.nan for row in g])
    with np.errstate(invalid="ignore"):
        return ~rises & (last < first)


def _rms(x) -> float:
    x = np.asarray(x)
    with np.errstate(
        over="ignore"
    ):  # a run that blew up: x**2 overflows, its RMS is inf (a result)
        return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _med(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _max(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else float("nan")


def ratio(a, b):
    """a/b as a float, None where either is not finite or b ≤ 0 (a claim then cannot be
    evaluated)."""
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
            if np.size(cmp["ref_status"])
            else float("nan"),  # no horizon compared: no mean (and no warning)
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
        "x_opt": (
            *cols(("t",), r.x_opt[v, :n]),
            {"units": "m", "long_name": "optimised trajectory (FPI point's positions)"},
        ),
        "x": (*cols(("t",), r.x[v, :n]), {"units": "m", "long_name": "realised trajectory"}),
        "xdot": (
            *cols(("t",), r.x[v, n : 2 * n]),
            {"units": "m/s", "long_name": "realised velocity"},
        ),
        "u": (
            *cols(("t",), r.u[v], in_dim),
            {"units": "N", "long_name": "exerted control force over (t - dt, t]"},
        ),
        "u_opt": (
            *cols(("t",), r.u_opt[v], in_dim),
            {"units": "N", "long_name": "optimised control force (FPI point)"},
        ),
        "xd2_des": (
            *cols(("t",), r.r_des[v]),
            {"units": "m/s^2", "long_name": "desired second derivative"},
        ),
        "xd2_def": (
            *cols(("t",), r.r_def[v]),
            {"units": "m/s^2", "long_name": "deformed second derivative"},
        ),
        "xd2_real": (
            *cols(("t",), r.r_real[v]),
            {"units": "m/s^2", "long_name": "realised second derivative"},
        ),
        "horizon_index": ("t", r.horizon_index[v].astype(np.int32), {"units": "1"}),
        "grad_norm": (
            ("horizon", "iteration"),
            np.nan_to_num(rep["grad_norm_history"], nan=-1.0),
            {
                "units": "1",
                "long_name": "norm of grad Phi at each inner iteration (-1 after the last)",
            },
        ),
        "grad_norm_first": (
            "horizon",
            rep["grad_norm_first"],
            {"units": "1", "long_name": "norm of grad Phi at the initial iterate"},
        ),
        "grad_norm_final": (
            "horizon",
            rep["grad_norm"],
            {"units": "1", "long_name": "norm of grad Phi at the FPI point"},
        ),
        "constraint_residual": (
            "horizon",
            rep["constraint_residual"],
            {
                "units": "m",
                "long_name": "largest |x_{j+2} - 2x_{j+1} + x_j - dt^2 f| at the FPI point",
            },
        ),
        "cost": (
            "horizon",
            rep["objective"],
            {"units": "1", "long_name": "objective (no lambda terms) at the FPI point"},
        ),
        "sigma_changes": (
            "horizon",
            rep["sigma_changes"].astype(np.int32),
            {"units": "1", "long_name": "sign changes of sigma in the inner iteration"},
        ),
        "iterations": ("horizon", rep["iterations"].astype(np.int32), {"units": "1"}),
        "solver_status": (
            "horizon",
            rep["status"].astype(np.int32),
            {"units": "1", "long_name": "0 converged (tol), 1 iteration budget used, 3 diverged"},
        ),
        "lambda_opt": (
            *cols(("horizon", "node"), rep["z"][:, a + b :].reshape(H, N, n)),
            {"units": "1/m", "long_name": "Lagrange multipliers at the FPI point (position form)"},
        ),
        "u_opt_horizon": (
            *cols(("horizon", "node"), rep["z"][:, a : a + b].reshape(H, b // n_u, n_u), in_dim),
            {"units": "N", "long_name": "controls at the FPI point"},
        ),
        "horizon_t0": (
            "horizon",
            rep["t0"],
            {"units": "s", "long_name": "start time of the horizon"},
        ),
    }
    if cmp is not None:
        data |= {
            "eig_min": (
                "horizon",
                cmp["hess_eig_min"],
                {
                    "units": "1",
                    "long_name": "smallest eigenvalue of the Hessian of Phi at the FPI point",
                },
            ),
            "eig_max": (
                "horizon",
                cmp["hess_eig_max"],
                {
                    "units": "1",
                    "long_name": "largest eigenvalue of the Hessian of Phi at the FPI point",
                },
            ),
            "jtj_eig_min": (
                "horizon",
                cmp["jtj_eig_min"],
                {
                    "units": "1",
                    "long_name": "smallest eigenvalue of J^T J (J = Hessian of Phi) at the FPI "
                    "point",
                },
            ),
            "jtj_eig_max": (
                "horizon",
                cmp["jtj_eig_max"],
                {"units": "1", "long_name": "largest eigenvalue of J^T J at the FPI point"},
            ),
            "stagnation_floor": (
                "horizon",
                cmp["stagnation_floor"],
                {
                    "units": "1",
                    "long_name": "norm of the slow part of grad Phi at the initial iterate (issue "
                    "4)",
                },
            ),
            "nominal_distance": (
                "horizon",
                cmp["nominal_distance"],
                {"units": "m", "long_name": "max |x_N - x| over the free grid points, FPI point"},
            ),
            "reference_cost": (
                "horizon",
                cmp["ref_objective"],
                {"units": "1", "long_name": "objective at the reference optimum (feasible)"},
            ),
            "reference_grad_norm": ("horizon", cmp["ref_grad_norm"], {"units": "1"}),
            "reference_constraint_residual": (
                "horizon",
                cmp["ref_constraint_residual"],
                {"units": "m"},
            ),
            "reference_status": (
                "horizon",
                cmp["ref_status"].astype(np.int32),
                {
                    "units": "1",
                    "long_name": "0 converged, 1 max_iter, 2 stalled at round-off, 3 diverged",
                },
            ),
            "reference_nominal_distance": (
                "horizon",
                cmp["ref_nominal_distance"],
                {
                    "units": "m",
                    "long_name": "max |x_N - x| over the free grid points, reference optimum",
                },
            ),
            "cost_gap": (
                "horizon",
                cmp["objective_gap"],
                {"units": "1", "long_name": "(cost_FPI - cost_ref)/|cost_ref|"},
            ),
            "position_distance": (
                "horizon",
                cmp["position_distance"],
                {"units": "m", "long_name": "max |x_FPI - x_ref| on the grid"},
            ),
            "control_distance": (
                "horizon",
                cmp["control_distance"],
                {"units": "N", "long_name": "max |u_FPI - u_ref|"},
            ),
        }
    coords = {}
    if n > 1:
        coords["dof"] = (
            "dof",
            np.arange(n, dtype=np.int32),
            {"units": "1", "long_name": "degree of freedom"},
        )
    if n_u > 1 and n_u != n:
        coords["input"] = (
            "input",
            np.arange(n_u, dtype=np.int32),
            {"units": "1", "long_name": "control input"},
        )
    return xr.Dataset(
        data,
        coords=coords
        | {
            "t": ("t", r.t[v], {"units": "s"}),
            "horizon": ("horizon", np.arange(H, dtype=np.int32), {"units": "1"}),
            "iteration": (
                "iteration",
                np.arange(rep["grad_norm_history"].shape[1], dtype=np.int32),
                {"units": "1"},
            ),
            "node": (
                "node",
                np.arange(N, dtype=np.int32),
                {"units": "1", "long_name": "control step j of the horizon"},
            ),
        },
    )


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
def fig_tracking(
    name: str,
    r: RHCResult,
    ds: xr.Dataset,
    path,
    title: str,
    thesis_fig: str | None,
    eig: str = "jtj",
) -> dict:
    """Trajectories, differences, ‖∇Φ‖ over the inner iterations, and eigenvalues / σ changes."""
    jtj = eig == "jtj" and "jtj_eig_min" in ds
    fig, ax = plotting.grid(
        2, 2, title, twin=not jtj and "eig_min" in ds
    )  # σ changes on a twin axis
    t = ds["t"].values
    a = ax[0, 0]
    a.plot(t, ds["x_ref"], color=plotting.COLORS["nominal"], label="nominal")
    a.plot(t, ds["x_opt"], color=plotting.COLORS["optimised"], label="optimised")
    a.plot(t, ds["x"], "--", color=plotting.COLORS["realised"], label="realised")
    a.set(xlabel="t [s]", ylabel="x [m]", title="trajectories")
    a.legend(fontsize=8)
    _mark_divergence(a, r)
    a = ax[0, 1]
    a.plot(
        t,
        ds["x_ref"] - ds["x_opt"],
        color=plotting.COLORS["optimised"],
        label="nominal - optimised",
    )
    a.plot(
        t, ds["x_opt"] - ds["x"], color=plotting.COLORS["realised"], label="optimised - realised"
    )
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
        a.semilogy(
            np.arange(g.shape[1]),
            np.nanmedian(g, axis=0),
            color="k",
            lw=2,
            label="median over horizons",
        )
    if "stagnation_floor" in ds and H:
        a.axhline(
            float(np.median(ds["stagnation_floor"])),
            color="tab:red",
            ls=":",
            label="median stagnation floor",
        )
    a.set(
        xlabel="inner iteration",
        ylabel="||grad Phi||",
        title="reduction of ||grad Phi|| (every horizon)",
    )
    if H:  # a run without a valid horizon has no labelled curve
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
        a.set(
            xlabel="t [s]",
            ylabel="eigenvalue",
            title="eigenvalues of the Hessian of Phi at the FPI point",
        )
        b = a.twinx()
        b.step(th, ds["sigma_changes"], color="k", where="post", lw=0.8, label="sigma changes")
        b.set_ylabel("sigma changes")
        b.legend(fontsize=8, loc="lower right")
    a.legend(fontsize=8)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": thesis_fig,
        "caption": f"Run {name}: nominal, optimised and realised trajectories; their differences; "
        "||grad Phi|| over the inner iterations of every horizon; eigenvalues at the FPI point.",
    }


def _mark_divergence(ax, r: RHCResult) -> None:
    """A diverged run says so on its plot: where (horizon, step, solver iteration) and when."""
    d = r.diverged_at
    if not d:
        return
    M = int(np.max(r.step_in_horizon)) if len(r.step_in_horizon) else 1
    i = min(d["horizon"] * M + max(d["step"], 0), len(r.t) - 1)
    t_div = float(r.t[i]) if len(r.t) else 0.0
    ax.axvline(t_div, color="tab:red", lw=1.5)
    where = f"horizon {d['horizon']}, step {d['step']}"
    if d.get("iteration") is not None:
        where += f", solver it. {d['iteration']}"
    ax.text(
        0.98,
        0.04,
        f"DIVERGED at t = {t_div:.3g} s\n({where})",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        color="tab:red",
        fontsize=8,
        fontweight="bold",
    )


def fig_derivatives(name: str, ds: xr.Dataset, path, title: str, thesis_fig: str | None) -> dict:
    """Desired, deformed and realised second derivatives: over the whole run as the envelope of
    each horizon (:func:`plot_envelope`), and an excerpt of a few horizons in the middle of the
    run, sample by sample, as the thesis shows them (:func:`plot_excerpt`)."""
    fig, ax = plotting.grid(2, 1, title, size=(11.0, 7.0))
    series = [
        (ds[key].values, label, style, plotting.COLORS[label])
        for key, label, style in (
            ("xd2_des", "desired", "-"),
            ("xd2_def", "deformed", ":"),
            ("xd2_real", "realised", "--"),
        )
    ]
    t, h = ds["t"].values, _horizon_index(ds)
    plot_envelope(ax[0, 0], t, h, series)
    ax[0, 0].set(
        xlabel="t [s]", ylabel="d2x/dt2 [m/s^2]", title="second time-derivatives: envelope"
    )
    n = plot_excerpt(ax[1, 0], t, h, series)
    ax[1, 0].set(
        xlabel="t [s]",
        ylabel="d2x/dt2 [m/s^2]",
        title=f"second time-derivatives: {n} horizons in the middle of the run",
    )
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": thesis_fig,
        "caption": f"Run {name}: desired, deformed and realised second derivatives of the "
        "adaptive tracking — top: their range within each horizon over the run; bottom: three "
        "horizons in the middle of the run, sample by sample.",
    }


def _horizon_index(ds: xr.Dataset) -> np.ndarray:
    n = ds.sizes.get("t", 0)
    return ds["horizon_index"].values if "horizon_index" in ds else np.zeros(n, dtype=int)


def fill_envelope(ax, t, v, groups, color, label, alpha: float = 0.3) -> None:
    """Shade the range (min to max) of ``v`` within each run of equal consecutive ``groups``
    values (a horizon, a block of points) over ``t``: a signal that changes faster than the axes
    can show — one that repeats every horizon, or chatters from point to point — would otherwise
    fill them as a solid block. Nothing is drawn for empty ``t``."""
    t, v, g = np.asarray(t), np.asarray(v), np.asarray(groups)
    if not len(t):
        return
    starts = np.flatnonzero(np.r_[True, np.diff(g) != 0])
    lo, hi = np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts)
    # each group's range is drawn from its first sample to the next group's (the last to the end)
    edges = np.r_[t[starts], t[-1]]
    ax.fill_between(
        edges,
        np.r_[lo, lo[-1]],
        np.r_[hi, hi[-1]],
        step="post",
        color=color,
        alpha=alpha,
        lw=0,
        label=label,
    )


def plot_envelope(ax, t, horizon_index, series) -> None:
    """Each signal's range within each horizon (:func:`fill_envelope`, a band) over the whole
    run, with a legend. ``series``: ``(values, label, line style, colour)`` per signal, ``values``
    aligned with ``t``."""
    if not len(np.asarray(t)):
        return
    for values, label, _, colour in series:
        fill_envelope(ax, t, values, horizon_index, colour, f"{label} (min-max per horizon)")
    ax.legend(fontsize=8)


def plot_excerpt(ax, t, horizon_index, series, n: int = 3, at: str = "middle") -> int:
    """The signals of ``n`` consecutive horizons, sample by sample (as the thesis draws them):
    from the horizon in the middle of the run (``at="middle"``) or the first one (``"start"``);
    returns the number of horizons drawn. ``series`` as for :func:`plot_envelope`."""
    if at not in ("middle", "start"):
        raise ValueError(f"plot_excerpt: at={at!r} must be 'middle' or 'start'")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"plot_excerpt: n={n!r} must be a positive integer (horizons)")
    h = np.asarray(horizon_index)
    sl = _excerpt(h, n, at)
    for values, label, style, colour in series:
        ax.plot(np.asarray(t)[sl], np.asarray(values)[sl], style, color=colour, label=label, lw=1)
    if len(h):
        ax.legend(fontsize=8)
    return len(np.unique(h[sl])) if len(h) else 0


def _excerpt(horizon_index, n: int = 3, at="middle"):
    """The samples of ``n`` consecutive horizons (groups of ``horizon_index``) from the one in
    the middle of the run (``at="middle"``), the first one (``"start"``) or the one at sample
    index ``at`` (an int)."""
    h = np.asarray(horizon_index)
    if len(h) == 0:
        return slice(None)
    first = h[len(h) // 2] if at == "middle" else h[0] if at == "start" else h[at]
    idx = np.flatnonzero((h >= first) & (h < first + n))
    return slice(int(idx[0]), int(idx[-1]) + 1)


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
    ax[0, 0].set(
        xlabel="t [s]",
        ylabel="objective",
        title="objective: FPI point vs reference optimum",
        yscale="log",
    )
    ax[0, 1].set(
        xlabel="t [s]", ylabel="residual [m]", title="constraint residual of the FPI point"
    )
    ax[1, 0].set(
        xlabel="t [s]", ylabel="max |x_N - x| [m]", title="distance from the nominal on the grid"
    )
    ax[1, 1].set(
        xlabel="t [s]",
        ylabel="max |x_FPI - x_ref| [m]",
        title="distance FPI point - reference optimum",
    )
    for a in ax.ravel():
        a.legend(fontsize=7)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Beyond the thesis: each horizon's FPI point against the reference NLP optimum "
        "from the same "
        "start — objectives, the FPI point's constraint residual, distances from the nominal and "
        "between the points.",
    }


# ------------------------------------------------------------------------------------------------
# the experiment
# ------------------------------------------------------------------------------------------------
