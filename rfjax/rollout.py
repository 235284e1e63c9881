"""Data collection: simulate a plant under a behaviour policy and record the data of eq. (28).

The simulator knows the model (A, B, C); what it hands on is data only
(:class:`rfjax.data.BellmanData`, whose docstring lists the interval quantities), built
from measured signals: the state X, the input u and the output error e = C X, with
optional measurement noise (:class:`rfjax.data.MeasurementNoise`).

The integrals are accumulated with the stages of the same fixed-step method that moves the
state (:mod:`rfjax.integrators`: RK4, or a Gauss–Legendre method, ``DataSettings.integrator``),
i.e. exactly as the method would integrate the accumulators as extra ODE states (their
right-hand sides do not depend on the accumulators). A quadrature that differs from the
integrator would leave its error in the learned gain. One trajectory serves every γ:
only the weights e^{-γ(τ-t)} change.

How, for speed: with u = K0 X + ν a step is linear in X and in ν at the step's sample
times, so it is applied as fixed matrices (:func:`rfjax.integrators.step_maps`). Only
X_{k+1} = Φ X_k + Γ w_k runs step by step, for all episodes of a problem at once; the stage
states and inputs of the whole flight, and their weighted sums, are then a few matrix
products. A plant whose model does not couple its blocks (the rotorcraft's four channels)
is flown block by block (``decoupled``): each block's steps by the convolution sum with the
powers of its own small Φ, so that no step runs in sequence, and, without measurement
noise, its integrals from the quadratic forms of the steps' (X_k, w_k) rather than from the
stages of each step (:func:`_accumulated_by_steps`, the same sums to roundoff). What depends
on the model alone (the step maps, the powers of Φ and their kernels: :func:`_model_maps`) is
computed for a whole batch before its loop over problems, a few batched operations instead
of a few dozen small ones inside each problem, while the kernels' memory stays small
(:data:`HOISTED_KERNEL_BYTES`).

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
from .integrators import Tableau, step_maps, tableau

BUILT_IN = Sinusoids()  # the default exploration: 8 tones per input, log-spaced in [0.1, 10] rad/s

__all__ = ["BellmanData", "OMEGA_MAX", "OMEGA_MIN", "collect", "collect_batch", "collect_problems", "sinusoids"]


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


def _stage_weights(gamma, h, steps: int, method: Tableau):
    """h · b_s · e^{-γ τ_s} for every stage of an interval, τ_s = (k + c_s) h: ``[G, steps * stages]``."""
    offsets = (jnp.arange(steps)[:, None] + jnp.asarray(method.c)[None, :]) * h
    quad = h * jnp.broadcast_to(jnp.asarray(method.b), offsets.shape)
    return (quad.reshape(-1)[None, :] * jnp.exp(-gamma[:, None] * offsets.reshape(-1)[None, :])).astype(h.dtype)


def _sample_grid(method: Tableau):
    """Where a step's exploration samples come from: ``(q, offsets)``.

    Where every sample time c_j is a multiple of 1/q (RK4: 0, 1/2, 1), the samples are those of
    one grid of spacing h/q over the interval, shared by neighbouring steps (``offsets`` is
    ``(0.0,)``); otherwise (the Gauss points) each step's own J samples, at k h + c_j h
    (q = 1, ``offsets`` the c_j).
    """
    for q in range(1, 9):
        if all(abs(c * q - round(c * q)) < 1e-12 for c in method.sample_times):
            return q, (0.0,)
    return 1, method.sample_times


class _Tones(NamedTuple):
    """The built-in exploration of a problem's episodes as its samples need it: amplitudes, and the
    cosines and sines of the phases φ, of ω T (an interval) and of ω h/q (the sample grid's spacing,
    :func:`_sample_grid`), ``[E, m, tones]``, and of the grid's offsets ω c_j h, ``[E, m, tones, J]``.

    Formed for all problems before their loop (:func:`_drawn_exploration`): inside it the compiler
    fuses a sine into the products that use it, and evaluates it again for every sample."""

    amplitude: jax.Array
    cos_phase: jax.Array
    sin_phase: jax.Array
    cos_interval: jax.Array
    sin_interval: jax.Array
    cos_spacing: jax.Array
    sin_spacing: jax.Array
    cos_offset: jax.Array
    sin_offset: jax.Array

    @classmethod
    def of(cls, nu: Exploration, T, h, method: Tableau) -> _Tones:
        q, offsets = _sample_grid(method)
        within = nu.frequency[..., None] * (h * jnp.asarray(offsets, nu.frequency.dtype))
        return cls(
            nu.amplitude, jnp.cos(nu.phase), jnp.sin(nu.phase), jnp.cos(nu.frequency * T), jnp.sin(nu.frequency * T),
            jnp.cos(nu.frequency * (h / q)), jnp.sin(nu.frequency * (h / q)), jnp.cos(within), jnp.sin(within),
        )  # fmt: skip


def _rotations(c, s, count: int):
    """cos and sin of k·θ for k = 0 … count-1 from c = cos θ and s = sin θ, ``[..., count]`` each, by
    doubling: e^{ikθ} as products of e^{iθ}'s powers (the error of the k-th grows like k ε, as that of
    sin(kθ) does with kθ rounded)."""
    c, s = c[..., None], s[..., None]  # e^{iLθ}, L = the count so far
    C, S = jnp.ones_like(c), jnp.zeros_like(s)
    while C.shape[-1] < count:
        C, S = jnp.concatenate([C, C * c - S * s], axis=-1), jnp.concatenate([S, S * c + C * s], axis=-1)
        c, s = c * c - s * s, 2.0 * s * c
    return C[..., :count], S[..., :count]


def _exploration_samples(tones: _Tones, steps: int, intervals: int, method: Tableau):
    """ν at t = i T + (k + c_j) h (interval i, step k, sample time c_j) for every episode: ``[I, E, steps, J m]``.

    By the addition theorem, sin(ω(iT + τ) + φ) = sin(ω iT + φ) cos(ωτ) + cos(ω iT + φ) sin(ωτ), and
    both factors are rotations by multiples of one angle (:func:`_rotations`), the second
    one shifted by the grid's offsets (:func:`_sample_grid`): a few sines and cosines per tone
    (:class:`_Tones`) instead of one per sample.
    """
    q, offsets = _sample_grid(method)
    on_grid = offsets == (0.0,)
    cos_iT, sin_iT = _rotations(tones.cos_interval, tones.sin_interval, intervals)  # [E, m, F, I]
    cos_phase, sin_phase = tones.cos_phase[..., None], tones.sin_phase[..., None]
    sin_start = sin_phase * cos_iT + cos_phase * sin_iT  # sin(ω iT + φ)
    cos_start = cos_phase * cos_iT - sin_phase * sin_iT
    last = round(max(method.sample_times) * q)
    count = q * (steps - 1) + last + 1 if on_grid else steps
    cos_tau, sin_tau = _rotations(tones.cos_spacing, tones.sin_spacing, count)  # [E, m, F, count]
    if not on_grid:  # τ = k h + c_j h, flattened step-major
        c_k, s_k = cos_tau[..., None], sin_tau[..., None]
        c_j, s_j = tones.cos_offset[..., None, :], tones.sin_offset[..., None, :]
        flat = c_k.shape[:3] + (-1,)
        cos_tau, sin_tau = (c_k * c_j - s_k * s_j).reshape(flat), (s_k * c_j + c_k * s_j).reshape(flat)
    amplitude = tones.amplitude[..., None]
    samples = jnp.einsum(
        "emfi,emfj->iejm",
        jnp.concatenate([sin_start, cos_start], axis=2),
        jnp.concatenate([amplitude * cos_tau, amplitude * sin_tau], axis=2),
    )
    if on_grid:  # each sample time's column of the grid, every q-th point
        first = [round(c * q) for c in method.sample_times]
        samples = jnp.concatenate([samples[:, :, f : f + q * (steps - 1) + 1 : q] for f in first], axis=-1)
    return samples.reshape(samples.shape[:2] + (steps, -1))


def _signal_samples(signal, T, h, steps: int, intervals: int, episodes: int, sample_times, dtype):
    """A user's ``signal(t) -> [m]`` at the same times, the same for every episode: ``[I, E, steps, J m]``."""
    within = jnp.arange(steps, dtype=dtype)[:, None] + jnp.asarray(sample_times, dtype)[None, :]  # [S, J]
    times = jnp.arange(intervals, dtype=dtype)[:, None, None] * T + h * within[None]
    values = jax.vmap(jax.vmap(jax.vmap(signal)))(times).astype(dtype)  # [I, S, J, m]
    values = values.reshape(values.shape[:2] + (-1,))
    return jnp.broadcast_to(values[:, None], (intervals, episodes) + values.shape[1:])


