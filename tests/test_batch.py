"""banach.batch: the sharded vmap equals ``jit(vmap)``, on one device and on two."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach.batch as batch


def _fn(a, tree):
    return {"s": jnp.sum(a * tree["w"]), "v": jnp.cumsum(a) * tree["c"]}


def _args(n):
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.normal(size=(n, 5))), {"w": jnp.asarray(rng.normal(size=(n, 5))),
                                                   "c": jnp.asarray(rng.normal(size=n))}


def test_one_device_is_the_plain_vmap():
    a, tree = _args(7)
    got = batch.sharded_vmap(_fn)(a, tree)
    want = jax.jit(jax.vmap(_fn))(a, tree)
    np.testing.assert_array_equal(got["s"], want["s"])
    np.testing.assert_array_equal(got["v"], want["v"])


def test_bad_input():
    a, tree = _args(4)
    with pytest.raises(ValueError, match="same leading batch size"):
        batch.sharded_vmap(_fn)(a[:3], tree)
    with pytest.raises(ValueError, match="n=0"):
        batch.use_cpu_cores(0)
    with pytest.raises(ValueError, match="n=True"):
        batch.use_cpu_cores(True)


def test_too_late_for_more_devices():
    jnp.zeros(1).block_until_ready()  # the backend exists
    assert batch.use_cpu_cores(1) == 1  # as many as there are: fine
    with pytest.raises(RuntimeError, match="before the first JAX operation"):
        batch.use_cpu_cores(jax.local_device_count() + 1)


def test_two_devices_split_the_batch_and_agree():
    """In a fresh interpreter: two CPU devices, an odd batch (padded), each half on its own
    device, equal to the unsharded ``jit(vmap)`` bit for bit (the same computation per element)."""
    code = textwrap.dedent("""
        import numpy as np, jax, jax.numpy as jnp
        import banach.batch as batch
        assert batch.use_cpu_cores(2) == 2 and jax.local_device_count() == 2
        def fn(a, c):
            return jnp.sum(jnp.sin(a) * c), jnp.cumsum(a) * c
        a = jnp.asarray(np.random.default_rng(1).normal(size=(9, 6)))
        c = jnp.linspace(-1.0, 1.0, 9)
        s, v = batch.sharded_vmap(fn)(a, c)
        s0, v0 = jax.jit(jax.vmap(fn))(a, c)
        assert s.shape == (9,) and v.shape == (9, 6)
        np.testing.assert_array_equal(np.asarray(s), np.asarray(s0))
        np.testing.assert_array_equal(np.asarray(v), np.asarray(v0))
        out = batch.sharded_vmap(lambda x: x + 1.0)(jnp.zeros((10, 2)))
        assert len(out.sharding.device_set) == 2, out.sharding
        print("ok")
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
