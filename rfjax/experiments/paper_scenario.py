"""The scenario of the paper's formation experiment: its setup, its controllers and its metrics.

:func:`make_scenario` sets up the leader, the five followers, the graph and the formation
(DESIGN §2); :func:`compute` finds the oracle's gains, learns each follower's gain in both
modes and its output regulator (DESIGN §7), certifies the learned gains from their own data
(DESIGN §8) and flies the formation with every controller; the metrics turn the flights
into the numbers of the summary. The command (:mod:`rfjax.experiments.paper_formation`) and
the figures (:mod:`rfjax.experiments.paper_figures`) both build on this module.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rfjax._vech import vech_size
from rfjax.formation import N_REF
from rfjax.rotorcraft import N_INPUT, N_STATE
from rfjax.tracking import PAPER_Q, PAPER_R, STRUCTURES, TRACKING_SETTINGS, default_settings

# Fixed numerics of the scenario (DESIGN §2): the data of rfjax.tracking.TRACKING_SETTINGS
# (intervals of eq. (28) of 0.1 s in 5 steps of the sixth-order Gauss method, episodes of 13
# intervals), with the several-episode mode's number of episodes and the exploration as options.
DT = 0.005  # RK4 step of the formation's flight [s] (rfjax.flight), at most; MAX_RATE_TIMES_DT can shorten it
RECORD_EVERY = 10  # flight samples every 50 ms
MAX_RATE_TIMES_DT = 0.1  # flight RK4: fastest closed-loop rate times step; 0.05 for the default gains
RMS_WINDOW = 5.0  # [s] the RMS position error is taken over the last 5 s
UNKNOWNS = vech_size(N_STATE + N_REF) + N_INPUT * (N_STATE + N_REF)  # n(n+1)/2 + m n: 290 for n = 20, m = 4
LEARNERS = STRUCTURES  # --learner: "channels" (82 unknowns in four problems) or "full" (the paper's 290)
LEADER0 = (0.0, 0.0, 5.0, 0.0, 10.0, 10.0, 4.0, 0.0)
FOLLOWER_POSITIONS = ((3.0, 15.0, 0.0), (-15.0, 5.0, 0.0), (-10.0, -5.0, 0.0), (20.0, -10.0, 0.0), (10.0, 5.0, 0.0))
FOLLOWER_VELOCITY = (0.0, 0.0, 5.0)
# A second leader manoeuvre that no learning flight saw: another velocity and a yaw rate.
SECOND_LEADER0 = (0.0, 0.0, 5.0, 0.0, -6.0, 12.0, -3.0, 0.1)
SECOND_MANOEUVRE_CONTROLLERS = ("single_flight", "single_flight_channels", "oracle")
# Discount grid of the bias/stability trade-off (oracle, cheap), 0.01 .. 10.
TRADEOFF_GRID = tuple(np.geomspace(0.01, 10.0, 46).tolist())
CONTROLLERS = ("learned", "single_flight", "single_flight_channels", "oracle", "regulator", "learned_regulator")
CONTROLLER_LABELS = {
    "learned": "learned (several episodes)",
    "single_flight": "learned (one flight, 290 unknowns)",
    "single_flight_channels": "learned (one flight, four channels)",
    "oracle": "oracle K* (eq. 19)",
    "regulator": "regulator law (9)",
    "learned_regulator": "learned regulator",
}


# ---- the scenario ---------------------------------------------------------------------


class Scenario(NamedTuple):
    params: object  # RotorcraftParams, batch [5]
    A: np.ndarray  # [5, 12, 12]
    B: np.ndarray  # [5, 12, 4]
    C: np.ndarray  # [5, 4, 12]
    graph: object  # rfjax.formation.Graph
    offsets: np.ndarray  # [5, 8]  Δ_i
    leader0: np.ndarray  # [8]
    x0: np.ndarray  # [5, 12]
    Q: np.ndarray  # [4, 4]
    R: np.ndarray  # [4, 4]
    gamma: float
    names: list  # follower labels


def make_scenario(values) -> Scenario:
    from rfjax import formation, rotorcraft

    params = rotorcraft.paper_followers()
    A, B, C = (np.asarray(M) for M in rotorcraft.matrices(params))
    x0 = np.zeros((len(FOLLOWER_POSITIONS), rotorcraft.N_STATE))
    index = {name: k for k, name in enumerate(rotorcraft.STATE_NAMES)}
    for axis, (p, v) in enumerate(zip(("p_x", "p_y", "p_z"), ("v_x", "v_y", "v_z"))):
        x0[:, index[p]] = [pos[axis] for pos in FOLLOWER_POSITIONS]
        x0[:, index[v]] = FOLLOWER_VELOCITY[axis]
    names = [
        f"{i + 1}: {cfg}" + (f" +{load:.0%} load" if load else "") for i, (cfg, load) in enumerate(rotorcraft.PAPER_FLEET)
    ]
    return Scenario(
        params=params,
        A=A,
        B=B,
        C=C,
        graph=formation.paper_graph(),
        offsets=np.asarray(formation.polygon_offsets(5, values["radius"])),
        leader0=np.asarray(LEADER0),
        x0=x0,
        Q=PAPER_Q,
        R=PAPER_R,
        gamma=values["gamma"],
        names=names,
    )


# ---- the computation ------------------------------------------------------------------


class Results(NamedTuple):
    gammas: np.ndarray  # [G] learned discounts, gammas[0] = the chosen γ
    oracle: dict  # at the learned discounts: K [5, G, 4, 20], E [5, G, 4, 8] (bias matrices), margin [5, G]
    tradeoff: dict  # on TRADEOFF_GRID: gamma [g], bias_m [5, g], margin [5, g]; gamma_star_eq20 [5]
    episodes: object  # LearnResult [5, G], several-episode mode (the --learner's structure)
    single: object  # LearnResult [5, 1], one-flight mode, the paper's 290-unknown problem
    single_channels: object  # LearnResult [5, 1], one-flight mode, the same flight's data learned as four channels
    single_info: dict  # observer residual at the start, reference subspace bases [5 x [8, r]], rows
    flights: object  # FlightResult with a leading controller axis [c, ...] in CONTROLLERS order
    gains: np.ndarray  # [c, 5, 4, 20] the flown gains, in CONTROLLERS order
    bias: dict  # E [c, 5, 4, 8]: steady-state error matrix of each flown gain
    second: object  # FlightResult [3, ...]: SECOND_MANOEUVRE_CONTROLLERS behind the leader SECOND_LEADER0
    regulator: dict  # the learned output regulator: result (RegulatorResult [5]); oracle K_f (CARE), Pi, Gamma
    certificate: dict  # the several-episode gains certified from their own data, [5, G]; γ_c from data [5]
    gamma_flights: object  # FlightResult [G, ...]: the several-episode gain learned at each of gammas


def compute(scenario: Scenario, values, stages) -> Results:
    """Oracle, both learning modes and the formation flight; ``stages`` (paper_formation.Stages) hears of each."""
    import jax

    gammas = np.asarray(list(dict.fromkeys([scenario.gamma, *values["compare_gammas"]])))
    key = jax.random.PRNGKey(values["seed"])
    oracle, tradeoff = _oracle(scenario, gammas)
    stages.end("oracle")
    stages.report(
        f"learning, several episodes ({values['learner']}): 5 followers x {values['episodes']} episodes, "
        f"{gammas.size} discount(s)"
    )
    episodes, episode_data = _learn_episodes(scenario, values, gammas, jax.random.fold_in(key, 0))
    certificate = _certify_episodes(scenario, values, gammas, episodes, episode_data)
    stages.end("learn_episodes")
    stages.report(f"learning along one {values['flight_time']:g} s flight (observer warm-up {values['warmup']:g} s)")
    single, single_channels, single_info = _learn_single_flight(scenario, values, jax.random.fold_in(key, 1))
    stages.end("learn_single_flight")
    stages.report("learning the output regulator (K_f at γ = 0, Π and Γ of eq. 8) from each follower's own episodes")
    regulator = _learn_regulator(scenario, jax.random.fold_in(key, 2))
    stages.end("learn_regulator")
    stages.report(
        f"formation flight, {values['horizon']:g} s, {len(CONTROLLERS)} controllers, a second manoeuvre, "
        f"and the gains learned at {gammas.size} discount(s)"
    )
    K_star = oracle["K"][:, 0]
    gains = np.stack([episodes.K[:, 0], single.K[:, 0], single_channels.K[:, 0], K_star, _regulator_gain(scenario, K_star),
                      np.asarray(regulator["result"].K)])  # fmt: skip
    # The gains learned at every γ fly in the same call as the controllers (one compiled flight).
    flown, E = _fly(scenario, values, np.concatenate([gains, np.moveaxis(episodes.K, 1, 0)]))
    flights, gamma_flights = (
        jax.tree.map(lambda x, part=part: x[part], flown) for part in (slice(0, len(gains)), slice(len(gains), None))
    )
    E = E[: len(gains)]
    second, _ = _fly(scenario, values, gains[[CONTROLLERS.index(c) for c in SECOND_MANOEUVRE_CONTROLLERS]],
                     leader0=np.asarray(SECOND_LEADER0))  # fmt: skip
    stages.end("flight")
    return Results(
        gammas, oracle, tradeoff, episodes, single, single_channels, single_info, flights, gains, {"E": E}, second,
        regulator, certificate, gamma_flights,
    )  # fmt: skip


def _oracle(s: Scenario, gammas):
    """Model-based gains, bias matrices and margins at the learned discounts and on the trade-off grid."""
    from rfjax import oracle

    grid = np.asarray(TRADEOFF_GRID)
    every = np.concatenate([gammas, grid])  # one batched call for both
    A, B, C = (M[:, None] for M in (s.A, s.B, s.C))
    star = oracle.tracking_lqr(A, B, C, s.Q, s.R, np.broadcast_to(every, (5, every.size)))
    E = np.asarray(oracle.tracking_bias(A, B, C, star.K_f, star.K_s))  # [5, G + g, 4, 8]
    margin = np.asarray(oracle.closed_loop_abscissa(A, B, star.K_f))  # [5, G + g]
    n = gammas.size
    learned = {"K": np.asarray(star.K)[:, :n], "E": E[:, :n], "margin": margin[:, :n]}
    tradeoff = {
        "gamma": grid,
        "bias_m": speed_bias(E[:, n:], s.leader0),
        "margin": margin[:, n:],
        "gamma_star_eq20": np.asarray(oracle.discount_bound(s.B, s.C, s.Q, s.R)),
    }
    return learned, tradeoff


def _learn_episodes(s: Scenario, values, gammas, key):
    """Several-episode mode: random x(0) and ς(0) per episode, every learned γ from the same data.

    Returns the result and its data (one BellmanData, or a tuple of four, one per channel).
    """
    import jax

    from rfjax import tracking

    settings = default_settings(values["learner"])._replace(episodes=values["episodes"], noise_scale=values["noise"])
    result, data = tracking.learn_tracking(
        s.params, gammas, key=key, Q=s.Q, R=s.R, settings=settings, keep_history=True, structure=values["learner"]
    )
    return jax.tree.map(np.asarray, result), data


def _certify_episodes(s: Scenario, values, gammas, episodes, data) -> dict:
    """Each several-episode gain K_f(γ) certified from the data it was learned from (DESIGN §8), and γ_c from data.

    The certificate needs the plant's own states: with the channel learner each channel's
    gain is certified on its own data and plant states (x, y: 4; z, ψ: 2), and since the
    channels are decoupled the follower's spectrum is their union, so its abscissa and
    both ends of the bracket are the channels' largest; with the full learner, the gain's
    first 12 columns on the 20-state data. Arrays [5, G] in ``gammas`` order, per channel
    [4, 5, G] (channels only); γ_c from data over the learned grid (ascending) beside the
    oracle's exact :func:`rfjax.oracle.critical_discount`, [5].
    """
    from rfjax import certify, gamma_critical_from_data, oracle
    from rfjax.certificate import Certificate, verdict_of_bracket
    from rfjax.tracking import TRACKING_BLOCKS

    if values["learner"] == "channels":
        parts = []
        for block, block_data, block_result in zip(TRACKING_BLOCKS, data, episodes.blocks):
            plant = int(np.sum(np.asarray(block.states) < N_STATE))
            parts.append(certify(block_data, block_result.K[..., :plant]))
        by_channel = {name: np.stack([np.asarray(getattr(c, name)) for c in parts]) for name in Certificate._fields[:5]}
        low, high = by_channel["low"].max(axis=0), by_channel["high"].max(axis=0)
        combined = {
            "abscissa": by_channel["abscissa"].max(axis=0),
            "low": low,
            "high": high,
            "verdict": np.asarray(verdict_of_bracket(low, high)),
            "status": by_channel["status"].max(axis=0),
        }
    else:
        whole = certify(data, episodes.K[..., :N_STATE])
        combined = {name: np.asarray(getattr(whole, name)) for name in Certificate._fields[:5]}
        by_channel = None
    order = np.argsort(gammas)
    grid = Certificate(*(combined[name][:, order] for name in Certificate._fields[:5]), stats=None)
    found = gamma_critical_from_data(gammas[order], grid)
    exact = oracle.critical_discount(s.A, s.B, s.C, s.Q, s.R)
    return {
        **combined,
        "channels": by_channel,
        "gamma_critical": {name: np.asarray(getattr(found, name)) for name in found._fields},
        "gamma_critical_oracle": np.asarray(exact),
    }


def _learn_regulator(s: Scenario, key) -> dict:
    """The output regulator (law 9) learned from each follower's own episodes (DESIGN §7), and its oracle.

    :func:`rfjax.learn_output_regulator` with its default data (its own episodes, recorded
    at γ = [1, 0]); the references: the undiscounted CARE gain of (A, B, Cᵀ Q C, R) and
    the (Π, Γ) of :func:`rfjax.oracle.regulator_equations`.
    """
    import jax

    from rfjax import learn_output_regulator, oracle

    result, _ = learn_output_regulator(s.params, key=key, Q=s.Q, R=s.R)
    Q_bar = np.swapaxes(s.C, -1, -2) @ s.Q @ s.C
    K_f = np.asarray(oracle.discounted_lqr(s.A, s.B, Q_bar, s.R, 0.0)[1])
    Pi, Gamma = (np.asarray(M) for M in oracle.regulator_equations(s.A, s.B, s.C))
    return {"result": jax.tree.map(np.asarray, result), "K_f": K_f, "Pi": Pi, "Gamma": Gamma}


def _learn_single_flight(s: Scenario, values, key):
    """One-flight mode: the observer converges alone, then each follower flies once against its ς_i(t).

    From the start of the flight on, the simulator moves ς_i by ς̇_i = A_s ς_i, which is what
    the converged observer does (up to its residual, reported); the observer's transient
    would otherwise break the Bellman equation (28). The same flight (same initial states
    and exploration) is learned twice: as the paper's 290-unknown problem (rank-revealing
    solver) and as four channels, each of whose two reference states the flight spans.
    """
    import jax
    import jax.numpy as jnp

    from rfjax import flight, tracking
    from rfjax.formation import leader_matrices

    leader0 = s.leader0.copy()
    leader0[7] = values["flight_yaw_rate"]  # the paper's leader never yaws, which leaves the ψ channel's K_s unexcited
    eta, leader = flight.observe(
        s.graph, leader0, np.zeros_like(s.offsets), values["coupling"], DT, steps=int(round(values["warmup"] / DT))
    )
    sigma = np.asarray(eta) + s.offsets  # [5, 8] desired states at the start of the flight
    intervals = max(1, int(round(values["flight_time"] / TRACKING_SETTINGS.interval)))
    settings = TRACKING_SETTINGS._replace(intervals=intervals, episodes=1, noise_scale=values["noise"])
    X0 = np.concatenate([s.x0, sigma], axis=-1)[:, None, :]  # [5, 1 episode, 20]
    result, _ = tracking.learn_tracking(
        s.params, [s.gamma], key=key, Q=s.Q, R=s.R, settings=settings, initial_states=X0,
        method="svd", keep_history=True, max_iters=values["flight_iters"], structure="full",
    )  # fmt: skip
    by_channel, _ = tracking.learn_tracking(
        s.params, [s.gamma], key=key, Q=s.Q, R=s.R, settings=settings, initial_states=X0, keep_history=True,
        structure="channels",
    )  # fmt: skip
    A_s = np.asarray(leader_matrices(jnp.float64)[0])
    info = {
        "observer_residual_at_start": float(np.max(np.abs(np.asarray(eta) - np.asarray(leader)[None]))),
        "reference_subspace": [_krylov_basis(A_s, sigma_i) for sigma_i in sigma],
        "rows": settings.rows,
    }
    return jax.tree.map(np.asarray, result), jax.tree.map(np.asarray, by_channel), info


def _regulator_gain(s: Scenario, K_star):
    """Law (9), u = K_f (x − χ ς) + Λ ς with the oracle's K_f, as an augmented gain [5, 4, 20]."""
    from rfjax import oracle

    chi, Lam = oracle.regulator_equations(s.A, s.B, s.C)
    return np.asarray(oracle.regulator_gain(K_star[..., :N_STATE], chi, Lam))


