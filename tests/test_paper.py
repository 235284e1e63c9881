"""The paper's formation experiment end to end, on a short horizon (one run shared by the tests)."""

import json
import struct

import numpy as np
import pytest

import rfjax.experiments.paper_formation as paper
from rfjax import cli
from rfjax.experiments import paper_scenario
from rfjax.formation import N_REF
from rfjax.rotorcraft import N_INPUT, N_STATE

# Short but complete: 12 s of formation flight (settled after about 6 s), the full 60 s
# learning flight (its rank needs it), no comparison discounts.
SHORT = ["--horizon", "12", "--flight-iters", "14", "--compare-gammas", "none", "--seed", "0"]
ISSUE_FIELDS = (
    "gain_rel_error_Kf", "gain_rel_error_K", "iterations", "status", "data_rank", "unknowns",
    "max_real_eig_closed_loop", "final_position_error_m", "rms_position_error_last5s_m", "predicted_bias_m",
)  # fmt: skip


def _paper_only(monkeypatch):
    # The CLI imports every command's module; keep a sibling command's import problem out of these tests.
    monkeypatch.setattr(cli, "COMMANDS", {"paper": cli.COMMANDS["paper"]})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    captured = {}
    compute = paper.compute

    def keep(*args, **kwargs):
        captured["results"] = compute(*args, **kwargs)
        return captured["results"]

    with pytest.MonkeyPatch.context() as mp:
        _paper_only(mp)
        mp.setattr(paper, "compute", keep)
        assert cli.main(["paper", "--out", str(out)] + SHORT) == 0
    summary = json.loads((out / "summary.json").read_text())
    return out, summary, captured["results"]


def test_summary_has_the_issue_fields(run):
    _, summary, _ = run
    assert summary["gamma"] == 1.0
    assert len(summary["followers"]) == 5
    for follower in summary["followers"]:
        assert set(ISSUE_FIELDS) <= set(follower)
    assert summary["figures"] and all(name.endswith(".png") for name in summary["figures"])


def test_figures_are_pngs(run):
    out, summary, _ = run
    for name in summary["figures"]:
        head = (out / name).read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        width, height = struct.unpack(">II", head[16:24])
        assert width > 300 and height > 200


def test_learned_gains_match_the_oracle(run):
    _, summary, _ = run
    assert summary["learner"] == "channels"
    for f in summary["followers"]:
        assert f["status"] == "converged"
        assert f["data_rank"] == f["unknowns"] == 82  # 27 + 27 + 14 + 14
        assert [c["status"] for c in f["channels"]] == ["converged"] * 4
        assert [c["data_rank"] for c in f["channels"]] == [27, 27, 14, 14]
        assert f["gain_rel_error_Kf"] < 1e-5
        assert f["gain_rel_error_K"] < 1e-5


def test_closed_loops_are_hurwitz(run):
    _, summary, _ = run
    for name, controller in summary["controllers"].items():
        assert max(controller["max_real_eig_closed_loop"]) < 0.0, name
    for f in summary["followers"]:
        assert f["max_real_eig_closed_loop"] == pytest.approx(f["max_real_eig_closed_loop_oracle"], abs=1e-5)


def test_single_flight_identifies_exactly_the_feedback_gain(run):
    # One leader trajectory spans a 2-D subspace of ς: unknowns 78 + 12·2 + 3 (D) + 4·(12 + 2) (K) = 161.
    _, summary, results = run
    for f in summary["followers"]:
        s = f["single_flight"]
        assert s["reference_subspace_dim"] == 2
        assert s["data_rank"] == s["identifiable_unknowns_in_theory"] == 161
        assert s["status"] == "rank-deficient"
        # learn()'s per-entry mask (null-space weight < 1e-12) is strict: weakly excited
        # directions near the rank cut can flag a K_f entry that the data do fix (the
        # octocopter's K_f[0, 6] at this seed); the gain error below is the real check.
        assert s["identifiable_Kf_entries"] >= 46
        assert s["identifiable_Ks_entries"] == 0
        assert s["gain_rel_error_Kf"] < 1e-4
        assert s["gain_rel_error_Ks_on_reference_subspace"] < 1e-4
    assert results.single.identifiable.shape == (5, 1, N_INPUT, N_STATE + N_REF)


