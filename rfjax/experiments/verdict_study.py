"""How far to trust the learner's verdict: status, rank, cond and the error estimate on problems nobody tuned.

A randomised family with the truth known: random plants (n from 2 to 12 states, 1 to 3
inputs, some open-loop unstable and started from a stabilising K0 of a wrong model),
random discount factors, data windows from far too short to ample, and white measurement
noise on the recorded X, u and e of standard deviation 0 or 1e-8 .. 1e-2 (the signals are
of order one: standard-normal initial states, exploration of RMS 1). For every problem:
the learned gain's error against the model-based oracle, the learner's status and
estimate, and numpy's SVD of the same regressor (rank and condition number).

    rfjax verdict --out runs/verdict          # summary.json, rows.json and the figure

A second family asks the same of the block learner on a partition the plant only nearly
has: random block plants coupled across their partition, in A or in B, by a known amount
from 0 to 1e-2, learned block by block (``learn_lqr(..., blocks=...)``) from 2 to 8
episodes with noise 0 to 1e-6. Its truth is the coupled plant's own optimal gain, which
the blocks' gain misses by about the coupling: `converged` must hold only where that miss
is within the accuracy.

    rfjax verdict --partitions --out runs/partitions   # partitions_summary.json, partitions_rows.json

The test suite runs smaller families (tests/test_verdict.py, tests/test_blocks.py) with the same code.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

# Window: (rows as a multiple of the unknowns, episodes, interval [s]).
WINDOWS = {
    "far too short": (0.6, 1, 0.02),
    "short": (1.0, 1, 0.02),
    "tight": (1.3, 1, 0.05),
    "ample": (3.0, 4, None),
}
NOISE_LEVELS = (0.0, 1e-8, 1e-6, 1e-4, 1e-2)
STATES = (2, 4, 6, 9, 12)
REDRAWS = 20  # rounds of drawing again the plants whose truth the oracle cannot give (see family)
# The partition family: (state counts, input counts) of the blocks; couplings across the partition; the data.
PARTITION_SHAPES = (((3, 2), (1, 1)), ((4, 4, 2), (1, 2, 1)), ((2, 2, 2, 2), (1, 1, 1, 1)), ((6, 6, 4, 4), (1, 1, 1, 1)))
COUPLINGS = (0.0, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
PARTITION_EPISODES = (2, 4, 8)
PARTITION_NOISE = (0.0, 1e-8, 1e-6)


class Family(NamedTuple):
    """A batch of random LQR problems ``[count]`` of one shape, with the learner's settings."""

    A: np.ndarray  # [count, n, n]
    B: np.ndarray  # [count, n, m]
    R: np.ndarray  # [count, m, m]
    K0: np.ndarray  # [count, m, n]
    gamma: np.ndarray  # [count]
    K_true: np.ndarray  # [count, m, n]  the oracle's gain for Q = I at gamma: the truth
    noise: np.ndarray  # [count]  standard deviation on every recorded signal
    intervals: int
    episodes: int
    interval: float | None


def family(seed: int, n: int, window: str, count: int, noise_levels=NOISE_LEVELS) -> Family:
    """``count`` random problems with n states; the noise levels cycle over the batch.

    A plant whose truth the oracle cannot give (its CARE, for K0 or for the learned
    problem, has no accurate solution: a nearly uncontrollable direction makes ‖P‖ ~ 1e10)
    is drawn again, after every other draw, so a family that needs no redraw is what it was.
    """
    import rfjax

    rng = np.random.default_rng([seed, n, list(WINDOWS).index(window)])
    m = int(rng.integers(1, min(3, n) + 1))
    A, B, R, K0 = _plants(rng, n, m, count)
    gamma = rng.uniform(0.0, 1.0, count)
    for _ in range(REDRAWS):
        truth = np.asarray(rfjax.discounted_lqr(A, B, np.eye(n), R, gamma)[1])
        unsolved = ~np.all(np.isfinite(K0), axis=(-2, -1)) | ~np.all(np.isfinite(truth), axis=(-2, -1))
        if not unsolved.any():
            break
        A[unsolved], B[unsolved], R[unsolved], K0[unsolved] = _plants(rng, n, m, int(unsolved.sum()))
    else:
        raise RuntimeError(f"verdict family (seed {seed}, n {n}, {window}): no solvable plant in {REDRAWS} redraws")
    noise = np.resize(np.asarray(noise_levels, float), count)
    factor, episodes, interval = WINDOWS[window]
    unknowns = n * (n + 1) // 2 + m * n
    return Family(A, B, R, K0, gamma, truth, noise, max(episodes, int(np.ceil(factor * unknowns))), episodes, interval)


