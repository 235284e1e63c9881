"""Learning the rotorcraft followers' tracking gains K_fs = [K_f, K_s] (eqs. 11-16, Algorithm 1).

Each follower flies its augmented system X = [x; ς] (eq. 14) under a behaviour policy
plus exploration; the data of eq. (28) are recorded from X, u and the output error
e = y - y_r, and the learner turns them into a gain, for every discount factor of a grid
from the same trajectory.

Excitation (DESIGN §4). A single leader trajectory excites few directions of ς, so the
ς-part of the gain is not identifiable from one flight. The default here is several
short episodes, each from its own random follower state and reference state ς(0).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, channels
from ._vech import vech_size
from .blocks import check_block_gain, check_decoupled, learn_blocks
from .data import BellmanData, Block, DataSettings, rediscount
from .formation import N_REF
from .learner import DEFAULT_ACCURACY, DEFAULT_MAX_ITERS, DEFAULT_TOL, LearnResult, learn
from .lqr import check_measurement_noise, exploration_spec
from .oracle import tracking_system
from .rollout import collect_problems
from .rotorcraft import N_INPUT, N_STATE, RotorcraftParams, matrices, validate

# 30 episodes of 13 intervals of 0.1 s: 390 rows for 290 unknowns. Each interval in 5 steps of 20 ms of the
# sixth-order Gauss method (rfjax.integrators): gain errors against the oracle of about 1e-12 at γ = 0.1 and
# 3e-10 at γ = 8, where 20 RK4 steps of 5 ms left 8e-9 and 2e-8 (docs/integrators.md), in a third of the time.
TRACKING_SETTINGS = DataSettings(
    dt=0.02, steps_per_interval=5, intervals=13, episodes=30, noise_scale=1.0, integrator="gauss3"
)
# The channel learner: 4 such episodes, 52 rows for the 27 unknowns of a lateral channel (14 for z and ψ). With
# 3 (39 rows) every gain is fixed, but 10-70x less accurately at γ ≤ 3 s⁻¹, and at γ = 32 s⁻¹ 48 of 150 random
# followers were ill-conditioned, against 4 with 4 episodes (docs/channels.md).
CHANNEL_SETTINGS = TRACKING_SETTINGS._replace(episodes=4)
PAPER_Q = 100.0 * np.eye(4)
PAPER_R = np.eye(4)
STRUCTURES = ("channels", "full")
# How every γ's data are had: weighted at that γ (the paper), or rediscounted from the smallest (DESIGN §8).
DISCOUNT_DATA = ("recorded", "rediscounted")


def recorded_discounts(gammas, discount_data: str):
    """The discounts a flight's data are recorded at for learning ``gammas``: all of them, or the smallest."""
    return gammas if discount_data == "recorded" else jnp.min(jnp.asarray(gammas), keepdims=True)


def at_every_discount(data, gammas, discount_data: str):
    """The data recorded at :func:`recorded_discounts`, at every γ of ``gammas`` (one BellmanData or one per block)."""
    if discount_data == "recorded":
        return data
    return rediscount(data, gammas) if isinstance(data, BellmanData) else tuple(rediscount(d, gammas) for d in data)


def _structure(structure: str) -> str:
    if structure not in STRUCTURES:
        raise ValueError(
            f"structure: must be one of {STRUCTURES} (the four channels, or the paper's whole 20-state problem), "
            f"got {structure!r}"
        )
    return structure


