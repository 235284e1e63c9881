"""Algorithm 1 on the paper's followers: against the oracle, rank deficiency of one flight,
per-problem failure isolation, vmap against a Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rfjax
from rfjax import learner, rotorcraft
from rfjax._vech import vech_size
from rfjax.experiments.verdict_study import numpy_rank_cond
from rfjax.formation import N_REF
from rfjax.learner import Status
from rfjax.rotorcraft import N_INPUT, N_STATE
from rfjax.tracking import PAPER_Q, PAPER_R, TRACKING_SETTINGS

GAMMAS = [0.1, 1.0]
UNKNOWNS = vech_size(N_STATE + N_REF) + N_INPUT * (N_STATE + N_REF)  # 210 + 80


def rel(a, b, axes=(-2, -1)):
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=axes) / np.linalg.norm(np.asarray(b), axis=axes)


@pytest.fixture(scope="module")
def paper_learning():
    params = rotorcraft.paper_followers()
    result, data = rfjax.learn_tracking(params, GAMMAS, key=jax.random.PRNGKey(0), keep_history=True, structure="full")
    A, B, C = rotorcraft.matrices(params)
    oracle = rfjax.tracking_lqr(A[:, None], B[:, None], C[:, None], PAPER_Q, PAPER_R, jnp.asarray(GAMMAS))
    return params, result, data, oracle


def test_learned_gains_match_the_oracle_on_the_paper_followers(paper_learning):
    params, result, _, oracle = paper_learning
    assert result.K.shape == (5, 2, 4, 20)
    assert np.all(np.asarray(result.status) == Status.CONVERGED)
    np.testing.assert_array_equal(result.stats.rank, UNKNOWNS)
    np.testing.assert_array_equal(result.stats.unknowns, UNKNOWNS)
    assert np.max(rel(result.K, oracle.K)) < 1e-5
    assert np.max(rel(result.K[..., :N_STATE], oracle.K_f)) < 1e-5
    assert np.max(rel(result.P, oracle.D)) < 1e-3  # D's leader block grows like 1/γ: looser
    # Learned followers are stable in closed loop, like the oracle's.
    A, B, _ = rotorcraft.matrices(params)
    margin = rfjax.oracle.closed_loop_abscissa(A[:, None], B[:, None], result.K[..., :N_STATE])
    assert np.all(np.asarray(margin) < 0)


def test_policy_iteration_history_converges_to_the_oracle(paper_learning):
    _, result, _, oracle = paper_learning
    history = np.asarray(result.history)  # [5, 2, max_iters + 1, 4, 20]
    its = np.asarray(result.stats.iterations)
    for f in range(5):
        for g in range(2):
            path = history[f, g, : its[f, g] + 1]
            err = rel(path, np.asarray(oracle.K[f, g])[None])
            assert err[0] == pytest.approx(1.0)  # K^0 = 0
            assert err[-1] < 1e-5
            assert np.all(np.isnan(history[f, g, its[f, g] + 1 :]))


def test_data_carry_nothing_of_the_model(paper_learning):
    _, _, data, _ = paper_learning
    assert set(data._fields) == {"delta_xx", "int_xx", "int_xu", "int_cost", "gamma", "max_abs_state"}
    assert data.delta_xx.shape == (5, 2, TRACKING_SETTINGS.rows, 210)


def test_one_constant_velocity_flight_is_rank_deficient_and_reported():
    params = jax.tree.map(lambda x: x[:2], rotorcraft.paper_followers())
    leader = np.array([0, 0, 5, 0, 10, 10, 4, 0.0])
    x0 = np.zeros((2, 12))
    x0[:, 2], x0[:, 6], x0[:, 9] = [3, -15], [15, 5], 5
    X0 = np.concatenate([x0, np.broadcast_to(leader, (2, 8))], axis=1)[:, None, :]
    settings = TRACKING_SETTINGS._replace(episodes=1, intervals=TRACKING_SETTINGS.rows)
    result, data = rfjax.learn_tracking(
        params, [0.1], key=jax.random.PRNGKey(1), settings=settings, initial_states=X0, structure="full"
    )
    np.testing.assert_array_equal(result.status, Status.RANK_DEFICIENT)
    assert rfjax.status_name(result.status[0, 0]) == "rank-deficient"
    assert np.all(np.asarray(result.stats.rank) < 200)
    assert not np.any(np.asarray(result.identifiable[..., N_STATE:]))  # no entry of K_s is determined
    # The count at K0 = 0, by numpy's SVD of the regressor: ς(t) = ς0 + t v stays in span{ς0, v}, so
    # D22 keeps 3 of its 36 directions, D12 2 of 8 per state (24 of 96), R K_s 2 of 8 per input
    # (8 of 32), while D11 (78) and R K_f (48) stay whole.
    one = jax.tree.map(lambda x: x[0, 0] if x.ndim > 1 else x[0], data._replace(gamma=data.gamma[:, 0]))
    M, _ = learner.regressor(one, jnp.zeros((N_INPUT, N_STATE + N_REF)), jnp.asarray(PAPER_R))
    assert numpy_rank_cond(np.asarray(M))[0] == 78 + 48 + 3 + 24 + 8
    # The learner's own rank is numpy's, at the gain it returns.
    M, _ = learner.regressor(one, result.K[0, 0], jnp.asarray(PAPER_R))
    assert int(result.stats.rank[0, 0]) == numpy_rank_cond(np.asarray(M))[0]


def test_failures_stay_in_their_own_problem():
    params = jax.tree.map(lambda x: x[:3], rotorcraft.paper_followers())
    data = rfjax.tracking.collect_tracking(params, PAPER_Q, [0.3], key=jax.random.PRNGKey(2), structure="full")
    R, K0 = jnp.asarray(PAPER_R), jnp.zeros((4, 20))
    clean = learner.learn(data, R, K0)
    diverged = data.max_abs_state.at[2].set(1e12)
    for broken in (  # a NaN, or an infinity, anywhere in a problem's data makes it non-finite
        data._replace(int_cost=data.int_cost.at[1, 0, 5].set(jnp.nan), max_abs_state=diverged),
        data._replace(int_xx=data.int_xx.at[1, 0, 7, 3].set(-jnp.inf), max_abs_state=diverged),
    ):
        mixed = learner.learn(broken, R, K0)
        assert list(np.asarray(mixed.status[:, 0])) == [Status.CONVERGED, Status.NON_FINITE, Status.DIVERGED]
        assert np.all(np.isnan(mixed.K[1]))
        for field in ("K", "P", "status"):
            np.testing.assert_array_equal(getattr(mixed, field)[0], getattr(clean, field)[0])


def test_vmap_equals_a_python_loop_and_svd_agrees_with_qr():
    params = jax.tree.map(lambda x: x[1:3], rotorcraft.paper_followers())
    data = rfjax.tracking.collect_tracking(params, PAPER_Q, [0.2, 0.7], key=jax.random.PRNGKey(3), structure="full")
    R, K0 = jnp.asarray(PAPER_R), jnp.zeros((4, 20))
    batched = learner.learn(data, R, K0)
    for i in range(2):
        alone = learner.learn(jax.tree.map(lambda x, i=i: x[i], data), R, K0)
        for field in ("status",):
            np.testing.assert_array_equal(getattr(batched, field)[i], getattr(alone, field))
        for field in ("K", "P"):  # batched kernels may round differently: agree to roundoff
            assert np.max(rel(getattr(batched, field)[i], getattr(alone, field))) < 1e-10
    # The rank-revealing solve, started from the QR answer (the learner's K0 is only the first
    # policy evaluated; the data were taken under K = 0), stays there.
    first = jax.tree.map(lambda x: x[:1, :1], data._replace(max_abs_state=None))._replace(
        max_abs_state=data.max_abs_state[:1]
    )
    svd = learner.learn(first, R, batched.K[:1, 0], method="svd", max_iters=2)
    np.testing.assert_array_equal(svd.stats.rank, UNKNOWNS)
    assert np.all(np.asarray(svd.identifiable))
    assert np.max(rel(svd.K[0, 0], batched.K[0, 0])) < 1e-7
    # The exact condition number bounds the diagonal estimate from above.
    assert float(svd.stats.cond[0, 0]) >= float(batched.stats.cond[0, 0]) * 0.999


def test_unknown_method_is_refused():
    params = jax.tree.map(lambda x: x[:1], rotorcraft.paper_followers())
    with pytest.raises(ValueError, match="method"):
        rfjax.learn_tracking(params, [0.1], key=jax.random.PRNGKey(0), method="normal-equations")


def test_bad_tracking_inputs_are_named():
    params = rotorcraft.paper_followers()
    with pytest.raises(ValueError, match="gammas"):
        rfjax.learn_tracking(params, [0.1, -1.0], key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="R: must be positive definite"):
        rfjax.learn_tracking(params, [0.1], key=jax.random.PRNGKey(0), R=np.diag([1, 1, 1, 0.0]))
    bad = rotorcraft.RotorcraftParams.from_array(np.where(np.arange(18) == 2, -1.0, params.stack()))
    with pytest.raises(ValueError, match="bx"):
        rfjax.learn_tracking(bad, [0.1], key=jax.random.PRNGKey(0))


def test_batches_are_evened_out_and_only_the_unsound_are_solved_again():
    # learn's fast path runs at most batch_size problems at a time, in the fewest batches evened
    # out (100 at 32: 4 of 25, no padded copies); then _redone solves again exactly the problems
    # whose fast answer does not stand, against a Python loop.
    rng = np.random.default_rng(2)

    def fast(a):
        return {"y": a[0] * 2.0 + a[1], "s": jnp.sum(a[1])}

    def slow(a):
        return {"y": a[0] - a[1], "s": jnp.prod(a[1])}

    for size, batch in ((1, 4), (5, 8), (7, 3), (100, 32)):
        args = (jnp.asarray(rng.normal(size=(size, 3))), jnp.asarray(rng.normal(size=(size, 3))))
        ours = learner._map_in_batches(fast, args, batch)
        for key, value in jax.lax.map(fast, args).items():
            np.testing.assert_allclose(ours[key], value, rtol=1e-15)
        sound = jnp.asarray(rng.random(size) < 0.6)
        redone = learner._redone(slow, ours, sound, args)
        for i in range(size):
            expected = (fast if sound[i] else slow)((args[0][i], args[1][i]))
            for key in expected:
                np.testing.assert_allclose(redone[key][i], expected[key], rtol=1e-15)
    jaxpr = str(jax.make_jaxpr(lambda a: learner._map_in_batches(fast, a, 32))((jnp.ones((100, 3)), jnp.ones((100, 3)))))
    assert "f64[4,25,3]" in jaxpr and "128" not in jaxpr


def test_condition_estimate_is_a_close_lower_bound_of_numpys():
    # Lanczos on TᵀT and on its inverse: each end a Ritz value, so never above the truth.
    # Sizes below the step count close the Krylov space early; a zero pivot is singular.
    rng = np.random.default_rng(3)
    estimate = jax.jit(jax.vmap(learner._triangular_cond))
    for p in (1, 2, 3, 5, 30, 120):
        triangles = []
        for decades in (0.0, 3.0, 8.0, 12.0):
            U, _ = np.linalg.qr(rng.standard_normal((p + 10, p)))
            V, _ = np.linalg.qr(rng.standard_normal((p, p)))
            T = np.linalg.qr((U * np.logspace(0.0, -decades, p)) @ V.T, mode="r")
            triangles.append(T / np.linalg.norm(T, axis=0))  # unit columns, as the learner's triangles
        if p == 5:
            triangles.append(np.triu(rng.standard_normal((5, 5))) * (1.0 - np.eye(5)[2]))  # a zero pivot
        got = np.asarray(estimate(jnp.asarray(np.stack(triangles))))
        exact = np.array([np.linalg.cond(T) for T in triangles[:4]])
        assert np.all((0.9 * exact <= got[:4]) & (got[:4] <= exact * (1.0 + 1e-9))), (p, got, exact)
        assert p != 5 or np.isinf(got[4])
