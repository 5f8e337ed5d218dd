"""The library's boundaries (issue 19 §2): every bad call names the argument, its value and what
is allowed — at construction for concrete values, at run time (``equinox.error_if``) for traced
ones — and the least-squares fallback of the default inverse warns.

Inputs are errors; a NaN that appears inside a loop is a divergence, returned as it is
(docs/decisions.md, "Where NaN is an error and where it is a divergence"): the last test pins that
down.
"""

from __future__ import annotations

import warnings
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.adaptive import (
    AdaptiveController,
    diverged_at,
    nominal_derivatives,
    simulate_tracking,
)
from banach.fpt import RFPT, RFPTMIMO, Dineva, PhiAtanh, PhiLinear, phi_custom, sigma_iterate
from banach.integrate import euler_step, rk4_step, simulate_open_loop
from banach.kinematics import SerialChain
from banach.models import (
    VDP_APPROX,
    VDP_EXACT,
    Duffing,
    FirstOrderLTI,
    Meals,
    Plant,
    T1DM,
    VanDerPol,
)
from banach.models.base import LeastSquaresInverseWarning, as_f64
from banach.models.coupled_vdp import CoupledVanDerPol
from banach.tracking import TrackingLaw

NAN = float("nan")
DT = 1e-3


def nominal(T=50, order=2, n=1):
    t = DT * np.arange(T + order)
    return nominal_derivatives(np.tile(0.5 * np.sin(2 * t)[:, None], (1, n)), DT, order)


def vdp_controller(deformation=None):
    return AdaptiveController(VDP_APPROX, TrackingLaw(6.0, order=2), deformation)


def runs_into(match):
    """A run-time check (``equinox.error_if``) firing under jit: its message in the error."""
    return pytest.raises(Exception, match=match)


# ------------------------------------------------------------------------------------------------
# RFPT, RFPTMIMO, Dineva, φ
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [RFPT, RFPTMIMO])
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K_c=NAN), r": K_c=nan: must be a finite nonzero number"),
        (dict(K_c=0.0), r": K_c=0.0: must be a finite nonzero number"),
        (dict(K_c=np.inf), r": K_c=inf: must be a finite nonzero number"),
        (dict(B_c=0.0), r": B_c=0.0: must be a finite nonzero number"),
        (dict(B_c=NAN), r": B_c=nan: must be a finite nonzero"),
        (dict(A_c=-1.3e-4), r": A_c=-0.00013: must be a finite number > 0"),
        (dict(A_c=0.0), r": A_c=0.0: must be a finite number > 0"),
        (dict(A_c=NAN), r": A_c=nan: must be a finite number > 0"),
    ],
)
def test_rfpt_parameters(cls, kwargs, match):
    with pytest.raises(ValueError, match=cls.__name__ + match):
        cls(**kwargs)


def test_rfpt_accepts_what_the_thesis_uses_and_keeps_the_values():
    r = RFPT()
    assert (r.K_c, r.B_c, r.A_c) == (1e4, -1.0, 1.3e-4) and isinstance(r.K_c, float)
    assert RFPT(B_c=1.0).B_c == 1.0
    k = jnp.asarray(1e5)
    assert RFPT(K_c=k).K_c is k  # concrete values are stored unchanged (numerics unchanged)
    with pytest.raises(ValueError, match=r"RFPTMIMO: eps=-1.0: must be a finite number >= 0"):
        RFPTMIMO(eps=-1.0)
    with pytest.raises(TypeError, match=r"RFPT: K_c='big'"):
        RFPT(K_c="big")


def test_rfpt_from_traced_values_is_checked_at_run_time():
    def apply(K_c, A_c):
        return RFPT(K_c=K_c, A_c=A_c)(jnp.ones(2), jnp.ones(2), jnp.zeros(2))

    f = jax.jit(apply)
    np.testing.assert_array_equal(f(1e4, 1.3e-4), apply(1e4, 1.3e-4))
    with runs_into("RFPT: K_c: must be a finite nonzero number"):
        jax.block_until_ready(f(NAN, 1.3e-4))
    with runs_into("RFPT: A_c: must be a finite number > 0"):
        jax.block_until_ready(f(1e4, -1.0))
    batched = jax.jit(jax.vmap(apply))
    with runs_into("RFPT: K_c: must be a finite nonzero number"):
        jax.block_until_ready(batched(jnp.array([1e4, 0.0]), jnp.array([1e-4, 1e-4])))


