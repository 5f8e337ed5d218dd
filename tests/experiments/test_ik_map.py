"""ik-map: the robustness map's claims are computed from its solves, its prediction from the
linearised Jᵀ map; both are checked here against independent computations.

The quick run (the Panda, 3 mismatches x 5 A x 8 targets x 3 solvers = 360 solves) is part of
`make test`.
"""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import BadInput, get
from banach.experiments.base import ExperimentResult, NullProgress, RunResult
from banach.experiments.ik_map import (
    arm,
    base_A,
    exact_arm,
    ik_map_solve,
    make_solver,
    predict,
    run_name,
    target_joints,
)
from banach.fpt import phi_atanh
from banach.kinematics.ik import Functions
from banach.results import write_experiment

SOLVERS = ("fpt-jt", "adaptive", "adaptive-R3")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    exp = get("ik-map")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("ik-map") / "quick"
    result = exp.run(params, True, NullProgress())
    summary = write_experiment(out, exp, params, True, result, force=False)
    return exp, params, out, summary, result


def _open(out, name):
    return xr.open_dataset(out / f"{name}.nc", engine="scipy")


def test_every_solve_ran_and_every_claim_was_computed(quick):
    exp, params, out, summary, result = quick
    assert result.extra["solves"] == 3 * 5 * 8 * 3
    names = [run_name("panda", s) for s in SOLVERS]
    assert sorted(result.runs) == sorted(names)
    for name in names:
        assert summary["runs"][name]["status"] == "ok"
        with _open(out, name) as ds:
            assert dict(ds.sizes) == {"mismatch": 3, "A_factor": 5, "target": 8}
            assert all("units" in ds[v].attrs for v in ds.variables)
            np.testing.assert_allclose(
                ds["A_factor"].values, np.geomspace(params["A_factor_low"], 4.0, 5)
            )
    ids = {c["id"] for c in summary["claims"]}
    assert ids == {
        f"{s}-{c}"
        for s in SOLVERS
        for c in ("linear-prediction-predicts-success", "contraction-predicts-decrease")
    } | {"fpt-jt-repulsive-never-succeeds"}
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
    files = {f["file"] for f in summary["figures"]}
    assert files == {"success_map.png", "iterations.png"}
    for f in files:
        assert (out / f).stat().st_size > 10_000


def test_claims_are_the_agreement_counted_from_the_written_files(quick):
    exp, params, out, summary, _ = quick
    tol = params["tol"]
    measured = {c["id"]: c["measured"] for c in summary["claims"]}
    for solver in SOLVERS:
        with _open(out, run_name("panda", solver)) as ds:
            r = ds["residual"].values
            ok = np.isfinite(r) & (ds["diverged"].values == 0)
            success = ok & (r <= tol)
            decreased = ok & (r < ds["initial_residual"].values)
            np.testing.assert_array_equal(success, ds["success"].values == 1)
            # a success used at most the budget and stopped at the tolerance
            assert np.all(ds["iterations"].values[success] <= params["n_iter"])
            contractive = ds["rho"].values < 1
            np.testing.assert_array_equal(contractive, ds["contractive"].values == 1)
            predicted = np.isfinite(ds["predicted_iterations"].values)
            np.testing.assert_array_equal(predicted, ds["predicted_success"].values == 1)
            np.testing.assert_allclose(ds["success_rate"].values, success.mean(-1))
            n = success.size
            assert measured[f"{solver}-linear-prediction-predicts-success"] == pytest.approx(
                np.sum(predicted == success) / n
            )
            assert measured[f"{solver}-contraction-predicts-decrease"] == pytest.approx(
                np.sum(contractive == decreased) / n
            )
            if solver == "fpt-jt":
                assert measured["fpt-jt-repulsive-never-succeeds"] == pytest.approx(
                    np.sum(~contractive & success) / np.sum(~contractive)
                )


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_grid_point_is_a_direct_solve(quick, solver):
    """Grid points solved one by one with the solver classes themselves (fpt-jt:
    FPTJacobianTranspose, not the λ_a = 0 adaptive kernel the map runs): same success, the same
    iteration count, the residual to round-off where the solve converged."""
    exp, params, out, _, _ = quick
    a = arm("panda")
    A0 = base_A("panda")
    with _open(out, run_name("panda", solver)) as ds:
        picks = [(0, 2, 0), (1, 3, 5), (2, 1, 7), (1, 4, 2)]
        for i, j, t in picks:
            k = float(ds["mismatch"][i])
            factor = float(ds["A_factor"][j])
            exact = exact_arm("panda", k)
            q_star = target_joints(a["q0"], t, params["spread"], params["target_seed"])
            x_star = exact.output(jnp.asarray(q_star))
            s = make_solver(
                solver, factor * A0, params["tol"], R_a=params["R_a"], lam_a=params["lam_a"]
            )
            _, rep = s.solve(
                Functions(exact.output, a["model"].jacobian),
                jnp.asarray(a["q0"]),
                x_star,
                params["n_iter"],
            )
            point = (solver, k, factor, t)
            assert int(rep.iterations) == int(ds["iterations"].values[i, j, t]), point
            assert bool(rep.residual <= params["tol"]) == bool(ds["success"].values[i, j, t])
            r = float(ds["residual"].values[i, j, t])
            if r <= params["tol"]:
                assert float(rep.residual) == pytest.approx(r, rel=1e-6, abs=1e-12), point


