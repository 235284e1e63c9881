"""Tests run in float64, as rfjax requires; switched on here, never inside the library.

The host's thread settings of the command line (``rfjax._host``: one BLAS thread, a
larger XLA pool), made before any test starts JAX or loads LAPACK: with XLA's default
pool two batched LAPACK kernels can deadlock, and threaded BLAS is 10-20x slower here.
"""

from rfjax._host import configure_threads

configure_threads()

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
    """A persistent compilation cache shared by a module's sweeps in this process and the subprocesses they start."""
    path = tmp_path_factory.mktemp("jax-cache")
    previous = jax.config.jax_compilation_cache_dir
    yield str(path)
    jax.config.update("jax_compilation_cache_dir", previous)
    compilation_cache.reset_cache()
