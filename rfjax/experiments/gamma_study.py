"""Monte Carlo study of the discount bound γ* over random heterogeneous formations.

For every random formation (--draws of --followers rotorcraft each), every follower and
every discount factor of --gammas: the gain learned from data (Algorithm 1, one
exploration trajectory per follower for the whole grid), the oracle gain, the stability
of A + B K_f for both, the exact critical discount γ_c, the printed bound γ* (eq. 20),
the steady-state bias, the gain error, the iterations and the learner's status; from the
data alone, the certificate of each learned K_f (its abscissa, bracket and verdict) and
γ_c from data. --regulator adds each follower's learned output regulator (its own
flight; 0.13 to 0.3 s per follower more) against the oracle.

Writes OUT/results.csv (one row per draw, follower and γ), OUT/summary.json and the
plots; OUT/chunks/ holds one file per finished chunk, so --resume after a kill, even
SIGKILL, continues where it stopped with identical final results. --shard I/N computes
only the I-th of N contiguous slices of the draws (one per host); --merge DIR1,DIR2,...
then gathers the slices into --out. --distributed runs one sweep on every process of a
jax.distributed job (srun, mpirun, or --coordinator/--num-processes/--process-id), all
writing into the shared --out; process 0 merges. Options come from flags or --config FILE.toml.

examples:
  rfjax sweep                                   # the default study into runs/gamma-study
  rfjax sweep --draws 50 --gammas logspace:1:32:4 --out runs/small
  rfjax sweep --draws 50 --regulator --out runs/small-regulator
  rfjax sweep --resume --out runs/gamma-study   # continue after a kill
  rfjax sweep --shard 0/2 --out runs/part0      # host 0 of 2 (host 1: --shard 1/2)
  rfjax sweep --merge runs/part0,runs/part1 --out runs/gamma-study
  srun rfjax sweep --distributed --out /shared/runs/study   # every process of a SLURM job
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from rfjax import sweep
from rfjax._checks import positive_int
from rfjax.rotorcraft import CONFIG_NAMES
from rfjax.sweep import distributed as sweep_distributed

from ._options import (
    Option,
    UsageError,
    add_options,
    flag,
    gamma_list,
    nonnegative_int,
    positive_float,
    resolve,
)

DEFAULTS = sweep.SweepConfig()
DEFAULT_GAMMAS = "logspace:{:g}:{:g}:{}".format(*sweep.DEFAULT_GAMMA_GRID)  # the library's DEFAULTS.gammas
DEFAULT_CACHE = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "rfjax", "jax")


def _shard(flag: str, value) -> tuple[int, int]:
    try:
        i, n = (int(part) for part in str(value).split("/"))
    except ValueError:
        raise UsageError(f"{flag}: must be I/N with 0 <= I < N (e.g. 0/4), got {value!r}") from None
    if not 0 <= i < n:
        raise UsageError(f"{flag}: must be I/N with 0 <= I < N (e.g. 0/4), got {value!r}")
    return i, n


def _directories(flag: str, value) -> list[str]:
    items = value if isinstance(value, list) else [part for part in str(value).split(",") if part.strip()]
    for item in items:
        if not isinstance(item, str):
            raise UsageError(f"{flag}: must be a comma-separated list of sweep directories, got {value!r}")
        if item and not (Path(item) / sweep.MANIFEST).is_file():
            raise UsageError(f"{flag}: {item} is not a sweep directory (no {sweep.MANIFEST})")
    return [item.strip() for item in items]


def _optional_positive_int(flag: str, value):
    return None if value is None else positive_int(flag, value)


def _address(flag: str, value) -> str:
    host, _, port = str(value).rpartition(":")
    if value and not (isinstance(value, str) and host and port.isdigit() and 0 < int(port) < 65536):
        raise UsageError(f"{flag}: must be HOST:PORT (the address of process 0, e.g. node01:8476), got {value!r}")
    return value


def _optional_count(flag: str, value) -> int | None:
    return None if value is None else nonnegative_int(flag, value)


def _boolean(flag: str, value) -> bool:
    if not isinstance(value, bool):
        raise UsageError(f"{flag}: must be true or false, got {value!r}")
    return value


def _text(flag: str, value) -> str:
    if not isinstance(value, str):
        raise UsageError(f"{flag}: must be a string, got {value!r}")
    return value


OPTIONS = [
    Option("draws", int, DEFAULTS.draws, "number of random formations", positive_int),
    Option("followers", int, DEFAULTS.followers, "followers per formation", positive_int),
    Option("gammas", str, DEFAULT_GAMMAS, "discount factors: a list 0.5,1,2 or logspace:START:STOP:COUNT", gamma_list),
    Option("seed", int, DEFAULTS.seed, "random seed of the draws and the exploration", nonnegative_int),
    Option("chunk", int, 32, "draws per chunk file (a checkpoint; does not change results)", positive_int),
    Option("out", str, "runs/gamma-study", "output directory", _text),
    Option("resume", bool, False, "continue the sweep in --out (a fresh one if there is none)"),
    Option("shard", str, "0/1", "compute only slice I of N of the draws (multi-host runs)", _shard),
    Option("merge", str, "", "gather these comma-separated sweep directories into --out, compute nothing", _directories),
    Option("distributed", bool, False, "one sweep over every process of a jax.distributed job, sharing --out"),
    Option("coordinator", str, "", "with --distributed and no launcher: HOST:PORT of process 0", _address),
    Option("num_processes", int, None, "with --distributed and no launcher: the number of processes", _optional_count),
    Option("process_id", int, None, "with --distributed and no launcher: this process's index, 0 .. N-1", _optional_count),
    Option("q_weight", float, DEFAULTS.q_weight, "output-error weight, Q = q_weight * I4", positive_float),
    Option("r_weight", float, DEFAULTS.r_weight, "input weight, R = r_weight * I4", positive_float),
    Option("dt", float, DEFAULTS.dt, "integrator step of the data collection [s]", positive_float),
    Option("steps_per_interval", int, DEFAULTS.steps_per_interval, "steps per interval of eq. (28)", positive_int),
    Option("integrator", str, DEFAULTS.integrator, "the data's one-step method: gauss3, gauss2 or rk4", _text),
    Option("intervals", int, DEFAULTS.intervals, "intervals (rows) per episode", positive_int),
    Option(
        "learner",
        str,
        DEFAULTS.learner,
        "learn each follower as its four channels (82 unknowns) or whole (full: the paper's 290)",
        _text,
    ),
    Option(
        "episodes",
        int,
        None,
        "episodes per follower, each from its own x(0), ς(0) (default: "
        + ", ".join(f"{n} for {k}" for k, n in sweep.LEARNER_EPISODES.items())
        + ")",
        _optional_positive_int,
    ),
    Option(
        "regulator",
        bool,
        DEFAULTS.regulator,
        "also learn each follower's output regulator from a flight of its own (30 episodes), against the oracle",
        _boolean,
    ),
    Option(
        "discount_data",
        str,
        DEFAULTS.discount_data,
        "learn every γ from the flight's data at the smallest γ rediscounted exactly (rediscounted), or from its data "
        "weighted at each γ (recorded, as the paper records them)",
        _text,
    ),
    Option("noise_scale", float, DEFAULTS.noise_scale, "RMS of the exploration on every input", positive_float),
    Option("max_iters", int, DEFAULTS.max_iters, "policy-iteration cap", positive_int),
    Option("tol", float, DEFAULTS.tol, "policy-iteration tolerance on the relative change of K", positive_float),
    Option("gamma_max", float, DEFAULTS.gamma_max, "γ_c search limit (γ_c = inf beyond it)", positive_float),
    Option("cpu_devices", int, 0, "split the CPU into this many JAX devices (0: as configured)", nonnegative_int),
    Option("compile_cache", str, DEFAULT_CACHE, "persistent compilation cache ('' to disable)", _text),
    Option(
        "stall_timeout",
        float,
        900.0,
        "restart with --resume when no chunk finishes for this long [s] (at least 5x the slowest chunk)",
        positive_float,
    ),  # fmt: skip
    Option("quiet", bool, False, "no progress bar"),
]


def configure(parser: argparse.ArgumentParser) -> None:
    add_options(parser, OPTIONS)


def sweep_config(values: dict) -> sweep.SweepConfig:
    names = {f.name for f in dataclasses.fields(sweep.SweepConfig)}
    config = {k: v for k, v in values.items() if k in names}
    config["gammas"] = tuple(values["gammas"])
    try:
        return sweep.SweepConfig(**config)
    except ValueError as err:  # a combination of options (learner and episodes), named in the message
        raise UsageError(str(err)) from None


def run(args: argparse.Namespace) -> int:
    values = resolve(args, OPTIONS)
    config = sweep_config(values)
    out = Path(values["out"])
    cluster = _cluster(values)
    if values["merge"]:
        summary = _guard(lambda: sweep.finish(values["merge"], out, extra_files=plot_all))
        _report(summary, out)
        return 0
    shard = values["shard"]
    plan = _guard(lambda: sweep.prepare(out, config, resume=values["resume"], shard=shard))
    _start_jax(values["cpu_devices"], values["compile_cache"])
    if cluster is not None:
        return _run_distributed(plan, values, cluster)
    t0 = time.perf_counter()
    watchdog = Watchdog(values["stall_timeout"], restart_resuming if args.own_process else warn_stalled)
    timings = sweep.run(plan, chunk=values["chunk"], progress=not values["quiet"], heartbeat=watchdog.beat)
    watchdog.stop()
    if timings["draws_computed"]:
        timings |= {
            "wall_seconds": time.perf_counter() - t0,
            "peak_rss_mb": sweep.peak_rss_mb(),
            "draws_per_second": timings["draws_computed"] / timings["compute_seconds"],
        }
        sweep.record_session(out, timings)
    if shard[1] > 1:
        print(f"slice {shard[0]}/{shard[1]} (draws {plan.draws.start}..{plan.draws.stop - 1}) done in {out}; "
              "gather the slices with: rfjax sweep --merge DIR1,DIR2,... --out DIR")  # fmt: skip
        return 0
    summary = _guard(lambda: sweep.finish([out], out, extra_files=plot_all))
    _report(summary, out)
    return 0


def _cluster(values: dict) -> dict | None:
    """The arguments of jax.distributed.initialize for --distributed (None without it); checked before any work."""
    given = {k: values[k] for k in ("coordinator", "num_processes", "process_id") if values[k] not in ("", None)}
    if not values["distributed"]:
        if given:
            raise UsageError(f"{flag(next(iter(given)))}: only with --distributed")
        return None
    for name, why in (("merge", "a distributed sweep merges by itself"), ("shard", "the processes share the draws")):
        if values[name] not in ("", [], (0, 1)):
            raise UsageError(f"{flag(name)}: not with --distributed ({why})")
    found = sweep_distributed.launcher()
    missing = [flag(k) for k in ("coordinator", "num_processes", "process_id") if k not in given]
    if found is None and missing:
        raise UsageError(
            f"--distributed: no cluster launcher detected (SLURM, Open MPI, Kubernetes) and {', '.join(missing)} "
            "not given; start every process with srun or mpirun, or give each one "
            "--coordinator HOST:PORT --num-processes N --process-id I"
        )
    if "num_processes" in given and values["num_processes"] < 1:
        raise UsageError(f"--num-processes: must be an integer >= 1, got {values['num_processes']}")
    if "process_id" in given and "num_processes" in given and values["process_id"] >= values["num_processes"]:
        raise UsageError(
            f"--process-id: must be below --num-processes ({values['num_processes']}), got {values['process_id']}"
        )
    return {"coordinator_address": given.pop("coordinator", None), **given}


def _run_distributed(plan, values: dict, cluster: dict) -> int:
    """Join the job, compute this process's share into the shared --out; process 0 merges once all are done."""
    import jax

    if not jax.distributed.is_initialized():
        try:
            jax.distributed.initialize(**cluster)
        except (RuntimeError, ValueError) as err:  # jaxlib's errors derive from RuntimeError
            raise UsageError(f"--distributed: cannot join the job ({err})") from None
    # Restarting one process would end the whole job: the watchdog only warns here.
    watchdog = Watchdog(values["stall_timeout"], warn_stalled)
    sessions = _guard(lambda: sweep_distributed.run(plan, chunk=values["chunk"], progress=not values["quiet"],
                                                    heartbeat=watchdog.beat))  # fmt: skip
    watchdog.stop()
    index, count = jax.process_index(), jax.process_count()
    try:
        if index != 0:
            mine = sessions[index]["draws_computed"]
            print(f"process {index} of {count}: {mine} draws computed into {plan.out}; process 0 writes the results")
            return 0
        for session in sessions:
            if session["draws_computed"]:
                sweep.record_session(plan.out, session)
        summary = _guard(lambda: sweep.finish([plan.out], plan.out, extra_files=plot_all))
        _report(summary, plan.out)
        return 0
    finally:
        # The others wait for the merge here, not in jax's shutdown, whose barrier times out after 5 min.
        sweep_distributed.barrier("merged")


