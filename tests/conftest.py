"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

The host settings of the command line (``rfjax._host``: one BLAS thread, a larger XLA pool,
XLA's elemental emitter), made before any test starts JAX or loads LAPACK: with XLA's default
pool two batched LAPACK kernels can deadlock, and threaded BLAS is 10-20x slower here.

The suite's time is mostly compilation of small-batch programs, and XLA compiles them here
without LLVM's optimisations (TEST_BUILD_FLAGS): the whole suite took 406 s against 885 s
with the shipped build's optimisations, run one after the other (2026-12-25, 274 tests). The
results move at roundoff: two programs that compute the same arithmetic may round it
differently, so tests that compare two programs ask for agreement to roundoff, not to the bit.
test_host.py holds the shipped build's answers to this build's. Set XLA_FLAGS with an
optimisation level to test another build: subprocesses that tests start inherit it.
"""

import os

from rfjax._host import configure_host

TEST_BUILD_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_BUILD_FLAGS}".strip()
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
