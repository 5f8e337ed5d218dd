"""banach — adaptive nonlinear control by fixed point transformations.

**Importing banach switches JAX to float64** (``jax_enable_x64``), process-wide, before any
array exists: control loops with Δt = 1e-3 and RFPT offsets K_c = 1e4 lose their meaning in
float32 (see docs/decisions.md, "float64 at import"). Call :func:`enable_x64` again if some
other code switched it off.
"""

import jax

jax.config.update("jax_enable_x64", True)


def enable_x64() -> None:
    """Switch JAX to float64 (idempotent). banach already does this at import."""
    jax.config.update("jax_enable_x64", True)


__version__ = "0.1.0"