def _plants(rng, n: int, m: int, count: int):
    """``count`` random plants ``(A, B, R, K0)``: open-loop abscissa in [-1, 0.5], and K0 the LQR gain of a
    model 20 % off where that stabilises the plant, the plant's own LQR gain otherwise (NaN where none is found)."""
    import rfjax

    A = rng.normal(size=(count, n, n)) / np.sqrt(n)
    shift = np.max(np.linalg.eigvals(A).real, axis=-1) - rng.uniform(-0.5, 1.0, count)  # abscissa in [-1, 0.5]
    A -= shift[:, None, None] * np.eye(n)
    B = rng.normal(size=(count, n, m))
    R = np.stack([np.diag(rng.uniform(0.5, 2.0, m)) for _ in range(count)])
    # K0: the LQR gain of a model 20 % off, as a user without the model might have it.
    wrong = A * (1.0 + 0.2 * rng.standard_normal(A.shape))
    undiscounted = np.zeros(count)  # an array γ, as the truth's: one compiled program for both
    K0 = np.asarray(rfjax.discounted_lqr(wrong, B, 10.0 * np.eye(n), R, undiscounted)[1])
    finite = np.all(np.isfinite(K0), axis=(-2, -1))
    K0 = np.where(finite[:, None, None], K0, 0.0)
    stable = finite & (np.max(np.linalg.eigvals(A + B @ K0).real, axis=-1) < 0)
    own = np.asarray(rfjax.discounted_lqr(A, B, 10.0 * np.eye(n), R, undiscounted)[1])
    return A, B, R, np.where(stable[:, None, None], K0, own)


