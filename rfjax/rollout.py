"""Data collection: simulate a plant under a behaviour policy and record the data of eq. (28).

The simulator knows the model (A, B, C); what it hands on is data only
(:class:`rfjax.data.BellmanData`, whose docstring lists the interval quantities), built
from measured signals: the state X, the input u and the output error e = C X, with
optional measurement noise (:class:`rfjax.data.MeasurementNoise`).

The integrals are accumulated with the stages of the same fixed-step RK4 that moves the
state, i.e. exactly as RK4 would integrate the accumulators as extra ODE states (their
right-hand sides do not depend on the accumulators). A quadrature that differs from the
integrator would leave its error in the learned gain. One trajectory serves every γ:
only the weights e^{-γ(τ-t)} change.

How, for speed: with u = K0 X + ν the RK4 step is linear in X and in ν at the step's three
stage times, so it is applied as fixed matrices (:func:`_rk4_maps`, the RK4 formulas
applied to unit vectors, so the same integrator to roundoff). Only X_{k+1} = Φ X_k + Γ w_k
runs step by step, for all episodes of a problem at once; the stage states and inputs of
a whole interval, and their weighted sums, are then a few matrix products.

Exploration: either the built-in sum of sinusoids (:class:`rfjax.data.Sinusoids`: each
input channel gets ν_j(t) = a_j Σ_k sin(ω_jk t + φ_jk), its tones drawn per episode from
``fold_in(key, episode)``, a_j = noise_scale_j·sqrt(2/tones) so that channel j has RMS
``noise_scale_j``), or any signal ``nu(t) -> [m]`` that JAX can trace, the same for every
episode.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._vech import vech, vech_outer
from .data import N_FREQ, OMEGA_MAX, OMEGA_MIN, BellmanData, DataSettings, MeasurementNoise, Sinusoids

BUILT_IN = Sinusoids()  # the default exploration: 8 tones per input, log-spaced in [0.1, 10] rad/s

__all__ = ["BellmanData", "OMEGA_MAX", "OMEGA_MIN", "collect", "collect_batch", "collect_problems", "sinusoids"]

# RK4 stages: time offsets within a step (in units of h) and quadrature weights.
_STAGE_TIME = (0.0, 0.5, 0.5, 1.0)
_STAGE_WEIGHT = (1.0, 2.0, 2.0, 1.0)


class Exploration(NamedTuple):
    """Sum of sinusoids per input channel, shapes ``[m, tones]``."""

    amplitude: jax.Array
    frequency: jax.Array
    phase: jax.Array

    def __call__(self, t):
        return jnp.sum(self.amplitude * jnp.sin(self.frequency * t + self.phase), axis=-1)


def sinusoids(key, m: int, noise_scale, n_freq: int = N_FREQ, dtype=jnp.float64, spec: Sinusoids = BUILT_IN) -> Exploration:
    """Seeded built-in exploration for ``m`` inputs of RMS ``noise_scale`` (a number or ``[m]``).

    ``spec`` gives the band, spacing and phases (its ``tones`` and ``amplitude`` are
    resolved by the caller into ``n_freq`` and ``noise_scale``).
    """
    k_freq, k_phase = jax.random.split(key)
    low, high = spec.band
    if spec.spacing == "log":
        log_w = jax.random.uniform(k_freq, (m, n_freq), dtype, minval=jnp.log(low), maxval=jnp.log(high))
        frequency = jnp.exp(log_w)
    else:
        frequency = jax.random.uniform(k_freq, (m, n_freq), dtype, minval=low, maxval=high)
    phase = jax.random.uniform(k_phase, (m, n_freq), dtype, maxval=2 * jnp.pi)
    phase = phase if spec.phases else jnp.zeros_like(phase)
    rms = jnp.broadcast_to(jnp.asarray(noise_scale, dtype), (m,))
    amplitude = jnp.broadcast_to((rms * jnp.sqrt(2.0 / n_freq))[:, None], (m, n_freq)).astype(dtype)
    return Exploration(amplitude, frequency, phase)


def _rk4_maps(A, B, K0, h):
    """One RK4 step of Ẋ = A X + B u, u = K0 X + ν(t), as linear maps of z = [X, ν(t), ν(t+h/2), ν(t+h)].

    The step is linear in z, so applying it to the unit vectors gives its matrices exactly:
    ``step [n, n+3m]`` (z to X(t+h)) and ``stages [4(n+m), n+3m]`` (z to the four stage
    states, then the four stage inputs u = K0 X_s + ν(t_s)). The stages are those of RK4
    itself, so the accumulators below integrate exactly as RK4 would (module docstring).
    """
    n, m = B.shape

    def rk4(z):
        X, nu1, nu2, nu4 = z[:n], z[n : n + m], z[n + m : n + 2 * m], z[n + 2 * m :]

        def rate(X, nu):
            u = K0 @ X + nu
            return A @ X + B @ u, u

        k1, u1 = rate(X, nu1)
        X2 = X + 0.5 * h * k1
        k2, u2 = rate(X2, nu2)
        X3 = X + 0.5 * h * k2
        k3, u3 = rate(X3, nu2)
        X4 = X + h * k3
        k4, u4 = rate(X4, nu4)
        X_next = X + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return X_next, jnp.concatenate([X, X2, X3, X4, u1, u2, u3, u4])

    return jax.vmap(rk4, out_axes=1)(jnp.eye(n + 3 * m, dtype=A.dtype))


def _stage_weights(gamma, h, steps: int):
    """h/6 · c_s · e^{-γ τ_s} for every stage of an interval: ``[G, steps*4]``."""
    offsets = (jnp.arange(steps)[:, None] + jnp.asarray(_STAGE_TIME)[None, :]) * h
    quad = (h / 6.0) * jnp.broadcast_to(jnp.asarray(_STAGE_WEIGHT), offsets.shape)
    return (quad.reshape(-1)[None, :] * jnp.exp(-gamma[:, None] * offsets.reshape(-1)[None, :])).astype(h.dtype)


def _exploration_samples(nu: Exploration, T, h, steps: int, intervals: int):
    """ν at t = i T + j h/2 (interval i, j = 0..2 steps) for every episode: ``[I, E, 2 steps + 1, m]``.

    By the addition theorem, sin(ω(iT + τ) + φ) = sin(ω iT + φ) cos(ωτ) + cos(ω iT + φ) sin(ωτ):
    a few sines per interval instead of one per sample.
    """
    start = nu.frequency[..., None] * (jnp.arange(intervals) * T) + nu.phase[..., None]  # [E, m, F, I]
    offset = nu.frequency[..., None] * (0.5 * h * jnp.arange(2 * steps + 1))  # [E, m, F, J]
    amplitude = nu.amplitude[..., None]
    return jnp.einsum("emfi,emfj->iejm", jnp.sin(start), amplitude * jnp.cos(offset)) + jnp.einsum(
        "emfi,emfj->iejm", jnp.cos(start), amplitude * jnp.sin(offset)
    )


def _signal_samples(signal, T, h, steps: int, intervals: int, episodes: int, dtype):
    """A user's ``signal(t) -> [m]`` at the same times, the same for every episode: ``[I, E, 2 steps + 1, m]``."""
    times = jnp.arange(intervals, dtype=dtype)[:, None] * T + 0.5 * h * jnp.arange(2 * steps + 1, dtype=dtype)[None, :]
    values = jax.vmap(jax.vmap(signal))(times).astype(dtype)  # [I, J, m]
    return jnp.broadcast_to(values[:, None], (intervals, episodes) + values.shape[1:])