def _accumulated(weights, stages, inputs, errors, Q):
    """The interval integrals of eq. (28) from the stage samples ``[I, E, s steps, ·]``: Ixx, Ixu, Ic ``[G, I, E, ...]``."""
    cost = jnp.sum((errors @ Q) * errors, axis=-1)  # [I, E, s steps]
    weighted = weights[:, None, None, :, None] * stages[None]  # [G, I, E, s steps, n]
    int_xx = vech(jnp.einsum("giekx,iekz->giexz", weighted, stages))
    int_xu = jnp.einsum("giekx,ieka->giexa", weighted, inputs)
    return int_xx, int_xu, jnp.einsum("gk,iek->gie", weights, cost)


def _accumulated_by_steps(gamma, h, stage_map, Xk, w, C, Q, method: Tableau):
    """:func:`_accumulated` of a noise-free flight, from its step states alone: Ixx, Ixu, Ic ``[G, I, E, ...]``.

    Every stage state and input of step k is a linear image M_s z_k of z_k = [X_k, w_k]
    (``stage_map``), and the weight of stage s of step k is e^{-γ k h} w_s(γ), with
    w_s(γ) = h b_s e^{-γ c_s h} (the method's weights and stage times). So an interval's integrals
    are Σ_s w_s M_s (Σ_k e^{-γ k h} z_k z_kᵀ) M_sᵀ: one weighted sum of the steps' outer products
    (S terms, not the s·S of the stages), then a fixed map of it; and Ic = ⟨CᵀQC, Ixx⟩ since
    e = C X. The same integrals to roundoff without forming the stages. Noise on the
    stages (which are then not M_s z_k) needs :func:`_accumulated`.
    """
    n, s = Xk.shape[-1], method.stages
    m = stage_map.shape[0] // s - n
    steps = Xk.shape[2]
    decay = jnp.exp(-gamma[:, None] * h * jnp.arange(steps))  # [G, S]
    per_stage = h * jnp.asarray(method.b) * jnp.exp(-gamma[:, None] * h * jnp.asarray(method.c))
    z = jnp.concatenate([Xk, w], axis=-1)  # [I, E, S, d]
    Z = jnp.einsum("gk,ieka,iekb->gieab", decay, z, z)  # [G, I, E, d, d]
    M = jnp.concatenate([stage_map[: s * n].reshape(s, n, -1), stage_map[s * n :].reshape(s, m, -1)], axis=1)
    operator = jnp.einsum("gs,spa,sqb->gpqab", per_stage, M, M)  # [G, n+m, n+m, d, d]
    both = jnp.einsum("gieab,gpqab->giepq", Z, operator)  # [G, I, E, n+m, n+m]: the integrals of [X; u][X; u]ᵀ
    int_xx = both[..., :n, :n]
    return vech(int_xx), both[..., :n, n:], jnp.einsum("giepq,pq->gie", int_xx, C.T @ Q @ C)