class Watchdog:
    """Calls ``action()`` (from a thread) when no heartbeat came for max(timeout, 5 x the slowest chunk).

    Started by the first heartbeat, so compilation is not timed. XLA's CPU runtime can
    deadlock at random (all its threads idle, the execution never completing; seen
    here with jax 0.10.2): a sweep that stalls is restarted from its chunk files.
    """

    def __init__(self, timeout: float, action, poll: float = 5.0):
        self.timeout, self.action, self.poll = timeout, action, poll
        self.last, self.slowest = None, 0.0
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)

    def beat(self, seconds: float) -> None:
        self.slowest = max(self.slowest, seconds)
        self.last = time.monotonic()
        if not self.thread.is_alive():
            self.thread.start()

    def stop(self) -> None:
        self.stopped.set()

    def _watch(self) -> None:
        while not self.stopped.wait(self.poll):
            limit = max(self.timeout, 5.0 * self.slowest)
            if time.monotonic() - self.last > limit:
                self.action(limit)
                return


def restart_resuming(limit: float) -> None:
    """Replace this process by the same command with --resume (chunk files make it lossless)."""
    argv = list(sys.orig_argv)
    if "--resume" not in argv:
        argv.append("--resume")
    print(f"\nrfjax sweep: no chunk finished in {limit:.0f} s; restarting with --resume", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, *argv[1:]])


