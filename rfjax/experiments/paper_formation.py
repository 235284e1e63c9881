"""The paper's formation experiment: five heterogeneous rotorcraft learn their gains and fly a pentagon.

Scenario (DESIGN §2): the virtual leader starts at ς_0(0) = [0, 0, 5, 0, 10, 10, 4, 0]
(position 0, 0, 5 m, yaw 0, velocity 10, 10, 4 m/s); followers 1..5 (helicopter,
quadrotor, hexacopter, octocopter, quadrotor with a half-mass payload) start at
(3, 15, 0), (-15, 5, 0), (-10, -5, 0), (20, -10, 0), (10, 5, 0) m climbing at 5 m/s;
Q_i = 100 I, R_i = I; the formation is a regular pentagon around the leader; the
communication digraph has the leader pinning followers 1 and 4, edges 1->2->3, 4->5, 5->3.

Steps:
  1. Oracle: the model-based gains K* = [K_f, K_s] (eq. 19) at the chosen discount γ,
     and the predicted steady-state bias against γ. The default γ = 1 keeps that bias at
     a few millimetres (it grows like γ² near 1: 2 cm at γ = 3) while the learning
     regressor stays well conditioned (it worsens like 1/γ² below 1).
  2. Learning, model-free, several episodes: each follower learns its whole gain
     [K_f, K_s] by Algorithm 1 from --episodes short episodes from random states and
     random reference states (all unknowns identifiable), for γ and --compare-gammas.
  3. Learning, model-free, one flight (as in the paper): the distributed observer first
     runs alone for --warmup seconds (its transient breaks ς̇ = A_s ς and would corrupt
     the Bellman equation (28)); then each follower flies once, with zero behaviour
     policy plus exploration, against its own observer estimate ς_i, which from then on
     evolves as ς̇_i = A_s ς_i. One reference trajectory spans a 2-D subspace of ς, so the
     data have rank 161 of 290: the rank-revealing solver (method "svd") identifies K_f,
     and K_s only along that subspace. Flights much shorter than 60 s lose rank.
  4. The learned output regulator (DESIGN §7): each follower learns, from its own
     episodes and without the model, the undiscounted gain K_f and the solution (Π, Γ)
     of the regulator equations (8), and so law (9) with no discount bias.
  5. Each several-episode gain certified from its own data (DESIGN §8): max Re λ(A + B K_f)
     with a bracket and a verdict, and the critical discount from data over the learned γ.
  6. Formation flight from the paper's initial states (observers start at zero) with
     the several-episode learned gains, the one-flight learned gains, the oracle gains,
     the regulator-equation law (9) and the learned regulator, all on the same scenario;
     and the several-episode gains learned at every γ, for the bias figure.
  7. Figures, DIR/summary.json and DIR/flight.npz (trajectories of every controller).

Everything goes to a staging directory first and is moved into DIR only when the run
succeeds: a failed run leaves an existing DIR untouched. The command line sets the host's
thread counts first (``rfjax._host``: one BLAS thread, a larger XLA pool).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rfjax._checks import positive_int
from rfjax._output import staged_directory, write_json_atomic
from rfjax._progress import Progress
from rfjax.oracle import gain_error
from rfjax.output_regulation import GAMMA_START, REGULATOR_SETTINGS
from rfjax.rotorcraft import N_STATE
from rfjax.tracking import TRACKING_SETTINGS, default_settings, problem_sizes

from ._options import (
    Option,
    UsageError,
    add_options,
    finite_float,
    gamma_list,
    nonnegative_int,
    positive_float,
    resolve,
)
from .paper_scenario import (
    CONTROLLER_LABELS,
    CONTROLLERS,
    DT,
    FOLLOWER_POSITIONS,
    LEARNERS,
    RMS_WINDOW,
    SECOND_LEADER0,
    SECOND_MANOEUVRE_CONTROLLERS,
    Results,
    Scenario,
    compute,
    critical_from_grid,
    identifiable_unknowns,
    make_scenario,
    position_metrics,
    predicted_error,
    speed_bias,
)


def _learner_check(flag, value):
    if value not in LEARNERS:
        raise UsageError(f"{flag}: must be one of {', '.join(LEARNERS)} (the four channels, or the paper's 290 unknowns), "
                         f"got {value!r}")  # fmt: skip
    return value


def _episodes_check(flag, value):
    return None if value is None else positive_int(flag, value)


def _resolve_episodes(values) -> dict:
    """The several-episode mode's episodes: the learner's default, and enough rows for its largest problem."""
    settings, unknowns = default_settings(values["learner"]), max(problem_sizes(values["learner"]))
    episodes = settings.episodes if values["episodes"] is None else values["episodes"]
    if episodes * settings.intervals < unknowns:
        raise UsageError(
            f"--episodes: {episodes} episodes of {settings.intervals} intervals give {episodes * settings.intervals} "
            f"rows for the {unknowns} unknowns of the {values['learner']} learner's largest problem; use at least "
            f"{-(-unknowns // settings.intervals)}"
        )
    return {**values, "episodes": episodes}


def _at_least(seconds):
    def check(flag, value):
        value = positive_float(flag, value)
        if value < seconds:
            raise UsageError(f"{flag}: must be at least {seconds:g} s, got {value:g}")
        return value

    return check


def _gamma_check(flag, value):
    value = positive_float(flag, value)
    if value > 100.0:
        raise UsageError(f"{flag}: a discount factor of {value:g} 1/s is beyond any sensible horizon; use 0 < γ <= 100")
    return value


def _gamma_list(flag, value):
    return [] if value in ("", "none", []) else gamma_list(flag, value)


def _out_check(flag, value):
    if not isinstance(value, str) or not value.strip():
        raise UsageError(f"{flag}: needs a directory name")
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag}: {value} exists and is not a directory")
    return value


OPTIONS = [
    Option("out", str, "out/paper", "output directory (created; replaced file by file only on success)", _out_check),
    Option("gamma", float, 1.0, "discount factor γ [1/s] of every follower", _gamma_check),
    Option("seed", int, 0, "seed of the exploration signals and the random episode states", nonnegative_int),
    Option("horizon", float, 30.0, "duration of the formation flight [s], at least 5", _at_least(RMS_WINDOW)),
    Option(
        "learner",
        str,
        "channels",
        "several-episode mode: learn each follower as its four channels (82 unknowns) or whole (full: 290)",
        _learner_check,
    ),
    Option(
        "episodes",
        int,
        None,
        f"episodes of {TRACKING_SETTINGS.intervals} x {TRACKING_SETTINGS.interval:g} s per follower, several-episode "
        f"mode (default {default_settings('channels').episodes} for channels, {default_settings('full').episodes} for full)",
        _episodes_check,
    ),
    Option("noise", float, 1.0, "RMS of the sum-of-sinusoids exploration on every input (both modes)", positive_float),
    Option(
        "flight_time",
        float,
        60.0,
        "duration of the single learning flight [s] (one-flight mode; 60 s reach rank 161)",
        _at_least(1.0),
    ),
    Option(
        "flight_yaw_rate",
        float,
        0.0,
        "the leader's yaw rate during the single learning flight [rad/s] (the paper's leader: 0, which leaves the "
        "ψ channel's reference gain undetermined)",
        finite_float,
    ),
    Option("flight_iters", int, 16, "policy-iteration steps on the single flight's data (rank-deficient)", positive_int),
    Option("warmup", float, 15.0, "observer run time before the single learning flight starts [s]", _at_least(0.1)),
    Option("radius", float, 10.0, "radius of the pentagon [m]", positive_float),
    Option("coupling", float, 3.0, "coupling gain c of the distributed observer", positive_float),
    Option(
        "compare_gammas",
        str,
        "0.1,0.3,3",
        "extra discount factors learned from the same episodes, for the trade-off figure ('none' for none)",
        _gamma_list,
    ),
]


def configure(parser) -> None:
    add_options(parser, OPTIONS)


class Stages:
    """The run's stages: progress lines (the stages ended so far, what happens now), and the
    wall and CPU seconds of each stage as it ends."""

    def __init__(self, total: int):
        self.progress = Progress("rfjax paper", total, "stages", rate=False)
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        self.seconds: dict[str, dict[str, float]] = {}

    def report(self, message: str) -> None:
        self.progress.update(len(self.seconds), message)

    def end(self, name: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.seconds[name] = {"wall": round(wall - self._wall, 2), "cpu": round(cpu - self._cpu, 2)}
        self._wall, self._cpu = wall, cpu


def run(args) -> int:
    values = _resolve_episodes(resolve(args, OPTIONS))
    stages = Stages(total=6)
    from . import paper_figures  # matplotlib: imported only when the command runs, not for --help

    stages.report("setting up the scenario and the oracle")
    scenario = make_scenario(values)
    results = compute(scenario, values, stages)
    stages.report("drawing figures")
    with staged_directory(values["out"]) as stage:
        figures = paper_figures.draw_all(stage, scenario, results)
        stages.end("figures")
        save_trajectories(stage / "flight.npz", scenario, results)
        summary = make_summary(scenario, values, results, figures, stages.seconds)
        write_json_atomic(stage / "summary.json", summary)
    stages.report(f"wrote {values['out']}/summary.json")
    print(summary_table(summary))
    return 0


# ---- the summary -----------------------------------------------------------------------


def make_summary(s: Scenario, values, results: Results, figures, stages) -> dict:
    import jax

    from rfjax import __version__, status_name
    from rfjax.certificate import CertificateStatus
    from rfjax.formation import desired_states
    from rfjax.oracle import closed_loop_abscissa

    r = results
    ep, sf, sc = r.episodes, r.single, r.single_channels
    K_star = r.oracle["K"][:, 0]
    final, rms = position_metrics(r.flights)
    second_final, _ = position_metrics(r.second)
    second_E = r.bias["E"][[CONTROLLERS.index(c) for c in SECOND_MANOEUVRE_CONTROLLERS]]
    second_predicted = predicted_error(second_E, r.second, s)
    predicted = predicted_error(r.bias["E"], r.flights, s)  # [c, 5, 4]
    measured = r.flights.slot_error[:, -1]  # [c, 5, 4]
    margins = np.asarray(closed_loop_abscissa(s.A[None], s.B[None], r.gains[..., :N_STATE]))  # [c, 5]
    reg, cert = r.regulator["result"], r.certificate
    gamma_final, _ = position_metrics(r.gamma_flights)  # [G, 5]
    observer_final = np.max(np.abs(r.flights.observer_error[0, -1]), axis=-1)
    fixed_point = np.asarray(desired_states(s.graph, r.flights.leader[0, -1], s.offsets))
    fixed_point_error = np.max(np.abs(r.flights.sigma[0, -1] - fixed_point), axis=-1)
    c = {name: k for k, name in enumerate(CONTROLLERS)}
    followers = []
    for i in range(5):
        basis = r.single_info["reference_subspace"][i]
        dKs = (sf.K[i, 0, :, N_STATE:] - K_star[i, :, N_STATE:]) @ basis
        ident = sf.identifiable[i, 0]
        followers.append(
            {
                "name": s.names[i],
                "gain_rel_error_Kf": float(gain_error(ep.K[i, 0, :, :N_STATE], K_star[i, :, :N_STATE])),
                "gain_rel_error_K": float(gain_error(ep.K[i, 0], K_star[i])),
                "iterations": int(ep.stats.iterations[i, 0]),
                "status": status_name(ep.status[i, 0]),
                "data_rank": int(ep.stats.rank[i, 0]),
                "unknowns": int(ep.stats.unknowns[i, 0]),
                "condition_number": float(ep.stats.cond[i, 0]),
                "error_estimate": float(ep.stats.error_estimate[i, 0]),
                "max_real_eig_closed_loop": float(margins[c["learned"], i]),
                "max_real_eig_closed_loop_oracle": float(margins[c["oracle"], i]),
                "final_position_error_m": float(final[c["learned"], i]),
                "rms_position_error_last5s_m": float(rms[c["learned"], i]),
                "predicted_bias_m": float(np.linalg.norm(predicted[c["oracle"], i, :3])),
                "final_error_minus_prediction_m": float(
                    np.linalg.norm(measured[c["learned"], i, :3] - predicted[c["learned"], i, :3])
                ),
                "observer_final_error": float(observer_final[i]),
                "regulator_final_position_error_m": float(final[c["learned_regulator"], i]),
                "regulator_rms_position_error_last5s_m": float(rms[c["learned_regulator"], i]),
                "regulator_gain_rel_error_Kf": float(gain_error(reg.K_f[i], r.regulator["K_f"][i])),
                "regulator_rel_error_Pi": float(gain_error(reg.Pi[i], r.regulator["Pi"][i])),
                "regulator_rel_error_Gamma": float(gain_error(reg.Gamma[i], r.regulator["Gamma"][i])),
                "regulator_status": status_name(reg.status[i]),
                "regulator_error_estimate": float(reg.stats.error_estimate[i]),
                "regulator_max_real_eig_closed_loop": float(margins[c["learned_regulator"], i]),
                "data_abscissa": float(cert["abscissa"][i, 0]),
                "data_abscissa_low": _finite(cert["low"][i, 0]),
                "data_abscissa_high": _finite(cert["high"][i, 0]),
                "data_stable": _verdict(cert["verdict"][i, 0]),
                "data_certificate_status": CertificateStatus(int(cert["status"][i, 0])).label,
                "gamma_critical_from_data": _finite(cert["gamma_critical"]["estimate"][i]),
                "gamma_critical_from_data_low": _finite(cert["gamma_critical"]["low"][i]),
                "gamma_critical_from_data_high": _finite(cert["gamma_critical"]["high"][i]),
                "gamma_critical_oracle": _finite(cert["gamma_critical_oracle"][i]),
                "channels": _channel_entries(ep, i, cert["channels"]),
                "single_flight": {
                    "data_rank": int(sf.stats.rank[i, 0]),
                    "unknowns": int(sf.stats.unknowns[i, 0]),
                    "status": status_name(sf.status[i, 0]),
                    "iterations": int(sf.stats.iterations[i, 0]),
                    "reference_subspace_dim": int(basis.shape[1]),
                    "identifiable_unknowns_in_theory": identifiable_unknowns(basis.shape[1]),
                    "identifiable_Kf_entries": int(ident[:, :N_STATE].sum()),
                    "identifiable_Ks_entries": int(ident[:, N_STATE:].sum()),
                    "gain_rel_error_Kf": float(gain_error(sf.K[i, 0, :, :N_STATE], K_star[i, :, :N_STATE])),
                    "gain_rel_error_Ks_on_reference_subspace": float(
                        np.linalg.norm(dKs) / np.linalg.norm(K_star[i, :, N_STATE:] @ basis)
                    ),
                    "max_real_eig_closed_loop": float(margins[c["single_flight"], i]),
                    "final_position_error_m": float(final[c["single_flight"], i]),
                },
                "single_flight_channels": {
                    "data_rank": int(sc.stats.rank[i, 0]),
                    "unknowns": int(sc.stats.unknowns[i, 0]),
                    "status": status_name(sc.status[i, 0]),
                    "iterations": int(sc.stats.iterations[i, 0]),
                    "condition_number": float(sc.stats.cond[i, 0]),
                    "error_estimate": float(sc.stats.error_estimate[i, 0]),
                    "gain_rel_error_Kf": float(gain_error(sc.K[i, 0, :, :N_STATE], K_star[i, :, :N_STATE])),
                    "gain_rel_error_Ks": float(gain_error(sc.K[i, 0, :, N_STATE:], K_star[i, :, N_STATE:])),
                    "gain_rel_error_K": float(gain_error(sc.K[i, 0], K_star[i])),
                    "channels": _channel_entries(sc, i),
                    "max_real_eig_closed_loop": float(margins[c["single_flight_channels"], i]),
                    "final_position_error_m": float(final[c["single_flight_channels"], i]),
                },
                "second_manoeuvre": {
                    name: {
                        "final_position_error_m": float(second_final[k, i]),
                        "predicted_bias_m": float(np.linalg.norm(second_predicted[k, i, :3])),
                        "final_yaw_error_rad": float(abs(r.second.slot_error[k, -1, i, 3])),
                    }
                    for k, name in enumerate(SECOND_MANOEUVRE_CONTROLLERS)
                },
            }
        )
    tr = r.tradeoff
    return {
        "gamma": s.gamma,
        "learner": values["learner"],
        "second_manoeuvre_leader_initial_state": list(SECOND_LEADER0),
        "followers": followers,
        "figures": figures,
        "controllers": {
            name: {
                "label": CONTROLLER_LABELS[name],
                "final_position_error_m": final[k].tolist(),
                "rms_position_error_last5s_m": rms[k].tolist(),
                "predicted_bias_m": np.linalg.norm(predicted[k, :, :3], axis=-1).tolist(),
                "max_real_eig_closed_loop": margins[k].tolist(),
            }
            for k, name in enumerate(CONTROLLERS)
        },
        "observer": {
            "coupling": values["coupling"],
            "max_error_final": float(observer_final.max()),
            "max_deviation_from_eq7_fixed_point": float(fixed_point_error.max()),
            "residual_at_single_flight_start": r.single_info["observer_residual_at_start"],
        },
        "discount": {
            "gamma_star_eq20": tr["gamma_star_eq20"].tolist(),
            "critical_discount_estimate": critical_from_grid(tr["gamma"], tr["margin"]),
            "tradeoff_grid": [
                {"gamma": float(g), "max_bias_m": float(bias.max()), "max_margin": float(margin.max())}
                for g, bias, margin in zip(tr["gamma"], tr["bias_m"].T, tr["margin"].T)
            ],
            "learned": [
                {
                    "gamma": float(g),
                    "max_gain_rel_error_K": float(gain_error(ep.K[:, k], r.oracle["K"][:, k]).max()),
                    "max_condition_number": float(ep.stats.cond[:, k].max()),
                    "max_iterations": int(ep.stats.iterations[:, k].max()),
                    "max_predicted_bias_m": float(speed_bias(r.oracle["E"][:, k], s.leader0).max()),
                    "max_margin_oracle": float(r.oracle["margin"][:, k].max()),
                    "max_data_abscissa": float(cert["abscissa"][:, k].max()),
                    "data_stable": [_verdict(v) for v in cert["verdict"][:, k]],
                    "final_position_error_m": gamma_final[k].tolist(),
                }
                for k, g in enumerate(r.gammas)
            ],
        },
        "scenario": {
            "leader_initial_state": s.leader0.tolist(),
            "follower_initial_positions_m": [list(p) for p in FOLLOWER_POSITIONS],
            "formation_offsets_m": s.offsets[:, :3].tolist(),
            "graph_edges_sender_receiver": s.graph.edges(),
            "Q": float(s.Q[0, 0]),  # Q = 100 I and R = I, recorded by their weights
            "R": float(s.R[0, 0]),
            "options": {k: v for k, v in values.items()},
            "flight_dt_s": DT,
            "data_dt_s": TRACKING_SETTINGS.dt,
            "data_integrator": TRACKING_SETTINGS.integrator,
            "interval_s": TRACKING_SETTINGS.interval,
            "single_flight_rows": r.single_info["rows"],
            "learned_regulator_data": {
                "episodes": REGULATOR_SETTINGS.episodes,
                "intervals": REGULATOR_SETTINGS.intervals,
                "dt_s": REGULATOR_SETTINGS.dt,
                "integrator": REGULATOR_SETTINGS.integrator,
                "gamma_start": GAMMA_START,
            },
        },
        "timing_s": stages,
        "versions": {"rfjax": __version__, "jax": jax.__version__},
    }


def _channel_entries(result, i: int, certificate=None) -> list[dict]:
    """Per channel (x, y, z, ψ) of follower ``i`` at the first γ: the verdict of each channel's own problem,
    and (``certificate``: per-channel arrays [4, 5, G]) its gain's certificate from its own data."""
    from rfjax import status_name
    from rfjax.channels import CHANNEL_NAMES

    entries = []
    for k, (name, part) in enumerate(zip(CHANNEL_NAMES, result.blocks)):
        entry = {
            "channel": name,
            "status": status_name(part.status[i, 0]),
            "data_rank": int(part.stats.rank[i, 0]),
            "unknowns": int(part.stats.unknowns[i, 0]),
            "condition_number": float(part.stats.cond[i, 0]),
            "error_estimate": float(part.stats.error_estimate[i, 0]),
        }
        if certificate is not None:
            entry["data_abscissa"] = float(certificate["abscissa"][k, i, 0])
            entry["data_stable"] = _verdict(certificate["verdict"][k, i, 0])
        entries.append(entry)
    return entries


