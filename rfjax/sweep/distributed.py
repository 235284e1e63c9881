"""One sweep, several processes of a ``jax.distributed`` job, one shared output directory.

Every process of the job (started by SLURM, Open MPI or Kubernetes, which
``jax.distributed.initialize()`` detects, or given a coordinator address, a process count
and an index) prepares the same directory with :func:`rfjax.sweep.prepare`, then calls
:func:`run`. The processes meet at barriers of the coordination service (no device
collectives: nothing is computed across processes): once everyone has read the directory,
process 0 opens it (manifest, stray and damaged files); each then takes a contiguous block
of the draws still to do, by its index, and writes its chunks as a single process would.
:func:`run` returns when every process is done; process 0 then merges.

A draw's results depend only on the seed and its index, and the manifest not at all on the
process count, so the final files equal a single-process run's, and a job that died (in a
``jax.distributed`` job, one process dying ends the others) is finished by preparing the
directory again with ``resume=True``, on any number of processes, or in a single one.
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np

from .. import _checks
from .._progress import Progress
from .driver import compute, open_directory, peak_rss_mb
from .store import MANIFEST, Plan, SweepError

_PREFIX = "rfjax-sweep"
# A barrier waits for the slowest process's share of the draws: hours. A process that dies
# does not leave the others waiting this long; the coordination service ends them.
BARRIER_TIMEOUT_MS = 30 * 24 * 3600 * 1000
_CHECK_TIMEOUT_MS = 60_000  # reading keys that every process has set before a barrier


def launcher() -> str | None:
    """The cluster environment ``jax.distributed.initialize()`` would detect (e.g. ``SlurmCluster``), or None.

    Only the launchers it detects without being asked (SLURM, Open MPI, Kubernetes, Cloud TPU).
    """
    try:
        from jax._src.clusters import ClusterEnv
    except ImportError:  # moved in another jax release: nothing detected, a coordinator must be given
        return None
    for env in ClusterEnv._cluster_types:
        if not env.opt_in_only_method and env.is_env_present():
            return env.__name__
    return None


def share(todo: np.ndarray, index: int, count: int) -> np.ndarray:
    """Process ``index`` of ``count``'s contiguous block of ``todo``: blocks differ in size by at most one draw."""
    return todo[todo.size * index // count : todo.size * (index + 1) // count]


def run(plan: Plan, *, chunk: int, progress: bool = True, devices=None, heartbeat=None) -> list[dict]:
    """Compute this process's share of ``plan.todo``; return every process's timings once all are done.

    Every process of the job calls it with the plan :func:`rfjax.sweep.prepare` made of the
    same directory and configuration, after ``jax.distributed.initialize()``. Raises
    :class:`SweepError` on every process, before any chunk is written, when they disagree:
    another configuration, or another view of ``plan.out`` (a directory that is not on a
    disk shared by all of them). Progress is shown by process 0 only, for its own share.
    The timings are those of :func:`rfjax.sweep.run` with ``process``, ``processes``,
    ``wall_seconds``, ``peak_rss_mb`` and ``draws_per_second`` (when it computed any).
    """
    _checks.require_x64()
    t0 = time.perf_counter()
    client, index, count = _job()
    _barrier(client, "read")  # every process has read the directory: it may change now
    if index == 0:
        open_directory(plan)
    _barrier(client, "opened")
    _agree(client, plan, index, count)
    mine = share(plan.todo, index, count)
    label = f"sweep, process 0 of {count}" if count > 1 else "sweep"
    bar = Progress(label, mine.size, "draws", enabled=progress and index == 0)
    timings = compute(plan, mine, bar, chunk=chunk, devices=devices, heartbeat=heartbeat)
    timings |= {"process": index, "processes": count}
    if timings["draws_computed"]:
        timings |= {
            "wall_seconds": time.perf_counter() - t0,
            "peak_rss_mb": peak_rss_mb(),
            "draws_per_second": timings["draws_computed"] / timings["compute_seconds"],
        }
    client.key_value_set(f"{_PREFIX}/timings/{index}", json.dumps(timings))
    _barrier(client, "computed")
    return [json.loads(client.blocking_key_value_get(f"{_PREFIX}/timings/{i}", _CHECK_TIMEOUT_MS)) for i in range(count)]


def _job():
    """The coordination service's client, this process's index and the process count."""
    from jax._src.distributed import global_state

    if global_state.client is None:
        raise SweepError("jax.distributed is not initialised in this process; call jax.distributed.initialize() first")
    return global_state.client, global_state.process_id, global_state.num_processes


def barrier(name: str) -> None:
    """Wait until every process of the job has called ``barrier(name)`` (each name once per job)."""
    _barrier(_job()[0], name)


def _barrier(client, name: str) -> None:
    client.wait_at_barrier(f"{_PREFIX}/{name}", BARRIER_TIMEOUT_MS)


def _agree(client, plan: Plan, index: int, count: int) -> None:
    """Every process must run the same configuration and see the same directory as process 0."""
    manifest = plan.out / MANIFEST
    try:
        seen = json.loads(manifest.read_text()).get("fingerprint")
    except (OSError, json.JSONDecodeError):
        seen = None
    view = {
        "fingerprint": plan.manifest["fingerprint"],
        "manifest": seen,
        "todo": hashlib.sha256(np.ascontiguousarray(plan.todo, np.int64).tobytes()).hexdigest(),
    }
    client.key_value_set(f"{_PREFIX}/view/{index}", json.dumps(view))
    _barrier(client, "checked")
    views = [json.loads(client.blocking_key_value_get(f"{_PREFIX}/view/{i}", _CHECK_TIMEOUT_MS)) for i in range(count)]
    first = views[0]
    other = [i for i, v in enumerate(views) if v["fingerprint"] != first["fingerprint"]]
    if other:
        raise SweepError(f"processes {other} run another configuration than process 0: give every process the same options")
    blind = [i for i, v in enumerate(views) if v["manifest"] != first["fingerprint"]]
    if blind:
        raise SweepError(
            f"processes {blind} do not see the manifest that process 0 wrote in {plan.out}: "
            "the output directory must be on a disk that every process shares",
            "out",
        )
    differ = [i for i, v in enumerate(views) if v["todo"] != first["todo"]]
    if differ:
        raise SweepError(
            f"processes {differ} see other chunk files in {plan.out} than process 0 "
            "(a directory that is not shared, or changed by another sweep): start the job again",
            "out",
        )