def warn_stalled(limit: float) -> None:
    """In a process that is not the rfjax program's own: say so, and leave the process alone."""
    print(f"\nrfjax sweep: no chunk finished in {limit:.0f} s; if the XLA CPU runtime is stuck (see "
          "rfjax._host), stop this process and rerun with --resume", file=sys.stderr, flush=True)  # fmt: skip


def _guard(action):
    """The library's errors name its parameters (``out``, ``resume``, ``shard``); here they are flags."""
    try:
        return action()
    except sweep.SweepError as err:
        raise UsageError(f"{flag(err.parameter)}: {err.detail}" if err.parameter else err.detail) from None


def _start_jax(cpu_devices: int, cache: str) -> None:
    """The compilation cache and the device count, both before the first compile.

    The host's thread counts (``rfjax._host``) are set by the command line already.
    """
    import jax

    if cache:
        from jax.experimental.compilation_cache import compilation_cache

        jax.config.update("jax_compilation_cache_dir", cache)
        compilation_cache.reset_cache()  # takes effect even if this process compiled before
    if cpu_devices:
        try:
            jax.config.update("jax_num_cpu_devices", cpu_devices)
        except RuntimeError as err:  # the backend already started in this process
            raise UsageError(f"--cpu-devices: {err}") from None


def _report(summary: dict, out: Path) -> None:
    stab, gc, cert = summary["stability"], summary["gamma_critical"], summary["certificate"]
    from_data = summary["gamma_critical_from_data"]
    rate, rss = summary["timings"]["draws_per_second"], summary["timings"]["peak_rss_mb"]
    print(
        f"{summary['draws']} draws, {summary['rows']} rows -> {out / sweep.RESULTS}\n"
        f"  γ* (eq. 20): max {summary['gamma_bound']['max']:.3g};  γ_c finite for {gc['followers_finite']} "
        f"of {summary['followers']} followers (min {gc['finite'].get('min', float('nan')):.3g})\n"
        f"  learned gain unstable: {stab['learned_unstable_below_critical']} of {stab['rows_below_critical']} rows "
        f"below γ_c, {stab['learned_unstable_above_critical']} of {stab['rows_above_critical']} above; "
        f"status {summary['status_counts']}\n"
        f"  certificate from data: {cert['wrong_verdicts']} wrong verdicts, {cert['verdict_counts']['undecided']} "
        f"undecided of {cert['rows']} rows; γ_c from data within {from_data['tolerance']:.0%} for "
        f"{_percent(from_data['within_tolerance_inside_grid'])} of {from_data['followers_inside_grid']} followers "
        f"with γ_c inside the grid\n"
        f"  {rate:.3g} draws/s, peak RSS {rss if rss is None else round(rss)} MB"
    )
    if "regulator" in summary:
        reg = summary["regulator"]
        print(f"  learned regulator: max errors K_f {reg['gain_error'].get('max', float('nan')):.2g}, "
              f"Π {reg['pi_error'].get('max', float('nan')):.2g}, Γ {reg['gamma_error'].get('max', float('nan')):.2g}; "
              f"bias max {reg['bias'].get('max', float('nan')):.2g} m; status {reg['status_counts']}")  # fmt: skip