def _measured(x, std, key):
    """x plus white noise of standard deviation ``std`` (per channel, last axis)."""
    return x + jnp.asarray(std, x.dtype) * jax.random.normal(key, x.shape, x.dtype)


def _accumulated(weights, stages, inputs, errors, Q):
    """The interval integrals of eq. (28) from the stage samples ``[E, 4 steps, ·]``: Ixx, Ixu, Ic, each ``[G, E, ...]``."""
    cost = jnp.sum((errors @ Q) * errors, axis=-1)  # [E, 4 steps]
    weighted = weights[:, None, :, None] * stages[None]  # [G, E, 4 steps, n]
    int_xx = vech(jnp.einsum("geki,ekj->geij", weighted, stages))
    int_xu = jnp.einsum("geki,eka->geia", weighted, inputs)
    return int_xx, int_xu, weights @ cost.T


def _by_block(blocks, stages, inputs, errors, Q):
    """Each block's own signals and cost weight, ``[(stages, inputs, errors, Q_b), ...]``; without blocks, the whole."""
    if blocks is None:
        return [(stages, inputs, errors, Q)]
    return [
        (
            stages[..., np.asarray(b.states)],
            inputs[..., np.asarray(b.inputs)],
            errors[..., np.asarray(b.outputs)],
            Q[np.ix_(b.outputs, b.outputs)],
        )
        for b in blocks
    ]


