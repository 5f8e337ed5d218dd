"""banach — adaptive nonlinear control by fixed point transformations.

**Importing banach switches JAX to float64** (``jax_enable_x64``), process-wide, before any
array exists: control loops with Δt = 1e-3 and RFPT offsets K_c = 1e4 lose their meaning in
float32 (see docs/decisions.md, "float64 at import"). Call :func:`enable_x64` again if some
other code switched it off.

JAX itself is imported only when needed (so that ``banach list`` and ``banach run NAME --help``
start in a fraction of a second): when it is not imported yet, ``JAX_ENABLE_X64=1`` is put in
the environment, which JAX reads as it is imported; when it is, its config is updated at once.
"""

import os as _os
import sys as _sys

if "jax" in _sys.modules:
    _sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    _os.environ["JAX_ENABLE_X64"] = "1"


def enable_x64() -> None:
    """Switch JAX to float64 (idempotent). banach already does this at import."""
    import jax

    jax.config.update("jax_enable_x64", True)


__version__ = "0.1.0"
