"""The model-based oracle against scipy and against its defining equations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from rfjax import formation, oracle, rotorcraft, tracking

Q_PAPER, R_PAPER = 100.0 * np.eye(4), np.eye(4)


def random_problems(rng, count, n, m, psd_rank=None):
    A = rng.normal(size=(count, n, n))
    B = rng.normal(size=(count, n, m))
    F = rng.normal(size=(count, n, psd_rank or n))
    Q = F @ np.swapaxes(F, -1, -2)
    G = rng.normal(size=(count, m, m))
    R = G @ np.swapaxes(G, -1, -2) + 0.5 * np.eye(m)
    gamma = rng.uniform(0.0, 3.0, count)
    return A, B, Q, R, gamma


def riccati_residual(A, B, Q, R, P):
    """‖Aᵀ P + P A + Q - P B R⁻¹ Bᵀ P‖_F, in numpy."""
    P = np.asarray(P)
    return np.linalg.norm(A.T @ P + P @ A + Q - P @ B @ np.linalg.solve(R, B.T) @ P)


@pytest.mark.parametrize("n, m, psd_rank", [(2, 1, None), (5, 2, None), (8, 3, 2), (12, 4, 4)])
def test_discounted_lqr_matches_scipy(n, m, psd_rank):
    rng = np.random.default_rng(n)
    A, B, Q, R, gamma = random_problems(rng, 16, n, m, psd_rank)  # 64 problems over the four cases
    P, K = oracle.discounted_lqr(A, B, Q, R, gamma)
    assert np.all(np.asarray(oracle.discounted_lqr_checked(A, B, Q, R, gamma).status) == oracle.CareStatus.SOLVED)
    for i in range(len(A)):
        P_ref = sl.solve_continuous_are(A[i] - gamma[i] / 2 * np.eye(n), B[i], Q[i], R[i])
        K_ref = -np.linalg.solve(R[i], B[i].T @ P_ref)
        assert np.linalg.norm(P[i] - P_ref) <= 1e-8 * np.linalg.norm(P_ref)
        assert np.linalg.norm(K[i] - K_ref) <= 1e-8 * np.linalg.norm(K_ref)
        # Riccati residual of the discounted ARE and the guaranteed margin Re λ < γ/2.
        As = A[i] - gamma[i] / 2 * np.eye(n)
        Pi = np.asarray(P[i])
        residual = As.T @ Pi + Pi @ As + Q[i] - Pi @ B[i] @ np.linalg.solve(R[i], B[i].T) @ Pi
        assert np.linalg.norm(residual) <= 1e-8 * max(1.0, np.linalg.norm(Q[i]))
        assert np.max(np.linalg.eigvals(A[i] + B[i] @ np.asarray(K[i])).real) < gamma[i] / 2


@pytest.mark.parametrize("b, q", [(1e-3, 1e-6), (1e-2, 1e-8), (1e-4, 1e-4)])
def test_refinement_reaches_scipy_residual_near_the_imaginary_axis(b, q):
    # Two oscillators with eigenvalues -1e-6 ± i and +1e-6 ± i. With B = b I and Q = q I the
    # Hamiltonian's eigenvalues are ±√(1e-12 + b² q) ± i: near the axis, where sign(H) alone
    # left a residual of 7e-5 ‖Q‖ (case 1) against scipy's 1.5e-15.
    A = sl.block_diag(*(np.array([[s, 1.0], [-1.0, s]]) for s in (-1e-6, 1e-6)))
    B, Q, R = b * np.eye(4), q * np.eye(4), np.eye(4)
    H = np.block([[A, -B @ B.T], [-Q, -A.T]])
    assert np.min(np.abs(np.linalg.eigvals(H).real)) < 1e-5
    solution = oracle.discounted_lqr_checked(A, B, Q, R, 0.0)
    assert int(solution.status) == oracle.CareStatus.SOLVED
    P_ref = sl.solve_continuous_are(A, B, Q, R)
    assert riccati_residual(A, B, Q, R, solution.P) <= 10 * riccati_residual(A, B, Q, R, P_ref)
    assert np.linalg.norm(solution.P - P_ref) <= 1e-8 * np.linalg.norm(P_ref)
    assert np.max(np.linalg.eigvals(A + B @ np.asarray(solution.K)).real) < 0


@pytest.mark.parametrize(
    "Q, R, message",
    [
        (-np.eye(2), np.eye(1), "^Q: must be positive semi-definite"),
        (np.stack([np.eye(2), np.diag([1.0, -1e-3])]), np.eye(1), "^Q: must be positive semi-definite"),
        (np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(1), "^Q: must be symmetric"),
        (np.eye(2), np.zeros((1, 1)), "^R: must be positive definite"),
        (np.eye(2), jnp.array([[-1.0]]), "^R: must be positive definite"),
    ],
)
def test_weights_are_refused_with_their_name(Q, R, message):
    A, B = np.diag([1.0, -1.0]), np.array([[1.0], [1.0]])
    for solve in (oracle.discounted_lqr, oracle.discounted_lqr_checked):
        with pytest.raises(ValueError, match=message):
            solve(A, B, Q, R, 0.0)


def test_traced_weights_are_not_checked_but_the_result_is():
    solve = jax.jit(oracle.discounted_lqr_checked)
    A, B = np.diag([-1.0, -2.0]), np.eye(2)
    # Q = -I/2: the ARE has a stabilising solution, negative definite (scipy finds it); no LQR problem.
    assert np.max(np.linalg.eigvalsh(sl.solve_continuous_are(A, B, -0.5 * np.eye(2), np.eye(2)))) < 0
    indefinite = solve(A, B, -0.5 * np.eye(2), np.eye(2), 0.0)
    assert int(indefinite.status) == oracle.CareStatus.INDEFINITE and np.all(np.isnan(indefinite.P))
    singular = solve(A, B, np.eye(2), np.zeros((2, 2)), 0.0)
    assert int(singular.status) == oracle.CareStatus.NON_FINITE and np.all(np.isnan(singular.K))
    # Jit and eager agree where there is a solution.
    jitted, eager = solve(A, B, np.eye(2), np.eye(2), 0.3), oracle.discounted_lqr(A, B, np.eye(2), np.eye(2), 0.3)
    np.testing.assert_allclose(jitted.P, eager[0], rtol=1e-14)
    assert int(jitted.status) == oracle.CareStatus.SOLVED


def test_no_stabilising_solution_is_nan_for_that_problem_only():
    rng = np.random.default_rng(4)
    A, B, Q, R, gamma = random_problems(rng, 6, 2, 1)
    # Problems 1-3 share a plant whose mode at +1 is uncontrollable (PBH rank test), so
    # A - γ/2 I is stabilisable only for γ > 2; at γ = 2 the mode sits on the imaginary axis.
    bad = np.diag([1.0, -1.0])
    assert np.linalg.matrix_rank(np.hstack([bad - np.eye(2), [[0.0], [1.0]]])) == 1
    A[1:4], B[1:4], gamma[1:4] = bad, [[0.0], [1.0]], [0.0, 1.0, 2.0]
    A[4], B[4], gamma[4] = bad, [[0.0], [1.0]], 2.5
    solution = oracle.discounted_lqr_checked(A, B, Q, R, gamma)
    P, K = oracle.discounted_lqr(A, B, Q, R, gamma)
    expected = [oracle.CareStatus.NOT_STABILISING if i in (1, 2, 3) else oracle.CareStatus.SOLVED for i in range(6)]
    np.testing.assert_array_equal(solution.status, expected)
    with pytest.raises(np.linalg.LinAlgError):  # scipy agrees there is none at γ = 0
        sl.solve_continuous_are(A[1], B[1], Q[1], R[1])
    for i in range(6):
        if i in (1, 2, 3):
            assert np.all(np.isnan(P[i])) and np.all(np.isnan(K[i])) and np.all(np.isnan(solution.P[i]))
            continue
        P_ref = sl.solve_continuous_are(A[i] - gamma[i] / 2 * np.eye(2), B[i], Q[i], R[i])
        assert np.linalg.norm(P[i] - P_ref) <= 1e-8 * np.linalg.norm(P_ref)
        np.testing.assert_array_equal(solution.P[i], P[i])


def oscillator(omega):
    return np.array([[0.0, omega], [-omega, 0.0]])


@pytest.mark.parametrize(
    "A, B, Q",
    [  # a mode on the imaginary axis that B cannot move, or that Q does not see (so need not be moved)
        (sl.block_diag(oscillator(1.0), [[-1.0]]), [[0.0], [0.0], [1.0]], np.eye(3)),
        (sl.block_diag(oscillator(1.3), [[1.0]]), [[1.0], [0.0], [1.0]], np.diag([0.0, 0.0, 1.0])),
        (sl.block_diag([[0.0]], [[-1.0, 2.0], [-2.0, -1.0]]), [[0.0], [1.0], [0.0]], np.eye(3)),
    ],
)
def test_a_mode_on_the_imaginary_axis_has_no_stabilising_solution(A, B, Q):
    # Rotated so that no entry is exactly structured.
    T = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    A, B, Q = T.T @ A @ T, T.T @ np.asarray(B), T.T @ Q @ T
    solution = oracle.discounted_lqr_checked(A, B, Q, np.eye(1), 0.0)
    assert int(solution.status) != oracle.CareStatus.SOLVED
    assert np.all(np.isnan(solution.P)) and np.all(np.isnan(solution.K))


def test_augmented_tracking_problem_is_nan_at_gamma_zero_and_solved_above():
    A, B, C = rotorcraft.matrices(rotorcraft.paper_followers())
    system = oracle.tracking_system(A, B, C, Q_PAPER)
    # DESIGN §3: the leader's double integrators are uncontrollable and marginal at γ = 0.
    solution = oracle.discounted_lqr_checked(system.A, system.B, system.Q, R_PAPER, np.array([[0.0], [0.3]]))
    np.testing.assert_array_equal(solution.status[0], oracle.CareStatus.NOT_STABILISING)
    assert np.all(np.isnan(solution.K[0]))
    np.testing.assert_array_equal(solution.status[1], oracle.CareStatus.SOLVED)
    np.testing.assert_allclose(solution.K[1], oracle.tracking_lqr(A, B, C, Q_PAPER, R_PAPER, 0.3).K, rtol=1e-8, atol=1e-10)
    As = np.asarray(system.A[0]) - 0.15 * np.eye(20)
    D_ref = sl.solve_continuous_are(As, np.asarray(system.B[0]), np.asarray(system.Q[0]), R_PAPER)
    assert np.linalg.norm(solution.P[1, 0] - D_ref) <= 1e-8 * np.linalg.norm(D_ref)


def test_discounted_lqr_broadcasts_gamma():
    rng = np.random.default_rng(7)
    A, B, Q, R, _ = random_problems(rng, 1, 4, 2)
    gammas = np.array([0.1, 0.5, 2.0])
    P, K = oracle.discounted_lqr(A[0], B[0], Q[0], R[0], gammas)
    assert P.shape == (3, 4, 4) and K.shape == (3, 2, 4)
    for j, g in enumerate(gammas):
        np.testing.assert_allclose(P[j], oracle.discounted_lqr(A[0], B[0], Q[0], R[0], g)[0], rtol=1e-12)


@pytest.mark.parametrize("gamma", [0.02, 0.3, 2.0])
def test_tracking_lqr_equals_full_augmented_solve(gamma):
    A, B, C = rotorcraft.matrices(rotorcraft.paper_followers())
    gain = oracle.tracking_lqr(A, B, C, Q_PAPER, R_PAPER, gamma)
    system = oracle.tracking_system(A, B, C, Q_PAPER)
    for i in range(5):
        As = np.asarray(system.A[i]) - gamma / 2 * np.eye(20)
        D_ref = sl.solve_continuous_are(As, np.asarray(system.B[i]), np.asarray(system.Q[i]), R_PAPER)
        K_ref = -np.asarray(system.B[i]).T @ D_ref
        assert np.linalg.norm(gain.K[i] - K_ref) <= 1e-8 * np.linalg.norm(K_ref)
        assert np.linalg.norm(gain.D[i] - D_ref) <= 1e-8 * np.linalg.norm(D_ref)
    # The cost weight sees only the output error: Q̄ = C_fsᵀ Q C_fs.
    X = np.random.default_rng(0).normal(size=20)
    e = np.asarray(system.C[0]) @ X
    assert X @ np.asarray(system.Q[0]) @ X == pytest.approx(e @ Q_PAPER @ e)


def test_tracking_gains_channel_by_channel_equal_the_whole_augmented_solve():
    from rfjax import channels

    params, _ = rotorcraft.sample_draws(jax.random.PRNGKey(5), jnp.arange(6), 5)
    A, B, C = (x[..., None, :, :] for x in rotorcraft.matrices(params))
    gammas = np.array([0.05, 1.0, 12.0, 30.0])
    q, r = np.array([100.0, 50.0, 100.0, 20.0]), np.array([1.0, 2.0, 1.0, 0.5])
    whole = oracle.tracking_lqr(A, B, C, np.diag(q), np.diag(r), gammas)
    split = channels.tracking_gains(A, B, C, q, r, gammas)
    for field in ("K_f", "K_s", "D"):
        a, b = np.asarray(getattr(whole, field)), np.asarray(getattr(split, field))
        assert a.shape == b.shape == (6, 5, 4) + a.shape[-2:]
        assert np.max(np.linalg.norm(a - b, axis=(-2, -1)) / np.linalg.norm(a, axis=(-2, -1))) < 1e-10, field
    K = np.asarray(split.K)
    for j, states in enumerate(block.states for block in tracking.TRACKING_BLOCKS):  # exact zeros across channels
        assert np.all(np.delete(K[..., j, :], states, axis=-1) == 0.0)


def test_regulator_equations_and_law_9():
    A, B, C = rotorcraft.matrices(rotorcraft.paper_followers())
    A_s, C_s = formation.leader_matrices(jnp.float64)
    chi, Lam = oracle.regulator_equations(A, B, C)
    np.testing.assert_allclose(A @ chi + B @ Lam, chi @ A_s, atol=1e-10)
    np.testing.assert_allclose(C @ chi, np.broadcast_to(C_s, (5, 4, 8)), atol=1e-12)
    # Law (9) with any stabilising K̂_f has zero steady-state error: its bias matrix vanishes.
    K_hat = oracle.tracking_lqr(A, B, C, Q_PAPER, R_PAPER, 0.1).K_f
    K = oracle.regulator_gain(K_hat, chi, Lam)
    E = oracle.tracking_bias(A, B, C, K[..., :12], K[..., 12:])
    assert np.max(np.abs(E)) < 1e-9


def test_tracking_bias_solves_its_sylvester_equation_and_grows_with_gamma():
    A, B, C = rotorcraft.matrices(rotorcraft.paper_followers())
    A_s, C_s = formation.leader_matrices(jnp.float64)
    speed = np.array([0, 0, 0, 0, 10, 10, 4, 0.0])
    biases = []
    for gamma in (0.01, 0.1, 1.0):
        gain = oracle.tracking_lqr(A, B, C, Q_PAPER, R_PAPER, gamma)
        E = np.asarray(oracle.tracking_bias(A, B, C, gain.K_f, gain.K_s))
        # Π from E: check (A + B K_f) Π + B K_s = Π A_s through an independent solve.
        for i in range(5):
            Acl = np.asarray(A[i] + B[i] @ gain.K_f[i])
            Pi = sl.solve_sylvester(Acl, -np.asarray(A_s), -np.asarray(B[i] @ gain.K_s[i]))
            np.testing.assert_allclose(E[i], np.asarray(C[i]) @ Pi - np.asarray(C_s), atol=1e-9)
        biases.append(np.linalg.norm(E @ speed, axis=-1))
    biases = np.array(biases)
    assert np.all(np.diff(biases, axis=0) > 0)  # every follower's bias grows with γ


def test_triangular_sylvester_solve_matches_scipy_and_refuses_a_lower_entry():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(7, 7))
    full = np.triu(rng.normal(size=(5, 5)))
    # The leader's -A_s (two levels, one LU), a full triangle (a level and an LU per column), a repeated diagonal.
    for T in (-np.asarray(formation.leader_matrices(jnp.float64)[0]), full, np.array([[1.0, 2, 0], [0, 1, -1], [0, 0, 3]])):
        C = rng.normal(size=(7, T.shape[0]))
        X = np.asarray(oracle.solve_sylvester_triangular(jnp.asarray(A), T, jnp.asarray(C)))
        np.testing.assert_allclose(X, sl.solve_sylvester(A, T, C), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="upper triangular"):
        oracle.solve_sylvester_triangular(jnp.asarray(A), full.T, jnp.asarray(rng.normal(size=(7, 5))))


@pytest.mark.parametrize(
    "margin, most_steps",
    [
        (lambda g: g - 10.3, 3),  # linear: regula falsi lands on the root
        (lambda g: jnp.tanh(4.0 * (g - 10.3)) + 0.2 * (g - 10.3) ** 2, 12),  # curved
        (lambda g: jnp.maximum(g - 10.3, 5.0 * (g - 10.3)) - 1e-3 * jnp.cos(9 * g), 20),  # a kink at the root
        (lambda g: jnp.where(g < 10.3, g - 10.3, jnp.nan), 60),  # no margin above the root: bisection
    ],
)
def test_first_crossing_narrows_the_grid_bracket_to_roundoff(margin, most_steps):
    lo, hi = 10.0, 10.0 * 1.076  # the 96-point grid's spacing
    run = jax.jit(lambda lo, hi: oracle._first_crossing(margin, lo, hi, margin(lo), margin(hi), jnp.asarray(True), 60))
    found, steps = run(jnp.asarray(lo), jnp.asarray(hi))
    # Bisection in numpy to the last float: the first γ whose margin is not negative.
    a, b = lo, hi
    while np.nextafter(a, b) < b:
        mid = 0.5 * (a + b)
        mid = mid if a < mid < b else np.nextafter(a, b)
        a, b = (mid, b) if float(margin(mid)) < 0 else (a, mid)
    assert not float(margin(found)) < 0
    assert abs(float(found) - b) <= 4 * np.finfo(float).eps * b
    assert int(steps) <= most_steps


def test_discount_bound_is_zero_for_rotorcraft_and_correct_otherwise():
    A, B, C = rotorcraft.matrices(rotorcraft.paper_followers())
    np.testing.assert_array_equal(np.asarray(oracle.discount_bound(B, C, Q_PAPER, R_PAPER)), 0.0)
    rng = np.random.default_rng(3)
    B = rng.normal(size=(4, 2))
    C = rng.normal(size=(2, 4))
    Q = np.diag([2.0, 3.0])
    R = np.diag([1.0, 4.0])
    M = B @ np.linalg.inv(R) @ B.T @ C.T @ Q @ C
    expected = 2 * np.sqrt(np.max(np.abs(np.linalg.eigvals(M))))
    assert float(oracle.discount_bound(B, C, Q, R)) == pytest.approx(expected, rel=1e-10)


def scipy_margin(A, B, C, gamma):
    n = A.shape[0]
    P = sl.solve_continuous_are(A - gamma / 2 * np.eye(n), B, C.T @ Q_PAPER @ C, R_PAPER)
    return np.max(np.linalg.eigvals(A - B @ B.T @ P).real)


def test_critical_discount_brackets_the_loss_of_stability():
    A, B, C = (np.asarray(x) for x in rotorcraft.matrices(rotorcraft.paper_followers()))
    gamma_c = np.asarray(oracle.critical_discount(A, B, C, Q_PAPER, R_PAPER))
    # The slow helicopter loses stability at a finite discount; the fast multirotors never do.
    assert np.isfinite(gamma_c[0]) and np.all(np.isinf(gamma_c[1:]))
    g = gamma_c[0]
    assert scipy_margin(A[0], B[0], C[0], g * (1 - 1e-6)) < 0 <= scipy_margin(A[0], B[0], C[0], g * (1 + 1e-6))
    for gamma in np.linspace(0.01, g * 0.999, 25):  # Hurwitz all the way below γ_c
        assert scipy_margin(A[0], B[0], C[0], gamma) < 0
    for i in range(1, 5):
        assert scipy_margin(A[i], B[i], C[i], 500.0) < 0


@pytest.mark.parametrize("n, m", [(2, 1), (4, 1), (6, 2)])
def test_optimal_abscissa_from_the_hamiltonian_matches_scipys_care_gain(n, m):
    rng = np.random.default_rng(40 + n)
    A, B, Q, R, gamma = random_problems(rng, 24, n, m)  # Q ≻ 0: every mode observed; B generic: controllable
    expected = []
    for i in range(len(A)):
        P = sl.solve_continuous_are(A[i] - gamma[i] / 2 * np.eye(n), B[i], Q[i], R[i])
        expected.append(np.max(np.linalg.eigvals(A[i] - B[i] @ np.linalg.solve(R[i], B[i].T @ P)).real))
    expected = np.array(expected)
    got = np.asarray(oracle.optimal_abscissa(A, B, Q, R, gamma))
    assert np.all(np.abs(got - expected) <= 1e-9 * (1.0 + np.abs(expected))), np.max(np.abs(got - expected))
    assert np.any(expected > 0) and np.any(expected < 0)  # both sides of the boundary are in the sample


def test_critical_discount_by_the_hamiltonian_equals_the_care_one_on_rotorcraft_channels():
    from rfjax import channels

    params, _ = rotorcraft.sample_draws(jax.random.PRNGKey(3), jnp.arange(12), 5)
    ((A, B, C, Q, R),) = channels.split(*rotorcraft.matrices(params), np.full(4, 100.0), np.ones(4), (channels.LATERAL,))
    by_care, by_hamiltonian, by_siso = (np.asarray(oracle.critical_discount(A, B, C, Q, R, margin=m))
                                        for m in oracle.MARGINS)  # fmt: skip
    for other in (by_hamiltonian, by_siso):
        assert np.array_equal(np.isinf(by_care), np.isinf(other)) and np.isfinite(by_care).sum() >= 10
        finite = np.isfinite(by_care)
        np.testing.assert_allclose(other[finite], by_care[finite], rtol=1e-11)
    with pytest.raises(ValueError, match="margin"):
        oracle.critical_discount(A, B, C, Q, R, margin="lyapunov")
    with pytest.raises(ValueError, match="margin: 'siso' needs one input"):
        oracle.critical_discount(np.eye(2), np.eye(2), np.eye(2), np.eye(2), np.eye(2), margin="siso")


def test_siso_abscissa_matches_scipys_care_gain():
    """The return-difference route against scipy's CARE gain: random plants of full relative degree
    (a chain of integrators under random feedback, observed at its first state) and the rotorcraft's
    four channels up to γ = 1000, whose structure gives them full relative degree."""
    from rfjax import channels

    def scipy_abscissa(A, B, Q, R, gamma):
        P = sl.solve_continuous_are(A - gamma / 2 * np.eye(len(A)), B, Q, R)
        return np.max(np.linalg.eigvals(A - B @ np.linalg.solve(R, B.T @ P)).real)

    rng = np.random.default_rng(7)
    cases = []
    for n in (2, 3, 4, 5):
        for _ in range(8):
            A = np.diag(np.ones(n - 1), 1)
            A[-1] = rng.uniform(-3.0, 3.0, n)
            B, C = np.eye(n)[:, -1:], np.eye(n)[:1] * rng.uniform(0.5, 2.0)
            cases.append((A, B, C, rng.uniform(0.1, 100.0), rng.uniform(0.1, 10.0), rng.uniform(0.0, 20.0)))
    params, _ = rotorcraft.sample_draws(jax.random.PRNGKey(5), jnp.arange(4), 5)
    for A_c, B_c, C_c, _, _ in channels.split(*rotorcraft.matrices(params), np.ones(4), np.ones(4)):
        A_c, B_c, C_c = (np.asarray(x).reshape((-1,) + x.shape[-2:]) for x in (A_c, B_c, C_c))
        n = A_c.shape[-1]
        for k, gamma in enumerate(np.geomspace(0.1, 1000.0, len(A_c))):
            markov = [(C_c[k] @ np.linalg.matrix_power(A_c[k], j) @ B_c[k]).item() for j in range(n)]
            assert markov[:-1] == [0.0] * (n - 1) and markov[-1] != 0.0  # relative degree n, by the model's structure
            cases.append((A_c[k], B_c[k], C_c[k], 100.0, 1.0, gamma))
    expected = np.array([scipy_abscissa(A, B, q * C.T @ C, np.array([[r]]), g) for A, B, C, q, r, g in cases])
    got = np.empty(len(cases))
    for n in {len(case[0]) for case in cases}:  # one call per plant size
        index = [i for i, case in enumerate(cases) if len(case[0]) == n]
        got[index] = oracle.siso_abscissa(*(np.stack([cases[i][k] for i in index]) for k in range(6)))
    assert np.all(np.abs(got - expected) <= 1e-9 * (1.0 + np.abs(expected))), np.max(np.abs(got - expected))
    assert np.any(expected > 0) and np.any(expected < 0)  # both sides of the boundary are in the sample


def test_siso_abscissa_refuses_a_plant_with_zeros_and_keeps_one_in_other_coordinates():
    """A zero (C Aᵏ B ≠ 0 for some k < n - 1) is left out of the return-difference formula: NaN there,
    from siso_abscissa and critical_discount alike, never a wrong number. The same plants of full
    relative degree given in random coordinates (T A T⁻¹, T B, C T⁻¹) still match scipy's CARE."""
    rng = np.random.default_rng(3)
    zeros, rotated, expected = [], [], []
    for _ in range(6):
        n = 4
        A = np.diag(np.ones(n - 1), 1)
        A[-1] = rng.uniform(-3.0, 3.0, n)
        B, C = np.eye(n)[:, -1:], np.eye(n)[:1].copy()
        with_zero = C.copy()
        with_zero[0, 2] = rng.choice([1e-6, 1e-3, 1.0])  # C A B = that entry: relative degree 2 instead of 4
        zeros.append((A, B, with_zero))
        T = rng.normal(size=(n, n)) + 3.0 * np.eye(n)
        T_inv = np.linalg.inv(T)
        rotated.append((T @ A @ T_inv, T @ B, C @ T_inv))
        P = sl.solve_continuous_are(A - 0.5 * np.eye(n), B, 10.0 * C.T @ C, np.eye(1))
        expected.append(np.max(np.linalg.eigvals(A - B @ B.T @ P).real))
    stack = lambda plants, k: np.stack([plant[k] for plant in plants])  # noqa: E731
    ones = np.ones(len(zeros))
    assert np.all(np.isnan(oracle.siso_abscissa(stack(zeros, 0), stack(zeros, 1), stack(zeros, 2), 10.0 * ones, ones, ones)))
    got = oracle.siso_abscissa(stack(rotated, 0), stack(rotated, 1), stack(rotated, 2), 10.0 * ones, ones, ones)
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-10)
    Q, R = 10.0 * np.eye(1), np.eye(1)
    A, B, C = zeros[0]
    assert np.isnan(oracle.critical_discount(A, B, C, Q, R, margin="siso"))
    A, B, C = rotated[0]
    by_siso, by_care = (float(oracle.critical_discount(A, B, C, Q, R, margin=m)) for m in ("siso", "care"))
    assert np.isfinite(by_siso) and by_siso == pytest.approx(by_care, rel=1e-9)


