"""The helpers of the FPI experiments (banach.experiments.common): re-solving recorded horizons
(:func:`resolve_batch`), the monotone-decrease test of a ‖∇Φ‖ history, the figure excerpts."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

import banach  # noqa: F401  (x64)
from banach.control.fpi import FPIJacobianTranspose
from banach.control.horizon import HorizonContext
from banach.experiments.common import (
    f64,
    monotone_decrease,
    plot_envelope,
    plot_excerpt,
    reduction,
    resolve_batch,
)
from banach.experiments.vdp_fpi_rhc import EXPERIMENT


@pytest.fixture(scope="module")
def horizons():
    """Three vdP horizons starting on the nominal, their initial iterates (u = 50 N, shot)."""
    from banach.experiments.common import generator_nominal

    p = EXPERIMENT.resolve({})
    problem = EXPERIMENT.problem(p)
    N = problem.horizon
    nom = generator_nominal(p, 40 * N)
    starts = np.array([0, 10 * N, 30 * N])
    t0, x0 = starts * p["dt"], nom[starts]
    y = np.stack([nom[k : k + N + 2, :1] for k in starts])
    solver = FPIJacobianTranspose(f64(-1e-2), n_iter=100)
    z = problem.join(np.zeros((N, 1)), np.full((N, 1), 50.0), np.zeros((N, 1)))
    z0 = np.stack(
        [np.asarray(solver.start(problem, HorizonContext(t0[i], x0[i], y[i]), z)) for i in range(3)]
    )
    return problem, solver, t0, x0, y, z0


def test_resolve_batch_is_the_solver_from_the_given_start(horizons):
    problem, solver, t0, x0, y, z0 = horizons
    A = np.array([-1e-2, -1e-5, -1e-2])
    out, secs = resolve_batch(problem, solver, A, t0, x0, y, z0)
    assert secs >= 0
    given = FPIJacobianTranspose(f64(-1e-2), n_iter=100, start_from="given")
    for i in range(3):
        ctx = HorizonContext(t0[i], x0[i], y[i])
        s = FPIJacobianTranspose(f64(A[i]), n_iter=100, start_from="given")
        z, rep = s.solve(problem, ctx, z0[i])
        assert out["grad_first"][i] == pytest.approx(float(rep.grad_norm_first), rel=1e-12)
        assert out["grad_last"][i] == pytest.approx(float(rep.grad_norm), rel=1e-9)
        assert out["status"][i] == int(rep.status)
        w = np.linalg.eigvalsh(np.asarray(problem.hessian(z0[i], ctx)))
        assert out["stability"][i] == pytest.approx(abs(A[i]) * 0.5 * np.max(w**2), rel=1e-9)
        a, b, _ = problem.sizes
        move = np.max(np.abs(np.asarray(z)[a : a + b] - z0[i, a : a + b]))
        assert out["control_move"][i] == pytest.approx(move, rel=1e-9, abs=1e-300)
    assert given.start_from == "given"
    # "shoot": the start rule builds the initial iterate from z0's controls inside the call
    raw = z0.copy()
    raw[:, : problem.sizes[0]] = 0.0  # positions forgotten: shot again from the controls
    shot, _ = resolve_batch(problem, solver, A, t0, x0, y, raw, start_from="shoot")
    np.testing.assert_allclose(shot["grad_first"], out["grad_first"], rtol=1e-12)


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda a: {**a, "A": a["A"][:2]}, "A has shape (2,)"),
        (lambda a: {**a, "A": np.array([-1e-2, 0.0, -1e-2])}, "A=0.0"),
        (lambda a: {**a, "A": np.array([-1e-2, np.nan, -1e-2])}, "A=nan"),
        (lambda a: {**a, "x0": a["x0"][:1]}, "x0 has shape (1, 2)"),
        (lambda a: {**a, "z0": a["z0"][0]}, "need z0 of shape (B, dim z)"),
        (lambda a: {**a, "start_from": "warm"}, "start_from='warm'"),
    ],
)
def test_resolve_batch_bad_input(horizons, change, words):
    problem, solver, t0, x0, y, z0 = horizons
    args = change({"A": np.full(3, -1e-2), "t0": t0, "x0": x0, "y_nom": y, "z0": z0})
    with pytest.raises(ValueError, match="resolve_batch") as err:
        resolve_batch(problem, solver, **args)
    assert words in str(err.value)


def test_reduction_counts_a_diverged_solve_as_none():
    r = reduction([10.0, 10.0, 10.0], [1.0, 1e90, 2.0], [1, 3, 0])
    np.testing.assert_array_equal(r, [10.0, 0.0, 5.0])


def test_monotone_decrease():
    h = np.array(
        [
            [5.0, 4.0, 4.0, 3.0],  # falls, with a step that stays: monotone
            [5.0, 4.0, 4.0 + 1e-12, 3.0],  # one rise, however small: not
            [5.0, 5.0, 5.0, 5.0],  # never rises but never falls: not a decrease
            [5.0, 4.0, -1.0, -1.0],  # stopped at tol after one step (-1 after the last)
            [5.0, 6.0, np.nan, np.nan],  # rose, then diverged
        ]
    )
    np.testing.assert_array_equal(monotone_decrease(h), [True, False, False, True, False])
    with pytest.raises(ValueError, match="history has shape"):
        monotone_decrease(np.ones(4))


def test_envelope_and_excerpt():
    t = 1e-3 * np.arange(1, 41)
    h = np.repeat(np.arange(5), 8)
    v = np.tile(np.arange(8.0), 5) + h  # a saw tooth repeating every horizon, rising
    fig, ax = plt.subplots(1, 3)
    plot_envelope(ax[0], t, h, [(v, "u", "-", "k")])
    (band,) = ax[0].collections
    lo_hi = band.get_paths()[0].vertices[:, 1]
    assert lo_hi.min() == 0.0 and lo_hi.max() == 11.0  # horizon 0 from 0, horizon 4 up to 11
    assert plot_excerpt(ax[1], t, h, [(v, "u", "-", "k")]) == 3
    np.testing.assert_array_equal(ax[1].lines[0].get_xdata(), t[16:40])  # horizons 2, 3, 4
    assert plot_excerpt(ax[2], t, h, [(v, "u", "-", "k")], n=2, at="start") == 2
    np.testing.assert_array_equal(ax[2].lines[0].get_xdata(), t[:16])
    with pytest.raises(ValueError, match="at='end'"):
        plot_excerpt(ax[2], t, h, [], at="end")
    with pytest.raises(ValueError, match="n=0"):
        plot_excerpt(ax[2], t, h, [], n=0)
    plot_envelope(ax[0], t[:0], h[:0], [(v[:0], "u", "-", "k")])  # nothing to draw: no error
    plt.close(fig)
