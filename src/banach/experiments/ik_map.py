"""Experiment ``ik-map`` — beyond the thesis (Chapter 4's FPT solvers, the map the thesis did not
draw): success rate and iterations of the FPT-Jᵀ and the adaptive IK solvers over (A, the
calibration error), on the 8-axis arm and the Franka Panda, against the linear prediction.

The arms are ik-compare's (:mod:`banach.experiments.ik_compare`): the *model* (what the solver's
Jacobian J̌ comes from) is the canonical 8-axis arm ((4.8)–(4.9)) or the shipped Panda; the *exact*
arm (whose pose the solver measures) carries Table 4.1's calibration error scaled by the mismatch
k (``eight_axis_mismatch(k)``, ``chain_mismatch(panda, k)``; k = 1: the thesis's (4.10)).

Per arm a grid over A × k. A = ``A_factor`` × suggest_A(J̌(q_0), φ_atanh) = −A_factor/(φ'(ξ*)·
λ_max(J̌ᵀJ̌)) at the fixed start q_0 (ik-compare's: the ik-8axis q_ini, the Panda's "ready" pose),
log-spaced across the linear stability bound A_factor = 2 of the exact model at q_0. Per grid
point ``n_targets`` reachable targets, the same for every grid point of an arm and mismatch:
joints q*_i = q_0 + ``spread``·u_i, u_i uniform in [−1, 1]ⁿ (NumPy generator seeded with
(``target_seed``, i)), target x*_i = the *exact* arm's 12-row pose at q*_i. Every target is solved
from q_0 in closed loop (``Functions(exact.output, model.jacobian)``), at most ``n_iter`` inner
iterations, stopping at ‖f(q) − x*‖ ≤ ``tol``; *success*: that tolerance reached (the pose error
measured on the exact arm). Solvers (:func:`make_solver`): ``fpt-jt`` (FPT-Jᵀ, (3.11)/(4.6)),
``adaptive`` (abstract rotations, (4.3)/(4.11), the thesis values R_a = 100, λ_a = 5e-4) and
``adaptive-R3`` (R_a = 3, λ_a = 1: ik-compare's variant). All three run as one compiled kernel of
:class:`~banach.kinematics.ik.AdaptiveAbstractRotation` per arm — FPT-Jᵀ is its λ_a = 0 case
(the class's documented identity; tests/experiments/test_ik_map.py checks it against
:class:`~banach.kinematics.ik.FPTJacobianTranspose`) — through :func:`banach.sweep.run_sweep` with
the batched target :func:`ik_map_solve` (one task per arm).

The linear prediction (made from the arms and the parameters alone, no iteration): near q* the
Jᵀ-form error maps by M = I + A·φ'(ξ*)·J̌ᵀJ, J̌ and J the model's and the exact arm's Jacobians at
q* (thesis §2.3, (2.12): Banach's contraction). The n − rank eigenvalues of J̌ᵀJ smallest in
modulus (rank = min(6, n), the 12-row task's) belong to joint motions that do not move the pose
(M leaves them at 1: stagnation, no error); ``rho`` = max |1 + A·φ'·λ| over the others —
*contractive* where rho < 1. *Predicted success*: the linearised residual ‖J·Mⁿ·(q_0 − q*)‖ reaches
``tol`` for some n ≤ ``n_iter`` (``predicted_iterations``: the first such n). Measured besides
success: *decreased* (the final residual finite and below the initial one). The claims count the
solves where prediction and measurement agree (docs/decisions.md, "ik-map").
"""

from __future__ import annotations

import functools
import math
import tempfile
import threading
import time

import numpy as np
import xarray as xr

from .. import plotting
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim
from .rfpt_map import AGREEMENT, EXPANDING_CONVERGED

TARGET = "banach.experiments.ik_map:ik_map_solve"
ARMS = ("8axis", "panda")
SOLVERS = ("fpt-jt", "adaptive", "adaptive-R3")
#: the task rank of the 12-row pose Jacobian (rank J ≤ 6)
TASK_RANK = 6
ROW_UNITS = "1 (12 rows: rotation entries and m)"


# ------------------------------------------------------------------------------------------
# Arms, targets, solvers
# ------------------------------------------------------------------------------------------
def _arm_name(arm) -> str:
    if arm not in ARMS:
        raise ValueError(f"ik-map: arm={arm!r}: must be one of {', '.join(map(repr, ARMS))}")
    return arm


def _mismatch_value(mismatch) -> float:
    try:
        k = float(mismatch)
    except (TypeError, ValueError):
        k = math.nan
    if not (math.isfinite(k) and k >= 0):
        raise ValueError(f"ik-map: mismatch={mismatch!r}: must be a finite number >= 0")
    return k


def arm(name: str) -> dict:
    """ik-compare's arm ``name``: dict(model, exact (k -> the miscalibrated chain), q0)."""
    return dict(_arm(_arm_name(name)))


