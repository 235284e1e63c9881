"""The certificate from data against the true closed loop's eigenvalues, and γ_c from data against the oracle."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from rfjax import oracle, rotorcraft
from rfjax.certificate import (
    RUNG_STAGES,
    CertificateStatus,
    Verdict,
    _bracket_of_tests,
    _closed_loop,
    _cost_weight,
    _identified_policy_iteration,
    _identify_problem,
    _lyapunov_test,
    _smallest_eigenpair,
    certify,
    gamma_critical_from_data,
    refine_gamma_critical,
)
from rfjax.data import DataSettings, MeasurementNoise, rediscount
from rfjax.learner import Status, _noise_level_factor, learn
from rfjax.rollout import collect_problems
from rfjax.sweep import sweep_keys
from rfjax.tracking import PAPER_Q, PAPER_R, learn_tracking

SETTINGS = DataSettings(dt=0.01, steps_per_interval=10, intervals=20, episodes=6, noise_scale=1.0)


def _random_problems(seed: int, count: int = 3, n: int = 4, m: int = 2):
    """Random plants (some open-loop unstable) with a stabilising behaviour gain, and their data at γ = 0.5.

    One shape for every test, so that the rollout and the certificate compile once each.
    """
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(count, n, n)) / np.sqrt(n) + 0.3 * np.eye(n)
    B = rng.normal(size=(count, n, m))
    K0 = np.asarray(oracle.discounted_lqr(A, B, np.eye(n), np.eye(m), 0.0)[1])
    X0 = rng.normal(size=(count, SETTINGS.episodes, n))
    C = np.broadcast_to(np.eye(n), (count, n, n))
    Q = np.broadcast_to(np.eye(n), (count, n, n))
    data = collect_problems(A, B, C, Q, K0, X0, jnp.full((count, 1), 0.5), jax.random.PRNGKey(seed), SETTINGS)
    return A, B, K0, data


def _abscissa(A, B, K):
    return np.max(np.linalg.eigvals(A + B @ K).real, axis=-1)


def _never_wrong(cert, truth):
    verdict = np.asarray(cert.verdict)
    assert not np.any((verdict == Verdict.STABLE) & (truth >= 0))
    assert not np.any((verdict == Verdict.UNSTABLE) & (truth <= 0))
    assert np.all((np.asarray(cert.low) < truth) & (truth < np.asarray(cert.high)))


def test_certificate_brackets_the_true_abscissa_of_stable_and_unstable_gains():
    """Off-policy: gains other than the behaviour policy's, stable and unstable, on random plants."""
    A, B, K0, data = _random_problems(0)
    rng = np.random.default_rng(1)
    K = K0[:, None] + rng.normal(size=(3, 14, 2, 4)) * np.linspace(0.0, 2.0, 14)[None, :, None, None]
    truth = _abscissa(A[:, None], B[:, None], K)
    assert np.any(truth > 0.05) and np.any(truth < -0.05)
    cert = certify(data, K)
    assert np.all(np.asarray(cert.status) == CertificateStatus.CERTIFIED)
    assert np.all(np.asarray(cert.stats.rank) == 10 + 8)
    _never_wrong(cert, truth)
    decided = np.abs(truth) > 1e-3
    assert np.all(np.asarray(cert.verdict)[decided] == np.where(truth[decided] < 0, Verdict.STABLE, Verdict.UNSTABLE))
    error = np.abs(np.asarray(cert.abscissa) - truth)
    width = np.asarray(cert.high - cert.low)
    assert np.all((error < 1e-3) | (width > error))
    assert np.median(error) < 1e-5


