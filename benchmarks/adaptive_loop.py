"""``adaptive-loop-vdp``: the RFPT adaptive closed loop, van der Pol, 10⁵ Euler steps.

Plant VDP_EXACT, controller model VDP_APPROX (thesis Table 3.1), Tar's RFPT with K_c = 1e5,
B_c = −1, A_c = 5e-6 (contraction: G' = 1 + B_c·A_c·K_c·f' with f' = e_E·m_A/(e_A·m_E) = 8/3,
so G' ≈ −0.33, inside (−1, 1)), PID-type law of order 2 with Λ = 3 1/s, nominal
x_N = 0.5·sin(2t) (forward-difference derivatives, :func:`nominal_derivatives`), Δt = 1e-3 s,
x(0) = (0, 1), the nominal's initial state.

banach: ``jax.jit`` of :func:`simulate_tracking` (one ``lax.scan``), the controller and plants
closed over (compile-time constants). Also timed, as an extra field: ``eqx.filter_jit`` with
the modules passed as traced arguments.

References, the same arithmetic step by step:
- plain Python floats (the target: banach ≥ 10× faster);
- a numba ``@njit`` loop (the serial-latency limit; ratio reported, no target).

Diagnostic (extra field, no target): the same arithmetic as a hand-written ``lax.scan`` over 0-d
scalars, to separate the cost of XLA's while loop from that of the library's array structure.

Equal accuracy: every trajectory must agree with banach's to max |Δx| ≤ 1e-9.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController, nominal_derivatives, simulate_tracking
from banach.fpt import RFPT
from banach.models import VDP_APPROX, VDP_EXACT
from banach.tracking import TrackingLaw

from .common import Result, blocked, measure, ms, target_met

NAME = "adaptive-loop-vdp"
DT = 1e-3
STEPS = 100_000
LAMBDA = 3.0
K_C, B_C, A_C = 1e5, -1.0, 5e-6
X0 = (0.0, 1.0)
TARGET = 10.0
TOL = 1e-9


def _params(plant):
    return tuple(float(getattr(plant, k)) for k in ("m", "k", "b", "d", "c", "e"))


def python_loop(nominal, q, qd, exact, approx, K_c, B_c, A_c, lam, dt):
    """The adaptive loop of :func:`simulate_tracking` in plain Python floats.

    ``nominal`` is a list of (x_N, ẋ_N, ẍ_N) tuples; returns the lists of q and q̇ (initial state
    first). Same operations in the same order as banach: PID law (order 2, integral), RFPT,
    approximate inverse, exact response, explicit Euler.
    """
    mE, kE, bE, dE, cE, eE = exact
    mA, kA, bA, dA, cA, eA = approx
    c0, c1, c2 = lam**3, 3 * lam**2, 3 * lam  # C(3, k)·Λ^(3-k), k = 0, 1, 2
    tanh = math.tanh
    integ = r_def = r_real = 0.0
    primed = False
    qs, qds = [q], [qd]
    for xN, xdN, xddN in nominal:
        e = xN - q
        ed = xdN - qd
        r_des = xddN + (c0 * integ + c1 * e + c2 * ed)
        integ = integ + dt * e
        if primed:
            r_def = r_def + (r_def + K_c) * (B_c * tanh(A_c * (r_real - r_des)))
        else:
            r_def = r_des
        u = (mA * r_def + kA * q + bA * (q * q - dA) * qd + cA * (q * q * q)) / eA
        r_real = (-kE * q - bE * (q * q - dE) * qd - cE * (q * q * q) + eE * u) / mE
        q, qd = q + dt * qd, qd + dt * r_real
        primed = True
        qs.append(q)
        qds.append(qd)
    return qs, qds


def _numba_loop():
    """The same loop compiled by numba (None when numba is missing)."""
    try:
        import numba
    except ImportError:
        return None, None

    @numba.njit(cache=False)
    def loop(nominal, q, qd, exact, approx, K_c, B_c, A_c, lam, dt):
        mE, kE, bE, dE, cE, eE = exact
        mA, kA, bA, dA, cA, eA = approx
        c0, c1, c2 = lam**3, 3 * lam**2, 3 * lam
        T = nominal.shape[0]
        out = np.empty((T + 1, 2))
        out[0, 0] = q
        out[0, 1] = qd
        integ = r_def = r_real = 0.0
        primed = False
        for n in range(T):
            e = nominal[n, 0] - q
            ed = nominal[n, 1] - qd
            r_des = nominal[n, 2] + (c0 * integ + c1 * e + c2 * ed)
            integ = integ + dt * e
            if primed:
                r_def = r_def + (r_def + K_c) * (B_c * math.tanh(A_c * (r_real - r_des)))
            else:
                r_def = r_des
            u = (mA * r_def + kA * q + bA * (q * q - dA) * qd + cA * (q * q * q)) / eA
            r_real = (-kE * q - bE * (q * q - dE) * qd - cE * (q * q * q) + eE * u) / mE
            q, qd = q + dt * qd, qd + dt * r_real
            primed = True
            out[n + 1, 0] = q
            out[n + 1, 1] = qd
        return out

    return loop, numba.__version__


def scalar_scan(exact, approx, K_c, B_c, A_c, lam, dt):
    """Diagnostic: the same loop as a hand-written ``lax.scan`` over 0-d scalars, saving only
    (q, q̇) — what the serial loop costs in XLA without the library's structure (1-element
    arrays, a concatenated state, four per-step records)."""
    mE, kE, bE, dE, cE, eE = exact
    mA, kA, bA, dA, cA, eA = approx
    c0, c1, c2 = lam**3, 3 * lam**2, 3 * lam

    def body(carry, nom):
        q, qd, integ, r_def, r_real, primed = carry
        e = nom[0] - q
        ed = nom[1] - qd
        r_des = nom[2] + (c0 * integ + c1 * e + c2 * ed)
        integ = integ + dt * e
        deformed = r_def + (r_def + K_c) * (B_c * jnp.tanh(A_c * (r_real - r_des)))
        r_def = jnp.where(primed, deformed, r_des)
        u = (mA * r_def + kA * q + bA * (q * q - dA) * qd + cA * (q * q * q)) / eA
        r_real = (-kE * q - bE * (q * q - dE) * qd - cE * (q * q * q) + eE * u) / mE
        q, qd = q + dt * qd, qd + dt * r_real
        return (q, qd, integ, r_def, r_real, jnp.array(True)), jnp.stack([q, qd])

    @jax.jit
    def sim(nominal, q0, qd0):
        z = jnp.zeros((), dtype=jnp.float64)
        _, xs = jax.lax.scan(body, (q0, qd0, z, z, z, jnp.array(False)), nominal)
        return jnp.concatenate([jnp.stack([q0, qd0])[None], xs])

    return sim


def run(repeat: int) -> list[Result]:
    t = np.arange(STEPS + 2) * DT
    x_nom = 0.5 * np.sin(2.0 * t)[:, None]
    nominal = nominal_derivatives(x_nom, DT, 2)  # (T, 3, 1)
    controller = AdaptiveController(
        VDP_APPROX, TrackingLaw(LAMBDA, order=2, integral=True), RFPT(K_C, B_C, A_C)
    )
    x0 = jnp.asarray(X0, dtype=jnp.float64)

    # the references return the states only, so banach does too (XLA then drops the unused
    # per-step records); the run with every record is reported as an extra column
    sim = blocked(
        jax.jit(lambda nom, x0: simulate_tracking(controller, VDP_EXACT, x0, nom, DT)[:1])
    )
    sim_records = blocked(
        jax.jit(lambda nom, x0: simulate_tracking(controller, VDP_EXACT, x0, nom, DT))
    )
    sim_args = blocked(eqx.filter_jit(simulate_tracking))

    nom_np = np.ascontiguousarray(np.asarray(nominal)[:, :, 0])
    nom_list = [tuple(row) for row in nom_np.tolist()]
    exact, approx = _params(VDP_EXACT), _params(VDP_APPROX)
    args = (float(X0[0]), float(X0[1]), exact, approx, K_C, B_C, A_C, LAMBDA, DT)
    numba_loop, numba_version = _numba_loop()

    fns = {
        "banach": lambda: sim(nominal, x0),
        "banach_records": lambda: sim_records(nominal, x0),
        "banach_args": lambda: sim_args(controller, VDP_EXACT, x0, nominal, DT),
        "python": lambda: python_loop(nom_list, *args),
    }
    if numba_loop is not None:
        fns["numba"] = lambda: numba_loop(nom_np, *args)
    scan = blocked(scalar_scan(exact, approx, K_C, B_C, A_C, LAMBDA, DT))
    nom_scan, q0, qd0 = jnp.asarray(nom_np), jnp.float64(X0[0]), jnp.float64(X0[1])
    fns["scalar_scan"] = lambda: scan(nom_scan, q0, qd0)
    times = measure(fns, repeat)

    # equal accuracy: the trajectories agree
    x_banach = np.asarray(sim(nominal, x0)[0])
    qs, qds = python_loop(nom_list, *args)
    diff_py = float(np.max(np.abs(x_banach - np.column_stack([qs, qds]))))
    diff_nb = float(np.max(np.abs(x_banach - numba_loop(nom_np, *args)))) if numba_loop else None
    track_err = float(
        np.max(np.abs(x_banach[-STEPS // 10 :, 0] - x_nom[STEPS - STEPS // 10 + 1 : STEPS + 1, 0]))
    )

    tb = times["banach"]["median_s"]
    common = {
        "banach_ms": ms(tb),
        "banach_spread_ms": [ms(times["banach"]["min_s"]), ms(times["banach"]["max_s"])],
        "banach_with_records_ms": ms(times["banach_records"]["median_s"]),
        "banach_modules_as_args_ms": ms(times["banach_args"]["median_s"]),
        "diagnostic_scalar_scan_ms": ms(times["scalar_scan"]["median_s"]),
        "diagnostic_scalar_scan_max_abs_x_diff": float(
            np.max(np.abs(x_banach - np.asarray(scan(nom_scan, q0, qd0))))
        ),
        "ns_per_step": tb / STEPS * 1e9,
        "steps": STEPS,
        "repeat": repeat,
        "tracking_error_last_10pct": track_err,
    }
    ok_py = diff_py <= TOL
    r_py = times["python"]["median_s"] / tb
    out = [
        Result(
            NAME,
            ms(tb),
            "ms",
            "plain Python floats, same arithmetic",
            r_py,
            target=f">= {TARGET:g}",
            target_met=target_met(r_py, TARGET, ok_py),
            note="" if ok_py else f"ACCURACY CHECK FAILED: max|dx| = {diff_py:.3g} > {TOL:g}",
            extra=common
            | {
                "reference_ms": ms(times["python"]["median_s"]),
                "reference_spread_ms": [ms(times["python"]["min_s"]), ms(times["python"]["max_s"])],
                "max_abs_x_diff": diff_py,
                "accuracy_tol": TOL,
                "accuracy_ok": ok_py,
            },
        )
    ]
    if numba_loop is None:
        out.append(
            Result(
                NAME + "/numba",
                ms(tb),
                "ms",
                "numba @njit loop",
                None,
                note="skipped: numba is not installed (pip install numba)",
                extra=common,
            )
        )
    else:
        ok_nb = diff_nb <= TOL
        out.append(
            Result(
                NAME + "/numba",
                ms(tb),
                "ms",
                f"numba {numba_version} @njit loop (serial-latency limit)",
                times["numba"]["median_s"] / tb,
                target=None,
                target_met=None,
                note="" if ok_nb else f"ACCURACY CHECK FAILED: max|dx| = {diff_nb:.3g} > {TOL:g}",
                extra=common
                | {
                    "reference_ms": ms(times["numba"]["median_s"]),
                    "reference_spread_ms": [
                        ms(times["numba"]["min_s"]),
                        ms(times["numba"]["max_s"]),
                    ],
                    "max_abs_x_diff": diff_nb,
                    "accuracy_tol": TOL,
                    "accuracy_ok": ok_nb,
                },
            )
        )
    return out