def test_dineva_and_phi_parameters():
    with pytest.raises(ValueError, match=r"Dineva: A=0.0: must be a finite nonzero number"):
        Dineva(A=0.0)
    with pytest.raises(ValueError, match=r"Dineva: A=nan"):
        Dineva(A=NAN)
    with pytest.raises(TypeError, match=r"Dineva: phi='atanh': must be a banach.fpt.Phi"):
        Dineva(A=-0.5, phi="atanh")
    with runs_into("Dineva: A: must be a finite nonzero number"):
        jax.block_until_ready(
            jax.jit(lambda A: Dineva(A)(jnp.ones(1), jnp.ones(1), jnp.zeros(1)))(NAN)
        )
    with pytest.raises(ValueError, match=r"PhiLinear: offset=nan"):
        PhiLinear(offset=NAN)
    with pytest.raises(ValueError, match=r"PhiAtanh: D=inf"):
        PhiAtanh(D=np.inf)
    with pytest.raises(TypeError, match=r"phi_custom: fn=0.5: must be a callable"):
        phi_custom(0.5)


def test_sigma_iterate_arguments():
    square = lambda q: q**3  # noqa: E731
    with pytest.raises(ValueError, match=r"sigma_iterate: n_iter=-1: must be a Python int >= 0"):
        sigma_iterate(square, jnp.ones(2), jnp.zeros(2), -0.5, -1)
    with pytest.raises(ValueError, match=r"sigma_iterate: A=0.0: must be a finite nonzero"):
        sigma_iterate(square, jnp.ones(2), jnp.zeros(2), 0.0, 5)
    with pytest.raises(
        ValueError, match=r"sigma_iterate: q0=\[nan, 1.\] \(q0\[0\]=nan\): must be a finite"
    ):
        sigma_iterate(square, jnp.array([NAN, 1.0]), jnp.zeros(2), -0.5, 5)
    f = jax.jit(lambda q0: sigma_iterate(square, q0, jnp.zeros(2), -0.5, 5)[0])
    with runs_into("sigma_iterate: q0: must be a finite number"):
        jax.block_until_ready(f(jnp.array([NAN, 1.0])))


# ------------------------------------------------------------------------------------------------
# the tracking law, the integrators, nominal_derivatives
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "lam, shown", [(-6.0, "-6.0"), (0.0, "0.0"), (NAN, "nan"), (np.inf, "inf")]
)
def test_tracking_law_lambda(lam, shown):
    with pytest.raises(
        ValueError, match=rf"TrackingLaw: Lambda={shown}: must be a finite rate > 0"
    ):
        TrackingLaw(lam, order=2)


def test_tracking_law_other_arguments():
    with pytest.raises(ValueError, match=r"TrackingLaw: order=1.5: must be an integer >= 1"):
        TrackingLaw(1.0, order=1.5)
    with pytest.raises(TypeError, match=r"TrackingLaw: integral='yes'"):
        TrackingLaw(1.0, integral="yes")
    law = TrackingLaw(2.0, order=2)
    with pytest.raises(
        ValueError, match=r"TrackingLaw.desired: dt=-0.001: must be a finite time step > 0"
    ):
        law.desired(jnp.zeros((3, 1)), jnp.zeros(2), jnp.zeros(1), -DT)
    with pytest.raises(
        ValueError, match=r"nominal of shape \(3, n_dof\) and x of shape \(2 \* n_dof,\)"
    ):
        law.desired(jnp.zeros((2, 1)), jnp.zeros(2), jnp.zeros(1), DT)
    with runs_into("TrackingLaw: Lambda: must be a finite rate > 0"):
        jax.block_until_ready(
            jax.jit(
                lambda lam: TrackingLaw(lam).desired(
                    jnp.zeros((2, 1)), jnp.zeros(1), jnp.zeros(1), DT
                )[0]
            )(-1.0)
        )