def test_near_the_boundary_the_verdict_may_be_undecided_but_never_wrong():
    """Gains on the segment from K0 to an unstable gain, bisected onto max Re λ = 0, then nudged by ±1e-8..1e-2."""
    A, B, K0, data = _random_problems(2)
    rng = np.random.default_rng(3)
    K1 = K0 + 3.0 * rng.normal(size=K0.shape)
    while np.any(_abscissa(A, B, K1) <= 0):
        K1 = K0 + 2.0 * (K1 - K0)
    lo, hi = np.zeros(3), np.ones(3)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        unstable = _abscissa(A, B, K0 + mid[:, None, None] * (K1 - K0)) > 0
        lo, hi = np.where(unstable, lo, mid), np.where(unstable, mid, hi)
    shift = np.concatenate([-np.logspace(-2, -8, 7), np.logspace(-8, -2, 7)])
    t = hi[:, None] * (1.0 + shift[None, :])
    K = K0[:, None] + t[..., None, None] * (K1 - K0)[:, None]
    truth = _abscissa(A[:, None], B[:, None], K)
    cert = certify(data, K)
    _never_wrong(cert, truth)
    verdict = np.asarray(cert.verdict)
    assert np.all(verdict[np.abs(truth) > 1e-3] != Verdict.UNDECIDED)
    assert np.any(verdict == Verdict.UNDECIDED)  # the band exists: |max Re λ| ~ 1e-9 is not decided


@pytest.mark.parametrize("noise", [1e-6, 1e-4])
def test_with_measurement_noise_the_bracket_holds_the_true_abscissa(noise):
    """Noisy X and u on random plants, gains from near the behaviour policy out to unstable ones.

    The case behind the certificate's linear-range condition: without it, 25 of these 320
    brackets missed the truth at σ = 1e-6 (by up to 1e-4 s⁻¹), and 25 at σ = 1e-4 (by up to 0.22).
    """
    rng = np.random.default_rng(104)
    count, n, m = 8, 4, 2
    A = rng.normal(size=(count, n, n)) / np.sqrt(n) + 0.3 * np.eye(n)
    B = rng.normal(size=(count, n, m))
    K0 = np.asarray(oracle.discounted_lqr(A, B, np.eye(n), np.eye(m), 0.0)[1])
    X0 = rng.normal(size=(count, SETTINGS.episodes, n))
    eye = np.broadcast_to(np.eye(n), (count, n, n))
    K = K0[:, None] + rng.normal(size=(count, 40, m, n)) * np.geomspace(1e-3, 2.0, 40)[None, :, None, None]
    truth = _abscissa(A[:, None], B[:, None], K)
    data = collect_problems(A, B, eye, eye, K0, X0, jnp.full((count, 1), 0.5), jax.random.PRNGKey(4), SETTINGS,
                            noise=MeasurementNoise(noise, noise, 0.0))  # fmt: skip
    cert = certify(data, K)
    _never_wrong(cert, truth)
    decided = np.asarray(cert.verdict) != Verdict.UNDECIDED
    if noise == 1e-6:  # the band is still narrow: nearly every gain away from the boundary is decided
        assert np.mean(decided[np.abs(truth) > 1e-2]) > 0.9


def _problem(data, i: int, s: int):
    """Problem ``i`` of ``data`` (one recorded discount) identified on its first ``s`` states."""
    pick = [x[i, 0] for x in (data.delta_xx, data.int_xx, data.int_xu, data.gamma)]
    return _identify_problem(*pick, data.max_abs_state[i], s, 1e-12)


