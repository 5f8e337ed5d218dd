"""``horizon-solve-vdp-G20``: one horizon problem of van der Pol, solved to its optimum.

The problem (:class:`HorizonProblem`, position form (3.5)): approximate model VDP_APPROX,
Δt = 1e-3 s, N = 18 control steps — the thesis's G = 20 grid points, 54 variables (18 free
positions, 18 controls, 18 multipliers) — tracking cost Power(A = 0.5, α = 6.1) and control cost
100 × Power(A = 100, α = 8) on u (thesis §3.4 format parameters; ε = 1e-6 smoothing, the
library default).

The context: a stand-in for the generator's nominal, y_N(t) = sin(2t) (amplitude 1 m), on the
grid from t₀ = 0.3 s; the measured state 0.3 m above the nominal's position with its velocity
(x₀ = (y_N(t₀) + 0.3, ẏ_N(t₀))), so the tracking term matters (|e| ≈ 0.6·A_x) and the optimum is
a real trade-off (u* ≈ −20 … −9 N, objective 0.7342). Every solver starts from the same point:
u = 50 N on the whole horizon (the thesis's u_ini of §3.7), positions shot from it (feasible),
multipliers 0.

banach: :class:`ReferenceNLP` (single shooting + eigenvalue-modified Newton), jitted, warm, to
‖∇Φ‖ ≤ 1e-8 (``gtol``; the report's ``grad_norm`` is checked).

References (equal accuracy = the same objective to 1e-6 relative):
- SciPy SLSQP on the full space (positions + controls, 36 variables, equality constraints =
  ``problem.constraints``) given the *same* jitted gradient and constraint Jacobian — target
  ≥ 10×. ``ftol = 1e-12``: the loosest power of ten at which both SLSQP runs reach the
  reference objective to 1e-6 (at 1e-10 they stop 6e-6 above it);
- SLSQP with finite differences for both (as the thesis's Excel Solver did) — no target;
- CasADi + IPOPT (exact Hessian from CasADi's AD, MUMPS, default ``tol = 1e-8``) on the same
  problem written in CasADi SX from the same equations, cold-started from the same point —
  target ≥ 2×; skipped with a note when casadi is not importable.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import scipy
import scipy.optimize

import banach  # noqa: F401  (float64)
from banach.control.horizon import HorizonContext, HorizonProblem
from banach.control.solvers import CONVERGED, STATUS_NAMES, ReferenceNLP
from banach.costs import Power
from banach.models import VDP_APPROX

from .common import Result, blocked, measure, ms, target_met

NAME = "horizon-solve-vdp-G20"
DT = 1e-3
N = 18
A_X, ALPHA_X = 0.5, 6.1
A_U, ALPHA_U, B_U = 100.0, 8.0, 100.0
T0, AMPLITUDE, OMEGA, OFFSET = 0.3, 1.0, 2.0, 0.3
U_INIT = 50.0
GTOL = 1e-8
SLSQP_FTOL = 1e-12
OBJ_RTOL = 1e-6
TARGET_SLSQP, TARGET_IPOPT = 10.0, 2.0


def build():
    """(problem, context, z0) of the benchmark."""
    problem = HorizonProblem(
        model=VDP_APPROX,
        tracking=Power(A_X, ALPHA_X),
        control=Power(A_U, ALPHA_U),
        dt=DT,
        horizon=N,
        control_weight=B_U,
    )
    t = T0 + DT * np.arange(N + problem.order)
    y_nom = AMPLITUDE * np.sin(OMEGA * t)[:, None]
    x0 = jnp.array(
        [AMPLITUDE * np.sin(OMEGA * T0) + OFFSET, AMPLITUDE * OMEGA * np.cos(OMEGA * T0)]
    )
    ctx = HorizonContext(jnp.float64(T0), x0, jnp.asarray(y_nom))
    v0 = jnp.full((N, 1), U_INIT)
    z0 = problem.join(problem.shoot(v0, ctx), v0, jnp.zeros((N, 1)))
    return problem, ctx, z0


def _scipy_functions(problem, ctx):
    """Jitted objective, gradient, constraints and constraint Jacobian of w = (q_free, v)."""
    lam0 = jnp.zeros((N, 1))
    full = lambda w: problem.join(w[:N], w[N:], lam0)  # noqa: E731
    obj = lambda w: problem.objective(full(w), ctx)  # noqa: E731
    con = lambda w: jnp.ravel(problem.constraints(full(w), ctx))  # noqa: E731
    return jax.jit(obj), jax.jit(jax.grad(obj)), jax.jit(con), jax.jit(jax.jacfwd(con))


def _slsqp(fobj, fgrad, fcon, fjac, w0, exact: bool):
    f = lambda w: float(fobj(w))  # noqa: E731
    c = lambda w: np.asarray(fcon(w))  # noqa: E731
    if exact:
        cons = {"type": "eq", "fun": c, "jac": lambda w: np.asarray(fjac(w))}
        jac = lambda w: np.asarray(fgrad(w))  # noqa: E731
    else:
        cons = {"type": "eq", "fun": c}
        jac = None  # SciPy's forward differences
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return scipy.optimize.minimize(
            f,
            w0,
            jac=jac,
            constraints=[cons],
            method="SLSQP",
            options={"ftol": SLSQP_FTOL, "maxiter": 5000},
        )


def _casadi_solver(problem, ctx):
    """IPOPT on the problem written in CasADi SX; None (and the reason) without casadi."""
    try:
        import casadi as ca
    except ImportError as exc:
        return None, f"skipped: casadi not importable ({exc}); pip install casadi"
    m = problem.model
    mA, kA, bA, dA, cA, eA = (float(getattr(m, k)) for k in ("m", "k", "b", "d", "c", "e"))
    dt = float(problem.dt)
    eps = float(problem.tracking.eps)
    x0 = np.asarray(ctx.x0)
    y = np.asarray(ctx.y_nom)[:, 0]
    w = ca.SX.sym("w", 2 * N)
    q = [ca.SX(x0[0]), ca.SX(x0[0] + dt * x0[1])] + [
        w[j] for j in range(N)
    ]  # fixed_points, explicit Euler
    u = [w[N + j] for j in range(N)]
    g = []
    for j in range(N):
        qj, qdj = q[j], (q[j + 1] - q[j]) / dt
        f = (-kA * qj - bA * (qj**2 - dA) * qdj - cA * qj**3 + eA * u[j]) / mA
        g.append(q[j + 2] - 2 * q[j + 1] + q[j] - dt**2 * f)  # Δ²q_j − Δt² f̌, position form (3.5)

    def power(e, A, alpha):  # Power: (s² + ε²)^(α/2) − ε^α
        s = e / A
        return (s**2 + eps**2) ** (alpha / 2) - eps**alpha

    J = sum(power(y[j + 2] - q[j + 2], A_X, ALPHA_X) for j in range(N)) + B_U * sum(
        power(u[j], A_U, ALPHA_U) for j in range(N)
    )
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("ipopt_vdp", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g)}, opts)
    return (solver, ca.__version__), ""


def _rel(a, b):
    return abs(a - b) / abs(b)


def run(repeat: int) -> list[Result]:
    problem, ctx, z0 = build()
    solver = ReferenceNLP(max_iter=200, gtol=GTOL)
    solve = blocked(jax.jit(lambda ctx, z0: solver.solve(problem, ctx, z0)))
    z, rep = solve(ctx, z0)
    obj_ref = float(rep.objective)
    converged = int(rep.status) == CONVERGED and float(rep.grad_norm) <= GTOL

    fobj, fgrad, fcon, fjac = _scipy_functions(problem, ctx)
    w0 = np.asarray(z0[: 2 * N])
    for fn in (fobj, fgrad, fcon, fjac):
        jax.block_until_ready(fn(w0))  # compile outside the timing

    fns = {
        "banach": lambda: solve(ctx, z0),
        "slsqp_exact": lambda: _slsqp(fobj, fgrad, fcon, fjac, w0, True),
        "slsqp_fd": lambda: _slsqp(fobj, fgrad, fcon, fjac, w0, False),
    }
    ipopt, ipopt_note = _casadi_solver(problem, ctx)
    if ipopt is not None:
        S, ca_version = ipopt
        fns["ipopt"] = lambda: S(x0=w0, lbg=0, ubg=0)
    times = measure(fns, repeat)

    tb = times["banach"]["median_s"]
    common = {
        "banach_ms": ms(tb),
        "banach_spread_ms": [ms(times["banach"]["min_s"]), ms(times["banach"]["max_s"])],
        "variables": problem.size,
        "banach_iterations": int(rep.iterations),
        "banach_status": STATUS_NAMES[int(rep.status)],
        "banach_grad_norm": float(rep.grad_norm),
        "banach_grad_norm_first": float(rep.grad_norm_first),
        "banach_objective": obj_ref,
        "banach_constraint_residual": float(rep.constraint_residual),
        "banach_converged": converged,
        "gtol": GTOL,
        "repeat": repeat,
    }
    conv_note = (
        ""
        if converged
        else (
            f"ReferenceNLP did not converge: status {STATUS_NAMES[int(rep.status)]}, "
            f"grad_norm {float(rep.grad_norm):.3g} > {GTOL:g}"
        )
    )

    res_ex = _slsqp(fobj, fgrad, fcon, fjac, w0, True)
    res_fd = _slsqp(fobj, fgrad, fcon, fjac, w0, False)
    rel_ex, rel_fd = _rel(res_ex.fun, obj_ref), _rel(res_fd.fun, obj_ref)
    rel_between = _rel(res_fd.fun, res_ex.fun)
    out = []
    for key, res, rel, label, target in (
        ("slsqp_exact", res_ex, rel_ex, "SLSQP, same jitted gradient + Jacobian", TARGET_SLSQP),
        ("slsqp_fd", res_fd, rel_fd, "SLSQP, finite differences", None),
    ):
        ok = rel <= OBJ_RTOL and rel_between <= OBJ_RTOL and bool(res.success)
        notes = [conv_note] if conv_note else []
        if not ok:
            notes.append(
                f"EQUAL ACCURACY NOT REACHED: objective {res.fun:.12g} vs ReferenceNLP "
                f"{obj_ref:.12g} (rel {rel:.2g}), SLSQP runs differ by {rel_between:.2g} "
                f"(tol {OBJ_RTOL:g}); SLSQP says: {res.message}"
            )
        ratio = times[key]["median_s"] / tb
        out.append(
            Result(
                NAME + ("" if key == "slsqp_exact" else "/slsqp-fd"),
                ms(tb),
                "ms",
                f"scipy {scipy.__version__} {label} (ftol {SLSQP_FTOL:g})",
                ratio,
                target=None if target is None else f">= {target:g}",
                target_met=None if target is None else target_met(ratio, target, ok and converged),
                note="; ".join(notes),
                extra=common
                | {
                    "reference_ms": ms(times[key]["median_s"]),
                    "reference_spread_ms": [ms(times[key]["min_s"]), ms(times[key]["max_s"])],
                    "reference_iterations": int(res.nit),
                    "reference_nfev": int(res.nfev),
                    "reference_njev": int(res.njev),
                    "reference_objective": float(res.fun),
                    "reference_max_constraint": float(np.max(np.abs(np.asarray(fcon(res.x))))),
                    "objective_rel_diff": rel,
                    "slsqp_runs_rel_diff": rel_between,
                    "accuracy_tol": OBJ_RTOL,
                    "accuracy_ok": ok,
                },
            )
        )

    if ipopt is None:
        out.append(
            Result(
                NAME + "/ipopt",
                ms(tb),
                "ms",
                "CasADi + IPOPT",
                None,
                target=f">= {TARGET_IPOPT:g}",
                note=ipopt_note,
                extra=common,
            )
        )
    else:
        sol = S(x0=w0, lbg=0, ubg=0)
        st = S.stats()
        f_ip = float(sol["f"])
        rel = _rel(f_ip, obj_ref)
        ok = rel <= OBJ_RTOL and bool(st["success"])
        ratio = times["ipopt"]["median_s"] / tb
        notes = [conv_note] if conv_note else []
        if not ok:
            notes.append(
                f"EQUAL ACCURACY NOT REACHED: IPOPT objective {f_ip:.12g} vs {obj_ref:.12g} "
                f"(rel {rel:.2g}), status {st['return_status']}"
            )
        out.append(
            Result(
                NAME + "/ipopt",
                ms(tb),
                "ms",
                f"CasADi {ca_version} + IPOPT (SX, exact Hessian, cold start, tol 1e-8)",
                ratio,
                target=f">= {TARGET_IPOPT:g}",
                target_met=target_met(ratio, TARGET_IPOPT, ok and converged),
                note="; ".join(notes),
                extra=common
                | {
                    "reference_ms": ms(times["ipopt"]["median_s"]),
                    "reference_spread_ms": [
                        ms(times["ipopt"]["min_s"]),
                        ms(times["ipopt"]["max_s"]),
                    ],
                    "reference_iterations": int(st["iter_count"]),
                    "reference_objective": f_ip,
                    "reference_status": st["return_status"],
                    "reference_function_evals_ms": ms(
                        sum(v for k, v in st.items() if k.startswith("t_wall_nlp_"))
                    ),
                    "reference_nlp_f_calls": int(st.get("n_call_nlp_f", -1)),
                    "objective_rel_diff": rel,
                    "accuracy_tol": OBJ_RTOL,
                    "accuracy_ok": ok,
                },
            )
        )
    return out
