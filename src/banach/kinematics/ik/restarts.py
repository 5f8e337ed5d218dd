"""Random restarts for global IK solves: :func:`solve_with_restarts` (one target, the restarts
in one batched call) and :func:`solve_batch_with_restarts` (many targets, each restarted only
while it is unsolved, on lanes that run one start after the other).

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
from ...solve import RUNNING, Result, _status
from .base import AbstractIKSolver, _check_kinematics, _errors, as_count
from .kinematics import ChainKinematics
from .limits import within_limits
from .problem import IKProblem, IKState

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


class _Lanes(eqx.Module):
    """The state of :func:`_lane_loop`. Per lane (leading axis W): its target ``t``, the current
    start ``k`` of that target (the next one to begin where ``waiting``), its start point
    ``ctx``, solver state and iterations, ``live`` (the lane holds an unfinished target) and the
    target's chosen solve so far (``best`` = ``(state, ctx, iterations, status)``, ``best_k``,
    ``best_res``, ``best_inside``, ``solved``). Per target (leading axis B): the chosen solve of
    the finished targets (``done_best``, ``done_k``, ``done_solved``); ``head``: the first target
    no lane has taken yet."""

    t: jax.Array
    k: jax.Array
    ctx: jax.Array
    state: IKState
    it: jax.Array
    live: jax.Array
    waiting: jax.Array
    best: tuple
    best_k: jax.Array
    best_res: jax.Array
    best_inside: jax.Array
    solved: jax.Array
    done_best: tuple
    done_k: jax.Array
    done_solved: jax.Array
    head: jax.Array


def _where(mask, a, b):
    """``a`` where ``mask`` (W,) else ``b``, lane by lane (pytrees with leading axis W)."""
    return jax.tree.map(
        lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b
    )


def _first_starts(keys, k, lo, up, q0):
    qs = jax.vmap(lambda key, k: _start(key, k, lo, up))(keys, k)
    return qs if q0 is None else jnp.where((k == 0)[:, None], q0[None], qs)


@eqx.filter_jit
def _new_lanes(solver, kinematics, errors, x_targets, keys, lo, up, q0, W):
    """W lanes on the targets 0, …, W − 1 (those below B), at their start 0."""
    B = x_targets.shape[0]
    t = jnp.minimum(jnp.arange(W), B - 1)
    k = jnp.zeros(W, t.dtype)
    qs = _first_starts(keys[t], k, lo, up, q0)
    solver.check(IKProblem(kinematics, x_targets[0], errors), qs[0])
    state = jax.vmap(lambda x, q: solver.init(IKProblem(kinematics, x, errors), q, q))(
        x_targets[t], qs
    )
    none = jnp.zeros(W, bool)
    best = (state, qs, k, jnp.full(W, Result.MAX_ITER, jnp.asarray(Result.MAX_ITER).dtype))
    done_best = jax.tree.map(lambda a: jnp.zeros((B,) + a.shape[1:], a.dtype), best)
    return _Lanes(
        t,
        k,
        qs,
        state,
        k,
        jnp.arange(W) < B,
        none,
        best,
        k,
        jnp.full(W, jnp.inf),
        none,
        none,
        done_best,
        jnp.zeros(B, t.dtype),
        jnp.zeros(B, bool),
        jnp.asarray(min(W, B), t.dtype),
    )


@eqx.filter_jit
def _lane_loop(
    solver, kinematics, errors, x_targets, keys, lo, up, q0, n_iter, n_restarts, lanes, stop
):
    """Run the lanes until every target has been taken and at most ``stop`` lanes are live.

    Every iteration first gives the waiting lanes their next start (only once at least 1/16 of
    the lanes wait, or none runs: one batched start-up for many), then ends the starts whose
    solver terminated or whose budget ``n_iter`` is spent (the rule of :func:`_choose`, start by
    start in order: a success ends the target, else a start within the limits beats one
    outside, then the smaller residual), hands each lane whose target ended the next target not
    yet taken (``head``), and takes one solver step on the lanes still running."""
    W = lanes.k.shape[0]
    B = x_targets.shape[0]

    def problems(t):
        return jax.vmap(lambda x: IKProblem(kinematics, x, errors))(x_targets[t])

    K = max(1, W // BEGIN)  # the most lanes begun at once

    def begin(c):
        # the first K waiting lanes (live lanes only wait), gathered: their starts and
        # ``solver.init`` cost K lanes, not W
        i = jnp.nonzero(c.waiting & c.live, size=K, fill_value=W)[0]
        j = jnp.minimum(i, W - 1)
        t, k = c.t[j], c.k[j]
        qs = _first_starts(keys[t], k, lo, up, q0)
        fresh = jax.vmap(lambda p, q: solver.init(p, q, q))(problems(t), qs)

        def put(a, b):
            return a.at[i].set(b, mode="drop")

        return eqx.tree_at(
            lambda c: (c.ctx, c.state, c.it, c.waiting),
            c,
            (
                put(c.ctx, qs),
                jax.tree.map(put, c.state, fresh),
                put(c.it, jnp.zeros_like(k)),
                put(c.waiting, jnp.zeros(K, bool)),
            ),
        )

    def body(c):
        n_wait = jnp.sum(c.live & c.waiting)
        n_run = jnp.sum(c.live & ~c.waiting)
        c = jax.lax.cond(
            (n_wait >= max(1, K // 2)) | ((n_run == 0) & (n_wait > 0)), begin, lambda c: c, c
        )
        ps = problems(c.t)
        running = c.live & ~c.waiting
        status = jax.vmap(lambda p, x, s, i: _status(solver, p, x, s, i, n_iter))(
            ps, c.ctx, c.state, c.it
        )
        fin = running & (status != RUNNING)
        inside = within_limits(kinematics, c.state.q)
        ok = fin & (status == Result.CONVERGED) & inside
        res = jnp.where(jnp.isfinite(c.state.residual), c.state.residual, jnp.inf)
        better = fin & (
            ok | (inside & ~c.best_inside) | ((inside == c.best_inside) & (res < c.best_res))
        )
        best = _where(better, (c.state, c.ctx, c.it, status), c.best)
        best_k = jnp.where(better, c.k, c.best_k)
        solved = c.solved | ok
        nxt = c.k + 1
        ended = fin & (ok | (nxt >= n_restarts))
        # the finished targets' chosen solves, then their lanes take the next targets
        dst = jnp.where(ended, c.t, B)
        done_best = jax.tree.map(lambda d, s: d.at[dst].set(s, mode="drop"), c.done_best, best)
        done_k = c.done_k.at[dst].set(best_k, mode="drop")
        done_solved = c.done_solved.at[dst].set(solved, mode="drop")
        new_t = c.head + jnp.cumsum(ended) - 1
        take = ended & (new_t < B)
        idle = ended & ~take
        step = running & ~fin
        new = jax.vmap(lambda p, x, s: solver.step(p, x, s))(ps, c.ctx, c.state)
        return _Lanes(
            t=jnp.where(take, new_t, c.t),
            k=jnp.where(take, 0, jnp.where(fin, nxt, c.k)),
            ctx=c.ctx,
            state=_where(step, new, c.state),
            it=c.it + step,
            live=(c.live & ~ended) | take,
            waiting=c.waiting | (fin & ~idle),
            best=best,
            best_k=best_k,
            best_res=jnp.where(take, jnp.inf, jnp.where(better, res, c.best_res)),
            best_inside=jnp.where(take, False, jnp.where(better, inside, c.best_inside)),
            solved=jnp.where(take, False, solved),
            done_best=done_best,
            done_k=done_k,
            done_solved=done_solved,
            head=jnp.minimum(c.head + jnp.sum(ended), B),
        )

    return jax.lax.while_loop(lambda c: (c.head < B) | (jnp.sum(c.live) > stop), body, lanes)


def _per_lane(c):
    """The per-lane fields of :class:`_Lanes`."""
    return (
        c.t,
        c.k,
        c.ctx,
        c.state,
        c.it,
        c.live,
        c.waiting,
        c.best,
        c.best_k,
        c.best_res,
        c.best_inside,
        c.solved,
    )


@jax.jit
def _compact(lanes, idx, n):
    """The lanes ``idx`` (the first ``n`` of them live, the others padding)."""
    lanes = eqx.tree_at(_per_lane, lanes, jax.tree.map(lambda a: a[idx], _per_lane(lanes)))
    return eqx.tree_at(lambda c: c.live, lanes, lanes.live & (jnp.arange(idx.shape[0]) < n))


@eqx.filter_jit
def _lane_reports(solver, kinematics, errors, x_t, best):
    state, ctx, it, status = best
    return jax.vmap(
        lambda x, s, q, i, r: solver.postprocess(
            IKProblem(kinematics, x, errors), q, s, i, r, None
        )[1]
    )(x_t, state, ctx, it, status)


#: the most lanes of :func:`solve_batch_with_restarts` on the device (fewer lanes: a shorter tail
#: once every target is taken; more: wider batched steps)
LANES = 128

#: the lanes of :func:`solve_batch_with_restarts` that begin a start together are at most a
#: 1/BEGIN of them (the start-up, a pose and Jacobian per lane, is computed for those only)
BEGIN = 16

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
    n_iter, q0=q0)`` (to the round-off of a different batch); a target is done at its first
    start that succeeds, or after ``n_restarts`` starts.

    The schedule (it changes the time, not the result): while at least :data:`MIN_ROUND`
    targets are left, the solves run on at most :data:`LANES` lanes inside one compiled loop:
    each lane takes one solver step per iteration, begins its target's
    next start when one fails and the next target not yet taken when its target is done, so a
    start never waits for the slowest start of a batch; once every target is taken, the lanes
    still running are compacted (to a power of two) each time half of them are done. The last
    targets are solved in rounds, each in one batched call (:func:`banach.batch.batched`, padded
    to a power of two), of ⌊MIN_ROUND / left⌋ consecutive starts each. Returns ``(q (B, n),
    report, info)``: the chosen solves' joint values, their :class:`IKReport` (arrays (B,)) and a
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
    solved = np.zeros(B, bool)
    next_k = np.zeros(B, np.int64)  # the next start of each target
    index = np.zeros(B, np.int64)
    best_res = np.full(B, np.inf)
    best_inside = np.zeros(B, bool)
    if B >= MIN_ROUND:
        # while many targets are left: lanes on the device, each running one target's starts
        # one after the other and then taking the next target not yet taken, so that no start
        # waits for the slowest of a round; once every target is taken, the lanes are compacted
        # each time half of them are finished
        errs = _errors(where, errors)
        W = min(_bucket(B), LANES)
        lanes = _new_lanes(solver, kinematics, errs, x_targets, keys, lo_j, up_j, q0, W)
        while True:
            lanes = _lane_loop(
                solver,
                kinematics,
                errs,
                x_targets,
                keys,
                lo_j,
                up_j,
                q0,
                n_iter,
                np.int64(n_restarts),
                lanes,
                np.int64(W // 2),
            )
            left = np.nonzero(np.asarray(lanes.live))[0]
            if left.size < MIN_ROUND:
                break
            W = _bucket(left.size)
            lanes = _compact(
                lanes, np.concatenate([left, np.full(W - left.size, left[0])]), left.size
            )
        rep = jax.tree.map(
            np.asarray, _lane_reports(solver, kinematics, errs, x_targets, lanes.done_best)
        )
        chosen = jax.tree.map(np.array, rep)
        solved[:] = np.asarray(lanes.done_solved)
        index[:] = np.asarray(lanes.done_k)
        next_k[:] = n_restarts
        # the targets left resume at their current start (begun anew in the rounds below); their
        # best so far reported on a padded batch (one compiled size)
        t = np.asarray(lanes.t)[left]
        pad = np.concatenate([left, np.full(MIN_ROUND - left.size, left[0] if left.size else 0)])
        rep = _lane_reports(
            solver,
            kinematics,
            errs,
            x_targets[np.asarray(lanes.t)[pad]],
            jax.tree.map(lambda a: a[pad], lanes.best),
        )
        for dst, src in zip(jax.tree.leaves(chosen), jax.tree.leaves(rep)):
            dst[t] = np.asarray(src)[: left.size]
        solved[t] = False
        index[t] = np.asarray(lanes.best_k)[left]
        best_res[t] = np.asarray(lanes.best_res)[left]
        best_inside[t] = np.asarray(lanes.best_inside)[left]
        next_k[t] = np.asarray(lanes.k)[left]
    done = solved | (next_k >= n_restarts)  # solved, or out of starts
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
