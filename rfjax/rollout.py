"""Data collection: simulate a plant under a behaviour policy and record the data of eq. (28).

The simulator knows the model (A, B, C); what it hands on is data only (:class:`BellmanData`),
built from measured signals: the state X, the input u and the output error e = C X.

For each interval [t, t+T] and each discount factor γ (DESIGN §4)::

    δ    = e^{-γT} X(t+T) X(t+T)ᵀ - X(t) X(t)ᵀ          (stored as vech)
    Ixx  = ∫ e^{-γ(τ-t)} X Xᵀ dτ                         (stored as vech)
    Ixu  = ∫ e^{-γ(τ-t)} X uᵀ dτ
    Ic   = ∫ e^{-γ(τ-t)} eᵀ Q e dτ

The integrals are accumulated with the stages of the same fixed-step RK4 that moves the
state, i.e. exactly as RK4 would integrate the accumulators as extra ODE states (their
right-hand sides do not depend on the accumulators). A quadrature that differs from the
integrator would leave its error in the learned gain. One trajectory serves every γ:
only the weights e^{-γ(τ-t)} change.

Exploration: each input channel gets ν_j(t) = a Σ_k sin(ω_jk t + φ_jk), with
``n_freq`` frequencies drawn log-uniformly in [OMEGA_MIN, OMEGA_MAX] rad/s, phases
uniform in [0, 2π) and a = noise_scale·sqrt(2/n_freq), so that each channel has RMS
``noise_scale``. Every episode draws its own signal from ``fold_in(key, episode)``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._vech import vech_outer

OMEGA_MIN, OMEGA_MAX = 0.1, 10.0
N_FREQ = 8

# RK4 stages: time offsets within a step (in units of h) and quadrature weights.
_STAGE_TIME = (0.0, 0.5, 0.5, 1.0)
_STAGE_WEIGHT = (1.0, 2.0, 2.0, 1.0)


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


class Exploration(NamedTuple):
    """Sum of sinusoids per input channel, shapes ``[m, n_freq]``."""

    amplitude: jax.Array
    frequency: jax.Array
    phase: jax.Array

    def __call__(self, t):
        return jnp.sum(self.amplitude * jnp.sin(self.frequency * t + self.phase), axis=-1)


def sinusoids(key, m: int, noise_scale, n_freq: int = N_FREQ, dtype=jnp.float64) -> Exploration:
    """Seeded exploration signal for ``m`` inputs (see the module docstring)."""
    k_freq, k_phase = jax.random.split(key)
    log_w = jax.random.uniform(k_freq, (m, n_freq), dtype, minval=jnp.log(OMEGA_MIN), maxval=jnp.log(OMEGA_MAX))
    phase = jax.random.uniform(k_phase, (m, n_freq), dtype, maxval=2 * jnp.pi)
    amplitude = jnp.broadcast_to(noise_scale * jnp.sqrt(2.0 / n_freq), (m, n_freq)).astype(dtype)
    return Exploration(amplitude, jnp.exp(log_w), phase)


def _interval(A, B, C, Q, K0, nu, X, t0, h, weights, steps: int):
    """RK4 over one interval of ``steps`` steps; returns the end state and the interval data."""

    def rate(X, t):
        u = K0 @ X + nu(t)
        return A @ X + B @ u, u

    def step(X, j):
        t = t0 + j * h
        X1 = X
        k1, u1 = rate(X1, t)
        X2 = X + 0.5 * h * k1
        k2, u2 = rate(X2, t + 0.5 * h)
        X3 = X + 0.5 * h * k2
        k3, u3 = rate(X3, t + 0.5 * h)
        X4 = X + h * k3
        k4, u4 = rate(X4, t + h)
        X_next = X + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        stages = jnp.stack([X1, X2, X3, X4])
        inputs = jnp.stack([u1, u2, u3, u4])
        return X_next, (stages, inputs)

    X_end, (stages, inputs) = jax.lax.scan(step, X, jnp.arange(steps))
    stages = stages.reshape(-1, X.shape[-1])  # [steps*4, n]
    inputs = inputs.reshape(-1, inputs.shape[-1])  # [steps*4, m]
    errors = stages @ C.T
    cost = jnp.einsum("kp,pq,kq->k", errors, Q, errors)
    int_xx = weights @ vech_outer(stages)  # [G, nv]
    int_xu = jnp.einsum("gk,ki,ka->gia", weights, stages, inputs)
    int_cost = weights @ cost
    return X_end, (int_xx, int_xu, int_cost, jnp.max(jnp.abs(stages)))


def _stage_weights(gamma, h, steps: int):
    """h/6 · c_s · e^{-γ τ_s} for every stage of an interval: ``[G, steps*4]``."""
    offsets = (jnp.arange(steps)[:, None] + jnp.asarray(_STAGE_TIME)[None, :]) * h
    quad = (h / 6.0) * jnp.broadcast_to(jnp.asarray(_STAGE_WEIGHT), offsets.shape)
    return (quad.reshape(-1)[None, :] * jnp.exp(-gamma[:, None] * offsets.reshape(-1)[None, :])).astype(h.dtype)


def _episode(A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, steps: int, intervals: int, n_freq: int):
    nu = sinusoids(key, B.shape[-1], noise_scale, n_freq, dtype=A.dtype)
    weights = _stage_weights(gamma, dt, steps)
    T = steps * dt

    def one_interval(X, i):
        X_end, data = _interval(A, B, C, Q, K0, nu, X, i * T, dt, weights, steps)
        return X_end, (X, X_end) + data

    _, (X_start, X_end, int_xx, int_xu, int_cost, peak) = jax.lax.scan(one_interval, X0, jnp.arange(intervals))
    discount = jnp.exp(-gamma * T)[:, None, None]  # [G, 1, 1]
    delta_xx = discount * vech_outer(X_end)[None] - vech_outer(X_start)[None]
    # scan stacks intervals first: move the γ axis to the front.
    move = partial(jnp.moveaxis, source=1, destination=0)
    return delta_xx, move(int_xx), move(int_xu), move(int_cost), jnp.max(peak)


def _collect(A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, *, steps_per_interval, intervals, n_freq=N_FREQ):
    keys = jax.vmap(lambda e: jax.random.fold_in(key, e))(jnp.arange(X0.shape[0]))
    run = partial(_episode, steps=steps_per_interval, intervals=intervals, n_freq=n_freq)
    delta_xx, int_xx, int_xu, int_cost, peak = jax.vmap(
        run, in_axes=(None, None, None, None, None, 0, None, 0, None, None)
    )(A, B, C, Q, K0, X0, gamma, keys, dt, noise_scale)

    def rows(x):  # [E, G, N_e, ...] -> [G, E*N_e, ...]
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape(x.shape[:1] + (-1,) + x.shape[3:])

    return BellmanData(rows(delta_xx), rows(int_xx), rows(int_xu), rows(int_cost), gamma, jnp.max(peak))


_STATIC = ("steps_per_interval", "intervals", "n_freq")

collect = jax.jit(_collect, static_argnames=_STATIC)
collect.__doc__ = """Simulate Ẋ = A X + B u, u = K0 X + ν(t), from each initial state; record eq. (28)'s data.

One problem: ``A [n, n]``, ``B [n, m]``, ``C [p, n]`` and ``Q [p, p]`` (the cost is
eᵀ Q e with e = C X), ``K0 [m, n]``, ``X0 [E, n]`` (one episode each, ``intervals``
intervals of ``steps_per_interval`` RK4 steps of length ``dt``), ``gamma [G]``,
``key`` (the exploration's seed), ``dt`` and ``noise_scale`` (traced: new values do not
recompile). Rows are episode-major: row ``e * intervals + i``.
"""


def _collect_batch(A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, *, steps_per_interval, intervals, n_freq=N_FREQ):
    one = partial(_collect, steps_per_interval=steps_per_interval, intervals=intervals, n_freq=n_freq)
    return jax.vmap(one)(A, B, C, Q, K0, X0, gamma, key, dt, noise_scale)


collect_batch = jax.jit(_collect_batch, static_argnames=_STATIC)
collect_batch.__doc__ = """:func:`collect` for a batch of problems stacked on a leading axis of every argument.

One compiled call integrates every problem at once (all agents, draws and discount
factors); outputs have the leading axis in front of BellmanData's shapes.
"""