def numpy_rank_cond(M: np.ndarray) -> tuple[int, float]:
    """numpy's verdict on a regressor: matrix_rank and cond of M scaled to unit column norms.

    With fewer rows than columns, M has a null space: its condition number as a map of the
    unknowns is infinite (numpy's ``cond`` would use only the first N singular values).
    """
    norms = np.linalg.norm(M, axis=0)
    scaled = M / np.where(norms > 0, norms, 1.0)
    sv = np.linalg.svd(scaled, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if M.shape[0] >= M.shape[1] and sv[-1] > 0 else np.inf
    return int(np.linalg.matrix_rank(scaled)), cond


def numpy_verdicts(data, K, R) -> tuple[np.ndarray, np.ndarray]:
    """numpy's rank and condition number (:func:`numpy_rank_cond`) of each problem's regressor at ``K [count, m, n]``.

    ``data`` as ``learn_lqr`` returns it (one γ per problem, ``[count, 1, ...]``), ``R [count, m, m]``.
    """
    import jax

    from rfjax import learner

    # Every problem's regressor from one compiled call (one at a time, each of its operations compiled anew).
    problems = jax.tree.map(lambda x: x[:, 0] if x.ndim > 1 else x, data._replace(gamma=data.gamma[:, 0]))
    regressors = np.asarray(jax.jit(jax.vmap(learner.regressor))(problems, K, R)[0])
    ranks, conds = zip(*(numpy_rank_cond(M) for M in regressors))
    return np.array(ranks), np.array(conds)


def evaluate(f: Family, key, method: str = "qr") -> list[dict]:
    """Learn every problem of ``f``; one row per problem with the truth, the verdict and numpy's SVD."""
    import rfjax

    count, n, _ = f.A.shape
    Q = np.eye(n)
    noise = rfjax.MeasurementNoise(*(np.broadcast_to(f.noise[:, None], (count, k)) for k in (n, f.B.shape[-1], n)))
    result, data = rfjax.learn_lqr(
        f.A, f.B, Q, f.R, f.gamma, key=key, K0=f.K0, intervals=f.intervals, episodes=f.episodes, interval=f.interval,
        measurement_noise=noise, method=method, return_data=True,
    )  # fmt: skip
    error = np.asarray(rfjax.oracle.gain_error(result.K, f.K_true))
    ranks, conds = numpy_verdicts(data, result.K, f.R)
    rows = []
    for i in range(count):
        rows.append(
            {
                "n": n,
                "m": int(f.B.shape[-1]),
                "gamma": float(f.gamma[i]),
                "noise": float(f.noise[i]),
                "rows": int(data.delta_xx.shape[-2]),
                "status": rfjax.status_name(result.status[i]),
                "gain_error": float(error[i]),
                "error_estimate": float(result.stats.error_estimate[i]),
                "residual": float(result.stats.residual[i]),
                "rank": int(result.stats.rank[i]),
                "unknowns": int(result.stats.unknowns[i]),
                "cond": float(result.stats.cond[i]),
                "numpy_rank": int(ranks[i]),
                "numpy_cond": float(conds[i]),
                "identifiable": int(np.sum(result.identifiable[i])),
            }
        )
    return rows


def run_family(seed: int = 0, count: int = 20, states=STATES, windows=tuple(WINDOWS)) -> list[dict]:
    import jax

    rows = []
    for n in states:
        for w, window in enumerate(windows):
            for row in evaluate(family(seed, n, window, count), jax.random.PRNGKey(1000 * n + w)):
                rows.append({"window": window, **row})
        # The windows of one size share the oracle's compiled programs (a third of a group's
        # compile time); the next size needs none of them, and each keeps memory maps (a
        # process may hold 65 530 of them, vm.max_map_count).
        jax.clear_caches()
    return rows


def summarise(rows: list[dict]) -> dict:
    """The verdict's accuracy: what `converged` guarantees, and how rank and cond compare with numpy's."""
    err = np.array([r["gain_error"] for r in rows])
    est = np.array([r["error_estimate"] for r in rows])
    status = np.array([r["status"] for r in rows])
    converged = status == "converged"
    rank_agrees = np.array([r["rank"] == r["numpy_rank"] for r in rows])
    # Beyond 1/ε ≈ 4.5e15 a condition number only says "singular": compare below 1e14.
    comparable = np.array([r["numpy_cond"] < 1e14 for r in rows])
    cond_ratio = np.array([r["cond"] / r["numpy_cond"] for r in rows])[comparable]
    determined = np.array([r["identifiable"] == r["m"] * r["n"] for r in rows])
    finite = np.isfinite(err) & np.isfinite(est) & (err > 0) & determined
    noise = np.array([r["noise"] for r in rows])
    window = np.array([r["window"] for r in rows])
    return {
        "problems": len(rows),
        "status_counts": {s: int(np.sum(status == s)) for s in sorted(set(status))},
        "converged_max_gain_error": float(np.max(err[converged])) if converged.any() else None,
        "not_converged_with_error_above_1e-4": int(np.sum(~converged & (err > 1e-4))),
        "converged_with_error_above_1e-4": int(np.sum(converged & (err > 1e-4))),
        "estimate_over_error_quantiles": {
            q: float(np.quantile(est[finite] / err[finite], q)) for q in (0.01, 0.1, 0.5, 0.9, 0.99)
        },
        "rank_agrees_with_numpy": float(np.mean(rank_agrees)),
        "cond_ratio_to_numpy_below_1e14": {"min": float(np.min(cond_ratio)), "max": float(np.max(cond_ratio))},
        "median_gain_error_by_noise": {
            name: {str(lv): float(np.median(err[(noise == lv) & (window == name)])) for lv in sorted(set(noise))}
            for name in WINDOWS
        },
    }


class PartitionFamily(NamedTuple):
    """Block plants ``[count]`` of one partition, each coupled across it by a known amount in A or in B."""

    A: np.ndarray  # [count, n, n]
    B: np.ndarray  # [count, n, m]
    gamma: np.ndarray  # [count]
    coupling: np.ndarray  # [count]  scale of the entries across the partition (coupling × standard normal)
    coupled: np.ndarray  # [count]  "A" or "B": the matrix that couples the blocks
    K_true: np.ndarray  # [count, m, n]  the coupled plant's optimal gain for Q = I, R = I at gamma
    blocks: tuple  # the partition the learner is told, as rfjax.data.Block


def _block_diagonal(rng, count: int, rows, cols) -> np.ndarray:
    """``count`` block-diagonal matrices of standard normal blocks ``rows[k] × cols[k]``."""
    out = np.zeros((count, sum(rows), sum(cols)))
    for r0, c0, r, c in zip(np.cumsum((0, *rows)), np.cumsum((0, *cols)), rows, cols):
        out[:, r0 : r0 + r, c0 : c0 + c] = rng.normal(size=(count, r, c))
    return out


def partition_family(seed: int, sizes, inputs, count: int, couplings=COUPLINGS) -> PartitionFamily:
    """``count`` random plants per coupling level: blocks of ``sizes`` states and ``inputs`` inputs (standard
    normal entries), coupled across the partition in A or in B (drawn for each plant) by that level times
    standard normal entries, then shifted to an open-loop abscissa of -0.5 (K0 = 0 admissible for γ < 1);
    γ uniform in [0, 1)."""
    import rfjax
    from rfjax.data import Block

    rng = np.random.default_rng([seed, *sizes, *inputs])
    n, m = sum(sizes), sum(inputs)
    state_owner, input_owner = np.repeat(np.arange(len(sizes)), sizes), np.repeat(np.arange(len(inputs)), inputs)
    coupling = np.repeat(np.asarray(couplings, float), count)
    coupled = np.where(rng.integers(0, 2, coupling.size) == 0, "A", "B")
    A = _block_diagonal(rng, coupling.size, sizes, sizes)
    B = _block_diagonal(rng, coupling.size, sizes, inputs)
    across_A = state_owner[:, None] != state_owner[None, :]  # the entries the partition says are zero
    across_B = state_owner[:, None] != input_owner[None, :]
    A += np.where(coupled == "A", coupling, 0.0)[:, None, None] * rng.normal(size=A.shape) * across_A
    B += np.where(coupled == "B", coupling, 0.0)[:, None, None] * rng.normal(size=B.shape) * across_B
    A -= (np.max(np.linalg.eigvals(A).real, axis=-1) + 0.5)[:, None, None] * np.eye(n)
    gamma = rng.uniform(0.0, 1.0, coupling.size)
    K_true = np.asarray(rfjax.discounted_lqr(A, B, np.eye(n), np.eye(m), gamma)[1])
    blocks = tuple(
        Block(tuple(range(s0, s0 + k)), tuple(range(u0, u0 + j)))
        for s0, u0, k, j in zip(np.cumsum((0, *sizes)).tolist(), np.cumsum((0, *inputs)).tolist(), sizes, inputs)
    )
    return PartitionFamily(A, B, gamma, coupling, coupled, K_true, blocks)


def evaluate_partition(f: PartitionFamily, key, episodes: int, noise: float) -> list[dict]:
    """Learn every plant of ``f`` block by block from ``episodes`` episodes with measurement noise ``noise``."""
    import rfjax

    n, m = f.B.shape[-2:]
    result = rfjax.learn_lqr(
        f.A, f.B, np.eye(n), np.eye(m), f.gamma, key=key, blocks=f.blocks, episodes=episodes,
        measurement_noise=rfjax.MeasurementNoise(noise, noise, noise) if noise > 0 else None,
    )  # fmt: skip
    error = np.asarray(rfjax.oracle.gain_error(result.K, f.K_true))
    states, inputs = ("+".join(str(len(getattr(b, field))) for b in f.blocks) for field in ("states", "inputs"))
    return [
        {
            "states": states,
            "inputs": inputs,
            "coupling": float(f.coupling[i]),
            "coupled": str(f.coupled[i]),
            "episodes": episodes,
            "noise": noise,
            "gamma": float(f.gamma[i]),
            "status": rfjax.status_name(result.status[i]),
            "block_statuses": [rfjax.status_name(part.status[i]) for part in result.blocks],
            "gain_error": float(error[i]),
            "error_estimate": float(result.stats.error_estimate[i]),
        }
        for i in range(f.A.shape[0])
    ]


def run_partitions(seed: int = 0, count: int = 8, shapes=PARTITION_SHAPES, episodes=PARTITION_EPISODES,
                   noise=PARTITION_NOISE, couplings=COUPLINGS) -> list[dict]:  # fmt: skip
    """The partition family: every shape's plants (:func:`partition_family`), learned with every data setting."""
    import jax

    rows = []
    for s, (sizes, inputs) in enumerate(shapes):
        f = partition_family(seed, sizes, inputs, count, couplings)
        for e, count_e in enumerate(episodes):
            for k, level in enumerate(noise):
                key = jax.random.fold_in(jax.random.PRNGKey(seed), 100 * s + 10 * e + k)
                rows.extend(evaluate_partition(f, key, count_e, level))
        jax.clear_caches()  # each shape compiles its own programs (see run_family)
    return rows


def summarise_partitions(rows: list[dict], accuracy: float = 1e-6) -> dict:
    """What `converged` guarantees on a partition the plant nearly has, overall and by coupling."""
    err = np.array([r["gain_error"] for r in rows])
    est = np.array([r["error_estimate"] for r in rows])
    converged = np.array([r["status"] == "converged" for r in rows])
    coupling = np.array([r["coupling"] for r in rows])
    judged = np.isfinite(est) & (est < 1e-3) & (err > 0)
    ratio = est[judged] / err[judged]
    return {
        "problems": len(rows),
        "status_counts": {str(s): int(n) for s, n in zip(*np.unique([r["status"] for r in rows], return_counts=True))},
        "converged_max_gain_error": float(np.max(err[converged])) if converged.any() else None,
        "converged_with_error_above_accuracy": int(np.sum(converged & (err > accuracy))),
        "converged_with_error_above_1e-4": int(np.sum(converged & (err > 1e-4))),
        "estimate_over_error_below_1e-3": {
            "min": float(ratio.min()),
            "median": float(np.median(ratio)),
            "max": float(ratio.max()),
            "problems": int(ratio.size),
        },
        "by_coupling": {
            f"{level:g}": {
                "problems": int(np.sum(pick := coupling == level)),
                "converged": int(np.sum(converged[pick])),
                "median_gain_error": float(np.median(err[pick])),
                "max_converged_gain_error": float(np.max(err[pick & converged])) if (pick & converged).any() else None,
            }
            for level in sorted(set(coupling))
        },
    }


def plot(rows: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    top = 1e3  # estimates without spare rows (infinite) are drawn on the top edge
    err = np.array([max(r["gain_error"], 1e-16) for r in rows])
    est = np.array([min(max(r["error_estimate"], 1e-16), top) for r in rows])
    status = np.array([r["status"] for r in rows])
    noise = np.array([r["noise"] for r in rows])
    window = np.array([r["window"] for r in rows])
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5))
    shown = ("converged", "ill-conditioned", "rank-deficient", "iteration-cap")
    for name, marker in zip(shown, ("o", "^", "x", "s")):
        pick = status == name
        if pick.any():
            left.scatter(err[pick], est[pick], s=14, marker=marker, label=f"{name} ({pick.sum()})", alpha=0.7)
    other = ~np.isin(status, shown)
    if other.any():
        left.scatter(err[other], est[other], s=14, marker="d", label=f"other ({other.sum()})", alpha=0.7)
    lims = [1e-16, top]
    left.plot(lims, lims, "k--", lw=0.8, label="estimate = error")
    left.axhline(1e-6, color="grey", lw=0.8, ls=":", label="default accuracy")
    left.axvline(1e-4, color="red", lw=0.8, ls=":")
    left.set(xscale="log", yscale="log", xlim=lims, ylim=[1e-16, 3 * top])
    left.set(xlabel="true relative gain error (against the oracle)", ylabel="error_estimate (from the data only)")
    left.set_title(f"The learner's error estimate against the truth ({len(rows)} problems)")
    left.legend(fontsize=8, loc="lower right")
    levels = sorted(set(noise))
    where = np.arange(len(levels))
    for name in WINDOWS:
        medians = [np.median(err[(noise == lv) & (window == name)]) for lv in levels]
        right.plot(where, medians, "o-", label=name)
    ample = [err[(noise == lv) & (window == "ample")] for lv in levels]
    right.fill_between(where, [np.quantile(e, 0.1) for e in ample], [np.quantile(e, 0.9) for e in ample], alpha=0.2,
                       label="ample, 10-90 %")  # fmt: skip
    right.set_xticks(where, ["0" if lv == 0 else f"{lv:.0e}" for lv in levels])
    right.set(yscale="log", xlabel="measurement noise on X, u, e (standard deviation; signals of order 1)")
    right.set(ylabel="median relative gain error", title="Gain error against measurement noise, per data window")
    right.legend(fontsize=8)
    fig.tight_layout()
    name = "verdict_estimate_vs_error.png"
    fig.savefig(out / name, dpi=120)
    plt.close(fig)
    return [name]


