"""banach's insulin controller on simglucose's virtual patients (the ``t1dm`` extra).

simglucose (``simglucose==0.2.11``: the UVa/Padova 2008 simulator, 30 virtual patients, CGM and
pump models) is an independent plant: its patients are not the thesis's minimal model. This
module connects the two:

- :func:`clinical_data` — what a clinic knows of a patient and what simglucose's own basal–bolus
  controller (``BBController``) uses: body weight, basal rate, carbohydrate ratio CR, correction
  factor CF (``params/Quest.csv``; the basal rate is BB's ``u2ss·BW/6000``);
- :func:`personalised_model` — those numbers mapped onto the thesis's model
  (:class:`banach.models.t1dm.T1DM`) in deviation form around the basal, no other parameter of
  the simulator read (the mapping and its reasoning: docs/guide/simglucose.md);
- :func:`simglucose_rhc` — the receding-horizon insulin controller on that model: the meal
  announcement as the disturbance forecast, CGM through an estimator, insulin bounds, a soft
  lower bound on predicted glucose; its structure is the same for every patient (the patient's
  numbers are data), so one compilation serves a whole cohort in a process;
- :class:`BanachController` — a simglucose ``Controller`` around a banach controller: the units
  (simglucose's actions are U/min, banach's insulin mU/min; CGM every ``sample_time`` min; the
  meal announcement ``info['meal']`` is g/min over the previous sample), a suspension below a
  CGM threshold, and the safety net: a failure or a non-finite input of the banach step never
  reaches the pump — the basal rate does, and the step is recorded in ``fallbacks``;
- :func:`run_patient` — one patient, one scenario, one controller (BB or banach), as a
  simglucose ``SimObj`` loop, returning the traces;
- :func:`virtual_patient` — simglucose's ``T1DPatient`` with its parameters in a plain namespace
  (the same model and numbers, the same trajectory to the last bit, several times faster).

simglucose is imported only when needed; without it these functions raise ``ImportError`` naming
the extra (``pip install -c constraints.txt ".[t1dm]"``).
"""

from __future__ import annotations

import contextlib
import functools
import math
import numbers
import time
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .control.adaptive import AdaptiveController
from .control.horizon import HorizonProblem
from .control.rhc import RecedingHorizon, compiled_commit, compiled_step
from .control.solvers import ReferenceNLP
from .costs import Power
from .estimation import OutputInjection
from .fpt import RFPT
from .models.t1dm import T1DM
from .tracking import TrackingLaw

__all__ = [
    "ADOLESCENTS",
    "ADULTS",
    "CHILDREN",
    "PATIENTS",
    "BanachController",  # noqa: F822 (built on first access, when simglucose is imported)
    "ClinicalData",
    "clinical_data",
    "personalised_model",
    "run_patient",
    "simglucose_rhc",
    "patient_day",
    "standard_day",
    "virtual_patient",
]

EXTRA = (
    'the t1dm extra: pip install -c constraints.txt ".[t1dm]" (simglucose==0.2.11, setuptools<81)'
)
ADOLESCENTS = tuple(f"adolescent#{i:03d}" for i in range(1, 11))
ADULTS = tuple(f"adult#{i:03d}" for i in range(1, 11))
CHILDREN = tuple(f"child#{i:03d}" for i in range(1, 11))
PATIENTS = ADOLESCENTS + ADULTS + CHILDREN
#: the standard day of simglucose's README: (hours after the start, grams)
STANDARD_MEALS = ((7, 45), (12, 70), (16, 15), (18, 80), (23, 10))
#: the CGM sample time of the Dexcom model (min): the controller's step
SAMPLE_TIME = 3.0
#: the glucose the controller steers to (mg/dL) and the one at which CF is linearised
TARGET = 120.0
#: below this CGM (mg/dL) the adapter suspends insulin (pump 0), whatever the controller asks
SUSPEND_BELOW = 80.0
#: soft lower bound on predicted glucose (mg/dL) and its weight in the horizon problem
G_LOW, G_LOW_PENALTY = 90.0, 1.0
#: the largest insulin rate the controller may ask for (U/min; a pump's bolus delivers faster)
U_MAX = 0.5