def _percent(x) -> str:
    return "n/a" if x is None else f"{x:.0%}"


# ---- plots ---------------------------------------------------------------------------


def plot_all(stage: Path, manifest: dict, cols: dict, summary: dict) -> None:
    """The study's figures, written into ``stage`` beside results.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = manifest["config"]["gammas"]
    for name, draw in (
        ("stable_vs_ratio.png", _stable_vs_ratio),
        ("bound_vs_critical.png", _bound_vs_critical),
        ("bias_vs_gamma.png", _bias_vs_gamma),
        ("gain_error.png", _gain_error),
        ("critical_vs_params.png", _critical_vs_params),
        ("critical_from_data.png", _critical_from_data),
    ) + ((("regulator.png", _regulator),) if "regulator_status" in cols else ()):
        fig = draw(plt, cols, gammas, manifest)
        fig.savefig(stage / name, dpi=120, bbox_inches="tight")
        plt.close(fig)


def _bin_means(values: np.ndarray, index: np.ndarray, bins: int) -> np.ndarray:
    """Mean of ``values`` in each of ``bins`` bins (``index``: the bin of each value); NaN where empty."""
    return np.array([values[index == b].mean() if (index == b).any() else np.nan for b in range(bins)])


def _stable_vs_ratio(plt, cols, gammas, manifest):
    finite = np.isfinite(cols["gamma_critical"])
    ratio = cols["gamma_ratio"][finite]
    fig, ax = plt.subplots(figsize=(6, 4))
    if ratio.size:
        edges = np.geomspace(max(ratio.min(), 1e-3) * 0.999, ratio.max() * 1.001, 31)
        index = np.digitize(ratio, edges) - 1
        centre = np.sqrt(edges[:-1] * edges[1:])
        for key, label, style in (("oracle_stable", "oracle gain", "-"), ("learned_stable", "learned gain", "--")):
            stable = cols[key][finite]
            ax.plot(centre, _bin_means(stable, index, centre.size), style, marker="o", ms=3, label=label)
        ax.set_xscale("log")
    ax.axvline(1.0, color="grey", lw=0.8)
    n_inf = int((~np.isfinite(cols["gamma_critical"][:: len(gammas)])).sum())
    ax.set(xlabel="γ / γ_c", ylabel="fraction with A + B K_f Hurwitz",
           title=f"stability against γ/γ_c ({n_inf} followers with γ_c = ∞ left out)")  # fmt: skip
    ax.text(0.02, 0.05, "far above γ_c the discounted gain fades towards 0\nand the (weakly) stable open loop is left",
            transform=ax.transAxes, fontsize=7)  # fmt: skip
    ax.legend()
    return fig


def _bound_vs_critical(plt, cols, gammas, manifest):
    gc = cols["gamma_critical"][:: len(gammas)]
    gb = cols["gamma_bound"][:: len(gammas)]
    finite = np.isfinite(gc)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(gc[finite], gb[finite], s=6, alpha=0.4, label=f"{finite.sum()} followers with finite γ_c")
    if finite.any():
        line = np.array([0.0, gc[finite].max()])
        ax.plot(line, line, color="grey", lw=0.8, label="γ* = γ_c")
    limit = manifest["config"]["gamma_max"]
    ax.set(xlabel="exact critical discount γ_c", ylabel="printed bound γ* (eq. 20)",
           title=f"γ* against γ_c ({(~finite).sum()} followers Hurwitz up to γ = {limit:g})")  # fmt: skip
    ax.legend()
    return fig


def _bias_vs_gamma(plt, cols, gammas, manifest):
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("oracle_bias", "oracle gain"), ("bias", "learned gain")):
        stats = np.array([np.nanquantile(cols[key][cols["gamma"] == g], [0.1, 0.5, 0.9]) for g in gammas])
        ax.plot(gammas, stats[:, 1], marker="o", label=f"{label} (median)")
        ax.fill_between(gammas, stats[:, 0], stats[:, 2], alpha=0.2)
    ax.set(xscale="log", yscale="log", xlabel="γ", ylabel="steady-state error ‖E ς‖ [m]",
           title="bias at the paper's leader velocity (10, 10, 4) m/s; band: 10-90 %")  # fmt: skip
    ax.legend()
    return fig


def _gain_error(plt, cols, gammas, manifest):
    fig, ax = plt.subplots(figsize=(6, 4))
    error = np.log10(np.clip(cols["gain_rel_error"], 1e-16, None))
    finite = np.isfinite(error)
    bins = np.linspace(error[finite].min(), error[finite].max(), 40) if finite.any() else 10
    for g in gammas:
        sel = (cols["gamma"] == g) & finite
        ax.hist(error[sel], bins=bins, histtype="step", label=f"γ = {g:.3g}")
    ax.set(xlabel="log10 ‖K_learned - K_oracle‖ / ‖K_oracle‖", ylabel="rows", title="gain error of the learned gains")
    ax.legend(fontsize=7)
    return fig


def _critical_vs_params(plt, cols, gammas, manifest):
    take = slice(None, None, len(gammas))
    gc = cols["gamma_critical"][take]
    finite = np.isfinite(gc)
    config = cols["config"][take]
    a1x, a1y = -cols["a1x"][take], -cols["a1y"][take]
    omega = np.sqrt(np.minimum(a1x, a1y))  # natural frequency of the slower attitude loop
    damping = np.where(a1x < a1y, -cols["a2x"][take], -cols["a2y"][take]) / (2 * omega)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for name in CONFIG_NAMES:
        sel = finite & (config == name)
        axes[0].scatter(omega[sel], gc[sel], s=5, alpha=0.5, label=name)
        axes[2].scatter(damping[sel], gc[sel], s=5, alpha=0.5, label=name)
    if finite.sum() > 1:
        slope, offset = np.polyfit(np.log(omega[finite]), np.log(gc[finite]), 1)
        line = np.geomspace(omega[finite].min(), omega[finite].max(), 20)
        axes[0].plot(line, np.exp(offset) * line**slope, "k--", lw=1, label=f"γ_c = {np.exp(offset):.2f} ω^{slope:.2f}")
    axes[0].set(xscale="log", yscale="log", xlabel="slower attitude loop: ω = √(-a1) [rad/s]",
                ylabel="critical discount γ_c (finite ones)")  # fmt: skip
    axes[0].legend(fontsize=7)
    edges = np.linspace(omega.min(), omega.max(), 16)
    index = np.clip(np.digitize(omega, edges) - 1, 0, edges.size - 2)
    axes[1].plot(0.5 * (edges[:-1] + edges[1:]), _bin_means(finite, index, edges.size - 1), marker="o")
    axes[1].set(xlabel="ω = √(-a1) of the slower attitude loop [rad/s]",
                ylabel=f"fraction with finite γ_c (≤ {manifest['config']['gamma_max']:g})")  # fmt: skip
    axes[2].set(xlabel="its damping ratio -a2 / (2ω)")
    fig.suptitle(f"what drives γ_c: the attitude bandwidth ({(~finite).sum()} of {gc.size} followers have γ_c = ∞)")
    return fig


def _critical_from_data(plt, cols, gammas, manifest):
    take = slice(None, None, len(gammas))
    exact, found = cols["gamma_critical"][take], cols["gamma_critical_from_data"][take]
    low, high = cols["gamma_critical_from_data_low"][take], cols["gamma_critical_from_data_high"][take]
    first, last = min(gammas), max(gammas)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    inside = np.isfinite(exact) & np.isfinite(found)
    if inside.any():
        lower = np.clip(found[inside] - low[inside], 0.0, None)
        upper = np.clip(high[inside] - found[inside], 0.0, None)
        ax.errorbar(exact[inside], found[inside], yerr=[lower, upper], fmt="o", ms=3, alpha=0.5, elinewidth=0.6,
                    label=f"{inside.sum()} followers: estimate and bracket")  # fmt: skip
    # Followers the data put beyond the grid: drawn at its top, at their exact γ_c (the last grid γ where inf).
    beyond = np.isinf(found)
    shown = np.where(np.isfinite(exact[beyond]), exact[beyond], last)
    ax.scatter(shown, np.full(shown.size, last * 1.15), marker="^", s=10, color="C3",
               label=f"{beyond.sum()} 'beyond the grid' from data (γ_c = ∞ at the right edge)")  # fmt: skip
    ax.plot([first, last], [first, last], color="grey", lw=0.8, label="γ_c from data = γ_c")
    for g in gammas:
        ax.axhline(g, color="grey", lw=0.3, ls=":")
    ax.set(xscale="log", yscale="log", xlabel="exact critical discount γ_c (oracle)",
           ylabel="γ_c from data (certified grid gains, refined)",
           title="γ_c from the flight data against the model's")  # fmt: skip
    ax.legend(fontsize=7)
    return fig


def _regulator(plt, cols, gammas, manifest):
    take = slice(None, None, len(gammas))
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("regulator_gain_error", "K_f"), ("regulator_pi_error", "Π"), ("regulator_gamma_error", "Γ"),
                       ("regulator_bias", "bias [m]")):  # fmt: skip
        value = cols[key][take]
        value = np.log10(np.clip(value[np.isfinite(value)], 1e-16, None))
        if value.size:
            ax.hist(value, bins=30, histtype="step", label=f"{label} (max {10 ** value.max():.2g})")
    ax.set(xlabel="log10 of the relative error against the oracle, or of the bias ‖E ς‖ [m]", ylabel="followers",
           title="learned output regulator (law 9) against the model's")  # fmt: skip
    ax.legend(fontsize=7)
    return fig