def _gammas(gammas, allow_zero: bool):
    """A 1-D grid of discount factors: > 0 to learn a tracker (at γ = 0 the leader's part of D is unbounded), ≥ 0
    to record data."""
    gammas = _checks.as_float_array("gammas", gammas, 1)
    if gammas.ndim != 1 or np.any(gammas < 0) or (not allow_zero and np.any(gammas == 0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"gammas: must be a 1-D list of discount factors {bound}, got {gammas}")
    return gammas


def _channel_blocks() -> tuple[Block, ...]:
    """The four channels of X = [x; ς]: channel j (x, y, z, ψ) has its plant states, the reference's
    position and rate of axis j (ς_j and ς_{j+4}), input j and output error j."""
    blocks = []
    for first, end, j in channels.LATERAL + channels.SECOND_ORDER:
        blocks.append(Block(tuple(range(first, end)) + (N_STATE + j, N_STATE + 4 + j), (j,), (j,)))
    return tuple(blocks)


TRACKING_BLOCKS = _channel_blocks()


def default_settings(structure: str) -> DataSettings:
    """The data each learner needs by default: :data:`CHANNEL_SETTINGS` or :data:`TRACKING_SETTINGS`."""
    return {"channels": CHANNEL_SETTINGS, "full": TRACKING_SETTINGS}[_structure(structure)]


def problem_sizes(structure: str) -> tuple[int, ...]:
    """Unknowns n(n+1)/2 + m n of each least-squares problem of a follower: (27, 27, 14, 14) or (290,)."""
    shapes = [(len(b.states), len(b.inputs)) for b in TRACKING_BLOCKS] if _structure(structure) == "channels" else [
        (N_STATE + N_REF, N_INPUT)]  # fmt: skip
    return tuple(vech_size(n) + m * n for n, m in shapes)


def random_initial_states(key, batch: tuple[int, ...], episodes: int, state_scale=1.0, reference_scale=1.0):
    """Initial augmented states ``[*batch, episodes, 20]``: x(0) and ς(0) standard normal, scaled."""
    scale = jnp.concatenate([jnp.full(N_STATE, state_scale), jnp.full(N_REF, reference_scale)])
    return scale * jax.random.normal(key, batch + (episodes, N_STATE + N_REF), jnp.float64)


def collect_tracking(
    params: RotorcraftParams,
    Q,
    gammas,
    *,
    key,
    settings=None,
    K0=None,
    initial_states=None,
    exploration=None,
    measurement_noise=None,
    structure: str = "channels",
):
    """Simulate every follower of ``params`` (batch ``[...]``) and record eq. (28)'s data.

    ``Q [4, 4]`` weighs the output error, ``gammas [G]`` (≥ 0) are the discount factors that
    share the trajectory. Follower ``i`` of the flattened batch draws its exploration
    from ``fold_in(key, i)``. ``exploration`` and ``measurement_noise`` as for
    :func:`rfjax.learn_lqr` (an exploration amplitude overrides ``settings.noise_scale``).
    ``structure="channels"`` records each channel's data from its own signals
    (:data:`TRACKING_BLOCKS`; ``Q`` and ``K0`` must not couple channels), each channel flown
    as its own plant (the model does not couple them: ``rollout.collect``'s ``decoupled``),
    and returns a tuple of four BellmanData (x, y, z, ψ); ``"full"`` returns one BellmanData of the 20-state
    problem. Either has batch ``[...]``. ``settings`` defaults to :data:`CHANNEL_SETTINGS`
    or :data:`TRACKING_SETTINGS`.
    """
    _checks.require_x64()
    validate(params)
    structure = _structure(structure)
    gammas = _gammas(gammas, allow_zero=True)
    Q = _checks.as_float_array("Q", Q, 2)
    _checks.square("Q", Q, 4)
    _checks.positive_semidefinite("Q", Q, strict=False)
    n = N_STATE + N_REF
    K0 = np.zeros((N_INPUT, n)) if K0 is None else _checks.as_float_array("K0", K0, 2)
    if K0.shape[-2:] != (N_INPUT, n):
        raise ValueError(f"K0: must have shape [..., {N_INPUT}, {n}] (the gain [K_f, K_s]), got {K0.shape}")
    blocks = None
    if structure == "channels":
        blocks = TRACKING_BLOCKS
        check_decoupled("Q", Q, blocks, "outputs")
        check_block_gain("K0", K0, blocks)
    if settings is None:
        settings = default_settings(structure)
    spec, rms, _ = exploration_spec(exploration, N_INPUT, None)
    if rms is not None:
        settings = settings._replace(noise_scale=rms)
    noise = check_measurement_noise(measurement_noise, n, N_INPUT, 4)
    if initial_states is not None:
        initial_states = jnp.broadcast_to(jnp.asarray(initial_states), tuple(params.batch_shape) + (settings.episodes, n))
    return _simulate(
        params, jnp.asarray(Q), jnp.asarray(K0), initial_states, jnp.asarray(gammas), key, noise, settings=settings,
        exploration=spec, blocks=blocks,
    )  # fmt: skip


@partial(jax.jit, static_argnames=("settings", "exploration", "blocks"))
def _simulate(params, Q, K0, initial_states, gammas, key, noise, *, settings, exploration, blocks):
    """The array part of :func:`collect_tracking`, one compiled program (eager, its few dozen small
    operations cost about as much as the simulation of the channels' data)."""
    n = N_STATE + N_REF
    batch = tuple(params.batch_shape)
    size = int(np.prod(batch, dtype=int))
    A, B, C = matrices(params)
    system = tracking_system(A, B, C, Q)
    k_x0, k_noise = jax.random.split(key)
    X0 = random_initial_states(k_x0, batch, settings.episodes) if initial_states is None else initial_states

    def flat(x, tail):
        return jnp.broadcast_to(x, batch + tail).reshape((size,) + tail)

    data = collect_problems(
        flat(system.A, (n, n)), flat(system.B, (n, N_INPUT)), flat(system.C, (4, n)), flat(Q, (4, 4)),
        flat(K0, (N_INPUT, n)), flat(X0, (settings.episodes, n)), jnp.broadcast_to(gammas, (size, gammas.size)),
        k_noise, settings, exploration=exploration, noise=noise, blocks=blocks, decoupled=blocks is not None,
    )  # fmt: skip  # the model (eqs. 1-5 and the leader by axis) does not couple the channels
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), data)