def _simglucose():
    """The simglucose package, or ``ImportError`` naming the extra."""
    try:
        import simglucose  # noqa: F401
        from simglucose.controller.base import Action, Controller  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(f"banach.simglucose needs simglucose: {EXTRA} ({exc})") from exc
    return simglucose


@functools.lru_cache(maxsize=None)
def _tables():
    """(Quest.csv, vpatient_params.csv) as pandas frames."""
    _simglucose()
    import importlib.resources as resources

    import pandas as pd

    root = resources.files("simglucose") / "params"
    with (root / "Quest.csv").open() as f:
        quest = pd.read_csv(f)
    with (root / "vpatient_params.csv").open() as f:
        params = pd.read_csv(f)
    return quest, params


def virtual_patient(patient: str):
    """simglucose's ``T1DPatient`` for ``patient`` (``ValueError`` naming an unknown name), its
    UVa/Padova model and parameters unchanged, the parameters held in a plain namespace instead of
    the pandas ``Series`` of ``T1DPatient.withName``: the model function reads some 40 parameters
    by attribute at each of its ≈ 20 evaluations per simulated minute, and a ``Series`` attribute
    costs microseconds (most of a simulated day went there). The same numbers, the same
    arithmetic: the traces are identical to ``withName``'s (tested bit for bit)."""
    import types

    name = _name("virtual_patient", patient)
    _simglucose()
    from simglucose.patient.t1dpatient import T1DPatient

    _, params = _tables()
    row = params[params.Name == name].iloc[0]
    fast = types.SimpleNamespace(**row.to_dict())
    fast.iloc = row.iloc  # T1DPatient.reset reads the initial state as params.iloc[2:15]
    return T1DPatient(fast)


def _name(where: str, name) -> str:
    if not isinstance(name, str) or name not in PATIENTS:
        raise ValueError(
            f"{where}: patient={name!r}: must be one of simglucose's virtual patients "
            "'adolescent#001' … 'adolescent#010', 'adult#001' … 'adult#010', "
            "'child#001' … 'child#010'"
        )
    return name


class ClinicalData(NamedTuple):
    """What a clinic knows of a patient (and what simglucose's ``BBController`` uses):
    ``BW`` body weight (kg), ``basal`` the basal rate (U/min), ``CR`` the carbohydrate ratio
    (g of carbohydrate per U), ``CF`` the correction factor (mg/dL per U), ``TDI`` the total
    daily insulin (U; reported, unused)."""

    name: str
    BW: float
    basal: float
    CR: float
    CF: float
    TDI: float


def clinical_data(patient: str) -> ClinicalData:
    """The clinical numbers of simglucose's virtual ``patient`` (``ValueError`` naming an unknown
    name). CR, CF and TDI come from ``params/Quest.csv``; the body weight and the basal rate are
    what ``BBController`` computes them from (basal = u2ss·BW/6000 U/min, the rate that holds the
    patient at rest — what a clinic titrates the basal to). Nothing else of the simulator is read.
    """
    name = _name("clinical_data", patient)
    quest, params = _tables()
    q = quest[quest.Name == name].iloc[0]
    p = params[params.Name == name].iloc[0]
    bw = float(p.BW)
    basal = float(p.u2ss) * bw / 6000.0  # U/min, BBController's basal
    return ClinicalData(name, bw, basal, float(q.CR), float(q.CF), float(q.TDI))


