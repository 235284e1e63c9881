"""The data's one-step methods: each step map against an independent reference (the RK4
formulas written out, the matrix exponential, a high-accuracy ODE solve) and its order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sl

import rfjax
from rfjax import integrators, oracle
from rfjax.integrators import GAUSS2, GAUSS3, INTEGRATORS, RK4, step_maps


def plant(seed=0, n=5, m=2):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) - 1.5 * np.eye(n)
    return A, rng.normal(size=(n, m)), 0.3 * rng.normal(size=(m, n))


def test_rk4_maps_are_the_classical_formulas():
    # The step and its stages applied to random z = [X, ν(t), ν(t+h/2), ν(t+h)], against RK4 written out.
    A, B, K0 = plant()
    n, m = B.shape
    h = 0.03
    step, stages = (np.asarray(x) for x in step_maps(jnp.asarray(A), jnp.asarray(B), jnp.asarray(K0), h, RK4))
    z = np.random.default_rng(1).normal(size=n + 3 * m)
    X, nu0, nu_half, nu1 = z[:n], z[n : n + m], z[n + m : n + 2 * m], z[n + 2 * m :]

    def rate(X, nu):
        u = K0 @ X + nu
        return A @ X + B @ u, u

    k1, u1 = rate(X, nu0)
    X2 = X + 0.5 * h * k1
    k2, u2 = rate(X2, nu_half)
    X3 = X + 0.5 * h * k2
    k3, u3 = rate(X3, nu_half)
    X4 = X + h * k3
    k4, u4 = rate(X4, nu1)
    np.testing.assert_allclose(step @ z, X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(stages @ z, np.concatenate([X, X2, X3, X4, u1, u2, u3, u4]), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("method", [GAUSS2, GAUSS3])
def test_gauss_stages_solve_the_collocation_equations(method):
    # X_j = X + h Σ_l a_jl (A X_l + B u_l) with u_l = K0 X_l + ν(t + c_l h), and the step adds h Σ b_l of the rates.
    A, B, K0 = plant(2)
    n, m = B.shape
    s, h = method.stages, 0.05
    step, stages = (np.asarray(x) for x in step_maps(jnp.asarray(A), jnp.asarray(B), jnp.asarray(K0), h, method))
    z = np.random.default_rng(3).normal(size=n + s * m)
    X_stage = (stages @ z)[: s * n].reshape(s, n)
    u_stage = (stages @ z)[s * n :].reshape(s, m)
    nu = z[n:].reshape(s, m)
    np.testing.assert_allclose(u_stage, X_stage @ K0.T + nu, rtol=1e-13, atol=1e-13)
    rates = X_stage @ A.T + u_stage @ B.T
    np.testing.assert_allclose(X_stage, z[:n] + h * np.asarray(method.a) @ rates, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(step @ z, z[:n] + h * np.asarray(method.b) @ rates, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("method", INTEGRATORS.values())
def test_each_method_has_its_order(method):
    # Over 1 s of ẋ = (A + B K0) x, the error against the matrix exponential falls by 2^order a halving of h;
    # and the weights integrate t^k exactly for k < order (the quadrature conditions).
    A, B, K0 = plant(4)
    n = A.shape[0]
    exact = sl.expm(A + B @ K0)
    errors = []
    for steps in (8, 16):
        step, _ = step_maps(jnp.asarray(A), jnp.asarray(B), jnp.asarray(K0), 1.0 / steps, method)
        errors.append(np.abs(np.linalg.matrix_power(np.asarray(step)[:, :n], steps) - exact).max())
    assert abs(np.log2(errors[0] / errors[1]) - method.order) < 0.3, errors
    b, c = np.asarray(method.b), np.asarray(method.c)
    for k in range(method.order):
        assert abs(b @ c**k - 1.0 / (k + 1)) < 1e-14, k


def test_gauss_data_are_exact_to_many_more_digits_than_rk4():
    # One forced flight, the state after 1 s against a tight ODE solve: the sixth-order Gauss method in
    # steps of 20 ms (the tracking data's) is closer than RK4 in steps of 5 ms, which take four times the work.
    A, B, K0 = plant(5)
    n, m = B.shape
    nu = rfjax.rollout.sinusoids(jax.random.PRNGKey(0), m, 1.0)
    amp, freq, phase = (np.asarray(x) for x in nu)

    def signal(t):
        return np.sum(amp * np.sin(freq * t + phase), axis=-1)

    X0 = np.ones(n)
    exact = si.solve_ivp(
        lambda t, x: (A + B @ K0) @ x + B @ signal(t), (0, 1), X0, method="DOP853", rtol=1e-13, atol=1e-13
    ).y[:, -1]

    def fly(method, steps):
        h = 1.0 / steps
        step, _ = (np.asarray(x) for x in step_maps(jnp.asarray(A), jnp.asarray(B), jnp.asarray(K0), h, method))
        X = X0
        for k in range(steps):
            X = step @ np.concatenate([X, *(signal((k + c) * h) for c in method.sample_times)])
        return np.abs(X - exact).max()

    gauss, rk4 = fly(GAUSS3, 50), fly(RK4, 200)
    assert gauss < rk4 / 10, (gauss, rk4)


def test_learned_gain_error_is_the_integration_error():
    # The same data settings but for the method: the gain learned from Gauss data is far closer to the
    # oracle's than the one from RK4 data at the same dt (ρ dt ≈ 0.2 here, where RK4's error shows), on a
    # random plant: what separates the learned gain from the oracle's is the simulator's integration error.
    rng = np.random.default_rng(7)
    n, m = 4, 2
    A = rng.normal(size=(n, n)) - 2.0 * np.eye(n)
    B = rng.normal(size=(n, m))
    Q, R, gamma = np.eye(n), np.eye(m), 0.3
    K_star = np.asarray(oracle.discounted_lqr(A, B, Q, R, gamma)[1])
    errors, status = {}, {}
    for name in ("rk4", "gauss3"):
        result = rfjax.learn_lqr(A, B, Q, R, gamma, key=jax.random.PRNGKey(1), dt=0.02, episodes=4, integrator=name)
        status[name] = rfjax.Status(int(result.status))
        errors[name] = np.linalg.norm(np.asarray(result.K) - K_star) / np.linalg.norm(K_star)
    assert status["gauss3"] == rfjax.Status.CONVERGED, status
    assert errors["gauss3"] < 1e-9 and errors["gauss3"] < errors["rk4"] / 100, errors


def test_an_unknown_method_is_refused_by_name():
    with pytest.raises(ValueError, match="integrator: must be one of rk4, gauss2, gauss3"):
        integrators.tableau("euler")
    with pytest.raises(ValueError, match="integrator"):
        rfjax.learn_lqr(-np.eye(2), np.eye(2), np.eye(2), np.eye(2), 0.1, key=jax.random.PRNGKey(0), integrator="rk45")
