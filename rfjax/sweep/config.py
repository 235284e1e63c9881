"""The configuration of a sweep: everything that determines its results, and its fingerprint."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import NamedTuple

from .._defaults import GAMMA_MAX
from ..integrators import INTEGRATORS
from ..learner import DEFAULT_MAX_ITERS, DEFAULT_TOL
from ..tracking import DISCOUNT_DATA, PAPER_Q, PAPER_R, STRUCTURES, TRACKING_SETTINGS, default_settings, problem_sizes

LEARNER_EPISODES = {structure: default_settings(structure).episodes for structure in STRUCTURES}


def log_spaced(start: float, stop: float, count: int) -> tuple[float, ...]:
    """``count`` discount factors from ``start`` to ``stop`` in geometric progression, start·ratio^k."""
    if count == 1:
        return (start,)
    ratio = (stop / start) ** (1.0 / (count - 1))
    return tuple(start * ratio**k for k in range(count))


# log_spaced(start, stop, count): straddles γ_c of the slow-attitude followers (4.5 to 16)
DEFAULT_GAMMA_GRID = (1.0, 32.0, 8)
DEFAULT_GAMMAS = log_spaced(*DEFAULT_GAMMA_GRID)


class Shape(NamedTuple):
    """The static part of a configuration: what the compiled step depends on besides len(gammas)."""

    followers: int
    steps_per_interval: int
    intervals: int
    episodes: int
    max_iters: int
    learner: str = "channels"  # "channels" (four decoupled channels) or "full" (the 290-unknown problem)
    regulator: bool = False  # learn each follower's output regulator too (its own data, rfjax.regulator)
    discount_data: str = "rediscounted"  # every γ from the data at the smallest γ, or "recorded" at each
    integrator: str = TRACKING_SETTINGS.integrator  # the one-step method of the data (rfjax.integrators)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Everything that determines the results; its :meth:`fingerprint` guards resume and merge."""

    draws: int = 2000
    followers: int = 5
    gammas: tuple[float, ...] = DEFAULT_GAMMAS
    seed: int = 0
    q_weight: float = float(PAPER_Q[0, 0])  # Q = q_weight · I4 (the paper's 100 I)
    r_weight: float = float(PAPER_R[0, 0])  # R = r_weight · I4 (the paper's I)
    dt: float = TRACKING_SETTINGS.dt
    steps_per_interval: int = TRACKING_SETTINGS.steps_per_interval
    intervals: int = TRACKING_SETTINGS.intervals
    episodes: int | None = None  # None: the learner's default (LEARNER_EPISODES)
    noise_scale: float = TRACKING_SETTINGS.noise_scale
    max_iters: int = DEFAULT_MAX_ITERS
    tol: float = DEFAULT_TOL
    gamma_max: float = GAMMA_MAX  # γ_c = inf means Hurwitz up to this γ
    learner: str = "channels"  # structure of the learner: see rfjax.tracking.learn_tracking
    regulator: bool = False  # also learn each follower's output regulator from its own data (costly)
    discount_data: str = "rediscounted"  # see rfjax.tracking.learn_tracking
    integrator: str = TRACKING_SETTINGS.integrator  # the one-step method that flies the data: rfjax.integrators

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"--integrator: must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if self.discount_data not in DISCOUNT_DATA:
            raise ValueError(f"--discount-data: must be one of {', '.join(DISCOUNT_DATA)}, got {self.discount_data!r}")
        if self.learner not in STRUCTURES:
            raise ValueError(f"--learner: must be one of {', '.join(STRUCTURES)}, got {self.learner!r}")
        if not isinstance(self.regulator, bool):
            raise ValueError(f"--regulator: must be true or false, got {self.regulator!r}")
        if self.episodes is None:  # resolved here, so that the fingerprint holds the number used
            object.__setattr__(self, "episodes", LEARNER_EPISODES[self.learner])
        rows, need = self.episodes * self.intervals, max(problem_sizes(self.learner))  # rows the largest problem needs
        if rows < need:
            raise ValueError(
                f"--episodes: {self.episodes} episodes of {self.intervals} intervals give {rows} rows for the {need} "
                f"unknowns of the {self.learner} learner's largest problem; use at least {-(-need // self.intervals)}"
            )

    @property
    def shape(self) -> Shape:
        return Shape(
            self.followers, self.steps_per_interval, self.intervals, self.episodes, self.max_iters, self.learner,
            self.regulator, self.discount_data, self.integrator,
        )  # fmt: skip

    def as_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["gammas"] = [float(g) for g in self.gammas]
        return out

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of the configuration (floats by their exact repr)."""
        text = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]