def personalised_model(clinical: ClinicalData, *, target=TARGET) -> T1DM:
    """The thesis's model (2.1)–(2.7) personalised from clinical numbers only, in deviation form
    around the basal: its insulin input is the pump's rate minus the basal (mU/min), its states
    start at rest (D1 = D2 = S1 = S2 = X = 0, I = I_B) at the basal.

    - **glucose effectiveness p1 = 0**: the bolus-calculator view, under which a correction's
      fall (CF per U) and a meal's rise (CF/CR per g) are lasting, not undone by the model's
      return to G_B (Table 2.1's p1 = 0.028/min returns G to G_B in ≈ 36 min and predicts a
      rebound from every low). G_B is then inert; it is set to ``target``.
    - **insulin sensitivity p3 from CF**: 1 U = 1000 mU infused gives ∫(I − I_B) dt =
      1000/(V_I·n) and ∫X dt = (p3/p2)·1000/(V_I·n); linearised at G = ``target`` the fall is
      ``target``·∫X dt, set equal to CF: p3 = CF·p2·V_I·n/(1000·target).
    - **meal gain from CR and CF**: g grams raise G by g·CF/CR in all (what CR/CF bolus
      arithmetic assumes: g/CR units cover them, each lowering G by CF); the model's meal gain
      1000·A_g·C/(M_wG·V_G) times ∫ of the two absorption stages (1 per g) is set to CF/CR
      through A_g.
    - **V_I, V_G from the body weight** (Table 2.1's per-kg volumes); τ_D, τ_S, p2, n stay Table
      2.1's population values (nothing clinical identifies them).
    """
    base = T1DM()
    bw = float(clinical.BW)
    V_I = float(base.V_I_per_kg) * bw
    V_G = float(base.V_G_per_kg) * bw
    p3 = clinical.CF * float(base.p2) * V_I * float(base.n) / (1000.0 * target)
    gain = clinical.CF / clinical.CR  # mg/dL per g
    A_g = gain * float(base.M_wG) * V_G / (1000.0 * float(base.C))
    return T1DM(p1=0.0, p3=p3, A_g=A_g, BW=bw, G_B=target)


def simglucose_rhc(
    clinical: ClinicalData,
    *,
    horizon: int = 80,
    dt=SAMPLE_TIME,
    target=TARGET,
    glucose_scale=30.0,
    insulin_scale=None,
    control_weight=1.0,
    u_max=U_MAX,
    max_iter: int = 30,
    observer=None,
    adaptive: bool = False,
) -> RecedingHorizon:
    """The receding-horizon insulin controller for one patient: :func:`personalised_model`,
    ``horizon`` steps of ``dt`` min (default 80 × 3 min = 4 h, about the duration of insulin
    action), a new solve at every CGM sample (standard MPC), the cost

        Σ_j |(G_j − target)/glucose_scale|² + control_weight·Σ_j |dose_j / insulin_scale|²

    where dose_j = Δt·CF·u_j/1000 is the glucose fall the step's insulin deviation u_j (mU/min)
    buys (CF per U): insulin is priced in the glucose it moves, the same for every patient.
    A terminal term as the running one. In the thesis's notation (2.10)–(2.11) ``glucose_scale``
    is A_1 (= A_3), α_1 = α_2 = α_3 = 2, ``control_weight`` is B, and the insulin term's scale
    A_2 is ``insulin_scale`` (mg/dL of glucose fall; default None: ``glucose_scale``, so that the
    dose is measured in the tracking term's unit) converted to mU/min by 1000/(Δt·CF). With
    ``insulin_scale`` fixed, ``glucose_scale`` alone moves the balance of tracking against
    insulin (experiment ``t1dm-map``); with the default, A_1 cancels from that balance (it then
    weighs only the soft glucose bound's penalty). Insulin deviation bounds [−basal, u_max − basal]
    (pump rate 0 … ``u_max`` U/min; ``control_bounds``, kept by projected Newton), the soft lower
    bound :data:`G_LOW` on predicted glucose (``state_bounds``, weight :data:`G_LOW_PENALTY`).
    ``observer`` default :class:`~banach.estimation.OutputInjection` of G. Every number that
    differs between patients is an array: controllers of different patients share one
    compilation (:func:`~banach.control.rhc.compiled_step`).

    ``adaptive=True``: the thesis's adaptive RHC — the FPT tracker (first-order
    :class:`~banach.tracking.TrackingLaw` Λ = 1/20 per min, :class:`~banach.fpt.RFPT` with the
    thesis's Table 2.3 defaults) tracks the optimised trajectory on the estimate, its inverse the
    least-squares one of the seven-state model (one input); not tuned.
    """
    model = personalised_model(clinical, target=target)
    basal = 1000.0 * clinical.basal  # mU/min
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    if insulin_scale is None:
        insulin_scale = glucose_scale
    for name, v in (("glucose_scale", glucose_scale), ("insulin_scale", insulin_scale)):
        ok = isinstance(v, numbers.Real) and not isinstance(v, bool)
        if not (ok and math.isfinite(v) and v > 0):
            raise ValueError(f"simglucose_rhc: {name}={v!r}: must be a finite number > 0 (mg/dL)")
    u_scale = 1000.0 * insulin_scale / (float(dt) * clinical.CF)  # mU/min whose dose is A_2
    lo_x = jnp.full(7, -jnp.inf).at[4].set(G_LOW)
    problem = HorizonProblem(
        model=model,
        dt=f64(dt),
        horizon=horizon,
        tracking=Power(f64(glucose_scale), 2.0),
        control=Power(f64(u_scale), 2.0),
        terminal=Power(f64(glucose_scale), 2.0),
        control_weight=f64(control_weight),
        control_bounds=(f64([-basal]), f64([1000.0 * u_max - basal])),
        state_bounds=(lo_x, jnp.full(7, jnp.inf)),
        state_penalty=f64(G_LOW_PENALTY),
    )
    # autodiff through the shooting scan: the fastest of the three at 80 steps (1.7 ms a step
    # against ≈ 150 ms for the default dense adjoint form, measured on the 2-core VM)
    solver = ReferenceNLP(
        max_iter=max_iter, derivatives="shooting", multipliers=False, stall_rtol=1e-15
    )
    tracker = None
    if adaptive:
        tracker = AdaptiveController(model, TrackingLaw(1.0 / 20.0, order=1), RFPT())
    return RecedingHorizon(
        None,
        problem,
        solver,
        tracker,
        adaptive=bool(adaptive),
        apply_steps=1,
        observer=OutputInjection((4,)) if observer is None else observer,
    )


