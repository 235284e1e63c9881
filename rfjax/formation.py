"""The virtual leader, the communication graph and the formation (paper eqs. 6-7, DESIGN §2).

Leader and desired states live in the 8-dimensional reference space::

    ς = [p_x, p_y, p_z, ψ, ṗ_x, ṗ_y, ṗ_z, ψ̇],   ς̇ = A_s ς,   y_r = C_s ς

The paper prints C_s as an 8×8 matrix with an I_3 block; the reference output is
y_r = [p_x, p_y, p_z, ψ], so C_s = [I_4 0].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

N_REF = 8


def leader_matrices(dtype=None) -> tuple[jax.Array, jax.Array]:
    """``(A_s [8, 8], C_s [4, 8])`` of eq. (6): constant-velocity motion in x, y, z and yaw."""
    A_s = jnp.zeros((N_REF, N_REF), dtype).at[:4, 4:].set(jnp.eye(4, dtype=dtype))
    C_s = jnp.zeros((4, N_REF), dtype).at[:, :4].set(jnp.eye(4, dtype=dtype))
    return A_s, C_s


class Graph(NamedTuple):
    """Weighted digraph of the followers plus pinning to the leader.

    ``W[i, j] > 0`` when follower i receives from follower j (no self loops);
    ``g[i] > 0`` when follower i receives from the leader. Build with :func:`make_graph`,
    which checks Assumption 1.
    """

    W: jax.Array  # [n, n]
    g: jax.Array  # [n]

    @property
    def n(self) -> int:
        return self.W.shape[-1]

    def laplacian(self) -> jax.Array:
        """L = D - W with D = diag(Σ_j w_ij), the in-degree matrix."""
        return jnp.diag(self.W.sum(-1)) - self.W

    def pinned_laplacian(self) -> jax.Array:
        """L + G; Assumption 1 holds iff all its eigenvalues have positive real part."""
        return self.laplacian() + jnp.diag(self.g)

    def edges(self) -> list[tuple[int, int]]:
        """Directed edges (sender, receiver) with 0 the leader and i + 1 follower i."""
        W, g = np.asarray(self.W), np.asarray(self.g)
        lead = [(0, i + 1) for i in np.flatnonzero(g > 0)]
        return lead + [(j + 1, i + 1) for i, j in zip(*np.nonzero(W > 0))]


def make_graph(W, g) -> Graph:
    """Validated :class:`Graph`.

    Refuses non-square or non-finite weights, negative weights, self loops, and graphs
    that break Assumption 1 (some follower cannot be reached from the leader).
    """
    W = np.asarray(W, dtype=float)
    g = np.asarray(g, dtype=float)
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise ValueError(f"graph W: must be a square [n, n] adjacency matrix, got shape {W.shape}")
    if g.shape != (W.shape[0],):
        raise ValueError(f"graph g: must have shape [{W.shape[0]}] (one pinning gain per follower), got {g.shape}")
    for name, value in (("W", W), ("g", g)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"graph {name}: contains non-finite weights")
        if np.any(value < 0):
            raise ValueError(f"graph {name}: weights must be >= 0, got a negative entry {value.min()}")
    loops = np.flatnonzero(np.diag(W) != 0)
    if loops.size:
        raise ValueError(f"graph W: self loop at follower {int(loops[0])} (W[i, i] must be 0; the paper's 'W = I' is one)")
    unreachable = _unreachable_from_leader(W, g)
    if unreachable:
        raise ValueError(
            f"graph: followers {unreachable} cannot be reached from the leader, so Assumption 1 "
            "(a spanning tree rooted at the leader) fails; pin one of them (g[i] > 0) or add an edge into them"
        )
    return Graph(jnp.asarray(W), jnp.asarray(g))


def _unreachable_from_leader(W: np.ndarray, g: np.ndarray) -> list[int]:
    reached = set(np.flatnonzero(g > 0).tolist())
    frontier = list(reached)
    while frontier:
        j = frontier.pop()
        for i in np.flatnonzero(W[:, j] > 0).tolist():  # i receives from j
            if i not in reached:
                reached.add(i)
                frontier.append(i)
    return sorted(set(range(W.shape[0])) - reached)


def paper_graph() -> Graph:
    """The graph used for the paper's scenario.

    The paper's Fig. 1 is lost and its "W = I" contradicts "no self loop". This one is a
    directed chain with a shortcut: the leader pins followers 1 and 4; 1 → 2 → 3, 4 → 5,
    and 3 also listens to 5. Every follower is reached from the leader, followers 2, 3
    and 5 only through neighbours, so the distributed observer is really exercised.
    """
    W = np.zeros((5, 5))
    W[1, 0] = 1.0  # 2 receives from 1
    W[2, 1] = 1.0  # 3 receives from 2
    W[4, 3] = 1.0  # 5 receives from 4
    W[2, 4] = 1.0  # 3 receives from 5
    g = np.array([1.0, 0.0, 0.0, 1.0, 0.0])
    return make_graph(W, g)


def polygon_offsets(n: int, radius: float, phase: float = np.pi / 2) -> jax.Array:
    """Offsets Δ_i [n, 8] that place n followers on a regular polygon around the leader.

    Horizontal positions only (same height, yaw and velocities as the leader). Vertex i
    sits at angle ``phase + 2π i / n``.
    """
    if int(n) < 1 or not radius > 0:
        raise ValueError(f"polygon_offsets: need n >= 1 and radius > 0, got n={n}, radius={radius}")
    angle = phase + 2 * np.pi * np.arange(n) / n
    offsets = np.zeros((n, N_REF))
    offsets[:, 0] = radius * np.cos(angle)
    offsets[:, 1] = radius * np.sin(angle)
    return jnp.asarray(offsets)


def position_offsets(positions) -> jax.Array:
    """Arbitrary formation: offsets Δ_i [n, 8] from relative positions [n, 3] (or [n, 4] with yaw)."""
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 2 or positions.shape[1] not in (3, 4):
        raise ValueError(f"position_offsets: positions must have shape [n, 3] or [n, 4], got {positions.shape}")
    offsets = np.zeros((positions.shape[0], N_REF))
    offsets[:, : positions.shape[1]] = positions
    return jnp.asarray(offsets)


def desired_states(graph: Graph, leader_state: jax.Array, offsets: jax.Array) -> jax.Array:
    """The desired states ς_i [n, 8] of eq. (7), as its fixed point.

    With Δ_ij = Δ_i - Δ_j, eq. (7) reads (L + G) ς = W Δ-terms + G(ς_0 + Δ); it is solved
    exactly (a linear system in the stacked ς) rather than iterated. Its solution is
    ς_i = ς_0 + Δ_i; solving the equation checks that the offsets are consistent.
    """
    W, g = graph.W, graph.g
    delta_ij = offsets[:, None, :] - offsets[None, :, :]  # Δ_ij = Δ_i - Δ_j
    rhs = jnp.einsum("ij,ijk->ik", W, delta_ij) + g[:, None] * (leader_state[None, :] + offsets)
    return jnp.linalg.solve(graph.pinned_laplacian(), rhs)


def observer_rate(eta: jax.Array, leader_state: jax.Array, graph: Graph, coupling: float) -> jax.Array:
    """Right-hand side of the distributed observer of DESIGN §2, for all followers.

    η_i = ς_i - Δ_i estimates the leader's state; follower i uses only its own estimate,
    its in-neighbours' (row i of W) and, when pinned, the leader's::

        η̇_i = A_s η_i + c (Σ_j w_ij (η_j - η_i) + g_i (ς_0 - η_i))

    ``eta [n, 8]``, ``leader_state [8]``. The estimation error obeys
    ė = (I ⊗ A_s - c (L + G) ⊗ I) e, stable for any c > 0 under Assumption 1.
    """
    A_s, _ = leader_matrices(eta.dtype)
    consensus = graph.W @ eta - graph.W.sum(-1)[:, None] * eta
    pinning = graph.g[:, None] * (leader_state[None, :] - eta)
    return eta @ A_s.T + coupling * (consensus + pinning)