def _fly(s: Scenario, values, gains, leader0=None):
    """Formation flight of every controller ``gains [c, 5, 4, 20]`` from the paper's initial states
    (behind the paper's leader, or one that starts at ``leader0``)."""
    import jax

    from rfjax import flight, oracle

    record_dt = DT * RECORD_EVERY
    substeps = _substeps(s, gains, values["coupling"], record_dt)
    eta0 = np.zeros_like(s.offsets)  # the observers start knowing nothing of the leader
    leader0 = s.leader0 if leader0 is None else leader0

    def one(K):
        return flight.fly(
            s.A, s.B, s.C, K, s.graph, s.offsets, leader0, s.x0, eta0, values["coupling"], record_dt / substeps,
            records=int(round(values["horizon"] / record_dt)), record_every=substeps,
        )  # fmt: skip

    flights = jax.tree.map(np.asarray, jax.vmap(one)(gains))
    E = np.asarray(oracle.tracking_bias(s.A[None], s.B[None], s.C[None], gains[..., :N_STATE], gains[..., N_STATE:]))
    return flights, E


def _substeps(s: Scenario, gains, coupling, record_dt) -> int:
    """RK4 steps per recorded sample: at most DT long, and |λ| dt <= MAX_RATE_TIMES_DT for every loop.

    A poorly learned gain (e.g. after few policy-iteration steps) can make a loop far
    faster than the plant; RK4 with the default step would then blow up numerically.
    """
    closed = s.A[None] + s.B[None] @ gains[..., :N_STATE]
    observer = coupling * np.asarray(s.graph.pinned_laplacian())
    rate = max(np.abs(np.linalg.eigvals(closed)).max(), np.abs(np.linalg.eigvals(observer)).max())
    return max(RECORD_EVERY, int(np.ceil(rate * record_dt / MAX_RATE_TIMES_DT)))


