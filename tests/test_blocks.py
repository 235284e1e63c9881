"""The block (channel) learner: against the model-based oracle, on data it was not tuned for, and its refusals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from test_verdict import CONVERGED_BOUND

import rfjax
from rfjax import oracle, rollout, rotorcraft
from rfjax.blocks import check_partition
from rfjax.data import Block
from rfjax.experiments import verdict_study
from rfjax.learner import DEFAULT_ACCURACY, Status
from rfjax.rollout import collect_problems
from rfjax.tracking import PAPER_Q, PAPER_R, TRACKING_BLOCKS


def _block_plant(rng, sizes, inputs):
    """A random block-diagonal plant: blocks of the given state and input counts, each Hurwitz after a shift."""
    A = sl.block_diag(*(rng.normal(size=(k, k)) for k in sizes))
    B = sl.block_diag(*(rng.normal(size=(k, j)) for k, j in zip(sizes, inputs)))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(A.shape[0])
    states = np.split(np.arange(sum(sizes)), np.cumsum(sizes)[:-1])
    ins = np.split(np.arange(sum(inputs)), np.cumsum(inputs)[:-1])
    return A, B, [Block(tuple(s), tuple(u)) for s, u in zip(states, ins)]


def _permuted(A, B, blocks, rng):
    """The same plant with its states and inputs in a random order (blocks need not be contiguous)."""
    ps, pu = rng.permutation(A.shape[0]), rng.permutation(B.shape[1])
    where_s, where_u = np.argsort(ps), np.argsort(pu)
    moved = [Block(tuple(int(where_s[i]) for i in b.states), tuple(int(where_u[i]) for i in b.inputs)) for b in blocks]
    return A[np.ix_(ps, ps)], B[np.ix_(ps, pu)], moved


def test_block_learner_matches_the_oracle_on_random_block_plants():
    rng = np.random.default_rng(3)
    A, B, blocks = _permuted(*_block_plant(rng, (3, 2, 3), (1, 1, 2)), rng)
    Q, R = np.diag(rng.uniform(0.5, 2.0, 8)), np.diag(rng.uniform(0.5, 2.0, 4))
    result = rfjax.learn_lqr(A, B, Q, R, 0.3, key=jax.random.PRNGKey(0), blocks=blocks, episodes=4)
    K = rfjax.discounted_lqr(A, B, Q, R, 0.3)[1]
    assert result.status == Status.CONVERGED
    assert np.linalg.norm(result.K - K) / np.linalg.norm(K) < 1e-7
    unknowns = [len(b.states) * (len(b.states) + 1) // 2 + len(b.states) * len(b.inputs) for b in blocks]
    assert int(result.stats.unknowns) == int(result.stats.rank) == sum(unknowns)
    assert [int(part.stats.unknowns) for part in result.blocks] == unknowns
    # Each block's own result is the block of the assembled one; nothing outside the blocks.
    for block, part in zip(blocks, result.blocks):
        np.testing.assert_array_equal(np.asarray(result.K)[np.ix_(block.inputs, block.states)], part.K)
    mask = np.zeros(K.shape, bool)
    for block in blocks:
        mask[np.ix_(block.inputs, block.states)] = True
    assert np.all(np.asarray(result.K)[~mask] == 0)
    # The value matrix is the oracle's, block diagonal.
    P = rfjax.discounted_lqr(A, B, Q, R, 0.3)[0]
    assert np.linalg.norm(result.P - P) / np.linalg.norm(P) < 1e-6


def test_a_partition_the_plant_does_not_have_is_never_converged():
    # The same plant with a coupling between blocks: each block's data no longer satisfy its
    # own Bellman equation, and the residual shows it.
    rng = np.random.default_rng(4)
    A, B, blocks = _block_plant(rng, (3, 3), (1, 1))
    Q, R = np.eye(6), np.eye(2)
    for coupling in (1e-4, 1e-2, 0.3):
        coupled = A.copy()
        coupled[0, 4] = coupling
        coupled -= max(0.0, np.max(np.linalg.eigvals(coupled).real) + 0.5) * np.eye(6)
        result = rfjax.learn_lqr(coupled, B, Q, R, 0.3, key=jax.random.PRNGKey(1), blocks=blocks, episodes=4)
        K = rfjax.discounted_lqr(coupled, B, Q, R, 0.3)[1]
        error = np.linalg.norm(result.K - K) / np.linalg.norm(K)
        assert result.status != Status.CONVERGED, (coupling, error)
        assert result.stats.error_estimate > 1e-6


def test_a_partition_the_plant_nearly_has_is_converged_only_where_the_gain_is_right():
    # Random block plants coupled across their partition, in A or in B, by 0 to 1e-2 (the coupled
    # plant's optimal gain is the truth, which the blocks' gain misses by about the coupling): the
    # verdict family of docs/verdict.md ("A partition the plant nearly has"), smaller.
    rows = verdict_study.run_partitions(
        seed=11, count=3, shapes=(((3, 2), (1, 1)),), episodes=(4,), noise=(0.0, 1e-8),
        couplings=(0.0, 1e-7, 1e-6, 1e-5, 1e-4, 1e-2),
    )  # fmt: skip
    status = np.array([r["status"] for r in rows])
    error = np.array([r["gain_error"] for r in rows])
    estimate = np.array([r["error_estimate"] for r in rows])
    coupling = np.array([r["coupling"] for r in rows])
    converged = status == "converged"
    assert np.all(error[converged] <= CONVERGED_BOUND * DEFAULT_ACCURACY), error[converged].max()
    assert not np.any(converged & (error > 1e-4))
    # A real test: uncoupled noise-free plants converge, and every coupling the gain feels above the accuracy is seen.
    assert np.all(converged[(coupling == 0) & (np.array([r["noise"] for r in rows]) == 0)])
    assert np.all(error[coupling >= 1e-5] > DEFAULT_ACCURACY) and not np.any(converged[coupling >= 1e-5])
    assert {"A", "B"} <= {r["coupled"] for r, c in zip(rows, coupling) if c > 0}
    # The estimate follows the coupling's error as it follows noise (test_verdict: within 30x either way).
    judged = np.isfinite(estimate) & (estimate < 1e-3)
    ratio = estimate[judged] / error[judged]
    assert judged.sum() >= 10 and np.all((ratio > 1 / 30) & (ratio < 30)), ratio
    # The command's summary (rfjax verdict --partitions) says the same.
    summary = verdict_study.summarise_partitions(rows)
    assert sum(summary["status_counts"].values()) == len(rows) and summary["status_counts"]["converged"] == converged.sum()
    assert summary["converged_max_gain_error"] == error[converged].max()
    assert [summary["by_coupling"][f"{c:g}"]["converged"] for c in (1e-5, 1e-4, 1e-2)] == [0, 0, 0]


def test_channel_learner_matches_the_oracle():
    params = rotorcraft.sample(jax.random.PRNGKey(5), 1, 2)
    params = jax.tree.map(lambda x: x[0], params)
    gammas = [0.5, 2.0]
    channels, data = rfjax.learn_tracking(params, gammas, key=jax.random.PRNGKey(0))
    A, B, C = rotorcraft.matrices(params)
    best = oracle.tracking_lqr(A[:, None], B[:, None], C[:, None], PAPER_Q, PAPER_R, jnp.asarray(gammas))
    assert np.all(channels.status == Status.CONVERGED)
    assert np.max(oracle.gain_error(channels.K, best.K)) < 1e-6
    # The channel gain is the whole 20-state problem's optimum: zero where the channels do not meet.
    mask = np.zeros((4, 20), bool)
    for block in TRACKING_BLOCKS:
        mask[np.ix_(block.inputs, block.states)] = True
    assert np.all(np.asarray(channels.K)[..., ~mask] == 0) and np.max(np.abs(np.asarray(best.K)[..., ~mask])) < 1e-9
    assert np.all(channels.stats.unknowns == 82) and np.all(channels.stats.rank == 82)
    assert [int(part.stats.unknowns[0, 0]) for part in channels.blocks] == [27, 27, 14, 14]
    assert len(data) == 4 and data[0].delta_xx.shape[-1] == 21  # vech of a 6-state channel
    # Each channel's data hold only its own signals: 4 episodes of 13 intervals.
    assert data[2].int_xu.shape == (2, 2, 52, 4, 1)


def test_one_flight_determines_every_channel_when_the_leader_moves_on_every_axis():
    # One 60 s flight from K0 = 0 behind a leader that moves in x, y, z and yaw: each channel's two
    # reference states are spanned (ς_j(t) = ς_j(0) + t ς_{j+4}), so every channel has full rank.
    params = rotorcraft.paper_followers()
    params = jax.tree.map(lambda x: x[:2], params)
    sigma0 = np.array([1.0, -2.0, 5.0, 0.3, 10.0, 8.0, 4.0, 0.1])
    X0 = np.concatenate([np.zeros((2, 12)), np.broadcast_to(sigma0, (2, 8))], -1)[:, None]
    settings = rfjax.tracking.CHANNEL_SETTINGS._replace(intervals=600, episodes=1)
    result, _ = rfjax.learn_tracking(params, [1.0], key=jax.random.PRNGKey(2), settings=settings, initial_states=X0)
    A, B, C = rotorcraft.matrices(params)
    best = oracle.tracking_lqr(A, B, C, PAPER_Q, PAPER_R, 1.0)
    assert np.all(result.status == Status.CONVERGED)
    assert np.all(result.stats.rank[:, 0] == 82)
    assert np.max(oracle.gain_error(result.K[:, 0], best.K)) < 1e-5
    # Without yaw motion the ψ channel's reference part is unexcited: rank 5 of 14 there, and the verdict says so.
    X0[..., 12 + 3] = X0[..., 12 + 7] = 0.0
    still, _ = rfjax.learn_tracking(params, [1.0], key=jax.random.PRNGKey(2), settings=settings, initial_states=X0)
    psi = still.blocks[3]
    assert np.all(psi.status[:, 0] == Status.RANK_DEFICIENT) and np.all(psi.stats.rank[:, 0] == 5)
    assert np.all(psi.identifiable[:, 0, 0, :2]) and not np.any(psi.identifiable[:, 0, 0, 2:])  # [ψ, ψ̇ | ς_ψ, ς_ψ̇]
    assert np.all(still.status[:, 0] == Status.RANK_DEFICIENT)
    assert all(np.all(part.status[:, 0] == Status.CONVERGED) for part in still.blocks[:3])


def test_blocks_flown_apart_record_the_data_of_the_whole_flight():
    # A plant known not to couple its blocks is flown block by block (decoupled): each block's
    # steps by the convolution sum with the powers of its own Φ (taken by doubling), and without
    # noise its integrals from the steps' quadratic forms rather than from the RK4 stages. Its
    # data must be the whole plant's flight, recorded block by block from the stages, to
    # roundoff: blocks out of order, of three sizes, one with two inputs, one unstable, a
    # block-structured K0, two γ, with and without noise.
    rng = np.random.default_rng(7)
    A, B, blocks = _permuted(*_block_plant(rng, (3, 2, 3, 2), (1, 1, 2, 1)), rng)
    s = np.asarray(blocks[0].states)
    A[np.ix_(s, s)] += 0.8 * np.eye(len(s))  # open-loop unstable block
    n, m = B.shape
    blocks = check_partition(blocks, n, m)
    K0 = np.zeros((m, n))
    for block in blocks:
        K0[np.ix_(block.inputs, block.states)] = 0.2 * rng.normal(size=(len(block.inputs), len(block.states)))
    count, settings = 2, rfjax.lqr.data_settings(n, m, 3.0, intervals=12, episodes=2)
    X0 = rng.normal(size=(count, settings.episodes, n))
    Q = np.diag(rng.uniform(0.5, 2.0, n))
    args = [np.broadcast_to(x, (count,) + x.shape) for x in (A, B, np.eye(n), Q, K0)] + [X0, np.full((count, 2), (0.3, 2.0))]
    noise = rfjax.MeasurementNoise(1e-3, 2e-3, 3e-3)
    for noisy in (None, noise):
        whole, apart = (
            collect_problems(*args, jax.random.PRNGKey(3), settings, blocks=blocks, noise=noisy, decoupled=decoupled)
            for decoupled in (False, True)
        )  # fmt: skip
        for ours, theirs in zip(apart, whole):
            for field in ("delta_xx", "int_xx", "int_xu", "int_cost"):
                x, y = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
                assert np.max(np.abs(x - y)) < 1e-12 * np.max(np.abs(y)), (noisy, field)
            np.testing.assert_allclose(ours.max_abs_state, theirs.max_abs_state, rtol=1e-12)
    with pytest.raises(ValueError, match="decoupled: simulating blocks apart needs blocks"):
        collect_problems(*args, jax.random.PRNGKey(3), settings, decoupled=True)


def test_a_batch_computes_its_kernels_before_its_loop_only_while_they_are_small(monkeypatch):
    # A batch's convolution kernels (rollout._model_maps) are computed before its loop over
    # problems while they fit in rollout.HOISTED_KERNEL_BYTES, inside it otherwise (they grow
    # with the intervals squared: 0.3 GB a problem for the paper's 60 s flight). The data are the
    # same either way, to roundoff (two programs), and the byte count is that of the kernels themselves.
    rng = np.random.default_rng(3)
    A, B, blocks = _block_plant(rng, (3, 2, 2), (1, 1, 1))
    n, m = B.shape
    blocks = check_partition(blocks, n, m)
    count, settings = 3, rfjax.lqr.data_settings(n, m, 3.0, intervals=9, episodes=2, integrator="gauss3")
    args = [np.broadcast_to(x, (count,) + x.shape) for x in (A, B, np.eye(n), np.eye(n), np.zeros((m, n)))]
    args += [rng.normal(size=(count, settings.episodes, n)), np.full((count, 2), (0.3, 2.0))]
    method = rfjax.integrators.tableau(settings.integrator)
    per_problem = rollout._kernel_bytes(blocks, settings.steps_per_interval, settings.intervals, method)
    J = len(method.sample_times)
    kernels = [
        rollout._convolution(jnp.zeros((len(b.states), len(b.states) + J * len(b.inputs))), settings.steps_per_interval,
                             settings.intervals)
        for b in blocks
    ]  # fmt: skip
    assert per_problem == sum(x.nbytes for x in jax.tree.leaves(kernels))
    data = {}
    for limit in (rollout.HOISTED_KERNEL_BYTES, 0):
        assert (count * per_problem <= limit) == (limit > 0)
        monkeypatch.setattr(rollout, "HOISTED_KERNEL_BYTES", limit)
        jax.clear_caches()  # the limit is read when collect_batch is traced
        data[limit] = collect_problems(*args, jax.random.PRNGKey(3), settings, blocks=blocks, decoupled=True)
    for ours, theirs in zip(*data.values()):
        for field in ("delta_xx", "int_xx", "int_xu", "int_cost", "max_abs_state"):
            x, y = np.asarray(getattr(ours, field)), np.asarray(getattr(theirs, field))
            assert np.max(np.abs(x - y)) <= 1e-13 * np.max(np.abs(y)), field  # 4e-15 seen


def test_warm_start_along_the_grid_reaches_the_same_gains_in_fewer_iterations():
    rng = np.random.default_rng(9)
    A, B, blocks = _block_plant(rng, (3, 2), (1, 1))
    n, m = B.shape
    gammas = np.array([0.2, 0.4, 0.8, 1.6, 3.2])
    settings = rfjax.lqr.data_settings(n, m, 3.0, intervals=60, episodes=2)
    count, Q, R = 3, np.eye(n), np.eye(m)
    X0 = rng.normal(size=(count, settings.episodes, n))
    args = [np.broadcast_to(x, (count,) + x.shape) for x in (A, B, np.eye(n), Q, np.zeros((m, n)))]
    data = collect_problems(*args, X0, np.broadcast_to(gammas, (count, 5)), jax.random.PRNGKey(4), settings)
    cold, warm = (rfjax.learn(data, R, np.zeros((m, n)), warm_start=w) for w in (False, True))
    K = rfjax.discounted_lqr(A, B, Q, R, gammas)[1]
    assert np.all(cold.status == Status.CONVERGED) and np.all(warm.status == Status.CONVERGED)
    assert np.max(oracle.gain_error(warm.K, K)) < 1e-6 and np.max(oracle.gain_error(warm.K, cold.K)) < 1e-9
    np.testing.assert_array_equal(warm.stats.iterations[:, 0], cold.stats.iterations[:, 0])  # both start from K0
    assert np.mean(warm.stats.iterations[:, 1:]) < np.mean(cold.stats.iterations[:, 1:])
    # A gain is carried only upwards in γ: on the reversed grid every γ starts from K0.
    fields = ("delta_xx", "int_xx", "int_xu", "int_cost", "gamma")
    down = rfjax.learn(data._replace(**{f: getattr(data, f)[:, ::-1] for f in fields}), R, np.zeros((m, n)), warm_start=True)
    np.testing.assert_array_equal(down.stats.iterations[:, ::-1], cold.stats.iterations)


def test_data_rediscounted_from_the_smallest_gamma_learn_every_gamma():
    # One flight recorded at the smallest γ serves every γ, exactly (DESIGN §8): at that γ the
    # data and the gain are the recorded ones; at γ = 24 (the data discounted by e^{-2.4}
    # within an interval) the rediscounted data give the oracle's gain, converged.
    params = jax.tree.map(lambda x: x[0], rotorcraft.sample(jax.random.PRNGKey(6), 1, 3))
    gammas = [1.0, 24.0]
    key = jax.random.PRNGKey(5)
    recorded, data = rfjax.learn_tracking(params, gammas, key=key)
    again, moved = rfjax.learn_tracking(params, gammas, key=key, discount_data="rediscounted")
    for ours, theirs in zip(moved, data):  # one γ accumulated instead of two: equal to roundoff
        for field in ("delta_xx", "int_xx", "int_xu", "int_cost"):
            np.testing.assert_allclose(getattr(ours, field)[:, 0], getattr(theirs, field)[:, 0], rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(ours.int_xx[:, 1], ours.int_xx[:, 0])  # the weights of γ = 1 serve γ = 24
    assert np.max(oracle.gain_error(again.K[:, 0], recorded.K[:, 0])) < 1e-9
    A, B, C = rotorcraft.matrices(params)
    best = oracle.tracking_lqr(A[:, None], B[:, None], C[:, None], PAPER_Q, PAPER_R, jnp.asarray(gammas))
    assert np.all(again.status == Status.CONVERGED)
    assert np.max(oracle.gain_error(again.K, best.K)) < 1e-6
    with pytest.raises(ValueError, match="discount_data: must be one of recorded, rediscounted"):
        rfjax.learn_tracking(params, gammas, key=key, discount_data="smallest")


def test_tracking_channels_are_the_rotorcraft_axes():
    assert [b.states for b in TRACKING_BLOCKS] == [(0, 1, 2, 3, 12, 16), (4, 5, 6, 7, 13, 17), (8, 9, 14, 18),
                                                   (10, 11, 15, 19)]  # fmt: skip
    assert [b.inputs for b in TRACKING_BLOCKS] == [(0,), (1,), (2,), (3,)]
    check_partition(TRACKING_BLOCKS, 20, 4, 4)


def test_coupling_weights_and_gains_are_refused_by_name():
    rng = np.random.default_rng(0)
    A, B, blocks = _block_plant(rng, (2, 2), (1, 1))
    key = jax.random.PRNGKey(0)
    Q = np.eye(4)
    Q[1, 2] = Q[2, 1] = 0.1
    with pytest.raises(ValueError, match=r"Q\[1, 2\].*couples block 0 and block 1"):
        rfjax.learn_lqr(A, B, Q, np.eye(2), 0.3, key=key, blocks=blocks)
    with pytest.raises(ValueError, match=r"R\[0, 1\]"):
        rfjax.learn_lqr(A, B, np.eye(4), np.array([[1.0, 0.2], [0.2, 1.0]]), 0.3, key=key, blocks=blocks)
    K0 = np.zeros((2, 4))
    K0[0, 3] = 0.1
    with pytest.raises(ValueError, match=r"K0\[0, 3\]"):
        rfjax.learn_lqr(A, B, np.eye(4), np.eye(2), 0.3, key=key, blocks=blocks, K0=K0)
    with pytest.raises(ValueError, match=r"blocks: the states .*indices \[3\] in no block"):
        rfjax.learn_lqr(A, B, np.eye(4), np.eye(2), 0.3, key=key, blocks=[((0, 1), (0,)), ((2,), (1,))])
    with pytest.raises(ValueError, match=r"indices \[1\] in more than one block"):
        rfjax.learn_lqr(A, B, np.eye(4), np.eye(2), 0.3, key=key, blocks=[((0, 1), (0, 1)), ((2, 3), (1,))])
    with pytest.raises(ValueError, match=r"blocks\[1\]: a block needs at least one state and one input"):
        rfjax.learn_lqr(A, B, np.eye(4), np.eye(2), 0.3, key=key, blocks=[((0, 1, 2, 3), (0, 1)), ((), ())])
    params = rotorcraft.paper_followers()
    with pytest.raises(ValueError, match=r"R\[0, 1\].*structure='full'"):
        rfjax.learn_tracking(params, [1.0], key=key, R=np.eye(4) + 0.1 * (np.eye(4, k=1) + np.eye(4, k=-1)))
    with pytest.raises(ValueError, match=r"structure: must be one of"):
        rfjax.learn_tracking(params, [1.0], key=key, structure="diagonal")