class _Integrals(NamedTuple):
    """What one block (or the whole plant) records per interval: eq. (28)'s quantities before the rows are laid out."""

    X_start: jax.Array  # [I, E, n]
    X_end: jax.Array  # [I, E, n]
    int_xx: jax.Array  # [G, I, E, n(n+1)/2]
    int_xu: jax.Array  # [G, I, E, n, m]
    int_cost: jax.Array  # [G, I, E]


class _Signals(NamedTuple):
    """What is measured of one block (or the whole plant) in a flight of I intervals and E episodes."""

    X_start: jax.Array  # [I, E, n]  the state at each interval's start
    X_end: jax.Array  # [I, E, n]  and at its end
    stages: jax.Array  # [I, E, s steps, n]  the integrator's stage states, step-major
    inputs: jax.Array  # [I, E, s steps, m]  the inputs at those stages
    errors: jax.Array  # [I, E, s steps, p]  the output errors at those stages


def _steps(step_map, X0, w):
    """The state at every step of the flight, ``[I, E, steps, n]``, and at its end ``[E, n]``.

    ``step_map [n, n+Jm]`` (of :func:`rfjax.integrators.step_maps`), ``X0 [E, n]``,
    ``w [I, E, steps, Jm]`` (the exploration at each step's J sample times). The recurrence
    X_{k+1} = Φ X_k + Γ w_k is the only sequential part of a collection; it runs for all
    episodes at once.
    """
    n = X0.shape[-1]
    Phi_t, Gam_t = step_map[:, :n].T, step_map[:, n:].T
    forcing = jnp.swapaxes(w @ Gam_t, 1, 2)  # [I, steps, E, n]

    def one_interval(X, forcing_i):
        def step(X, g):
            return X @ Phi_t + g, X

        return jax.lax.scan(step, X, forcing_i)

    X_last, Xk = jax.lax.scan(one_interval, X0, forcing)  # Xk [I, steps, E, n]
    return jnp.swapaxes(Xk, 1, 2), X_last


def _powers(M, count: int):
    """M⁰ … M^{count-1} ``[count, n, n]`` and M^count, by doubling: ⌈log₂ count⌉ batched products, none in sequence."""
    powers, top = jnp.eye(M.shape[-1], dtype=M.dtype)[None], M  # top = M^len(powers)
    while powers.shape[0] < count:
        powers, top = jnp.concatenate([powers, top @ powers]), top @ top
    return powers[:count], powers[count - 1] @ M


def _lower_toeplitz(powers, count: int):
    """``[count, count, r, c]`` with entry [k, j] = powers[k-1-j] for j < k and 0 otherwise: the kernel of
    x_k = Σ_{j<k} M^{k-1-j} f_j (``powers [count, r, c]``)."""
    lag = np.arange(count)[:, None] - 1 - np.arange(count)[None, :]
    return jnp.where((lag >= 0)[:, :, None, None], powers[np.maximum(lag, 0)], 0.0)


class _Chain(NamedTuple):
    """The kernel of a chain of ``count`` equal segments with transition T (:func:`_chained`)."""

    powers: jax.Array  # [count + 1, n, n]: T^0 … T^count
    kernel: jax.Array  # [count + 1, count, n, n]: the lower Toeplitz kernel of the forcing


