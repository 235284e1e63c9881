"""The learner's verdict on problems nobody tuned: status, rank, cond and the error estimate
against the truth (the model-based oracle) and numpy's SVD of the same regressor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rfjax
from rfjax import learner, rotorcraft
from rfjax.experiments import verdict_study
from rfjax.learner import DEFAULT_ACCURACY, LearningError, Status

KEY = jax.random.PRNGKey(0)
# What `converged` promises (documented in the README's "Reading the verdict"): a true
# relative gain error within this many times the requested accuracy.
CONVERGED_BOUND = 10.0


def assert_rank_and_cond_agree(result, ranks, conds):
    np.testing.assert_array_equal(result.stats.rank, ranks)
    comparable = conds < 1e14  # beyond ~1/ε a condition number only says "singular"
    ratio = np.asarray(result.stats.cond)[comparable] / conds[comparable]
    assert np.all((ratio > 0.1) & (ratio < 10.0)), ratio
    assert np.all(np.asarray(result.stats.cond)[~comparable] > 1e13)


@pytest.fixture(scope="module")
def family_rows():
    # n = 3 and 9, every window from far too short to ample, noise 0 and 1e-8 .. 1e-2. Each
    # (n, window) compiles anew: two sizes, not three, keep the suite's time down.
    return verdict_study.run_family(seed=11, count=7, states=(3, 9))


def test_converged_means_the_gain_is_right_over_a_random_family(family_rows):
    rows = family_rows
    status = np.array([r["status"] for r in rows])
    error = np.array([r["gain_error"] for r in rows])
    converged = status == "converged"
    assert np.all(error[converged] <= CONVERGED_BOUND * DEFAULT_ACCURACY), error[converged].max()
    assert np.all(status[error > 1e-4] != "converged")
    # The family is a real test: some problems converge, and every kind of failure shows up.
    assert converged.sum() >= 5
    assert {"rank-deficient", "ill-conditioned"} <= set(status)


def test_rank_and_cond_agree_with_numpy_over_the_family(family_rows):
    rows = family_rows
    np.testing.assert_array_equal([r["rank"] for r in rows], [r["numpy_rank"] for r in rows])
    conds = np.array([r["numpy_cond"] for r in rows])
    learned = np.array([r["cond"] for r in rows])
    comparable = conds < 1e14
    assert comparable.sum() >= len(rows) // 3
    ratio = learned[comparable] / conds[comparable]
    assert np.all((ratio > 0.1) & (ratio < 10.0)), ratio


def test_the_error_estimate_tracks_the_true_error(family_rows):
    # Where the data determine the gain and the estimate says it is good to 1e-3 or better,
    # it is within a factor of 30 of the truth, either way.
    rows = [r for r in family_rows if r["identifiable"] == r["m"] * r["n"] and r["error_estimate"] < 1e-3]
    ratio = np.array([r["error_estimate"] / r["gain_error"] for r in rows])
    assert len(rows) >= 10
    assert np.all((ratio > 1 / 30) & (ratio < 30)), ratio


def test_the_family_redraws_a_plant_whose_truth_the_oracle_cannot_give():
    # Seed 5's 12-state "ample" family drew a single-input plant (problem 15) whose CARE has
    # ‖P‖ ≈ 4e10, with no solution the oracle accepts (scipy's own residual is 4e-7 of its
    # terms): its K0 came out NaN and the learner refused the family. It is drawn again.
    f = verdict_study.family(5, 12, "ample", 20)
    K_true = np.asarray(rfjax.discounted_lqr(f.A, f.B, np.eye(12), f.R, f.gamma)[1])
    assert np.all(np.isfinite(f.K0)) and np.all(np.isfinite(K_true))
    assert np.all(np.max(np.linalg.eigvals(f.A + f.B @ f.K0).real, axis=-1) < 0)


def test_random_plants_with_short_windows_are_not_converged_when_wrong():
    # The first case: 24 random 5-state, 2-input plants, K0 an LQR gain of the plant,
    # 2.4 s of data at dt = 2 ms. Several of these used to come back converged, rank 25/25,
    # with gain errors of 2e-4 to 2.5e-3.
    rng = np.random.default_rng(7)
    n, m, count = 5, 2, 24
    A, B = rng.normal(size=(count, n, n)), rng.normal(size=(count, n, m))
    gamma = rng.uniform(0, 1, count)
    K0 = np.asarray(rfjax.discounted_lqr(A, B, 10 * np.eye(n), np.eye(m), 0.0)[1])
    R = np.broadcast_to(np.eye(m), (count, m, m))
    result, data = rfjax.learn_lqr(
        A, B, np.eye(n), R, gamma, key=KEY, K0=K0, dt=2e-3, interval=0.02, intervals=120, return_data=True
    )
    error = np.asarray(rfjax.oracle.gain_error(result.K, rfjax.discounted_lqr(A, B, np.eye(n), R, gamma)[1]))
    status = np.asarray(result.status)
    assert np.all(status[error > 1e-4] != Status.CONVERGED)
    assert np.all(error[status == Status.CONVERGED] <= CONVERGED_BOUND * DEFAULT_ACCURACY)
    assert np.sum(error > 1e-4) >= 3  # the case still has teeth
    assert_rank_and_cond_agree(result, *verdict_study.numpy_verdicts(data, result.K, R))


def test_without_spare_rows_the_error_is_unknown_even_where_the_fit_is_exact():
    # As many rows as unknowns: nothing in the data shows their error. Seed 0's 2-state `short`
    # family (7 rows, 7 unknowns) has a problem whose fit is exact, residual 0, gain error 2.4:
    # 0 x inf made its error estimate NaN, which passed the accuracy test (NaN > accuracy is
    # False) and only the admissibility check, which NaN also fails, kept it from `converged`.
    sigma = learner._noise_level(jnp.zeros(3), jnp.asarray([0, 0, 4]))
    assert np.isinf(sigma[0]) and np.isinf(sigma[1]) and sigma[2] == 0.0
    nan_estimate = learner._Verdict(jnp.asarray(4), jnp.asarray(10.0), jnp.ones((2, 2), bool), jnp.asarray(True),
                                    jnp.asarray(jnp.nan))  # fmt: skip
    status = learner._decide(True, False, True, nan_estimate, jnp.asarray(0.0), 1e-9, DEFAULT_ACCURACY, jnp.eye(2))
    assert int(status) == Status.ILL_CONDITIONED
    rows = verdict_study.evaluate(verdict_study.family(0, 2, "short", 12), jax.random.PRNGKey(2001))
    assert all(r["rows"] == r["unknowns"] for r in rows)
    assert all(np.isinf(r["error_estimate"]) for r in rows)
    assert all(r["status"] in ("ill-conditioned", "rank-deficient") for r in rows)


def test_a_stiff_plant_on_a_short_window_is_rank_deficient_not_a_wrong_fixed_point():
    # The second case: time constants from 0.01 s to 40 s, 2 s of data in 0.01 s intervals.
    rng = np.random.default_rng(3)
    V = rng.normal(size=(6, 6))
    A = V @ np.diag(-1.0 / np.logspace(-2, np.log10(40.0), 6)) @ np.linalg.inv(V)
    B = rng.normal(size=(6, 2))
    Q, R = np.eye(6), np.eye(2)
    K = rfjax.discounted_lqr(A, B, Q, R, 0.0)[1]
    short = rfjax.learn_lqr(A, B, Q, R, 0.0, key=KEY, dt=1e-3, interval=0.01, intervals=200)
    assert int(short.status) == Status.RANK_DEFICIENT
    assert float(rfjax.oracle.gain_error(short.K, K)) > 0.1  # it is wrong, and says so
    longer = rfjax.learn_lqr(A, B, Q, R, 0.0, key=KEY, dt=1e-3, interval=0.05, intervals=200)
    error = float(rfjax.oracle.gain_error(longer.K, K))
    assert int(longer.stats.rank) == 33 and error < 1e-5
    assert error / 30 < float(longer.stats.error_estimate) < 30 * error


def test_directions_missing_only_from_the_value_matrix_still_give_the_gain():
    # The third case: a paper follower's 20-state augmented problem from 8 episodes.
    # 12 directions of D's reference block are missing; they do not enter K.
    params = jax.tree.map(lambda x: x[0], rotorcraft.paper_followers())
    A, B, C = rotorcraft.matrices(params)
    system = rfjax.tracking_system(A, B, C, 100 * np.eye(4))
    result = rfjax.learn_lqr(
        np.asarray(system.A), np.asarray(system.B), np.asarray(system.Q), np.eye(4), 0.1, key=KEY, episodes=8
    )
    oracle = rfjax.tracking_lqr(A, B, C, 100 * np.eye(4), np.eye(4), 0.1)
    assert int(result.status) == Status.CONVERGED
    assert int(result.stats.rank) == 278 and int(result.stats.unknowns) == 290
    assert not bool(result.stats.value_determined)
    assert np.all(np.asarray(result.identifiable))
    assert float(rfjax.oracle.gain_error(result.K, oracle.K)) < 1e-6


ENGINE_A = np.array([
    [-0.4125, -0.0248, 0.0741, 0.0089, 0.0, 0.0],
    [101.5873, -7.2651, 2.7608, 2.8068, 0.0, 0.0],
    [0.0704, 0.0085, -0.0741, -0.0089, 0.0, 0.0200],
    [0.0878, 0.2672, 0.0, -0.3674, 0.0044, 0.3962],
    [-1.8414, 0.0990, 0.0, 0.0, -0.0343, -0.0330],
    [0.0, 0.0, 0.0, -359.0, 187.5364, -87.0316],
])  # fmt: skip
ENGINE_B = np.array([[-0.0042, 0.0064], [-1.0360, 1.5849], [0.0042, 0.0], [0.1261, 0.0], [0.0, -0.0168], [0.0, 0.0]])


def test_jiang_and_jiang_2012_engine_example_as_published():
    # Jiang & Jiang, Automatica 48(10), 2012: the turbocharged diesel engine, T = 0.01 s, 200
    # intervals, K0 = 0, x0 = [10, 2, 10, 2, -1, -2], exploration of 100 tones per input with
    # frequencies uniform in ±500 rad/s and amplitude 100, given as the user's own signal.
    Q, R = np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1]), np.eye(2)
    w = jnp.asarray(np.random.default_rng(2012).uniform(-500.0, 500.0, (2, 100)))

    def nu(t):
        return 100.0 * jnp.sum(jnp.sin(w * t), axis=-1)

    x0 = np.array([[10.0, 2.0, 10.0, 2.0, -1.0, -2.0]])
    result = rfjax.learn_lqr(
        ENGINE_A, ENGINE_B, Q, R, 0.0, key=KEY, dt=0.01 / 200, interval=0.01, intervals=200, exploration=nu,
        initial_states=x0,
    )  # fmt: skip
    K = rfjax.discounted_lqr(ENGINE_A, ENGINE_B, Q, R, 0.0)[1]
    assert int(result.status) == Status.CONVERGED
    assert int(result.stats.rank) == 33
    assert float(rfjax.oracle.gain_error(result.K, K)) < 1e-7


def test_a_non_finite_plant_in_a_batch_gets_its_status_and_leaves_the_others_alone():
    A = np.array([[[-1.0, 0.5], [0.0, -2.0]]] * 3)
    B = np.array([[0.0], [1.0]])
    clean = rfjax.learn_lqr(A, B, np.eye(2), np.eye(1), 0.2, key=KEY)
    broken_A = A.copy()
    broken_A[1, 0, 0] = np.nan
    broken = rfjax.learn_lqr(broken_A, B, np.eye(2), np.eye(1), 0.2, key=KEY)
    assert list(np.asarray(broken.status)) == [Status.CONVERGED, Status.NON_FINITE, Status.CONVERGED]
    assert np.all(np.isnan(broken.K[1]))
    for i in (0, 2):
        np.testing.assert_array_equal(broken.K[i], clean.K[i])
        np.testing.assert_array_equal(broken.status[i], clean.status[i])
    with pytest.raises(ValueError, match="A: contains non-finite"):
        rfjax.learn_lqr(broken_A[1], B, np.eye(2), np.eye(1), 0.2, key=KEY)


def test_an_inadmissible_k0_in_a_batch_is_judged_from_the_data():
    A = np.array([[0.5, 1.0], [0.0, -1.0]])  # unstable: K0 = 0 is not admissible at γ = 0.2
    stable = np.array([[-1.0, 1.0], [0.0, -2.0]])
    B = np.array([[0.0], [1.0]])
    batch = rfjax.learn_lqr(np.stack([A, stable]), B, np.eye(2), np.eye(1), 0.2, key=KEY)
    assert list(np.asarray(batch.status)) == [Status.NOT_ADMISSIBLE, Status.CONVERGED]
    # From an admissible K0 the same unstable plant is learned.
    K0 = rfjax.discounted_lqr(A, B, np.eye(2), np.eye(1), 0.0)[1]
    alone = rfjax.learn_lqr(A, B, np.eye(2), np.eye(1), 0.2, key=KEY, K0=K0)
    assert int(alone.status) == Status.CONVERGED


def test_admissibility_is_judged_within_the_value_matrix_own_error():
    # 24 stable 8-state, 3-input plants of two blocks (K0 = 0 admissible for every one: A - γ/2 I is Hurwitz)
    # recorded with noise 1e-4. K0's value matrix from such data is indefinite by its own error,
    # which can exceed the returned gain's: judged by the gain's error alone, one of them was
    # called not-admissible. The data cannot tell, and the status must say that instead.
    rng = np.random.default_rng(0)
    A, B = np.zeros((24, 8, 8)), np.zeros((24, 8, 3))
    for states, inputs in ((slice(0, 4), slice(0, 1)), (slice(4, 8), slice(1, 3))):  # two blocks of 4 states
        for k in range(24):
            block = rng.standard_normal((4, 4)) / 2.0
            A[k, states, states] = block - (np.linalg.eigvals(block).real.max() - rng.uniform(-1.0, 0.0)) * np.eye(4)
            B[k, states, inputs] = rng.standard_normal((4, inputs.stop - inputs.start))
    gamma = rng.uniform(0.0, 1.0, 24)
    assert np.all(np.linalg.eigvals(A - 0.5 * gamma[:, None, None] * np.eye(8)).real.max(-1) < 0)
    noisy = rfjax.learn_lqr(A, B, np.eye(8), np.eye(3), gamma, key=KEY, measurement_noise=rfjax.MeasurementNoise(
        1e-4, 1e-4, 1e-4))  # fmt: skip
    status = np.asarray(noisy.status)
    assert not np.any(status == Status.NOT_ADMISSIBLE), status
    assert not np.any(status == Status.CONVERGED)  # the gains are far from the accuracy: ill-conditioned
    # The same plants made unstable (A - γ/2 I with abscissa 0.1): K0 = 0 is not admissible. Where the
    # data fix the value matrix and carry no noise, its own error is roundoff, and K0 is found out.
    unstable = A[:8] - (np.max(np.linalg.eigvals(A[:8]).real, -1) - 0.5 * gamma[:8] - 0.1)[:, None, None] * np.eye(8)
    exact = rfjax.learn_lqr(unstable, B[:8], np.eye(8), np.eye(3), gamma[:8], key=KEY)
    status, determined = np.asarray(exact.status), np.asarray(exact.stats.value_determined)
    assert determined.sum() >= 4, determined
    assert np.all(np.isin(status[determined], [Status.NOT_ADMISSIBLE, Status.DIVERGED])), status
    assert not np.any(status == Status.CONVERGED)


def test_a_non_stabilising_fixed_point_of_noisy_data_has_an_unknown_error():
    # Ten random followers at γ = 0.1, their channels learned from 4 episodes with noise 1e-6. One
    # channel's first step from K0 = 0 is a gain far too large, evaluated inaccurately, and policy
    # iteration settles on a non-stabilising solution of the data's equations: the whole gain 36 %
    # off, its value matrix indefinite far beyond its own error. Its first-order estimate said
    # 1e-3 (docs/verdict.md); the error is unknown. The others' value matrices dip below zero by
    # less than their error, and their estimates stand.
    params = rotorcraft.sample(jax.random.PRNGKey(3), 2)
    noise = rfjax.MeasurementNoise(1e-6, 1e-6, 1e-6)
    settings = rfjax.tracking.CHANNEL_SETTINGS._replace(episodes=4)
    result, _ = rfjax.learn_tracking(params, [0.1], key=jax.random.PRNGKey(3), settings=settings, measurement_noise=noise)
    A, B, C = rotorcraft.matrices(params)
    truth = rfjax.oracle.tracking_lqr(A, B, C, rfjax.tracking.PAPER_Q, rfjax.tracking.PAPER_R, 0.1).K
    error = np.asarray(rfjax.oracle.gain_error(result.K[..., 0, :, :], truth))
    estimate = np.asarray(result.stats.error_estimate[..., 0])
    assert np.all(np.asarray(result.status) == Status.ILL_CONDITIONED)
    wrong = error > 0.1
    assert wrong.sum() == 1 and np.all(np.isinf(estimate[wrong]))
    ratio = estimate[~wrong] / error[~wrong]
    assert np.all((ratio > 1 / 30) & (ratio < 30)), ratio


def test_check_raises_with_the_fix_and_statuses_carry_messages():
    A = np.array([[[-1.0, 0.5], [0.0, -2.0]]] * 2)
    A[1, 0, 0] = np.inf
    result = rfjax.learn_lqr(A, np.array([[0.0], [1.0]]), np.eye(2), np.eye(1), 0.2, key=KEY)
    with pytest.raises(LearningError, match=r"1 of 2 problems not converged: \(1,\): non-finite.*NaN or inf"):
        result.check()
    assert jax.tree.map(lambda x: x[0], result).check() is not None
    assert [s.label for s in Status] == [
        "converged", "iteration-cap", "ill-conditioned", "rank-deficient", "not-admissible", "diverged", "non-finite",
    ]  # fmt: skip
    assert all(s.message for s in Status)
    assert rfjax.status_name(Status.RANK_DEFICIENT) == "rank-deficient"
    assert "add episodes" in Status.RANK_DEFICIENT.message


def test_exploration_in_the_users_hands():
    A, B = np.array([[-1.0, 0.5], [0.3, -2.0]]), np.array([[0.0, 1.0], [1.0, 0.2]])
    Q, R = np.eye(2), np.eye(2)
    K = rfjax.discounted_lqr(A, B, Q, R, 0.3)[1]
    settings = dict(key=KEY, dt=0.01, interval=0.2, intervals=60)
    base = rfjax.learn_lqr(A, B, Q, R, 0.3, **settings)
    spec = rfjax.Sinusoids(tones=12, band=(0.5, 20.0), amplitude=[2.0, 0.5], spacing="uniform")
    tuned = rfjax.learn_lqr(A, B, Q, R, 0.3, exploration=spec, **settings)
    both = [base, tuned]
    assert all(int(r.status) == Status.CONVERGED for r in both)
    assert all(float(rfjax.oracle.gain_error(r.K, K)) < 1e-6 for r in both)
    assert float(rfjax.oracle.gain_error(tuned.K, base.K)) > 1e-12  # other data, same answer
    # A user's signal is the same for every episode and problem: two problems alike give the same data.
    signal = rfjax.learn_lqr(
        np.stack([A, A]), B, Q, R, 0.3, exploration=lambda t: jnp.stack([jnp.sin(3 * t), jnp.cos(7 * t)]),
        initial_states=np.ones((2, 1, 2)), return_data=True, **settings,
    )  # fmt: skip
    np.testing.assert_array_equal(signal[1].int_xu[0], signal[1].int_xu[1])
    # Zero measurement noise is no noise: the same gain and verdict, to roundoff (the noisy data
    # are another program's, which may round differently: 5e-16 apart seen).
    quiet = rfjax.learn_lqr(A, B, Q, R, 0.3, measurement_noise=rfjax.MeasurementNoise(0.0, 0.0, 0.0), **settings)
    assert float(rfjax.oracle.gain_error(quiet.K, base.K)) < 1e-13
    assert int(quiet.status) == int(base.status) and int(quiet.stats.rank) == int(base.stats.rank)
    noisy = rfjax.learn_lqr(A, B, Q, R, 0.3, measurement_noise=rfjax.MeasurementNoise(1e-4, 1e-4, 1e-4), **settings)
    assert float(noisy.stats.error_estimate) > 100 * float(base.stats.error_estimate)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(exploration=rfjax.Sinusoids(band=(5.0, 1.0))), "exploration.band: must be finite with low < high"),
        (dict(exploration=rfjax.Sinusoids(band=(0.0, 1.0))), "exploration.band: log spacing needs 0 < low"),
        (dict(exploration=rfjax.Sinusoids(tones=0)), "exploration.tones: must be an integer >= 1"),
        (dict(exploration=rfjax.Sinusoids(spacing="cubic")), "exploration.spacing"),
        (dict(exploration=rfjax.Sinusoids(amplitude=[1.0, 2.0, 3.0])), "exploration.amplitude"),
        (dict(exploration=rfjax.Sinusoids(amplitude=1.0), noise_scale=2.0), "noise_scale: give the exploration"),
        (dict(exploration=lambda t: jnp.ones(3)), r"exploration: nu\(t\) must return shape \[1\]"),
        (dict(exploration="sinusoids"), "exploration: must be None"),
        (dict(measurement_noise=(0.1, 0.1, 0.1)), "measurement_noise: must be a rfjax.data.MeasurementNoise"),
        (dict(measurement_noise=rfjax.MeasurementNoise(state=[0.1, 0.1, 0.1])), "measurement_noise.state"),
        (dict(measurement_noise=rfjax.MeasurementNoise(input=-1.0)), "measurement_noise.input: standard deviations"),
        (dict(accuracy=0.0), "accuracy: must be a finite number > 0"),
    ],
)
def test_bad_exploration_and_noise_are_named(kwargs, message):
    A, B = np.array([[-1.0, 0.5], [0.0, -2.0]]), np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match=message):
        rfjax.learn_lqr(A, B, np.eye(2), np.eye(1), 0.1, key=KEY, **kwargs)
