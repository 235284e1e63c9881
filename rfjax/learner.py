"""Algorithm 1: off-policy policy iteration by least squares on the data of eq. (28).

For the policy K^k being evaluated, every interval of every trajectory satisfies the
Bellman equation (28), written with its signs as in DESIGN §4::

    vech2(δ) · vech(D^k) + 2 ⟨Ixuᵀ - K^k Ixx, H⟩ = -Ic - ⟨K^kᵀ R K^k, Ixx⟩,   H = R K^{k+1}

(⟨·,·⟩ is the Frobenius product; B_fsᵀ D^k = -R K^{k+1}). The unknowns are vech(D^k),
n(n+1)/2 of them, and H, m n. The same data serve every iteration: only K^k changes.

Solving it soundly and fast. All data columns go into one matrix
Z = [vech2(δ) | vec(Ixuᵀ) | vech2(Ixx) | Ic], scaled to unit column norms and reduced by
one Householder QR, Z = Q R (never the normal equations, which would square a condition
number of 1e10). The residual of (28) is Z w(D, H; K) with w linear in (D, H), so
‖Z w‖ = ‖R w‖; the D block is eliminated exactly by back substitution in R's leading
triangle, which leaves for each iteration a small least-squares problem in H alone
(rows ≤ m n + n(n+1)/2 + 1, m n columns), again solved by QR. The expensive QR of the
data is done once per problem, not once per iteration.

Stopping. The relative change ‖K^{k+1} - K^k‖ / ‖K^{k+1}‖ falls to the data's noise
floor and stays there: ``tol`` must sit above that floor, and ``max_iters`` caps the
loop; ``status`` says which stop fired.
"""

from __future__ import annotations

import enum
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._vech import off_diagonal_weights, unvech, vech, vech_indices
from .rollout import BellmanData

DEFAULT_MAX_ITERS = 30
DEFAULT_TOL = 1e-9
# Directions below this (relative, after column scaling) count as missing. With singular
# values ("svd") truly absent directions sit at roundoff (~1e-15) and a single flight's
# weakest real ones near 1e-11; the triangular diagonals of "qr" reveal rank less sharply.
DEFAULT_RANK_RTOL = {"qr": 1e-10, "svd": 1e-13}
DIVERGENCE_LIMIT = 1e8  # |X| or ‖K‖ beyond this: the behaviour policy or the iteration diverged


class Status(enum.IntEnum):
    """Outcome of one learning problem, in order of precedence (highest last)."""

    CONVERGED = 0
    ITERATION_CAP = 1
    RANK_DEFICIENT = 2
    DIVERGED = 3
    NON_FINITE = 4


STATUS_NAMES = {s.value: s.name.lower().replace("_", "-") for s in Status}


def status_name(code) -> str:
    """Readable name of a status code: 'converged', 'iteration-cap', 'rank-deficient', ..."""
    return STATUS_NAMES[int(code)]


class LearnResult(NamedTuple):
    """Result of Algorithm 1 for one problem (shapes without batch axes)."""

    K: jax.Array  # [m, n]  learned gain, u = K X
    P: jax.Array  # [n, n]  value matrix D of the last evaluated policy
    iterations: jax.Array  # []  policy-iteration steps taken
    status: jax.Array  # []  a Status code; see status_name
    rank: jax.Array  # []  numerical rank of the Bellman regressor at the last step
    unknowns: jax.Array  # []  n(n+1)/2 + m n
    cond: jax.Array  # []  condition number of the column-scaled regressor (estimate for "qr")
    change: jax.Array  # []  last relative change of K
    history: jax.Array  # [max_iters + 1, m, n] K^0, K^1, ... (NaN after the last) if kept, else [0, m, n]
    identifiable: jax.Array  # [m, n] bool: entries of K the data determine (see learn)


def _data_matrix(data: BellmanData):
    """Columns of Z (one γ): vech2(δ), vec(Ixuᵀ), vech2(Ixx), Ic."""
    N, nv = data.delta_xx.shape
    n, m = data.int_xu.shape[-2:]
    w2 = off_diagonal_weights(n)
    U = jnp.swapaxes(data.int_xu, -1, -2).reshape(N, m * n)  # column a*n + q holds Ixu[q, a]
    return data.delta_xx * w2, U, data.int_xx * w2, data.int_cost[:, None]


def _column_scale(M):
    norms = jnp.linalg.norm(M, axis=0)
    return jnp.where(norms > 0, norms, 1.0)