def _chain(T, count: int) -> _Chain:
    powers, _ = _powers(T, count + 1)
    return _Chain(powers, _lower_toeplitz(powers, count + 1)[:, :count])


def _chained(chain: _Chain, X0, F):
    """The states X_c = T^c X_0 + Σ_{j<c} T^{c-1-j} F_j (c = 0 … count) of a chain of equal segments
    (``chain`` of :func:`_chain`) with forcing ``F [count, ..., n]`` (what each segment adds by its end),
    from ``X0 [..., n]``: ``[count + 1, ..., n]``, by the powers of T (no segment after another)."""
    return jnp.einsum("...x,cyx->c...y", X0, chain.powers) + jnp.einsum("j...x,cjyx->c...y", F, chain.kernel)


def _sub_interval(steps: int, n: int, width: int) -> int:
    """The steps of a sub-interval in :func:`_steps_by_convolution`: the divisor b of ``steps`` with the least
    cost per step, width·n·b within a sub-interval (its Toeplitz product) and steps·n²/(2b²) across them
    (their chain), about (steps·n / width)^(1/3); for a prime count, 1 or all of them."""
    return min((b for b in range(1, steps + 1) if steps % b == 0), key=lambda b: width * n * b + steps * n * n / (2 * b * b))


class _Convolution(NamedTuple):
    """What :func:`_steps_by_convolution` needs of the model for a flight of I intervals of S steps, in
    sub-intervals of b steps: the powers of Φ and their kernels on its three levels."""

    powers: jax.Array  # [b, n, n]: Φ^0 … Φ^{b-1}
    toeplitz: jax.Array  # [b Jm, b n]: a sub-interval's steps from its exploration
    forcing: jax.Array  # [b Jm, n]: a sub-interval's forcing by its end from its exploration
    carried: jax.Array  # [S/b, n, n]: (Φ^b)^{S/b-1} … (Φ^b)^0, each sub-interval's forcing carried to the interval's end
    sub_intervals: _Chain  # Φ^b, S/b segments
    intervals: _Chain  # Φ^S, I segments