def lateral_channel(a1, a2, b, a3, a4, a5):
    """(A, B, C) of one lateral channel [θ, θ̇, p, ṗ] of eqs. (1)-(2), observed at its position."""
    A = np.array([[0, 1, 0, 0], [a1, a2, 0, 0], [0, 0, 0, 1], [a3, 0, a4, a5]], dtype=float)
    return A, np.array([[0.0], [b], [0.0], [0.0]]), np.eye(4)[2:3]


def box_corner_lateral_channels(rng, count: int):
    """Lateral channels (A, B, C) with each parameter at a face of the worst-case search's box (EDGE inside
    it) or uniform inside: gains near 0, modes from 1e-6 to 60 s⁻¹ apart."""
    from rfjax import worst_case

    box = worst_case.box("all")
    low, high = np.asarray(box.low)[:6], np.asarray(box.high)[:6]  # the x channel's a1, a2, b, a3, a4, a5
    plants = []
    for _ in range(count):
        u = rng.choice([worst_case.EDGE, 1.0 - worst_case.EDGE, rng.uniform()], size=6)
        plants.append(lateral_channel(*(low + u * (high - low))))
    return plants


def test_siso_abscissa_holds_at_the_corners_of_the_worst_case_box():
    """Where the channel's modes lie far apart (a2 = -60 beside modes of 1e-6) and its gain is near 0:
    the polynomial's coefficients from traces of powers (Faddeev–LeVerrier) put α off by up to 1.6e-2
    there, and the worst-case search reported γ_c = 0 for a channel whose γ_c is 0.098."""
    rng = np.random.default_rng(12)
    plants = box_corner_lateral_channels(rng, 32)
    gammas = np.geomspace(0.01, 1000.0, 7)
    A, B, C = (np.stack([plant[k] for plant in plants for _ in gammas]) for k in range(3))
    gamma = np.tile(gammas, len(plants))
    expected = []
    for A_i, B_i, C_i, g in zip(A, B, C, gamma):
        P = sl.solve_continuous_are(A_i - g / 2 * np.eye(4), B_i, 100.0 * C_i.T @ C_i, np.eye(1))
        expected.append(np.max(np.linalg.eigvals(A_i - B_i @ B_i.T @ P).real))
    expected = np.array(expected)
    got = np.asarray(oracle.siso_abscissa(A, B, C, 100.0, 1.0, gamma))
    assert np.all(np.abs(got - expected) <= 1e-9 * (1.0 + np.abs(expected))), np.max(np.abs(got - expected))
    # And γ_c itself, against the CARE's route, on these plants and on the search's false minimum (last).
    search_y = (-4e-4, -59.99917107509255, 5.968376468359216e-4, -5.00001, -5e-7, -1.264139654603162e-3)
    plants.append(lateral_channel(*search_y))
    A, B, C = (np.stack([plant[k] for plant in plants]) for k in range(3))
    Q, R = np.full((len(plants), 1, 1), 100.0), np.ones((len(plants), 1, 1))
    by_care, by_siso = (np.asarray(oracle.critical_discount(A, B, C, Q, R, margin=m)) for m in ("care", "siso"))
    assert np.array_equal(np.isinf(by_care), np.isinf(by_siso)) and np.isfinite(by_care).sum() >= 4
    np.testing.assert_allclose(by_siso[np.isfinite(by_care)], by_care[np.isfinite(by_care)], rtol=1e-9)
    assert by_care[-1] == pytest.approx(0.0976599, rel=1e-5)