def _episodes(A, B, C, Q, K0, X0, gamma, keys, dt, noise_scale, noise, steps: int, intervals: int, exploration, blocks):
    """All E episodes of one problem (``X0 [E, n]``, ``keys [E]``); fields ``[G, E*intervals, ...]``.

    Per interval, the RK4 recurrence X_{k+1} = Φ X_k + Γ w_k (w_k: the exploration at the
    step's three stage times) is the only sequential part; the stage states and inputs of
    all steps and episodes follow from (X_k, w_k) by one matrix product, and the weighted
    sums of the accumulators by batched products over the stages. With ``blocks`` (a
    tuple of :class:`~rfjax.data.Block`), the whole plant is simulated and each block's
    data are recorded from its own signals: a tuple of BellmanData, one per block.
    """
    n, m = B.shape
    E = X0.shape[0]
    weights = _stage_weights(gamma, dt, steps)  # [G, 4 steps]
    T = steps * dt
    step_map, stage_map = _rk4_maps(A, B, K0, dt)
    Phi_t, Gam_t = step_map[:, :n].T, step_map[:, n:].T
    Sx_t, Sw_t = stage_map[: 4 * n, :n].T, stage_map[: 4 * n, n:].T  # z -> stage states
    Ux_t, Uw_t = stage_map[4 * n :, :n].T, stage_map[4 * n :, n:].T  # z -> stage inputs
    if isinstance(exploration, Sinusoids):
        spec = exploration
        nu = jax.vmap(lambda k: sinusoids(k, m, noise_scale, spec.tones, A.dtype, spec))(keys)  # fields [E, m, F]
        samples = _exploration_samples(nu, T, dt, steps, intervals)
    else:
        samples = _signal_samples(exploration, T, dt, steps, intervals, E, A.dtype)
    w = jnp.concatenate([samples[:, :, 0:-1:2], samples[:, :, 1::2], samples[:, :, 2::2]], axis=-1)  # [I, E, steps, 3m]
    forcing = jnp.swapaxes(w @ Gam_t, 1, 2)  # [I, steps, E, n]
    # Measurement noise: a key of its own, folded apart from the exploration's; each draw covers every episode.
    noise_key = jax.random.fold_in(keys[0], 1 << 20)
    if noise is not None:
        boundary_noise = _measured(jnp.zeros((intervals + 1, E, n), A.dtype), noise.state, noise_key)

    def one_interval(X, interval):
        w_i, forcing_i, index = interval

        def step(X, g):
            return X @ Phi_t + g, X

        X_end, Xk = jax.lax.scan(step, X, forcing_i)
        Xk = jnp.swapaxes(Xk, 0, 1)  # [E, steps, n]
        stages = (Xk @ Sx_t + w_i @ Sw_t).reshape(E, 4 * steps, n)  # step-major, then stage
        inputs = (Xk @ Ux_t + w_i @ Uw_t).reshape(E, 4 * steps, m)
        errors = stages @ C.T
        peak = jnp.max(jnp.abs(stages))
        X_start, X_stop = X, X_end
        if noise is not None:
            X_start, X_stop = X + boundary_noise[index], X_end + boundary_noise[index + 1]
            k_x, k_u, k_e = jax.random.split(jax.random.fold_in(noise_key, index + 1), 3)
            stages = _measured(stages, noise.state, k_x).at[:, 0].set(X_start)  # the interval's first sample
            inputs = _measured(inputs, noise.input, k_u)
            errors = _measured(errors, noise.error, k_e)
        integrals = [_accumulated(weights, *signals) for signals in _by_block(blocks, stages, inputs, errors, Q)]
        return X_end, (X_start, X_stop, integrals, peak)

    scanned = (w, forcing, jnp.arange(intervals))
    _, (X_start, X_end, integrals, peak) = jax.lax.scan(one_interval, X0, scanned)
    discount = jnp.exp(-gamma * T)[:, None, None, None]

    def rows(x):  # [G, I, E, ...] -> [G, E*I, ...], episode-major
        x = jnp.swapaxes(x, 1, 2)
        return x.reshape(x.shape[:1] + (-1,) + x.shape[3:])

    gamma_first = partial(jnp.moveaxis, source=1, destination=0)  # scan stacks intervals first
    states = [slice(None)] if blocks is None else [np.asarray(b.states) for b in blocks]
    data = tuple(
        BellmanData(
            rows(discount * vech_outer(X_end[..., s])[None] - vech_outer(X_start[..., s])[None]),  # δ [G, I, E, nv]
            rows(gamma_first(int_xx)),
            rows(gamma_first(int_xu)),
            rows(gamma_first(int_cost)),
            gamma,
            jnp.max(peak),
        )  # fmt: skip
        for s, (int_xx, int_xu, int_cost) in zip(states, integrals)
    )
    return data[0] if blocks is None else data