def configure(parser) -> None:
    parser.add_argument("--out", default="runs/verdict", help="output directory (default: runs/verdict)")
    parser.add_argument(
        "--count", type=int, default=None,
        help="problems per (n, window) group (default: 20); with --partitions, plants per partition and coupling (8)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the family (default: 0)")
    parser.add_argument(
        "--partitions", action="store_true",
        help="the block learner on block plants coupled across their partition by 0 to 1e-2, instead of the plant family",
    )  # fmt: skip


def run(args) -> int:
    from rfjax.experiments._options import UsageError

    count = (8 if args.partitions else 20) if args.count is None else args.count
    if count < 1:
        raise UsageError(f"--count: must be an integer >= 1, got {count}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    if args.partitions:
        rows, prefix = run_partitions(args.seed, count), "partitions_"
        summary = {"seed": args.seed, "count_per_coupling": count, **summarise_partitions(rows)}
    else:
        rows, prefix = run_family(args.seed, count), ""
        summary = {"seed": args.seed, "count_per_group": count, **summarise(rows)}
    summary["seconds"] = time.perf_counter() - start
    if not args.partitions:
        summary["figures"] = plot(rows, out)
    (out / f"{prefix}rows.json").write_text(json.dumps(rows, indent=1))
    (out / f"{prefix}summary.json").write_text(json.dumps(summary, indent=2))
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0
