"""rfjax._host: the host settings are made only where the caller has not made them; the build they make learns what
the suite's does."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
from sweep_cli import CHILD_PYTHONPATH

import rfjax
from rfjax import Status
from rfjax._host import FUSION_EMITTERS_FLAG, configure_host, configure_threads


def test_the_settings_are_made_where_unset(monkeypatch):
    for name in ("OPENBLAS_NUM_THREADS", "PJRT_NPROC", "XLA_FLAGS"):
        monkeypatch.delenv(name, raising=False)
    configure_host()
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert int(os.environ["PJRT_NPROC"]) >= 8
    assert os.environ["XLA_FLAGS"] == FUSION_EMITTERS_FLAG


def test_the_callers_flags_are_kept_and_their_emitter_choice_wins(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    configure_host()
    assert os.environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FUSION_EMITTERS_FLAG}"
    assert os.environ["OPENBLAS_NUM_THREADS"] == "3"
    configure_host()  # made once: a second call adds nothing
    assert os.environ["XLA_FLAGS"].count("xla_cpu_use_fusion_emitters") == 1
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    configure_threads()  # the former name does the same
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def learned_on_random_plants() -> dict:
    """Three random 4-state plants learned with measurement noise 0, 1e-6 and 1e-3, with the command line's
    host settings (in this process, already made): gains and verdicts."""
    configure_host()
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(5)
    n, m, count = 4, 2, 3
    A = rng.normal(size=(count, n, n)) / 2.0 - 1.5 * np.eye(n)
    B = rng.normal(size=(count, n, m))
    level = np.array([[0.0], [1e-6], [1e-3]])
    noise = rfjax.MeasurementNoise(level, level, level)
    result = rfjax.learn_lqr(A, B, np.eye(n), np.eye(m), 0.2, key=jax.random.PRNGKey(4), measurement_noise=noise,
                             intervals=40, episodes=2)  # fmt: skip
    fields = {"K": result.K, "status": result.status, "rank": result.stats.rank, "cond": result.stats.cond}
    return {"XLA_FLAGS": os.environ["XLA_FLAGS"], **{k: np.asarray(v).tolist() for k, v in fields.items()}}


def test_the_shipped_build_learns_what_the_test_build_learns():
    # The suite compiles without LLVM's optimisations (conftest.TEST_BUILD_FLAGS); users run the
    # optimised build. The same problems in a process with the shipped settings: the same verdicts,
    # the gains and condition numbers to roundoff.
    code = "import json, sys, test_host; json.dump(test_host.learned_on_random_plants(), sys.stdout)"
    env = {**os.environ, "XLA_FLAGS": "", "PYTHONPATH": CHILD_PYTHONPATH}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    shipped, here = json.loads(done.stdout), learned_on_random_plants()
    # two builds: the shipped one there, the suite's (TEST_BUILD_FLAGS, or the caller's XLA_FLAGS) here
    assert shipped["XLA_FLAGS"] == FUSION_EMITTERS_FLAG and here["XLA_FLAGS"] != shipped["XLA_FLAGS"]
    assert shipped["status"] == here["status"] and shipped["rank"] == here["rank"]
    assert Status.CONVERGED in here["status"] and set(here["status"]) != {Status.CONVERGED}  # noise 0, 1e-6, 1e-3
    K, K_here = np.array(shipped["K"]), np.array(here["K"])
    assert np.max(np.linalg.norm(K - K_here, axis=(1, 2)) / np.linalg.norm(K_here, axis=(1, 2))) < 1e-10
    np.testing.assert_allclose(shipped["cond"], here["cond"], rtol=1e-8)