_STATIC = ("steps_per_interval", "intervals", "exploration", "blocks")


@partial(jax.jit, static_argnames=_STATIC)
def collect(
    A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, noise=None, *, steps_per_interval, intervals, exploration=BUILT_IN,
    blocks=None
) -> BellmanData:  # fmt: skip
    """Simulate Ẋ = A X + B u, u = K0 X + ν(t), from each initial state; record eq. (28)'s data.

    One problem: ``A [n, n]``, ``B [n, m]``, ``C [p, n]`` and ``Q [p, p]`` (the cost is
    eᵀ Q e with e = C X), ``K0 [m, n]``, ``X0 [E, n]`` (one episode each, ``intervals``
    intervals of ``steps_per_interval`` RK4 steps of length ``dt``), ``gamma [G]``,
    ``key`` (the exploration's and the noise's seed), ``dt`` and ``noise_scale`` (the
    built-in exploration's RMS, a number or ``[m]``) and ``noise`` (a
    :class:`~rfjax.data.MeasurementNoise` or ``None``) are traced: new values do not
    recompile. ``exploration``: a :class:`~rfjax.data.Sinusoids` (its ``amplitude`` unused:
    ``noise_scale`` sets it) or a signal ``nu(t) -> [m]``. Rows are episode-major: row
    ``e * intervals + i``. ``blocks`` (a tuple of :class:`~rfjax.data.Block`, static): the
    whole plant is simulated and each block's data recorded from its own states, inputs and
    errors (its cost weighted by its part of Q); returns one BellmanData per block.
    """
    keys = jax.vmap(lambda e: jax.random.fold_in(key, e))(jnp.arange(X0.shape[0]))
    return _episodes(
        A, B, C, Q, K0, X0, gamma, keys, dt, noise_scale, noise, steps_per_interval, intervals, exploration, blocks
    )


@partial(jax.jit, static_argnames=_STATIC)
def collect_batch(
    A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, noise=None, *, steps_per_interval, intervals, exploration=BUILT_IN,
    blocks=None
) -> BellmanData:  # fmt: skip
    """:func:`collect` for a batch of problems stacked on a leading axis of every argument.

    One compiled call integrates every problem (all agents, draws and discount factors),
    one problem after another; outputs have the leading axis in front of BellmanData's shapes.
    """
    one = partial(
        collect.__wrapped__, steps_per_interval=steps_per_interval, intervals=intervals, exploration=exploration,
        blocks=blocks,
    )  # fmt: skip
    # One problem at a time (its episodes batched) rather than one vmapped batch of all: on
    # CPU each keeps its working set in cache, which is faster (bench/README.md); for the
    # channels' data (4 episodes, blocks), vmapped batches of 16 or 128 were no faster.
    return jax.lax.map(lambda args: one(*args), (A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, noise))


def collect_problems(
    A, B, C, Q, K0, X0, gamma, key, settings: DataSettings, *, exploration=BUILT_IN, noise=None, blocks=None
) -> BellmanData:
    """Collect ``[size]`` problems with the data settings ``settings``; problem i explores with ``fold_in(key, i)``.

    Every argument has the leading axis ``[size]`` (``gamma [size, G]``, ``X0 [size, E, n]``)
    except ``settings``; ``noise`` is a :class:`~rfjax.data.MeasurementNoise` whose fields
    broadcast against ``[size, channels]``, or ``None``. The seeding is the one contract
    that makes a problem's data independent of the batch it is computed in. ``blocks``
    as for :func:`collect`.
    """
    size = X0.shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(size))
    n, m, p = A.shape[-1], B.shape[-1], C.shape[-2]
    if noise is not None:
        noise = MeasurementNoise(*(jnp.broadcast_to(jnp.asarray(x, A.dtype), (size, k)) for x, k in zip(noise, (n, m, p))))
    noise_scale = jnp.broadcast_to(jnp.asarray(settings.noise_scale, A.dtype), (size,) + np.shape(settings.noise_scale))
    return collect_batch(
        A, B, C, Q, K0, X0, gamma, keys, jnp.full(size, settings.dt, A.dtype), noise_scale, noise,
        steps_per_interval=settings.steps_per_interval, intervals=settings.intervals, exploration=exploration,
        blocks=blocks,
    )  # fmt: skip