def _lstsq_qr(M, b):
    """min ‖M x - b‖ by column scaling and Householder QR; also |diag R| for the rank estimate.

    The QR of [M | b] carries Qᵀb in its last column, so Q itself is never formed.
    """
    s = _column_scale(M)
    k = M.shape[1]
    Rb = jnp.linalg.qr(jnp.concatenate([M / s, b[:, None]], axis=1), mode="r")
    Rm = Rb[:k, :k]
    x = jsl.solve_triangular(Rm, Rb[:k, k], lower=False)
    return x / s, jnp.abs(jnp.diag(Rm))


def _policy_iteration(solve_gain, K0, R, cap, *, max_iters: int, tol, keep_history: bool):
    """K^{k+1} = R⁻¹ H(K^k) until the relative change is below ``tol`` or a stop fires.

    ``cap`` (traced, ≤ max_iters) bounds the steps; returns (K_last, K_evaluated_last,
    iterations, change, history).
    """
    m, n = K0.shape
    history = jnp.full((max_iters + 1 if keep_history else 0, m, n), jnp.nan, K0.dtype)
    if keep_history:
        history = history.at[0].set(K0)

    def step(state):
        K, _, it, _, history = state
        K_new = jnp.linalg.solve(R, solve_gain(K).reshape(m, n))
        change = jnp.linalg.norm(K_new - K) / jnp.maximum(jnp.linalg.norm(K_new), jnp.finfo(K.dtype).tiny)
        if keep_history:
            history = history.at[it + 1].set(K_new)
        return K_new, K, it + 1, change, history

    def keep_going(state):
        K, _, it, change, _ = state
        sane = jnp.all(jnp.isfinite(K)) & (jnp.linalg.norm(K) < DIVERGENCE_LIMIT)
        return (it < cap) & (change > tol) & sane

    state = (K0, K0, jnp.asarray(0), jnp.asarray(jnp.inf, K0.dtype), history)
    return jax.lax.while_loop(keep_going, step, state)


def _status(finite, diverged, rank, unknowns, change, tol, K):
    status = jnp.where(change <= tol, Status.CONVERGED, Status.ITERATION_CAP)
    status = jnp.where(rank < unknowns, Status.RANK_DEFICIENT, status)
    diverged = diverged | (jnp.linalg.norm(K) >= DIVERGENCE_LIMIT)
    status = jnp.where(diverged, Status.DIVERGED, status)
    status = jnp.where(finite & jnp.all(jnp.isfinite(K)), status, Status.NON_FINITE)
    return status.astype(jnp.int32)


def _symmetric_rows(cols, n: int):
    """Row r of ``cols [r, nv]`` is vech2(S_r) of a symmetric S_r; returns S_r[p, q] at ``[p, r, q]``.

    The layout makes ⟨S_r, Kᵀ H⟩'s coefficient of H one matrix product, K @ ·, for all rows.
    Built by a gather (a scatter, as in unvech, is much slower on CPU).
    """
    rows, cols_ = vech_indices(n)
    position = np.zeros((n, n), dtype=np.int32)
    position[rows, cols_] = position[cols_, rows] = np.arange(rows.size)
    full = jnp.take(cols / off_diagonal_weights(n), position.reshape(-1), axis=1)  # [r, n*n]
    return jnp.swapaxes(full.reshape(-1, n, n), 0, 1)


def _gain_terms(cols, S_rows, K, R):
    """The K-dependent parts of eq. (28) for rows vech2(S_r) in ``cols [r, nv]``.

    Returns the coefficient of vec(H) in ⟨K S_r, H⟩ (``[r, m n]``, column a*n + q) and
    ⟨KᵀRK, S_r⟩ (``[r]``); ``S_rows = _symmetric_rows(cols, n)``.
    """
    m, n = K.shape
    coeff = (K @ S_rows.reshape(n, -1)).reshape(m, -1, n)  # [a, r, q]
    return jnp.swapaxes(coeff, 0, 1).reshape(-1, m * n), cols @ vech(K.T @ R @ K)


def _finite_data(data: BellmanData):
    Z = jnp.concatenate(_data_matrix(data), axis=1)
    finite = jnp.all(jnp.isfinite(Z)) & jnp.isfinite(data.max_abs_state)
    return jnp.where(finite, Z, 0.0), finite


