"""The Monte Carlo sweep (``rfjax sweep``): an independent recomputation of a small sweep
(the certificate from data and γ_c from data included; the learned regulator on a smaller
one), resume after SIGKILL and after damaged chunk files, determinism whatever the chunk
size and device count, multi-host slices and their merge, and the bad options.

Cost: one compile of the sweep's step in this process (shared with the subprocesses
through a persistent compilation cache), one of the 2-device step in a subprocess, one
of ``learn_tracking`` and ``certify`` for the reference; one of the step with the
regulator and of ``learn_output_regulator`` for its check. Every sweep here is 3 draws
x 2 followers x 2 γ, the regulator's 2 draws.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
import scipy.linalg as sla
from sweep_cli import CHILD_PYTHONPATH, PAUSED_RUNNER, ROOT, RUNNER, main

from rfjax import rotorcraft, sweep
from rfjax._defaults import GAMMA_MAX
from rfjax.certificate import certify
from rfjax.formation import leader_matrices
from rfjax.learner import status_name
from rfjax.output_regulation import learn_output_regulator
from rfjax.rotorcraft import N_STATE
from rfjax.tracking import PAPER_Q, PAPER_R, TRACKING_BLOCKS, learn_tracking

GAMMAS = (3.0, 12.0)  # straddles the γ_c of slow-attitude followers (≈ 5-15)
SMALL = ["--draws", "3", "--followers", "2", "--gammas", "3,12", "--seed", "1", "--quiet"]


def spawn(*args, env=None, runner=RUNNER, **kwargs) -> subprocess.Popen:
    full_env = dict(os.environ, **(env or {}), PYTHONPATH=CHILD_PYTHONPATH)
    return subprocess.Popen([sys.executable, "-c", runner, "sweep", *map(str, args)], env=full_env, cwd=ROOT, **kwargs)


def run_cli(*args, env=None, timeout=600) -> subprocess.CompletedProcess:
    proc = spawn(*args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def read_rows(out) -> list[dict]:
    with (Path(out) / sweep.RESULTS).open() as handle:
        return list(csv.DictReader(handle))


def snapshot(folder) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in Path(folder).rglob("*")
            if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def learned(reference):
    """learn_tracking on each draw of the small sweep alone, through the public entry point: {d: (result, data)}.

    With the sweep's default data: every γ from the flight's data at the smallest, rediscounted."""
    params_key, data_key = sweep.sweep_keys(1)
    values = np.asarray(rotorcraft.sample(params_key, 3, 2).stack())
    return {d: learn_tracking(rotorcraft.RotorcraftParams.from_array(values[d]), GAMMAS, key=jax.random.fold_in(data_key, d),
                              discount_data="rediscounted")
            for d in range(3)}  # fmt: skip


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """The small sweep, uninterrupted, in this process (chunks of 2: [0, 1], [2])."""
    out = tmp_path_factory.mktemp("reference") / "sweep"
    with pytest.MonkeyPatch.context() as mp:
        assert main(mp, *SMALL, "--chunk", 2, "--out", out, "--compile-cache", cache) == 0
    return out


def test_columns_and_summary(reference):
    rows = read_rows(reference)
    assert len(rows) == 3 * 2 * 2
    required = ["draw", "follower", "config", "gamma", *rotorcraft.PARAM_NAMES, "gamma_critical", "gamma_bound",
                "learned_stable", "oracle_stable", "gain_rel_error", "bias", "iterations", "status", "data_abscissa",
                "data_abscissa_low", "data_abscissa_high", "data_stable", "gamma_critical_from_data",
                "gamma_critical_from_data_low", "gamma_critical_from_data_high"]  # fmt: skip
    assert set(required) <= set(rows[0])
    assert not set(sweep.REGULATOR_COLUMNS) & set(rows[0]), "the regulator's columns only with --regulator"
    assert len({(r["draw"], r["follower"], r["gamma"]) for r in rows}) == len(rows)
    summary = json.loads((reference / sweep.SUMMARY).read_text())
    assert summary["rows"] == 12 and summary["draws"] == 3 and summary["followers"] == 6
    assert sum(summary["status_counts"].values()) == 12
    timings = summary["timings"]
    assert timings["draws_per_second"] > 0 and timings["peak_rss_mb"] > 0 and len(timings["sessions"]) == 1
    assert "regulator" not in summary and not (reference / "regulator.png").exists()
    for name in ("stable_vs_ratio", "bound_vs_critical", "bias_vs_gamma", "gain_error", "critical_vs_params",
                 "critical_from_data"):  # fmt: skip
        assert (reference / f"{name}.png").stat().st_size > 1000


@pytest.mark.parametrize("label", ["plain", "needs, quoting"])
def test_write_csv_is_the_csv_modules_text(tmp_path, label):
    """write_csv's bytes against csv.writer's on the same texts (shortest float repr, true/false),
    with and without a field that must be quoted; and the floats read back exactly."""
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.standard_normal(5), [np.nan, np.inf, -0.0, 1e-300]])
    labels = [label] * 8 + [label if label == "plain" else 'a "quote"']
    cols = {"draw": np.arange(9), "x": x, "ok": x > 0, "label": np.asarray(labels)}
    sweep.write_csv(tmp_path / "a.csv", cols)
    with (tmp_path / "b.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(cols)
        writer.writerows(zip(*([repr(v) for v in c.tolist()] if c.dtype.kind == "f" else
                                np.where(c, "true", "false").tolist() if c.dtype == bool else [str(v) for v in c.tolist()]
                                for c in cols.values())))  # fmt: skip
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    with (tmp_path / "a.csv").open(newline="") as handle:
        back = list(csv.DictReader(handle))
    assert [r["label"] for r in back] == cols["label"].tolist()
    np.testing.assert_array_equal(np.array([float(r["x"]) for r in back]).view(np.int64)[~np.isnan(x)],
                                  x.view(np.int64)[~np.isnan(x)])  # fmt: skip


def _oracle(A, B, C, gamma):
    """Discounted tracker [K_f, K_s] by scipy (DESIGN §3), independent of rfjax.oracle."""
    A_s, C_s = (np.asarray(x) for x in leader_matrices(np.float64))
    Q_bar = C.T @ PAPER_Q @ C
    P = sla.solve_continuous_are(A - gamma / 2 * np.eye(12), B, Q_bar, PAPER_R)
    K_f = -np.linalg.solve(PAPER_R, B.T @ P)
    # D12: (A + B K_f - γ/2)ᵀ D12 + D12 (A_s - γ/2) = Cᵀ Q C_s
    D12 = sla.solve_sylvester((A + B @ K_f - gamma / 2 * np.eye(12)).T, A_s - gamma / 2 * np.eye(8), C.T @ PAPER_Q @ C_s)
    return K_f, -np.linalg.solve(PAPER_R, B.T @ D12)


def _abscissa(A, B, K_f):
    return np.max(np.linalg.eigvals(A + B @ K_f).real)


def _bias(A, B, C, K_f, K_s):
    A_s, C_s = (np.asarray(x) for x in leader_matrices(np.float64))
    Pi = sla.solve_sylvester(A + B @ K_f, -A_s, -B @ K_s)
    return np.linalg.norm((C @ Pi - C_s) @ sweep.BIAS_LEADER_STATE)


def test_against_independent_computation(reference, learned):
    """Every column recomputed per problem: scipy for the oracle, learn_tracking alone for the learner."""
    rows = read_rows(reference)
    params_key, _ = sweep.sweep_keys(1)
    params = rotorcraft.sample(params_key, 3, 2)
    values = np.asarray(params.stack())  # [3, 2, 18]
    A, B, C = (np.asarray(x) for x in rotorcraft.matrices(params))
    learned = {d: learned[d][0] for d in learned}
    finite_seen = 0
    for row in rows:
        d, f, g = int(row["draw"]), int(row["follower"]), GAMMAS.index(float(row["gamma"]))
        gamma = GAMMAS[g]
        a, b, c = A[d, f], B[d, f], C[d, f]
        # sample() vmaps over all draws, the sweep computes one at a time: equal to the last ulp.
        np.testing.assert_allclose([float(row[n]) for n in rotorcraft.PARAM_NAMES], values[d, f], rtol=1e-15)
        K_f, K_s = _oracle(a, b, c, gamma)
        oracle_abscissa = _abscissa(a, b, K_f)
        assert float(row["oracle_abscissa"]) == pytest.approx(oracle_abscissa, abs=1e-6)
        assert row["oracle_stable"] == ("true" if oracle_abscissa < 0 else "false")
        if oracle_abscissa < 0:
            assert float(row["oracle_bias"]) == pytest.approx(_bias(a, b, c, K_f, K_s), rel=1e-6)
        assert float(row["gamma_bound"]) == 0.0 == 2 * np.linalg.norm(np.sqrt(PAPER_Q) @ c @ b, 2)
        # γ_c: the oracle loop is Hurwitz just below it and not just above it.
        gamma_c = float(row["gamma_critical"])
        if np.isfinite(gamma_c):
            finite_seen += 1
            assert _abscissa(a, b, _oracle(a, b, c, gamma_c * (1 - 1e-6))[0]) < 0
            assert _abscissa(a, b, _oracle(a, b, c, gamma_c * (1 + 1e-6))[0]) >= 0
            assert float(row["gamma_ratio"]) == pytest.approx(gamma / gamma_c)
        else:
            assert all(_abscissa(a, b, _oracle(a, b, c, x)[0]) < 0 for x in (gamma, 100.0, GAMMA_MAX))
        # The learner, run on this draw alone through the public entry point.
        alone = jax.tree.map(lambda x, i=(f, g): np.asarray(x)[i], learned[d])
        assert int(row["iterations"]) == int(alone.stats.iterations)
        assert row["status"] == status_name(alone.status) == "converged"
        K_oracle = np.concatenate([K_f, K_s], axis=1)
        error = np.linalg.norm(alone.K - K_oracle) / np.linalg.norm(K_oracle)
        assert float(row["gain_rel_error"]) == pytest.approx(error, rel=1e-3, abs=1e-10)
        assert error < 1e-5
        learned_abscissa = _abscissa(a, b, alone.K[:, :N_STATE])
        assert float(row["learned_abscissa"]) == pytest.approx(learned_abscissa, abs=1e-6)
        assert row["learned_stable"] == ("true" if learned_abscissa < 0 else "false")
        if learned_abscissa < 0:
            assert float(row["bias"]) == pytest.approx(_bias(a, b, c, alone.K[:, :N_STATE], alone.K[:, N_STATE:]), rel=1e-6)
        else:
            assert row["bias"] == "nan"
    assert finite_seen > 0, "the small sweep should contain a follower with a finite γ_c"


def test_certificate_against_independent_computation(reference, learned):
    """The certificate columns: rfjax.certify per channel on learn_tracking's own data, and the true eigenvalues.

    The follower's abscissa is the channels' largest (a block-diagonal K_f on a block-diagonal
    plant); its verdict is never wrong; γ_c from data brackets the exact γ_c (scipy's gains
    either side of the estimate) and is within 2 % of it; beyond the grid where γ_c is.
    """
    rows = read_rows(reference)
    params_key, _ = sweep.sweep_keys(1)
    A, B, C = (np.asarray(x) for x in rotorcraft.matrices(rotorcraft.sample(params_key, 3, 2)))
    by_draw = {}
    for d, (result, data) in learned.items():
        channels = []
        for block, part, block_data in zip(TRACKING_BLOCKS, result.blocks, data):
            s = sum(1 for i in block.states if i < N_STATE)  # the block's plant states lead it
            channels.append(certify(block_data, part.K[..., :s]))
        by_draw[d] = channels
    checked = 0
    for row in rows:
        d, f, g = int(row["draw"]), int(row["follower"]), GAMMAS.index(float(row["gamma"]))
        a, b, c = A[d, f], B[d, f], C[d, f]
        K = np.asarray(learned[d][0].K[f, g])
        truth = _abscissa(a, b, K[:, :N_STATE])
        estimate = max(float(cert.abscissa[f, g]) for cert in by_draw[d])
        low, high = (max(float(getattr(cert, k)[f, g]) for cert in by_draw[d]) for k in ("low", "high"))
        assert float(row["data_abscissa"]) == pytest.approx(estimate, abs=1e-9)
        assert float(row["data_abscissa_low"]) == pytest.approx(low, abs=1e-9)
        assert float(row["data_abscissa_high"]) == pytest.approx(high, abs=1e-9)
        assert abs(estimate - truth) < 1e-3 and low < truth < high
        assert row["data_stable"] == ("true" if high < 0 else "false" if low > 0 else "undecided")
        assert row["data_stable"] != "undecided" and (row["data_stable"] == "true") == (truth < 0)  # decided, right
        # γ_c from data: the exact loop (scipy) is Hurwitz 2 % below the estimate and not 2 % above.
        found = float(row["gamma_critical_from_data"])
        gamma_c = float(row["gamma_critical"])
        assert float(row["gamma_critical_from_data_low"]) <= gamma_c <= float(row["gamma_critical_from_data_high"])
        if np.isfinite(gamma_c) and gamma_c < max(GAMMAS):
            below, above = (_abscissa(a, b, _oracle(a, b, c, found * x)[0]) for x in (0.98, 1.02))
            assert below < 0 < above
            assert found == pytest.approx(gamma_c, rel=0.02)
            checked += 1
        else:
            assert np.isinf(found) and np.isinf(float(row["gamma_critical_from_data_high"]))  # beyond the grid
    assert checked > 0, "the small sweep should contain a follower with γ_c inside the grid"
    summary = json.loads((reference / sweep.SUMMARY).read_text())
    cert, from_data = summary["certificate"], summary["gamma_critical_from_data"]
    assert cert["wrong_verdicts"] == 0 and cert["verdict_counts"]["undecided"] == 0
    assert cert["bracket_contains_true_abscissa"] == cert["rows"] == len(rows)
    assert from_data["within_tolerance_inside_grid"] == 1.0 and from_data["followers_inside_grid"] == checked // 2
    assert from_data["beyond_grid_agreement"] == 1.0


def _regulator_oracle(A, B, C):
    """Undiscounted K_f and (Π, Γ) of eq. (8) by scipy and numpy, independent of rfjax.oracle."""
    A_s, C_s = (np.asarray(x) for x in leader_matrices(np.float64))
    P = sla.solve_continuous_are(A, B, C.T @ PAPER_Q @ C, PAPER_R)
    K_f = -np.linalg.solve(PAPER_R, B.T @ P)
    n, m, r = A.shape[0], B.shape[1], A_s.shape[0]
    # A Π + B Γ = Π A_s, C Π = C_s, in vec (column-major) form
    top = np.hstack([np.kron(np.eye(r), A) - np.kron(A_s.T, np.eye(n)), np.kron(np.eye(r), B)])
    bottom = np.hstack([np.kron(np.eye(r), C), np.zeros((C.shape[0] * r, m * r))])
    rhs = np.concatenate([np.zeros(n * r), C_s.reshape(-1, order="F")])
    solution = np.linalg.lstsq(np.vstack([top, bottom]), rhs, rcond=None)[0]
    return K_f, solution[: n * r].reshape(n, r, order="F"), solution[n * r :].reshape(m, r, order="F")


@pytest.fixture(scope="module")
def regulator_sweep(tmp_path_factory, cache):
    """A sweep with --regulator: 2 draws of the small sweep, in chunks of 1 and of 2."""
    outs = [tmp_path_factory.mktemp("regulator") / f"chunk{k}" for k in (1, 2)]
    with pytest.MonkeyPatch.context() as mp:
        for k, out in zip((1, 2), outs):
            assert main(mp, *SMALL, "--draws", 2, "--regulator", "--chunk", k, "--out", out, "--compile-cache", cache) == 0
    return outs


def test_regulator_against_the_oracle(regulator_sweep, reference):
    """The regulator's columns: learn_output_regulator alone on the draw's own key, scipy for the oracle."""
    out, other = regulator_sweep
    assert (out / sweep.RESULTS).read_bytes() == (other / sweep.RESULTS).read_bytes()  # whatever the chunks
    rows = read_rows(out)
    assert set(sweep.REGULATOR_COLUMNS) <= set(rows[0]) and len(rows) == 2 * 2 * 2
    # The rest of each row is that of the sweep without the regulator.
    plain = read_rows(reference)
    assert [{k: r[k] for k in plain[0]} for r in rows] == plain[: len(rows)]
    params_key, data_key = sweep.sweep_keys(1)
    params = rotorcraft.sample(params_key, 2, 2)
    A, B, C = (np.asarray(x) for x in rotorcraft.matrices(params))
    values = np.asarray(params.stack())
    for d in range(2):
        alone, _ = learn_output_regulator(rotorcraft.RotorcraftParams.from_array(values[d]),
                                          key=sweep.regulator_key(data_key, d))  # fmt: skip
        for f in range(2):
            row = next(r for r in rows if (int(r["draw"]), int(r["follower"])) == (d, f))
            K_f, Pi, Gamma = _regulator_oracle(A[d, f], B[d, f], C[d, f])
            # The sweep's program and learn_output_regulator's round differently, and these errors are
            # roundoff's (K_f's 1e-13, Π's 1e-8): they agree in size, not in digits (2.4x apart seen).
            for name, value, exact in (("gain", alone.K_f, K_f), ("pi", alone.Pi, Pi), ("gamma", alone.Gamma, Gamma)):
                error = np.linalg.norm(np.asarray(value[f]) - exact) / np.linalg.norm(exact)
                bound = 1e-7 if name == "gain" else 1e-6
                assert error < bound and float(row[f"regulator_{name}_error"]) < bound
                assert 0.25 < float(row[f"regulator_{name}_error"]) / error < 4.0, name
            law = np.asarray(alone.K[f])
            assert _abscissa(A[d, f], B[d, f], law[:, :N_STATE]) < 0
            bias = _bias(A[d, f], B[d, f], C[d, f], law[:, :N_STATE], law[:, N_STATE:])
            assert bias < 1e-6 and float(row["regulator_bias"]) < 1e-6
            assert 0.25 < float(row["regulator_bias"]) / bias < 4.0
            assert row["regulator_status"] == status_name(alone.status[f]) == "converged"
    summary = json.loads((out / sweep.SUMMARY).read_text())["regulator"]
    assert summary["followers"] == 4 and summary["status_counts"]["converged"] == 4
    assert summary["gain_error"]["max"] < 1e-7 and summary["bias"]["max"] < 1e-6
    assert (out / "regulator.png").stat().st_size > 1000


def test_chunk_size_does_not_change_results(reference, tmp_path, monkeypatch, cache):
    out = tmp_path / "chunk3"
    assert main(monkeypatch, *SMALL, "--chunk", 3, "--out", out, "--compile-cache", cache) == 0
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    assert len(list((out / sweep.CHUNKS).glob("*.npz"))) == 1


def test_shards_merge_to_the_whole(reference, tmp_path, monkeypatch, cache):
    parts = [tmp_path / f"part{i}" for i in range(2)]
    for i, part in enumerate(parts):
        assert main(monkeypatch, *SMALL, "--shard", f"{i}/2", "--out", part, "--compile-cache", cache) == 0
        assert not (part / sweep.RESULTS).exists()
    merged = tmp_path / "merged"
    assert main(monkeypatch, "--merge", ",".join(map(str, parts)), "--out", merged) == 0
    assert (merged / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    # A slice alone is not the whole study.
    assert main(monkeypatch, "--merge", str(parts[0]), "--out", tmp_path / "half") == 2


def test_resume_after_sigkill(reference, tmp_path, monkeypatch, cache):
    """SIGKILL while the second of three chunks is in flight (the process waits there: sweep_cli); --resume
    completes it identically (here in this process, in chunks of 2: the chunk size of a resume is free,
    and the reference's program serves)."""
    out = tmp_path / "killed"
    proc = spawn(*SMALL[:-1], "--chunk", 1, "--out", out, "--compile-cache", cache, runner=PAUSED_RUNNER,
                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while not list((out / sweep.CHUNKS).glob("draws-*.npz")):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "no chunk finished in time"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    _, progress = proc.communicate()
    assert "draws/s" in progress and "ETA" in progress
    finished = list((out / sweep.CHUNKS).glob("draws-*.npz"))
    assert len(finished) == 1 and not (out / sweep.RESULTS).exists()
    assert main(monkeypatch, *SMALL, "--chunk", 2, "--out", out, "--compile-cache", cache, "--resume") == 0
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    assert not list((out / sweep.CHUNKS).glob(".tmp-*"))


def _damage(folder: Path) -> list[Path]:
    """Truncate the first chunk file of ``folder`` and flip a byte in the middle of the second."""
    first, second = sorted((folder / sweep.CHUNKS).glob("draws-*.npz"))
    first.write_bytes(first.read_bytes()[: first.stat().st_size // 2])
    data = bytearray(second.read_bytes())
    data[len(data) // 2] ^= 0xFF
    second.write_bytes(bytes(data))
    return [first, second]


def test_resume_recomputes_damaged_chunks(reference, tmp_path, monkeypatch, capsys, cache):
    """A truncated chunk and a chunk with a flipped byte: --resume names both, computes their draws again."""
    out = tmp_path / "damaged"
    shutil.copytree(reference, out)
    (out / sweep.RESULTS).unlink()
    damaged = _damage(out)
    config = sweep.SweepConfig(draws=3, followers=2, gammas=GAMMAS, seed=1)
    assert [path for path, _ in sweep.prepare(out, config, resume=True).damaged] == damaged
    assert main(monkeypatch, *SMALL, "--chunk", 2, "--out", out, "--resume", "--compile-cache", cache) == 0
    err = capsys.readouterr().err
    assert all(f"{path}: damaged chunk file" in err for path in damaged), err
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()
    assert sweep.prepare(out, config, resume=True).damaged == ()


def test_a_damaged_chunk_is_never_merged(reference, tmp_path, monkeypatch, capsys):
    """A well-formed chunk whose arrays no longer match their checksum, and a truncated one: finish
    names both and merges nothing; the command exits 2."""
    out = tmp_path / "tampered"
    shutil.copytree(reference, out)
    first, second = sorted((out / sweep.CHUNKS).glob("draws-*.npz"))
    with np.load(first) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(first, **(arrays | {"gain_rel_error": arrays["gain_rel_error"] * 2}))
    second.write_bytes(second.read_bytes()[:100])
    with pytest.raises(sweep.SweepError) as refused:
        sweep.finish([out], out)
    message = str(refused.value)
    assert f"{first} (checksum mismatch)" in message and f"{second} (unreadable" in message
    assert f"resume {out}" in message
    assert (out / sweep.RESULTS).read_bytes() == (reference / sweep.RESULTS).read_bytes()  # left as it was
    merged = tmp_path / "merged"
    assert main(monkeypatch, "--merge", str(out), "--out", merged) == 2
    assert str(first) in capsys.readouterr().err
    assert not merged.exists()


def test_two_devices_match_one(reference, tmp_path, cache):
    out = tmp_path / "two"
    env = {"XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()}
    done = run_cli(*SMALL, "--chunk", 2, "--out", out, "--compile-cache", cache, env=env)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / sweep.SUMMARY).read_text())["timings"]["sessions"][0]["devices"] == 2
    # Another device count compiles another program: every decision and count equal, the numbers
    # to roundoff as the regressor amplifies it (the gain's error differs by less than its estimate).
    two, one = read_rows(out), read_rows(reference)
    assert [row.keys() for row in two] == [row.keys() for row in one]
    for a, b in zip(two, one):
        for key in a:
            try:
                x, y = float(a[key]), float(b[key])
            except ValueError:
                assert a[key] == b[key], key
                continue
            if key == "gain_rel_error":
                assert abs(x - y) <= float(a["error_estimate"]), (x, y)
            elif key == "error_estimate":  # read off a residual that is roundoff itself (the data's integration
                # error is ~1e-12), which another program's order of operations changes by its own size: the
                # estimates of 1e-11 moved by up to 2.3 % between runs; the statuses they decide are equal above
                assert abs(x - y) <= 0.25 * max(abs(x), abs(y)), (x, y)
            elif key in ("iterations", "rank", "draw", "follower"):
                assert x == y, key
            else:
                assert x == y or (np.isnan(x) and np.isnan(y)) or abs(x - y) <= 1e-6 * max(abs(x), abs(y)), (key, x, y)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--gammas", "2,-1"], "--gammas"),
        (["--gammas", "logspace:0:1:3"], "--gammas"),
        (["--draws", "0"], "--draws"),
        (["--chunk", "-2"], "--chunk"),
        (["--shard", "2/2"], "--shard"),
        (["--config", "/nonexistent/sweep.toml"], "cannot read"),
        (["--seed", "2"], "--out"),  # a fresh sweep into a directory that holds one
        (["--seed", "2", "--resume"], "seed: 1 there, 2 now"),
        (["--draws", "4", "--resume"], "draws"),
        (["--regulator", "--resume"], "regulator: False there, True now"),  # part of the fingerprint
        (["--learner", "blocks"], "--learner"),
    ],
)
def test_bad_options_exit_2_and_touch_nothing(reference, monkeypatch, capsys, args, message):
    before = snapshot(reference)
    assert main(monkeypatch, *SMALL, "--out", reference, *args) == 2  # the last --seed wins
    assert message in capsys.readouterr().err
    assert snapshot(reference) == before


def test_the_library_names_its_parameters_not_flags(reference):
    """sweep.prepare's errors name its own arguments; the command above turns them into flags."""
    config = sweep.SweepConfig(draws=3, followers=2, gammas=GAMMAS, seed=1)
    with pytest.raises(sweep.SweepError) as fresh:
        sweep.prepare(reference, config, resume=False)
    assert fresh.value.parameter == "out" and str(fresh.value).startswith(f"out: {reference} already holds a sweep")
    with pytest.raises(sweep.SweepError) as changed:
        sweep.prepare(reference, dataclasses.replace(config, seed=2), resume=True)
    assert changed.value.parameter == "resume" and "seed: 1 there, 2 now" in changed.value.detail
    with pytest.raises(sweep.SweepError) as empty:
        sweep.prepare(reference, config, resume=True, shard=(0, 4))  # 3 draws: slice 0 of 4 is empty
    assert empty.value.parameter == "shard"
    assert not any("--" in str(e.value) for e in (fresh, changed, empty))


@pytest.mark.parametrize(
    "text, message",
    [
        ("draws = 3\nspeed = 2\n", "unknown key 'speed'"),
        ("draws = [", "not valid TOML"),
        ('regulator = "yes"\n', "--regulator: must be true or false"),
    ],
)
def test_bad_toml_exit_2(tmp_path, monkeypatch, capsys, text, message):
    config = tmp_path / "sweep.toml"
    config.write_text(text)
    out = tmp_path / "never"
    assert main(monkeypatch, "--config", config, "--out", out) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_toml_options(tmp_path, monkeypatch, reference, cache):
    """A TOML file gives the same sweep as the flags (here: resuming the finished reference is a no-op)."""
    config = tmp_path / "sweep.toml"
    config.write_text("draws = 3\nfollowers = 2\ngammas = [3.0, 12.0]\nseed = 1\nquiet = true\n")
    before = (reference / sweep.RESULTS).read_bytes()
    assert main(monkeypatch, "--config", config, "--out", reference, "--resume", "--compile-cache", cache) == 0
    assert (reference / sweep.RESULTS).read_bytes() == before


def test_watchdog_fires_only_on_a_stall():
    from rfjax.experiments.gamma_study import Watchdog

    fired = []
    dog = Watchdog(0.3, fired.append, poll=0.02)
    for _ in range(10):  # heartbeats every 0.1 s: no stall
        dog.beat(0.01)
        time.sleep(0.1)
    assert fired == []
    time.sleep(0.6)
    assert fired == [0.3]


def test_called_from_python_a_stall_only_warns(reference, monkeypatch, cache, capsys):
    """In a caller's process (here pytest's) a stalled sweep must not exec or exit: it warns."""
    import rfjax.experiments.gamma_study as study

    actions = []

    class RecordingWatchdog:
        def __init__(self, timeout, action):
            actions.append(action)

        def beat(self, seconds):
            pass

        def stop(self):
            pass

    monkeypatch.setattr(study, "Watchdog", RecordingWatchdog)
    assert main(monkeypatch, *SMALL, "--chunk", 2, "--out", reference, "--resume", "--compile-cache", cache) == 0
    assert actions == [study.warn_stalled]
    study.warn_stalled(12.0)
    assert "no chunk finished in 12 s" in capsys.readouterr().err
