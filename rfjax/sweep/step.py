"""What one draw computes: the jit-compiled step from a draw index to its :class:`DrawResults`.

Reproducibility. Draw ``d`` depends only on the seed and ``d``: with
``params_key, data_key = sweep_keys(seed)``, its followers are
``rotorcraft.sample_draws(params_key, [d], followers)`` and its data those of
``learn_tracking(<those followers>, gammas, key=jax.random.fold_in(data_key, d))``
(equal to the last bit up to rounding: a batch of other size compiles differently).
Every draw goes through the same compiled step, one draw per device per call, so its
results are bit-identical whichever chunk size, resume, slice or device count computes it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import oracle
from ..blocks import learn_blocks
from ..data import DataSettings
from ..formation import N_REF
from ..learner import learn
from ..rollout import collect_problems
from ..rotorcraft import N_INPUT, N_STATE, matrices, sample_draws
from ..tracking import TRACKING_BLOCKS, random_initial_states
from .config import Shape, SweepConfig

# Leader state ς of the paper scenario (DESIGN §2) that the bias column is evaluated at:
# positions and yaw do not enter (their columns of E vanish when a4 = 0), the leader
# velocity (10, 10, 4) m/s and yaw rate 0 do. bias = ‖E ς‖₂ in metres.
BIAS_LEADER_STATE = np.array([0.0, 0.0, 0.0, 0.0, 10.0, 10.0, 4.0, 0.0])


class DrawResults(NamedTuple):
    """Results of one draw; with a leading draw axis ``[d]`` when batched.

    Shapes without the draw axis: F followers, G discount factors.
    """

    config: jax.Array  # [F] int, index into CONFIG_NAMES
    params: jax.Array  # [F, 18] in PARAM_NAMES order
    gamma_critical: jax.Array  # [F] exact critical discount (inf: Hurwitz up to gamma_max)
    gamma_bound: jax.Array  # [F] the printed bound γ* of eq. (20)
    learned_abscissa: jax.Array  # [F, G] max Re λ(A + B K_f) for the learned gain
    oracle_abscissa: jax.Array  # [F, G] the same for the oracle gain
    gain_rel_error: jax.Array  # [F, G] ‖K_learned - K_oracle‖_F / ‖K_oracle‖_F (K = [K_f, K_s])
    bias: jax.Array  # [F, G] ‖E ς‖₂ of the learned gain (NaN when its loop is unstable)
    oracle_bias: jax.Array  # [F, G] the same for the oracle gain
    iterations: jax.Array  # [F, G] policy-iteration steps
    status: jax.Array  # [F, G] learner Status code
    rank: jax.Array  # [F, G] numerical rank of the Bellman regressor
    cond: jax.Array  # [F, G] condition number of the column-scaled regressor (estimated when clearly full rank)
    error_estimate: jax.Array  # [F, G] the learner's estimate of the relative gain error, from the data


def sweep_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(params_key, data_key)`` of a sweep: draw ``d`` uses ``params_key`` and ``fold_in(data_key, d)``."""
    k_params, k_data = jax.random.split(jax.random.PRNGKey(seed))
    return k_params, k_data