def _finite(value):
    """A float for JSON, None for ±inf (no bound: beyond the grid, or no test decides)."""
    value = float(value)
    return value if np.isfinite(value) else None


def _verdict(code):
    """A certificate's verdict for summary.json: true (stable), false (unstable) or "undecided"."""
    from rfjax.certificate import Verdict

    return {Verdict.STABLE: True, Verdict.UNSTABLE: False}.get(Verdict(int(code)), "undecided")


def save_trajectories(path, s: Scenario, r: Results) -> None:
    f = r.flights
    np.savez_compressed(
        path,
        controllers=np.asarray(CONTROLLERS),
        t=f.t[0],
        x=f.x,
        u=f.u,
        sigma=f.sigma,
        leader=f.leader[0],
        slot_error=f.slot_error,
        observer_error=f.observer_error,
        gains=r.gains,
        oracle_gain=r.oracle["K"][:, 0],
        offsets=s.offsets,
    )


def summary_table(summary) -> str:
    lines = [
        f"γ = {summary['gamma']:g}; model-free gains from several episodes ({summary['learner']} learner), flown in "
        "formation; one flight learned whole (290 unknowns) and as four channels; the second manoeuvre's final error; "
        "the learned regulator's final error; the several-episode gain's abscissa certified from its data:",
        f"{'follower':<28}{'|ΔKf|/|Kf|':>12}{'|ΔK|/|K|':>11}{'it':>4}{'status':>11}{'rank':>9}"
        f"{'max Re λ':>10}{'final [m]':>11}{'bias [m]':>10}{'1-flight rank':>15}{'|ΔKf| 1-fl':>12}"
        f"{'ch. rank':>10}{'|ΔK| ch.':>10}{'2nd [m]: 290':>14}{'ch.':>10}{'oracle':>10}"
        f"{'learned reg. [m]':>18}{'data max Re λ':>15}{'stable':>10}",
    ]
    for f in summary["followers"]:
        sf, sc, second = f["single_flight"], f["single_flight_channels"], f["second_manoeuvre"]
        lines.append(
            f"{f['name']:<28}{f['gain_rel_error_Kf']:>12.2e}{f['gain_rel_error_K']:>11.2e}{f['iterations']:>4}"
            f"{f['status']:>11}{f['data_rank']:>5}/{f['unknowns']:<3}{f['max_real_eig_closed_loop']:>10.3f}"
            f"{f['final_position_error_m']:>11.2e}{f['predicted_bias_m']:>10.2e}"
            f"{sf['data_rank']:>11}/{sf['unknowns']:<3}{sf['gain_rel_error_Kf']:>12.2e}"
            f"{sc['data_rank']:>7}/{sc['unknowns']:<2}{sc['gain_rel_error_K']:>10.2e}"
            + "".join(
                f"{second[name]['final_position_error_m']:>{w}.2e}"
                for name, w in zip(SECOND_MANOEUVRE_CONTROLLERS, (14, 10, 10))
            )  # fmt: skip
            + f"{f['regulator_final_position_error_m']:>18.2e}{f['data_abscissa']:>15.3f}{str(f['data_stable']):>10}"
        )
    return "\n".join(lines)