def test_single_flight_as_channels_determines_every_axis_the_leader_moves_on(run):
    # The same flight, learned as four channels: each of x, y, z has its two reference states
    # spanned and is determined whole; the paper's leader never yaws, so the ψ channel's
    # reference part is not, and the verdict says so (rank 5 of 14 there).
    _, summary, results = run
    for f in summary["followers"]:
        s = f["single_flight_channels"]
        by_channel = {c["channel"]: c for c in s["channels"]}
        for name, unknowns in (("x", 27), ("y", 27), ("z", 14)):
            assert by_channel[name]["status"] == "converged"
            assert by_channel[name]["data_rank"] == by_channel[name]["unknowns"] == unknowns
        assert by_channel["psi"]["status"] == "rank-deficient" and by_channel["psi"]["data_rank"] == 5
        assert s["data_rank"] == 73 and s["status"] == "rank-deficient"
        assert s["gain_rel_error_Kf"] < 1e-6
    K_star = results.oracle["K"][:, 0]
    for k in range(3):  # the x, y and z rows of K: whole, K_s included
        error = np.linalg.norm(results.single_channels.K[:, 0, k] - K_star[:, k], axis=-1)
        assert np.all(error < 1e-5 * np.linalg.norm(K_star[:, k], axis=-1))


def test_second_manoeuvre_shows_which_gain_is_whole(run):
    # Behind a leader that moves differently, the channel gain flies the oracle's steady state
    # in position; the 290-unknown one-flight gain, right only on the flown subspace, does not.
    _, summary, _ = run
    for f in summary["followers"]:
        second = f["second_manoeuvre"]
        oracle = second["oracle"]["final_position_error_m"]
        assert second["single_flight_channels"]["final_position_error_m"] == pytest.approx(oracle, rel=1e-3)
        assert second["single_flight"]["final_position_error_m"] > 100 * oracle


def test_observer_reaches_the_fixed_point_of_eq7(run):
    out, summary, _ = run
    assert summary["observer"]["max_deviation_from_eq7_fixed_point"] < 1e-8
    assert summary["observer"]["residual_at_single_flight_start"] < 1e-9
    data = np.load(out / "flight.npz")
    # RK4 moves the constant-velocity leader exactly: ς_0(T) = ς_0(0) + T A_s ς_0(0).
    leader0, T = np.asarray(paper_scenario.LEADER0), data["t"][-1]
    expected = leader0 + T * np.r_[leader0[4:], np.zeros(4)]
    np.testing.assert_allclose(data["leader"][-1], expected, rtol=1e-12)


def test_final_error_is_the_predicted_discount_bias(run):
    _, summary, _ = run
    for f in summary["followers"]:
        assert 1e-4 < f["predicted_bias_m"] < 0.01  # γ = 1: millimetres, not zero
        assert f["final_position_error_m"] == pytest.approx(f["predicted_bias_m"], rel=1e-2)
        assert f["rms_position_error_last5s_m"] == pytest.approx(f["predicted_bias_m"], rel=2e-2)
        assert f["final_error_minus_prediction_m"] < 1e-6
    # The regulator-equation law (9) has no bias.
    assert max(summary["controllers"]["regulator"]["final_position_error_m"]) < 1e-6
    assert max(summary["controllers"]["learned_regulator"]["final_position_error_m"]) < 1e-6


def test_learned_regulator_meets_the_targets(run):
    # Issue 11's targets, against references computed here: scipy's CARE for K_f, the
    # residuals of the regulator equations (8) for Π and Γ, and the flight for the error.
    import scipy.linalg

    from rfjax.formation import leader_matrices

    _, summary, results = run
    learned, s = results.regulator["result"], paper_scenario.make_scenario({"radius": 10.0, "gamma": 1.0})
    A_s, C_s = (np.asarray(M) for M in leader_matrices(np.float64))
    for i, f in enumerate(summary["followers"]):
        assert f["regulator_status"] == "converged"
        assert f["regulator_final_position_error_m"] < 1e-6
        assert f["regulator_gain_rel_error_Kf"] < 1e-7
        assert f["regulator_rel_error_Pi"] < 1e-6 and f["regulator_rel_error_Gamma"] < 1e-6
        A, B, C = s.A[i], s.B[i], s.C[i]
        P = scipy.linalg.solve_continuous_are(A, B, C.T @ s.Q @ C, s.R)
        K_f = -np.linalg.solve(s.R, B.T @ P)
        assert np.linalg.norm(learned.K_f[i] - K_f) < 1e-7 * np.linalg.norm(K_f)
        Pi, Gamma = learned.Pi[i], learned.Gamma[i]
        scale = np.linalg.norm(A) * np.linalg.norm(Pi) + np.linalg.norm(B) * np.linalg.norm(Gamma)
        assert np.linalg.norm(A @ Pi + B @ Gamma - Pi @ A_s) < 1e-5 * scale
        assert np.linalg.norm(C @ Pi - C_s) < 1e-12
        assert f["regulator_max_real_eig_closed_loop"] < 0.0
    # Beside the discounted gains, whose error is the discount's millimetres.
    assert min(f["final_position_error_m"] for f in summary["followers"]) > 1e3 * max(
        f["regulator_final_position_error_m"] for f in summary["followers"]
    )