def evaluate_draw(draw, k_params, k_data, gammas, Q, R, dt, noise_scale, tol, gamma_max, *, shape: Shape) -> DrawResults:
    """Everything the sweep records for draw ``draw`` (a traced int): a :class:`DrawResults`.

    ``k_params, k_data`` are the sweep's :func:`sweep_keys`; ``gammas [G]``, ``Q [4, 4]``, ``R [4, 4]``
    and the numbers are traced (a new grid of the same length does not recompile); the
    shapes and caps come from ``shape``. The data collection is that of
    :func:`rfjax.tracking.collect_tracking` with ``key = fold_in(data_key, draw)``.
    """
    F, G, E = shape.followers, gammas.shape[0], shape.episodes
    n = N_STATE + N_REF
    params, cfg = sample_draws(k_params, draw[None], F)
    params = jax.tree.map(lambda x: x[0], params)
    A, B, C = matrices(params)
    system = oracle.tracking_system(A, B, C, Q)
    k_x0, k_noise = jax.random.split(jax.random.fold_in(k_data, draw))
    K0 = jnp.zeros((N_INPUT, n))
    settings = DataSettings(dt, shape.steps_per_interval, shape.intervals, E, noise_scale)
    blocks = TRACKING_BLOCKS if shape.learner == "channels" else None
    data = collect_problems(
        system.A, system.B, system.C, jnp.broadcast_to(Q, (F, 4, 4)), jnp.broadcast_to(K0, (F, N_INPUT, n)),
        random_initial_states(k_x0, (F,), E), jnp.broadcast_to(gammas, (F, G)), k_noise, settings, blocks=blocks,
    )  # fmt: skip
    if blocks is None:
        learned = learn(data, R, K0, max_iters=shape.max_iters, tol=tol)
    else:
        learned = learn_blocks(data, blocks, R, K0, max_iters=shape.max_iters, tol=tol)

    # Per (follower, γ): the model-based oracle and both closed loops.
    Ab, Bb, Cb = A[:, None], B[:, None], C[:, None]
    best = oracle.tracking_lqr(Ab, Bb, Cb, Q, R, gammas[None, :])
    K_f, K_s = learned.K[..., :N_STATE], learned.K[..., N_STATE:]
    learned_abscissa = oracle.closed_loop_abscissa(Ab, Bb, K_f)
    oracle_abscissa = oracle.closed_loop_abscissa(Ab, Bb, best.K_f)
    leader = jnp.asarray(BIAS_LEADER_STATE)

    def bias(K_f, K_s, abscissa):  # no steady state without a stable loop
        value = jnp.linalg.norm(oracle.tracking_bias(Ab, Bb, Cb, K_f, K_s) @ leader, axis=-1)
        return jnp.where(abscissa < 0, value, jnp.nan)

    return DrawResults(
        config=cfg[0].astype(jnp.int32),
        params=params.stack(),
        gamma_critical=oracle.critical_discount(A, B, C, Q, R, gamma_max),
        gamma_bound=oracle.discount_bound(B, C, Q, R),
        learned_abscissa=learned_abscissa,
        oracle_abscissa=oracle_abscissa,
        gain_rel_error=oracle.gain_error(learned.K, best.K),
        bias=bias(K_f, K_s, learned_abscissa),
        oracle_bias=bias(best.K_f, best.K_s, oracle_abscissa),
        iterations=learned.stats.iterations,
        status=learned.status,
        rank=learned.stats.rank,
        cond=learned.stats.cond,
        error_estimate=learned.stats.error_estimate,
    )


@functools.cache
def step_function(shape: Shape, devices: tuple):
    """Jitted ``f(draws [k], k_params, k_data, gammas, Q, R, dt, noise_scale, tol, gamma_max) -> DrawResults [k]``.

    One call computes one draw per device: ``k = len(devices)``, and the draw axis is
    sharded over them. The shape is fixed, so no chunk size, resume or padding ever
    recompiles it, and every draw goes through the same compiled code. On each device a
    ``lax.map`` runs its draw, so decompositions are never batched across draws
    (DESIGN §6). Returns ``(f, mesh)``.
    """
    mesh = Mesh(np.asarray(devices), ("draws",))
    one = functools.partial(evaluate_draw, shape=shape)

    def local(draws, *shared):
        return jax.lax.map(lambda d: one(d, *shared), draws)

    sharded = jax.shard_map(local, mesh=mesh, in_specs=(P("draws"),) + (P(),) * 9, out_specs=P("draws"), check_vma=False)
    return jax.jit(sharded), mesh


@functools.cache
def _compiled_step(shape: Shape, devices: tuple, n_gammas: int):
    """The compiled step and the sharding of its draw argument (compiled once per process)."""
    fn, mesh = step_function(shape, devices)
    sharding = NamedSharding(mesh, P("draws"))
    example = _shared_arguments(SweepConfig(gammas=(1.0,) * n_gammas))  # only shapes and dtypes matter
    return fn.lower(jax.device_put(np.zeros(len(devices), np.int64), sharding), *example).compile(), sharding


def _shared_arguments(config: SweepConfig):
    eye = np.eye(4)
    return (
        *sweep_keys(config.seed),
        jnp.asarray(config.gammas, jnp.float64),
        jnp.asarray(config.q_weight * eye),
        jnp.asarray(config.r_weight * eye),
        *(jnp.asarray(x, jnp.float64) for x in (config.dt, config.noise_scale, config.tol, config.gamma_max)),
    )
