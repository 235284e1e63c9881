"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

The tests run the build the command line runs: the host settings of ``rfjax._host`` (one
BLAS thread, a larger XLA pool, XLA's elemental emitter), made before any test starts JAX or
loads LAPACK. With XLA's default pool two batched LAPACK kernels can deadlock, and threaded
BLAS is 10-20x slower here.

The suite's time is mostly compilation of small-batch programs. Until 2026-12-25 it compiled
them without LLVM's optimisations and with XLA's fusion emitters, a build nobody else runs;
the shipped build takes about as long. The small sweep's step took 29.5-50.9 s of compiler CPU
time with it against 59.2-63.8 s with that one (runs of the same hours: the machine's speed
drifts by half), and the whole suite 751 s against 715 s run one after the other (274
tests; 569-838 s over that morning). Without LLVM's optimisations the elemental emitter
compiles faster (10.4 s; the suite in 341 s), but it rounds the same arithmetic differently
from one program to another, and three tests that compare two programs fail there (zero
noise against none, and a batch's kernels before its loop against inside it, bit for bit;
the regulator's errors in the sweep against learn_output_regulator's, 1e-3 apart). Set
XLA_FLAGS to test another build: subprocesses that tests start inherit it.
"""

import os

from rfjax._host import configure_host

configure_host()

import gc  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop each module's compiled programs after it: every XLA:CPU executable keeps memory
    maps, and the suite compiles thousands of shapes, enough to reach Linux's limit of
    65 530 maps per process (vm.max_map_count), where the next compilation aborts."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A persistent compilation cache for a module's sweeps in this process and the subprocesses they start.

    One directory for the whole run, every xdist worker included (their temporary folders
    share a parent): test_sweep and test_distributed compile the same small sweep's step.
    """
    root = tmp_path_factory.getbasetemp()
    path = (root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root) / "jax-cache"
    path.mkdir(exist_ok=True)
    previous = jax.config.jax_compilation_cache_dir
    yield str(path)
    jax.config.update("jax_compilation_cache_dir", previous)
    compilation_cache.reset_cache()
