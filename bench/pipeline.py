"""Headline benchmark: random five-follower formations, the augmented 20-state tracking problem.

Side by side, in one run, on the same problems:

1. rfjax: data collection, learning and the stability check of A + B K_f, for the whole
   batch, in fixed-size chunks of draws (the last one padded, so nothing recompiles),
   spread over ``--devices`` CPU devices (default one per core), one host thread each,
   which dispatches a chunk before it fetches the last one's results;
   with each learner of ``--learners``: the four channels (CHANNEL_SETTINGS: 4 episodes,
   82 unknowns) and the paper's whole 290-unknown problem (TRACKING_SETTINGS: 30 episodes,
   problems learned 5 at a time);
2. the reference a user would otherwise write (bench/reference.py: solve_ivp with
   Kronecker accumulators per interval, numpy.linalg.lstsq per iteration), one agent at a
   time, on the first few problems, from the same initial states and exploration;
3. scipy.linalg.solve_continuous_are on every problem with the model known (the bar a
   model-free learner is held to): on the 20-state problem, and on its four channel
   problems (6, 6, 4 and 4 states).

Validation comes first: every learned gain against the oracle (core error bar 1e-5 for
paper-type followers), every status converged, the learned followers stable exactly where
the oracle's are. Then the timed passes: median of ``--repeats``. Compile time is
reported apart, and so is a check that neither new chunks nor a new γ recompile.

    python bench/pipeline.py                 # 100 draws (500 problems), a few minutes
    python bench/pipeline.py --draws 1000    # the 1,000-draw target

Policy iteration takes Newton steps with exact line search (``learn``'s ``line_search``, the
same gains in fewer iterations); ``--policy-steps plain`` times the paper's plain steps.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402  (sets OPENBLAS_NUM_THREADS and x64 before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import reference  # noqa: E402
import scipy.linalg as sl  # noqa: E402

from rfjax import blocks, channels, learner, oracle, rollout, rotorcraft  # noqa: E402
from rfjax.formation import N_REF  # noqa: E402
from rfjax.tracking import (  # noqa: E402
    CHANNEL_SETTINGS,
    PAPER_Q,
    PAPER_R,
    TRACKING_BLOCKS,
    TRACKING_SETTINGS,
    collect_tracking,
    random_initial_states,
)

FOLLOWERS = 5
ERROR_BAR = 1e-5  # core issue's bar for paper-type followers
N_STATE, N_INPUT = rotorcraft.N_STATE, rotorcraft.N_INPUT
CHUNKS_IN_FLIGHT = 2  # per device: the next chunk is dispatched while the last one computes


def chunk_key(data_key, chunk):
    return jax.random.fold_in(data_key, chunk)


def learned(data, structure, options):
    """The learner of ``structure`` on a chunk's data, with ``options`` (learn's batch_size and line_search)."""
    R, K0 = jnp.asarray(PAPER_R), jnp.zeros((N_INPUT, N_STATE + N_REF))
    if structure == "channels":
        return blocks.learn_blocks(data, TRACKING_BLOCKS, R, K0, **options)
    return learner.learn(data, R, K0, **options)


def run_chunk(params, gamma, key, structure, options):
    """Collection, learning and the stability check for one chunk of draws ``[c, 5]``."""
    result = learned(collect_tracking(params, PAPER_Q, [gamma], key=key, structure=structure), structure, options)
    return _at_the_gamma(params, result.K, result.status, result.stats.iterations)


@jax.jit
def _at_the_gamma(params, K, status, iterations):
    """The chunk's results at its one γ and the stability check of A + B K_f, one compiled call (run
    eagerly, building A and B alone cost a fifth of a problem's time)."""
    A, B, _ = rotorcraft.matrices(params)
    margin = oracle.closed_loop_abscissa(A, B, K[..., 0, :, :N_STATE])
    return K[..., 0, :, :], status[..., 0], iterations[..., 0], margin


