"""The modified minimal model (2.1)–(2.7) against independent reference numbers (Euler, Δt = 1
min)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401
from banach.integrate import simulate_open_loop
from banach.models import T1DM, T1DM_TABLE_2_1, Meals


def test_table_2_1_and_meal_gain():
    p = T1DM_TABLE_2_1
    assert float(p.V_I) == pytest.approx(9.0) and float(p.V_G) == pytest.approx(12.0)
    assert float(p.meal_gain) == pytest.approx(6.6676, abs=1e-4)


def test_steady_state_at_90():
    x, u = T1DM_TABLE_2_1.steady_state(jnp.array(90.0))
    assert float(u) == pytest.approx(2.4769, abs=1e-4)
    assert float(x[5]) == pytest.approx(0.0062222, abs=1e-7)
    assert float(x[6] - 1.5) == pytest.approx(1.19658, abs=1e-5)
    assert float(x[2]) == pytest.approx(15.1368, abs=1e-4) and float(x[3]) == float(x[2])
    # it is a rest point of the dynamics
    np.testing.assert_allclose(T1DM_TABLE_2_1.dynamics(0.0, x, jnp.array([u])), 0.0, atol=1e-12)


def test_resting_glucose_at_u10_by_simulation():
    p = T1DM_TABLE_2_1
    x0, _ = p.steady_state(jnp.array(90.0))
    xs = simulate_open_loop(p, x0, jnp.full((6000, 1), 10.0), 1.0)
    assert float(xs[-1, 4]) == pytest.approx(57.98, abs=5e-3)
    assert float(p.resting_glucose(10.0)) == pytest.approx(57.98, abs=5e-3)


@pytest.mark.parametrize("rate, peak, first_peak", [(5.0, 127.63, 126.69), (10.0, 165.26, 163.39)])
def test_open_loop_meal_peaks(rate, peak, first_peak):
    x0, u = T1DM_TABLE_2_1.steady_state(jnp.array(90.0))
    plant = T1DM(meals=Meals.periodic(rate, 5.0, 60.0, 240.0, 2000.0))
    xs = simulate_open_loop(plant, x0, jnp.full((2000, 1), u), 1.0)
    G = np.asarray(xs[:, 4])
    assert G.max() == pytest.approx(peak, abs=5e-3)
    assert G[:300].max() == pytest.approx(first_peak, abs=5e-3)


def test_meal_windows_half_open_and_additive():
    meals = Meals([60.0, 62.0], [5.0, 5.0], [5.0, 1.0])
    d = jax.vmap(meals)(jnp.arange(55.0, 70.0))
    expected = [0] * 5 + [5, 5, 6, 6, 6, 1, 1] + [0] * 3
    np.testing.assert_array_equal(np.asarray(d), expected)
    assert (
        int(np.sum(np.asarray(jax.vmap(Meals([60.0], [5.0], [5.0]))(jnp.arange(0.0, 100.0))) > 0))
        == 5
    )


def test_meals_shapes_validated():
    with pytest.raises(ValueError, match="start, duration and rate"):
        Meals([1.0, 2.0], [5.0], [1.0])
