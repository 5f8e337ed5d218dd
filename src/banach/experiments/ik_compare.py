"""Experiment ``ik-compare`` — beyond the thesis (Chapter 4's solvers side by side): every IK
solver, open and closed loop, on a miscalibrated arm along a path that approaches a singular
configuration.

Two arms, each as a *model* (what the controller knows) and an *exact* arm (what moves):

- ``8axis``: the thesis's canonical 8-axis arm ((4.8)–(4.9)) and its exact form ((4.10), Table 4.1
  with the doubled angles), the mismatch scaled by ``mismatch`` (1 = the thesis's): lengths
  L = Ľ + k·(L − Ľ), tool point r̃ = r̃̌ + k·(r̃ − r̃̌), axis angles k × Table 4.1;
- ``panda`` (or ``urdf`` for a user file): the Franka Emika Panda shipped with banach
  (:func:`banach.kinematics.robots.panda`, base ``panda_link0``, tip ``panda_hand_tcp``) or the
  chain between ``base`` and ``tip`` of ``--set urdf=PATH``; the exact arm is
  :func:`banach.kinematics.perturb` of it with an error "as in Table 4.1": axis i rotated by
  k × row i of Table 4.1's doubled angles (rows repeat for more than 8 joints), shift i scaled by
  1 + k·(0.2, 0.2, 0.1, …) (the relative errors of L1, L2, L3 in (4.10), repeating) and the tool
  point by 1 + k·(0.04, −0.04, −0.08) componentwise (r̃/r̃̌ − 1 of the 8-axis arm).

The path: q_N(s) = q_a + s·(q_b − q_a), s ∈ [0, 1], x_N(s) = the *model's* 12-row output at q_N(s)
(as in ik-8axis: the nominal comes from the canonical model). q_a: the ik-8axis q_ini (8-axis),
the Panda's "ready" pose (0, −π/4, 0, −3π/4, 0, π/2, π/4), the middle of the joint limits (a user
URDF), or ``q_start``. q_b, unless ``q_end`` is given, is found by a fixed rule (no tuning): along
each single joint from q_a (within its limits and ±π), the point where σ_min(J̌) — the k-th singular
value of the model's 12-row Jacobian, k = min(6, n), since rank J ≤ 6 — is smallest (a 61-point
grid, then a bounded scalar minimisation); the joint with the smallest value wins. So the path
ends at a singular configuration of the model (σ_min(J̌(q_b)) is reported).

Solvers (banach.kinematics.ik, one interface): ``pinv`` (4.1), ``dls`` (4.2), ``lm``
(Levenberg–Marquardt), ``fpt-jt`` (FPT-Jᵀ, (3.11)/(4.6)), ``adaptive`` (abstract rotations,
(4.3)/(4.11), our reconstruction). The Jacobian-free σ solver (3.12) is not applicable: it needs
a square task (dim q = dim x) and these tasks are 12 × 8 and 12 × 7. Each runs

- *open loop*: residual and Jacobian from the model, q then applied to the exact arm (what a user
  who trusts the model gets); the error reported is the exact arm's, against x_N;
- *closed loop*: residual from the pose measured on the exact arm, Jacobian from the model (J̌).

All start at q_a, warm-start along the path, 60 inner steps for the first 10 points then 10 (the
thesis schedule), stopping early at ‖f(q) − x_N‖ ≤ ``tol``. FPT solvers: φ_atanh (D = 0.3),
A = suggest_A(J̌(q_a), φ_atanh, ``A_fraction``).

Mismatch sweep (the probe of issue 5): closed-loop FPT-Jᵀ and the adaptive solver (thesis values
R_a = 100, λ_a = 5e-4, and R_a = 3, λ_a = 1, docs/decisions.md) for each scale in ``sweep``,
beside the *exact-Jacobian optimum*: closed-loop LM with the exact arm's own Jacobian, the best a
solver can do on that arm (where it leaves an error, the exact arm cannot follow the path: a
pose beyond its reach). A run *fails* when it diverges or its median, over the second half of the
path, of the position error in excess of the exact-Jacobian optimum's exceeds ``fail_fraction`` ×
the median model error there (it did not remove the model error it could have removed). The
exact arm *reaches the path* when the optimum's median error there is at most REACH_FRACTION ×
the model error; the adaptive solver is judged at a scale where it does, and the sign diagnostic
min Re λ(J̌ᵀJ) is evaluated at the joints the closed loop must reach (the optimum's).
"""

from __future__ import annotations

import csv
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import xarray as xr

from .. import plotting
from ..batch import batched
from ..fpt import phi_atanh
from ..kinematics.chain import (
    EIGHT_AXIS_ANGLES,
    SerialChain,
    eight_axis_canonical,
    eight_axis_exact,
    perturb,
)
from ..kinematics.ik import (
    AdaptiveAbstractRotation,
    ChainKinematics,
    DampedLeastSquares,
    FPTJacobianTranspose,
    Functions,
    LevenbergMarquardt,
    PseudoInverse,
    suggest_A,
)
from ..kinematics.lie import geodesic_angle, so3_exp, so3_log
from ..kinematics.robots import PANDA_READY, ROBOTS, panda
from ..kinematics.urdf import chain_from_urdf
from ..solve import report_fields
from .base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim

SOLVERS = ("pinv", "dls", "lm", "fpt-jt", "adaptive")
FPT_SOLVERS = ("fpt-jt", "adaptive")
LOOPS = ("open", "closed")
SWEEP_SOLVERS = ("fpt-jt", "adaptive", "adaptive-R3")
ROW_UNITS = "1 (rows 0-8: rotation entries, row-major), m (rows 9-11: position)"
Q_INI_8AXIS = np.array([0.0, 0.3, -0.4, 0.5, 0.2, -0.3, 0.4, 0.1])
#: Table 4.1-sized relative errors: L1, L2, L3 of (4.10) over (4.9); r̃ of (4.10) over (4.9)'s
LENGTH_PATTERN = np.array([0.2, 0.2, 0.1])
TOOL_PATTERN = np.array([2.6, 2.4, 2.3]) / 2.5 - 1.0
#: a path "ends at a singular configuration" when σ_min(J̌(q_b)) < this × σ_min(J̌(q_a))
SINGULAR_DEPTH = 1e-3
#: the exact arm "reaches the path" at a mismatch when the exact-Jacobian optimum (closed-loop LM
#: with the exact arm's own Jacobian) leaves a median position error over the second half of at
#: most this × the median model error there
REACH_FRACTION = 1e-3
NOT_APPLICABLE = (
    "sigma (Jacobian-free, (3.12)): not applicable — it needs a square task "
    "(dim q = dim x); the 12-row pose tasks here are 12 x 8 and 12 x n"
)