@pytest.mark.parametrize("noise", [0.0, 1e-4])
def test_the_staged_tests_give_the_full_ladders_bracket(noise):
    """Every rung tested for every gain, one test at a time, against the certificate's stages.

    A later stage is skipped only where it cannot narrow a bracket: wherever the full ladder
    is consistent, the certificate's ends are its ends, the same rungs of the same abscissa.
    The two are different compiled programs: at XLA's default optimisation level they round
    the abscissa differently in its last bits (3e-15 relative), while a different rung moves
    an end by at least 1e-7 of the scale.
    """
    rng = np.random.default_rng(21)
    count, n, m = 4, 4, 2
    A = rng.normal(size=(count, n, n)) / np.sqrt(n) + 0.3 * np.eye(n)
    B = rng.normal(size=(count, n, m))
    K0 = np.asarray(oracle.discounted_lqr(A, B, np.eye(n), np.eye(m), 0.0)[1])
    eye = np.broadcast_to(np.eye(n), (count, n, n))
    data = collect_problems(A, B, eye, eye, K0, rng.normal(size=(count, SETTINGS.episodes, n)), jnp.full((count, 1), 0.5),
                            jax.random.PRNGKey(22), SETTINGS, noise=MeasurementNoise(noise, noise, 0.0))  # fmt: skip
    K = K0[:, None] + rng.normal(size=(count, 12, m, n)) * np.geomspace(1e-3, 2.0, 12)[None, :, None, None]
    cert = certify(data, K)
    rungs = np.concatenate(RUNG_STAGES)
    compared = staged_ran = 0
    for i in range(count):
        problem = _problem(data, i, n)
        level = _noise_level_factor(problem.dof) / np.sqrt(problem.dof)
        for j in range(K.shape[1]):
            loop = _closed_loop(problem.ident, problem.gamma0, jnp.asarray(K[i, j]))
            a, d = float(loop.abscissa), float(loop.scale)
            alphas = np.concatenate([a + d * rungs, a - d * rungs, [0.5 * a, 0.0]])
            flags = [_lyapunov_test(problem.ident, loop, jnp.eye(n), level, problem.cond, 2.0 * x) for x in alphas]
            pd, indefinite = (np.array([bool(f[k]) for f in flags]) for k in (0, 1))
            low, high = (float(x) for x in _bracket_of_tests(alphas, pd, indefinite))
            first = [0, len(rungs), 2 * len(rungs), 2 * len(rungs) + 1]  # the first stage: ±1e-7, the midpoint, 0
            low1, high1 = (float(x) for x in _bracket_of_tests(alphas[first], pd[first], indefinite[first]))
            staged_ran += int(not (high1 <= a + d * RUNG_STAGES[1][0] and low1 >= a - d * RUNG_STAGES[1][0]))
            if low <= high:
                compared += 1
                ends = (float(cert.low[i, j]), float(cert.high[i, j]))
                assert ends == (pytest.approx(low, rel=1e-12, abs=1e-15), pytest.approx(high, rel=1e-12, abs=1e-15)), (i, j)
    assert compared >= 40
    if noise:
        assert staged_ran > 0  # some gains needed a later stage


def test_policy_iteration_through_the_identification_reaches_the_discounted_riccati_gain():
    """The refinement's probes: Q̄ from the recorded cost, then Algorithm 1 through the identification, against scipy."""
    A, B, K0, data = _random_problems(8)
    for i in range(3):
        weight, determined = _cost_weight(data.int_xx[i, 0], data.int_cost[i, 0], 4, 1e-12)
        assert bool(determined)
        np.testing.assert_allclose(np.asarray(weight), np.eye(4), atol=1e-8)
        problem = _problem(data, i, 4)
        for gamma in (0.0, 2.0):
            K, converged = _identified_policy_iteration(problem, gamma, weight, jnp.eye(2), jnp.asarray(K0[i]),
                                                        max_iters=30, tol=1e-12)  # fmt: skip
            P = scipy.linalg.solve_continuous_are(A[i] - 0.5 * gamma * np.eye(4), B[i], np.eye(4), np.eye(2))
            assert bool(converged)
            assert np.linalg.norm(np.asarray(K) + B[i].T @ P) < 1e-6 * np.linalg.norm(B[i].T @ P)
    # Fewer rows than the cost's 10 unknowns: not determined, and the refinement keeps the grid's answer.
    assert not bool(_cost_weight(data.int_xx[0, 0, :8], data.int_cost[0, 0, :8], 4, 1e-12)[1])