def _classes():
    """The simglucose ``Controller`` subclass, built when simglucose is first needed."""
    if "BanachController" in _CLASSES:
        return _CLASSES
    _simglucose()
    from simglucose.controller.base import Action, Controller

    class BanachController(Controller):
        """A banach :class:`RecedingHorizon` (e.g. :func:`simglucose_rhc`) as a simglucose
        ``Controller`` for ``patient`` (a virtual patient's name; its :func:`clinical_data`).

        ``policy(observation, reward, done, **info)`` takes the CGM (mg/dL) and ``info['meal']``
        (g/min over the previous sample; simglucose announces a meal of g grams as g/sample_time
        in the sample after it starts), gives the forecast ``meal`` on the step's first row,
        and returns ``Action(basal=rate, bolus=0)`` with the rate in U/min: the controller's
        deviation u (mU/min) plus the basal, /1000, clipped to [0, u_max], 0 when the CGM is
        below ``suspend_below``. If the banach step raises or returns a non-finite insulin, the
        pump gets the basal rate, the controller's state is kept (its estimate advanced under the
        basal) and ``fallbacks`` records (step, time, reason). ``record`` holds per step: t (min),
        CGM, meal (g/min), u_ctrl and u_pump (U/min), the step's seconds, the horizon solver's
        iterations and status (a :class:`banach.solve.Result` code; −1 where no step ran).
        """

        def __init__(self, patient, controller=None, *, suspend_below=SUSPEND_BELOW, target=TARGET):
            name = _name("BanachController", patient)
            self.clinical = clinical_data(name)
            self.controller = simglucose_rhc(self.clinical) if controller is None else controller
            if not isinstance(self.controller, RecedingHorizon):
                raise TypeError(
                    f"BanachController: controller={type(self.controller).__name__}: must be a "
                    "banach RecedingHorizon (e.g. simglucose_rhc)"
                )
            self.suspend_below = float(suspend_below)
            self.target = float(target)
            P = self.controller.problem
            self.dt = float(P.dt)
            self.N = P.horizon
            bounds = P.control_bounds
            self.u_max = np.inf if bounds is None else float(np.asarray(bounds[1]).max())
            self.basal_mU = 1000.0 * self.clinical.basal
            self._step = compiled_step(self.controller)
            self._commit = compiled_commit(self.controller)
            self.reference = np.full((self.N + 1, 1), self.target)
            super().__init__(init_state=None)
            self.reset()

        def reset(self):
            self.state = None
            self.k = 0
            self.fallbacks: list[tuple] = []
            self.record = {k: [] for k in _RECORD}

        def policy(self, observation, reward, done, **info):
            sample = float(info.get("sample_time", self.dt))
            if sample != self.dt:
                raise ValueError(
                    f"BanachController.policy: sample_time={sample!r}: must be the controller's "
                    f"step dt={self.dt!r} min (the CGM's sample time)"
                )
            meal = float(info.get("meal", 0.0) or 0.0)
            if not meal >= 0.0:
                raise ValueError(
                    f"BanachController.policy: meal={meal!r}: must be a carbohydrate rate >= 0 "
                    "(g/min)"
                )
            cgm = float(observation.CGM)
            t = self.k * self.dt
            tic = time.perf_counter()  # the first step's time includes the compilations
            if self.state is None:
                x0 = jnp.zeros(7).at[4].set(cgm if math.isfinite(cgm) else self.target)
                x0 = x0.at[6].set(self.controller.problem.model.I_B)
                self.state = _init(self.controller, x0)
            forecast = np.zeros((self.N, 1))
            forecast[0, 0] = meal
            u_dev, reason, new, iterations, status = math.nan, None, None, -1, -1
            if not math.isfinite(cgm):
                reason = f"non-finite CGM={cgm!r}: the step was not run"
            else:
                try:
                    u, new, step_info = self._step(
                        self.state, t, np.array([cgm]), self.reference, forecast, commit=False
                    )
                    u_dev = float(np.asarray(u).reshape(-1)[0])
                    iterations = int(step_info.report.iterations)
                    status = int(step_info.report.status)
                    if not math.isfinite(u_dev):
                        reason = f"non-finite insulin {u_dev!r} from the controller"
                except Exception as exc:  # noqa: BLE001 - nothing of the controller reaches the pump
                    lines = [ln for ln in str(exc).splitlines() if ln.strip()] or [""]
                    said = next((ln for ln in lines if "must be" in ln), lines[0])
                    reason = f"{type(exc).__name__}: {said.strip()}"
            if reason is None:
                rate = min(max(self.basal_mU + u_dev, 0.0), self.basal_mU + self.u_max)
            else:
                self.fallbacks.append((self.k, t, reason))
                rate = self.basal_mU
                new = self.state  # the estimate goes on from the last sample
            if math.isfinite(cgm) and cgm < self.suspend_below:
                rate = 0.0
            # the controller's state moves on under the insulin the pump actually gets
            self.state = self._commit(new, t, np.array([rate - self.basal_mU]), np.array([meal]))
            seconds = time.perf_counter() - tic
            for key, value in (
                ("t", t),
                ("CGM", cgm),
                ("meal", meal),
                ("u_ctrl", (self.basal_mU + u_dev) / 1000.0),
                ("u_pump", rate / 1000.0),
                ("seconds", seconds),
                ("iterations", iterations),
                ("solver_status", status),
            ):
                self.record[key].append(value)
            self.k += 1
            return Action(basal=rate / 1000.0, bolus=0.0)

    _CLASSES["BanachController"] = BanachController
    return _CLASSES