@functools.lru_cache(maxsize=None)
def _arm(name: str) -> dict:
    from ..kinematics.chain import eight_axis_canonical
    from ..kinematics.robots import PANDA_READY, panda
    from .ik_compare import Q_INI_8AXIS, chain_mismatch, eight_axis_mismatch

    if name == "8axis":
        return {"model": eight_axis_canonical(), "exact": eight_axis_mismatch, "q0": Q_INI_8AXIS}
    model = panda()
    return {"model": model, "exact": lambda k: chain_mismatch(model, k), "q0": PANDA_READY}


def exact_arm(name: str, mismatch: float):
    """The exact arm of ``name`` with the calibration error scaled by ``mismatch`` (k >= 0)."""
    return arm(name)["exact"](_mismatch_value(mismatch))


def target_joints(q0, index: int, spread: float, seed: int) -> np.ndarray:
    """q*_i = q0 + spread·u, u uniform in [−1, 1]ⁿ from ``np.random.default_rng([seed, i])``."""
    q0 = np.asarray(q0, dtype=np.float64)
    if not (isinstance(index, (int, np.integer)) and index >= 0):
        raise ValueError(f"ik-map: target index={index!r}: must be an integer >= 0")
    if not (math.isfinite(spread) and spread > 0):
        raise ValueError(f"ik-map: spread={spread!r}: must be a finite number > 0 (rad)")
    rng = np.random.default_rng([int(seed), int(index)])
    return q0 + spread * rng.uniform(-1.0, 1.0, q0.shape)


def base_A(name: str) -> float:
    """suggest_A(J̌(q0), φ_atanh) of the arm's model at its start (A_factor = 1)."""
    import jax.numpy as jnp

    from ..fpt import phi_atanh
    from ..kinematics.ik import suggest_A

    a = arm(name)
    return float(suggest_A(a["model"].jacobian(jnp.asarray(a["q0"])), phi_atanh))


def solver_constants(solver: str, R_a: float, lam_a: float) -> tuple[float, float]:
    """(R_a, λ_a) of a solver of the map: fpt-jt is the λ_a = 0 case (R_a then unused)."""
    if solver == "fpt-jt":
        return 100.0, 0.0
    if solver == "adaptive":
        return float(R_a), float(lam_a)
    if solver == "adaptive-R3":
        return 3.0, 1.0
    raise ValueError(f"ik-map: solver={solver!r}: must be one of {', '.join(map(repr, SOLVERS))}")


def make_solver(solver: str, A: float, tol: float, R_a: float = 100.0, lam_a: float = 5e-4):
    """The solver of the map's ``solver`` (fpt-jt: :class:`FPTJacobianTranspose` itself)."""
    from ..fpt import phi_atanh
    from ..kinematics.ik import AdaptiveAbstractRotation, FPTJacobianTranspose

    if solver == "fpt-jt":
        return FPTJacobianTranspose(A=A, phi=phi_atanh, tol=tol)
    R, lam = solver_constants(solver, R_a, lam_a)
    return AdaptiveAbstractRotation(A=A, phi=phi_atanh, R_a=R, lam_a=lam, tol=tol)


_KERNELS: dict = {}
_KERNEL_LOCK = threading.Lock()


def _kernel(name: str):
    """The batched closed-loop solve of one arm (built once per process)."""
    with _KERNEL_LOCK:
        if name not in _KERNELS:
            import equinox as eqx
            import jax

            from ..batch import batched
            from ..fpt import phi_atanh
            from ..kinematics.ik import AdaptiveAbstractRotation, Functions

            def one(model, exact, q0, A, R_a, lam_a, x, q_star, n_iter, tol):
                s = AdaptiveAbstractRotation(A=A, phi=phi_atanh, R_a=R_a, lam_a=lam_a, tol=tol)
                q, rep = s.solve(Functions(exact.output, model.jacobian), q0, x, n_iter)
                r0 = jax.numpy.linalg.norm(exact.output(q0) - x)
                return {
                    "residual": rep.residual,
                    "iterations": rep.iterations,
                    "diverged": rep.diverged,
                    "pos_err": rep.pos_err,
                    "ori_err": rep.ori_err,
                    "rotation": rep.rotation,
                    "initial_residual": r0,
                    "joint_distance": jax.numpy.linalg.norm(q - q_star),
                }

            _KERNELS[name] = (
                batched(one, in_axes=(None, None, None, 0, 0, 0, 0, 0, None, None)),
                eqx.filter_jit(jax.vmap(lambda c, q: c.output(q), in_axes=(None, 0))),
            )
    return _KERNELS[name]


