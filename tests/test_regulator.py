"""The output regulator learned from data (rfjax.regulator, DESIGN §7) against independent references.

K_f against scipy's CARE on the 12-state follower; Π and Γ against the model's regulator
equations (8), solved here by a Kronecker system of our own; the steady state of the
learned law (9) by scipy's Sylvester solver; and the formation flown with it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from rfjax import flight, formation, output_regulation, rotorcraft
from rfjax.data import BellmanData
from rfjax.learner import Status
from rfjax.oracle import tracking_system
from rfjax.regulator import follower_data, learn_regulator, solution_basis
from rfjax.rollout import collect_problems

A_S, C_S = (np.asarray(M) for M in formation.leader_matrices(jnp.float64))
Q, R = 100.0 * np.eye(4), np.eye(4)
LEADER_VELOCITY = np.array([0.0, 0.0, 0.0, 0.0, 10.0, 10.0, 4.0, 0.0])  # the paper's leader, its velocity half


def _care_gain(A, B, C):
    P = sl.solve_continuous_are(A, B, C.T @ Q @ C, R)
    return -np.linalg.solve(R, B.T @ P)


def _regulator_equations(A, B, C):
    """(Π, Γ) of eq. (8) by the Kronecker form of [A Π + B Γ − Π A_s; C Π] = [0; C_s], column-major vec."""
    n, m, r = A.shape[0], B.shape[1], A_S.shape[0]
    top = np.hstack([np.kron(np.eye(r), A) - np.kron(A_S.T, np.eye(n)), np.kron(np.eye(r), B)])
    bottom = np.hstack([np.kron(np.eye(r), C), np.zeros((C.shape[0] * r, m * r))])
    x = np.linalg.solve(np.vstack([top, bottom]), np.concatenate([np.zeros(n * r), C_S.reshape(-1, order="F")]))
    return x[: n * r].reshape(n, r, order="F"), x[n * r :].reshape(m, r, order="F")


def _steady_state_error(A, B, C, K):
    """Position error [m] of the law u = K [x; ς] once transients die: (C Π_cl − C_s) ς at the leader's velocity."""
    n = A.shape[0]
    Pi = sl.solve_sylvester(A + B @ K[:, :n], -A_S, -B @ K[:, n:])  # (A + B K_f) Π − Π A_s = −B K_s
    return np.linalg.norm(((C @ Pi - C_S) @ LEADER_VELOCITY)[:3])


def _rel(X, Y):
    return np.linalg.norm(X - Y) / np.linalg.norm(Y)


def _check_against_references(params, result):
    A, B, C = (np.asarray(M).reshape((-1,) + M.shape[-2:]) for M in rotorcraft.matrices(params))
    K_f, Pi, Gamma, K = (
        np.asarray(x).reshape((-1,) + x.shape[-2:]) for x in (result.K_f, result.Pi, result.Gamma, result.K)
    )
    errors = []
    for i in range(A.shape[0]):
        Pi_ref, Gamma_ref = _regulator_equations(A[i], B[i], C[i])
        errors.append(
            (
                _rel(K_f[i], _care_gain(A[i], B[i], C[i])),
                _rel(Pi[i], Pi_ref),
                _rel(Gamma[i], Gamma_ref),
                _steady_state_error(A[i], B[i], C[i], K[i]),
            )
        )
    return np.array(errors)


@pytest.fixture(scope="module")
def paper():
    params = rotorcraft.paper_followers()
    result, data = output_regulation.learn_output_regulator(params, key=jax.random.PRNGKey(0))
    return params, jax.tree.map(np.asarray, result), data