def learn_tracking(
    params: RotorcraftParams,
    gammas,
    *,
    key,
    Q=PAPER_Q,
    R=PAPER_R,
    settings: DataSettings | None = None,
    K0=None,
    initial_states=None,
    exploration=None,
    measurement_noise=None,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol=DEFAULT_TOL,
    accuracy=DEFAULT_ACCURACY,
    method: str = "qr",
    keep_history: bool = False,
    structure: str = "channels",
    discount_data: str = "recorded",
    line_search: bool = False,
) -> tuple[LearnResult, BellmanData | tuple[BellmanData, ...]]:
    """Learn every follower's gain K_fs [4, 20] for every γ, model-free.

    ``params`` has batch ``[...]``; the result has batch ``[..., G]``. ``K0`` (default
    zero, admissible for γ > 0 since every rotorcraft channel is at worst marginally
    stable) is the behaviour policy and the first policy evaluated. ``exploration``
    (``None``, a :class:`~rfjax.data.Sinusoids` or a signal ``nu(t) -> [4]``) and
    ``measurement_noise`` (a :class:`~rfjax.data.MeasurementNoise` on X [20], u [4], e [4])
    as for :func:`rfjax.learn_lqr`.

    ``structure="channels"`` (default) learns each follower as its four decoupled channels
    (x, y, z, ψ: 27 + 27 + 14 + 14 unknowns, :func:`rfjax.blocks.learn_blocks`), knowing
    which input drives which output and which reference axis belongs to it and nothing
    else; ``Q``, ``R`` and ``K0`` must not couple channels (diagonal weights). The result's
    ``blocks`` holds each channel's own result (status, rank, cond per channel).
    ``"full"`` is the paper's own formulation, one 290-unknown problem per follower.

    ``discount_data="recorded"`` learns each γ from the flight's data weighted at that γ
    (eq. 28 as the paper records it); ``"rediscounted"`` records the flight's data at the
    smallest γ only and turns them into every other γ's, exactly and from the data alone
    (:func:`rfjax.rediscount`): rows of the same Bellman equations, better conditioned at
    large γ (DESIGN §8). ``line_search``: Newton steps with exact line search instead of the
    paper's plain policy-iteration steps (:func:`rfjax.learner.learn`). Returns the result and
    the data it was learned from (a tuple of four BellmanData for the channels).
    """
    structure = _structure(structure)
    gammas = _gammas(gammas, allow_zero=False)
    if discount_data not in DISCOUNT_DATA:
        raise ValueError(f"discount_data: must be one of {', '.join(DISCOUNT_DATA)}, got {discount_data!r}")
    R = _checks.as_float_array("R", R, 2)
    _checks.square("R", R, 4)
    _checks.positive_semidefinite("R", R, strict=True)
    if structure == "channels":
        check_decoupled("R", R, TRACKING_BLOCKS, "inputs")
    data = collect_tracking(
        params, Q, recorded_discounts(gammas, discount_data), key=key, settings=settings, K0=K0,
        initial_states=initial_states, exploration=exploration, measurement_noise=measurement_noise, structure=structure,
    )  # fmt: skip
    data = at_every_discount(data, gammas, discount_data)
    K0 = jnp.zeros((N_INPUT, N_STATE + N_REF)) if K0 is None else jnp.asarray(K0)
    options = dict(max_iters=max_iters, tol=tol, accuracy=accuracy, method=method, keep_history=keep_history,
                   line_search=bool(line_search))  # fmt: skip
    if structure == "channels":
        return learn_blocks(data, TRACKING_BLOCKS, jnp.asarray(R), K0, **options), data
    return learn(data, jnp.asarray(R), K0, **options), data
