"""rfjax._host: the host settings are made only where the caller has not made them."""

import os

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
