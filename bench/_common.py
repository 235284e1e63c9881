"""What every benchmark here shares: the environment it ran in, repeat-and-median timing,
peak memory, the machine's measured matmul rate and the FLOP model of one problem.

Import this module before numpy or jax: it makes the host settings of the command line
(``rfjax._host``: one BLAS thread, a larger XLA pool, XLA's elemental fusion emitter)
unless the caller chose values.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import time

from rfjax._host import configure_host  # noqa: E402
from rfjax.integrators import tableau  # noqa: E402

configure_host()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfjax.sweep import peak_rss_mb  # noqa: E402, F401  (re-exported for the scripts)


def use_cpu_devices(count: int) -> None:
    """Split the CPU into ``count`` XLA devices (before anything runs): one core each when
    every computation is one problem after another, as rfjax's collect_batch and learn are."""
    jax.config.update("jax_num_cpu_devices", count)


def environment() -> dict:
    """Date, machine, device and thread counts, and the load the machine was under."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": f"{cpu}, {os.cpu_count()} cores",
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        "PJRT_NPROC": os.environ.get("PJRT_NPROC"),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "load_average_1min": os.getloadavg()[0],
    }


def print_environment() -> dict:
    """Print :func:`environment` (before anything is timed) and return it."""
    env = environment()
    print("environment:")
    for key, value in env.items():
        print(f"  {key}: {value}")
    return env


def timed(fn, *args, repeats: int):
    """Median and all wall times of ``fn(*args)`` (blocked until ready), after one warm-up call.

    Returns ``(median_s, times, first_call_s, last_output)``; the first call includes
    compilation, so ``first_call_s - median_s`` is the compile time.
    """
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times)), times, first, out


def cores_busy(fn, *args, repeats: int) -> float:
    """The cores ``fn(*args)`` keeps busy: the process's CPU time (user + system) over the wall time of
    ``repeats`` calls, each blocked until ready; ``fn`` compiled already (as after :func:`timed`).
    XLA:CPU runs a program's independent operations at once on its thread pool, so one device can
    keep more than one core busy."""
    before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF)
    return (after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime) / wall


def matmul_rate(size: int = 1024, repeats: int = 5) -> float:
    """Measured float64 matmul rate of this process's default device [GFLOP/s] (the FLOP limit)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float64)
    median, *_ = timed(jax.jit(lambda a: a @ a), a, repeats=repeats)
    return 2.0 * size**3 / median / 1e9


def problem_flops(
    n: int, m: int, p: int, rows: int, steps_per_interval: int, iterations: float, gammas: int = 1, integrator="gauss3"
):
    """FLOPs of one problem, by the leading terms of what rollout.py and learner.py compute.

    Collection, per step of one episode of a method of s stages and J samples of ν a step
    (``integrator``; RK4: s = 4, J = 3; the Gauss method of order 6: s = J = 3): the recurrence
    and its forcing 2n² + 2Jmn, the stage states and inputs 2s(n+m)(n+Jm), and per γ the
    accumulators of the stages s(2n² + 2nm + 2pn + n). Learning, per γ: the Householder QR of the rows × c data matrix
    (c = 2 n(n+1)/2 + mn + 1), 4 r c k - 2 (r+c) k² + 4k³/3 with k = min(r, c), then per
    iteration (and once more at the end) the QR of the (rows - n(n+1)/2) × (mn+1) reduced
    problem and its coefficient product 2 m n² (rows - n(n+1)/2).
    """
    method = tableau(integrator)
    s, J = method.stages, len(method.sample_times)
    nv = n * (n + 1) // 2
    per_step = 2 * n * n + 2 * J * m * n + 2 * s * (n + m) * (n + J * m)
    per_step += gammas * s * (2 * n * n + 2 * n * m + 2 * p * n + n)
    collection = rows * steps_per_interval * per_step
    cols = 2 * nv + m * n + 1
    k = min(rows, cols)
    data_qr = 4 * rows * cols * k - 2 * (rows + cols) * k * k + (4 / 3) * k**3
    r, c = max(rows - nv, m * n), m * n + 1
    per_iteration = 2 * r * c * c - (2 / 3) * c**3 + 2 * m * n * n * r
    learning = gammas * (data_qr + (iterations + 1) * per_iteration)
    return {"collection": float(collection), "learning": float(learning), "total": float(collection + learning)}


def decoupled_collection_flops(
    n: int, m: int, rows: int, steps_per_interval: int, gammas: int = 1, intervals: int = 13, integrator="gauss3"
):
    """FLOPs of one block's noise-free data flown apart (rollout's ``decoupled``), by the leading terms, per row.

    Per interval (a row) of S steps in sub-intervals of b (rollout._sub_interval), J samples of
    ν a step (``integrator``: 3 for RK4 and for the Gauss method of order 6): the forcing of
    each sub-interval's end 2JSmn and of the interval's end 2(S/b)n², the boundaries by the
    convolution with the powers of Φ^S 2n² + I n² (I intervals), the sub-intervals' first
    states by the same with Φ^b 2(S/b)n² + (S/b)²n², the step states 2Sn² + 2JSbmn; per γ the
    steps' weighted outer products 2S d² (d = n + Jm) and their map to the integrals
    2 d² (n+m)², and the cost 2n² (Ic = ⟨CᵀQC, Ixx⟩).
    """
    from rfjax.rollout import _sub_interval

    J = len(tableau(integrator).sample_times)
    S, d = steps_per_interval, n + J * m
    b = _sub_interval(S, n, J * m)
    c = S // b
    per_row = 2 * J * S * m * n + 2 * c * n * n + 2 * n * n + intervals * n * n + 2 * c * n * n + c * c * n * n
    per_row += 2 * S * n * n + 2 * J * S * b * m * n
    return float(rows * (per_row + gammas * (2 * S * d * d + 2 * d * d * (n + m) ** 2 + 2 * n * n)))


def print_json(result: dict) -> None:
    print(json.dumps(result, indent=2, default=float))