@pytest.mark.parametrize("step", [euler_step, rk4_step])
@pytest.mark.parametrize("dt, shown", [(-DT, "-0.001"), (0.0, "0.0"), (NAN, "nan")])
def test_integrator_dt(step, dt, shown):
    with pytest.raises(
        ValueError, match=rf"{step.__name__}: dt={shown}: must be a finite time step > 0"
    ):
        step(VDP_EXACT, 0.0, jnp.zeros(2), jnp.zeros(1), dt)


def test_simulate_open_loop_arguments():
    us = jnp.zeros((5, 1))
    with pytest.raises(
        ValueError, match=r"simulate_open_loop: dt=-0.001: must be a finite time step > 0"
    ):
        simulate_open_loop(VDP_EXACT, jnp.zeros(2), us, -DT)
    with pytest.raises(
        ValueError, match=r"simulate_open_loop: x0 has shape \(1,\): must have shape \(2,\)"
    ):
        simulate_open_loop(VDP_EXACT, jnp.zeros(1), us, DT)
    with pytest.raises(
        ValueError, match=r"simulate_open_loop: x0=\[ 0., nan\] \(x0\[1\]=nan\): must be finite"
    ):
        simulate_open_loop(VDP_EXACT, jnp.array([0.0, NAN]), us, DT)
    with pytest.raises(
        ValueError, match=r"simulate_open_loop: u_seq has shape \(5,\): must have shape \(N, 1\)"
    ):
        simulate_open_loop(VDP_EXACT, jnp.zeros(2), jnp.zeros(5), DT)
    with pytest.raises(
        TypeError, match=r"simulate_open_loop: plant='vdp': must be a banach.models.Plant"
    ):
        simulate_open_loop("vdp", jnp.zeros(2), us, DT)
    f = jax.jit(lambda x0, dt: simulate_open_loop(VDP_EXACT, x0, us, dt))
    with runs_into("simulate_open_loop: x0: must be finite"):
        jax.block_until_ready(f(jnp.array([NAN, 0.0]), DT))
    with runs_into("simulate_open_loop: dt: must be a finite time step > 0"):
        jax.block_until_ready(f(jnp.zeros(2), -DT))


def test_nominal_derivatives_arguments():
    x = np.sin(np.arange(10.0))
    with pytest.raises(
        ValueError,
        match=r"nominal_derivatives: x_nom has shape \(10,\): must have shape \(T \+ order, n\)",
    ):
        nominal_derivatives(x, DT, 2)
    with pytest.raises(
        ValueError,
        match=r"x_nom has shape \(2, 1\): must have shape \(T \+ order, n\) = \(T \+ 2, n\) with "
        r"T >= 1",
    ):
        nominal_derivatives(x[:2, None], DT, 2)
    with pytest.raises(
        ValueError, match=r"nominal_derivatives: dt=-0.001: must be a finite time step > 0"
    ):
        nominal_derivatives(x[:, None], -DT, 2)
    with pytest.raises(ValueError, match=r"nominal_derivatives: order=-1: must be an int >= 0"):
        nominal_derivatives(x[:, None], DT, -1)
    with pytest.raises(
        ValueError, match=r"nominal_derivatives: x_nom=.*\(x_nom\[3, 0\]=nan\): must be finite"
    ):
        nominal_derivatives(np.where(np.arange(10) == 3, NAN, x)[:, None], DT, 2)
    assert nominal_derivatives(x[:3, None], DT, 2).shape == (1, 3, 1)  # T = 1: the shortest