def test_learned_gains_are_certified_from_their_own_data(run):
    # Issue 12: the certificate, from each channel's data and gain alone, against the
    # eigenvalues of the true closed loop A + B K_f (computed here from the model).
    _, summary, results = run
    s = paper_scenario.make_scenario({"radius": 10.0, "gamma": 1.0})
    for i, f in enumerate(summary["followers"]):
        K_f = results.episodes.K[i, 0, :, :N_STATE]
        true = np.max(np.linalg.eigvals(s.A[i] + s.B[i] @ K_f).real)
        assert f["data_certificate_status"] == "certified"
        assert f["data_stable"] is True
        # The issue's target is 1e-3 (or a wider bracket); these data give a few 1e-6.
        assert f["data_abscissa"] == pytest.approx(true, abs=1e-4)
        assert f["data_abscissa_low"] < true < f["data_abscissa_high"] < 0.0
        assert f["data_abscissa"] == pytest.approx(f["max_real_eig_closed_loop_oracle"], abs=1e-4)
        assert f["data_abscissa"] == max(c["data_abscissa"] for c in f["channels"])
        assert [c["data_stable"] for c in f["channels"]] == [True] * 4
        # One learned γ (= 1): γ_c from data is bracketed above it and never contradicts the oracle's.
        assert f["gamma_critical_from_data_low"] == 1.0
        assert f["gamma_critical_from_data_high"] is None and f["gamma_critical_from_data"] is None
    oracle = [f["gamma_critical_oracle"] for f in summary["followers"]]
    assert oracle[0] == pytest.approx(6.864, abs=1e-3) and oracle[1:] == [None] * 4


def test_regulator_figure_and_table(run):
    _, summary, _ = run
    assert "fig9_regulator_vs_discount.png" in summary["figures"]
    table = paper.summary_table(summary).splitlines()
    assert "learned reg. [m]" in table[1] and "data max Re λ" in table[1]
    for f, line in zip(summary["followers"], table[2:]):
        assert f"{f['regulator_final_position_error_m']:.2e}" in line and f"{f['data_abscissa']:.3f}" in line


def test_help_documents_every_option(monkeypatch, capsys):
    _paper_only(monkeypatch)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["paper", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in paper.OPTIONS:
        assert option.flag in text


@pytest.mark.parametrize(
    "flags",
    [
        ["--gamma", "-1"],
        ["--episodes", "2"],
        ["--episodes", "5", "--learner", "full"],
        ["--learner", "fast"],
        ["--horizon", "2"],
        ["--seed", "x"],
        ["--compare-gammas", "0,1"],
        ["--flight-yaw-rate", "nan"],
    ],  # fmt: skip
)
def test_bad_option_exits_2_before_work(monkeypatch, capsys, tmp_path, flags):
    _paper_only(monkeypatch)
    monkeypatch.setattr(paper, "compute", lambda *a, **k: pytest.fail("work started despite a bad option"))
    assert cli.main(["paper", "--out", str(tmp_path / "out")] + flags) == 2
    assert flags[0] in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_out_that_is_a_file_is_refused(monkeypatch, tmp_path):
    _paper_only(monkeypatch)
    target = tmp_path / "file"
    target.write_text("not a directory")
    assert cli.main(["paper", "--out", str(target)]) == 2


def test_failed_run_leaves_existing_output_untouched(run, monkeypatch, tmp_path):
    _, _, results = run
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}')
    (out / "keep.txt").write_text("mine")

    def half_drawn(directory, *args):
        (directory / "fig1_graph.png").write_bytes(b"partial")
        raise RuntimeError("disk full")

    _paper_only(monkeypatch)
    monkeypatch.setattr(paper, "compute", lambda *a, **k: results)
    monkeypatch.setattr("rfjax.experiments.paper_figures.draw_all", half_drawn)
    with pytest.raises(RuntimeError, match="disk full"):
        cli.main(["paper", "--out", str(out)] + SHORT)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt", "summary.json"]
    assert (out / "summary.json").read_text() == '{"old": true}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging directory left behind