def run_all(params, gamma, data_key, chunk_draws, devices, structure, options, timings=None):
    """Every chunk, round-robin over ``devices``, one host thread each; results gathered on the host.

    Each thread keeps its device busy, as the sweep's driver does: the chunks are sliced on
    the host, and a chunk is dispatched before the results of the one ahead of it are
    fetched (:data:`CHUNKS_IN_FLIGHT`). Before, each device waited on the host's Python
    between chunks: 0.91 of that time with it (200 draws, two devices, interleaved in one
    process). Only per-draw arrays come back, so memory is bounded by the chunks in flight.
    ``timings`` gets each chunk's share of the wall: the time since its thread's previous
    result (since the thread's start for its first).
    """
    draws = params.a1x.shape[0]
    chunks = -(-draws // chunk_draws)
    on_host = jax.device_get(params)
    padded = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], chunks * chunk_draws - draws, 0)]), on_host)
    results = [None] * chunks

    def worker(first, device):
        in_flight, last = [], time.perf_counter()

        def fetch():
            nonlocal last
            c, out = in_flight.pop(0)
            results[c] = [np.asarray(x) for x in out]
            now = time.perf_counter()
            if timings is not None:
                timings.append(now - last)
            last = now

        for c in range(first, chunks, len(devices)):
            part = jax.device_put(jax.tree.map(lambda x, c=c: x[c * chunk_draws : (c + 1) * chunk_draws], padded), device)
            in_flight.append((c, run_chunk(part, gamma, chunk_key(data_key, c), structure, options)))
            if len(in_flight) == CHUNKS_IN_FLIGHT:
                fetch()
        while in_flight:
            fetch()

    threads = [threading.Thread(target=worker, args=(i, d)) for i, d in enumerate(devices)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return [np.concatenate(field)[:draws] for field in zip(*results)]


def reference_inputs(params, gamma, data_key, chunk_draws, draw, follower):
    """The model, initial states and exploration rfjax used for problem (draw, follower)."""
    settings = TRACKING_SETTINGS
    c, local = divmod(draw, chunk_draws)
    k_x0, k_noise = jax.random.split(chunk_key(data_key, c))
    X0 = np.asarray(random_initial_states(k_x0, (chunk_draws, FOLLOWERS), settings.episodes))[local, follower]
    k_follower = jax.random.fold_in(k_noise, local * FOLLOWERS + follower)
    signals = [
        reference.exploration(*rollout.sinusoids(jax.random.fold_in(k_follower, e), 4, settings.noise_scale))
        for e in range(settings.episodes)
    ]
    one = jax.tree.map(lambda x: x[draw, follower], params)
    system = oracle.tracking_system(*rotorcraft.matrices(one), jnp.asarray(PAPER_Q))
    return [np.asarray(x) for x in system[:3]], X0, signals


def oracle_gains(params, gamma, chunk_draws):
    """The oracle's gains K [draws, 5, 4, 20] and closed-loop margins, chunk by chunk (memory bounded)."""
    gains, margins = [], []
    for start in range(0, params.a1x.shape[0], chunk_draws):
        A, B, C = rotorcraft.matrices(jax.tree.map(lambda x, s=start: x[s : s + chunk_draws], params))
        gain = oracle.tracking_lqr(A, B, C, PAPER_Q, PAPER_R, gamma)
        gains.append(np.asarray(gain.K))
        margins.append(np.asarray(oracle.closed_loop_abscissa(A, B, gain.K_f)))
    return np.concatenate(gains), np.concatenate(margins)


def scipy_are(systems, gamma):
    """K = -R⁻¹ Bᵀ D with D from scipy's CARE on (A - γ/2 I, B, Q̄, R), per problem, in a loop."""
    R = np.asarray(PAPER_R)
    out = []
    for A, B, Q_bar in systems:
        D = sl.solve_continuous_are(A - 0.5 * gamma * np.eye(A.shape[0]), B, Q_bar, R)
        out.append(-np.linalg.solve(R, B.T @ D))
    return np.array(out)


def scipy_are_channels(params, gamma):
    """The same gains from scipy's CARE on the four channel problems of each follower (6, 6, 4 and 4 states)."""
    A, B, C = (np.asarray(x) for x in rotorcraft.matrices(params))
    system = oracle.tracking_system(A, B, C, jnp.asarray(PAPER_Q))
    A_fs, B_fs, Q_bar = (np.asarray(x).reshape((-1,) + x.shape[-2:]) for x in (system.A, system.B, system.Q))
    out = np.zeros((A_fs.shape[0], N_INPUT, N_STATE + N_REF))
    for k in range(A_fs.shape[0]):
        for block in TRACKING_BLOCKS:
            s, u = np.asarray(block.states), np.asarray(block.inputs)
            A_b, B_b, Q_b, R_b = A_fs[k][np.ix_(s, s)], B_fs[k][np.ix_(s, u)], Q_bar[k][np.ix_(s, s)], PAPER_R[np.ix_(u, u)]
            D = sl.solve_continuous_are(A_b - 0.5 * gamma * np.eye(s.size), B_b, Q_b, R_b)
            out[k][np.ix_(u, s)] = -np.linalg.solve(R_b, B_b.T @ D)
    return out


def time_learner(structure, params, gamma, data_key, chunk_draws, devices, repeats, K_oracle, oracle_margin,
                 options):  # fmt: skip
    """Validate one learner against the oracle, then time its passes: its figures, or SystemExit if invalid."""
    problems = K_oracle.shape[0] * FOLLOWERS
    # Compile (one chunk per device, concurrently), then validate a whole pass against the oracle.
    first_chunks = jax.tree.map(lambda x: x[: chunk_draws * len(devices)], params)
    start = time.perf_counter()
    run_all(first_chunks, gamma, data_key, chunk_draws, devices, structure, options)
    first_call = time.perf_counter() - start
    steady = []
    K, status, iterations, margin = run_all(params, gamma, data_key, chunk_draws, devices, structure, options, steady)
    compile_s = first_call - float(np.median(steady))
    errors = oracle.gain_error(K, K_oracle)
    converged = status == learner.Status.CONVERGED
    same_stability = (margin < 0) == (oracle_margin < 0)
    print(
        f"{structure}: validation: ‖K - K_oracle‖/‖K_oracle‖ median {np.median(errors):.2e}, max {errors.max():.2e} "
        f"(bar {ERROR_BAR:g}), {converged.sum()}/{problems} converged, stability agrees with the oracle on "
        f"{same_stability.sum()}/{problems}, iterations {iterations.min()}..{iterations.max()}"
    )
    if not (errors.max() < ERROR_BAR and converged.all() and same_stability.all()):
        raise SystemExit(f"{structure}: validation failed: not timing")
    # Timed passes; then a new γ on one chunk must reuse the compiled code.
    sizes = (rollout.collect_batch._cache_size(), learner.learn._cache_size())
    passes, loads = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        run_all(params, gamma, data_key, chunk_draws, devices, structure, options)
        passes.append(time.perf_counter() - start)
        loads.append(os.getloadavg()[0])
    run_all(first_chunks, 2.0 * gamma, data_key, chunk_draws, devices, structure, options)
    no_recompile = sizes == (rollout.collect_batch._cache_size(), learner.learn._cache_size())
    per_problem = float(np.median(passes)) / problems
    print(f"{structure}: passes {[round(t, 2) for t in passes]} s, {per_problem * 1e3:.3f} ms per problem, "
          f"compile {compile_s:.1f} s")  # fmt: skip
    return {
        "s_per_problem": per_problem,
        "compile_s": compile_s,
        "pass_s": passes,
        "load_average_after_each_pass": loads,
        "seconds_for_1000_draws": per_problem * 1000 * FOLLOWERS,
        "no_recompile_across_chunks_and_gamma": bool(no_recompile),
        "median_error_vs_oracle": float(np.median(errors)),
        "max_error_vs_oracle": float(errors.max()),
        "mean_iterations": float(np.mean(iterations)),
        "K": K,
    }


def learner_flops(structure, iterations):
    """FLOPs of one problem's collection and learning by the leading terms (bench/_common.py)."""
    if structure == "full":
        flops = _common.problem_flops(
            20, 4, 4, TRACKING_SETTINGS.rows, TRACKING_SETTINGS.steps_per_interval, iterations,
            integrator=TRACKING_SETTINGS.integrator,
        )  # fmt: skip
        return {"collection": flops["collection"], "learning": flops["learning"]}
    settings = CHANNEL_SETTINGS
    sizes = [len(block.states) for block in TRACKING_BLOCKS]
    return {
        "collection": sum(
            _common.decoupled_collection_flops(
                n, 1, settings.rows, settings.steps_per_interval, integrator=settings.integrator
            )
            for n in sizes
        ),
        "learning": sum(
            _common.problem_flops(n, 1, 1, settings.rows, settings.steps_per_interval, iterations)["learning"] for n in sizes
        ),
    }


def time_parts(structure, params, gamma, data_key, chunk_draws, options, repeats):
    """Where one chunk's time goes on one device, each part compiled and timed on its own: ``(ms per
    problem, cores busy)`` by part (the cores: :func:`_common.cores_busy`; ms times cores is core time).

    Collection (``collect_tracking``), learning (``learn`` / ``learn_blocks``), of which the
    factorisation is the data matrix's QR (``learner._reduced``, timed alone) and the rest the
    policy iteration with its verdict; the stability check; and the oracle (the 20-state
    CARE in JAX, ``oracle.tracking_lqr``, or the four channel CAREs, ``channels.tracking_gains``).
    """
    part = jax.tree.map(lambda x: x[:chunk_draws], params)
    problems = chunk_draws * FOLLOWERS
    key = chunk_key(data_key, 0)
    A, B, C = rotorcraft.matrices(part)

    def collect(part):
        return collect_tracking(part, PAPER_Q, [gamma], key=key, structure=structure)

    data = collect(part)
    pieces = data if structure == "channels" else (data,)

    def learn(data):
        return learned(data, structure, options)

    @jax.jit
    def factorise(pieces):  # as learn runs it: blocks of one size together, batch_size problems at a time
        by_size = {}
        for piece in pieces:
            flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), piece._replace(gamma=None, max_abs_state=None))
            peak = jnp.broadcast_to(piece.max_abs_state[..., None], piece.delta_xx.shape[:3]).reshape(-1)
            by_size.setdefault(piece.delta_xx.shape[-1], []).append(flat._replace(max_abs_state=peak))
        groups = [jax.tree.map(lambda *x: jnp.concatenate(x), *group) for group in by_size.values()]
        return [learner._map_in_batches(learner._reduced, group, options["batch_size"]) for group in groups]

    K = learn(data).K[..., 0, :, :]
    if structure == "channels":
        solve_oracle = jax.jit(lambda A, B, C: channels.tracking_gains(A, B, C, jnp.diag(PAPER_Q), jnp.diag(PAPER_R), gamma))
    else:
        solve_oracle = jax.jit(lambda A, B, C: oracle.tracking_lqr(A, B, C, PAPER_Q, PAPER_R, gamma))
    stability = jax.jit(lambda A, B, K: oracle.closed_loop_abscissa(A, B, K[..., :N_STATE]))
    parts = {
        "collection": (collect, part),
        "learning": (learn, data),
        "factorisation": (factorise, pieces),
        "stability_check": (stability, A, B, K),
        "oracle": (solve_oracle, A, B, C),
    }
    out, cores = {}, {}
    for name, (fn, *fn_args) in parts.items():
        median, *_ = _common.timed(fn, *fn_args, repeats=repeats)
        out[name] = 1e3 * median / problems
        cores[name] = _common.cores_busy(fn, *fn_args, repeats=repeats)
    out["policy_iteration_and_verdict"] = out["learning"] - out["factorisation"]
    return out, cores


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--draws", type=int, default=100, help="five-follower draws (default 100 = 500 problems)")
    parser.add_argument("--chunk-draws", type=int, default=25, help="draws per compiled chunk (default 25 = 125 problems)")
    parser.add_argument("--gamma", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=3, help="timed passes over all draws (median reported)")
    parser.add_argument("--reference-problems", type=int, default=3, help="problems run through the NumPy/SciPy reference")
    parser.add_argument("--devices", type=int, default=os.cpu_count(), help="CPU devices, one host thread each")
    parser.add_argument("--learners", default="channels,full", help="which learners to time: channels, full or both")
    parser.add_argument("--learn-batch", type=int, default=50, help="channel problems learned together (batch_size)")
    parser.add_argument(
        "--full-learn-batch", type=int, default=5,
        help="290-unknown problems learned together (batch_size; 0.90x the time of one at a time, bench/README.md)",
    )  # fmt: skip
    parser.add_argument(
        "--policy-steps", choices=("line-search", "plain"), default="line-search",
        help="policy iteration: Newton steps with exact line search (default) or the paper's plain steps",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    structures = [part.strip() for part in args.learners.split(",") if part.strip()]
    if not structures or set(structures) - {"channels", "full"}:
        parser.error(f"--learners: a comma-separated list of channels and full, got {args.learners!r}")

    _common.use_cpu_devices(args.devices)
    env = _common.print_environment()
    devices = jax.devices()
    params_key, data_key = jax.random.split(jax.random.PRNGKey(args.seed))
    params = rotorcraft.sample(params_key, args.draws, FOLLOWERS)
    problems = args.draws * FOLLOWERS
    chunk_draws = min(args.chunk_draws, args.draws)
    K_oracle, oracle_margin = oracle_gains(params, args.gamma, chunk_draws)
    line_search = args.policy_steps == "line-search"
    options = {
        "channels": dict(batch_size=args.learn_batch, line_search=line_search),
        "full": dict(batch_size=args.full_learn_batch, line_search=line_search),
    }
    timed = {
        structure: time_learner(
            structure,
            params,
            args.gamma,
            data_key,
            chunk_draws,
            devices,
            args.repeats,
            K_oracle,
            oracle_margin,
            options[structure],
        )  # fmt: skip
        for structure in structures
    }
    rss = _common.peak_rss_mb()
    splits = {
        structure: time_parts(structure, params, args.gamma, data_key, chunk_draws, options[structure], args.repeats)
        for structure in structures
    }
    for structure, (split, cores) in splits.items():
        print(f"{structure}: where the time goes (ms per problem, one device): "
              + ", ".join(f"{k} {v:.3f}" for k, v in split.items()))  # fmt: skip
        print(f"{structure}: cores busy on that one device: " + ", ".join(f"{k} {v:.2f}" for k, v in cores.items()))

    # The reference, one agent at a time, on the 290-unknown problem (its own 30 episodes).
    ref_times, ref_errors, ref_vs_rfjax = [], [], []
    K_rfjax = timed[structures[0]]["K"]
    for i in range(min(args.reference_problems, problems)):
        draw, follower = divmod(i, FOLLOWERS)
        (Af, Bf, Cf), X0, signals = reference_inputs(params, args.gamma, data_key, chunk_draws, draw, follower)
        start = time.perf_counter()
        K_ref, _, _ = reference.learn_agent(
            Af, Bf, Cf, PAPER_Q, PAPER_R, np.zeros((N_INPUT, N_STATE + N_REF)), X0, signals, args.gamma,
            TRACKING_SETTINGS.interval, TRACKING_SETTINGS.intervals,
        )  # fmt: skip
        ref_times.append(time.perf_counter() - start)
        ref_errors.append(float(oracle.gain_error(K_ref, K_oracle[draw, follower])))
        ref_vs_rfjax.append(float(oracle.gain_error(K_ref, K_rfjax[draw, follower])))
    numpy_s = float(np.median(ref_times))
    print(f"reference: {[round(t, 2) for t in ref_times]} s per problem, error vs oracle ≤ {max(ref_errors):.1e}")

    # The model-based solver, per problem: the 20-state problem, and its four channels.
    system = oracle.tracking_system(*rotorcraft.matrices(params), jnp.asarray(PAPER_Q))
    systems = list(zip(*(np.asarray(x).reshape((problems,) + x.shape[2:]) for x in (system.A, system.B, system.Q))))
    are_passes, channel_passes = [], []
    for _ in range(args.repeats):
        start = time.perf_counter()
        K_are = scipy_are(systems, args.gamma)
        are_passes.append(time.perf_counter() - start)
        start = time.perf_counter()
        K_are_channels = scipy_are_channels(params, args.gamma)
        channel_passes.append(time.perf_counter() - start)
    are_s = float(np.median(are_passes)) / problems
    are_channels_s = float(np.median(channel_passes)) / problems
    are_errors = oracle.gain_error(K_are.reshape(K_oracle.shape), K_oracle)
    are_channel_errors = oracle.gain_error(K_are_channels.reshape(K_oracle.shape), K_oracle)
    print(f"scipy CARE: {are_s * 1e3:.3f} ms per problem (20 states), {are_channels_s * 1e3:.3f} ms (four channels); "
          f"error vs oracle ≤ {are_errors.max():.1e}, {are_channel_errors.max():.1e}")  # fmt: skip

    result = {"agent_problems": problems}
    if "full" in timed:
        full = timed["full"]
        flops = _common.problem_flops(20, 4, 4, TRACKING_SETTINGS.rows, TRACKING_SETTINGS.steps_per_interval,
                                      full["mean_iterations"], integrator=TRACKING_SETTINGS.integrator)  # fmt: skip
        rate = _common.matmul_rate()
        result.update({
            "rfjax_s_per_problem": full["s_per_problem"],
            "speedup_vs_numpy": numpy_s / full["s_per_problem"],
            "ratio_to_scipy_are": full["s_per_problem"] / are_s,
            "compile_s": full["compile_s"],
            "rfjax_pass_s": full["pass_s"],
            "load_average_after_each_pass": full["load_average_after_each_pass"],
            "seconds_for_1000_draws_at_this_rate": full["seconds_for_1000_draws"],
            "no_recompile_across_chunks_and_gamma": full["no_recompile_across_chunks_and_gamma"],
            "median_error_rfjax_vs_oracle": full["median_error_vs_oracle"],
            "max_error_rfjax_vs_oracle": full["max_error_vs_oracle"],
            "mean_iterations": full["mean_iterations"],
            "flops_per_problem": flops,
            "achieved_gflops": flops["total"] / full["s_per_problem"] / 1e9,
            "matmul_gflops": rate,
            "flop_limit_s_per_problem": flops["total"] / (rate * 1e9),
        })  # fmt: skip
    if "channels" in timed:
        ch = timed["channels"]
        result.update({
            "channels_s_per_problem": ch["s_per_problem"],
            "channels_ratio_to_scipy_are": ch["s_per_problem"] / are_s,
            "channels_ratio_to_scipy_are_channels": ch["s_per_problem"] / are_channels_s,
            "channels_seconds_for_1000_draws": ch["seconds_for_1000_draws"],
            "channels_speedup_vs_numpy": numpy_s / ch["s_per_problem"],
            "channels_compile_s": ch["compile_s"],
            "channels_pass_s": ch["pass_s"],
            "channels_load_average_after_each_pass": ch["load_average_after_each_pass"],
            "channels_no_recompile_across_chunks_and_gamma": ch["no_recompile_across_chunks_and_gamma"],
            "channels_median_error_vs_oracle": ch["median_error_vs_oracle"],
            "channels_max_error_vs_oracle": ch["max_error_vs_oracle"],
            "channels_mean_iterations": ch["mean_iterations"],
        })  # fmt: skip
    for structure, (split, cores) in splits.items():
        flops = learner_flops(structure, timed[structure]["mean_iterations"])
        result[f"{structure}_time_split_ms_per_problem"] = split
        result[f"{structure}_cores_busy_by_part"] = cores
        result[f"{structure}_flops_per_problem"] = flops
        result[f"{structure}_achieved_gflops_by_part"] = {
            part: flops[part] / (split[part] * 1e-3) / 1e9 for part in ("collection", "learning")
        }
    if len(timed) == 2:
        result["full_over_channels_time"] = timed["full"]["s_per_problem"] / timed["channels"]["s_per_problem"]
    result.update({
        "numpy_s_per_problem": numpy_s,
        "scipy_are_s_per_problem": are_s,
        "scipy_are_channels_s_per_problem": are_channels_s,
        "peak_rss_mb": rss,
        "gamma": args.gamma,
        "policy_steps": args.policy_steps,
        "draws": args.draws,
        "chunk_problems": chunk_draws * FOLLOWERS,
        "learn_batch": {structure: options[structure]["batch_size"] for structure in structures},
        "devices": len(devices),
        "reference_problems": len(ref_times),
        "reference_s": ref_times,
        "max_error_reference_vs_oracle": max(ref_errors),
        f"max_error_reference_vs_rfjax_{structures[0]}": max(ref_vs_rfjax),
        "max_error_scipy_are_vs_oracle": float(are_errors.max()),
        "max_error_scipy_are_channels_vs_oracle": float(are_channel_errors.max()),
        "environment": env,
    })  # fmt: skip
    _common.print_json(result)
    return result


if __name__ == "__main__":
    main()