def _krylov_basis(A_s, sigma, rtol=1e-10):
    """Orthonormal basis [8, r] of span{ς, A_s ς, A_s² ς, ...}: where ς(t) = e^{A_s t} ς lives."""
    vectors = [sigma]
    for _ in range(A_s.shape[0] - 1):
        vectors.append(A_s @ vectors[-1])
    U, sv, _ = np.linalg.svd(np.stack(vectors, axis=1))
    return U[:, : int(np.sum(sv > rtol * sv[0]))]


# ---- metrics ----------------------------------------------------------------------------


def speed_bias(E, leader0):
    """Steady-state position error [m] at the leader's velocity: ‖(E ς_v)[:3]‖, E [..., 4, 8] -> [...].

    ς_v keeps only the velocity half of ς_0; the position columns of E vanish for
    followers without position stiffness (a4 = 0), as in the paper's fleet.
    """
    velocity = np.asarray(leader0) * np.r_[np.zeros(4), np.ones(4)]
    return np.linalg.norm((E @ velocity)[..., :3], axis=-1)


def position_metrics(flights):
    """Final and last-5-s RMS distance to the formation slot [m]: ``([c, 5], [c, 5])``."""
    err = np.linalg.norm(flights.slot_error[..., :3], axis=-1)  # [c, T, 5]
    t = flights.t[0]
    window = t >= t[-1] - RMS_WINDOW - 1e-9
    return err[:, -1], np.sqrt(np.mean(err[:, window] ** 2, axis=1))