# ------------------------------------------------------------------------------------------------
# plants
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: FirstOrderLTI(c=2.0, d=0.0),
            r"FirstOrderLTI: d=0.0: must be a finite nonzero number",
        ),
        (lambda: FirstOrderLTI(c=NAN, d=5.0), r"FirstOrderLTI: c=nan: must be a finite number"),
        (lambda: Duffing(m=0.0, k=1.0, l=0.0, b=0.0), r"Duffing: m=0.0: must be a finite mass > 0"),
        (
            lambda: VanDerPol(m=1.0, k=100.0, b=1.2, d=1.0, c=0.5, e=0.0),
            r"VanDerPol: e=0.0: must be a finite nonzero",
        ),
        (
            lambda: VanDerPol(m=-1.0, k=100.0, b=1.2, d=1.0, c=0.5, e=2.0),
            r"VanDerPol: m=-1.0: must be a finite mass > 0",
        ),
        (
            lambda: CoupledVanDerPol(
                m=[1.0, 0.0], k=1.0, b=1.0, d=1.0, c=1.0, e=1.0, kappa=1.0, gamma=0.0
            ),
            r"CoupledVanDerPol: m=\[1., 0.\] \(m\[1\]=0.0\): must be finite masses > 0",
        ),
        (lambda: T1DM(BW=0.0), r"T1DM: BW=0.0: must be a finite number > 0"),
        (lambda: T1DM(p1=NAN), r"T1DM: p1=nan: must be a finite number"),
        (lambda: T1DM(meals="lunch"), r"T1DM: meals='lunch': must be a Meals"),
        (lambda: Meals([60.0], [5.0], [-1.0]), r"Meals: rate=-1.0: must be finite rates >= 0"),
        (
            lambda: Meals([60.0], [-5.0], [1.0]),
            r"Meals: duration=-5.0: must be finite durations >= 0",
        ),
        (lambda: Meals([NAN], [5.0], [1.0]), r"Meals: start=nan: must be finite times"),
    ],
)
def test_plant_parameters(make, match):
    with pytest.raises(ValueError if "meals=" not in match else TypeError, match=match):
        make()


def test_plant_parameters_from_traced_values():
    f = jax.jit(lambda d: FirstOrderLTI(c=1.0, d=d).response(0.0, jnp.ones(1), jnp.ones(1)))
    np.testing.assert_array_equal(
        f(5.0), FirstOrderLTI(c=1.0, d=5.0).response(0.0, jnp.ones(1), jnp.ones(1))
    )
    with runs_into("FirstOrderLTI: d: must be a finite nonzero number"):
        jax.block_until_ready(f(0.0))
    assert as_f64(1).dtype == jnp.float64  # the old public name still imports


def test_plant_class_variables():
    with pytest.raises(TypeError, match=r"Bad: n_dof=0: must be an int >= 1"):

        class Bad(Plant):  # noqa: F841
            n_dof: ClassVar[int] = 0

            def response(self, t, x, u):
                return u

    with pytest.raises(TypeError, match=r"Half: order=1.5: must be an int >= 1"):

        class Half(Plant):  # noqa: F841
            order: ClassVar = 1.5

            def response(self, t, x, u):
                return u


class TwoDofForgot(Plant):
    """A 2-DoF second-order plant that forgot ``n_dof = 2`` and ``n_u = 2``."""

    order: ClassVar[int] = 2

    def response(self, t, x, u):
        return -x[:2] + u


class Underactuated(Plant):
    """Two degrees of freedom, one input: the default inverse is a least-squares fit."""

    order: ClassVar[int] = 2
    n_dof: ClassVar[int] = 2
    n_u: ClassVar[int] = 1

    def response(self, t, x, u):
        return -x[:2] + jnp.array([1.0, 2.0]) * u


def test_plant_without_n_dof_is_named():
    plant = TwoDofForgot()
    match = (
        r"simulate_open_loop: x0 has shape \(4,\): must have shape \(2,\).*TwoDofForgot declares "
        r"order=2, n_dof=1 \(Plant's default\), n_u=1 \(Plant's default\)"
    )
    with pytest.raises(ValueError, match=match):
        simulate_open_loop(plant, jnp.zeros(4), jnp.zeros((3, 2)), DT)