def ik_map_solve(params: dict) -> dict:
    """One solve of the map: target ``target`` of arm ``arm`` at mismatch ``mismatch``, solved
    from the arm's q0 by ``solver`` with A = ``A_factor`` × :func:`base_A` (module docstring).

    Parameters (:data:`ik_map_solve.PARAMETERS` gives the defaults); ``seed`` is ignored. Metrics
    (:data:`ik_map_solve.METRICS`): ``residual`` (final ‖f(q) − x*‖ on the exact arm),
    ``initial_residual`` (at q0), ``iterations``, ``diverged`` (1.0/0.0), ``pos_err`` (m),
    ``ori_err`` (rad), ``rotation`` (the adaptive solvers' learned angle, rad),
    ``joint_distance`` (‖q − q*‖, rad: how far the solve ended from the target's joints). The
    ``batch`` attribute runs many at once, one kernel call per (arm, mismatch, targets, budget).
    """
    out = _batch({k: np.asarray([v]) for k, v in params.items()})
    return {k: float(v[0]) for k, v in out.items()}


def _batch(columns) -> dict:
    import jax.numpy as jnp

    known = ik_map_solve.PARAMETERS
    unknown = sorted(set(columns) - set(known) - {"seed"})
    if unknown:
        raise ValueError(
            f"ik_map_solve.batch: unknown parameter {unknown[0]!r} (it has {', '.join(known)})"
        )
    sizes = {np.shape(v) for v in columns.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
        raise ValueError(
            f"ik_map_solve.batch: columns of shapes {sorted(sizes)}: must be 1-D arrays of one "
            "length (one entry per point)"
        )
    n = next(iter(sizes))[0]

    def col(name):
        return np.asarray(columns.get(name, np.full(n, known[name], dtype=object)))

    arms, solvers = col("arm").astype(str), col("solver").astype(str)
    for a in set(arms.tolist()):
        _arm_name(a)
    rows = [
        solver_constants(s, R, lam)
        for s, R, lam in zip(solvers.tolist(), col("R_a").tolist(), col("lam_a").tolist())
    ]
    R_a = np.array([r[0] for r in rows])
    lam_a = np.array([r[1] for r in rows])
    factor = col("A_factor").astype(float)
    if not np.all(np.isfinite(factor) & (factor > 0)):
        raise ValueError(f"ik_map_solve.batch: A_factor={factor!r}: must be finite numbers > 0")
    keys = ("mismatch", "spread", "target_seed", "n_iter", "tol")
    group_cols = [arms] + [col(k) for k in keys]
    out = {m: np.full(n, np.nan) for m in ik_map_solve.METRICS}
    groups = sorted(set(zip(*(g.tolist() for g in group_cols))))
    for g in groups:
        name, k, spread, tseed, n_iter, tol = g
        sel = np.flatnonzero(np.all([c == v for c, v in zip(group_cols, g)], axis=0))
        a = arm(name)
        exact = a["exact"](_mismatch_value(k))
        solve, outputs = _kernel(name)
        idx = col("target")[sel]
        qs = np.stack([target_joints(a["q0"], int(i), float(spread), int(tseed)) for i in idx])
        xs = outputs(exact, jnp.asarray(qs))
        A = factor[sel] * base_A(name)
        res = solve(
            a["model"],
            exact,
            jnp.asarray(a["q0"], dtype=jnp.float64),
            jnp.asarray(A),
            jnp.asarray(R_a[sel]),
            jnp.asarray(lam_a[sel]),
            xs,
            jnp.asarray(qs),
            int(n_iter),
            float(tol),
        )
        for m in ik_map_solve.METRICS:
            out[m][sel] = np.asarray(res[m], dtype=np.float64)
    return out


ik_map_solve.batch = _batch  # type: ignore[attr-defined]
ik_map_solve.METRICS = (  # type: ignore[attr-defined]
    "residual",
    "initial_residual",
    "iterations",
    "diverged",
    "pos_err",
    "ori_err",
    "rotation",
    "joint_distance",
)
ik_map_solve.PARAMETERS = {  # type: ignore[attr-defined]
    "arm": "panda",
    "solver": "fpt-jt",
    "mismatch": 1.0,
    "A_factor": 1.0,
    "target": 0,
    "spread": 0.2,
    "target_seed": 0,
    "n_iter": 500,
    "tol": 1e-3,
    "R_a": 100.0,
    "lam_a": 5e-4,
}
ik_map_solve.UNITS = {  # type: ignore[attr-defined]
    "residual": ROW_UNITS,
    "initial_residual": ROW_UNITS,
    "iterations": "1",
    "diverged": "1",
    "pos_err": "m",
    "ori_err": "rad",
    "rotation": "rad",
    "joint_distance": "rad",
}


# ------------------------------------------------------------------------------------------
# The linear prediction
# ------------------------------------------------------------------------------------------
@functools.cache
def _jacobian_kernel():
    import equinox as eqx
    import jax

    return eqx.filter_jit(jax.vmap(lambda c, q: c.jacobian(q), in_axes=(None, 0)))


def _jacobians(chain, qs):
    return _jacobian_kernel()(chain, qs)


def predict(name: str, mismatch: float, A, q_targets, n_iter: int, tol: float) -> dict:
    """The linear prediction of the module docstring for arm ``name`` at ``mismatch``: on A
    (shape (a,)) × targets q_targets (t, n). Returns ``rho`` (a, t), ``contractive`` (a, t;
    bool), ``predicted_iterations`` (a, t; NaN: not within n_iter) and ``predicted_success``
    (a, t; bool), and ``eig_min_re`` (t,): min Re λ(J̌ᵀJ) over the non-null eigenvalues."""
    import jax.numpy as jnp

    from ..fpt import phi_atanh

    a = arm(name)
    exact = exact_arm(name, mismatch)
    A = np.atleast_1d(np.asarray(A, dtype=np.float64))
    if A.ndim != 1 or not np.all(np.isfinite(A) & (A != 0)):
        raise ValueError(f"predict: A={A!r}: must be a 1-D array of finite numbers != 0")
    q = np.asarray(q_targets, dtype=np.float64)
    n = a["q0"].size
    if q.ndim != 2 or q.shape[1] != n or not np.all(np.isfinite(q)):
        raise ValueError(
            f"predict: q_targets has shape {q.shape}: must be (targets, {n}) finite joint values"
        )
    if isinstance(n_iter, bool) or not isinstance(n_iter, (int, np.integer)) or n_iter < 0:
        raise ValueError(f"predict: n_iter={n_iter!r}: must be an integer >= 0")
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"predict: tol={tol!r}: must be a finite number >= 0")
    Jm = np.asarray(_jacobians(a["model"], jnp.asarray(q)))
    Je = np.asarray(_jacobians(exact, jnp.asarray(q)))
    P = np.einsum("tmi,tmj->tij", Jm, Je)  # J̌ᵀJ (t, n, n)
    lam = np.linalg.eigvals(P)
    keep = np.argsort(np.abs(lam), axis=1)[:, n - min(TASK_RANK, n) :]
    lam = np.take_along_axis(lam, keep, axis=1)
    g = A[:, None, None] * phi_atanh.slope
    rho = np.abs(1.0 + g * lam[None]).max(axis=-1)
    M = np.eye(n) + g[..., None] * P[None]  # (a, t, n, n)
    e = np.broadcast_to(a["q0"] - q, M.shape[:-1]).copy()
    first = np.full(e.shape[:-1], -1)
    with np.errstate(over="ignore", invalid="ignore"):
        for it in range(int(n_iter) + 1):
            r = np.linalg.norm(np.einsum("tmi,ati->atm", Je, e), axis=-1)
            first[(r <= tol) & (first < 0)] = it
            e = np.einsum("atij,atj->ati", M, e)
    return {
        "rho": rho,
        "contractive": rho < 1,
        "predicted_iterations": np.where(first >= 0, first, np.nan).astype(float),
        "predicted_success": first >= 0,
        "eig_min_re": lam.real.min(axis=-1),
    }


