"""Thread settings of the host process, made before the JAX backend and LAPACK start (DESIGN §6).

- ``OPENBLAS_NUM_THREADS=1``. The LAPACK that XLA calls on CPU is scipy's OpenBLAS,
  read when it loads, at the first LAPACK call. Its own threads fight XLA's for the
  cores: threaded, sweeps ran 35x slower and the paper's SVDs 10-20x slower on 2 cores.
- ``PJRT_NPROC`` = max(8, cores), read when the backend starts. jaxlib's batched LAPACK
  kernels split a batch over XLA's CPU pool and block their own pool thread until the
  pieces are done. With the default pool (one thread per core), two such kernels at
  once, on two devices or as two independent operations of one program, wait on each
  other for ever. A few spare threads prevent it.

Either is left alone when the caller has set it.
"""

from __future__ import annotations

import os


def configure_threads() -> None:
    """Set the two variables above unless already set; effective only before the first JAX computation."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("PJRT_NPROC", str(max(8, os.cpu_count() or 1)))
