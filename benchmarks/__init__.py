"""Benchmarks of banach: speed against reference implementations, at equal accuracy.

Run ``python -m benchmarks`` (a table) or ``python -m benchmarks --json``; see
``docs/performance.md`` for the measured numbers and how to read them.

Every benchmark excludes compile time (each function is called once before it is timed), calls
``jax.block_until_ready`` on what it times, and reports the *ratio* of a reference run in the
same process (reference time / banach time: above 1 means banach is faster), with the reference
and banach timed alternately so that load on a shared machine affects both alike.

OpenBLAS is limited to one thread here (before numpy is imported): on a 2-vCPU machine its
threads spin against XLA's and the LAPACK calls of SciPy's SLSQP became 30x slower (measured,
see docs/performance.md). Set ``OPENBLAS_NUM_THREADS`` yourself to override.
"""

import os as _os

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
