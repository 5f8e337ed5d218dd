"""banach switches JAX to float64 at import (STYLE item 9; docs/decisions.md "float64 at
import")."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import banach


def test_import_enables_x64_in_a_fresh_process():
    # A fresh interpreter: JAX starts in float32 and `import banach` alone switches it.
    code = (
        "import jax, jax.numpy as jnp\n"
        "before = bool(jax.config.jax_enable_x64)\n"
        "import banach\n"
        "print(before, bool(jax.config.jax_enable_x64), jnp.zeros(2).dtype, "
        "jnp.asarray(1.5).dtype)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={"JAX_PLATFORMS": "cpu", "PATH": ""},
    )
    assert proc.returncode == 0, proc.stderr
    before, after, zeros_dtype, scalar_dtype = proc.stdout.split()
    assert before == "False"
    assert after == "True"
    assert zeros_dtype == "float64"
    assert scalar_dtype == "float64"


def test_default_dtypes_are_64_bit():
    assert jax.config.jax_enable_x64
    assert jnp.zeros(3).dtype == jnp.float64
    assert jnp.arange(3).dtype == jnp.int64
    assert jnp.asarray(0.1).dtype == jnp.float64
    assert jnp.linspace(0.0, 1.0, 5).dtype == jnp.float64
    # float64 really holds: 1 + 1e-12 is distinguishable from 1 (not in float32)
    assert float(jnp.asarray(1.0) + 1e-12) != 1.0
    # a jitted function returns float64 as well
    assert jax.jit(lambda x: x * 2.0)(jnp.ones(2)).dtype == jnp.float64
    np.testing.assert_equal(
        np.asarray(jnp.asarray(1.0) + 1e-15) - 1.0, np.float64(1.0 + 1e-15) - 1.0
    )


def test_enable_x64_is_idempotent_and_restores():
    banach.enable_x64()
    banach.enable_x64()
    assert jax.config.jax_enable_x64
    assert jnp.ones(1).dtype == jnp.float64
    try:
        jax.config.update("jax_enable_x64", False)
        assert jnp.ones(1).dtype == jnp.float32
        banach.enable_x64()
        assert jax.config.jax_enable_x64
        assert jnp.ones(1).dtype == jnp.float64
    finally:
        jax.config.update("jax_enable_x64", True)