def test_the_target_function_is_the_batch_for_one_point():
    one = ik_map_solve(
        {
            "arm": "panda",
            "solver": "adaptive-R3",
            "mismatch": 1.0,
            "target": 3,
            "A_factor": 0.7,
            "n_iter": 50,
        }
    )
    many = ik_map_solve.batch(
        {
            "arm": np.array(["panda", "panda"]),
            "solver": np.array(["fpt-jt", "adaptive-R3"]),
            "mismatch": np.array([1.0, 1.0]),
            "target": np.array([3, 3]),
            "A_factor": np.array([0.7, 0.7]),
            "n_iter": np.array([50, 50]),
        }
    )
    for m in ik_map_solve.METRICS:
        assert one[m] == pytest.approx(many[m][1], rel=1e-9, abs=1e-15), m
    assert many["rotation"][0] == 0.0  # λ_a = 0: the rotation never moves
    assert many["iterations"][1] == 50 or many["residual"][1] <= 1e-3


def test_the_prediction_is_the_spectrum_of_the_linearised_map():
    """rho from the eigenvalues of M = I + A·φ'·J̌ᵀJ itself (the n − 6 null modes of the Panda's
    7 joints sit at 1 and are left out); the predicted iterations from iterating the linearised
    residual directly, one target at a time; with no calibration error (k = 0) and A at
    suggest_A the start's own map contracts."""
    a = arm("panda")
    A = base_A("panda") * np.array([0.5, 1.0, 3.0])
    qs = np.stack([target_joints(a["q0"], i, 0.2, 0) for i in range(3)])
    exact = exact_arm("panda", 2.0)
    got = predict("panda", 2.0, A, qs, 200, 1e-3)
    for t, q in enumerate(qs):
        Jm = np.asarray(a["model"].jacobian(jnp.asarray(q)))
        Je = np.asarray(exact.jacobian(jnp.asarray(q)))
        for i, Ai in enumerate(A):
            M = np.eye(7) + Ai * phi_atanh.slope * Jm.T @ Je
            mu = np.linalg.eigvals(M)
            null = np.argmin(np.abs(mu - 1.0))
            assert abs(mu[null] - 1.0) < 1e-9
            rho = np.abs(np.delete(mu, null)).max()
            assert got["rho"][i, t] == pytest.approx(rho, rel=1e-9)
            e, first = a["q0"] - q, None
            for n in range(201):
                if np.linalg.norm(Je @ e) <= 1e-3:
                    first = n
                    break
                e = M @ e
            if first is None:
                assert math.isnan(got["predicted_iterations"][i, t])
            else:
                assert got["predicted_iterations"][i, t] == first
    q0 = a["q0"][None]
    own = predict("panda", 0.0, base_A("panda") * np.array([1.0, 2.5]), q0, 0, 1e-3)
    assert own["rho"][0, 0] < 1 <= own["rho"][1, 0]  # the bound A = 2·suggest_A at q0


@pytest.mark.parametrize(
    "override, culprit",
    [
        ({"arms": "panda,ur5"}, "parameter arms='panda,ur5'"),
        ({"solvers": ""}, "parameter solvers=''"),
        ({"solvers": "fpt-jt,fpt-jt"}, "parameter solvers='fpt-jt,fpt-jt'"),
        ({"mismatches": "1,-1"}, "parameter mismatches='1,-1'"),
        ({"mismatches": "a"}, "parameter mismatches='a'"),
        ({"A_factor_high": 0.1}, "parameter A_factor_high=0.1: must exceed A_factor_low=0.25"),
        ({"n_A": 1}, "parameter n_A=1"),
        ({"tol": 0.0}, "parameter tol=0"),
        ({"spread": -0.1}, "parameter spread=-0.1"),
    ],
)
def test_bad_parameters_are_refused_naming_them(override, culprit):
    with pytest.raises(BadInput, match=culprit.replace("(", r"\(").replace(".", r"\.")):
        get("ik-map").resolve(override)


@pytest.mark.parametrize(
    "call, culprit",
    [
        (lambda: predict("ur5", 1.0, [-1.0], np.zeros((1, 7)), 10, 1e-3), "arm='ur5'"),
        (lambda: predict("panda", -1.0, [-1.0], np.zeros((1, 7)), 10, 1e-3), "mismatch=-1.0"),
        (lambda: predict("panda", 1.0, [0.0], np.zeros((1, 7)), 10, 1e-3), "A="),
        (lambda: predict("panda", 1.0, [-1.0], np.zeros((1, 8)), 10, 1e-3), "q_targets"),
        (lambda: predict("panda", 1.0, [-1.0], np.zeros((1, 7)), -1, 1e-3), "n_iter=-1"),
        (lambda: predict("panda", 1.0, [-1.0], np.zeros((1, 7)), 10, math.nan), "tol=nan"),
        (lambda: ik_map_solve({"solver": "lm"}), "solver='lm'"),
        (lambda: ik_map_solve({"arm": "ur5"}), "arm='ur5'"),
        (lambda: ik_map_solve({"A_factor": -1.0}), "A_factor="),
        (lambda: ik_map_solve({"speed": 1.0}), "unknown parameter 'speed'"),
        (lambda: target_joints(np.zeros(7), 0, 0.0, 0), "spread=0.0"),
    ],
)
def test_bad_arguments_are_refused_naming_them(call, culprit):
    with pytest.raises(ValueError, match=culprit.replace("(", r"\(").replace(".", r"\.")):
        call()


class _NaN(dict):
    def __missing__(self, key):
        return math.nan


def test_claims_survive_every_run_diverging():
    """Every run diverged, every metric NaN: no exception, no warning, every claim unmeasured."""
    exp = get("ik-map")
    params = exp.defaults()
    runs = {n: RunResult(status="diverged", metrics=_NaN()) for n in exp.plan(params)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        claims = exp.claims(ExperimentResult(runs=runs), params)
    assert len(claims) == 7
    for c in claims:
        assert c["measured"] is None and c["holds"] is None, c
