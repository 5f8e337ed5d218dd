"""Joint limits in the IK solvers (``limits="clip"``) and random restarts for global solves."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.kinematics import SerialChain, ik, panda
from banach.kinematics.robots import PANDA_READY
from banach.solve import Result


def planar(q):
    """The 2-link planar arm, L1 = L2 = 1: the position of the tip."""
    return jnp.array([jnp.cos(q[0]) + jnp.cos(q[0] + q[1]), jnp.sin(q[0]) + jnp.sin(q[0] + q[1])])


def planar_jac(q):
    return jax.jacfwd(planar)(q)


LO, UP = np.array([-np.pi, 0.2]), np.array([np.pi, 1.0])


def solvers(limits):
    return {
        "pinv": ik.PseudoInverse(limits=limits),
        "dls": ik.DampedLeastSquares(damping=1e-3, limits=limits),
        "lm": ik.LevenbergMarquardt(limits=limits),
        "fpt-jt": ik.FPTJacobianTranspose(A=-0.3, limits=limits, tol=1e-8),
    }


@pytest.fixture(scope="module")
def chain():
    return panda()


def _inside(q, lo, up):
    return bool(np.all((np.asarray(q) >= lo) & (np.asarray(q) <= up)))


@pytest.mark.parametrize("name", ["pinv", "dls", "lm", "fpt-jt"])
def test_every_iterate_within_the_limits_and_a_target_near_a_limit_is_solved(name):
    # target: the elbow-up pose q* = (0.4, 0.99), its q2 just below the upper limit 1.0; its
    # mirror image (elbow down, q2 = -0.99) is outside the limits. From q0 = (1.2, -0.6) (outside
    # too) the unconstrained iteration goes to the mirror image; the clipped iterates stay in the
    # box, and LM and FPT-Jt (descent steps) reach q*. The undamped projected steps of pinv and
    # DLS are no descent steps far from q*: they stall at a corner of the box from there, and
    # reach q* from a start in the box on its side (q0 = (0.6, 0.5)).
    kin = ik.Functions(planar, planar_jac, lower=LO, upper=UP)
    q_star = np.array([0.4, 0.99])
    x = planar(jnp.asarray(q_star))
    q0 = jnp.array([1.2, -0.6])
    n_final = 3000 if name == "fpt-jt" else 60
    free, clip = solvers("none")[name], solvers("clip")[name]
    q_free, rep_free = free.solve(kin, q0, x, n_final)
    assert float(rep_free.residual) < 1e-6 and not _inside(q_free, LO, UP)  # the mirror image
    for k in list(range(12)) + [n_final]:  # the iterates q_k, n_iter as data (one compile)
        q, rep = clip.solve(kin, q0, x, k)
        assert _inside(q, LO, UP), (k, q)
    if name in ("pinv", "dls"):
        assert int(rep.status) == Result.MAX_ITER
        q, rep = clip.solve(kin, jnp.array([0.6, 0.5]), x, n_final)
    assert int(rep.status) == Result.CONVERGED
    np.testing.assert_allclose(q, q_star, atol=1e-6)


def test_lm_clip_solves_a_panda_pose_with_a_joint_near_its_limit(chain):
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    q_star = np.array(
        [0.3, 0.4, -0.2, up[3] - 2e-3, 0.3, 1.6, 0.5]
    )  # joint 4 (elbow) 2 mrad from its limit
    x = chain.output(jnp.asarray(q_star))
    kin = ik.ChainKinematics(chain)
    solver = ik.LevenbergMarquardt(limits="clip")
    # a start whose unconstrained solve overshoots the elbow limit
    q0 = jnp.asarray(q_star + np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]))
    assert not _inside(q0, lo, up)
    q, rep = solver.solve(kin, q0, x, 100)
    assert int(rep.status) == Result.CONVERGED and _inside(q, lo, up)
    assert float(rep.pos_err) < 1e-9 and float(rep.ori_err) < 1e-9
    # the trajectory driver keeps the limits too (a path pushing joint 4 through its limit)
    path = np.array(
        [q_star + np.array([0, 0, 0, d, 0, 0, 0]) for d in np.linspace(-0.05, 0.05, 11)]
    )
    qs, _ = solver.track(kin, q_star, jax.vmap(chain.output)(jnp.asarray(path)), 50)
    assert _inside(qs, lo, up)
    assert not _inside(
        ik.LevenbergMarquardt().track(kin, q_star, jax.vmap(chain.output)(jnp.asarray(path)), 50)[
            0
        ],
        lo,
        up,
    )


def fpt_solvers(limits):
    """The adaptive and the Jacobian-free σ solver (the σ solver's default A = −3, unsmoothed:
    a free pose solve)."""
    return {
        "adaptive": ik.AdaptiveAbstractRotation(A=-0.3, limits=limits, tol=1e-8),
        "sigma": ik.SigmaJacobianFree(smoothing=None, limits=limits, tol=1e-8),
    }


@pytest.mark.parametrize("name", ["adaptive", "sigma"])
def test_fpt_solvers_keep_every_iterate_within_the_limits(name):
    # the target and start of the test above: unconstrained, both solvers leave the box for the
    # mirror image (elbow down); clipped, every iterate stays in it and they reach q*
    kin = ik.Functions(planar, planar_jac, lower=LO, upper=UP)
    q_star = np.array([0.4, 0.99])
    x = planar(jnp.asarray(q_star))
    q0 = jnp.array([1.2, -0.6])
    free, clip = fpt_solvers("none")[name], fpt_solvers("clip")[name]
    q_free, rep_free = free.solve(kin, q0, x, 3000)
    assert float(rep_free.residual) < 1e-7 and not _inside(q_free, LO, UP)
    for k in list(range(12)) + [3000]:
        q, rep = clip.solve(kin, q0, x, k)
        assert _inside(q, LO, UP), (k, q)
    assert int(rep.status) == Result.CONVERGED
    np.testing.assert_allclose(q, q_star, atol=1e-6)


def test_sigma_tracking_with_smoothing_stays_within_the_limits():
    # per-point smoothing moves each joint between the previous point and the clipped end
    # point, so the smoothed trajectory stays in the box as well
    kin = ik.Functions(planar, planar_jac, lower=LO, upper=UP)
    path = jax.vmap(planar)(jnp.stack([jnp.full(150, 0.4), jnp.linspace(0.7, 1.3, 150)], axis=1))
    q0 = jnp.array([0.4, 0.7])
    qs, _ = ik.SigmaJacobianFree(limits="clip").track(kin, q0, path, 50)
    assert _inside(qs, LO, UP)
    assert float(np.max(np.asarray(qs)[:, 1])) > 0.99  # it went up to the limit
    free, _ = ik.SigmaJacobianFree().track(kin, q0, path, 50)
    assert not _inside(free, LO, UP)


@pytest.mark.parametrize("name", ["adaptive", "sigma"])
def test_fpt_clip_with_infinite_bounds_is_the_unconstrained_solver(name):
    kin = ik.Functions(planar, planar_jac, lower=np.full(2, -np.inf), upper=np.full(2, np.inf))
    x = planar(jnp.array([0.4, 0.99]))
    q0 = jnp.array([1.2, -0.6])
    q_free, _ = fpt_solvers("none")[name].solve(kin, q0, x, 7)
    q_clip, _ = fpt_solvers("clip")[name].solve(kin, q0, x, 7)
    np.testing.assert_array_equal(q_clip, q_free)


@pytest.mark.parametrize("name", ["adaptive", "sigma"])
def test_fpt_clip_without_bounds_is_a_clear_error(name):
    solver = fpt_solvers("clip")[name]
    with pytest.raises(ValueError, match=f"{type(solver).__name__}: limits='clip' needs joint"):
        solver.solve(ik.Functions(planar, planar_jac), jnp.zeros(2), planar(jnp.ones(2)), 5)
    with pytest.raises(ValueError, match="limits='box': must be one of 'none', 'clip'"):
        type(solver)(limits="box")


@pytest.mark.parametrize("name", ["pinv", "dls", "lm", "fpt-jt"])
def test_clip_with_infinite_bounds_is_the_unconstrained_solver(name):
    kin = ik.Functions(planar, planar_jac, lower=np.full(2, -np.inf), upper=np.full(2, np.inf))
    x = planar(jnp.array([0.4, 0.99]))
    q0 = jnp.array([1.2, -0.6])
    q_free, _ = solvers("none")[name].solve(kin, q0, x, 7)
    q_clip, _ = solvers("clip")[name].solve(kin, q0, x, 7)
    # LM's predicted decrease is written another way with limits: equal to round-off
    np.testing.assert_allclose(q_clip, q_free, rtol=0, atol=1e-12)


def test_bad_bounds_and_options_are_clear_errors():
    with pytest.raises(ValueError, match=r"Functions: joint 1 has limits lower=2\.0, upper=1\.0"):
        ik.Functions(planar, planar_jac, lower=[0.0, 2.0], upper=[1.0, 1.0])
    with pytest.raises(ValueError, match=r"Functions: joint 0 has limits lower=nan"):
        ik.Functions(planar, planar_jac, lower=[np.nan, 0.0], upper=[1.0, 1.0])
    with pytest.raises(ValueError, match="give both joint limits or neither"):
        ik.Functions(planar, planar_jac, lower=[0.0, 0.0])
    with pytest.raises(ValueError, match="two 1-D arrays"):
        ik.Functions(planar, planar_jac, lower=[0.0, 0.0], upper=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"SerialChain: joint 'elbow' \(index 1\) has limits"):
        SerialChain(
            np.eye(3)[:2],
            np.zeros((2, 3)),
            lower=[0.0, 1.0],
            upper=[1.0, 0.5],
            joint_names=("shoulder", "elbow"),
        )
    with pytest.raises(
        ValueError, match=r"LevenbergMarquardt: limits='box': must be one of 'none', 'clip'"
    ):
        ik.LevenbergMarquardt(limits="box")
    x = planar(jnp.array([0.4, 0.99]))
    with pytest.raises(ValueError, match="DampedLeastSquares: limits='clip' needs joint limits"):
        ik.DampedLeastSquares(limits="clip").solve(
            ik.Functions(planar, planar_jac), jnp.zeros(2), x, 5
        )
    with pytest.raises(ValueError, match=r"lower bounds have shape \(3,\): must be \(2,\)"):
        ik.LevenbergMarquardt(limits="clip").solve(
            ik.Functions(planar, planar_jac, lower=np.zeros(3), upper=np.ones(3)),
            jnp.zeros(2),
            x,
            5,
        )

    @jax.jit
    def traced(lo):
        return ik.Functions(planar, planar_jac, lower=lo, upper=jnp.ones(2)).lower

    with pytest.raises(Exception, match="lower <= upper"):
        jax.block_until_ready(traced(jnp.array([0.0, 2.0])))


def _random_targets(chain, n, seed):
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    q = np.random.default_rng(seed).uniform(lo, up, (n, lo.size))
    return jax.vmap(chain.output)(jnp.asarray(q))


def test_restarts_find_what_the_plain_solve_misses_and_are_deterministic(chain):
    kin = ik.ChainKinematics(chain)
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    solver = ik.LevenbergMarquardt(tol=1e-9, limits="clip")
    xs = _random_targets(chain, 24, seed=3)
    plain = jax.vmap(lambda x: solver.solve(kin, PANDA_READY, x, 30)[1])(xs)
    missed = np.nonzero(np.asarray(plain.status) != Result.CONVERGED)[0]
    assert missed.size >= 2  # the ready pose is a bad start for some of them
    key = jax.random.key(7)
    for i in missed[:3]:
        q, rep, info = ik.solve_with_restarts(solver, kin, xs[i], key, 32, 30, q0=PANDA_READY)
        assert (
            bool(info.success)
            and int(info.restarts) >= 2
            and int(info.restarts) == int(info.index) + 1
        )
        assert _inside(q, lo, up) and float(rep.pos_err) < 1e-9 and float(rep.ori_err) < 1e-9
        np.testing.assert_array_equal(q, rep.q)
        q2, _, info2 = ik.solve_with_restarts(solver, kin, xs[i], key, 32, 30, q0=PANDA_READY)
        np.testing.assert_array_equal(q2, q)
        assert int(info2.index) == int(info.index)
        # the chosen start is the first that succeeds: the starts before it fail
        starts = ik.random_starts(kin, key, 32, q0=PANDA_READY)
        for k in range(int(info.index)):
            _, r = solver.solve(kin, starts[k], xs[i], 30)
            assert int(r.status) != Result.CONVERGED or not _inside(r.q, lo, up)


def test_batch_with_restarts_is_the_single_solve_per_target(chain):
    kin = ik.ChainKinematics(chain)
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    solver = ik.LevenbergMarquardt(tol=1e-9, limits="clip")
    xs = _random_targets(chain, 10, seed=4)
    key = jax.random.key(11)
    q, rep, info = ik.solve_batch_with_restarts(solver, kin, xs, key, 16, 25)
    assert q.shape == (10, 7) and rep.residual.shape == (10,)
    assert np.all(np.asarray(info.success)) and _inside(q, lo, up)
    assert np.all(np.asarray(rep.pos_err) < 1e-8)
    for i in range(10):
        qi, _, ii = ik.solve_with_restarts(solver, kin, xs[i], jax.random.fold_in(key, i), 16, 25)
        assert int(ii.index) == int(info.index[i]) and int(ii.restarts) == int(info.restarts[i])
        np.testing.assert_allclose(qi, q[i], rtol=0, atol=1e-9)
    # deterministic
    q2, _, info2 = ik.solve_batch_with_restarts(solver, kin, xs, key, 16, 25)
    np.testing.assert_array_equal(q2, q)
    np.testing.assert_array_equal(info2.restarts, info.restarts)
    # out of starts: a target no start reaches (too far) ends unsolved after every start, with
    # the best start within the limits
    far = xs[:2].at[:, 9:].set(5.0)
    qf, repf, infof = ik.solve_batch_with_restarts(solver, kin, far, key, 3, 10)
    assert not np.any(np.asarray(infof.success)) and np.all(np.asarray(infof.restarts) == 3)
    assert _inside(qf, lo, up)
    for i in range(2):
        res = [
            float(solver.solve(kin, s, far[i], 10)[1].residual)
            for s in ik.random_starts(kin, jax.random.fold_in(key, i), 3)
        ]
        assert int(infof.index[i]) == int(np.argmin(res))


@pytest.mark.parametrize("q0", [None, PANDA_READY])
def test_batch_with_restarts_on_lanes_is_the_single_solve_per_target(chain, monkeypatch, q0):
    # few lanes and a small round, so that the lanes take targets from the queue, are compacted
    # and hand the last targets to the rounds of several starts each
    from banach.kinematics.ik import restarts

    monkeypatch.setattr(restarts, "LANES", 8)
    monkeypatch.setattr(restarts, "MIN_ROUND", 4)
    kin = ik.ChainKinematics(chain)
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    solver = ik.LevenbergMarquardt(tol=1e-9, limits="clip")
    xs = _random_targets(chain, 24, seed=5).at[:2, 9:].set(5.0)  # two out of reach
    key = jax.random.key(3)
    q, rep, info = ik.solve_batch_with_restarts(solver, kin, xs, key, 12, 20, q0=q0)
    assert _inside(q, lo, up) and not np.any(np.asarray(info.success[:2]))
    assert np.mean(np.asarray(info.success[2:])) > 0.5
    for i in range(24):
        qi, ri, ii = ik.solve_with_restarts(
            solver, kin, xs[i], jax.random.fold_in(key, i), 12, 20, q0=q0
        )
        assert int(ii.index) == int(info.index[i]) and int(ii.restarts) == int(info.restarts[i])
        assert bool(ii.success) == bool(info.success[i])
        assert int(ri.iterations) == int(rep.iterations[i])
        assert int(ri.status) == int(rep.status[i])
        np.testing.assert_allclose(qi, q[i], rtol=0, atol=1e-6)
        np.testing.assert_allclose(ri.residual, rep.residual[i], rtol=1e-6, atol=1e-12)


def test_restart_arguments_are_checked(chain):
    kin = ik.ChainKinematics(chain)
    solver = ik.LevenbergMarquardt(limits="clip")
    x = _random_targets(chain, 1, 0)[0]
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="n_restarts=0: must be an integer >= 1"):
        ik.solve_with_restarts(solver, kin, x, key, 0, 10)
    with pytest.raises(ValueError, match="key has dtype float64"):
        ik.solve_with_restarts(solver, kin, x, jnp.zeros(2), 4, 10)
    with pytest.raises(TypeError, match="solver=<str>: must be an IK solver"):
        ik.solve_with_restarts("lm", kin, x, key, 4, 10)
    with pytest.raises(ValueError, match="has no joint limits to draw starts from"):
        ik.solve_with_restarts(
            ik.LevenbergMarquardt(), ik.Functions(planar, planar_jac), x[:2], key, 4, 10
        )
    free = ik.Functions(planar, planar_jac, lower=[-1.0, -np.inf], upper=[1.0, 1.0])
    with pytest.raises(
        ValueError, match="joint 1 has limits lower=-inf, upper=1.0: random starts need finite"
    ):
        ik.solve_batch_with_restarts(solver, free, x[None, :2], key, 4, 10)
    with pytest.raises(ValueError, match=r"x_targets has shape \(12,\): must have shape \(B, m\)"):
        ik.solve_batch_with_restarts(solver, kin, x, key, 4, 10)
    with pytest.raises(ValueError, match=r"q0 has shape \(3,\): must be \(7,\)"):
        ik.solve_with_restarts(solver, kin, x, key, 4, 10, q0=np.zeros(3))
    with pytest.raises(ValueError, match="n_iter=-1"):
        ik.solve_batch_with_restarts(solver, kin, x[None], key, 4, -1)
    starts = ik.random_starts(kin, key, 500)
    lo, up = np.asarray(chain.lower), np.asarray(chain.upper)
    assert _inside(starts, lo, up)
    # uniform: every joint's starts spread over its range
    frac = (np.asarray(starts) - lo) / (up - lo)
    assert np.all(np.abs(frac.mean(axis=0) - 0.5) < 0.05) and np.all(frac.min(axis=0) < 0.02)