def test_paper_followers_match_the_model_based_regulator(paper):
    params, result, _ = paper
    errors = _check_against_references(params, result)
    assert np.all(result.status == Status.CONVERGED), result.status
    assert np.max(errors[:, 0]) < 1e-8  # K_f, relative (measured ≤ 2.4e-10)
    assert np.max(errors[:, 1]) < 1e-6  # Π (≤ 1.1e-7)
    assert np.max(errors[:, 2]) < 1e-6  # Γ (≤ 1.1e-8)
    assert np.max(errors[:, 3]) < 1e-6  # steady-state error [m] at the leader's 14.7 m/s
    # The verdict's estimate tracks the error it describes (on 250 random followers it was 0.7 to 12 times the truth).
    true = np.maximum(errors[:, 1], errors[:, 2])
    assert np.all(result.stats.error_estimate > 0.3 * true) and np.all(result.stats.error_estimate < 30 * true)
    assert np.all(result.stats.sylvester_rank == 96) and np.all(result.stats.regulator_rank == 96)


def test_the_learned_law_flies_the_formation_to_its_slots(paper):
    """From the paper's initial states (not in the learning data), observers starting at zero: the slot error vanishes."""
    params, result, _ = paper
    A, B, C = rotorcraft.matrices(params)
    x0 = np.zeros((5, 12))
    x0[:, [2, 6, 8]] = [(3, 15, 0), (-15, 5, 0), (-10, -5, 0), (20, -10, 0), (10, 5, 0)]
    x0[:, 9] = 5.0
    leader0 = np.array([0.0, 0.0, 5.0, 0.0, 10.0, 10.0, 4.0, 0.0])
    offsets = formation.polygon_offsets(5, 10.0)
    flown = flight.fly(
        A, B, C, jnp.asarray(result.K), formation.paper_graph(), offsets, leader0, x0, jnp.zeros((5, 8)), 3.0, 0.0025,
        records=30, record_every=400,
    )  # fmt: skip
    final = np.linalg.norm(np.asarray(flown.slot_error)[-1, :, :3], axis=-1)
    assert np.max(final) < 1e-6, final
    assert np.max(np.linalg.norm(np.asarray(flown.slot_error)[0, :, :3], axis=-1)) > 1.0  # it did start away


def test_random_draws_match_the_model_based_regulator():
    """Two draws of five followers, every configuration and payload mixed (a4 ≤ 0: some plants without an integrator)."""
    for draw in (3, 11):
        # One draw at a time, in the paper fixture's batch shape: its compiled programs serve again.
        params = jax.tree.map(lambda x: x[0], rotorcraft.sample(jax.random.PRNGKey(draw), 1, 5))
        result, _ = output_regulation.learn_output_regulator(params, key=jax.random.PRNGKey(draw + 1))
        result = jax.tree.map(np.asarray, result)
        errors = _check_against_references(params, result)
        converged = result.status == Status.CONVERGED
        assert converged.sum() >= 4, result.status
        assert np.max(errors[:, 0]) < 1e-7
        assert np.max(errors[converged, 1:3]) < 1e-6
        assert np.max(errors[:, 3]) < 1e-6


def test_a_start_that_does_not_stabilise_is_flagged_never_used_silently(paper):
    """K0 = 0 (marginally stable loop: undiscounted evaluation singular) and K0 = −K_f (unstable) are not converged."""
    params, result, data = paper
    one = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), data)  # follower 1's data, five times
    K_good = result.gain.K[0]
    K0 = jnp.stack([K_good, jnp.zeros_like(K_good), -K_good, K_good, -K_good])
    C = rotorcraft.matrices(params)[2][0]
    flagged = learn_regulator(one, C, C_S, Q, R, K0)
    status = np.asarray(flagged.status)
    assert status[0] == Status.CONVERGED and flagged.start is None
    np.testing.assert_allclose(flagged.K_f[0], result.K_f[0], rtol=0, atol=1e-9 * np.linalg.norm(result.K_f[0]))
    assert np.all(status[[1, 2, 4]] != Status.CONVERGED), [Status(int(s)).label for s in status]
    assert Status(int(status[2])) in (Status.NOT_ADMISSIBLE, Status.DIVERGED, Status.NON_FINITE)


