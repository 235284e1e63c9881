"""``rfjax sweep --distributed``: two processes of a jax.distributed job on localhost write the
single-process results byte for byte, after a SIGKILL too; and the options that cannot start.

Cost: one compile of the sweep's step in this process (its persistent cache serves process 0
of each job; process 1 compiles anew each time, as jax writes the cache from process 0 only),
two two-process jobs and a resume in this process (and a job that stops before compiling). Every sweep here
is 4 draws x 2 followers x 2 γ, one draw per chunk.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from sweep_cli import CHILD_PYTHONPATH, PAUSED_RUNNER, ROOT, main

from rfjax import sweep
from rfjax.sweep import distributed

SMALL = ["--draws", "4", "--followers", "2", "--gammas", "3,12", "--seed", "1", "--chunk", "1", "--quiet"]
LAUNCHERS = ("SLURM_JOB_ID", "OMPI_MCA_orte_hnp_uri", "KUBERNETES_SERVICE_HOST")
JOB_TIMEOUT = 300
NO_LAUNCHER = "--distributed: no cluster launcher detected (SLURM, Open MPI, Kubernetes)"


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """The small sweep in one process, not distributed."""
    out = tmp_path_factory.mktemp("reference") / "sweep"
    with pytest.MonkeyPatch.context() as mp:
        assert main(mp, *SMALL, "--out", out, "--compile-cache", cache) == 0
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def start_job(out, cache, *extra, processes: int = 2, pause_first: bool = False) -> list[subprocess.Popen]:
    """``processes`` fresh interpreters (never forked from this one) running ``rfjax sweep --distributed``
    into ``out`` (or process i into ``out[i]``); with ``pause_first``, process 0 waits before writing its
    second chunk, until it is killed (sweep_cli)."""
    env = {k: v for k, v in os.environ.items() if k not in LAUNCHERS} | {"PYTHONPATH": CHILD_PYTHONPATH}
    address = f"localhost:{free_port()}"
    outs = out if isinstance(out, list) else [out] * processes
    arguments = ["sweep", *SMALL, "--compile-cache", cache, *extra]
    arguments += ["--distributed", "--coordinator", address, "--num-processes", str(processes)]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}

    def command(i):
        runner = ["-c", PAUSED_RUNNER] if pause_first and i == 0 else ["-m", "rfjax"]
        return [sys.executable, *runner, *arguments, "--out", str(outs[i]), "--process-id", str(i)]

    return [subprocess.Popen(command(i), env=env, cwd=ROOT, **pipes) for i in range(processes)]


def wait_job(procs, timeout=JOB_TIMEOUT) -> list[tuple[int, str]]:
    """Exit code and stderr of each process; kills what is left after ``timeout``."""
    deadline = time.monotonic() + timeout
    ended = []
    try:
        for proc in procs:
            _, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
            ended.append((proc.returncode, err))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return ended


def test_two_processes_match_one(reference, tmp_path, cache):
    out = tmp_path / "two"
    for code, err in wait_job(start_job(out, cache)):
        assert code == 0, err[-3000:]
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    # The manifest does not depend on the process count: a plain --resume accepts the directory.
    assert json.loads((out / sweep.MANIFEST).read_text()) == json.loads((reference / sweep.MANIFEST).read_text())
    sessions = json.loads((out / sweep.SUMMARY).read_text())["timings"]["sessions"]
    assert [(s["process"], s["processes"], s["draws_computed"]) for s in sessions] == [(0, 2, 2), (1, 2, 2)]
    chunks = sorted(p.name for p in (out / sweep.CHUNKS).glob("*.npz"))
    assert chunks == [f"draws-{d:08d}-{d:08d}.npz" for d in range(4)]


def test_sigkill_then_resume(reference, tmp_path, monkeypatch, cache):
    """SIGKILL process 0 (the coordinator) once a chunk is written, while it holds its second (it waits
    there: sweep_cli): process 1 ends too (DESIGN §6).
    The command with --resume, here in this one process, not distributed, finishes the job with the
    single-process bytes."""
    out = tmp_path / "killed"
    procs = start_job(out, cache, pause_first=True)
    deadline = time.monotonic() + JOB_TIMEOUT
    try:
        while not list((out / sweep.CHUNKS).glob("draws-*.npz")):
            assert all(p.poll() is None for p in procs), [p.communicate()[1][-3000:] for p in procs]
            assert time.monotonic() < deadline, "no chunk finished in time"
            time.sleep(0.05)
        procs[0].send_signal(signal.SIGKILL)
        (_, _), (survivor, err) = wait_job(procs, timeout=120)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert survivor != 0, err[-3000:]  # it ended by itself, with an error
    finished = list((out / sweep.CHUNKS).glob("draws-*.npz"))
    assert 1 <= len(finished) < 4 and not (out / sweep.RESULTS).exists()
    # One process: the manifest and the chunks do not depend on the count (the reference's program serves).
    assert main(monkeypatch, *SMALL, "--out", out, "--compile-cache", cache, "--resume") == 0
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    assert not list((out / sweep.CHUNKS).glob(".tmp-*"))
    sessions = json.loads((out / sweep.SUMMARY).read_text())["timings"]["sessions"]
    assert sum(s["draws_computed"] for s in sessions) == 4 - len(finished)


def test_processes_that_see_other_directories_stop_before_any_chunk(tmp_path, cache):
    """Process 1 does not see the manifest of process 0 (here another --out, as on a disk that is
    not shared): both exit 2, naming the fault, before anything is compiled."""
    outs = [tmp_path / "zero", tmp_path / "one"]
    for code, err in wait_job(start_job(outs, cache)):
        assert code == 2 and "--out: processes [1] do not see the manifest" in err, err[-3000:]
    assert not (outs[0] / sweep.CHUNKS).exists() and not outs[1].exists()


def test_shares_cover_the_draws_once():
    todo = np.array([0, 3, 4, 5, 9, 11, 12])
    for count in (1, 2, 3, 7, 9):
        parts = [distributed.share(todo, i, count) for i in range(count)]
        assert np.array_equal(np.concatenate(parts), todo)
        assert max(p.size for p in parts) - min(p.size for p in parts) <= 1


@pytest.fixture
def no_launcher(monkeypatch):
    for name in list(os.environ):
        if name.startswith("SLURM_") or name.startswith("OMPI_") or name in LAUNCHERS:
            monkeypatch.delenv(name)
    assert distributed.launcher() is None


@pytest.mark.parametrize(
    "args, message",
    [
        (["--distributed"], NO_LAUNCHER + " and --coordinator, --num-processes, --process-id not given"),
        (["--distributed", "--coordinator", "localhost:1234"], "--num-processes, --process-id not given"),
        (["--distributed", "--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
        (["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "below --num-processes"),
        (["--distributed", "--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "--num-processes"),
        (["--distributed", "--shard", "1/2"], "--shard: not with --distributed"),
        (["--coordinator", "h:1"], "--coordinator: only with --distributed"),
        (["--process-id", "1"], "--process-id: only with --distributed"),
    ],
)
def test_what_cannot_start_exits_2_before_any_work(no_launcher, tmp_path, monkeypatch, capsys, args, message):
    out = tmp_path / "never"
    assert main(monkeypatch, *SMALL, "--out", out, *args) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_toml_keys(no_launcher, tmp_path, monkeypatch, capsys):
    config = tmp_path / "sweep.toml"
    config.write_text('distributed = true\ncoordinator = "localhost:1234"\nnum_processes = 2\n')
    assert main(monkeypatch, "--config", config, "--out", tmp_path / "never") == 2
    assert "--process-id not given" in capsys.readouterr().err
