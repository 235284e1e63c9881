"""The generic front door: learn a discounted LQR gain of any LTI plant from simulated data.

``learn_lqr`` plays both roles of an experiment: the simulator (which knows A and B and
uses them only to produce trajectories) and the learner (which sees only the data of
eq. (28), the weight R and the first policy K0).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._vech import vech_size
from .blocks import check_block_gain, check_decoupled, check_partition, learn_blocks
from .data import OMEGA_MAX, DataSettings, MeasurementNoise, Sinusoids
from .integrators import tableau
from .learner import DEFAULT_ACCURACY, DEFAULT_MAX_ITERS, DEFAULT_TOL, learn
from .rollout import BUILT_IN, collect_problems

__all__ = ["DataSettings", "data_settings", "check_measurement_noise", "exploration_spec", "learn_lqr"]

# Default data settings. The RK4 error of the data scales like (ρ dt)^4, with ρ the
# fastest rate in the loop (plant or exploration); ρ dt = 0.03 keeps the gain error
# near 1e-8 on the project's plants (``integrator="gauss3"`` at the same dt: order 6).
# Intervals of at least 0.2 s (twice the period of the fastest exploration frequency,
# over 2π) and at least 20 steps, and twice as many rows as unknowns, keep the regressor
# well conditioned.
RATE_TIMES_DT = 0.03
STEPS_PER_INTERVAL = 20
MIN_INTERVAL = 2.0 / OMEGA_MAX
ROWS_PER_UNKNOWN = 2.0
NOISE_SCALE = 1.0


def data_settings(
    n: int, m: int, rate: float, *, dt=None, interval=None, intervals=None, episodes=1, noise_scale=None, integrator="rk4"
):
    """Resolve ``None`` options into a :class:`DataSettings` for n states and m inputs.

    ``rate`` is the fastest rate of the loop [rad/s] (used only for the default dt);
    ``intervals`` is the total number of rows, split evenly over the episodes;
    ``integrator``: the one-step method that flies the plant (:data:`rfjax.integrators.INTEGRATORS`).
    """
    tableau(integrator)  # a ValueError naming the field and the choices
    dt = _checks.positive_number("dt", dt)
    interval = _checks.positive_number("interval", interval)
    noise_scale = _checks.positive_number("noise_scale", noise_scale)
    intervals = _checks.positive_int("intervals", intervals)
    episodes = _checks.positive_int("episodes", episodes, allow_none=False)
    if dt is None:
        dt = RATE_TIMES_DT / max(rate, 1e-12)
        if interval is not None:  # fit a whole number of steps into the interval
            dt = interval / max(1, math.ceil(interval / dt))
    steps = max(STEPS_PER_INTERVAL, math.ceil(MIN_INTERVAL / dt)) if interval is None else round(interval / dt)
    if steps < 1 or abs(steps * dt - (interval or steps * dt)) > 1e-9 * steps * dt:
        raise ValueError(f"interval: must be a whole multiple of dt = {dt}, got interval = {interval}")
    unknowns = vech_size(n) + m * n
    rows = intervals if intervals is not None else math.ceil(ROWS_PER_UNKNOWN * unknowns)
    return DataSettings(
        dt=float(dt),
        steps_per_interval=int(steps),
        intervals=math.ceil(rows / episodes),
        episodes=episodes,
        noise_scale=NOISE_SCALE if noise_scale is None else noise_scale,
        integrator=integrator,
    )


def exploration_spec(exploration, m: int, noise_scale):
    """Check a user's ``exploration=`` and resolve it: ``(static exploration, RMS per input or None, top frequency)``.

    ``None`` is the built-in sum of sinusoids at RMS ``noise_scale``; a
    :class:`~rfjax.data.Sinusoids` sets band, tones, spacing and amplitude (then
    ``noise_scale`` must be left out); a callable ``nu(t) -> [m]`` is used as it is.
    """
    if exploration is None:
        return BUILT_IN, noise_scale, OMEGA_MAX
    if isinstance(exploration, Sinusoids):
        tones = _checks.positive_int("exploration.tones", exploration.tones, allow_none=False)
        try:
            low, high = (float(x) for x in exploration.band)
        except (TypeError, ValueError):
            raise ValueError(f"exploration.band: must be two numbers (low, high), got {exploration.band!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise ValueError(f"exploration.band: must be finite with low < high, got {exploration.band!r}")
        if exploration.spacing not in ("log", "uniform"):
            raise ValueError(f"exploration.spacing: must be 'log' or 'uniform', got {exploration.spacing!r}")
        if exploration.spacing == "log" and low <= 0:
            raise ValueError(f"exploration.band: log spacing needs 0 < low, got {exploration.band!r}; use spacing='uniform'")
        rms = noise_scale
        if exploration.amplitude is not None:
            if noise_scale is not None:
                raise ValueError("noise_scale: give the exploration's amplitude or noise_scale, not both")
            amplitude = _checks.as_float_array("exploration.amplitude", exploration.amplitude)
            if amplitude.shape not in ((), (m,)) or np.any(amplitude < 0):
                raise ValueError(f"exploration.amplitude: must be a number >= 0 or one per input [{m}], got {amplitude!r}")
            rms = tuple(np.broadcast_to(amplitude * math.sqrt(tones / 2.0), (m,)).tolist())
        spec = Sinusoids(tones, (low, high), None, exploration.spacing, bool(exploration.phases))
        return spec, rms, max(abs(low), abs(high))
    if callable(exploration):
        try:
            value = np.asarray(exploration(jnp.asarray(0.0, jnp.float64)))
        except Exception as err:  # the user's code: report whatever it raised
            raise ValueError(f"exploration: calling it as nu(t) failed ({type(err).__name__}: {err})") from None
        if value.shape != (m,):
            raise ValueError(f"exploration: nu(t) must return shape [{m}] (one value per input), got {value.shape}")
        return exploration, None, OMEGA_MAX
    raise ValueError(f"exploration: must be None, a rfjax.data.Sinusoids or a callable nu(t) -> [m], got {exploration!r}")


def check_measurement_noise(noise, n: int, m: int, p: int, batch: tuple[int, ...] = ()):
    """Check a :class:`~rfjax.data.MeasurementNoise` (standard deviations on X, u, e): arrays ``[*batch, channels]``."""
    if noise is None:
        return None
    if not isinstance(noise, MeasurementNoise):
        raise ValueError(f"measurement_noise: must be a rfjax.data.MeasurementNoise, got {type(noise).__name__}")
    fields = []
    for name, value, size in zip(noise._fields, noise, (n, m, p)):
        std = _checks.as_float_array(f"measurement_noise.{name}", value)
        try:
            std = np.broadcast_to(std if std.ndim else std[None], batch + (size,))
        except ValueError:
            raise ValueError(
                f"measurement_noise.{name}: must be a number or one per channel [{size}] (batch axes in front "
                f"allowed), got shape {std.shape}"
            ) from None
        if np.any(std < 0):
            raise ValueError(f"measurement_noise.{name}: standard deviations must be >= 0, got {std.min()}")
        fields.append(std)
    return MeasurementNoise(*fields)


def learn_lqr(
    A,
    B,
    Q,
    R,
    gamma,
    *,
    key,
    K0=None,
    dt=None,
    interval=None,
    intervals=None,
    episodes=1,
    noise_scale=None,
    exploration=None,
    measurement_noise=None,
    max_iters=None,
    tol=None,
    accuracy=None,
    initial_states=None,
    method="qr",
    return_data=False,
    blocks=None,
    line_search=False,
    integrator="rk4",
):
    """Learn the discounted LQR gain of ẋ = A x + B u from data (Algorithm 1).

    Shapes: ``A [..., n, n]``, ``B [..., n, m]``, ``Q [..., n, n]`` (PSD), ``R [..., m, m]``
    (PD), ``gamma [...]`` (≥ 0); all leading axes broadcast, and every problem gets its
    own trajectory and exploration (from ``fold_in(key, problem_index)``).

    ``K0 [..., m, n]``: behaviour policy and first policy evaluated; ``None`` is zero,
    admissible when A - γ/2 I is Hurwitz. An inadmissible K0 (A + B K0 - γ/2 I not
    Hurwitz) raises for a single problem; inside a batch the learner judges it from the
    data (``not-admissible``, or ``diverged`` if the trajectory blew up).
    ``dt``, ``interval`` (seconds, a multiple of dt), ``intervals`` (total rows over all
    episodes), ``episodes``, ``noise_scale`` (RMS of the built-in exploration), ``integrator``
    (the simulator's one-step method: ``"rk4"``, or ``"gauss3"`` of order 6, whose data are
    far more accurate at the same dt; docs/integrators.md): see :func:`data_settings` for
    the defaults. ``exploration``: ``None`` (the built-in sum
    of sinusoids), a :class:`~rfjax.data.Sinusoids` (band, tones, amplitude per input)
    or a signal ``nu(t) -> [m]`` that JAX can trace, the same for every episode and
    problem. ``measurement_noise``: a :class:`~rfjax.data.MeasurementNoise` added to the
    recorded X, u and e (here e = x: the cost is xᵀ Q x). ``initial_states [..., episodes, n]``:
    default standard normal draws. ``max_iters``, ``tol``, ``accuracy``, ``line_search``: see
    :func:`rfjax.learner.learn`.

    A plant with NaN or inf entries raises for a single problem and gets the status
    ``non-finite`` inside a batch, leaving the other problems as if solved alone.

    ``blocks``: a partition of the states and inputs into decoupled blocks (a sequence of
    :class:`~rfjax.data.Block` or ``(states, inputs)`` pairs), learned block by block
    (:func:`rfjax.blocks.learn_blocks`); ``Q``, ``R`` and ``K0`` must be block diagonal over
    it (refused otherwise, naming the entry). The whole plant is simulated and each block's
    data recorded from its own signals, so a plant that does couple the blocks shows it in
    the verdict. The default number of rows is then set by the largest block.

    Returns a :class:`~rfjax.learner.LearnResult` with batch shape ``[...]`` (and, with
    ``return_data=True``, also the :class:`~rfjax.data.BellmanData` it was learned from,
    batch ``[...]``); compare its ``K`` with ``rfjax.discounted_lqr(A, B, Q, R, gamma)[1]``.
    """
    _checks.require_x64()
    A = _checks.as_float_array("A", A, 2, allow_non_finite=True)
    B = _checks.as_float_array("B", B, 2, allow_non_finite=True)
    _checks.square("A", A)
    n = A.shape[-1]
    if B.shape[-2] != n:
        raise ValueError(f"B: must have {n} rows to match A [..., {n}, {n}], got shape {B.shape}")
    m = B.shape[-1]
    Q = _checks.as_float_array("Q", Q, 2)
    _checks.square("Q", Q, n)
    _checks.positive_semidefinite("Q", Q, strict=False)
    R = _checks.as_float_array("R", R, 2)
    _checks.square("R", R, m)
    _checks.positive_semidefinite("R", R, strict=True)
    gamma = _checks.as_float_array("gamma", gamma)
    if np.any(gamma < 0):
        raise ValueError(f"gamma: discount factors must be >= 0, got {gamma.min()}")
    K0 = np.zeros((m, n)) if K0 is None else _checks.as_float_array("K0", K0, 2)
    if K0.shape[-2:] != (m, n):
        raise ValueError(f"K0: must have shape [..., {m}, {n}] (m inputs by n states), got {K0.shape}")
    batch = _checks.batch_shape(
        A=A.shape[:-2], B=B.shape[:-2], Q=Q.shape[:-2], R=R.shape[:-2], gamma=gamma.shape, K0=K0.shape[:-2]
    )
    A, B, Q, R, K0 = (np.broadcast_to(x, batch + x.shape[-2:]) for x in (A, B, Q, R, K0))
    gamma = np.broadcast_to(gamma, batch)
    # A non-finite plant is a problem of its own inside a batch: its data come out non-finite
    # and the learner says so; the checks below look only at the finite ones.
    plant_finite = np.all(np.isfinite(A), axis=(-2, -1)) & np.all(np.isfinite(B), axis=(-2, -1))
    if batch == () and not plant_finite:
        _checks.as_float_array("A", A)
        _checks.as_float_array("B", B)
    loop = np.where(plant_finite[..., None, None], A + B @ K0, 0.0)
    eigenvalues = np.linalg.eigvals(loop)
    if batch == () and np.max(eigenvalues.real) - gamma / 2 >= 0:
        margin = float(np.max(eigenvalues.real) - gamma / 2)
        raise ValueError(
            f"K0: not admissible, max Re λ(A + B K0) - γ/2 = {margin:.3g} >= 0, so the data blow up "
            "and policy iteration has no stabilising start; pass a K0 with A + B K0 - γ/2 I Hurwitz"
        )
    noise_scale = _checks.positive_number("noise_scale", noise_scale)
    max_iters = DEFAULT_MAX_ITERS if max_iters is None else _checks.positive_int("max_iters", max_iters)
    tol = DEFAULT_TOL if tol is None else _checks.positive_number("tol", tol)
    accuracy = DEFAULT_ACCURACY if accuracy is None else _checks.positive_number("accuracy", accuracy)
    if method not in ("qr", "svd"):
        raise ValueError(f"method: must be 'qr' or 'svd', got {method!r}")
    size_n, size_m = n, m  # the largest least-squares problem, which sets the default rows
    if blocks is not None:
        blocks = check_partition(blocks, n, m)
        check_decoupled("Q", Q, blocks, "states")
        check_decoupled("R", R, blocks, "inputs")
        check_block_gain("K0", K0, blocks)
        size_n, size_m = max(((len(b.states), len(b.inputs)) for b in blocks), key=lambda s: vech_size(s[0]) + s[0] * s[1])
    spec, rms, top_frequency = exploration_spec(exploration, m, noise_scale)
    rate = max(float(np.max(np.abs(eigenvalues), initial=0.0)), top_frequency)
    settings = data_settings(
        size_n, size_m, rate, dt=dt, interval=interval, intervals=intervals, episodes=episodes, noise_scale=noise_scale,
        integrator=integrator,
    )  # fmt: skip
    if rms is not None:
        settings = settings._replace(noise_scale=rms)
    noise = check_measurement_noise(measurement_noise, n, m, n, batch)
    key_x0, key_noise = jax.random.split(key)
    size = math.prod(batch)
    if initial_states is None:
        X0 = jax.random.normal(key_x0, (size, settings.episodes, n), jnp.float64)
    else:
        X0 = _checks.as_float_array("initial_states", initial_states, 2)
        if X0.shape[-2:] != (settings.episodes, n):
            raise ValueError(f"initial_states: must have shape [..., {settings.episodes}, {n}], got {X0.shape}")
        X0 = jnp.asarray(np.broadcast_to(X0, batch + X0.shape[-2:]).reshape(size, settings.episodes, n))
    A_, B_, Q_, R_, K0_ = (jnp.asarray(x.reshape((size,) + x.shape[len(batch) :])) for x in (A, B, Q, R, K0))
    if noise is not None:
        noise = MeasurementNoise(*(jnp.asarray(x.reshape(size, -1)) for x in noise))
    eye = jnp.broadcast_to(jnp.eye(n), (size, n, n))
    data = collect_problems(
        A_, B_, eye, Q_, K0_, X0, jnp.asarray(gamma.reshape(size, 1)), key_noise, settings, exploration=spec,
        noise=noise, blocks=blocks,
    )  # fmt: skip
    options = dict(max_iters=max_iters, tol=tol, accuracy=accuracy, method=method, line_search=bool(line_search))
    if blocks is None:
        result = learn(data, R_, K0_, **options)
    else:
        result = learn_blocks(data, blocks, R_, K0_, **options)
    result = jax.tree.map(lambda x: x[:, 0].reshape(batch + x.shape[2:]), result)
    if return_data:
        return result, jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), data)
    return result
