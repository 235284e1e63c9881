"""The data contract between the simulator and the learner: what is measured, and how it was taken.

The model-free boundary runs through this module. :mod:`rfjax.rollout` (which knows the
model and uses it only to produce trajectories) writes :class:`BellmanData`; the learner
(:mod:`rfjax.learner`) reads it and never sees A, B or C. Both import this module, and
neither imports the other. :func:`rediscount` turns data recorded at one discount into
the data of any other, exactly, from the data alone.

For each interval [t, t+T] and each discount factor γ (DESIGN §4)::

    δ    = e^{-γT} X(t+T) X(t+T)ᵀ - X(t) X(t)ᵀ          (stored as vech)
    Ixx  = ∫ e^{-γ(τ-t)} X Xᵀ dτ                         (stored as vech)
    Ixu  = ∫ e^{-γ(τ-t)} X uᵀ dτ
    Ic   = ∫ e^{-γ(τ-t)} eᵀ Q e dτ
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

# The built-in exploration's default band [rad/s] and number of tones per input.
OMEGA_MIN, OMEGA_MAX = 0.1, 10.0
N_FREQ = 8


class BellmanData(NamedTuple):
    """Interval data of one problem: ``G`` discount factors, ``N`` intervals (rows).

    Everything the learner sees. Shapes without batch axes.
    """

    delta_xx: jax.Array  # [G, N, n(n+1)/2]  vech(e^{-γT} X' X'ᵀ - X Xᵀ)
    int_xx: jax.Array  # [G, N, n(n+1)/2]  vech(∫ e^{-γ(τ-t)} X Xᵀ)
    int_xu: jax.Array  # [G, N, n, m]      ∫ e^{-γ(τ-t)} X uᵀ
    int_cost: jax.Array  # [G, N]          ∫ e^{-γ(τ-t)} eᵀ Q e
    gamma: jax.Array  # [G]
    max_abs_state: jax.Array  # []  largest |X| seen (divergence check)


def at_smallest_discount(data: BellmanData, x):
    """``x [..., G, *rest]`` (a field of ``data``) at the data's smallest recorded discount: ``[..., 1, *rest]``."""
    batch = data.max_abs_state.shape
    g0 = jnp.argmin(data.gamma, axis=-1)
    return jnp.take_along_axis(x, g0.reshape(batch + (1,) * (x.ndim - len(batch))), axis=len(batch))


def rediscount(data: BellmanData, gammas) -> BellmanData:
    """The data of eq. (28) at other discounts, exactly, from the data recorded at the smallest one.

    For every symmetric D, vech2(δ_γ0)·vech(D) + (γ0 - γ) ⟨D, Ixx_γ0⟩ is what δ at γ gives in
    the Bellman equation of a γ-discounted value (the identity of DESIGN §8), so the rows
    (δ_γ0 + (γ0 - γ) Ixx_γ0, Ixx_γ0, Ixu_γ0, Ic_γ0) define the same least-squares problem
    as data recorded with the weights of γ would. ``data`` has ``[..., G, N, ...]``;
    ``gammas [G']`` (any sign); returns BellmanData with ``[..., G', N, ...]``.
    """
    gammas = jnp.asarray(gammas, jnp.float64)
    if gammas.ndim != 1:
        raise ValueError(f"gammas: must be a 1-D list of discounts, got shape {gammas.shape}")
    batch = data.max_abs_state.shape
    pick = partial(at_smallest_discount, data)
    gamma0, ixx = pick(data.gamma), pick(data.int_xx)
    G = gammas.shape[0]

    def spread(x):
        return jnp.broadcast_to(x, batch + (G,) + x.shape[len(batch) + 1 :])

    delta = pick(data.delta_xx) + (gamma0 - gammas)[..., None, None] * ixx
    return BellmanData(
        delta, spread(ixx), spread(pick(data.int_xu)), spread(pick(data.int_cost)), spread(gammas), data.max_abs_state
    )


class DataSettings(NamedTuple):
    """How the data are collected; see :func:`rfjax.lqr.data_settings`."""

    dt: float  # integrator step [s]
    steps_per_interval: int  # steps per interval of eq. (28); the interval is T = steps·dt
    intervals: int  # intervals (rows) per episode
    episodes: int  # independent episodes, each from its own initial state and exploration
    noise_scale: float  # RMS of the built-in exploration on every input channel
    integrator: str = "rk4"  # the one-step method that flies the plant (rfjax.integrators.INTEGRATORS)

    @property
    def interval(self) -> float:
        return self.dt * self.steps_per_interval

    @property
    def rows(self) -> int:
        return self.intervals * self.episodes


class Sinusoids(NamedTuple):
    """The built-in exploration ν_j(t) = a_j Σ_k sin(ω_jk t + φ_jk), drawn per episode from its key.

    ``tones`` frequencies per input in ``band`` [rad/s], spaced log-uniformly
    (``spacing="log"``) or uniformly (``"uniform"``, which also allows a band through 0:
    a negative ω is a sine of opposite sign); phases uniform in [0, 2π). ``amplitude``:
    a_j, a number or one per input; ``None`` gives every input the RMS ``noise_scale`` of
    the data settings (a = noise_scale·sqrt(2/tones)). ``phases=False`` sets every φ to 0.
    """

    tones: int = N_FREQ
    band: tuple[float, float] = (OMEGA_MIN, OMEGA_MAX)
    amplitude: object = None
    spacing: str = "log"
    phases: bool = True


class Block(NamedTuple):
    """One decoupled block of a plant: the states, inputs and outputs (error channels) that are its own.

    Index tuples into X, u and e. A partition of a plant into blocks (a tuple of them) says
    which input drives which states and which error measures them, and nothing of the
    dynamics: each block's data hold only its own signals, and its cost only its own
    errors (the cost weight must not couple blocks).
    """

    states: tuple[int, ...]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...] = ()  # () where the error is the state itself (rfjax.learn_lqr): the block's states


class MeasurementNoise(NamedTuple):
    """White noise added to the recorded signals, as on a real vehicle's sensors.

    Standard deviations (numbers, or one per channel): ``state [n]`` on X, ``input [m]``
    on u, ``error [p]`` on e = C X. Every sample that enters eq. (28) gets its own draw,
    except that the state at an interval's end is the one at the next interval's start.
    The true trajectory is unaffected: only what the learner sees is noisy.
    """

    state: object = 0.0
    input: object = 0.0
    error: object = 0.0
