"""``rti-vdp``: the stepping receding-horizon controller with a real-time iteration per sample
(:class:`banach.control.RealTimeIteration`) against the same controller solving every sample to
convergence (:class:`banach.control.RiccatiNewton`), both inside one ``lax.scan``.

The controller: classic RHC of the van der Pol oscillator as standard MPC (``apply_steps=1``),
exact plant VDP_EXACT, model VDP_APPROX, Δt = 1e-3 s, horizon N = 10 and 20, tracking
Power(0.01, 4) (quartic), control Power(50, 2), nominal 0.3·sin(2πt), start 0.05 m off it.
One sample of the scan: take in the measurement, solve (RTI: the feedback phase), decide and
commit the input, step the exact plant, and (RTI) prepare the next sample at the predicted
state — :meth:`RecedingHorizon.run`'s loop. ``value``: µs per sample (a warm run's wall time /
samples, the executable cached); ``reference``: the converged controller's µs per sample;
accuracy: the largest deviation of RTI's closed-loop position from the converged loop's, and
both loops' tracking RMS. Target: ≤ 50 µs per RTI sample at N = 20.
"""

from __future__ import annotations

import time

import numpy as np

import banach  # noqa: F401  (float64)
from banach.control import HorizonProblem, RealTimeIteration, RecedingHorizon, RiccatiNewton
from banach.costs import Power
from banach.models import VDP_APPROX, VDP_EXACT

from .common import Result

NAME = "rti-vdp"
DT, STEPS, AMPLITUDE = 1e-3, 1000, 0.3
HORIZONS = (10, 20)


def loop(N: int, solver) -> RecedingHorizon:
    problem = HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N,
        tracking=Power(0.01, 4.0),
        control=Power(50.0, 2.0),
    )
    return RecedingHorizon(VDP_EXACT, problem, solver, apply_steps=1)


def scenario(N: int, steps: int = STEPS):
    """(x0, nominal output (T, 1)) of the benchmark's loop."""
    t = DT * np.arange(steps + 3 * N)
    return np.array([0.05, 2 * np.pi * AMPLITUDE]), (AMPLITUDE * np.sin(2 * np.pi * t))[:, None]


def solvers():
    """name -> solver: the converged reference and RTI with one and two Newton steps."""
    return {
        "converged": RiccatiNewton(max_iter=50),
        "rti": RealTimeIteration(first=RiccatiNewton(max_iter=50)),
        "rti2": RealTimeIteration(iterations=2, first=RiccatiNewton(max_iter=50)),
    }


def _per_sample(rhc: RecedingHorizon, x0, y, steps: int, repeat: int):
    rhc.run(x0, y, steps, chunk=steps)  # compile
    walls = []
    for _ in range(max(repeat, 1)):
        tic = time.perf_counter()
        out = rhc.run(x0, y, steps, chunk=steps)
        walls.append(time.perf_counter() - tic)
    return float(np.median(walls)) / steps, out


def run(repeat: int, steps: int = STEPS) -> list[Result]:
    rows = []
    for N in HORIZONS:
        x0, y = scenario(N, steps)
        times, outs = {}, {}
        for _ in range(2):  # alternate the controllers: load drifts hit all alike
            for name, solver in solvers().items():
                t, outs[name] = _per_sample(loop(N, solver), x0, y, steps, repeat)
                times.setdefault(name, []).append(t)
        times = {k: min(v) for k, v in times.items()}
        conv = outs["converged"]
        rms = lambda r: float(np.sqrt(np.mean((r.x[:, 0] - r.y_ref[:, 0]) ** 2)))  # noqa: E731
        for name in ("rti", "rti2"):
            r = outs[name]
            dq = float(np.max(np.abs(r.x[:, 0] - conv.x[:, 0])))
            dq_late = float(np.max(np.abs(r.x[100:, 0] - conv.x[100:, 0])))
            ok = bool(r.valid.all() and conv.valid.all())
            per = times[name]
            rows.append(
                Result(
                    f"{NAME}/{name}/N{N}",
                    1e6 * per,
                    "us/sample",
                    "the converged controller (RiccatiNewton) in the same scan",
                    times["converged"] / per,
                    target="<= 50 us/sample at N = 20" if N == 20 and name == "rti" else None,
                    target_met=bool(per <= 50e-6) if N == 20 and name == "rti" else None,
                    note="" if ok else "a loop diverged",
                    extra={
                        "N": N,
                        "steps": steps,
                        "converged_us": 1e6 * times["converged"],
                        "converged_mean_iterations": float(np.mean(conv.reports["iterations"])),
                        "max_dq_vs_converged": dq,
                        "max_dq_vs_converged_after_0.1s": dq_late,
                        "rms_tracking": rms(r),
                        "rms_tracking_converged": rms(conv),
                        "repeat": repeat,
                    },
                )
            )
    return rows