_CLASSES: dict = {}
#: what :class:`BanachController` records per step
_RECORD = ("t", "CGM", "meal", "u_ctrl", "u_pump", "seconds", "iterations", "solver_status")


@eqx.filter_jit
def _init(controller: RecedingHorizon, x0):
    """``controller.init(x0)`` compiled: run eagerly it traces the horizon solver (its report's
    shape) anew for every patient; compiled, once per process (the patient's numbers are data)."""
    return controller.init(x0)


def __getattr__(name):
    if name == "BanachController":
        return _classes()["BanachController"]
    raise AttributeError(f"module 'banach.simglucose' has no attribute {name!r}")


def standard_day(meals=STANDARD_MEALS, start=None):
    """simglucose's ``CustomScenario`` from midnight (or ``start``, a datetime) with ``meals`` as
    (hours after the start, grams); ``ValueError`` naming a negative or non-finite amount or
    time."""
    _simglucose()
    from datetime import datetime

    from simglucose.simulation.scenario import CustomScenario

    for i, (h, g) in enumerate(meals):
        if not (isinstance(g, (int, float)) and math.isfinite(g) and g >= 0):
            raise ValueError(f"standard_day: meals[{i}] grams={g!r}: must be a finite number >= 0")
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h >= 0):
            raise ValueError(f"standard_day: meals[{i}] hours={h!r}: must be a finite number >= 0")
    start = datetime(2018, 1, 1, 0, 0, 0) if start is None else start
    return CustomScenario(start_time=start, scenario=[(h, g) for h, g in meals])