def _learn_qr(data: BellmanData, R, K0, *, max_iters, tol, rank_rtol, keep_history):
    """One problem, one γ, by the reduced QR scheme of the module docstring."""
    nv = data.delta_xx.shape[-1]
    m, n = K0.shape
    Z, finite = _finite_data(data)
    s = _column_scale(Z)
    Rz = jnp.linalg.qr(Z / s, mode="r")
    R11, R12 = Rz[:nv, :nv], Rz[:nv, nv:]
    G = Rz[nv:, nv:] * s[nv:]  # G w_rest = R22 (s ⊙ w_rest)
    G_U, G_I, g_c = G[:, : m * n], G[:, m * n : m * n + nv], G[:, -1]
    G_rows = _symmetric_rows(G_I, n)

    def reduced_problem(K):
        coeff, quad = _gain_terms(G_I, G_rows, K, R)
        return 2.0 * (G_U - coeff), -(quad + g_c)

    r11 = jnp.abs(jnp.diag(R11))
    value_rank = jnp.sum(r11 > rank_rtol * jnp.max(r11))
    # Without a full-rank value block the elimination of D is meaningless: do not iterate.
    cap = jnp.where(value_rank == nv, max_iters, 0)
    K, K_eval, it, change, history = _policy_iteration(
        lambda K: _lstsq_qr(*reduced_problem(K))[0], K0, R, cap, max_iters=max_iters, tol=tol, keep_history=keep_history
    )
    h, ra = _lstsq_qr(*reduced_problem(K_eval))
    rank = value_rank + jnp.sum(ra > rank_rtol * jnp.max(ra))
    diag = jnp.concatenate([r11, ra])
    cond = jnp.max(diag) / jnp.min(diag)
    # D^k by back substitution: R11 (s_D ⊙ θ_D) = -R12 (s_rest ⊙ w_rest).
    sym = -2.0 * K_eval.T @ h.reshape(m, n) + K_eval.T @ R @ K_eval
    w_rest = jnp.concatenate([2.0 * h, vech(0.5 * (sym + sym.T)), jnp.ones(1)])
    theta = jsl.solve_triangular(R11, -R12 @ (s[nv:] * w_rest), lower=False) / s[:nv]
    unknowns = nv + m * n
    status = _status(finite, data.max_abs_state > DIVERGENCE_LIMIT, rank, unknowns, change, tol, K)
    identifiable = jnp.broadcast_to(rank == unknowns, (m, n))
    return _result(K, unvech(theta, n), it, status, rank, unknowns, cond, change, history, identifiable)


def _learn_svd(data: BellmanData, R, K0, *, max_iters, tol, rank_rtol, keep_history):
    """One problem, one γ: minimum-norm least squares on the full regressor, by SVD.

    Slower than "qr" (an SVD of the N × (n(n+1)/2 + m n) regressor per iteration) but
    rank-revealing: with rank-deficient data it still returns the entries of K that the
    data determine, and says which they are.
    """
    nv = data.delta_xx.shape[-1]
    m, n = K0.shape
    Z, finite = _finite_data(data)
    Dcols, U, Icols, cost = Z[:, :nv], Z[:, nv : nv + m * n], Z[:, nv + m * n : -1], Z[:, -1]
    I_rows = _symmetric_rows(Icols, n)

    def regressor(K):
        coeff, quad = _gain_terms(Icols, I_rows, K, R)
        M = jnp.concatenate([Dcols, 2.0 * (U - coeff)], axis=1)
        return M, -(cost + quad)

    def min_norm(K):
        M, b = regressor(K)
        s = _column_scale(M)
        Us, sv, Vt = jnp.linalg.svd(M / s, full_matrices=False)
        keep = sv > rank_rtol * sv[0]
        x = Vt.T @ (jnp.where(keep, (Us.T @ b) / jnp.where(keep, sv, 1.0), 0.0))
        return x / s, sv, Vt, keep

    cap = jnp.asarray(max_iters)
    K, K_eval, it, change, history = _policy_iteration(
        lambda K: min_norm(K)[0][nv:], K0, R, cap, max_iters=max_iters, tol=tol, keep_history=keep_history
    )
    theta, sv, Vt, keep = min_norm(K_eval)
    rank = jnp.sum(keep)
    cond = sv[0] / sv[-1]
    # An unknown is determined by the data iff its unit vector lies in the row space.
    null_weight = jnp.sum(jnp.where(keep[:, None], 0.0, Vt**2), axis=0)
    identifiable = (null_weight[nv:] < 1e-12).reshape(m, n)
    unknowns = nv + m * n
    status = _status(finite, data.max_abs_state > DIVERGENCE_LIMIT, rank, unknowns, change, tol, K)
    return _result(K, unvech(theta[:nv], n), it, status, rank, unknowns, cond, change, history, identifiable)


