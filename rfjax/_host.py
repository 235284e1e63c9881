"""Settings of the host process, made before the JAX backend and LAPACK start (DESIGN §6).

- ``OPENBLAS_NUM_THREADS=1``. The LAPACK that XLA calls on CPU is scipy's OpenBLAS,
  read when it loads, at the first LAPACK call. Its own threads fight XLA's for the
  cores: threaded, sweeps ran 35x slower and the paper's SVDs 10-20x slower on 2 cores.
- ``PJRT_NPROC`` = max(8, cores), read when the backend starts. jaxlib's batched LAPACK
  kernels split a batch over XLA's CPU pool and block their own pool thread until the
  pieces are done. With the default pool (one thread per core), two such kernels at
  once, on two devices or as two independent operations of one program, wait on each
  other for ever. A few spare threads prevent it.
- ``--xla_cpu_use_fusion_emitters=false`` in ``XLA_FLAGS``, read when the backend starts:
  XLA:CPU compiles its loop fusions with the elemental emitter instead of the newer
  fusion emitters. rfjax's programs are thousands of small fusions, so compilation is
  what this changes: the default study's four programs compiled in 35 s instead of 46 s,
  with the process's peak memory (the compiler's) 676 MB instead of 1.58 GB, and computed
  no slower (81 against 84 s). Results move at roundoff at most: in the default study every
  learner and certificate column was bit for bit the same and the oracle's gains moved in
  their last digits; the benchmark's channel gains and ``rfjax paper``'s numbers moved at
  roundoff, every status and verdict the same (bench/README.md, "The compiler's emitter").
  The test suite uses this emitter without LLVM's optimisations (tests/conftest.py).

Each is left alone when the caller has set it.
"""

from __future__ import annotations

import os

FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"


def configure_host() -> None:
    """Make the settings above unless already made; effective only before the first JAX computation."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("PJRT_NPROC", str(max(8, os.cpu_count() or 1)))
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FUSION_EMITTERS_FLAG}".strip()


configure_threads = configure_host  # the name of earlier releases