def sweep_follower(draw: int, follower: int):
    """Follower ``follower`` of draw ``draw`` of the default study (seed 0), as (A, B, C)."""
    from rfjax.sweep import sweep_keys

    params, _ = rotorcraft.sample_draws(sweep_keys(0)[0], jnp.array([draw]), 5)
    return (np.asarray(x) for x in rotorcraft.matrices(jax.tree.map(lambda a: a[0, follower], params)))


def test_critical_discount_finds_a_loss_of_stability_between_its_grid_points():
    # This follower's margin rises above 0 near γ = 13.3 and falls back within 7 % of γ: on the
    # 96-point grid it is negative everywhere, and a grid search alone reported γ_c = inf.
    A, B, C = sweep_follower(524, 4)
    grid = np.geomspace(1e-3, 1.0, 95) * 1000.0
    assert max(scipy_margin(A, B, C, g) for g in grid) < 0
    g = float(oracle.critical_discount(A, B, C, Q_PAPER, R_PAPER))
    assert 13.0 < g < 13.6
    assert scipy_margin(A, B, C, g * (1 - 1e-6)) < 0 <= scipy_margin(A, B, C, g * (1 + 1e-6))
    assert all(scipy_margin(A, B, C, gamma) < 0 for gamma in np.linspace(0.01, g * 0.999, 200))


def test_care_derivative_matches_finite_differences():
    rng = np.random.default_rng(11)
    A, B, Q, R, _ = random_problems(rng, 1, 4, 2)
    A, B, Q, R = A[0], B[0], Q[0], R[0]
    dA = rng.normal(size=A.shape)

    def f(t):
        return oracle.discounted_lqr(A + t * dA, B, Q, R, 0.3)[0]

    _, tangent = jax.jvp(f, (0.0,), (1.0,))
    h = 1e-6
    fd = (f(h) - f(-h)) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=1e-6, atol=1e-8)
    grad = jax.grad(lambda t: jnp.sum(f(t) ** 2))(0.0)
    assert float(grad) == pytest.approx(float(jnp.sum(2 * f(0.0) * tangent)), rel=1e-8)
