"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

OpenBLAS's own threads fight XLA's on a small CPU (LAPACK calls became 10-20x slower on
2 cores): one BLAS thread, set before anything loads it, unless the caller chose.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
