"""Learning the rotorcraft followers' output regulators (eqs. 8-9) from their own data (DESIGN §7).

The front door of :mod:`rfjax.regulator`, as :mod:`rfjax.tracking` is the learner's: it
plays the simulator (which knows the model and uses it only to fly the episodes) and
then hands the data, with the known output maps C and C_s, to the model-free learner.
Each episode of the augmented system z = [x; ς] is recorded at two discount factors from
the same trajectory: γ_start > 0 (to learn a stabilising start from K = 0) and 0.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import _checks
from .data import BellmanData, DataSettings
from .formation import leader_matrices
from .learner import DEFAULT_ACCURACY, DEFAULT_MAX_ITERS, DEFAULT_TOL
from .regulator import RegulatorResult, learn_regulator
from .rotorcraft import RotorcraftParams, matrices
from .tracking import PAPER_Q, PAPER_R, TRACKING_SETTINGS, collect_tracking

GAMMA_START = 1.0  # [1/s] the start's discount: below every follower's γ_c (≥ 4.55 in the default study)
# The tracking learner's data settings (30 episodes of 13 intervals of 0.1 s, the sixth-order Gauss method
# in steps of 20 ms). The Sylvester fits amplify the data's integration error: with RK4 they needed steps of
# 1.25 ms (at 5 ms Π was off by up to 6e-5); with the Gauss method Π's error is 4e-8 at most (docs/integrators.md).
REGULATOR_SETTINGS = TRACKING_SETTINGS


def collect_regulator(
    params: RotorcraftParams,
    Q,
    *,
    key,
    gamma_start=GAMMA_START,
    settings: DataSettings = REGULATOR_SETTINGS,
    initial_states=None,
    exploration=None,
    measurement_noise=None,
) -> BellmanData:
    """Fly every follower of ``params`` (batch ``[...]``) and record eq. (28)'s data at γ = [γ_start, 0].

    :func:`rfjax.tracking.collect_tracking` of the whole 20-state problem (behaviour policy
    u = ν, random x(0) and ς(0) per episode). Returns BellmanData of z = [x; ς] with batch
    ``[...]`` and G = 2.
    """
    gamma_start = _checks.positive_number("gamma_start", gamma_start, allow_none=False)
    return collect_tracking(
        params, Q, [gamma_start, 0.0], key=key, settings=settings, initial_states=initial_states,
        exploration=exploration, measurement_noise=measurement_noise, structure="full",
    )  # fmt: skip


def learn_output_regulator(
    params: RotorcraftParams,
    *,
    key,
    Q=PAPER_Q,
    R=PAPER_R,
    gamma_start=GAMMA_START,
    settings: DataSettings = REGULATOR_SETTINGS,
    K0=None,
    initial_states=None,
    exploration=None,
    measurement_noise=None,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol=DEFAULT_TOL,
    accuracy=DEFAULT_ACCURACY,
) -> tuple[RegulatorResult, BellmanData]:
    """Every follower's learned regulator: K_f [4, 12], Π [12, 8], Γ [4, 8] and the law (9) as ``result.K [4, 20]``.

    ``params`` has batch ``[...]``, and so has the result. ``K0 [..., 4, 12]``: a
    stabilising start (e.g. the K_f part of a gain learned by
    :func:`rfjax.tracking.learn_tracking`); by default it is learned from the same data
    at ``gamma_start``. Returns the result and the data it was learned from.
    """
    R = _checks.as_float_array("R", R, 2)
    _checks.square("R", R, 4)
    _checks.positive_semidefinite("R", R, strict=True)
    data = collect_regulator(
        params, Q, key=key, gamma_start=gamma_start, settings=settings, initial_states=initial_states,
        exploration=exploration, measurement_noise=measurement_noise,
    )  # fmt: skip
    C = matrices(params)[2]
    C_s = leader_matrices(jnp.float64)[1]
    result = learn_regulator(
        data, C, C_s, jnp.asarray(Q), jnp.asarray(R), K0, max_iters=max_iters, tol=tol, accuracy=accuracy
    )
    return result, data
