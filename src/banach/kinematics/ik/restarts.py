"""Random restarts for global IK solves: :func:`solve_with_restarts` (one target, the restarts
in one batched call) and :func:`solve_batch_with_restarts` (many targets, each restarted only
while it is unsolved).

A local solver (Levenberg–Marquardt, ...) from one start converges to the solution of that
start's basin, or stalls (at a joint limit with ``limits="clip"``, at a singularity, at a local
minimum of ‖f(q) − x_target‖). Restarting from start configurations drawn uniformly in the joint
box [lower, upper] finds a solution within the limits with probability 1 − (1 − p)^R after R
starts when one start succeeds with probability p.

Start k of a target solved with the key ``key`` (:func:`random_starts`): q0 for k = 0 when q0 is
given, else ``jax.random.uniform(jax.random.fold_in(key, k), (n,), minval=lower,
maxval=upper)``. A solve *succeeds* when its status is :attr:`banach.solve.Result.CONVERGED`
(‖f(q) − x_target‖ ≤ the solver's ``tol``) and every joint of its q lies within the limits.
The chosen solve is the first start that succeeds, else the one of smallest residual among the
starts whose q lies within the limits, else (none does: possible only with ``limits="none"``)
the one of smallest residual. So the result is a deterministic function of the key.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._checks import show
from ...batch import batched
from ...solve import Result
from .base import AbstractIKSolver, _check_kinematics, as_count
from .kinematics import ChainKinematics
from .limits import within_limits

__all__ = ["RestartInfo", "random_starts", "solve_batch_with_restarts", "solve_with_restarts"]


class RestartInfo(eqx.Module):
    """How a solve with restarts ended (scalars for one target, arrays (B,) for a batch)."""

    success: jax.Array  # bool: the chosen solve converged within the joint limits
    index: jax.Array  # int: the start the chosen solve began from
    restarts: jax.Array  # int: starts used, index + 1 on success, all of them otherwise


def _box(where, kinematics):
    """The finite joint box (lower, upper) of ``kinematics``, as NumPy arrays, or ``ValueError``."""
    bounds = kinematics.bounds()
    if bounds is None:
        raise ValueError(
            f"{where}: {type(kinematics).__name__} has no joint limits to draw starts from "
            "(use ChainKinematics(chain) or Functions(f, jac, lower=..., upper=...))"
        )
    lo, up = (np.asarray(b, dtype=np.float64) for b in bounds)
    bad = np.nonzero(~(np.isfinite(lo) & np.isfinite(up)))[0]
    if bad.size:
        i = int(bad[0])
        names = kinematics.chain.joint_names if isinstance(kinematics, ChainKinematics) else None
        joint = f"joint {names[i]!r} (index {i})" if names else f"joint {i}"
        raise ValueError(
            f"{where}: {joint} has limits lower={show(lo[i])}, upper={show(up[i])}: random starts "
            "need "
            "finite limits on every joint"
        )
    return lo, up


def _key(where, key):
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"{where}: key has shape {key.shape}: must be one key (shape ())")
        return key
    if key.dtype != jnp.uint32 or key.shape != (2,):
        raise ValueError(
            f"{where}: key has dtype {key.dtype} and shape {key.shape}: must be a jax.random key "
            "(jax.random.key(seed) or jax.random.PRNGKey(seed))"
        )
    return key


def _count(where, name, n):
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"{where}: {name}={n!r}: must be an integer >= 1")
    return int(n)


def _start(key, k, lo, up):
    return jax.random.uniform(jax.random.fold_in(key, k), jnp.shape(lo), jnp.float64, lo, up)


def random_starts(kinematics, key, n_starts, q0=None):
    """The starts (n_starts, n) of a solve with restarts: row k is q0 for k = 0 when ``q0`` is
    given, else uniform in the joint box, ``jax.random.uniform(jax.random.fold_in(key, k), (n,),
    minval=lower, maxval=upper)``. Needs finite limits on every joint."""
    where = "random_starts"
    lo, up = _box(where, kinematics)
    key = _key(where, key)
    n_starts = _count(where, "n_starts", n_starts)
    starts = jax.vmap(lambda k: _start(key, k, lo, up))(jnp.arange(n_starts))
    if q0 is not None:
        q0 = jnp.asarray(q0, dtype=jnp.float64)
        if q0.shape != lo.shape:
            raise ValueError(
                f"{where}: q0 has shape {q0.shape}: must be ({lo.size},) (one value per joint)"
            )
        starts = starts.at[0].set(q0)
    return starts


def _check_solver(where, solver):
    if not isinstance(solver, AbstractIKSolver):
        raise TypeError(
            f"{where}: solver=<{type(solver).__name__}>: must be an IK solver "
            "(banach.kinematics.ik.LevenbergMarquardt(limits='clip'), ...)"
        )


def _success(kinematics, report):
    return (report.status == Result.CONVERGED) & within_limits(kinematics, report.q)


def _choose(kinematics, reports):
    """Index of the chosen solve among stacked reports (leading axis = starts)."""
    ok = _success(kinematics, reports)
    inside = within_limits(kinematics, reports.q)
    res = jnp.where(jnp.isfinite(reports.residual), reports.residual, jnp.inf)
    best = jnp.where(jnp.any(inside), jnp.argmin(jnp.where(inside, res, jnp.inf)), jnp.argmin(res))
    first = jnp.argmax(ok)
    return jnp.where(jnp.any(ok), first, best), jnp.any(ok)


def _solve_one(q0, x_target, solver, kinematics, n_iter, errors):
    return solver.solve(kinematics, q0, x_target, n_iter, errors)[1]


# one wrapper each (module level: its compiled calls are reused from call to call); the solver,
# the kinematics and the budget are shared arguments, traced where they are arrays
_OVER_STARTS = batched(_solve_one, in_axes=(0, None, None, None, None, None))
_OVER_TARGETS = batched(_solve_one, in_axes=(0, 0, None, None, None, None))


def solve_with_restarts(
    solver, kinematics, x_target, key, n_restarts, n_iter, *, q0=None, errors=None
):
    """Solve one pose from ``n_restarts`` starts (:func:`random_starts`), all in one batched call
    (:func:`banach.batch.batched` over the starts), and keep the first that converged within the
    joint limits (module docstring).

    ``solver``: any IK solver (with ``limits="clip"`` every start's iterates stay within the
    limits); ``kinematics``: with finite limits on every joint (``bounds()``); ``key``: a
    ``jax.random`` key; ``n_iter``: the budget of each start; ``q0``: the first start (optional;
    e.g. a warm start), the others random. Returns ``(q, report, info)``: the chosen joint values,
    its :class:`IKReport` and a :class:`RestartInfo` (``restarts``: the starts a sequential run
    would have used).
    """
    where = "solve_with_restarts"
    _check_solver(where, solver)
    _check_kinematics(where, kinematics)
    starts = random_starts(
        kinematics, _key(where, key), _count(where, "n_restarts", n_restarts), q0
    )
    n_iter = as_count(where, "n_iter", n_iter)
    x_target = jnp.asarray(x_target, dtype=jnp.float64)
    reports = _OVER_STARTS(starts, x_target, solver, kinematics, n_iter, errors)
    i, ok = _choose(kinematics, reports)
    report = jax.tree.map(lambda a: a[i], reports)
    return report.q, report, RestartInfo(ok, i, jnp.where(ok, i + 1, starts.shape[0]))


#: the smallest batch of a round of :func:`solve_batch_with_restarts`: when fewer targets are left,
#: each gets several consecutive starts in the round (fewer rounds, same result)
MIN_ROUND = 64


def _bucket(n):
    """The padded size of a round of n solves: the next power of two ≥ :data:`MIN_ROUND` (few
    compiled sizes)."""
    return 1 << max(0, int(max(n, MIN_ROUND) - 1).bit_length())


@jax.jit
def _item_starts(keys, ks, lo, up):
    return jax.vmap(lambda key, k: _start(key, k, lo, up))(keys, ks)


def solve_batch_with_restarts(
    solver, kinematics, x_targets, key, n_restarts, n_iter, *, q0=None, errors=None
):
    """Solve many poses ``x_targets`` (B, m) with restarts, each target restarted only while it
    is unsolved.

    Target i is solved with the key ``jax.random.fold_in(key, i)``: its result is the one of
    :func:`solve_with_restarts` ``(solver, kinematics, x_targets[i], fold_in(key, i), n_restarts,
    n_iter, q0=q0)`` (to the round-off of a different batch). Each round solves the unsolved
    targets from their next starts, in order, in one batched call (:func:`banach.batch.batched`,
    padded to a power of two): one start each while there are at least :data:`MIN_ROUND` of
    them, else ⌊MIN_ROUND / left⌋ consecutive starts each; a target is done at its first start
    that succeeds, or after ``n_restarts`` starts. Returns ``(q (B, n), report, info)``: the
    chosen solves' joint values, their :class:`IKReport` (arrays (B,)) and a
    :class:`RestartInfo` of arrays (B,).
    """
    where = "solve_batch_with_restarts"
    _check_solver(where, solver)
    _check_kinematics(where, kinematics)
    lo, up = _box(where, kinematics)
    key = _key(where, key)
    n_restarts = _count(where, "n_restarts", n_restarts)
    n_iter = as_count(where, "n_iter", n_iter)
    x_targets = jnp.asarray(x_targets, dtype=jnp.float64)
    if x_targets.ndim != 2 or x_targets.shape[0] < 1:
        raise ValueError(
            f"{where}: x_targets has shape {x_targets.shape}: must have shape (B, m), B >= 1"
        )
    if q0 is not None:
        q0 = jnp.asarray(q0, dtype=jnp.float64)
        if q0.shape != lo.shape:
            raise ValueError(
                f"{where}: q0 has shape {q0.shape}: must be ({lo.size},) (one value per joint)"
            )
    B = x_targets.shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(B))
    lo_j, up_j = jnp.asarray(lo), jnp.asarray(up)

    chosen = None  # IKReport of NumPy arrays (B,): the chosen solve so far
    done = np.zeros(B, bool)  # solved, or out of starts
    solved = np.zeros(B, bool)
    next_k = np.zeros(B, np.int64)  # the next start of each target
    index = np.zeros(B, np.int64)
    best_res = np.full(B, np.inf)
    best_inside = np.zeros(B, bool)
    while not done.all():
        todo = np.nonzero(~done)[0]
        per = max(1, MIN_ROUND // todo.size)
        ks = (
            next_k[todo, None] + np.arange(per)[None]
        )  # (targets, per): each target's starts, in order
        valid = ks < n_restarts
        # the items column by column: column c holds start next_k + c of the targets that have one
        item_t = np.broadcast_to(todo[:, None], ks.shape).T[valid.T]
        item_k = ks.T[valid.T]
        cols = np.repeat(np.arange(per), valid.sum(axis=0))
        size = item_t.size
        pad = _bucket(size) - size
        starts = _item_starts(
            keys[np.concatenate([item_t, np.full(pad, item_t[0])])],
            jnp.asarray(np.concatenate([item_k, np.full(pad, item_k[0])])),
            lo_j,
            up_j,
        )
        if q0 is not None:
            starts = jnp.where(
                jnp.asarray(np.concatenate([item_k, np.full(pad, item_k[0])]) == 0)[:, None],
                q0[None],
                starts,
            )
        rep = _OVER_TARGETS(
            starts,
            x_targets[np.concatenate([item_t, np.full(pad, item_t[0])])],
            solver,
            kinematics,
            n_iter,
            errors,
        )
        rep = jax.tree.map(lambda a: np.asarray(a)[:size], rep)
        if chosen is None:
            chosen = jax.tree.map(lambda a: np.zeros((B,) + a.shape[1:], a.dtype), rep)
        inside = np.all((rep.q >= lo) & (rep.q <= up), axis=-1)
        ok = (rep.status == int(Result.CONVERGED)) & inside
        res = np.where(np.isfinite(rep.residual), rep.residual, np.inf)
        # the rule of _choose, start by start in order (a column holds one start per target): a
        # success ends the target; else a start within the limits beats one outside, then the
        # smaller residual (the first on ties)
        for c in range(per):
            j = np.nonzero(cols == c)[0]
            t = item_t[j]
            better = ~solved[t] & (
                ok[j]
                | (inside[j] & ~best_inside[t])
                | ((inside[j] == best_inside[t]) & (res[j] < best_res[t]))
            )
            j, t = j[better], t[better]
            for dst, src in zip(jax.tree.leaves(chosen), jax.tree.leaves(rep)):
                dst[t] = src[j]
            index[t], best_res[t], best_inside[t] = item_k[j], res[j], inside[j]
            solved[t] = ok[j]
        next_k[todo] = np.minimum(next_k[todo] + per, n_restarts)
        done = solved | (next_k >= n_restarts)
    restarts = np.where(solved, index + 1, n_restarts)
    report = jax.tree.map(jnp.asarray, chosen)
    return (
        report.q,
        report,
        RestartInfo(jnp.asarray(solved), jnp.asarray(index), jnp.asarray(restarts)),
    )
