"""Leader, graph (Assumption 1), desired states of eq. (7) and the distributed observer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rfjax import formation


def test_leader_matrices_constant_velocity():
    A_s, C_s = formation.leader_matrices(jnp.float64)
    s0 = np.array([0, 0, 5, 0, 10, 10, 4, 0.0])
    t = 2.5
    # ς(t) = expm(A_s t) ς(0); A_s is nilpotent (A_s² = 0), so expm = I + A_s t.
    np.testing.assert_array_equal(np.asarray(A_s @ A_s), 0)
    s_t = (np.eye(8) + t * np.asarray(A_s)) @ s0
    np.testing.assert_allclose(np.asarray(C_s) @ s_t, [25, 25, 15, 0])


def test_paper_graph_satisfies_assumption_1():
    g = formation.paper_graph()
    eig = np.linalg.eigvals(np.asarray(g.pinned_laplacian()))
    assert np.all(eig.real > 0)
    L = np.asarray(g.laplacian())
    np.testing.assert_allclose(L.sum(axis=1), 0)
    assert (0, 1) in g.edges() and (1, 2) in g.edges()


@pytest.mark.parametrize(
    "W, g, message",
    [
        (np.eye(3), np.ones(3), "self loop"),
        (np.array([[0, -1, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([1, 0, 0.0]), "negative"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0.0]]), np.array([1, 0, 0.0]), r"followers \[2\] cannot be reached"),
        (np.zeros((2, 3)), np.ones(2), "square"),
        (np.zeros((3, 3)), np.ones(2), "one pinning gain"),
    ],
)
def test_bad_graphs_are_refused(W, g, message):
    with pytest.raises(ValueError, match=message):
        formation.make_graph(W, g)


def test_unreachable_check_agrees_with_laplacian_spectrum():
    rng = np.random.default_rng(0)
    for _ in range(200):
        W = (rng.random((5, 5)) < 0.25) * rng.uniform(0.5, 2, (5, 5))
        np.fill_diagonal(W, 0)
        g = (rng.random(5) < 0.3) * 1.0
        eig = np.linalg.eigvals(np.diag(W.sum(1)) - W + np.diag(g))
        assumption_1 = bool(np.all(eig.real > 1e-9))
        try:
            formation.make_graph(W, g)
            accepted = True
        except ValueError:
            accepted = False
        assert accepted == assumption_1


def test_desired_states_fixed_point_of_eq_7():
    graph = formation.paper_graph()
    offsets = formation.polygon_offsets(5, 8.0)
    leader = jnp.array([1.0, -2, 5, 0, 10, 10, 4, 0])
    desired = np.asarray(formation.desired_states(graph, leader, offsets))
    np.testing.assert_allclose(desired, np.asarray(leader)[None] + np.asarray(offsets), atol=1e-12)
    # And it is a fixed point of eq. (7) written out with c_i = 1/(d_i + g_i).
    W, g = np.asarray(graph.W), np.asarray(graph.g)
    off = np.asarray(offsets)
    for i in range(5):
        acc = sum(W[i, j] * (desired[j] + off[i] - off[j]) for j in range(5)) + g[i] * (np.asarray(leader) + off[i])
        np.testing.assert_allclose(acc / (W[i].sum() + g[i]), desired[i], atol=1e-12)


def test_polygon_is_regular():
    offsets = np.asarray(formation.polygon_offsets(5, 8.0))[:, :2]
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 8.0)
    sides = np.linalg.norm(offsets - np.roll(offsets, -1, axis=0), axis=1)
    np.testing.assert_allclose(sides, 2 * 8.0 * np.sin(np.pi / 5))


def test_distributed_observer_converges_to_leader():
    graph = formation.paper_graph()
    A_s, _ = formation.leader_matrices(jnp.float64)
    leader0 = jnp.array([0.0, 0, 5, 0, 10, 10, 4, 0])
    eta0 = jax.random.normal(jax.random.PRNGKey(1), (5, 8)) * 10
    h, steps, coupling = 0.01, 1500, 2.0

    def rate(state):
        eta, leader = state
        return formation.observer_rate(eta, leader, graph, coupling), leader @ A_s.T

    def step(state, _):
        k1 = rate(state)
        k2 = rate(jax.tree.map(lambda s, k: s + 0.5 * h * k, state, k1))
        k3 = rate(jax.tree.map(lambda s, k: s + 0.5 * h * k, state, k2))
        k4 = rate(jax.tree.map(lambda s, k: s + h * k, state, k3))
        new = jax.tree.map(lambda s, a, b, c, d: s + h / 6 * (a + 2 * b + 2 * c + d), state, k1, k2, k3, k4)
        return new, None

    (eta, leader), _ = jax.lax.scan(step, (eta0, leader0), None, length=steps)
    np.testing.assert_allclose(np.asarray(leader), np.asarray(leader0 + steps * h * (A_s @ leader0)), rtol=1e-12)
    assert np.max(np.abs(np.asarray(eta) - np.asarray(leader)[None])) < 1e-6