def test_least_squares_inverse_warns():
    plant = Underactuated()
    with pytest.warns(
        LeastSquaresInverseWarning, match=r"Underactuated.inverse: n_u=1 != n_dof=2.*least squares"
    ):
        u = plant.inverse(0.0, jnp.zeros(4), jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(u, [1.0], rtol=1e-14)  # the fallback itself is unchanged
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a square plant: no warning
        VDP_APPROX.inverse(0.0, jnp.zeros(2), jnp.ones(1))
        Plant.inverse(VDP_APPROX, 0.0, jnp.zeros(2), jnp.ones(1))


# ------------------------------------------------------------------------------------------------
# the adaptive loop
# ------------------------------------------------------------------------------------------------
def test_simulate_tracking_initial_state():
    c, nom = vdp_controller(RFPT()), nominal()
    with pytest.raises(
        ValueError, match=r"simulate_tracking: x0=\[nan, 0.\] \(x0\[0\]=nan\): must be finite"
    ):
        simulate_tracking(c, VDP_EXACT, jnp.array([NAN, 0.0]), nom, DT)
    with pytest.raises(
        ValueError,
        match=r"simulate_tracking: x0 has shape \(1,\): must have shape \(2,\).*VanDerPol "
        r"declares order=2",
    ):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(1), nom, DT)
    run = jax.jit(lambda x0, dt: simulate_tracking(c, VDP_EXACT, x0, nom, dt)[0])
    assert np.isfinite(np.asarray(run(jnp.zeros(2), DT))).all()
    with runs_into("simulate_tracking: x0: must be finite"):
        jax.block_until_ready(run(jnp.array([NAN, 0.0]), DT))
    with runs_into("simulate_tracking: dt: must be a finite time step > 0"):
        jax.block_until_ready(run(jnp.zeros(2), -DT))


def test_simulate_tracking_other_arguments():
    c, nom = vdp_controller(), nominal()
    with pytest.raises(
        ValueError, match=r"simulate_tracking: dt=-0.001: must be a finite time step > 0"
    ):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(2), nom, -DT)
    with pytest.raises(
        ValueError,
        match=r"simulate_tracking: nominal has shape \(50, 2, 1\): must have shape \(T, 3, 1\)",
    ):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(2), nominal(order=1), DT)
    with pytest.raises(ValueError, match=r"simulate_tracking: nominal=.*must be finite"):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(2), nom.at[3, 0, 0].set(NAN), DT)
    with pytest.raises(ValueError, match=r"controller.model.n_dof=1 != plant.n_dof=2"):
        simulate_tracking(c, Underactuated(), jnp.zeros(4), nominal(n=2), DT)
    with pytest.raises(
        TypeError, match=r"simulate_tracking: controller=None: must be an AdaptiveController"
    ):
        simulate_tracking(None, VDP_EXACT, jnp.zeros(2), nom, DT)
    with pytest.raises(TypeError, match=r"simulate_tracking: adaptive_from=2.5: must be an int"):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(2), nom, DT, adaptive_from=2.5)


def test_adaptive_controller_arguments():
    law = TrackingLaw(6.0, order=2)
    with pytest.raises(
        ValueError, match=r"AdaptiveController: law.order=1: must equal model.order=2"
    ):
        AdaptiveController(VDP_APPROX, TrackingLaw(6.0, order=1))
    with pytest.raises(
        TypeError, match=r"AdaptiveController: model='vdp': must be a banach.models.Plant"
    ):
        AdaptiveController("vdp", law)
    with pytest.raises(
        TypeError, match=r"AdaptiveController: deformation=1.0: must be None or a callable"
    ):
        AdaptiveController(VDP_APPROX, law, 1.0)
    with pytest.raises(
        ValueError,
        match=r"AdaptiveController: u_limits=\(5.0, -5.0\): must be \(u_min, u_max\) with u_min "
        r"<= u_max",
    ):
        AdaptiveController(VDP_APPROX, law, u_limits=(5.0, -5.0))
    with pytest.raises(ValueError, match=r"u_limits=\(nan, 5.0\)"):
        AdaptiveController(VDP_APPROX, law, u_limits=(NAN, 5.0))
    with pytest.raises(TypeError, match=r"u_limits=5.0: must be None or a pair"):
        AdaptiveController(VDP_APPROX, law, u_limits=5.0)