def test_the_smallest_eigenpair_in_closed_form_matches_lapack():
    """The 2 × 2 closed form of every test of the z and ψ channels, against numpy's eigh, degenerate cases included."""
    rng = np.random.default_rng(7)
    S = rng.normal(size=(200, 2, 2)) * np.logspace(-6, 6, 200)[:, None, None]
    S = S + np.swapaxes(S, -1, -2)
    S[:3] = [np.eye(2), np.diag([2.0, -1.0]), [[1.0, 1e-300], [1e-300, 1.0]]]  # equal, diagonal, nearly equal
    S[3] = [[1.0, 1e-9], [1e-9, 1.0 + 1e-12]]  # an off-diagonal entry above the diagonal's gap
    lam, vec = jax.vmap(_smallest_eigenpair)(jnp.asarray(S))
    lam_ref = np.linalg.eigvalsh(S)[:, 0]
    size = np.linalg.norm(S, axis=(-1, -2))
    assert np.all(np.abs(np.asarray(lam) - lam_ref) <= 4 * np.finfo(float).eps * size)
    np.testing.assert_allclose(np.linalg.norm(vec, axis=-1), 1.0, rtol=1e-14)
    residual = np.einsum("bij,bj->bi", S, vec) - np.asarray(lam)[:, None] * np.asarray(vec)
    assert np.all(np.linalg.norm(residual, axis=-1) <= 8 * np.finfo(float).eps * size)
    lam1, vec1 = _smallest_eigenpair(jnp.asarray(S[10, :1, :1]))  # s = 1, and s > 2 through eigh
    assert float(lam1) == S[10, 0, 0] and float(vec1[0]) == 1.0
    S4 = rng.normal(size=(4, 4))
    lam4, vec4 = _smallest_eigenpair(jnp.asarray(S4 + S4.T))
    assert np.isclose(float(lam4), np.linalg.eigvalsh(S4 + S4.T)[0], rtol=1e-13)


def test_rediscounted_data_learn_the_gain_of_another_discount():
    """The data recorded at γ = 0.5 give the discounted-LQR gain at γ = 2 and at γ = 0 (DESIGN §8)."""
    A, B, K0, data = _random_problems(5)
    gammas = np.array([2.0, 0.0])
    result = learn(rediscount(data, gammas), np.eye(2), K0)
    _, K = oracle.discounted_lqr(A[:, None], B[:, None], np.eye(4), np.eye(2), gammas[None, :])
    error = np.asarray(oracle.gain_error(result.K, K))
    assert np.all(np.isin(np.asarray(result.status), [Status.CONVERGED, Status.ILL_CONDITIONED]))
    assert np.all(error < 1e-5) and np.all(error < 10 * np.asarray(result.stats.error_estimate))


def test_bad_input_is_refused_or_flagged():
    A, B, K0, data = _random_problems(6)
    with pytest.raises(ValueError, match="K: must be"):
        certify(data, np.zeros((3, 1, 4)))  # m = 2 inputs, K with 1 row
    with pytest.raises(ValueError, match="K: must be"):
        certify(data, np.zeros((3, 2, 5)))  # more states than recorded
    with pytest.raises(ValueError, match="K: leading axes"):
        certify(data, np.zeros((5, 2, 4)))
    with pytest.raises(ValueError, match="weight"):
        certify(data, K0, weight=-np.eye(3))
    broken = data._replace(int_xx=data.int_xx.at[0, 0, 3, 0].set(jnp.nan))
    cert = certify(broken, K0)
    clean = certify(data, K0)
    ok = CertificateStatus.CERTIFIED
    assert np.asarray(cert.status).tolist() == [CertificateStatus.NON_FINITE, ok, ok]
    assert int(cert.verdict[0]) == Verdict.UNDECIDED and np.isnan(float(cert.abscissa[0]))
    # The other problems as if certified alone; the behaviour gains are stable, and said to be.
    np.testing.assert_array_equal(np.asarray(cert.abscissa)[1:], np.asarray(clean.abscissa)[1:])
    np.testing.assert_array_equal(np.asarray(clean.verdict), Verdict.STABLE)
    _never_wrong(clean, _abscissa(A, B, K0))
    np.testing.assert_allclose(np.asarray(clean.abscissa), _abscissa(A, B, K0), atol=1e-3)
    K_bad = np.array(K0)
    K_bad[1, 0, 0] = np.inf
    cert = certify(data, K_bad)
    assert np.asarray(cert.status).tolist() == [ok, CertificateStatus.NON_FINITE, ok]


