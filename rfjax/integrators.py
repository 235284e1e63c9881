"""The one-step methods that fly a plant for its data: Butcher tableaux, and a step as linear maps.

Data collection (:mod:`rfjax.rollout`) integrates Ẋ = A X + B u, u = K0 X + ν(t), and the
integrals of eq. (28) with the stages of one Runge–Kutta method, as the method would
integrate the integrals as extra ODE states (their rates do not depend on them). Then the
data carry the method's own error, O(h^order), and nothing else: a quadrature that differed
from the integrator would leave its own.

Two families:

- ``"rk4"``, the classical explicit method: order 4, four stages at 0, h/2, h/2 and h.
- ``"gauss2"``, ``"gauss3"``: Gauss–Legendre collocation, implicit, of order 2s with s
  stages at the Gauss points of the step (A-stable, for stiff plants too). Implicit costs
  nothing per step here: the plant is linear, so the stages are one solve per problem, when
  the maps below are formed.

For a linear plant any such method is linear in the state and in the input's samples at the
stage times, so one step is a pair of fixed matrices (:func:`step_maps`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular


class Tableau(NamedTuple):
    """A Runge–Kutta method: ``a [s, s]``, weights ``b [s]``, stage times ``c [s]`` (fractions of a step)."""

    name: str
    order: int
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]

    @property
    def stages(self) -> int:
        return len(self.b)

    @property
    def explicit(self) -> bool:
        return all(x == 0.0 for i, row in enumerate(self.a) for x in row[i:])

    @property
    def sample_times(self) -> tuple[float, ...]:
        """The distinct stage times, ascending: where a step samples the exploration ν."""
        return tuple(sorted(set(self.c)))

    @property
    def stage_samples(self) -> tuple[int, ...]:
        """Which of :attr:`sample_times` each stage reads."""
        return tuple(self.sample_times.index(c) for c in self.c)


RK4 = Tableau(
    "rk4", 4, ((0.0, 0.0, 0.0, 0.0), (0.5, 0.0, 0.0, 0.0), (0.0, 0.5, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)),
    (1 / 6, 1 / 3, 1 / 3, 1 / 6), (0.0, 0.5, 0.5, 1.0),
)  # fmt: skip

_R3, _R15 = math.sqrt(3.0), math.sqrt(15.0)
GAUSS2 = Tableau(
    "gauss2", 4, ((0.25, 0.25 - _R3 / 6), (0.25 + _R3 / 6, 0.25)), (0.5, 0.5), (0.5 - _R3 / 6, 0.5 + _R3 / 6)
)  # fmt: skip
GAUSS3 = Tableau(
    "gauss3", 6,
    (
        (5 / 36, 2 / 9 - _R15 / 15, 5 / 36 - _R15 / 30),
        (5 / 36 + _R15 / 24, 2 / 9, 5 / 36 - _R15 / 24),
        (5 / 36 + _R15 / 30, 2 / 9 + _R15 / 15, 5 / 36),
    ),
    (5 / 18, 4 / 9, 5 / 18), (0.5 - _R15 / 10, 0.5, 0.5 + _R15 / 10),
)  # fmt: skip

INTEGRATORS = {t.name: t for t in (RK4, GAUSS2, GAUSS3)}


def tableau(name: str) -> Tableau:
    """The method called ``name`` (a key of :data:`INTEGRATORS`), or a ValueError that lists them."""
    try:
        return INTEGRATORS[name]
    except (KeyError, TypeError):
        raise ValueError(f"integrator: must be one of {', '.join(INTEGRATORS)}, got {name!r}") from None


def step_maps(A, B, K0, h, method: Tableau):
    """One step of ``method`` on Ẋ = A X + B u, u = K0 X + ν(t), as linear maps of z = [X, ν at the sample times].

    z is ``[n + J m]``: the state at the step's start, then ν at each of the method's J
    :attr:`~Tableau.sample_times` (time-major). Returns ``step [n, n + J m]`` (z to the state
    a step later) and ``stages [s (n + m), n + J m]`` (z to the s stage states, then the s
    stage inputs u_j = K0 X_j + ν(t + c_j h)). The stage rates k_j = A X_j + B u_j solve
    k = A_c X ⊗ 1 + (I ⊗ B) ν_stage + h (a ⊗ A_c) k with A_c = A + B K0: a triangular
    system for an explicit method, one solve of size s n for an implicit one.
    """
    n, m = B.shape
    s, J = method.stages, len(method.sample_times)
    dtype = A.dtype
    a, b = jnp.asarray(method.a, dtype), jnp.asarray(method.b, dtype)
    A_c = A + B @ K0
    pick = np.zeros((s * m, J * m))  # the stage's input sample from z's samples
    for j, sample in enumerate(method.stage_samples):
        pick[j * m : (j + 1) * m, sample * m : (sample + 1) * m] = np.eye(m)
    pick = jnp.asarray(pick, dtype)
    eye_n = jnp.eye(n, dtype=dtype)
    ones = jnp.ones((s, 1), dtype)
    rate_of_state = jnp.kron(ones, A_c)  # [s n, n]
    rate_of_samples = jnp.kron(jnp.eye(s, dtype=dtype), B) @ pick  # [s n, J m]
    system = jnp.eye(s * n, dtype=dtype) - h * jnp.kron(a, A_c)
    right = jnp.concatenate([rate_of_state, rate_of_samples], axis=1)
    if method.explicit:  # a strictly lower triangular: so is the system, with a unit diagonal
        rates = solve_triangular(system, right, lower=True, unit_diagonal=True)
    else:
        rates = jnp.linalg.solve(system, right)  # k of z [s n, n + J m]
    start = jnp.concatenate([jnp.kron(ones, eye_n), jnp.zeros((s * n, J * m), dtype)], axis=1)
    stage_states = start + h * jnp.kron(a, eye_n) @ rates
    step = jnp.concatenate([eye_n, jnp.zeros((n, J * m), dtype)], axis=1) + h * jnp.kron(b[None, :], eye_n) @ rates
    stage_inputs = jnp.kron(jnp.eye(s, dtype=dtype), K0) @ stage_states + jnp.concatenate(
        [jnp.zeros((s * m, n), dtype), pick], axis=1
    )
    return step, jnp.concatenate([stage_states, stage_inputs])
