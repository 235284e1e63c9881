"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

The host's thread settings of the command line (``rfjax._host``: one BLAS thread, a
larger XLA pool), made before any test starts JAX or loads LAPACK: with XLA's default
pool two batched LAPACK kernels can deadlock, and threaded BLAS is 10-20x slower here.
"""

from rfjax._host import configure_threads

configure_threads()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