# ------------------------------------------------------------------------------------------
# Arms and paths
# ------------------------------------------------------------------------------------------


def task_rank(n: int) -> int:
    """The number of singular values of the 12-row Jacobian that can be non-zero: min(6, n)."""
    return min(6, n)


def _jacobian_singular_values(chain: SerialChain, q):
    return jnp.linalg.svd(chain.jacobian(q), compute_uv=False)


#: over many joint vectors, in chunks that keep jaxlib's batched SVD inline (banach.batch)
_singular_values = batched(_jacobian_singular_values, in_axes=(None, 0))


def sigma_min(chain: SerialChain, qs) -> np.ndarray:
    """σ_min(J̌) along qs (S, n): the task-rank-th singular value of the 12-row Jacobian."""
    k = task_rank(chain.n_joints)
    sv = _singular_values(chain, jnp.atleast_2d(jnp.asarray(qs, dtype=jnp.float64)))
    return np.asarray(sv[:, k - 1])


def singular_end(chain: SerialChain, q_a) -> tuple[np.ndarray, int]:
    """q_b: along each single joint from q_a, the σ_min(J̌) minimum; the smallest one wins.

    Per joint j the range is [max(lower_j, q_a,j − π), min(upper_j, q_a,j + π)], scanned on 61
    points, then refined by a bounded scalar minimisation in the two grid cells around the best
    point. Returns (q_b, j).
    """
    q_a = np.asarray(q_a, dtype=np.float64)
    lo = np.maximum(np.asarray(chain.lower), q_a - np.pi)
    hi = np.minimum(np.asarray(chain.upper), q_a + np.pi)
    best = (np.inf, None, None)
    for j in range(chain.n_joints):
        if not hi[j] > lo[j]:
            continue
        grid = np.linspace(lo[j], hi[j], 61)
        qs = np.repeat(q_a[None], grid.size, 0)
        qs[:, j] = grid
        vals = sigma_min(chain, qs)
        i = int(np.argmin(vals))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]

        def f(t, j=j):
            q = q_a.copy()
            q[j] = t
            return float(sigma_min(chain, q)[0])

        res = scipy.optimize.minimize_scalar(
            f, bounds=(a, b), method="bounded", options={"xatol": 1e-10}
        )
        t, v = (res.x, res.fun) if res.fun < vals[i] else (grid[i], vals[i])
        if v < best[0]:
            best = (v, j, t)
    _, j, t = best
    q_b = q_a.copy()
    q_b[j] = t
    return q_b, j


def eight_axis_mismatch(k: float) -> SerialChain:
    """The exact 8-axis arm with Table 4.1's mismatch scaled by k (k = 1: (4.10), Table 4.1)."""
    L0, L1 = np.array([1.0, 1.5, 2.0]), np.array([1.2, 1.8, 2.2])
    t0, t1 = np.array([2.5, 2.5, 2.5]), np.array([2.6, 2.4, 2.3])
    L = L0 + k * (L1 - L0)
    return eight_axis_exact(*L, tool_point=t0 + k * (t1 - t0), angles=k * EIGHT_AXIS_ANGLES)


def chain_mismatch(chain: SerialChain, k: float) -> SerialChain:
    """A chain with a Table 4.1-sized calibration error scaled by k (see the module docstring)."""
    n = chain.n_joints
    angles = np.resize(EIGHT_AXIS_ANGLES, (n, 3)) * k
    scales = 1.0 + k * np.resize(LENGTH_PATTERN, n)
    tool = np.asarray(chain.tool_point) * (1.0 + k * TOOL_PATTERN)
    return perturb(chain, angles, scales, tool)


def nominal_path(model: SerialChain, q_a, q_b, s, overshoot: float) -> np.ndarray:
    """x_N(s) (S, 12): a straight line of the tool point from p(q_a) through p(q_b), ``overshoot``
    × the segment beyond it at s = 1, with the orientation turned geodesically from R(q_a) to
    R(q_b) (reached at p(q_b), then held); both from the *model*.

    q_b is a singular configuration of the model found by :func:`singular_end`; when it is a
    reach boundary (a stretched elbow), the overshoot is out of the model's reach, so every
    solver is driven into the singularity (in open loop). u = (1 + overshoot)·s is the position
    along the segment.
    """
    R_a, p_a = model.forward(jnp.asarray(q_a))
    R_b, p_b = model.forward(jnp.asarray(q_b))
    u = (1.0 + overshoot) * np.asarray(s)
    w = np.asarray(so3_log(R_a.T @ R_b))
    out = []
    for ui in u:
        R = np.asarray(R_a) @ np.asarray(so3_exp(jnp.asarray(min(ui, 1.0) * w)))
        p = np.asarray(p_a) + ui * (np.asarray(p_b) - np.asarray(p_a))
        out.append(np.concatenate([R.reshape(9), p]))
    return np.asarray(out)


def _vector(text: str, n: int, key: str, what: str) -> np.ndarray:
    try:
        q = np.array([float(v) for v in text.split(",") if v.strip()], dtype=np.float64)
    except ValueError:
        q = np.zeros(0)
    if q.shape != (n,) or not np.all(np.isfinite(q)):
        raise BadInput(
            f"parameter {key}={text!r}: the {what} must be {n} finite joint values in "
            f"rad separated by commas (one per joint of the chain)"
        )
    return q


def robot_chain(params) -> tuple[str, SerialChain]:
    """(arm name, model chain) of the URDF arm: the shipped Panda, or ``urdf`` from the user."""
    if not params["urdf"]:
        default_base, default_tip = ROBOTS["panda"][1:]
        if (params["base"], params["tip"]) == (default_base, default_tip):
            return "panda", panda()
        try:
            return "panda", panda(params["base"], params["tip"])
        except ValueError as e:
            raise BadInput(
                f"parameters base={params['base']!r}, tip={params['tip']!r}: {e}"
            ) from None
    try:
        chain = chain_from_urdf(params["urdf"], params["base"], params["tip"])
    except ValueError as e:
        raise BadInput(f"parameter urdf={params['urdf']!r}: {e}") from None
    return "urdf", chain