def test_a_reference_that_does_not_follow_the_leader_dynamics_is_flagged():
    """ς driven by more than ς̇ = A_s ς (as by an observer still converging): the fits fail, and the verdict says so."""
    params = rotorcraft.paper_followers()
    A, B, C = rotorcraft.matrices(params)
    system = tracking_system(A, B, C, jnp.asarray(Q))
    settings = output_regulation.REGULATOR_SETTINGS
    leak = jnp.zeros((20, 4)).at[16:, :].set(0.05 * jnp.eye(4))  # the reference's velocities pushed by the input
    X0 = jax.random.normal(jax.random.PRNGKey(5), (5, settings.episodes, 20))
    data = collect_problems(
        system.A, system.B + leak, system.C, jnp.broadcast_to(jnp.asarray(Q), (5, 4, 4)), jnp.zeros((5, 4, 20)), X0,
        jnp.tile(jnp.asarray([1.0, 0.0]), (5, 1)), jax.random.PRNGKey(6), settings,
    )  # fmt: skip
    result = learn_regulator(data, C, C_S, Q, R)
    assert np.all(np.asarray(result.gain.status) == Status.CONVERGED)  # x's own dynamics are intact: K_f is learned
    assert np.all(np.asarray(result.status) != Status.CONVERGED), result.status
    assert np.all(np.asarray(result.stats.sylvester_residual) > 1e-6)


def test_the_basis_spans_the_solutions_of_C_X_equal_C_s():
    C = np.asarray(rotorcraft.matrices(rotorcraft.paper_followers())[2][0])
    basis = np.asarray(solution_basis(jnp.asarray(C), jnp.asarray(C_S)))
    assert basis.shape == (1 + 8 * 8, 12, 8)
    np.testing.assert_allclose(C @ basis[0], C_S, atol=1e-15)
    np.testing.assert_allclose(np.einsum("pn,jnr->jpr", C, basis[1:]), 0.0, atol=1e-15)
    flat = basis[1:].reshape(64, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(64), atol=1e-14)  # orthonormal, hence independent


def test_follower_data_are_the_data_of_the_follower_alone(paper):
    """The x-block of the augmented data equals the data collected on the 12-state plant with cost yᵀQy."""
    params, _, data = paper
    A, B, C = rotorcraft.matrices(params)
    settings = output_regulation.REGULATOR_SETTINGS
    X0 = jax.random.normal(jax.random.PRNGKey(1), (5, settings.episodes, 20))
    system = tracking_system(A, B, C, jnp.asarray(Q))
    args = (jnp.broadcast_to(jnp.asarray(Q), (5, 4, 4)), jnp.tile(jnp.asarray([1.0, 0.0]), (5, 1)), jax.random.PRNGKey(2))
    full = collect_problems(system.A, system.B, system.C, args[0], jnp.zeros((5, 4, 20)), X0, args[1], args[2], settings)
    own = collect_problems(A, B, C, args[0], jnp.zeros((5, 4, 12)), X0[..., :12], args[1], args[2], settings)
    picked = follower_data(full, C, jnp.asarray(Q))
    for name in BellmanData._fields[:4]:
        np.testing.assert_allclose(
            getattr(picked, name), getattr(own, name), rtol=1e-12, atol=1e-12 * np.abs(getattr(own, name)).max()
        )


def test_bad_arguments_name_themselves(paper):
    params, _, data = paper
    C = rotorcraft.matrices(params)[2]
    discounted_only = data._replace(gamma=jnp.ones_like(data.gamma))
    with pytest.raises(ValueError, match="data.gamma"):
        learn_regulator(discounted_only, C, C_S, Q, R)
    with pytest.raises(ValueError, match="C, C_s"):
        learn_regulator(data, C[..., :10], C_S, Q, R)
    with pytest.raises(ValueError, match="K0"):
        learn_regulator(data, C, C_S, Q, R, jnp.zeros((4, 20)))
    with pytest.raises(ValueError, match="Q:"):
        learn_regulator(data, C, C_S, np.eye(12), R)
    with pytest.raises(ValueError, match="R:"):
        learn_regulator(data, C, C_S, Q, np.eye(3))
    undiscounted_only = data._replace(gamma=jnp.zeros_like(data.gamma))
    with pytest.raises(ValueError, match="K0"):
        learn_regulator(undiscounted_only, C, C_S, Q, R)