def _convolution(step_map, steps: int, intervals: int) -> _Convolution:
    """The :class:`_Convolution` of ``step_map [n, n + Jm]`` (of :func:`rfjax.integrators.step_maps`)."""
    n = step_map.shape[0]
    width = step_map.shape[1] - n
    b = _sub_interval(steps, n, width)
    Phi, Gam = step_map[:, :n], step_map[:, n:]
    powers, Phi_b = _powers(Phi, b)  # Φ^0 .. Φ^{b-1}; Φ^b
    forced = jnp.swapaxes(powers @ Gam, -1, -2)  # [b, Jm, n]: Φ^d Γ, transposed
    toeplitz = jnp.transpose(_lower_toeplitz(forced, b), (1, 2, 0, 3)).reshape(b * width, b * n)  # [j·, k·]
    sub_powers, Phi_interval = _powers(Phi_b, steps // b)  # (Φ^b)^0 .. (Φ^b)^{S/b - 1}; Φ^S
    return _Convolution(
        powers, toeplitz, forced[::-1].reshape(b * width, n), sub_powers[::-1], _chain(Phi_b, steps // b),
        _chain(Phi_interval, intervals),
    )  # fmt: skip


def _steps_by_convolution(conv: _Convolution, X0, w):
    """:func:`_steps` by the convolution sum, for a small plant: X_{i,k} = Φ^k X_i + Σ_{j<k} Φ^{k-1-j} Γ w_{i,j}.

    Every state is a linear image of an earlier state and the exploration samples between,
    so all of them are matrix products with the powers of Φ (``conv``, of :func:`_convolution`),
    on three levels: the interval boundaries X_{i+1} = Φ^S X_i + F_i (:func:`_chained`), within
    each interval the boundaries of its sub-intervals of b steps (:func:`_sub_interval`) the
    same way with Φ^b, and within each sub-interval its steps by one block-Toeplitz product
    (b·Jm by b·n). The powers come by doubling, so nothing runs step after step (on CPU each
    step of a loop costs more than its small product), and the three levels cost about
    Jmnb + Sn²/(2b²) products a step where one Toeplitz product over the interval costs JmnS.
    The same states to roundoff. Its cost grows with n², so it pays only for a plant of a few
    states (a decoupled block).
    """
    n = X0.shape[-1]
    intervals, E, steps, width = w.shape
    b = conv.powers.shape[0]
    W = w.reshape(intervals, E, steps // b, b * width)  # the exploration of each sub-interval
    F_sub = jnp.moveaxis(W @ conv.forcing, 2, 0)  # [S/b, I, E, n]: its forcing by its end
    F_interval = jnp.einsum("ciex,cyx->iey", F_sub, conv.carried)  # [I, E, n]: the interval's forcing by its end
    X_boundary = _chained(conv.intervals, X0, F_interval)  # [I + 1, E, n]
    # [I, E, S/b, n]: the sub-intervals' first states
    Y = jnp.moveaxis(_chained(conv.sub_intervals, X_boundary[:-1], F_sub)[:-1], 0, 2)
    Xk = jnp.einsum("iecx,ryx->iecry", Y, conv.powers) + (W @ conv.toeplitz).reshape(intervals, E, steps // b, b, n)
    return Xk.reshape(intervals, E, steps, n), X_boundary[-1]


class _Maps(NamedTuple):
    """What a flight needs of the model (:func:`_model_maps`)."""

    step: jax.Array  # [n, n + Jm]: z = [X_k, w_k] to X_{k+1} (rfjax.integrators.step_maps)
    stages: jax.Array  # [s (n + m), n + Jm]: z to the stage states and inputs
    convolution: _Convolution | None  # a decoupled block's kernels, where computed before the loop (_model_maps)


def _flight(maps: _Maps, X0, w, by_convolution: bool):
    """The steps of a flight (:func:`_steps`, or for a small plant :func:`_steps_by_convolution`, with the
    kernels of ``maps`` or, where it has none, its own): ``Xk [I, E, S, n]``, each interval's first and
    last state ``[I, E, n]`` and the largest |X|."""
    if not by_convolution:
        Xk, X_last = _steps(maps.step, X0, w)
    else:
        conv = maps.convolution
        conv = _convolution(maps.step, w.shape[2], w.shape[0]) if conv is None else conv
        Xk, X_last = _steps_by_convolution(conv, X0, w)
    X_start = Xk[:, :, 0]
    peak = jnp.maximum(jnp.max(jnp.abs(Xk)), jnp.max(jnp.abs(X_last)))
    return Xk, X_start, jnp.concatenate([X_start[1:], X_last[None]]), peak


def _flown(maps: _Maps, C, X0, w, by_convolution: bool, method: Tableau):
    """:class:`_Signals` of a flight and its largest |X|: the steps (:func:`_flight`), then the stage
    states and inputs of every step from (X_k, w_k) by one matrix product with the stage map."""
    stage_map = maps.stages
    n, s = X0.shape[-1], method.stages
    m = stage_map.shape[0] // s - n
    Xk, X_start, X_end, peak = _flight(maps, X0, w, by_convolution)
    intervals, E, steps = Xk.shape[:3]
    Sx_t, Sw_t = stage_map[: s * n, :n].T, stage_map[: s * n, n:].T  # z -> stage states
    Ux_t, Uw_t = stage_map[s * n :, :n].T, stage_map[s * n :, n:].T  # z -> stage inputs
    stages = (Xk @ Sx_t + w @ Sw_t).reshape(intervals, E, s * steps, n)
    inputs = (Xk @ Ux_t + w @ Uw_t).reshape(intervals, E, s * steps, m)
    return _Signals(X_start, X_end, stages, inputs, stages @ C.T), peak


def _integrated(maps: _Maps, C, Q, X0, w, dt, gamma, method: Tableau):
    """The :class:`_Integrals` of a small plant's noise-free flight (:func:`_accumulated_by_steps`) and its largest |X|."""
    Xk, X_start, X_end, peak = _flight(maps, X0, w, True)
    return _Integrals(X_start, X_end, *_accumulated_by_steps(gamma, dt, maps.stages, Xk, w, C, Q, method)), peak


def _groups(blocks) -> list[list[int]]:
    """The blocks of one shape (states, inputs, outputs), in order of first appearance: one vectorised call each."""
    shapes = [(len(b.states), len(b.inputs), len(b.outputs)) for b in blocks]
    return [[k for k, sh in enumerate(shapes) if sh == shape] for shape in dict.fromkeys(shapes)]


def _indices(blocks, members, field: str) -> np.ndarray:
    """``[members, size]``: each member block's indices of ``field`` (states, inputs or outputs)."""
    return np.array([getattr(blocks[k], field) for k in members])


def _parts(M, rows: np.ndarray, cols: np.ndarray):
    """Each member block's part of ``M``: ``[members, rows, cols]`` from ``rows``, ``cols`` of :func:`_indices`."""
    return M[rows[:, :, None], cols[:, None, :]]


def _model_maps(A, B, K0, dt, blocks, decoupled: bool, method: Tableau, steps: int, intervals: int, kernels: bool):
    """The :class:`_Maps` of a flight of ``intervals`` intervals of ``steps`` steps: the whole plant's, or
    with ``decoupled`` one per group of like blocks (:func:`_groups`), stacked ``[members, ...]``, each
    block's from its own part of the model, with (``kernels``) its convolution kernels (:func:`_convolution`).

    They depend on the model and dt alone, so a batch computes them for all its problems
    before the loop over problems (:func:`collect_batch`): a few batched operations, not a
    few dozen small ones (factorisations, powers) inside every problem's flight.
    """
    if not decoupled:
        return _Maps(*step_maps(A, B, K0, dt, method), None)

    def block_maps(A, B, K0):
        step, stages = step_maps(A, B, K0, dt, method)
        return _Maps(step, stages, _convolution(step, steps, intervals) if kernels else None)

    maps = []
    for members in _groups(blocks):
        s, u = _indices(blocks, members, "states"), _indices(blocks, members, "inputs")
        maps.append(jax.vmap(block_maps)(_parts(A, s, s), _parts(B, s, u), _parts(K0, u, s)))
    return maps


HOISTED_KERNEL_BYTES = 1 << 27  # the most memory a batch's convolution kernels take when computed before its loop


def _kernel_bytes(blocks, steps: int, intervals: int, method: Tableau) -> int:
    """The bytes of one problem's convolution kernels (:func:`_convolution`), every block's, in float64."""
    J = len(method.sample_times)
    total = 0
    for b in blocks:
        n, m = len(b.states), len(b.inputs)
        shapes = jax.eval_shape(
            lambda S: _convolution(S, steps, intervals), jax.ShapeDtypeStruct((n, n + J * m), jnp.float64)
        )
        total += sum(8 * int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
    return total


def _by_block(fn, maps, C, Q, X0, w, m: int, blocks):
    """``fn(maps, C, Q, X0, w)`` of each block, with its own step maps (``maps`` of :func:`_model_maps`)
    and its own part of C, Q, X0 and of the exploration ``w`` (of ``m`` inputs), blocks of one shape as
    one vectorised call: the per-block outputs, and the largest of the peaks ``fn`` returns."""
    outputs, peak = [None] * len(blocks), 0.0
    for group_maps, members in zip(maps, _groups(blocks)):
        s, u, o = (_indices(blocks, members, field) for field in ("states", "inputs", "outputs"))
        w_cols = np.concatenate([j * m + u for j in range(w.shape[-1] // m)], axis=1)  # each sample time's inputs
        group, group_peak = jax.vmap(fn)(
            group_maps, _parts(C, o, s), _parts(Q, o, o), jnp.moveaxis(X0[:, s], 1, 0),
            jnp.moveaxis(w[..., w_cols], -2, 0),
        )  # fmt: skip
        for j, k in enumerate(members):
            outputs[k] = jax.tree.map(lambda x, j=j: x[j], group)
        peak = jnp.maximum(peak, jnp.max(group_peak))
    return outputs, peak


def _block_signals(maps, C, Q, X0, w, m: int, blocks, decoupled, method: Tableau):
    """Each block's :class:`_Signals` (without blocks, the whole plant's), and the largest |X| of the flight.

    Without ``decoupled`` the whole plant is flown and each block's signals are read off the
    whole flight's. With it (A, B, C and K0 known not to couple the blocks) each block is
    flown on its own (:func:`_by_block`): its steps by :func:`_steps_by_convolution`, its
    stages from its own small step maps. The same signals
    to roundoff, without the products with the model's zeros across blocks.
    """
    if decoupled:
        return _by_block(lambda maps, C, Q, X0, w: _flown(maps, C, X0, w, True, method), maps, C, Q, X0, w, m, blocks)
    whole, peak = _flown(maps, C, X0, w, False, method)
    if blocks is None:
        return [whole], peak
    return [
        _Signals(
            *(x[..., np.asarray(b.states)] for x in whole[:3]),
            whole.inputs[..., np.asarray(b.inputs)],
            whole.errors[..., np.asarray(b.outputs)],
        )
        for b in blocks
    ], peak


def _with_noise(signals, blocks, noise, key, n: int, m: int, p: int, starts_at_step: bool):
    """The measured signals with white noise (std ``noise.state [n]``, ``.input [m]``, ``.error [p]``).

    One draw for the whole plant, from ``key``: the boundary states from ``key`` itself, interval
    i's stage samples from ``fold_in(key, i + 1)``; each block takes its own columns, so the
    noise is the same however the flight is split. ``starts_at_step``: the method's first
    stage is the step's start (an explicit method), so an interval's first stage sample is its
    start state, measured once.
    """
    intervals, E, samples = signals[0].stages.shape[:3]
    dtype = signals[0].stages.dtype
    boundary = jax.random.normal(key, (intervals + 1, E, n), dtype)
    k_x, k_u, k_e = jnp.moveaxis(
        jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i + 1), 3))(jnp.arange(intervals)), 1, 0
    )  # fmt: skip

    def draw(keys, width):
        return jax.vmap(lambda k: jax.random.normal(k, (E, samples, width), dtype))(keys)

    z_x, z_u, z_e = draw(k_x, n), draw(k_u, m), draw(k_e, p)
    columns = [(slice(None),) * 3] if blocks is None else [tuple(np.asarray(f) for f in b) for b in blocks]
    out = []
    for signal, (s, u, o) in zip(signals, columns):
        std_x = noise.state[s]
        X_start = signal.X_start + std_x * boundary[:-1][..., s]
        X_end = signal.X_end + std_x * boundary[1:][..., s]
        stages = signal.stages + std_x * z_x[..., s]
        if starts_at_step:
            stages = stages.at[:, :, 0].set(X_start)  # the interval's first sample
        out.append(
            _Signals(
                X_start,
                X_end,
                stages,
                signal.inputs + noise.input[u] * z_u[..., u],
                signal.errors + noise.error[o] * z_e[..., o],
            )
        )
    return out


def _drawn_exploration(key, noise_scale, dt, *, episodes: int, m: int, steps: int, exploration, method, dtype):
    """Episode e's built-in exploration, drawn from ``fold_in(key, e)``, as :class:`_Tones` (fields
    ``[E, m, tones, ...]``) for steps of ``dt`` of ``method`` and intervals of ``steps``; None for a user's signal."""
    if not isinstance(exploration, Sinusoids):
        return None
    keys = jax.vmap(lambda e: jax.random.fold_in(key, e))(jnp.arange(episodes))
    nu = jax.vmap(lambda k: sinusoids(k, m, noise_scale, exploration.tones, dtype, exploration))(keys)
    return _Tones.of(nu, steps * dt, dt, method)


def _noise_key(key):
    """The measurement noise's key: one of its own, folded apart from the exploration's."""
    return jax.random.fold_in(jax.random.fold_in(key, 0), 1 << 20)


def _episodes(
    maps,
    C,
    Q,
    X0,
    gamma,
    tones,
    noise_key,
    dt,
    noise,
    steps: int,
    intervals: int,
    exploration,
    blocks,
    decoupled,
    method: Tableau,
):
    """All E episodes of one problem (``X0 [E, n]``, ``maps`` of :func:`_model_maps`, ``tones`` of
    :func:`_drawn_exploration`); fields ``[G, E*intervals, ...]``.

    The flight (:func:`_block_signals`), then the accumulators of the whole flight by
    batched products over the stages (:func:`_accumulated`): a few large operations, not a
    few dozen small ones per interval; a decoupled flight without noise is integrated block
    by block from its steps (:func:`_integrated`). With ``blocks`` (a tuple of
    :class:`~rfjax.data.Block`), each block's data are recorded from its own signals: a
    tuple of BellmanData, one per block.
    """
    E, n = X0.shape
    T = steps * dt
    if tones is not None:  # w [I, E, steps, J m]: the exploration at each step's J sample times
        w = _exploration_samples(tones, steps, intervals, method)
    else:
        w = _signal_samples(exploration, T, dt, steps, intervals, E, method.sample_times, X0.dtype)
    m = w.shape[-1] // len(method.sample_times)
    if decoupled and noise is None:
        integrated = partial(_integrated, dt=dt, gamma=gamma, method=method)
        integrals, peak = _by_block(integrated, maps, C, Q, X0, w, m, blocks)
    else:
        signals, peak = _block_signals(maps, C, Q, X0, w, m, blocks, decoupled, method)
        if noise is not None:
            signals = _with_noise(signals, blocks, noise, noise_key, n, m, C.shape[0], method.c[0] == 0.0)
        weights = _stage_weights(gamma, dt, steps, method)  # [G, s steps]
        weights_of_block = [Q] if blocks is None else [Q[np.ix_(b.outputs, b.outputs)] for b in blocks]
        integrals = [
            _Integrals(s.X_start, s.X_end, *_accumulated(weights, s.stages, s.inputs, s.errors, Q_b))
            for s, Q_b in zip(signals, weights_of_block)
        ]
    discount = jnp.exp(-gamma * T)[:, None, None, None]

    def rows(x):  # [G, I, E, ...] -> [G, E*I, ...], episode-major
        x = jnp.swapaxes(x, 1, 2)
        return x.reshape(x.shape[:1] + (-1,) + x.shape[3:])

    data = []
    for record in integrals:
        delta = discount * vech_outer(record.X_end)[None] - vech_outer(record.X_start)[None]  # [G, I, E, nv]
        data.append(BellmanData(rows(delta), rows(record.int_xx), rows(record.int_xu), rows(record.int_cost), gamma, peak))
    return data[0] if blocks is None else tuple(data)


def _check_decoupled(blocks, decoupled: bool) -> None:
    if decoupled and blocks is None:
        raise ValueError("decoupled: simulating blocks apart needs blocks")


_STATIC = ("steps_per_interval", "intervals", "exploration", "blocks", "decoupled", "integrator")


@partial(jax.jit, static_argnames=_STATIC)
def collect(
    A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, noise=None, *, steps_per_interval, intervals, exploration=BUILT_IN,
    blocks=None, decoupled=False, integrator="rk4"
) -> BellmanData:  # fmt: skip
    """Simulate Ẋ = A X + B u, u = K0 X + ν(t), from each initial state; record eq. (28)'s data.

    One problem: ``A [n, n]``, ``B [n, m]``, ``C [p, n]`` and ``Q [p, p]`` (the cost is
    eᵀ Q e with e = C X), ``K0 [m, n]``, ``X0 [E, n]`` (one episode each, ``intervals``
    intervals of ``steps_per_interval`` steps of length ``dt`` of the one-step method
    ``integrator``, a name of :data:`rfjax.integrators.INTEGRATORS`), ``gamma [G]``,
    ``key`` (the exploration's and the noise's seed), ``dt`` and ``noise_scale`` (the
    built-in exploration's RMS, a number or ``[m]``) and ``noise`` (a
    :class:`~rfjax.data.MeasurementNoise` or ``None``) are traced: new values do not
    recompile. ``exploration``: a :class:`~rfjax.data.Sinusoids` (its ``amplitude`` unused:
    ``noise_scale`` sets it) or a signal ``nu(t) -> [m]``. Rows are episode-major: row
    ``e * intervals + i``. ``blocks`` (a tuple of :class:`~rfjax.data.Block`, static): the
    whole plant is simulated and each block's data recorded from its own states, inputs and
    errors (its cost weighted by its part of Q); returns one BellmanData per block.
    ``decoupled`` (static, with ``blocks``): the caller knows that A, B and K0 do not couple
    the blocks (their entries across blocks are zero), and each block is simulated as its
    own plant; the same data to roundoff, cheaper. With a plant that does couple them
    the data would not be its flight: leave it False unless the model says so.
    """
    _check_decoupled(blocks, decoupled)
    method = tableau(integrator)
    tones = _drawn_exploration(
        key, noise_scale, dt, episodes=X0.shape[0], m=B.shape[1], steps=steps_per_interval, exploration=exploration,
        method=method, dtype=A.dtype,
    )  # fmt: skip
    maps = _model_maps(A, B, K0, dt, blocks, decoupled, method, steps_per_interval, intervals, kernels=True)
    return _episodes(
        maps, C, Q, X0, gamma, tones, _noise_key(key), dt, noise, steps_per_interval, intervals, exploration, blocks,
        decoupled, method,
    )  # fmt: skip


@partial(jax.jit, static_argnames=_STATIC)
def collect_batch(
    A, B, C, Q, K0, X0, gamma, key, dt, noise_scale, noise=None, *, steps_per_interval, intervals, exploration=BUILT_IN,
    blocks=None, decoupled=False, integrator="rk4"
) -> BellmanData:  # fmt: skip
    """:func:`collect` for a batch of problems stacked on a leading axis of every argument.

    One compiled call integrates every problem (all agents, draws and discount factors),
    one problem after another; outputs have the leading axis in front of BellmanData's shapes.
    """
    _check_decoupled(blocks, decoupled)
    method = tableau(integrator)
    # The explorations of every problem in one vectorised draw (on CPU the generator's loop costs
    # per call, not per number); the same numbers as one problem's own draw in collect.
    draw = partial(
        _drawn_exploration, episodes=X0.shape[1], m=B.shape[-1], steps=steps_per_interval, exploration=exploration,
        method=method, dtype=A.dtype,
    )  # fmt: skip
    tones = jax.vmap(draw)(key, noise_scale, dt)
    # The kernels grow with the intervals squared (a 60 s flight's take 0.3 GB a problem): the
    # batch's are computed before the loop only while they are small, each problem's in it otherwise.
    kernels = (
        decoupled and X0.shape[0] * _kernel_bytes(blocks, steps_per_interval, intervals, method) <= HOISTED_KERNEL_BYTES
    )
    model_maps = partial(
        _model_maps, blocks=blocks, decoupled=decoupled, method=method, steps=steps_per_interval, intervals=intervals,
        kernels=kernels,
    )  # fmt: skip
    maps = jax.vmap(model_maps)(A, B, K0, dt)
    one = partial(
        _episodes, steps=steps_per_interval, intervals=intervals, exploration=exploration, blocks=blocks,
        decoupled=decoupled, method=method,
    )  # fmt: skip
    # One problem at a time (its episodes batched) rather than one vmapped batch of all: on
    # CPU each keeps its working set in cache, which is faster (bench/README.md); for the
    # channels' data (4 episodes, blocks), vmapped batches of 4 to 250 were no faster. The
    # step maps, from the model alone, are computed for all problems above.
    return jax.lax.map(lambda args: one(*args), (maps, C, Q, X0, gamma, tones, jax.vmap(_noise_key)(key), dt, noise))


def collect_problems(
    A, B, C, Q, K0, X0, gamma, key, settings: DataSettings, *, exploration=BUILT_IN, noise=None, blocks=None,
    decoupled=False
) -> BellmanData:  # fmt: skip
    """Collect ``[size]`` problems with the data settings ``settings``; problem i explores with ``fold_in(key, i)``.

    Every argument has the leading axis ``[size]`` (``gamma [size, G]``, ``X0 [size, E, n]``)
    except ``settings``; ``noise`` is a :class:`~rfjax.data.MeasurementNoise` whose fields
    broadcast against ``[size, channels]``, or ``None``. The seeding is the one contract
    that makes a problem's data independent of the batch it is computed in. ``blocks``
    and ``decoupled`` as for :func:`collect`.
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
        blocks=blocks, decoupled=decoupled, integrator=settings.integrator,
    )  # fmt: skip