def _start(name: str, chain: SerialChain, params) -> np.ndarray:
    n = chain.n_joints
    if params["q_start"]:
        return _vector(params["q_start"], n, "q_start", "start of the path")
    if name == "panda" and n == 7:
        return PANDA_READY.copy()
    lo, hi = np.asarray(chain.lower), np.asarray(chain.upper)
    mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    return np.clip(mid, lo, hi)


def build_arms(params, quick: bool = False) -> dict:
    """Every arm: {name: dict(model, exact(k), q_a, q_b, singular_joint)}; quick: the URDF arm
    only."""
    arms = {}
    if not quick:
        canon = eight_axis_canonical()
        q_b, j = singular_end(canon, Q_INI_8AXIS)
        arms["8axis"] = {
            "model": canon,
            "exact": eight_axis_mismatch,
            "q_a": Q_INI_8AXIS.copy(),
            "q_b": q_b,
            "singular_joint": j,
        }
    name, chain = robot_chain(params)
    q_a = _start(name, chain, params)
    if params["q_end"]:
        q_b, j = _vector(params["q_end"], chain.n_joints, "q_end", "end (target) of the path"), -1
    else:
        q_b, j = singular_end(chain, q_a)
    arms[name] = {
        "model": chain,
        "exact": lambda k, c=chain: chain_mismatch(c, k),
        "q_a": q_a,
        "q_b": q_b,
        "singular_joint": j,
    }
    return arms


# ------------------------------------------------------------------------------------------
# Solvers and runs
# ------------------------------------------------------------------------------------------


def make_solver(name: str, A: float, p, n: int):
    F = np.ones(12)
    F[:9] = p["F_pose"]
    W = np.full(n, p["W_joint"])
    tol = p["tol"]
    if name == "pinv":
        return PseudoInverse(rcond=p["rcond"], tol=tol)
    if name == "dls":
        return DampedLeastSquares(damping=p["damping"], tol=tol)
    if name == "lm":
        return LevenbergMarquardt(tau=p["tau"], tol=tol)
    if name == "fpt-jt":
        return FPTJacobianTranspose(A=A, phi=phi_atanh, tol=tol)
    if name == "adaptive":
        return AdaptiveAbstractRotation(
            A=A, phi=phi_atanh, R_a=p["R_a"], lam_a=p["lam_a"], F=F, W=W, tol=tol
        )
    if name == "adaptive-R3":
        return AdaptiveAbstractRotation(A=A, phi=phi_atanh, R_a=3.0, lam_a=1.0, F=F, W=W, tol=tol)
    raise ValueError(f"unknown solver {name!r}")


def track(solver, model, exact, loop, q_a, x_nom, p):
    """One run; returns the report as NumPy arrays with the errors *measured on the exact arm*."""
    # open loop: the model measures its own pose; closed loop: the exact arm does
    kinematics = (
        ChainKinematics(model) if loop == "open" else Functions(exact.output, model.jacobian)
    )
    qs, rep = solver.track(kinematics, q_a, x_nom, p["n_iter"], p["n_iter_first"], p["n_first"])
    qs.block_until_ready()
    rep = {k: np.asarray(v) for k, v in report_fields(rep).items()}
    x, pos, ori = _measure(exact, jnp.asarray(rep["q"]), jnp.asarray(x_nom))
    rep["model_residual"] = rep["residual"]
    rep["x"], rep["pos_err"], rep["ori_err"] = np.asarray(x), np.asarray(pos), np.asarray(ori)
    return rep


@eqx.filter_jit
def _measure(exact, qs, x_nom):
    """The exact arm's output at qs and its position / geodesic orientation error to x_nom."""
    x = jax.vmap(exact.output)(qs)
    pos = jnp.linalg.norm(x[:, 9:] - x_nom[:, 9:], axis=1)
    ori = jax.vmap(geodesic_angle)(x_nom[:, :9].reshape(-1, 3, 3), x[:, :9].reshape(-1, 3, 3))
    return x, pos, ori