def identifiable_unknowns(r: int, n: int = N_STATE, m: int = N_INPUT) -> int:
    """Unknowns of eq. (28) that data confined to an r-dimensional reference subspace can fix.

    D on [x; z] with z ∈ R^r: n(n+1)/2 + n r + r(r+1)/2 entries; K on [x; z]: m (n + r).
    """
    return n * (n + 1) // 2 + n * r + r * (r + 1) // 2 + m * (n + r)


def predicted_error(E, flights, scenario):
    """Steady-state error E ς_i at the final time, ς_i the true slot ς_0 + Δ_i: [c, 5, 4]."""
    sigma_true = flights.leader[:, -1][:, None, :] + scenario.offsets[None]
    return np.einsum("cipr,cir->cip", E, sigma_true)


def critical_from_grid(grid, margin):
    """Per follower, the γ where the oracle's margin crosses zero, interpolated in log γ; None if it never does.

    An estimate on TRADEOFF_GRID; :func:`rfjax.oracle.critical_discount` bisects it exactly.
    """
    out = []
    for m in margin:
        above = np.flatnonzero(m >= 0)
        if above.size == 0:
            out.append(None)
            continue
        k = above[0]
        if k == 0:
            out.append(float(grid[0]))
            continue
        weight = -m[k - 1] / (m[k] - m[k - 1])
        out.append(float(np.exp(np.log(grid[k - 1]) + weight * np.log(grid[k] / grid[k - 1]))))
    return out
