"""Closed-loop formation flight: all followers and the distributed observer at once (eqs. 6, 7, 12).

The fleet of N followers, integrated together by fixed-step RK4 (shapes without batch)::

    x_i  [N, n]   follower states, ẋ_i = A_i x_i + B_i u_i                          (eq. 5)
    u_i  [N, m]   u_i = K_fi x_i + K_si ς_i = K_i [x_i; ς_i]                         (eq. 12)
    η_i  [N, 8]   observer estimate of the leader's state, ς_i = η_i + Δ_i (DESIGN §2)
                  η̇_i = A_s η_i + c (Σ_j w_ij (η_j - η_i) + g_i (ς_0 - η_i))
    ς_0  [8]      the virtual leader, ς̇_0 = A_s ς_0                                  (eq. 6)

Each follower's controller sees only its own state and its own desired state ς_i; the
observer of follower i uses only its in-neighbours' estimates (row i of W) and, if it is
pinned, the leader's state. Once the observer has converged, ς_i = ς_0 + Δ_i, the fixed
point of eq. (7). Any augmented gain K_i [m, n+8] flies: a learned one, the oracle's
(eq. 19), or the regulator-equation law (9) written as one with
:func:`rfjax.oracle.regulator_gain`.

The leader's dynamics are polynomial in t (A_s is nilpotent), so RK4 moves ς_0 exactly.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .formation import Graph, leader_matrices, observer_rate


class FlightResult(NamedTuple):
    """Trajectories sampled every ``record_every`` RK4 steps, ``T`` samples including t = 0."""

    t: jax.Array  # [T]
    x: jax.Array  # [T, N, n]    follower states
    u: jax.Array  # [T, N, m]    inputs
    sigma: jax.Array  # [T, N, 8]  desired states from the observer, ς_i = η_i + Δ_i
    leader: jax.Array  # [T, 8]    the virtual leader ς_0
    slot_error: jax.Array  # [T, N, p]  y_i - C_s (ς_0 + Δ_i): output minus its formation slot
    observer_error: jax.Array  # [T, N, 8]  ς_i - (ς_0 + Δ_i), zero at the fixed point of eq. (7)


def _rk4(rate, state, h):
    """One classical RK4 step of ``state' = rate(state)`` for a pytree state."""

    def axpy(a, k, s):
        return jax.tree.map(lambda si, ki: si + a * ki, s, k)

    k1 = rate(state)
    k2 = rate(axpy(0.5 * h, k1, state))
    k3 = rate(axpy(0.5 * h, k2, state))
    k4 = rate(axpy(h, k3, state))
    return jax.tree.map(lambda s, a, b, c, d: s + (h / 6.0) * (a + 2 * b + 2 * c + d), state, k1, k2, k3, k4)


def _observer_and_leader_rate(graph: Graph, coupling):
    A_s, _ = leader_matrices(jnp.float64)

    def rate(eta, leader):
        return observer_rate(eta, leader, graph, coupling), A_s @ leader

    return rate


def _input(K, x, sigma):
    n = x.shape[-1]
    return jnp.einsum("iaq,iq->ia", K[..., :n], x) + jnp.einsum("iar,ir->ia", K[..., n:], sigma)


@partial(jax.jit, static_argnames=("records", "record_every"))
def fly(A, B, C, K, graph: Graph, offsets, leader0, x0, eta0, coupling, dt, *, records: int, record_every: int):
    """Fly the formation for ``records * record_every`` RK4 steps of ``dt``; returns FlightResult.

    ``A [N, n, n]``, ``B [N, n, m]``, ``C [N, p, n]``: the followers' plants (used only to
    simulate); ``K [N, m, n+8]``: each follower's augmented gain; ``graph``: the
    communication digraph; ``offsets [N, 8]``: Δ_i; ``leader0 [8]``: ς_0(0);
    ``x0 [N, n]``, ``eta0 [N, 8]``: initial states and observer estimates; ``coupling``
    (c > 0) and ``dt`` are traced. Batch several controllers with ``jax.vmap`` over ``K``.
    """
    _, C_s = leader_matrices(jnp.float64)
    observer = _observer_and_leader_rate(graph, coupling)

    def rate(state):
        x, eta, leader = state
        u = _input(K, x, eta + offsets)
        x_dot = jnp.einsum("iqr,ir->iq", A, x) + jnp.einsum("iqa,ia->iq", B, u)
        return (x_dot,) + observer(eta, leader)

    def record(state):
        x, eta, leader = state
        sigma = eta + offsets
        slot = (leader[None, :] + offsets) @ C_s.T
        return x, _input(K, x, sigma), sigma, leader, jnp.einsum("ipq,iq->ip", C, x) - slot, eta - leader[None, :]

    def segment(state, _):
        state = jax.lax.fori_loop(0, record_every, lambda _, s: _rk4(rate, s, dt), state)
        return state, record(state)

    state0 = (jnp.asarray(x0), jnp.asarray(eta0), jnp.asarray(leader0))
    _, samples = jax.lax.scan(segment, state0, None, length=records)
    samples = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), record(state0), samples)
    t = dt * record_every * jnp.arange(records + 1)
    return FlightResult(t, *samples)


@partial(jax.jit, static_argnames=("steps",))
def observe(graph: Graph, leader0, eta0, coupling, dt, *, steps: int):
    """Run the distributed observer alone for ``steps`` RK4 steps: final ``(η [N, 8], ς_0 [8])``.

    The same observer as in :func:`fly` (it does not depend on the followers' states);
    used to let it converge before data are recorded along one flight.
    """
    rate = _observer_and_leader_rate(graph, coupling)

    def step(_, state):
        return _rk4(lambda s: rate(*s), state, dt)

    return jax.lax.fori_loop(0, steps, step, (jnp.asarray(eta0), jnp.asarray(leader0)))