# ------------------------------------------------------------------------------------------
# The experiment
# ------------------------------------------------------------------------------------------
def _names(text: str, key: str, allowed: tuple) -> list[str]:
    names = [s.strip() for s in str(text).split(",") if s.strip()]
    if not names or any(n not in allowed for n in names) or len(set(names)) != len(names):
        raise BadInput(
            f"parameter {key}={text!r}: must be distinct names from {', '.join(allowed)} "
            "separated by commas"
        )
    return [n for n in allowed if n in names]


def _mismatches(text: str) -> list[float]:
    try:
        values = [float(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        values = []
    if (
        not values
        or any(not (math.isfinite(v) and 0 <= v <= 100) for v in values)
        or len(set(values)) != len(values)
    ):
        raise BadInput(
            f"parameter mismatches={text!r}: must be distinct numbers in [0, 100] (scales of "
            "Table 4.1's calibration error) separated by commas, e.g. '0,1,2,5'"
        )
    return sorted(values)


def run_name(arm_name: str, solver: str) -> str:
    """The run of one arm and solver: ``panda-fpt-jt``."""
    return f"{arm_name}-{solver}"


QUICK_MISMATCHES = (0.0, 1.0, 3.0)


class IkMap(Experiment):
    name = "ik-map"
    thesis_section = "4"
    thesis_figures = ()
    summary = (
        "IK robustness map: success rate and iterations of FPT-Jᵀ and the adaptive solvers over "
        "(A, calibration error) on the 8-axis arm and the Panda, against the linear prediction"
    )
    quick_note = (
        "the Panda only, mismatches 0, 1, 3, 5 values of A and 8 targets instead of 9 and 16; "
        "every other parameter unchanged"
    )
    typical_seconds = 15  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("success_rate", "agreement_linear", "agreement_contraction")
    decisions = ("ik-map: the grid, the targets, the prediction and the claims",)
    dt_param = None  # single-pose solves: no time or path step (see halve_dt)
    params = (
        Param("arms", "8axis,panda", "", "arms, comma-separated (8axis, panda)"),
        Param("solvers", "fpt-jt,adaptive,adaptive-R3", "", "solvers, comma-separated"),
        Param("mismatches", "0,1,2,3,5,10", "1", "calibration-error scales k (1 = Table 4.1)"),
        Param(
            "A_factor_low", 0.25, "1", "smallest A / suggest_A(J̌(q0))", low=0, low_inclusive=False
        ),
        Param(
            "A_factor_high",
            4.0,
            "1",
            "largest A / suggest_A(J̌(q0))",
            low=0,
            low_inclusive=False,
            high=100,
        ),
        Param("n_A", 9, "", "A values, log-spaced (quick: 5)", low=2, high=200),
        Param("n_targets", 16, "", "targets per grid point (quick: 8)", low=1, high=1000),
        Param(
            "spread",
            0.2,
            "rad",
            "targets: q0 ± spread per joint, uniform",
            low=0,
            low_inclusive=False,
            high=3.2,
        ),
        Param("target_seed", 0, "", "seed of the targets", low=0, high=2**31 - 1),
        Param("n_iter", 500, "", "inner iteration budget per solve", low=1, high=100_000),
        Param(
            "tol",
            1e-3,
            "1",
            "success: ‖f(q) − x*‖ <= tol on the exact arm (12 rows)",
            low=0,
            low_inclusive=False,
        ),
        Param("R_a", 100.0, "1", "adaptive: abstract radius (thesis)", low=1, low_inclusive=False),
        Param(
            "lam_a", 5e-4, "1", "adaptive: fraction λ_a of each rotation (thesis)", low=0, high=1
        ),
    )

    def check(self, params):
        _names(params["arms"], "arms", ARMS)
        _names(params["solvers"], "solvers", SOLVERS)
        _mismatches(params["mismatches"])
        lo, hi = params["A_factor_low"], params["A_factor_high"]
        if not lo < hi:
            raise BadInput(
                f"parameter A_factor_high={hi!r}: must exceed A_factor_low={lo!r} (a range)"
            )

    def halve_dt(self, params):
        """No Δt/2 check: every solve is one static pose, iterated to its fixed point; there is
        no time step and no path step to halve (the iteration budget and A are the map's own
        axes and parameters)."""
        raise BadInput(
            f"experiment {self.name!r} has no Δt/2 check: its solves are single poses, with no "
            "time or path step to halve"
        )

    def axes(self, params: dict, quick: bool) -> dict:
        """The grid: arms, solvers, mismatches, A factors, target indices."""
        p = params
        arms = ["panda"] if quick else _names(p["arms"], "arms", ARMS)
        mism = list(QUICK_MISMATCHES) if quick else _mismatches(p["mismatches"])
        n_A, n_t = (5, 8) if quick else (p["n_A"], p["n_targets"])
        return {
            "arm": arms,
            "solver": _names(p["solvers"], "solvers", SOLVERS),
            "mismatch": mism,
            "A_factor": np.geomspace(p["A_factor_low"], p["A_factor_high"], n_A).tolist(),
            "target": list(range(n_t)),
        }

    def sweep(self, params: dict, quick: bool):
        """The :class:`banach.sweep.Sweep` of the map: one task per arm."""
        from ..sweep import Grid, Sweep

        ax = self.axes(params, quick)
        per_arm = math.prod(len(v) for k, v in ax.items() if k != "arm")
        fixed = {k: params[k] for k in ("spread", "target_seed", "n_iter", "tol", "R_a", "lam_a")}
        return Sweep(
            target=TARGET,
            axes={k: Grid(v) for k, v in ax.items()},
            fixed={
                k: (int(v) if k in ("target_seed", "n_iter") else float(v))
                for k, v in fixed.items()
            },
            metrics=ik_map_solve.METRICS,
            points_per_task=per_arm,
        )

    def plan(self, params: dict) -> list[str]:
        """The runs: one per arm and solver."""
        return [
            run_name(a, s)
            for a in _names(params["arms"], "arms", ARMS)
            for s in _names(params["solvers"], "solvers", SOLVERS)
        ]

    def run(self, params, quick, progress):
        from ..sweep import run_sweep

        sweep = self.sweep(params, quick)
        progress.start(sweep.n_tasks(), f"ik-map: {sweep.n_points()} IK solves")
        seen = [0]

        def advance(done, total, running, failed):
            if done > seen[0]:
                progress.advance(done - seen[0])
                seen[0] = done

        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="banach-ik-map-") as store:
            result = run_sweep(sweep, store, progress=advance)
        solve_s = time.perf_counter() - t0
        if result.failed:
            first = result.table["error"].dropna().iloc[0]
            raise RuntimeError(f"ik-map: {result.failed} solves failed (first: {first})")
        ds = result.dataset
        t1 = time.perf_counter()
        runs = {}
        for a in ds["arm"].values.tolist():
            pred = _predictions(params, a, ds)
            for s in ds["solver"].values.tolist():
                runs[run_name(a, s)] = _run(params, ds.sel(arm=a, solver=s), a, s, pred)
        predict_s = time.perf_counter() - t1
        return ExperimentResult(
            runs=runs,
            extra={"solves": sweep.n_points(), "solve_s": solve_s, "predict_s": predict_s},
            run_s=solve_s + predict_s,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        names = [n for n in self.plan(params) if n in result.runs]
        out = []
        ref = "§2.3 (Banach's fixed point theorem, (2.12)); (3.11), (4.6)"
        says = "the sequence created by the contractive map ... converges to the unique fixed point"
        for solver in _names(params["solvers"], "solvers", SOLVERS):
            mine = [n for n in names if n.endswith(f"-{solver}")]
            runs = [result.runs[n] for n in mine]

            def total(key, runs=runs):
                return float(sum(r.metrics[key] for r in runs))

            n = total("solves")

            def share(count, of):
                return count / of if of > 0 else None

            note = (
                f"{n:.0f} solves of {solver}; success: ‖f(q) − x*‖ <= {params['tol']:g} "
                f"within {params['n_iter']} iterations"
            )

            def per_arm(key, runs=runs, mine=mine, solver=solver):
                parts = []
                for name, r in zip(mine, runs):
                    m = r.metrics
                    parts.append(
                        f"{name[: -len(solver) - 1]}: {m[key]:.1%} (success rate "
                        f"{m['success_rate']:.1%}, predicted {m['predicted_success_rate']:.1%})"
                    )
                return "; ".join(parts)

            def miss(runs=runs):
                return (
                    f"; disagreeing: {total('contractive_not_decreased'):.0f} contractive "
                    f"without decrease, {total('expanding_decreased'):.0f} rho >= 1 with "
                    "decrease (per arm the median rho of the disagreeing solves: "
                    + ", ".join(
                        f"{r.metrics['median_rho_contraction_disagrees']:.4g}" for r in runs
                    )
                    + ")"
                )

            out.append(
                claim(
                    f"{solver}-linear-prediction-predicts-success",
                    f"{solver}: the linear prediction (‖J·Mⁿ·(q0 − q*)‖ <= tol for some n within "
                    "the budget, M = I + A·φ'·J̌ᵀJ at the target joints) predicts which solves "
                    f"succeed, in at least {AGREEMENT:.0%} of the solves; measured: the fraction "
                    "that agrees",
                    ref,
                    says,
                    share(total("agree_linear"), n),
                    ">=",
                    AGREEMENT,
                    note=note + "; per arm: " + per_arm("agreement_linear"),
                    kind="measured",
                )
            )
            out.append(
                claim(
                    f"{solver}-contraction-predicts-decrease",
                    f"{solver}: where M is a contraction on the pose-moving directions (rho < 1 "
                    "at the target joints) the residual decreases over the budget, and where it "
                    f"is not, it does not, in at least {AGREEMENT:.0%} of the solves; measured: "
                    "the fraction that agrees",
                    ref,
                    says,
                    share(total("agree_contraction"), n),
                    ">=",
                    AGREEMENT,
                    note=note + miss(),
                    kind="measured",
                )
            )
            if solver == "fpt-jt":
                expanding = total("expanding")
                out.append(
                    claim(
                        "fpt-jt-repulsive-never-succeeds",
                        "of the FPT-Jᵀ solves whose target is a repulsive fixed point (rho >= 1) "
                        f"at most {EXPANDING_CONVERGED:.0%} succeed; measured: the fraction that "
                        "succeeded",
                        ref,
                        says,
                        share(total("expanding_success"), expanding),
                        "<=",
                        EXPANDING_CONVERGED,
                        note=f"{expanding:.0f} solves with rho >= 1, "
                        f"{total('expanding_success'):.0f} succeeded",
                        kind="measured",
                    )
                )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        names = self.plan(params)
        data = [(n, result.runs[n].data) for n in names if n in result.runs]
        data = [(n, d) for n, d in data if d is not None]
        if not data:
            return []
        return [
            _fig_map(data, params, outdir / "success_map.png"),
            _fig_iterations(data, params, outdir / "iterations.png"),
        ]


def _predictions(params, name, ds) -> dict:
    """{mismatch: predict(...)} of one arm over the dataset's A factors and targets."""
    a = arm(name)
    A = ds["A_factor"].values * base_A(name)
    qs = np.stack(
        [
            target_joints(a["q0"], int(i), params["spread"], params["target_seed"])
            for i in ds["target"].values
        ]
    )
    return {
        float(k): predict(name, float(k), A, qs, int(params["n_iter"]), float(params["tol"]))
        for k in ds["mismatch"].values
    }


def outcomes(residual, initial, diverged, tol):
    """(success, decreased) from the measured values (arrays)."""
    residual = np.asarray(residual, float)
    ok = np.isfinite(residual) & (np.asarray(diverged) == 0)
    success = ok & (residual <= tol)
    decreased = ok & (residual < np.asarray(initial, float))
    return success, decreased


def _run(p, ds: xr.Dataset, arm_name: str, solver: str, pred: dict) -> RunResult:
    """One arm and solver: the measured solves (mismatch, A_factor, target), the prediction,
    their agreement."""
    ks = ds["mismatch"].values
    # ds dims may come in the sweep's order: make it (mismatch, A_factor, target)
    ds = ds.transpose("mismatch", "A_factor", "target")
    success, decreased = outcomes(
        ds["residual"].values, ds["initial_residual"].values, ds["diverged"].values, p["tol"]
    )
    stack = {
        key: np.stack([pred[float(k)][key] for k in ks])
        for key in ("rho", "contractive", "predicted_iterations", "predicted_success")
    }
    eig = np.stack([pred[float(k)]["eig_min_re"] for k in ks])  # (k, t)
    contractive, psucc = stack["contractive"], stack["predicted_success"]
    expanding = ~contractive
    its = np.where(success, ds["iterations"].values, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median_its = np.nanmedian(its, axis=-1)
            pred_median = np.nanmedian(stack["predicted_iterations"], axis=-1)
            both = success & psucc
            ratio = (
                np.nanmedian(
                    np.where(
                        both,
                        ds["iterations"].values / np.maximum(stack["predicted_iterations"], 1),
                        np.nan,
                    )
                )
                if both.any()
                else np.nan
            )
    metrics = {
        "solves": float(success.size),
        "success_rate": float(success.mean()),
        "decreased_fraction": float(decreased.mean()),
        "predicted_success_rate": float(psucc.mean()),
        "contractive_fraction": float(contractive.mean()),
        "agreement_linear": float(np.mean(psucc == success)),
        "agreement_contraction": float(np.mean(contractive == decreased)),
        "agree_linear": float(np.sum(psucc == success)),
        "agree_contraction": float(np.sum(contractive == decreased)),
        "expanding": float(expanding.sum()),
        "expanding_success": float(np.sum(expanding & success)),
        "contractive_not_decreased": float(np.sum(contractive & ~decreased)),
        "expanding_decreased": float(np.sum(expanding & decreased)),
        "median_rho_contraction_disagrees": float(np.median(stack["rho"][contractive != decreased]))
        if np.any(contractive != decreased)
        else math.nan,
        "slow_over_fast_at_q0": _conditioning(arm_name),
        "median_iterations": float(np.nanmedian(its)) if success.any() else math.nan,
        "iterations_over_predicted_median": float(ratio),
        "diverged_fraction": float(np.mean(ds["diverged"].values == 1)),
    }
    dims = ("mismatch", "A_factor", "target")
    units = ik_map_solve.UNITS
    out = {m: (dims, ds[m].values, {"units": units[m]}) for m in ik_map_solve.METRICS}
    out["success"] = (dims, success.astype(np.int8), {"units": "1"})
    out["decreased"] = (dims, decreased.astype(np.int8), {"units": "1"})
    out["rho"] = (dims, np.where(np.isfinite(stack["rho"]), stack["rho"], np.nan), {"units": "1"})
    out["contractive"] = (dims, contractive.astype(np.int8), {"units": "1"})
    out["predicted_success"] = (dims, psucc.astype(np.int8), {"units": "1"})
    out["predicted_iterations"] = (dims, stack["predicted_iterations"], {"units": "1"})
    out["eig_min_re_JtJ"] = (("mismatch", "target"), eig, {"units": "1"})
    m2 = ("mismatch", "A_factor")
    out["success_rate"] = (m2, success.mean(-1), {"units": "1"})
    out["predicted_success_rate"] = (m2, psucc.mean(-1), {"units": "1"})
    out["contractive_fraction"] = (m2, contractive.mean(-1), {"units": "1"})
    out["median_iterations"] = (m2, median_its, {"units": "1"})
    out["predicted_median_iterations"] = (m2, pred_median, {"units": "1"})
    A0 = base_A(arm_name)
    data = xr.Dataset(
        out,
        coords={
            "mismatch": ("mismatch", ks.astype(float), {"units": "1"}),
            "A_factor": ("A_factor", ds["A_factor"].values.astype(float), {"units": "1"}),
            "target": ("target", ds["target"].values.astype(np.int64), {"units": "1"}),
            "A": (
                "A_factor",
                ds["A_factor"].values * A0,
                {"units": "rad per unit of ‖J̌ᵀ(f − x*)‖"},
            ),
        },
        attrs={"arm": arm_name, "solver": solver, "A_base": A0},
    )
    return RunResult(status="ok", metrics=metrics, data=data)


def _conditioning(name: str) -> float:
    """(σ_6/σ_1)² of J̌(q0): the slowest pose-moving mode's share of the fastest one (at
    A_factor = 1 the start's own map contracts it by 1 − this per iteration)."""
    import jax.numpy as jnp

    a = arm(name)
    sv = np.linalg.svd(np.asarray(a["model"].jacobian(jnp.asarray(a["q0"]))), compute_uv=False)
    return float((sv[min(TASK_RANK, sv.size) - 1] / sv[0]) ** 2)


def _fig_map(data, params, path):
    from matplotlib.lines import Line2D

    arms = list(dict.fromkeys(d.attrs["arm"] for _, d in data))
    solvers = list(dict.fromkeys(d.attrs["solver"] for _, d in data))
    fig, ax = plotting.grid(
        len(arms),
        len(solvers),
        "IK success rate over (A, calibration error): measured, predicted boundaries",
        size=(4.2 * len(solvers) + 1.5, 3.4 * len(arms) + 1.2),
        margins={"wspace": 0.9, "hspace": 0.9},
    )
    mesh = None
    for name, ds in data:
        a = ax[arms.index(ds.attrs["arm"]), solvers.index(ds.attrs["solver"])]
        la = np.log10(ds["A_factor"].values)
        km = np.arange(ds["mismatch"].size)
        mesh = a.pcolormesh(
            la, km, ds["success_rate"].values, cmap="viridis", vmin=0, vmax=1, shading="nearest"
        )
        if ds["mismatch"].size > 1:
            a.contour(
                la, km, ds["contractive_fraction"].values, levels=[0.5], colors="c", linewidths=1.4
            )
            a.contour(
                la,
                km,
                ds["predicted_success_rate"].values,
                levels=[0.5],
                colors="r",
                linewidths=1.2,
                linestyles="--",
            )
        a.axvline(np.log10(2.0), color="0.6", lw=0.8, ls=":")
        a.set_yticks(km, [f"{k:g}" for k in ds["mismatch"].values])
        agree = float(np.mean(ds["predicted_success"].values == ds["success"].values))
        a.set(
            xlabel="log10 (A / suggest_A)",
            ylabel="mismatch k",
            title=f"{ds.attrs['arm']} {ds.attrs['solver']}: agreement {agree:.1%}",
        )
        a.title.set_fontsize(9)
    if mesh is not None:
        fig.colorbar(mesh, ax=ax.ravel().tolist(), label="success rate", shrink=0.8)
    handles = [
        Line2D([], [], color="c", lw=1.4, label="rho < 1 for half the targets"),
        Line2D([], [], color="r", lw=1.2, ls="--", label="linear prediction: half succeed"),
        Line2D([], [], color="0.6", lw=0.8, ls=":", label="A = 2 suggest_A (bound at q0, k=0)"),
    ]
    fig.legend(handles=handles, loc="lower center", fontsize=8, ncol=3, frameon=False)
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Fraction of the targets each solver reached to ‖f(q) − x*‖ <= "
        f"{params['tol']:g} within {params['n_iter']} iterations, over A (in units of "
        "suggest_A(J̌(q0))) and the calibration-error scale k, per arm (rows) and solver "
        "(columns); cyan: where the linearised map I + A·φ'·J̌ᵀJ at the target joints "
        "contracts for half the targets; red dashed: where the linear prediction with the "
        "budget says half succeed (beyond the thesis).",
    }


def _fig_iterations(data, params, path):
    fig, ax = plotting.grid(1, 1, "Iterations: measured vs linear prediction", size=(7.0, 5.5))
    a = ax[0, 0]
    cmap = plotting.plt.get_cmap("tab10")
    lo, top = np.inf, 1.0
    for i, (name, ds) in enumerate(data):
        both = (ds["success"].values == 1) & (ds["predicted_success"].values == 1)
        m = ds["iterations"].values[both]
        pr = ds["predicted_iterations"].values[both]
        if m.size:
            top = max(top, float(m.max()), float(pr.max()))
            lo = min(lo, float(m.min()), float(pr.min()))
        a.plot(pr, m, ".", ms=3, color=cmap(i % 10), label=name)
    lo = max(1.0, lo) if np.isfinite(lo) else 1.0
    a.plot([lo, top], [lo, top], color="0.3", lw=1, label="measured = predicted")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set(
        xlabel="predicted iterations (linearised map)",
        ylabel="iterations used",
        title="solves that succeeded and were predicted to",
    )
    a.legend(fontsize=7, markerscale=3, loc="upper left")
    plotting.save(fig, path)
    return {
        "file": path.name,
        "thesis_figure": None,
        "caption": "Inner iterations each successful solve used against the first n at which the "
        "linearised residual ‖J·Mⁿ·(q0 − q*)‖ reaches the tolerance (beyond the thesis).",
    }


EXPERIMENT = IkMap()
