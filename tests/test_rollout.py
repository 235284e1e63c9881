"""Data collection: the recorded data satisfy the Bellman equation (28) of the true model,
and the integrator's stage quadrature (RK4, Gauss–Legendre) agrees with an independent
high-accuracy integration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sl

from rfjax import integrators, rollout
from rfjax._vech import off_diagonal_weights, vech_indices

STEPS, INTERVALS, DT = 40, 10, 0.0025  # ρ·dt ≈ 0.025 (ρ: plant and exploration rates)
# The same intervals (0.1 s) by each method: RK4 in 40 steps, the sixth-order Gauss method in 5,
# and the bound on the data's relative error each gives against the exact flight.
METHODS = {"rk4": (STEPS, DT, 1e-7), "gauss3": (5, 0.02, 1e-9)}


def plant(seed=0, n=4, m=2):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) - 2.0 * np.eye(n)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(3, n))
    Q = np.diag([1.0, 2.0, 3.0])
    K0 = 0.1 * rng.normal(size=(m, n))
    return A, B, C, Q, K0


def run(A, B, C, Q, K0, gammas, episodes=2, integrator="rk4"):
    steps, dt, _ = METHODS[integrator]
    X0 = jax.random.normal(jax.random.PRNGKey(5), (episodes, A.shape[0]))
    data = rollout.collect(
        A, B, C, Q, K0, X0, jnp.asarray(gammas), jax.random.PRNGKey(9), dt, 0.7,
        steps_per_interval=steps, intervals=INTERVALS, integrator=integrator,
    )  # fmt: skip
    return data, X0


@pytest.mark.parametrize("integrator", METHODS)
def test_data_satisfy_the_bellman_equation_of_the_true_model(integrator):
    A, B, C, Q, K0 = plant()
    R = np.diag([1.0, 0.5])
    gammas = [0.0, 0.4, 1.5]
    data, _ = run(A, B, C, Q, K0, gammas, integrator=integrator)
    n = A.shape[0]
    w2 = off_diagonal_weights(n)
    rows, cols = vech_indices(n)
    for j, gamma in enumerate(gammas):
        Acl = A + B @ K0 - gamma / 2 * np.eye(n)
        D = sl.solve_continuous_lyapunov(Acl.T, -(C.T @ Q @ C + K0.T @ R @ K0))  # value of K0
        H = -B.T @ D  # = R K^1
        Ixx = np.zeros((data.int_xx.shape[1], n, n))
        Ixx[:, rows, cols] = data.int_xx[j]
        Ixx[:, cols, rows] = data.int_xx[j]
        lhs = (data.delta_xx[j] * w2) @ D[rows, cols]
        lhs += 2 * np.einsum("iqa,aq->i", data.int_xu[j], H) - 2 * np.einsum("ap,ipq,aq->i", K0, Ixx, H)
        rhs = -data.int_cost[j] - np.einsum("ipq,pq->i", Ixx, K0.T @ R @ K0)
        scale = np.abs(data.int_cost[j]) + np.abs(lhs)
        assert np.max(np.abs(lhs - rhs) / scale) < METHODS[integrator][2] / 10


@pytest.mark.parametrize("integrator", METHODS)
def test_quadrature_matches_independent_integration(integrator):
    A, B, C, Q, K0 = plant(1)
    gammas = [0.0, 0.8]
    data, X0 = run(A, B, C, Q, K0, gammas, episodes=1, integrator=integrator)
    n, m = B.shape
    nu = rollout.sinusoids(jax.random.fold_in(jax.random.PRNGKey(9), 0), m, 0.7)
    amp, freq, phase = (np.asarray(x) for x in nu)
    steps, dt, rtol = METHODS[integrator]
    T = steps * dt

    def rhs(t, z, t0, gamma):
        X = z[:n]
        u = K0 @ X + np.sum(amp * np.sin(freq * t + phase), axis=-1)
        w = np.exp(-gamma * (t - t0))
        e = C @ X
        integrands = [w * np.outer(X, X)[np.triu_indices(n)], w * np.outer(X, u).ravel(), [w * e @ Q @ e]]
        return np.concatenate([A @ X + B @ u, *integrands])

    for j, gamma in enumerate(gammas):
        X = np.asarray(X0[0])
        for i in range(INTERVALS):
            t0 = i * T
            z0 = np.concatenate([X, np.zeros(n * (n + 1) // 2 + n * m + 1)])
            sol = si.solve_ivp(rhs, (t0, t0 + T), z0, args=(t0, gamma), method="DOP853", rtol=1e-12, atol=1e-14)
            z = sol.y[:, -1]
            X_end = z[:n]
            nv = n * (n + 1) // 2
            np.testing.assert_allclose(data.int_xx[j, i], z[n : n + nv], rtol=rtol, atol=1e-3 * rtol)
            np.testing.assert_allclose(data.int_xu[j, i].ravel(), z[n + nv : -1], rtol=rtol, atol=1e-3 * rtol)
            np.testing.assert_allclose(data.int_cost[j, i], z[-1], rtol=rtol)
            delta = np.exp(-gamma * T) * np.outer(X_end, X_end) - np.outer(X, X)
            np.testing.assert_allclose(data.delta_xx[j, i], delta[np.triu_indices(n)], rtol=10 * rtol, atol=1e-2 * rtol)
            X = X_end


def test_powers_by_doubling_match_repeated_products():
    # A block flown apart takes the powers of its Φ and of Φ^S by doubling: for any count, not only 2^k.
    M = np.random.default_rng(4).normal(size=(5, 5)) / 2.0
    for count in (1, 2, 3, 8, 13, 20):
        powers, top = rollout._powers(jnp.asarray(M), count)
        expected = [np.linalg.matrix_power(M, k) for k in range(count + 1)]
        np.testing.assert_allclose(powers, expected[:count], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(top, expected[count], rtol=1e-12, atol=1e-13)


def test_gamma_vector_shares_one_trajectory():
    A, B, C, Q, K0 = plant(2)
    together, _ = run(A, B, C, Q, K0, [0.2, 1.0])
    alone, _ = run(A, B, C, Q, K0, [1.0])
    for field in ("delta_xx", "int_xx", "int_xu", "int_cost"):
        np.testing.assert_allclose(getattr(together, field)[1], getattr(alone, field)[0], rtol=1e-13, atol=1e-15)
    assert together.delta_xx.shape == (2, 2 * INTERVALS, 10)


def test_exploration_is_seeded_with_the_documented_rms():
    nu = rollout.sinusoids(jax.random.PRNGKey(0), 3, 2.0)
    again = rollout.sinusoids(jax.random.PRNGKey(0), 3, 2.0)
    np.testing.assert_array_equal(nu.frequency, again.frequency)
    assert np.all((nu.frequency >= rollout.OMEGA_MIN) & (nu.frequency <= rollout.OMEGA_MAX))
    t = jnp.linspace(0.0, 4000.0, 400_001)
    rms = np.sqrt(np.mean(np.asarray(jax.vmap(nu)(t)) ** 2, axis=0))
    np.testing.assert_allclose(rms, 2.0, rtol=0.05)


def test_rotations_by_doubling_match_the_sines_of_the_multiples():
    # The exploration's samples are rotations by multiples of one angle, taken by doubling:
    # for any count, and over a long window (600 intervals), as accurate as sin(kθ) itself.
    angle = np.array([0.0, 0.013, 0.7, 3.1, 10.0])
    for count in (1, 2, 3, 13, 41, 600):
        C, S = rollout._rotations(jnp.cos(angle), jnp.sin(angle), count)
        k = np.arange(count)
        assert C.shape == S.shape == (angle.size, count)
        np.testing.assert_allclose(C, np.cos(angle[:, None] * k), rtol=0, atol=5e-12)
        np.testing.assert_allclose(S, np.sin(angle[:, None] * k), rtol=0, atol=5e-12)


@pytest.mark.parametrize("integrator", ["rk4", "gauss2", "gauss3"])
def test_exploration_samples_are_the_signal_at_the_stage_times(integrator):
    # A few sines and cosines per tone (_Tones), the samples from their rotations: the signal
    # ν_e(t) of each episode at t = i T + (k + c_j) h, every step k and sample time c_j of the
    # method (RK4's from a grid of half steps, the Gauss points each step's own), over 150 intervals.
    method = integrators.tableau(integrator)
    steps, intervals, h = 20, 150, 0.005
    keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(3), e))(jnp.arange(3))
    nu = jax.vmap(lambda k: rollout.sinusoids(k, 2, jnp.array([0.7, 1.3])))(keys)
    samples = rollout._exploration_samples(rollout._Tones.of(nu, steps * h, h, method), steps, intervals, method)
    within = np.arange(steps)[:, None] + np.asarray(method.sample_times)[None, :]  # [S, J]
    t = np.arange(intervals)[:, None, None] * steps * h + h * within[None]
    amp, freq, phase = (np.asarray(x) for x in nu)  # [E, m, tones]
    direct = np.einsum("emf,iskemf->ieskm", amp, np.sin(freq * t[..., None, None, None] + phase))
    J = len(method.sample_times)
    assert samples.shape == (intervals, 3, steps, J * 2)
    np.testing.assert_allclose(samples, direct.reshape(intervals, 3, steps, J * 2), rtol=0, atol=1e-12)


def test_steps_by_convolution_match_the_recurrence():
    # A small plant's steps on three levels (intervals, sub-intervals, steps), against the
    # step-by-step recurrence: S of one step, prime, a square, the defaults' 20, the regulator's 80.
    A, B, _, _, K0 = plant(3)
    step_map, _ = integrators.step_maps(jnp.asarray(A), jnp.asarray(B), jnp.asarray(K0), DT, integrators.RK4)
    rng = np.random.default_rng(11)
    X0 = rng.normal(size=(2, A.shape[0]))
    for steps, sub in ((1, 1), (7, 1), (16, 2), (20, 2), (80, 4)):
        assert rollout._sub_interval(steps, A.shape[0], 3 * B.shape[1]) == sub
        w = rng.normal(size=(6, 2, steps, 3 * B.shape[1]))
        conv = rollout._convolution(step_map, steps, w.shape[0])
        ours, last = rollout._steps_by_convolution(conv, jnp.asarray(X0), jnp.asarray(w))
        theirs, last_theirs = rollout._steps(step_map, jnp.asarray(X0), jnp.asarray(w))
        scale = np.max(np.abs(theirs))
        assert np.max(np.abs(ours - theirs)) < 1e-13 * scale, steps
        assert np.max(np.abs(last - last_theirs)) < 1e-13 * scale, steps