def test_underactuated_loop_warns_at_the_entry():
    plant = Underactuated()
    c = AdaptiveController(plant, TrackingLaw(6.0, order=2))
    with pytest.warns(LeastSquaresInverseWarning):
        simulate_tracking(c, plant, jnp.zeros(4), nominal(n=2), DT)


def test_divergence_inside_the_loop_is_reported_not_raised():
    """Finite inputs, an unstable loop (B_c of the wrong sign and a large gain): the run is not an
    error; it stops at the step where the state would become non-finite, the state freezes there
    (no NaN in the trajectory) and ``record.valid`` says where, as in the receding-horizon loop."""
    c = vdp_controller(RFPT(B_c=1.0, A_c=1e-2))
    xs, rec = jax.jit(lambda x0: simulate_tracking(c, VDP_EXACT, x0, nominal(T=2000), DT))(
        jnp.zeros(2)
    )
    xs, valid = np.asarray(xs), np.asarray(rec.valid)
    assert np.all(np.isfinite(xs)) and valid[0] and not valid[-1]
    first = diverged_at(rec)
    assert 0 < first and valid[:first].all() and not valid[first:].any()
    np.testing.assert_array_equal(
        xs[first + 1 :], np.broadcast_to(xs[first], xs[first + 1 :].shape)
    )
    # a bound on the position error stops it earlier, while the state is still finite
    _, rec_b = jax.jit(
        lambda x0: simulate_tracking(c, VDP_EXACT, x0, nominal(T=2000), DT, max_error=1.0)
    )(jnp.zeros(2))
    assert 0 < diverged_at(rec_b) < first
    _, ok = jax.jit(
        lambda x0: simulate_tracking(vdp_controller(), VDP_EXACT, x0, nominal(T=200), DT)
    )(jnp.zeros(2))
    assert diverged_at(ok) is None
    with pytest.raises(ValueError, match="max_error=-1.0"):
        simulate_tracking(c, VDP_EXACT, jnp.zeros(2), nominal(T=20), DT, max_error=-1.0)


# ------------------------------------------------------------------------------------------------
# kinematics
# ------------------------------------------------------------------------------------------------
def test_chain_limit_error_names_the_joint():
    axes, shifts = [[0, 0, 1], [0, 1, 0]], np.zeros((2, 3))
    with pytest.raises(
        ValueError, match=r"SerialChain: joint 'elbow' \(index 1\) has limits lower=nan, upper=inf"
    ):
        SerialChain(axes, shifts, lower=[0.0, NAN], joint_names=("shoulder", "elbow"))
    with pytest.raises(
        ValueError,
        match=r"SerialChain: joint 'shoulder' \(index 0\) has limits lower=1.0, upper=0.0",
    ):
        SerialChain(
            axes, shifts, lower=[1.0, 0.0], upper=[0.0, 1.0], joint_names=("shoulder", "elbow")
        )
    with pytest.raises(
        ValueError, match=r"SerialChain: shifts=.*\(shifts\[0, 2\]=nan\): must be finite"
    ):
        SerialChain(axes, np.array([[0, 0, NAN], [0, 0, 0]]))
    with pytest.raises(
        ValueError, match=r"SerialChain: axes=.*\(axes\[1, 0\]=nan\): must be finite"
    ):
        SerialChain([[0, 0, 1], [NAN, 0, 0]], shifts)


def test_chain_from_traced_values_is_checked_at_run_time():
    out = jax.jit(
        lambda axes, lower: SerialChain(axes, np.zeros((2, 3)), lower=lower).output(jnp.zeros(2))
    )
    good = jnp.array([[0.0, 0, 1], [0, 1, 0]])
    assert out(good, jnp.array([-1.0, -1.0])).shape == (12,)
    with runs_into("SerialChain: axes: must be finite unit vectors"):
        jax.block_until_ready(out(2 * good, jnp.array([-1.0, -1.0])))
    with runs_into("SerialChain: lower, upper: must be joint limits with lower <= upper, not NaN"):
        jax.block_until_ready(out(good, jnp.array([NAN, -1.0])))