@pytest.fixture(scope="module")
def followers():
    """Every configuration: the paper's five followers (nominal airframes, one loaded), five random
    draws, and two followers of the default study whose max Re λ rises above 0 and falls back
    between two points of the grid (draw 897's follower 1 and draw 524's follower 4)."""
    drawn = rotorcraft.sample(jax.random.PRNGKey(11), 1, 5)
    studied, _ = rotorcraft.sample_draws(sweep_keys(0)[0], jnp.array([897, 524]), 5)
    studied = jax.tree.map(lambda a: jnp.stack([a[0, 1], a[1, 4]]), studied)
    params = jax.tree.map(lambda a, b, c: jnp.concatenate([a, b[0], c]), rotorcraft.paper_followers(), drawn, studied)
    grid = np.geomspace(1.0, 32.0, 8)
    # The 20-state data: the certificate reads the follower's own 12 states off them.
    learned, data = learn_tracking(params, grid, key=jax.random.PRNGKey(12), structure="full")
    return params, grid, learned, data


def test_learned_tracking_gains_are_certified_like_the_oracle_says(followers):
    params, grid, learned, data = followers
    A, B, _ = rotorcraft.matrices(params)
    K_f = learned.K[..., : rotorcraft.N_STATE]
    truth = np.asarray(oracle.closed_loop_abscissa(A[:, None], B[:, None], K_f))
    cert = certify(data, K_f)
    _never_wrong(cert, truth)
    assert np.all(np.asarray(cert.verdict)[np.abs(truth) > 1e-3] != Verdict.UNDECIDED)
    assert np.max(np.abs(np.asarray(cert.abscissa) - truth)) < 1e-4


def test_gamma_critical_from_data_against_the_oracle(followers):
    params, grid, learned, data = followers
    A, B, C = rotorcraft.matrices(params)
    cert = certify(data, learned.K[..., : rotorcraft.N_STATE])
    found = gamma_critical_from_data(grid, cert)
    exact = np.asarray(oracle.critical_discount(A, B, C, PAPER_Q, PAPER_R))
    estimate, low, high = (np.asarray(x) for x in found)
    assert np.all(exact <= high)  # a gain certified unstable at γ: γ_c ≤ γ
    assert np.all(np.isinf(estimate[np.isinf(exact)]))  # never finite where the oracle says inf
    # Every grid gain the data call stable is stable (the grid cannot see excursions between its points).
    _, K = oracle.discounted_lqr(A[:, None], B[:, None], np.swapaxes(C, -1, -2)[:, None] @ PAPER_Q @ C[:, None], PAPER_R,
                                 grid[None, :])  # fmt: skip
    margin = np.asarray(oracle.closed_loop_abscissa(A[:, None], B[:, None], K))
    assert np.all(margin[grid[None, :] <= low[:, None]] < 0)
    inside = np.isfinite(high) & (low > 0)
    assert inside.sum() >= 3
    assert np.all((low[inside] <= exact[inside]) & (np.abs(estimate[inside] / exact[inside] - 1) < 0.15))
    stepped_over = np.isfinite(exact[-2:]) & np.isinf(high[-2:])  # the grid alone misses both excursions
    assert np.all(stepped_over), (exact[-2:], high[-2:])
    with pytest.raises(ValueError, match="gammas"):
        gamma_critical_from_data(grid[::-1], cert)
    # Learning and certifying inside the bracket, from the same data rediscounted, narrows it onto γ_c.
    # Where the grid sees no unstable gain, a search near a maximum of the certified abscissa finds the excursions.
    refined = refine_gamma_critical(data, PAPER_R, grid, learned.K, cert, states=rotorcraft.N_STATE, steps=6)
    r_estimate, r_low, r_high = (np.asarray(x) for x in refined)
    assert np.all((r_high <= high) & (r_low <= exact) & (exact <= r_high))
    assert np.all(r_low[inside] >= low[inside])
    finite = np.isfinite(exact)
    assert finite.sum() >= 5
    assert np.all(np.abs(r_estimate[finite] / exact[finite] - 1) < 0.02), (r_estimate, exact)
    assert np.all(np.isinf(r_estimate[~finite]))
    # Nothing needed below 0: every follower keeps the grid's answer, with no probe.
    kept = refine_gamma_critical(
        data, PAPER_R, grid, learned.K, cert, states=rotorcraft.N_STATE, needed_below=np.zeros(len(exact))
    )
    for got, want in zip(kept, found):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(ValueError, match="needed_below"):
        refine_gamma_critical(data, PAPER_R, grid, learned.K, cert, states=rotorcraft.N_STATE, needed_below=np.zeros(2))
