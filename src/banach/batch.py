"""Batches over every CPU core: ``vmap`` with the batch axis split across JAX's local devices.

XLA:CPU runs one computation on one core (PERFORMANCE-NOTES: a ``vmap`` over 1000 horizons keeps
the second core idle). With several CPU devices (:func:`use_cpu_cores`, called before JAX's
first operation) :func:`sharded_vmap` splits the leading batch axis evenly over them, so each core
runs its share of the batch; the results are those of ``jax.jit(jax.vmap(fn))`` (the same
compiled computation on each slice, tested bit for bit), which is what it is on one device.

Example:
    >>> import banach, banach.batch as batch            # doctest: +SKIP
    >>> batch.use_cpu_cores()                           # first thing, before any array exists
    >>> solve_all = batch.sharded_vmap(lambda ctx, z0: solver.solve(problem, ctx, z0))
    >>> z, report = solve_all(contexts, starts)         # contexts, starts: leading axis = batch
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["sharded_vmap", "use_cpu_cores"]


def use_cpu_cores(n: int | None = None) -> int:
    """Give JAX ``n`` CPU devices (default: one per core, ``os.cpu_count()``); returns ``n``.

    Must run before JAX's first operation (JAX fixes its devices when it creates the backend);
    later it raises ``RuntimeError`` unless that many devices exist already. Single-device
    computations are unaffected: they run on device 0 as before.
    """
    if n is None:
        n = os.cpu_count() or 1
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"use_cpu_cores: n={n!r} must be a positive integer")
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError as err:
        if jax.local_device_count() >= n:
            return int(n)
        raise RuntimeError(f"use_cpu_cores({n}): JAX already runs with {jax.local_device_count()} "
                           "device(s); call it before the first JAX operation (right after "
                           "`import banach`)") from err
    return int(n)


def sharded_vmap(fn: Callable, devices=None) -> Callable:
    """``jax.jit(jax.vmap(fn))`` with the leading axis of every argument split over ``devices``
    (default ``jax.local_devices()``).

    A batch whose size is not a multiple of the device count is padded with copies of its last
    element, which are dropped from the result. Every argument must be a pytree of arrays with
    the same leading (batch) size; ``fn``'s other inputs go in its closure.
    """
    mapped = jax.jit(jax.vmap(fn))

    def run(*args):
        leaves = jax.tree_util.tree_leaves(args)
        sizes = {np.shape(a)[0] if np.ndim(a) else None for a in leaves}
        if len(sizes) != 1 or None in sizes:
            raise ValueError("sharded_vmap: every argument leaf needs the same leading batch size, "
                             f"got {sorted(map(str, sizes))}")
        (size,) = sizes
        devs = list(jax.local_devices() if devices is None else devices)
        if len(devs) == 1 or size == 0:
            return mapped(*args)
        pad = -size % len(devs)
        if pad:
            args = jax.tree_util.tree_map(
                lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), args)
        sharding = NamedSharding(Mesh(np.array(devs), ("batch",)), PartitionSpec("batch"))
        out = mapped(*jax.device_put(args, sharding))
        return jax.tree_util.tree_map(lambda a: a[:size], out) if pad else out

    return run