def _median_second_half(v):
    return float(np.median(v[len(v) // 2 :]))


def near_singular_mask(sig: np.ndarray, fraction: float = 0.1) -> np.ndarray:
    """The ``fraction`` of points (at least one) with the smallest σ_min(J̌)."""
    k = max(1, math.ceil(fraction * sig.size))
    mask = np.zeros(sig.size, bool)
    mask[np.argsort(sig)[:k]] = True
    return mask


def run_metrics(rep, model_err) -> dict:
    """Per-run metrics. Joint-step statistics leave out point 0, whose step is the initial
    correction from q_a (it carries the whole model mismatch in closed loop); σ_min is that of
    J̌ at the run's own joints (the matrix its step inverts or transposes)."""
    sig = rep["sigma_min"][1:]
    step = rep["joint_step"][1:]
    near = near_singular_mask(sig)
    return {
        "pos_err_final": float(rep["pos_err"][-1]),
        "pos_err_median": float(np.median(rep["pos_err"])),
        "pos_err_max": float(np.max(rep["pos_err"])),
        "pos_err_median_second_half": _median_second_half(rep["pos_err"]),
        "ori_err_final": float(rep["ori_err"][-1]),
        "ori_err_median": float(np.median(rep["ori_err"])),
        "model_err_median": float(np.median(model_err)),
        "model_err_median_second_half": _median_second_half(model_err),
        "model_err_final": float(model_err[-1]),
        "own_model_err_median": float(np.median(rep["own_model_err"])),
        "pos_err_over_model_err_median": float(np.median(rep["pos_err"]) / np.median(model_err)),
        "joint_step_first_point": float(rep["joint_step"][0]),
        "joint_step_max": float(np.max(step)),
        "joint_step_median": float(np.median(step)),
        "joint_step_max_near_singular": float(np.max(step[near])),
        "sigma_min_at_joint_step_max": float(sig[int(np.argmax(step))]),
        "sigma_min_min": float(np.min(sig)),
        "inner_step_norm_max": float(np.max(rep["inner_step_norm_max"])),
        "iterations_mean": float(np.mean(rep["iterations"])),
        "iterations_max": float(np.max(rep["iterations"])),
        "model_residual_final": float(rep["model_residual"][-1]),
    }


def step_bound(phi=phi_atanh) -> float:
    """sup |φ(ξ) − ξ*| of φ_atanh: atanh(1/2) + ξ* ≈ 0.809 (the largest FPT inner step norm)."""
    return float(np.arctanh(0.5) + phi.xi_star)


class IkCompare(Experiment):
    name = "ik-compare"
    thesis_section = "4"
    thesis_figures = ()
    summary = (
        "IK solvers open vs closed loop on a miscalibrated 8-axis arm and Panda, along a "
        "path to a singular configuration; mismatch sweep for FPT-Jᵀ vs adaptive"
    )
    quick_note = (
        "the URDF arm (Panda) only, (points - 1)/4 + 1 points (101 instead of 401) on "
        "the same path, mismatch sweep 1, 5, 20 instead of 1, 2, 3, 5, 10, 20; every "
        "other parameter unchanged (the 8-axis arm adds five compilations)"
    )
    typical_seconds = 88  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("pos_err_median", "ori_err_median")
    decisions = (
        "ik-compare: the two arms and the size of the calibration error",
        "ik-compare: the path ends at a singular configuration found by a fixed rule",
        "ik-compare: open and closed loop, errors always measured on the exact arm",
        "ik-compare: joint steps against σ_min, point 0 left out",
        'ik-compare: when does plain FPT-Jᵀ with J̌ "fail"?',
        "Robots as package data: the Panda URDF under banach/kinematics/robots/panda/",
        "FPT-Jᵀ and the rule for A",
        "Adaptive FPT with abstract rotations: what we built (our reconstruction)",
    )
    dt_param = None  # the Δt/2 check halves the s step: see halve_dt
    params = (
        Param(
            "points",
            401,
            "",
            "points on s in [0, 1] (quick: (points - 1)/4 + 1)",
            low=11,
            high=100_000,
        ),
        Param(
            "mismatch",
            1.0,
            "1",
            "scale of Table 4.1's calibration error (1 = thesis)",
            low=0,
            high=100,
        ),
        Param(
            "sweep",
            "1,2,3,5,10,20",
            "1",
            "mismatch scales of the FPT-Jᵀ vs adaptive probe (comma-separated)",
        ),
        Param(
            "overshoot",
            0.05,
            "1",
            "the tool line goes this fraction of its length beyond p(q_b)",
            low=0,
            high=1,
        ),
        Param(
            "fail_fraction",
            0.5,
            "1",
            "a closed-loop run fails if its median error (2nd half) > this x the model error",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param(
            "n_iter",
            10,
            "",
            "inner steps per point after the first n_first (thesis)",
            low=1,
            high=10000,
        ),
        Param(
            "n_iter_first",
            60,
            "",
            "inner steps for the first n_first points (thesis)",
            low=1,
            high=10000,
        ),
        Param("n_first", 10, "", "points with n_iter_first inner steps", low=0, high=100000),
        Param(
            "tol", 1e-10, "1", "stop a point's inner loop at ‖f(q) − x_N‖ <= tol (12 rows)", low=0
        ),
        Param(
            "rcond",
            1e-10,
            "1",
            "pinv: singular values below rcond·σ_max dropped",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param("damping", 1e-4, "m^2", "dls: damping μ", low=0, low_inclusive=False),
        Param("tau", 1e-3, "1", "lm: μ0 = tau·max diag(JᵀJ)", low=0, low_inclusive=False),
        Param(
            "A_fraction",
            1.0,
            "1",
            "FPT: A = suggest_A(J̌(q_a), φ_atanh, fraction)",
            low=0,
            low_inclusive=False,
            high=2,
            high_inclusive=False,
        ),
        Param(
            "R_a",
            100.0,
            "1",
            "adaptive: abstract radius (thesis), > 1 (the unit vectors it holds)",
            low=1,
            low_inclusive=False,
        ),
        Param(
            "lam_a", 5e-4, "1", "adaptive: fraction λ_a of each rotation (thesis)", low=0, high=1
        ),
        Param(
            "F_pose",
            1.0,
            "1",
            "adaptive: 𝓕_ii of the 9 rotation rows, in (0, 1]",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param(
            "W_joint",
            1.0,
            "1",
            "adaptive: 𝓦_ii of every joint, in (0, 1]",
            low=0,
            low_inclusive=False,
            high=1,
        ),
        Param("urdf", "", "", "a user URDF file replacing the shipped Panda ('' = Panda)"),
        Param("base", "panda_link0", "", "base link of the URDF chain"),
        Param("tip", "panda_hand_tcp", "", "tip link of the URDF chain"),
        Param("q_start", "", "rad", "start joints of the URDF arm's path ('' = default)"),
        Param(
            "q_end",
            "",
            "rad",
            "end joints of the URDF arm's path ('' = nearest singular, see docs)",
        ),
    )

    def check(self, params):
        _sweep(params["sweep"])
        _, chain = robot_chain(params)
        n = chain.n_joints
        if params["q_start"]:
            _vector(params["q_start"], n, "q_start", "start of the path")
        if params["q_end"]:
            _vector(params["q_end"], n, "q_end", "end (target) of the path")

    def halve_dt(self, params):
        """The s step halves (the Δt/2 check of thesis §1.3, for IK): twice the intervals on the
        same path; the thesis schedule's first points (n_first) double so that they cover the same
        stretch of s. A, the inner step counts, tolerances and the mismatch are unchanged."""
        return self.resolve(
            dict(params, points=2 * (params["points"] - 1) + 1, n_first=2 * params["n_first"])
        )

    def step_size(self, params):
        return 1.0 / (params["points"] - 1)

    def run(self, params, quick, progress):
        p = dict(params)
        points = (p["points"] - 1) // 4 + 1 if quick else p["points"]
        sweep = (1.0, 5.0, 20.0) if quick else _sweep(p["sweep"])
        s = np.linspace(0.0, 1.0, points)
        arms = build_arms(p, quick)
        runs, raw, paths, optimum_q = {}, {}, {}, {}
        compile_s = run_s = 0.0
        seen = set()
        n_runs = len(arms) * (len(SOLVERS) * len(LOOPS) + len(sweep) * (len(SWEEP_SOLVERS) + 1))
        progress.start(n_runs, "ik-compare runs")
        for arm, a in arms.items():
            model = a["model"]
            x_nom = nominal_path(model, a["q_a"], a["q_b"], s, p["overshoot"])
            A = float(suggest_A(model.jacobian(jnp.asarray(a["q_a"])), phi_atanh, p["A_fraction"]))
            exact = a["exact"](p["mismatch"])
            reps = {}
            for solver_name in SOLVERS:
                solver = make_solver(solver_name, A, p, model.n_joints)
                for loop in LOOPS:
                    t0 = time.perf_counter()
                    reps[solver_name, loop] = track(solver, model, exact, loop, a["q_a"], x_nom, p)
                    dt = time.perf_counter() - t0
                    if (arm, solver_name) in seen:
                        run_s += dt
                    else:
                        compile_s += dt
                        seen.add((arm, solver_name))
                    progress.advance(1)
            # the model error along the path: the mismatch at the joints that solve the model
            # (open-loop LM), |p_exact(q) − p_model(q)|
            q_ref = reps["lm", "open"]["q"]
            model_err = _model_err(model, exact, q_ref)
            paths[arm] = {
                "model": model,
                "exact": a["exact"],
                "x_nom": x_nom,
                "q_ref": q_ref,
                "model_err": model_err,
                "A": A,
                "q_a": a["q_a"],
                "q_b": a["q_b"],
                "singular_joint": a["singular_joint"],
                "n": model.n_joints,
                "sigma_min_q_b": float(sigma_min(model, a["q_b"])[0]),
                "sigma_min_q_a": float(sigma_min(model, a["q_a"])[0]),
            }
            for (solver_name, loop), rep in reps.items():
                rep["sigma_min"] = sigma_min(model, rep["q"])
                rep["own_model_err"] = _model_err(model, exact, rep["q"])
                name = f"{arm}-{solver_name}-{loop}"
                raw[name] = rep
                runs[name] = _run_result(
                    rep,
                    s,
                    model_err,
                    {"A": A if solver_name in FPT_SOLVERS else None},
                    _dataset(s, x_nom, rep, model_err, arm, solver_name, loop, a),
                )
            # the mismatch sweep: closed loop, FPT-Jᵀ and the adaptive solver
            for k in sweep:
                ex = a["exact"](k)
                me = _model_err(model, ex, q_ref)
                limit = p["fail_fraction"] * _median_second_half(me)
                # the exact-Jacobian optimum: LM in closed loop with the exact arm's Jacobian
                t0 = time.perf_counter()
                opt = track(
                    make_solver("lm", A, p, model.n_joints), ex, ex, "closed", a["q_a"], x_nom, p
                )
                run_s += time.perf_counter() - t0
                floor = _median_second_half(opt["pos_err"])
                reached = floor <= REACH_FRACTION * _median_second_half(me)
                mre = _min_re_eig(model, ex, opt["q"])  # at the joints the loop must reach
                optimum_q[arm, k] = opt["q"]
                common = {
                    "mismatch": k,
                    "exact_reaches_path": float(reached),
                    "exact_optimum_err_median_second_half": floor,
                    "failure_limit": limit,
                    "min_re_eig_JtJ_reached": mre,
                }
                for solver_name in (*SWEEP_SOLVERS, "lm-exact"):
                    if solver_name == "lm-exact":
                        rep = opt
                    else:
                        solver = make_solver(solver_name, A, p, model.n_joints)
                        t0 = time.perf_counter()
                        rep = track(solver, model, ex, "closed", a["q_a"], x_nom, p)
                        run_s += time.perf_counter() - t0
                    rep["sigma_min"] = sigma_min(model, rep["q"])
                    rep["own_model_err"] = _model_err(model, ex, rep["q"])
                    m = run_metrics(rep, me)
                    excess = _median_second_half(rep["pos_err"] - opt["pos_err"])
                    failed = bool(rep["diverged"][-1]) or excess > limit
                    name = f"sweep-{arm}-{solver_name}-k{k:g}"
                    runs[name] = RunResult(
                        status="diverged" if rep["diverged"][-1] else "ok",
                        diverged_at=_diverged_at(rep, s),
                        metrics=m
                        | common
                        | {"pos_err_excess_median_second_half": excess, "failed": float(failed)},
                    )
                    progress.advance(1)
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "s": s, "paths": paths, "sweep": sweep, "optimum_q": optimum_q},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        paths, sweep = result.extra["paths"], result.extra["sweep"]
        arms = list(paths)
        out = []
        # 1. open loop misses by the model error
        ratios = {
            f"{arm}-{sv}": m[f"{arm}-{sv}-open"]["pos_err_over_model_err_median"]
            for arm in arms
            for sv in SOLVERS
        }
        worst = max(max(r, 1 / r) if r > 0 else math.inf for r in ratios.values())
        out.append(
            claim(
                "open-loop-misses-by-model-error",
                "every open-loop solver (solve on the model, apply q to the exact arm) misses the "
                "target by about the model error: median position error / median model error "
                "within "
                "a factor 2 for every solver and arm; measured: the largest max(r, 1/r)",
                "beyond §4",
                "model-trusting solvers miss by the model error",
                worst if math.isfinite(worst) else None,
                "<=",
                2.0,
                kind="check",
                note="r by run: "
                + ", ".join(f"{k}: {v:.3g}" for k, v in ratios.items())
                + "; median model error: "
                + ", ".join(
                    f"{arm} {float(np.median(paths[arm]['model_err'])):.3g} m" for arm in arms
                ),
            )
        )
        # 2. closed loop: every solver's final error, against its open-loop final error
        fin = {
            f"{arm}-{sv}": (
                m[f"{arm}-{sv}-closed"]["pos_err_final"],
                m[f"{arm}-{sv}-open"]["pos_err_final"],
            )
            for arm in arms
            for sv in SOLVERS
        }
        out.append(
            claim(
                "closed-loop-final-errors",
                "closing the loop (measured pose in the residual, J̌ in the step) lowers every "
                "solver's "
                "final position error below its open-loop one; measured: the largest closed/open "
                "ratio of final position errors over solvers and arms",
                "beyond §4",
                "closed-loop solvers with J̌: compare and report",
                max(c / o for c, o in fin.values()),
                "<",
                1.0,
                note="final position error closed / open [m]: "
                + ", ".join(f"{k}: {c:.3g} / {o:.3g}" for k, (c, o) in fin.items()),
            )
        )

        # 3. pinv's joint step grows as σ_min -> 0
        def growth(run):
            return run["joint_step_max_near_singular"] / max(run["joint_step_median"], 1e-300)

        g = {(arm, loop): growth(m[f"{arm}-pinv-{loop}"]) for arm in arms for loop in LOOPS}
        depth = {arm: paths[arm]["sigma_min_q_b"] / paths[arm]["sigma_min_q_a"] for arm in arms}
        singular = [arm for arm in arms if depth[arm] < SINGULAR_DEPTH]
        out.append(
            claim(
                "pinv-step-grows-near-singularity",
                "open loop, on every arm whose path ends at a singular configuration of the model "
                f"(σ_min(J̌(q_b)) < {SINGULAR_DEPTH:g} × σ_min(J̌(q_a))): the pseudo-inverse's "
                "largest joint step per waypoint among the 10 % of points with the smallest "
                "σ_min(J̌(q)) is at least 10x its median joint step per waypoint (point 0 left "
                "out); measured: the smallest ratio",
                "§4.1, (4.1)",
                "the pseudo-inverse's steps grow as σ_min → 0",
                min(g[arm, "open"] for arm in singular) if singular else None,
                ">=",
                10.0,
                note=(
                    "arms tested: "
                    + (", ".join(singular) or "none")
                    + "; σ_min(J̌(q_b))/σ_min(J̌(q_a)): "
                    + ", ".join(f"{arm} {depth[arm]:.2g}" for arm in arms)
                    + "; "
                    + "; ".join(
                        f"{arm} {loop}: ratio {g[arm, loop]:.3g}, largest step per waypoint "
                        f"{m[f'{arm}-pinv-{loop}']['joint_step_max']:.3g} rad at σ_min "
                        f"{m[f'{arm}-pinv-{loop}']['sigma_min_at_joint_step_max']:.3g} (smallest "
                        "σ_min "
                        f"{m[f'{arm}-pinv-{loop}']['sigma_min_min']:.3g}); others' largest step: "
                        + ", ".join(
                            f"{sv} {m[f'{arm}-{sv}-{loop}']['joint_step_max']:.3g}"
                            for sv in SOLVERS[1:]
                        )
                        for arm in arms
                        for loop in LOOPS
                    )
                ),
            )
        )
        # 4. FPT steps bounded by construction
        bound = step_bound()
        fpt_norm = {
            k: r["inner_step_norm_max"]
            for k, r in m.items()
            if any(f"-{sv}-" in k + "-" for sv in SWEEP_SOLVERS)
        }
        out.append(
            claim(
                "fpt-inner-steps-bounded",
                "every inner step of the FPT solvers (FPT-Jᵀ, adaptive; both loops, every arm, the "
                "sweep) has ‖Δq‖ < 0.81 rad (φ_atanh: sup |φ(ξ) − ξ*| = atanh(1/2) + ξ* ≈ 0.8088); "
                "measured: the largest ‖Δq‖",
                "§2.3, (2.12)",
                "FPT steps are bounded by construction",
                max(fpt_norm.values()),
                "<",
                0.81,
                kind="check",
                note=f"sup of the step {bound:.7f} rad (reached to round-off when tanh saturates "
                "at "
                "a large initial error); largest inner-step norm of pinv: "
                + ", ".join(
                    f"{arm} {m[f'{arm}-pinv-closed']['inner_step_norm_max']:.3g}" for arm in arms
                ),
            )
        )
        # 5./6. the mismatch at which plain FPT-Jᵀ with J̌ fails; does the adaptive one help there?
        for arm in arms:
            out += _failure_claims(arm, m, sweep, params)
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, s, paths = result.extra["raw"], result.extra["s"], result.extra["paths"]
        m = {k: r.metrics for k, r in result.runs.items()}
        figs = []
        colors = dict(
            zip(SOLVERS, ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple"))
        )
        for arm, path in paths.items():
            fig, ax = plotting.grid(
                2,
                2,
                f"ik-compare, {arm}: open loop (dashed) vs closed loop "
                "(solid), path to a singular configuration",
                size=(13, 9),
            )
            ax[0, 0].semilogy(
                s,
                np.maximum(path["model_err"], 1e-16),
                color="0.35",
                lw=2,
                label="model error |p_exact(q) − p_model(q)|, open-loop LM q",
            )
            for sv in SOLVERS:
                for loop, ls in (("open", "--"), ("closed", "-")):
                    r = raw[f"{arm}-{sv}-{loop}"]
                    ax[0, 0].semilogy(
                        s,
                        np.maximum(r["pos_err"], 1e-16),
                        ls,
                        color=colors[sv],
                        label=f"{sv} {loop}",
                    )
                    ax[0, 1].loglog(
                        np.maximum(r["sigma_min"][1:], 1e-16),
                        np.maximum(r["joint_step"][1:], 1e-16),
                        "." if loop == "open" else "x",
                        ms=3,
                        color=colors[sv],
                        label=f"{sv} {loop}",
                    )
                    ax[1, 0].plot(s, r["iterations"], ls, color=colors[sv], label=f"{sv} {loop}")
                    ax[1, 1].semilogy(s, np.maximum(r["sigma_min"], 1e-16), ls, color=colors[sv])
            ax[0, 0].set(xlabel="s [1]", ylabel="position error on the exact arm [m]")
            ax[0, 0].legend(fontsize=6, ncol=2)
            ax[0, 1].set(
                xlabel="σ_min(J̌(q)) at the run's joints [1]",
                ylabel="joint step per waypoint [rad]",
                title="open (dots) and closed (crosses) loop, point 0 left out",
            )
            ax[0, 1].legend(fontsize=6, ncol=2)
            ax[1, 0].set(xlabel="s [1]", ylabel="inner iterations per point [1]")
            ax[1, 1].set(
                xlabel="s [1]",
                ylabel="σ_min(J̌(q(s))) [1]",
                title="task-rank singular value of the model Jacobian at each run's q",
            )
            fpath = outdir / f"compare_{arm}.png"
            plotting.save(fig, fpath)
            figs.append(
                {
                    "file": fpath.name,
                    "thesis_figure": None,
                    "caption": f"{arm}: position error of every solver open (dashed) and "
                    "closed loop (solid) with the model error; joint step per "
                    "waypoint against σ_min(J̌(q)); inner iterations per point; "
                    "σ_min(J̌(q)) along the path.",
                }
            )
        # mismatch sweep
        sweep = result.extra["sweep"]
        fig, ax = plotting.grid(
            1,
            len(paths),
            "Mismatch sweep, closed loop: median position error over the second half of the "
            "path, in excess of the exact-Jacobian optimum",
            size=(12, 4.5),
        )
        for c, arm in enumerate(paths):
            a = ax[0, c]

            def col(key, sv="fpt-jt", arm=arm):
                return np.array([m[f"sweep-{arm}-{sv}-k{k:g}"][key] for k in sweep], dtype=float)

            limit = col("failure_limit")
            shown = [limit]
            for sv, colour in zip(SWEEP_SOLVERS, ("tab:blue", "tab:purple", "tab:pink")):
                y = col("pos_err_excess_median_second_half", sv)
                shown.append(y)
                a.loglog(sweep, np.maximum(y, 1e-16), "o-", color=colour, label=sv)
            a.loglog(sweep, limit, "k:", label="failure limit (fail_fraction x model error)")
            # the optimum's own error spans round-off to decimetres: values below the axis are
            # drawn on its bottom edge (the label says so)
            finite = np.concatenate(shown)
            finite = finite[np.isfinite(finite) & (finite > 0)]
            low = 0.1 * finite.min() if finite.size else 1e-16
            a.loglog(
                sweep,
                np.maximum(col("exact_optimum_err_median_second_half"), low),
                "s--",
                color="0.5",
                ms=4,
                label="exact-Jacobian optimum's own error (below the axis: on its edge)",
            )
            off = col("exact_reaches_path") == 0
            if off.any():
                a.plot(
                    np.asarray(sweep)[off],
                    limit[off],
                    "x",
                    color="tab:red",
                    ms=10,
                    mew=2,
                    label="exact arm does not reach the path",
                )
            a.set_ylim(bottom=low / 1.5)
            a.set(xlabel="mismatch scale k (x Table 4.1) [1]", ylabel="error [m]", title=arm)
            a.legend(fontsize=6, loc="lower right")
        fpath = outdir / "mismatch_sweep.png"
        plotting.save(fig, fpath)
        figs.append(
            {
                "file": fpath.name,
                "thesis_figure": None,
                "caption": "Closed-loop FPT-Jᵀ and the adaptive solver (thesis values and "
                "R_a = 3, λ_a = 1) against the scale of Table 4.1's mismatch: the median error "
                "over the second half of the path in excess of the exact-Jacobian optimum's "
                "(closed-loop LM with the exact arm's Jacobian), the failure limit, the "
                "optimum's own error, and the scales where the exact arm cannot follow the path.",
            }
        )
        _write_table(outdir / "comparison.csv", result)
        return figs


def _failure_claims(arm: str, m: dict, sweep, params) -> list[dict]:
    """Claims 5 and 6 of ``arm``: the smallest sweep scale at which plain closed-loop FPT-Jᵀ
    fails, and the adaptive solver at the smallest scale where the exact arm reaches the path and
    plain FPT-Jᵀ fails (the test point)."""

    def run(sv, k):
        return m[f"sweep-{arm}-{sv}-k{k:g}"]

    fails = {k: bool(run("fpt-jt", k)["failed"]) for k in sweep}
    reached = {k: bool(run("fpt-jt", k)["exact_reaches_path"]) for k in sweep}
    fail_k = [k for k in sweep if fails[k]]
    k0 = fail_k[0] if fail_k else None
    rows = "; ".join(
        f"k={k:g}: exact-Jacobian optimum "
        f"{run('fpt-jt', k)['exact_optimum_err_median_second_half']:.3g} m "
        f"({'reaches' if reached[k] else 'does not reach'} the path), limit "
        f"{run('fpt-jt', k)['failure_limit']:.3g} m, excess "
        + ", ".join(
            f"{sv} {run(sv, k)['pos_err_excess_median_second_half']:.3g} m"
            + (" (fails)" if run(sv, k)["failed"] else "")
            for sv in SWEEP_SOLVERS
        )
        + ", min Re λ(J̌ᵀJ)/λ_max at the reached joints "
        + f"{run('fpt-jt', k)['min_re_eig_JtJ_reached']:.2g}"
        for k in sweep
    )
    out = [
        claim(
            f"fpt-jt-failure-mismatch-{arm}",
            f"{arm}: plain closed-loop FPT-Jᵀ with J̌ does not fail at the thesis's mismatch; "
            "measured: the smallest sweep scale at which it fails (median error over the second "
            "half in excess of the exact-Jacobian optimum's > fail_fraction x model error, or "
            "diverged)",
            "§4.2 (issue 5 probe)",
            "at the thesis's mismatch plain FPT-Jᵀ already converges",
            k0,
            ">",
            1.0,
            note=("no scale in the sweep fails; " if k0 is None else "") + rows,
        )
    ]
    # the test point: the exact arm reaches the path there, and plain FPT-Jᵀ fails
    test = [k for k in sweep if reached[k] and fails[k]]
    kt = test[0] if test else None
    # where plain passes on a reachable path but an adaptive setting fails (reported beside it)
    worse = [
        f"k={k:g} ({', '.join(sv for sv in SWEEP_SOLVERS[1:] if run(sv, k)['failed'])})"
        for k in sweep
        if reached[k] and not fails[k] and any(run(sv, k)["failed"] for sv in SWEEP_SOLVERS[1:])
    ]
    unreached = [f"{k:g}" for k in sweep if not reached[k]]
    context = (
        f"the exact arm does not reach the path at k = {', '.join(unreached) or 'none'}; plain "
        "passes where an adaptive setting fails (reachable paths only): "
        + (", ".join(worse) or "nowhere")
    )
    if kt is None:
        measured = None
        note = (
            f"plain FPT-Jᵀ fails at no sweep scale where the exact arm reaches the path on {arm} "
            f"(it fails at k = {', '.join(f'{k:g}' for k in fail_k) or 'none'}); " + context
        )
    else:
        limit = run("fpt-jt", kt)["failure_limit"]
        pl = run("fpt-jt", kt)["pos_err_excess_median_second_half"]
        ad = {
            sv: run(sv, kt)["pos_err_excess_median_second_half"]
            for sv in ("adaptive", "adaptive-R3")
        }
        best = min(ad, key=ad.get)
        measured = ad[best] / limit
        note = (
            f"test point k={kt:g} (the exact arm reaches the path: optimum "
            f"{run('fpt-jt', kt)['exact_optimum_err_median_second_half']:.3g} m; failure limit "
            f"{limit:.3g} m); excess error over the optimum: plain {pl:.3g} m, adaptive "
            f"(R_a={params['R_a']:g}, λ_a={params['lam_a']:g}) {ad['adaptive']:.3g} m, adaptive "
            f"(R_a=3, λ_a=1) {ad['adaptive-R3']:.3g} m; better adaptive / plain = "
            f"{ad[best] / pl:.3g} ({best}); " + context
        )
    out.append(
        claim(
            f"adaptive-at-failure-mismatch-{arm}",
            f"{arm}: at the smallest mismatch where the exact arm reaches the path and plain "
            "FPT-Jᵀ fails, the better of the two adaptive settings does not fail; measured: its "
            "median error (second half) in excess of the exact-Jacobian optimum's / the failure "
            "limit fail_fraction x model error",
            "§4.2, (4.3), (4.11)",
            "the adaptive solver with abstract rotations helps where the "
            "approximate Jacobian fails",
            measured,
            "<=",
            1.0,
            note=note,
        )
    )
    return out


def _sweep(text: str) -> tuple[float, ...]:
    try:
        ks = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        ks = ()
    if not ks or not all(math.isfinite(k) and 0 <= k <= 100 for k in ks):
        raise BadInput(
            f"parameter sweep={text!r}: must be comma-separated mismatch scales in "
            "[0, 100], e.g. '1,2,5'"
        )
    return tuple(sorted(set(ks)))


@eqx.filter_jit
def _position_gap(model, exact, qs):
    return jnp.linalg.norm(jax.vmap(exact.position)(qs) - jax.vmap(model.position)(qs), axis=1)


def _model_err(model, exact, qs):
    """|p_exact(q) − p_model(q)| along qs (S, n): the model error where the arm is."""
    return np.asarray(_position_gap(model, exact, jnp.asarray(qs, dtype=jnp.float64)))


@eqx.filter_jit
def _re_eig(model, exact, qs):
    def one(q):
        lam = jnp.linalg.eigvals(model.jacobian(q).T @ exact.jacobian(q))
        return jnp.min(lam.real) / jnp.max(jnp.abs(lam))

    return jax.vmap(one)(qs)


def _min_re_eig(model, exact, qs) -> float:
    """min over qs of min Re λ(J̌ᵀJ)/max|λ| (< 0: the plain Jᵀ iteration can diverge there)."""
    return float(np.min(np.asarray(_re_eig(model, exact, jnp.asarray(qs, dtype=jnp.float64)))))


def _diverged_at(rep, s):
    if not rep["diverged"][-1]:
        return None
    return {"s": float(s[int(np.argmax(rep["diverged"]))])}


def _run_result(rep, s, model_err, extra, data):
    metrics = run_metrics(rep, model_err) | {k: v for k, v in extra.items() if v is not None}
    return RunResult(
        status="diverged" if rep["diverged"][-1] else "ok",
        diverged_at=_diverged_at(rep, s),
        metrics=metrics,
        data=data,
    )


def _write_table(path, result):
    """One row per (arm, solver, loop): the comparison table (also in summary.json's runs)."""
    cols = (
        "pos_err_final",
        "pos_err_median",
        "model_err_median",
        "ori_err_median",
        "joint_step_max",
        "sigma_min_at_joint_step_max",
        "joint_step_max_near_singular",
        "inner_step_norm_max",
        "iterations_mean",
    )
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("arm", "solver", "loop", "status") + cols)
        for arm in result.extra["paths"]:
            for sv in SOLVERS:
                for loop in LOOPS:
                    r = result.runs[f"{arm}-{sv}-{loop}"]
                    w.writerow(
                        (arm, sv, loop, r.status) + tuple(f"{r.metrics[c]:.6g}" for c in cols)
                    )
        w.writerow(("sigma", "-", "-", "not applicable: " + NOT_APPLICABLE) + ("",) * len(cols))


def _dataset(s, x_nom, rep, model_err, arm, solver, loop, a) -> xr.Dataset:
    n = rep["q"].shape[1]
    data = {
        "q": (
            ("s", "joint"),
            rep["q"],
            {"units": "rad", "long_name": "joint coordinates after each point"},
        ),
        "x_nom": (
            ("s", "row"),
            x_nom,
            {"units": ROW_UNITS, "long_name": "nominal 12-row output (tool line of the model)"},
        ),
        "x": (
            ("s", "row"),
            rep["x"],
            {"units": ROW_UNITS, "long_name": "achieved output measured on the exact arm"},
        ),
        "pos_err": (
            "s",
            rep["pos_err"],
            {"units": "m", "long_name": "position error on the exact arm |p - p_nom|"},
        ),
        "ori_err": (
            "s",
            rep["ori_err"],
            {"units": "rad", "long_name": "orientation error on the exact arm, geodesic angle"},
        ),
        "model_err": (
            "s",
            model_err,
            {
                "units": "m",
                "long_name": "model error |p_exact(q) - p_model(q)| at the open-loop LM joints",
            },
        ),
        "own_model_err": (
            "s",
            rep["own_model_err"],
            {
                "units": "m",
                "long_name": "model error |p_exact(q) - p_model(q)| at this run's joints",
            },
        ),
        "model_residual": (
            "s",
            rep["model_residual"],
            {
                "units": "1",
                "long_name": "‖f(q) − x_nom‖ (12 rows) the solver saw (open: model; closed: exact "
                "arm)",
            },
        ),
        "sigma_min": (
            "s",
            rep["sigma_min"],
            {
                "units": "1",
                "long_name": "task-rank singular value of the model's 12-row Jacobian at q",
            },
        ),
        "joint_step": (
            "s",
            rep["joint_step"],
            {"units": "rad", "long_name": "max_i |q_i(s) - q_i(previous s)|"},
        ),
        "inner_step_max": (
            "s",
            rep["inner_step_max"],
            {"units": "rad", "long_name": "largest max-abs inner joint step"},
        ),
        "inner_step_norm_max": (
            "s",
            rep["inner_step_norm_max"],
            {"units": "rad", "long_name": "largest 2-norm of an inner joint step"},
        ),
        "inner_iterations": ("s", rep["iterations"], {"units": "1"}),
        "sigma_changes": (
            "s",
            rep["sigma_changes"],
            {"units": "1", "long_name": "σ changes (0: no σ in these solvers)"},
        ),
        "rotation_angle": (
            "s",
            rep["rotation"],
            {
                "units": "rad",
                "long_name": "angle of the accumulated stabilizing rotation N (adaptive; else 0)",
            },
        ),
    }
    ds = xr.Dataset(
        data,
        coords={
            "s": ("s", s, {"units": "1", "long_name": "path parameter"}),
            "joint": ("joint", np.arange(1, n + 1), {"units": "1"}),
            "row": ("row", np.arange(12), {"units": "1"}),
        },
    )
    ds.attrs.update(
        arm=arm,
        solver=solver,
        loop=loop,
        q_a_rad=list(map(float, a["q_a"])),
        q_b_rad=list(map(float, a["q_b"])),
    )
    return ds


EXPERIMENT = IkCompare()
