"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

The host settings of the command line (``rfjax._host``: one BLAS thread, a larger XLA
pool), made before any test starts JAX or loads LAPACK: with XLA's default pool two
batched LAPACK kernels can deadlock, and threaded BLAS is 10-20x slower here.

XLA compiles the tests' programs without LLVM's optimisations: the suite's time is mostly
compilation of small-batch programs (22 of 27 s in a group of the verdict family), which
this halves (level 0: 11.7 s; with the expensive passes off too: 10.2 s); the results
change at roundoff only (a small sweep: every column within 2e-10 relative of the optimised
build, the gain errors of order 1e-9 themselves). At that level they keep XLA's fusion
emitters, not the elemental emitter that rfjax._host chooses for the optimised build: there
the elemental emitter rounds the same arithmetic differently from program to program, and
tests that compare two programs see it (a zero noise against none, hoisted kernels against
kernels in the loop, the regulator's errors in the sweep against learn_output_regulator:
3.8e-9 against 2.8e-8). The optimised build with the elemental emitter keeps them (the
learner's and certificate's columns of the default study bit for bit those of the fusion
emitters). Subprocesses that tests start inherit the flags. Set XLA_FLAGS with another level
to test that one.
"""

import os

from rfjax._host import configure_host

flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in flags:
    flags += " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    if "xla_cpu_use_fusion_emitters" not in flags:
        flags += " --xla_cpu_use_fusion_emitters=true"
    os.environ["XLA_FLAGS"] = flags.strip()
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
