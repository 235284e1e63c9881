"""The run loop: compute the draws a plan leaves, chunk by chunk, behind a progress line."""

from __future__ import annotations

import resource
import sys
import time

import jax
import numpy as np

from .. import _checks
from .._output import write_json_atomic
from .._progress import Progress
from .step import DrawResults, _compiled_step, _shared_arguments
from .store import CHUNKS, MANIFEST, Plan, _write_chunk


def run(plan: Plan, *, chunk: int, progress: bool = True, devices=None, heartbeat=None) -> dict:
    """Compute every draw of ``plan.todo``, ``chunk`` draws per file; return this session's timings.

    Each chunk is a sequence of calls of :func:`step_function` (one draw per device,
    dispatched without waiting, so the devices never idle); the last call is padded
    with copies of its last draw, whose results are discarded. Writes the manifest
    first, then one file per chunk: a kill at any point loses at most the chunk in flight.
    The damaged chunk files of ``plan.damaged`` are removed first, each named on stderr.
    ``heartbeat(seconds)``, if given, is called once the step is compiled (with 0) and
    after each chunk (with its compute time).
    """
    _checks.require_x64()
    open_directory(plan)
    bar = Progress("sweep", len(plan.draws), "draws", done=len(plan.done), enabled=progress)
    return compute(plan, plan.todo, bar, chunk=chunk, devices=devices, heartbeat=heartbeat)


def open_directory(plan: Plan) -> None:
    """Make ``plan.out`` ready for chunks: the manifest, no stray temporary files, no damaged chunks.

    Called once per sweep, before any chunk is written (in a multi-process sweep, by one process).
    """
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / MANIFEST, plan.manifest)
    for stray in (out / CHUNKS).glob(".tmp-*") if (out / CHUNKS).is_dir() else []:
        stray.unlink(missing_ok=True)  # a chunk killed before its rename
    for path, reason in plan.damaged:  # its draws are in plan.todo
        print(f"sweep: {path}: damaged chunk file ({reason}); removed, its draws are computed again",
              file=sys.stderr, flush=True)  # fmt: skip
        path.unlink(missing_ok=True)


def compute(plan: Plan, todo: np.ndarray, bar: Progress, *, chunk: int, devices=None, heartbeat=None) -> dict:
    """Compute the draws ``todo`` (ascending) of ``plan`` into chunk files of ``chunk`` draws; see :func:`run`."""
    out = plan.out
    timings = {"devices": 0, "compile_seconds": 0.0, "compute_seconds": 0.0, "draws_computed": 0}
    if todo.size == 0:
        return timings
    devices = tuple(jax.local_devices() if devices is None else devices)
    t = time.perf_counter()
    compiled, sharding = _compiled_step(plan.config.shape, devices, len(plan.config.gammas))
    width = len(devices)
    shared = _shared_arguments(plan.config)
    timings.update(devices=width, compile_seconds=time.perf_counter() - t)
    done = bar.done
    bar.update(done)
    beat = heartbeat or (lambda seconds: None)
    beat(0.0)
    for start in range(0, todo.size, chunk):
        draws = todo[start : start + chunk]
        padded = np.concatenate([draws, np.full(-draws.size % width, draws[-1])])
        t = time.perf_counter()
        calls = [compiled(jax.device_put(group, sharding), *shared) for group in padded.reshape(-1, width)]
        results = DrawResults(*(np.concatenate(parts)[: draws.size] for parts in zip(*jax.device_get(calls))))
        seconds = time.perf_counter() - t
        _write_chunk(out, draws, results, seconds, plan.manifest["fingerprint"])
        timings["compute_seconds"] += seconds
        timings["draws_computed"] += int(draws.size)
        done += int(draws.size)
        bar.update(done)
        beat(seconds)
    return timings


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MiB] (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
