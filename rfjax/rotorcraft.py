"""The follower: a rotorcraft as four decoupled linear channels (paper eqs. 1-5).

State, input and output of one follower (DESIGN §1)::

    x = [θ, θ̇, p_x, ṗ_x,  φ, φ̇, p_y, ṗ_y,  p_z, ṗ_z,  ψ, ψ̇]    (12)
    u = [u_x, u_y, u_z, u_ψ]                                     (4)
    y = [p_x, p_y, p_z, ψ]                                       (4)

The paper prints C_x = C_y = [0 0 0 1] and C_z = C_ψ = [0 1], which select velocities;
a position formation needs positions, so here C_x = C_y = [0 0 1 0], C_z = C_ψ = [1 0].
Its eqs. (3) and (4) swap "height" and "yaw"; the block order is x, y, z, ψ.

The paper gives no numbers. The nominal values below describe an attitude-stabilised
airframe: the inner loop makes θ̈ = a1 θ + a2 θ̇ + b u a damped oscillator of natural
frequency ω = sqrt(-a1) and damping ζ = -a2 / (2ω), with b = ω² (unit steady-state gain
from the attitude command); a3x = +g and a3y = -g (tilt accelerates the airframe),
a4 = 0 (no position stiffness), a5 < 0 (drag per unit mass). A payload fraction ℓ scales
inertia and mass by (1 + ℓ), so every a1, a2, a5, b (and the height and yaw rates) is
divided by (1 + ℓ). Configurations differ mostly in the attitude bandwidth: a single
rotor helicopter is slow, multirotors are faster.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

GRAVITY = 9.81

PARAM_NAMES = (
    "a1x", "a2x", "bx", "a3x", "a4x", "a5x",
    "a1y", "a2y", "by", "a3y", "a4y", "a5y",
    "a1z", "a2z", "bz",
    "a1psi", "a2psi", "bpsi",
)  # fmt: skip

STATE_NAMES = (
    "theta", "theta_dot", "p_x", "v_x",
    "phi", "phi_dot", "p_y", "v_y",
    "p_z", "v_z", "psi", "psi_dot",
)  # fmt: skip
N_STATE, N_INPUT, N_OUTPUT = 12, 4, 4

# Physical box of every parameter, [low, high]. Strict signs (b > 0, a2 < 0, a5 < 0)
# are enforced on top of the box. Wide enough for any configuration and payload below.
PARAM_RANGES = {
    "a1x": (-400.0, 0.0), "a2x": (-60.0, 0.0), "bx": (0.0, 500.0),
    "a3x": (5.0, 15.0), "a4x": (-0.5, 0.0), "a5x": (-5.0, 0.0),
    "a1y": (-400.0, 0.0), "a2y": (-60.0, 0.0), "by": (0.0, 500.0),
    "a3y": (-15.0, -5.0), "a4y": (-0.5, 0.0), "a5y": (-5.0, 0.0),
    "a1z": (-5.0, 0.0), "a2z": (-10.0, 0.0), "bz": (0.0, 100.0),
    "a1psi": (-100.0, 0.0), "a2psi": (-40.0, 0.0), "bpsi": (0.0, 200.0),
}  # fmt: skip
STRICTLY_POSITIVE = ("bx", "by", "bz", "bpsi")
STRICTLY_NEGATIVE = ("a2x", "a2y", "a5x", "a5y", "a2z", "a2psi")


class RotorcraftParams(NamedTuple):
    """The 18 parameters of one follower, or of many with common leading batch axes.

    A pytree: ``jax.vmap`` and ``jax.tree.map`` work on it directly. Every field has
    shape ``[...]`` (the same for all fields).
    """

    a1x: jax.Array
    a2x: jax.Array
    bx: jax.Array
    a3x: jax.Array
    a4x: jax.Array
    a5x: jax.Array
    a1y: jax.Array
    a2y: jax.Array
    by: jax.Array
    a3y: jax.Array
    a4y: jax.Array
    a5y: jax.Array
    a1z: jax.Array
    a2z: jax.Array
    bz: jax.Array
    a1psi: jax.Array
    a2psi: jax.Array
    bpsi: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return jnp.shape(self.a1x)

    def stack(self) -> jax.Array:
        """All parameters as one array, shape ``[..., 18]`` in PARAM_NAMES order."""
        return jnp.stack([jnp.asarray(v) for v in self], axis=-1)

    @classmethod
    def from_array(cls, values) -> RotorcraftParams:
        """Inverse of :meth:`stack`: ``values`` has shape ``[..., 18]``."""
        values = jnp.asarray(values)
        if values.shape[-1:] != (len(PARAM_NAMES),):
            raise ValueError(
                f"RotorcraftParams.from_array: last axis must have length {len(PARAM_NAMES)}"
                f" (one per parameter {PARAM_NAMES}), got shape {values.shape}"
            )
        return cls(*(values[..., i] for i in range(len(PARAM_NAMES))))


# Nominal airframes: attitude natural frequency ω [rad/s] and damping ζ for pitch (x) and
# roll (y), translational drag a5 [1/s], height (a1z, a2z, bz) and yaw (a1ψ, a2ψ, bψ).
CONFIGURATIONS = {
    "helicopter": dict(omega=(3.2, 3.6), zeta=(0.60, 0.60), drag=-0.30, height=(0.0, -0.8, 5.0), yaw=(-4.0, -3.0, 4.0)),
    "quadrotor": dict(omega=(7.5, 8.0), zeta=(0.70, 0.70), drag=-0.50, height=(0.0, -1.0, 8.0), yaw=(-2.0, -2.5, 3.0)),
    "hexacopter": dict(omega=(6.5, 7.0), zeta=(0.75, 0.75), drag=-0.40, height=(0.0, -1.2, 10.0), yaw=(-3.0, -3.0, 5.0)),
    "octocopter": dict(omega=(5.5, 6.0), zeta=(0.80, 0.80), drag=-0.35, height=(0.0, -1.5, 12.0), yaw=(-4.0, -3.5, 6.0)),
}  # fmt: skip
CONFIG_NAMES = tuple(CONFIGURATIONS)

# The paper's five followers: four configurations and a quadrotor carrying a payload of
# half its own mass (the heterogeneity the paper attributes to "different loads").
PAPER_FLEET = (
    ("helicopter", 0.0),
    ("quadrotor", 0.0),
    ("hexacopter", 0.0),
    ("octocopter", 0.0),
    ("quadrotor", 0.5),
)


def nominal(config: str, payload: float = 0.0) -> RotorcraftParams:
    """Nominal parameters of one configuration carrying ``payload`` (fraction of its mass)."""
    if config not in CONFIGURATIONS:
        raise ValueError(f"config: unknown configuration {config!r}; choose one of {CONFIG_NAMES}")
    if not 0.0 <= payload <= 1.0:
        raise ValueError(f"payload: must lie in [0, 1] (fraction of the airframe's mass), got {payload}")
    return _nominal_array(CONFIG_NAMES.index(config), payload)


def _nominal_array(config_index, payload) -> RotorcraftParams:
    """Nominal parameters for traced ``config_index`` and ``payload`` (any equal shapes)."""
    table = np.array([_nominal_row(c) for c in CONFIG_NAMES])  # [4, 18]
    row = jnp.asarray(table)[config_index]  # [..., 18]
    load = 1.0 + jnp.asarray(payload)[..., None]
    # Gravity coupling (a3) and position stiffness (a4) do not depend on the payload.
    scaled = jnp.asarray([name[:2] not in ("a3", "a4") for name in PARAM_NAMES])
    return RotorcraftParams.from_array(jnp.where(scaled, row / load, row))


def _nominal_row(config: str) -> list[float]:
    c = CONFIGURATIONS[config]
    row = []
    for axis, sign in ((0, 1.0), (1, -1.0)):
        w, z = c["omega"][axis], c["zeta"][axis]
        row += [-(w**2), -2.0 * z * w, w**2, sign * GRAVITY, 0.0, c["drag"]]
    return row + list(c["height"]) + list(c["yaw"])


def paper_followers() -> RotorcraftParams:
    """The five heterogeneous followers of the paper's scenario, batch shape ``[5]``.

    Helicopter, quadrotor, hexacopter, octocopter, and a quadrotor with a payload of
    half its mass (see PAPER_FLEET).
    """
    rows = [nominal(cfg, load).stack() for cfg, load in PAPER_FLEET]
    return RotorcraftParams.from_array(jnp.stack(rows))


# Random draws (`sample`): a configuration uniformly, a payload ℓ ~ U[0, MAX_PAYLOAD],
# then every parameter scaled by exp(σ ε), ε ~ N(0, 1), keeping its sign; a4 is drawn
# uniformly in [A4_LOW, 0] (weak or no position stiffness); the result is clipped into
# PARAM_RANGES. σ is 0.15 for the airframe terms and 0.02 for the gravity coupling.
MAX_PAYLOAD = 0.6
PERTURBATION_SIGMA = 0.15
GRAVITY_SIGMA = 0.02
A4_LOW = -0.05


def sample(key: jax.Array, n_draws: int, n_followers: int = 5) -> RotorcraftParams:
    """Random heterogeneous formations, batch shape ``[n_draws, n_followers]``.

    Draw ``d`` depends only on ``jax.random.fold_in(key, d)``, so any slice of draws can
    be regenerated on its own (chunked and distributed sweeps rely on this); see
    :func:`sample_draws` for the configuration of each follower.
    """
    if int(n_draws) < 1 or int(n_followers) < 1:
        raise ValueError(f"sample: n_draws and n_followers must be >= 1, got {n_draws}, {n_followers}")
    return sample_draws(key, jnp.arange(int(n_draws)), int(n_followers))[0]


def sample_draws(key: jax.Array, draw_index: jax.Array, n_followers: int = 5):
    """Formations for the given draw indices ``[d]``: ``(params [d, f], config_index [d, f])``.

    ``config_index`` indexes CONFIG_NAMES. Same draws as :func:`sample` for the same key.
    """
    return jax.vmap(lambda i: _sample_one(jax.random.fold_in(key, i), n_followers))(draw_index)


def _sample_one(key, n_followers):
    k_cfg, k_load, k_eps, k_a4 = jax.random.split(key, 4)
    shape = (n_followers,)
    config = jax.random.randint(k_cfg, shape, 0, len(CONFIG_NAMES))
    payload = jax.random.uniform(k_load, shape, minval=0.0, maxval=MAX_PAYLOAD)
    base = _nominal_array(config, payload).stack()
    sigma = jnp.asarray([GRAVITY_SIGMA if n.startswith("a3") else PERTURBATION_SIGMA for n in PARAM_NAMES])
    eps = jax.random.normal(k_eps, shape + (len(PARAM_NAMES),), dtype=base.dtype)
    values = base * jnp.exp(sigma * eps)
    a4 = jax.random.uniform(k_a4, shape + (2,), minval=A4_LOW, maxval=0.0, dtype=base.dtype)
    values = values.at[..., PARAM_NAMES.index("a4x")].set(a4[..., 0])
    values = values.at[..., PARAM_NAMES.index("a4y")].set(a4[..., 1])
    low = jnp.asarray([PARAM_RANGES[n][0] for n in PARAM_NAMES])
    high = jnp.asarray([PARAM_RANGES[n][1] for n in PARAM_NAMES])
    return RotorcraftParams.from_array(jnp.clip(values, low, high)), config


def validate(params: RotorcraftParams) -> None:
    """Raise ValueError naming the first parameter that is non-finite or out of range."""
    for name, value in zip(PARAM_NAMES, params):
        v = np.asarray(value, dtype=float)
        low, high = PARAM_RANGES[name]
        if not np.all(np.isfinite(v)):
            raise ValueError(f"rotorcraft parameter {name}: non-finite value {v[~np.isfinite(v)].ravel()[:3]}")
        bad = (v < low) | (v > high)
        if name in STRICTLY_POSITIVE:
            bad |= v <= 0
        if name in STRICTLY_NEGATIVE:
            bad |= v >= 0
        if np.any(bad):
            sign = " and > 0" if name in STRICTLY_POSITIVE else " and < 0" if name in STRICTLY_NEGATIVE else ""
            raise ValueError(
                f"rotorcraft parameter {name}: {v[bad].ravel()[:3]} outside its physical range "
                f"[{low}, {high}]{sign}; see rfjax.rotorcraft.PARAM_RANGES"
            )


def matrices(params: RotorcraftParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """State-space matrices of eq. (5): ``A [..., 12, 12]``, ``B [..., 12, 4]``, ``C [..., 4, 12]``."""
    p = jax.tree.map(jnp.asarray, params)
    batch = jnp.shape(p.a1x)
    zero, one = jnp.zeros(batch), jnp.ones(batch)

    def lateral(a1, a2, a3, a4, a5):  # [θ, θ̇, p, ṗ] block of eqs. (1)-(2)
        return jnp.stack(
            [
                jnp.stack([zero, one, zero, zero], -1),
                jnp.stack([a1, a2, zero, zero], -1),
                jnp.stack([zero, zero, zero, one], -1),
                jnp.stack([a3, zero, a4, a5], -1),
            ],
            -2,
        )

    def second_order(a1, a2):  # [q, q̇] block of eqs. (3)-(4)
        return jnp.stack([jnp.stack([zero, one], -1), jnp.stack([a1, a2], -1)], -2)

    blocks = [
        lateral(p.a1x, p.a2x, p.a3x, p.a4x, p.a5x),
        lateral(p.a1y, p.a2y, p.a3y, p.a4y, p.a5y),
        second_order(p.a1z, p.a2z),
        second_order(p.a1psi, p.a2psi),
    ]
    A = jnp.zeros(batch + (N_STATE, N_STATE))
    offset = 0
    for block in blocks:
        size = block.shape[-1]
        A = A.at[..., offset : offset + size, offset : offset + size].set(block)
        offset += size
    # Rows where each input enters (θ̇, φ̇, ṗ_z, ψ̇) and columns each output reads (p_x, p_y, p_z, ψ).
    input_rows, output_cols = (1, 5, 9, 11), (2, 6, 8, 10)
    B = jnp.zeros(batch + (N_STATE, N_INPUT))
    for j, (row, gain) in enumerate(zip(input_rows, (p.bx, p.by, p.bz, p.bpsi))):
        B = B.at[..., row, j].set(gain)
    C = jnp.zeros((N_OUTPUT, N_STATE)).at[jnp.arange(N_OUTPUT), jnp.array(output_cols)].set(1.0)
    C = jnp.broadcast_to(C, batch + C.shape)
    return A, B, C