def run_patient(
    patient: str, controller="bb", *, hours=24.0, meals=STANDARD_MEALS, seed=1, rhc_options=None
):
    """One simulated patient: simglucose's ``T1DSimEnv`` (``patient``, the Dexcom CGM seeded with
    ``seed``, the Insulet pump, :func:`standard_day` with ``meals``) run for ``hours`` by
    ``controller`` — ``"bb"`` (simglucose's ``BBController``), ``"banach"`` (a
    :class:`BanachController` with :func:`simglucose_rhc`), ``"banach-adaptive"`` (the same with
    ``adaptive=True``) or a simglucose ``Controller``. ``rhc_options`` (a dict, e.g.
    ``{"horizon": 40, "glucose_scale": 15.0}``) are more keyword arguments of
    :func:`simglucose_rhc` for ``"banach"`` and ``"banach-adaptive"``.
    Returns ``(history, controller)``: the environment's history (a pandas frame: BG, CGM, CHO,
    insulin per sample) and the controller used."""
    name = _name("run_patient", patient)
    if not (isinstance(hours, (int, float)) and math.isfinite(hours) and hours > 0):
        raise ValueError(f"run_patient: hours={hours!r}: must be a finite number > 0")
    _simglucose()
    from datetime import timedelta

    from simglucose.actuator.pump import InsulinPump
    from simglucose.controller.basal_bolus_ctrller import BBController
    from simglucose.sensor.cgm import CGMSensor
    from simglucose.simulation.env import T1DSimEnv
    from simglucose.simulation.sim_engine import SimObj

    scenario = standard_day(meals)
    env = T1DSimEnv(
        virtual_patient(name),
        CGMSensor.withName("Dexcom", seed=seed),
        InsulinPump.withName("Insulet"),
        scenario,
    )
    if controller == "bb":
        controller = BBController()
    elif controller in ("banach", "banach-adaptive"):
        rhc = simglucose_rhc(
            clinical_data(name),
            adaptive=controller == "banach-adaptive",
            **dict(rhc_options or {}),
        )
        controller = _classes()["BanachController"](name, rhc)
    sim = SimObj(env, controller, timedelta(hours=hours), animate=False, path=None)
    sim.simulate()
    return sim.results(), controller