def _result(K, P, it, status, rank, unknowns, cond, change, history, identifiable):
    bad = status == Status.NON_FINITE
    return LearnResult(
        K=jnp.where(bad, jnp.nan, K),
        P=jnp.where(bad, jnp.nan, P),
        iterations=it.astype(jnp.int32),
        status=status,
        rank=rank.astype(jnp.int32),
        unknowns=jnp.asarray(unknowns, jnp.int32),
        cond=cond,
        change=change,
        history=history,
        identifiable=identifiable,
    )


_METHODS = {"qr": _learn_qr, "svd": _learn_svd}


@partial(jax.jit, static_argnames=("max_iters", "method", "keep_history"))
def learn(
    data: BellmanData,
    R,
    K0,
    *,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol=DEFAULT_TOL,
    rank_rtol=None,
    method: str = "qr",
    keep_history: bool = False,
) -> LearnResult:
    """Algorithm 1 on collected data, for every problem and every discount factor.

    ``data`` has batch axes ``[...]`` in front of its own ``[G, N, ...]`` (as returned by a
    vmapped :func:`rfjax.rollout.collect`); ``R [..., m, m]`` and ``K0 [..., m, n]`` (the
    behaviour policy, also the first policy evaluated) broadcast against ``[...]``. The
    result has shape ``[..., G]`` in front of its fields' own shapes. Nothing of the model
    is used: only the data, the input weight R and K0.

    ``rank_rtol``: relative threshold of the rank decision (default per method, see
    DEFAULT_RANK_RTOL). ``method="qr"`` (default) is the fast reduced-QR scheme, whose ``cond`` is an estimate
    from the triangular factors' diagonals and whose ``identifiable`` is all-True exactly
    when the data have full rank; ``method="svd"`` is the rank-revealing minimum-norm
    solve, exact ``cond`` and per-entry ``identifiable``. Problems are independent: one
    whose data are rank-deficient, diverged or non-finite gets its status and leaves the
    others as if solved alone.
    """
    if method not in _METHODS:
        raise ValueError(f"learn: method must be one of {tuple(_METHODS)}, got {method!r}")
    rank_rtol = DEFAULT_RANK_RTOL[method] if rank_rtol is None else rank_rtol
    solve = partial(_METHODS[method], max_iters=max_iters, keep_history=keep_history)
    batch = data.max_abs_state.shape
    size, gammas = math.prod(batch), data.delta_xx.shape[len(batch)]
    m, n = jnp.shape(K0)[-2:]
    R = jnp.broadcast_to(R, batch + (m, m))
    K0 = jnp.broadcast_to(K0, batch + (m, n))
    tol = jnp.broadcast_to(jnp.asarray(tol, jnp.float64), batch)
    rank_rtol = jnp.broadcast_to(jnp.asarray(rank_rtol, jnp.float64), batch)

    def per_gamma(x):  # [..., G, *s] -> [size G, *s]
        return x.reshape((size * gammas,) + x.shape[len(batch) + 1 :])

    def per_problem(x):  # [..., *s] -> [size G, *s], repeated for each γ
        shape = x.shape[len(batch) :]
        return jnp.broadcast_to(x.reshape((size, 1) + shape), (size, gammas) + shape).reshape((size * gammas,) + shape)

    def one(args):
        dxx, ixx, ixu, ic, peak, R, K0, tol, rank_rtol = args
        return solve(BellmanData(dxx, ixx, ixu, ic, None, peak), R, K0, tol=tol, rank_rtol=rank_rtol)

    fields = (data.delta_xx, data.int_xx, data.int_xu, data.int_cost)
    args = tuple(map(per_gamma, fields)) + tuple(map(per_problem, (data.max_abs_state, R, K0, tol, rank_rtol)))
    # One (problem, γ) at a time rather than one vmapped batch: on CPU each keeps its working
    # set in cache, which is faster (bench/README.md), and every LAPACK call stays unbatched
    # (batched QR inside a multi-device shard_map can hang, DESIGN §6).
    out = jax.lax.map(one, args)
    return jax.tree.map(lambda x: x.reshape(batch + (gammas,) + x.shape[1:]), out)
