"""How cost grows with the work: batch size, discount factors per trajectory, state dimension.

Three sweeps, each validated against the oracle before it is timed (core error bars: 1e-5
for paper-type followers, 1e-6 for ordinary plants), each point the median of
``--repeats`` timed calls after a compiling call, collection and learning timed apart:

- batch: random rotorcraft followers (augmented 20-state tracking problem, one γ) in one
  compiled call of ``collect_tracking`` and one of ``learn``, for batch sizes 1 .. 256
  (``--batches`` up to 4096; about 3.5 MB of memory per problem);
- gammas: a fixed batch, G discount factors sharing each trajectory (per problem and γ);
- dimension: random stable plants with n = 4 .. 30 states and m = max(1, n // 4) inputs,
  learned by ``collect_batch`` + ``learn`` with ``lqr.data_settings`` (as ``learn_lqr``
  does), where the unknowns grow like n²; with the FLOP model of bench/_common.py and the
  measured matmul rate, the achieved fraction of the machine's FLOP limit.

    python bench/scaling.py                       # a few minutes
    python bench/scaling.py --batches 1,4,16,64,256,1024,4096 --gammas 1,2,4,8,16 --dims 4,8,12,16,20,24,30
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402  (sets OPENBLAS_NUM_THREADS and x64 before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfjax import learner, lqr, oracle, rollout, rotorcraft  # noqa: E402
from rfjax.formation import N_REF  # noqa: E402
from rfjax.tracking import PAPER_Q, PAPER_R, TRACKING_SETTINGS, collect_tracking  # noqa: E402

TRACKING_BAR, PLANT_BAR = 1e-5, 1e-6


def split_timing(collect, learn, repeats):
    """Median collection and learning times (and first-call times), the data and the result."""
    t_collect, _, first_collect, data = _common.timed(collect, repeats=repeats)
    t_learn, _, first_learn, result = _common.timed(lambda: learn(data), repeats=repeats)
    return t_collect, t_learn, first_collect + first_learn - t_collect - t_learn, data, result


def followers(count):
    """``count`` random followers as a flat batch ``[count]``."""
    params = rotorcraft.sample(jax.random.PRNGKey(0), math.ceil(count / 5), 5)
    return jax.tree.map(lambda x: x.reshape(-1)[:count], params)


def tracking_point(count, gammas, repeats):
    params = followers(count)
    R, K0 = jnp.asarray(PAPER_R), jnp.zeros((rotorcraft.N_INPUT, rotorcraft.N_STATE + N_REF))
    t_c, t_l, compile_s, _, result = split_timing(
        lambda: collect_tracking(params, PAPER_Q, gammas, key=jax.random.PRNGKey(1)),
        lambda data: learner.learn(data, R, K0),
        repeats,
    )
    A, B, C = rotorcraft.matrices(params)
    gain = oracle.tracking_lqr(A[:, None], B[:, None], C[:, None], PAPER_Q, PAPER_R, jnp.asarray(gammas))
    error = float(oracle.gain_error(result.K, gain.K).max())
    converged = bool(np.all(np.asarray(result.status) == learner.Status.CONVERGED))
    if error > TRACKING_BAR or not converged:
        raise SystemExit(f"validation failed at batch {count}, G = {len(gammas)}: error {error:.2e}, converged {converged}")
    work = count * len(gammas)
    return {
        "collect_s_per_problem": t_c / work,
        "learn_s_per_problem": t_l / work,
        "total_s_per_problem": (t_c + t_l) / work,
        "compile_s": compile_s,
        "max_error": error,
        "mean_iterations": float(np.mean(np.asarray(result.stats.iterations))),
        "peak_rss_mb": _common.peak_rss_mb(),
    }


def stable_plants(seed, count, n, m):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(count, n, n)) / np.sqrt(n)
    A -= (np.max(np.linalg.eigvals(A).real, axis=-1) + rng.uniform(0.2, 1.0, count))[:, None, None] * np.eye(n)
    return A, rng.normal(size=(count, n, m)) / np.sqrt(n)


def dimension_point(n, count, gamma, repeats, rate):
    m = max(1, n // 4)
    A, B = stable_plants(n, count, n, m)
    Q, R = np.eye(n), np.eye(m)
    loop_rate = max(float(np.max(np.abs(np.linalg.eigvals(A)))), rollout.OMEGA_MAX)
    settings = lqr.data_settings(n, m, loop_rate)
    X0 = jax.random.normal(jax.random.PRNGKey(n), (count, settings.episodes, n), jnp.float64)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(2), i))(jnp.arange(count))
    Aj, Bj, Qj, Rj = (jnp.asarray(x) for x in (A, B, np.broadcast_to(Q, (count, n, n)), np.broadcast_to(R, (count, m, m))))
    K0 = jnp.zeros((count, m, n))

    def collect():
        return rollout.collect_batch(
            Aj, Bj, jnp.broadcast_to(jnp.eye(n), (count, n, n)), Qj, K0, X0, jnp.full((count, 1), gamma), keys,
            jnp.full(count, settings.dt), jnp.full(count, settings.noise_scale),
            steps_per_interval=settings.steps_per_interval, intervals=settings.intervals,
        )  # fmt: skip

    t_c, t_l, compile_s, _, result = split_timing(collect, lambda data: learner.learn(data, Rj, K0), repeats)
    K_oracle = oracle.discounted_lqr(A, B, Q, R, gamma)[1]
    error = float(oracle.gain_error(result.K[:, 0], K_oracle).max())
    converged = bool(np.all(np.asarray(result.status) == learner.Status.CONVERGED))
    if error > PLANT_BAR or not converged:
        raise SystemExit(f"validation failed at n = {n}: error {error:.2e}, converged {converged}")
    iterations = float(np.mean(np.asarray(result.stats.iterations)))
    flops = _common.problem_flops(
        n, m, n, settings.rows, settings.steps_per_interval, iterations, integrator=settings.integrator
    )
    return {
        "m": m,
        "unknowns": n * (n + 1) // 2 + m * n,
        "rows": settings.rows,
        "steps_per_interval": settings.steps_per_interval,
        "collect_s_per_problem": t_c / count,
        "learn_s_per_problem": t_l / count,
        "compile_s": compile_s,
        "max_error": error,
        "mean_iterations": iterations,
        "flops_per_problem": flops["total"],
        "collect_gflops": flops["collection"] / (t_c / count) / 1e9,
        "learn_gflops": flops["learning"] / (t_l / count) / 1e9,
        "fraction_of_matmul_rate": flops["total"] / ((t_c + t_l) / count) / 1e9 / rate,
    }


def kernel_rates(repeats):
    """GFLOP/s of the kernels that bound one tracking problem, each as rfjax runs it (one problem at a time)."""
    key = jax.random.PRNGKey(0)

    def rate(flops, fn, *args):
        median, *_ = _common.timed(jax.jit(fn), *args, repeats=repeats)
        return {"ms": median * 1e3 / 16, "gflops": 16 * flops / median / 1e9}

    def qr_flops(r, c):
        k = min(r, c)
        return 4 * r * c * k - 2 * (r + c) * k * k + 4 * k**3 / 3

    one_at_a_time = partial(jax.lax.map, lambda z: jnp.linalg.qr(z, mode="r"))
    data = jax.random.normal(key, (16, 390, 501))
    reduced = jax.random.normal(key, (16, 180, 81))
    stages = jax.random.normal(key, (16, 30, 80, 20))
    return {
        "data_qr_390x501": rate(qr_flops(390, 501), one_at_a_time, data),
        "reduced_qr_180x81": rate(qr_flops(180, 81), one_at_a_time, reduced),
        "episode_gram_30x(20x80x20)": rate(
            2 * 30 * 80 * 20 * 20, partial(jax.lax.map, lambda s: jnp.einsum("eki,ekj->eij", s, s)), stages
        ),
    }


def ints(text):
    return [int(x) for x in text.split(",")]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=ints, default=[1, 16, 256], help="batch sizes (problems per call)")
    parser.add_argument("--gammas", type=ints, default=[1, 4, 16], help="discount factors sharing a trajectory")
    parser.add_argument("--gamma-batch", type=int, default=20, help="problems per call in the γ sweep")
    parser.add_argument("--dims", type=ints, default=[4, 8, 12, 20, 30], help="state dimensions n")
    parser.add_argument("--dim-batch", type=int, default=8, help="plants per call in the dimension sweep")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    env = _common.print_environment()
    rate = _common.matmul_rate()
    print(f"float64 matmul rate: {rate:.1f} GFLOP/s")
    kernels = kernel_rates(args.repeats)
    for name, k in kernels.items():
        print(f"  {name}: {k['ms']:.3f} ms, {k['gflops']:.1f} GFLOP/s")
    out = {"environment": env, "matmul_gflops": rate, "kernels": kernels, "batch": {}, "gammas": {}, "dimension": {}}
    tracking_flops = _common.problem_flops(
        20, 4, 4, TRACKING_SETTINGS.rows, TRACKING_SETTINGS.steps_per_interval, 21,
        integrator=TRACKING_SETTINGS.integrator,
    )  # fmt: skip

    print("\nper-problem time against batch size (tracking problem, γ = 0.1)")
    print(f"{'batch':>6} {'collect ms':>11} {'learn ms':>9} {'total ms':>9} {'compile s':>10} {'RSS MB':>7}")
    for b in args.batches:
        start = time.perf_counter()
        p = tracking_point(b, [0.1], args.repeats)
        out["batch"][b] = p
        print(f"{b:>6} {p['collect_s_per_problem'] * 1e3:>11.2f} {p['learn_s_per_problem'] * 1e3:>9.2f} "
              f"{p['total_s_per_problem'] * 1e3:>9.2f} {p['compile_s']:>10.1f} {p['peak_rss_mb']:>7.0f}"
              f"   ({time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip
    best = min(p["total_s_per_problem"] for p in out["batch"].values())
    out["tracking_flops_per_problem"] = tracking_flops
    out["tracking_fraction_of_matmul_rate"] = tracking_flops["total"] / best / 1e9 / rate

    print(f"\nper (problem, γ) time against γ per trajectory (batch {args.gamma_batch})")
    print(f"{'G':>4} {'collect ms':>11} {'learn ms':>9} {'total ms':>9}")
    for G in args.gammas:
        p = tracking_point(args.gamma_batch, list(np.geomspace(0.05, 2.0, G)) if G > 1 else [0.1], args.repeats)
        out["gammas"][G] = p
        print(f"{G:>4} {p['collect_s_per_problem'] * 1e3:>11.2f} {p['learn_s_per_problem'] * 1e3:>9.2f} "
              f"{p['total_s_per_problem'] * 1e3:>9.2f}", flush=True)  # fmt: skip

    print(f"\nper-problem time against state dimension (random stable plants, batch {args.dim_batch}, γ = 0.1)")
    print(f"{'n':>3} {'m':>2} {'unknowns':>8} {'rows':>5} {'collect ms':>11} {'learn ms':>9} {'MFLOP':>7} "
          f"{'coll GF/s':>9} {'learn GF/s':>10} {'of peak':>7}")  # fmt: skip
    for n in args.dims:
        p = dimension_point(n, args.dim_batch, 0.1, args.repeats, rate)
        out["dimension"][n] = p
        print(f"{n:>3} {p['m']:>2} {p['unknowns']:>8} {p['rows']:>5} {p['collect_s_per_problem'] * 1e3:>11.2f} "
              f"{p['learn_s_per_problem'] * 1e3:>9.2f} {p['flops_per_problem'] / 1e6:>7.1f} {p['collect_gflops']:>9.2f} "
              f"{p['learn_gflops']:>10.2f} {p['fraction_of_matmul_rate']:>7.1%}", flush=True)  # fmt: skip
    out["peak_rss_mb"] = _common.peak_rss_mb()
    _common.print_json(out)
    return out


if __name__ == "__main__":
    main()