def patient_day(params: dict) -> dict:
    """One virtual patient's day under banach's receding-horizon controller, with the clinical
    numbers of the day — a :mod:`banach.sweep` target (``banach.simglucose:patient_day``).

    Parameters (:data:`patient_day.PARAMETERS` gives the defaults): ``patient`` (a virtual
    patient's name), ``adaptive`` (false: the classic RHC, true: the adaptive one), ``horizon``
    (steps of the 3-min CGM sample), ``A_1`` (mg/dL, the tracking-cost scale ``glucose_scale``
    of :func:`simglucose_rhc`), ``A_2`` (mg/dL, the insulin term's scale ``insulin_scale``),
    ``B`` (``control_weight``), ``hours`` (the simulated time from midnight of
    :func:`standard_day`), ``cgm_seed`` (the Dexcom CGM's noise); the sweep's ``seed`` is ignored
    (the CGM's seed is a parameter of its own, the same for every point unless it is an axis).
    Metrics: the blood glucose's ``time_in_range_pct``, ``time_below_70_pct``,
    ``time_below_54_pct``, ``time_above_180_pct`` (% of the samples), ``mean_G``, ``min_G``,
    ``max_G`` (mg/dL), ``insulin_U_per_day`` (U/day), ``fallbacks`` (steps where the pump got
    the basal rate instead: :class:`BanachController`), ``step_ms_median`` (the controller's
    median step, the first one, which compiles, left out) and ``wall_s`` (the day's wall time).
    A day whose blood glucose is not finite and positive raises ``RuntimeError``; a bad
    parameter ``ValueError`` naming it.
    """
    from . import clinical

    p = {**patient_day.PARAMETERS, **params}
    p.pop("seed", None)
    unknown = sorted(set(p) - set(patient_day.PARAMETERS))
    if unknown:
        raise ValueError(
            f"patient_day: unknown parameter {unknown[0]!r} (it has "
            f"{', '.join(patient_day.PARAMETERS)})"
        )
    horizon = p["horizon"]
    if isinstance(horizon, float) and horizon.is_integer():
        horizon = int(horizon)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"patient_day: horizon={p['horizon']!r}: must be an integer >= 1 (steps)")
    adaptive = p["adaptive"]
    if not isinstance(adaptive, bool):
        raise ValueError(f"patient_day: adaptive={adaptive!r}: must be true or false")
    options = {
        "horizon": horizon,
        "glucose_scale": float(p["A_1"]),
        "insulin_scale": float(p["A_2"]),
        "control_weight": float(p["B"]),
    }
    tic = time.perf_counter()
    with _quiet_inverse(adaptive):
        history, ctrl = run_patient(
            p["patient"],
            "banach-adaptive" if adaptive else "banach",
            hours=float(p["hours"]),
            seed=int(p["cgm_seed"]),
            rhc_options=options,
        )
    wall = time.perf_counter() - tic
    bg = history.BG.to_numpy(dtype=float)
    if not np.all(np.isfinite(bg) & (bg > 0)):
        raise RuntimeError(f"patient_day: {p['patient']}: non-finite or non-positive BG")
    with np.errstate(invalid="ignore"):  # Kovatchev's risk of a BG below 1 mg/dL: not kept
        m = clinical.glucose_metrics(bg)
    out = {k: float(m[k]) for k in patient_day.METRICS if k in m}
    t = (history.index - history.index[0]).total_seconds().to_numpy() / 60.0
    insulin = history.insulin.to_numpy(dtype=float)  # U/min over each sample; the last row NaN
    days = (t[-1] - t[0]) / 1440.0
    out["insulin_U_per_day"] = float(np.nansum(insulin) * SAMPLE_TIME / days) if days else math.nan
    out["fallbacks"] = float(len(ctrl.fallbacks))
    seconds = np.asarray(ctrl.record["seconds"][1:])
    out["step_ms_median"] = 1e3 * float(np.median(seconds)) if seconds.size else math.nan
    out["wall_s"] = wall
    return out


@contextlib.contextmanager
def _quiet_inverse(adaptive: bool):
    """The adaptive tracker's least-squares inverse (one insulin input, seven states) is the
    design, not news: its warning is silenced while an adaptive day runs."""
    import warnings

    with warnings.catch_warnings():
        if adaptive:
            from .models.base import LeastSquaresInverseWarning

            warnings.filterwarnings("ignore", category=LeastSquaresInverseWarning)
        yield


patient_day.PARAMETERS = {  # type: ignore[attr-defined]
    "patient": "adult#001",
    "adaptive": False,
    "horizon": 80,
    "A_1": 30.0,
    "A_2": 30.0,
    "B": 1.0,
    "hours": 24.0,
    "cgm_seed": 1,
}
patient_day.METRICS = (  # type: ignore[attr-defined]
    "time_in_range_pct",
    "time_below_70_pct",
    "time_below_54_pct",
    "time_above_180_pct",
    "mean_G",
    "min_G",
    "max_G",
    "insulin_U_per_day",
    "fallbacks",
    "step_ms_median",
    "wall_s",
)
patient_day.UNITS = {  # type: ignore[attr-defined]
    "horizon": "1",
    "A_1": "mg/dL",
    "A_2": "mg/dL",
    "B": "1",
    "hours": "h",
    "time_in_range_pct": "%",
    "time_below_70_pct": "%",
    "time_below_54_pct": "%",
    "time_above_180_pct": "%",
    "mean_G": "mg/dL",
    "min_G": "mg/dL",
    "max_G": "mg/dL",
    "insulin_U_per_day": "U/day",
    "fallbacks": "1",
    "step_ms_median": "ms",
    "wall_s": "s",
}
