"""The output regulator from data: K_f at γ = 0 and the solution (Π, Γ) of eq. (8), model-free (DESIGN §7).

For one follower, with the augmented state z = [x; ς] and the data of eq. (28) at γ = 0
(:class:`rfjax.data.BellmanData`; nothing of A, B or A_s):

1. The start. Policy iteration on the follower's own block of the data (x alone, cost
   yᵀ Q y with y = C x) at a discount γ > 0, from K = 0 (admissible: A − γ/2 I is
   Hurwitz for a marginally stable plant), gives a stabilising K_f(γ) when γ < γ_c.
2. The undiscounted gain. Policy iteration at γ = 0 from that start gives K_f, the
   optimal gain of the follower's CARE, and its value matrix P (BᵀP = −R K_f).
3. The Sylvester map S(X) = X A_s − A X on a basis of {X : C X = C_s}: X_1 = C⁺ C_s and
   X_j = N_a e_bᵀ (N_a the columns of an orthonormal basis of ker C). With x̄ = x − X ς,
   ẋ̄ = A x̄ + B u − S(X) ς, so along every interval of the undiscounted data::

       x̄ᵀ P x̄ |_t^{t+T} + ∫ x̄ᵀ (Q̄ − K_fᵀ R K_f) x̄ + 2 ∫ uᵀ R K_f x̄ = −2 ∫ x̄ᵀ W ς,   W = P S(X)

   (Q̄ = Cᵀ Q C): one linear least-squares problem in W [n, r] per basis element.
4. The regulator equations (8), A Π + B Γ = Π A_s, C Π = C_s, as S(Π) = B Γ with
   Π = X_1 + Σ_j α_j X_j; multiplied by P (P B = −K_fᵀ R)::

       Σ_j α_j W_j + K_fᵀ R Γ = −W_1

   a square system of n r equations in the (n − p) r coefficients α and the m r entries
   of Γ. The law (9), u = K_f (x − Π ς) + Γ ς, is the augmented gain [K_f, Γ − K_f Π].

Known to the learner: C and C_s (which states and which leader entries are the outputs;
they give the basis), Q and R; the data hold x, u and ς only. Nothing of A, B or A_s.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._vech import off_diagonal_weights, unvech, vech, vech_indices
from .data import BellmanData
from .learner import (
    DEFAULT_ACCURACY,
    DEFAULT_MAX_ITERS,
    DEFAULT_TOL,
    LearnResult,
    Status,
    _column_scale,
    _min_norm,
    _noise_level,
    _triangular_cond,
    default_rank_rtol,
    learn,
)

__all__ = [
    "RegulatorResult",
    "RegulatorStats",
    "follower_data",
    "learn_regulator",
    "regulator_from_data",
    "solution_basis",
]


class RegulatorStats(NamedTuple):
    """Diagnostics of the Sylvester-map and regulator-equation steps, from the data (shapes without batch axes)."""

    sylvester_rank: jax.Array  # []  smallest rank over the basis of the regressors ∫ x̄ ςᵀ (column-scaled)
    sylvester_unknowns: jax.Array  # []  n r entries of each W
    sylvester_cond: jax.Array  # []  largest condition number of those regressors
    sylvester_residual: jax.Array  # []  largest relative residual of the fits
    regulator_rank: jax.Array  # []  numerical rank of the (α, Γ) system (n r unknowns)
    regulator_cond: jax.Array  # []  its condition number (column-scaled)
    error_estimate: jax.Array  # []  estimated relative error of Π and of Γ, the larger


class RegulatorResult(NamedTuple):
    """The learned output regulator of one follower (shapes without batch axes)."""

    K_f: jax.Array  # [m, n]  undiscounted optimal gain, u = K_f x (negative feedback included)
    Pi: jax.Array  # [n, r]  Π of eq. (8): the steady state x = Π ς
    Gamma: jax.Array  # [m, r]  Γ of eq. (8): the steady-state input u = Γ ς
    status: jax.Array  # []  a Status code: the worst of the start, the gain and the regulator steps
    stats: RegulatorStats
    gain: LearnResult  # policy iteration at γ = 0 (K_f, its value matrix P, its verdict)
    start: LearnResult | None  # policy iteration at the start's γ > 0, or None when K0 was given

    @property
    def K(self) -> jax.Array:
        """Law (9), u = K_f (x − Π ς) + Γ ς, as an augmented gain [K_f, Γ − K_f Π], shape ``[..., m, n + r]``."""
        return jnp.concatenate([self.K_f, self.Gamma - self.K_f @ self.Pi], -1)


def solution_basis(C, C_s) -> jax.Array:
    """``[1 + (n − p) r, n, r]``: X_1 = C⁺ C_s, then X_j = N_a e_bᵀ, an orthonormal basis of {X : C X = 0}.

    ``C [p, n]`` of full row rank, ``C_s [p, r]``. Every X_1 + Σ α_j X_j solves C X = C_s.
    """
    p, n = C.shape
    r = C_s.shape[-1]
    U, s, Vt = jnp.linalg.svd(C, full_matrices=True)
    particular = Vt[:p].T @ ((U.T @ C_s) / s[:, None])
    kernel = Vt[p:].T  # [n, n - p]
    unit = jnp.eye(r, dtype=C.dtype)
    homogeneous = (kernel.T[:, None, :, None] * unit[None, :, None, :]).reshape(-1, n, r)
    return jnp.concatenate([particular[None], homogeneous])


def _x_block_positions(n: int, n_total: int) -> np.ndarray:
    """Positions, in the vech of a [n_total, n_total] matrix, of the entries of its leading [n, n] block (vech order)."""
    rows, cols = vech_indices(n_total)
    position = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(rows, cols))}
    return np.array([position[(int(i), int(j))] for i, j in zip(*vech_indices(n))])


def follower_data(data: BellmanData, C, Q) -> BellmanData:
    """The data of the follower's own state x (the first n = C.shape[-1] coordinates of z = [x; ς]).

    Same layout as ``data`` (batch axes, then ``[G, N, ...]``); the cost becomes
    ∫ e^{-γ(τ-t)} yᵀ Q y with y = C x, from the recorded ∫ x xᵀ: ẋ = A x + B u does not
    involve ς, so these are the data of eq. (28) for the follower's LQR problem, whose
    gain is K_f (the D11 block of the tracking ARE (16) solves the same equation (18)).
    """
    n = C.shape[-1]
    n_total = data.int_xu.shape[-2]
    keep = _x_block_positions(n, n_total)
    Q_bar = jnp.swapaxes(C, -1, -2) @ Q @ C
    weights = vech(Q_bar) * off_diagonal_weights(n)  # ⟨Q̄, Ixx⟩ = vech2(Ixx) · vech(Q̄)
    int_xx = data.int_xx[..., keep]
    batch = data.max_abs_state.shape
    int_cost = jnp.einsum("...gkv,...v->...gk", int_xx, jnp.broadcast_to(weights, batch + weights.shape[-1:]))
    return BellmanData(data.delta_xx[..., keep], int_xx, data.int_xu[..., :n, :], int_cost, data.gamma, data.max_abs_state)


def _quadratic(M, Z, X, n: int):
    """⟨Tᵀ M T, Z_k⟩ for T = [I, −X], symmetric ``M [n, n]`` and ``Z [N, n + r, n + r]``: ``[N]``."""
    Zxx, Zxs, Zss = Z[:, :n, :n], Z[:, :n, n:], Z[:, n:, n:]
    MX = M @ X
    return jnp.einsum("ij,kij->k", M, Zxx) - 2.0 * jnp.einsum("ij,kij->k", MX, Zxs) + jnp.einsum("ij,kij->k", X.T @ MX, Zss)


class _Fit(NamedTuple):
    W: jax.Array  # [n, r]
    rank: jax.Array
    cond: jax.Array
    residual: jax.Array  # relative
    noise: jax.Array  # the rows' error level σ (at its upper confidence bound)
    T: jax.Array  # [n r, n r]  the fit's triangle, column-scaled: Cov(vec δW) = σ² diag(1/c) (TᵀT)⁻¹ diag(1/c)
    scale: jax.Array  # [n r]  its column norms c


class _Reduced(NamedTuple):
    """The columns every Sylvester regressor is made of, D = [vec ∫ x ςᵀ | vech ∫ ς ςᵀ] = Q_D R_D, reduced once.

    ∫ x̄ ςᵀ = ∫ x ςᵀ − X ∫ ς ςᵀ is a linear image of D's columns for every X, so the rows
    of R_D stand in for the data rows (the same least-squares problem, exactly): each basis
    element's fit is a QR of at most n r + r(r+1)/2 rows instead of N.
    """

    Q: jax.Array  # [N, k]  Q_D, k = min(N, n r + r(r+1)/2)
    Ixs: jax.Array  # [k, n, r]  the rows of R_D, as ∫ x ςᵀ
    Iss: jax.Array  # [k, r, r]  ... and as ∫ ς ςᵀ


def _reduce(Izz, n: int) -> _Reduced:
    N, r = Izz.shape[0], Izz.shape[-1] - n
    D = jnp.concatenate([Izz[:, :n, n:].reshape(N, n * r), vech(Izz[:, n:, n:])], axis=1)
    Q, R = jnp.linalg.qr(D)
    return _Reduced(Q, R[:, : n * r].reshape(-1, n, r), unvech(R[:, n * r :], r))


def _sylvester_fit(delta, Izz, Izu, reduced: _Reduced, P, K, R, Q_bar, X, rtol) -> _Fit:
    """W = P S(X) from the undiscounted data of one problem (step 3 of the module docstring)."""
    n, r = X.shape
    N = Izz.shape[0]
    G = (reduced.Ixs - X @ reduced.Iss).reshape(-1, n * r)  # ∫ x̄ ςᵀ (row-major vec) on the rows of R_D
    Ixbar_u = Izu[:, :n, :] - X @ Izu[:, n:, :]  # ∫ x̄ uᵀ
    rho = _quadratic(P, delta, X, n) + _quadratic(Q_bar - K.T @ R @ K, Izz, X, n)
    rho = rho + 2.0 * jnp.einsum("ia,kia->k", K.T @ R, Ixbar_u)
    b = -0.5 * rho
    b_range = reduced.Q.T @ b
    unreachable = jnp.linalg.norm(b - reduced.Q @ b_range)  # the part of b outside D's range: no W reaches it
    c = _column_scale(G)
    Rg = jnp.linalg.qr(jnp.concatenate([G / c, b_range[:, None]], axis=1), mode="r")
    p = n * r
    # Fewer rows than unknowns leaves a short triangle: pad with equations 0 = 0.
    Rg = jnp.zeros((p + 1, p + 1), G.dtype).at[: Rg.shape[0]].set(Rg)
    T, rhs = Rg[:p, :p], Rg[:p, p]
    residual = jnp.sqrt(Rg[p, p] ** 2 + unreachable**2)
    estimate = _triangular_cond(T)

    def full_rank():
        return jsl.solve_triangular(T, rhs, lower=False), jnp.asarray(p), estimate

    def by_svd():
        w, sv, _, keep = _min_norm(T, rhs, rtol)
        return w, jnp.sum(keep), sv[0] / sv[-1]

    w, rank, cond = jax.lax.cond(estimate < 0.1 / rtol, full_rank, by_svd)
    dof = N - rank
    sigma = _noise_level(residual, dof)
    return _Fit((w / c).reshape(n, r), rank, cond, residual / jnp.maximum(jnp.linalg.norm(b), 1e-300), sigma, T, c)


def _regulator_problem(data: BellmanData, P, K, R, Q_bar, basis, gain_error, rtol):
    """Steps 3 and 4 of the module docstring for one problem: ``(Π, Γ, RegulatorStats)``."""
    n_total = data.int_xu.shape[-2]
    m, n = K.shape
    r = n_total - n
    delta, Izz = unvech(data.delta_xx, n_total), unvech(data.int_xx, n_total)
    reduced = _reduce(Izz, n)
    fits = jax.lax.map(lambda X: _sylvester_fit(delta, Izz, data.int_xu, reduced, P, K, R, Q_bar, X, rtol), basis)
    # Σ_j α_j W_j + K_fᵀ R Γ = −W_1, unknowns θ = (α, vec Γ).
    KtR = K.T @ R
    gamma_columns = (KtR[:, None, :, None] * jnp.eye(r, dtype=K.dtype)[None, :, None, :]).reshape(n * r, m * r)
    M = jnp.concatenate([fits.W[1:].reshape(-1, n * r).T, gamma_columns], axis=1)
    rhs = -fits.W[0].reshape(-1)
    s = _column_scale(M)
    theta_c, sv, Vt, keep = _min_norm(M / s, rhs, default_rank_rtol(n * r, n * r))
    theta = theta_c / s
    alpha, Gamma = theta[: basis.shape[0] - 1], theta[basis.shape[0] - 1 :].reshape(m, r)
    Pi = basis[0] + jnp.einsum("j,jnr->nr", alpha, basis[1:])
    # First-order error, as the learner's: each fit's rows err independently at the level its
    # residual shows, Cov(vec δW_i) = σ_i² F_i F_iᵀ; the right-hand side moves by
    # δb = −δW_1 − Σ_j α_j δW_j (+ K_f's error, δK_fᵀ R Γ, taken in a random direction of the
    # size the gain's verdict estimates), and θ by M⁺ δb.
    inverse = (Vt.T * jnp.where(keep, 1.0 / jnp.where(keep, sv, 1.0), 0.0)) / s[:, None]  # M⁺, unscaled
    split = basis.shape[0] - 1
    weight = jnp.concatenate([jnp.ones(1, K.dtype), alpha]) * fits.noise  # c_i σ_i

    def amplified(T, c):  # M⁺ diag(1/c) T⁻¹, by a triangular solve: its rows' squared norms
        Y = jsl.solve_triangular(T, (inverse / c[None, :]).T, trans="T", lower=False)
        return jnp.sum(Y**2, axis=0)

    spread = jnp.sum(weight[:, None] ** 2 * jax.lax.map(lambda args: amplified(*args), (fits.T, fits.scale)), axis=0)
    spread = jnp.where(jnp.isfinite(spread), spread, jnp.inf)  # E(δθ_j²) from the fits; inf where a fit lacks rank

    gain_term = gain_error * jnp.linalg.norm(K) * jnp.linalg.norm(R @ Gamma) / jnp.sqrt(n * r)
    tiny = jnp.finfo(K.dtype).tiny
    error_Pi = jnp.sqrt(jnp.sum(spread[:split]) + (jnp.linalg.norm(inverse[:split]) * gain_term) ** 2)
    error_Gamma = jnp.sqrt(jnp.sum(spread[split:]) + (jnp.linalg.norm(inverse[split:]) * gain_term) ** 2)
    error_Pi = error_Pi / jnp.maximum(jnp.linalg.norm(Pi), tiny)
    error_Gamma = error_Gamma / jnp.maximum(jnp.linalg.norm(Gamma), tiny)
    roundoff = jnp.finfo(K.dtype).eps * sv[0] / jnp.min(jnp.where(keep, sv, jnp.inf))
    stats = RegulatorStats(
        sylvester_rank=jnp.min(fits.rank).astype(jnp.int32),
        sylvester_unknowns=jnp.asarray(n * r, jnp.int32),
        sylvester_cond=jnp.max(fits.cond),
        sylvester_residual=jnp.max(fits.residual),
        regulator_rank=jnp.sum(keep).astype(jnp.int32),
        regulator_cond=sv[0] / sv[-1],
        error_estimate=jnp.sqrt(jnp.maximum(error_Pi, error_Gamma) ** 2 + roundoff**2),
    )
    return Pi, Gamma, stats


def _take_gamma(data: BellmanData, index: int) -> BellmanData:
    """The data of one discount factor, keeping a G axis of length 1."""
    axis = data.max_abs_state.ndim
    pick = partial(jax.lax.slice_in_dim, start_index=index, limit_index=index + 1, axis=axis)
    return BellmanData(*(pick(x) for x in data[:5]), data.max_abs_state)


def _squeeze_gamma(result, axis: int):
    return jax.tree.map(lambda x: jnp.squeeze(x, axis), result)


@jax.jit
def _regulators(data: BellmanData, C, C_s, Q, R, gain: LearnResult, start_status, accuracy):
    """Steps 3 and 4 for every problem of ``data`` (the undiscounted entry, no G axis) and the combined status."""
    batch = data.max_abs_state.shape
    axis = len(batch)
    m, n = gain.K.shape[-2:]
    p = C.shape[-2]
    size = math.prod(batch)

    def flat(x, tail):
        return jnp.broadcast_to(x, batch + tail).reshape((size,) + tail)

    r = C_s.shape[-1]
    C_b, Cs_b = flat(C, (p, n)), flat(C_s, (p, r))
    Q_bar = flat(jnp.swapaxes(C, -1, -2) @ Q @ C, (n, n))
    rows = data.delta_xx.shape[-2]
    rtol = default_rank_rtol(rows, n * r)

    def one(args):
        data, P, K, R, Q_bar, C, C_s, gain_error = args
        return _regulator_problem(data, P, K, R, Q_bar, solution_basis(C, C_s), gain_error, rtol)

    args = (
        jax.tree.map(lambda x: x.reshape((size,) + x.shape[axis:]), data._replace(gamma=None)),
        flat(gain.P, (n, n)), flat(gain.K, (m, n)), flat(R, (m, m)), Q_bar, C_b, Cs_b, flat(gain.stats.error_estimate, ()),
    )  # fmt: skip
    # One problem at a time, as in the learner: every LAPACK call stays unbatched and in cache.
    Pi, Gamma, stats = jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), jax.lax.map(one, args))
    status = jnp.maximum(gain.status, start_status)
    regulator_status = jnp.where(~(stats.error_estimate <= accuracy), Status.ILL_CONDITIONED, Status.CONVERGED)  # NaN too
    determined = (stats.sylvester_rank == stats.sylvester_unknowns) & (stats.regulator_rank == n * r)
    regulator_status = jnp.where(determined, regulator_status, Status.RANK_DEFICIENT)
    finite = jnp.all(jnp.isfinite(Pi), axis=(-2, -1)) & jnp.all(jnp.isfinite(Gamma), axis=(-2, -1))
    regulator_status = jnp.where(finite, regulator_status, Status.NON_FINITE)
    return Pi, Gamma, stats, jnp.maximum(status, regulator_status).astype(jnp.int32)


def learn_regulator(
    data: BellmanData,
    C,
    C_s,
    Q,
    R,
    K0=None,
    *,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol=DEFAULT_TOL,
    accuracy=DEFAULT_ACCURACY,
) -> RegulatorResult:
    """The output regulator of every problem from its data: K_f (γ = 0), Π and Γ of eq. (8), and the verdict.

    ``data``: :class:`~rfjax.data.BellmanData` of the augmented state z = [x; ς]
    (``n + r`` coordinates, x first), batch axes ``[...]`` in front of ``[G, N, ...]``;
    one of its discount factors must be 0 (the same index for every problem). ``C [..., p, n]``
    and ``C_s [..., p, r]``: the output maps, e = C x − C_s ς; ``Q [p, p]`` and
    ``R [..., m, m]``: the weights. ``K0 [..., m, n]``: a stabilising start for the
    undiscounted policy iteration; by default it is learned from K = 0 at the first
    discount factor of the data that is > 0 (admissible when the plant is at worst
    marginally stable, and stabilising below γ_c). Host-side entry (it reads
    ``data.gamma``); the work is one compiled call.

    Returns a :class:`RegulatorResult` with batch ``[...]``. ``status`` is the worst
    (:class:`~rfjax.learner.Status` precedence) of the start's and the gain's policy
    iteration (``not-admissible`` for a start that does not stabilise), ``rank-deficient``
    when a Sylvester regressor or the (α, Γ) system lacks rank, and ``ill-conditioned``
    when the estimated error of Π or Γ exceeds ``accuracy``.
    """
    gamma = np.asarray(data.gamma)
    batch = data.max_abs_state.shape
    if gamma.shape[:-1] != batch:
        raise ValueError(f"data.gamma: must have shape [..., G] = {batch} + [G], got {gamma.shape}")
    zeros = np.flatnonzero(np.all(gamma.reshape(-1, gamma.shape[-1]) == 0.0, axis=0))
    if zeros.size == 0:
        raise ValueError(
            f"data.gamma: the regulator needs undiscounted data, a discount factor 0 for every problem; got {gamma}"
        )
    C, C_s, Q, R = (jnp.asarray(x, jnp.float64) for x in (C, C_s, Q, R))
    n, r, p = C.shape[-1], C_s.shape[-1], C.shape[-2]
    if data.int_xu.shape[-2] != n + r or C_s.shape[-2] != C.shape[-2]:
        raise ValueError(
            f"C, C_s: the data's state has {data.int_xu.shape[-2]} coordinates, C {C.shape} and C_s {C_s.shape} "
            f"need [p, n] and [p, r] with n + r = {data.int_xu.shape[-2]}"
        )
    if np.any(np.linalg.matrix_rank(np.asarray(C)) < p):
        raise ValueError(f"C: must have full row rank (independent outputs), got {np.asarray(C)}")
    if Q.shape[-2:] != (p, p):
        raise ValueError(f"Q: must be [p, p] = [{p}, {p}] (it weighs the output error), got shape {Q.shape}")
    if R.ndim < 2 or R.shape[-1] != R.shape[-2] or R.shape[-1] != data.int_xu.shape[-1]:
        raise ValueError(f"R: must be [..., m, m] with m = {data.int_xu.shape[-1]} inputs, got shape {R.shape}")
    start_index = None
    if K0 is None:
        positive = np.flatnonzero(np.all(gamma.reshape(-1, gamma.shape[-1]) > 0.0, axis=0))
        if positive.size == 0:
            raise ValueError("K0: not given, and the data hold no discount factor > 0 to learn a stabilising start from")
        start_index = int(positive[0])
        K0 = jnp.zeros(R.shape[-1:] + (n,))
    if jnp.shape(K0)[-2:] != (R.shape[-1], n):
        raise ValueError(f"K0: must be [..., m, n] = [..., {R.shape[-1]}, {n}], got {jnp.shape(K0)}")
    return regulator_from_data(
        data, C, C_s, Q, R, jnp.asarray(K0, jnp.float64), start_index=start_index, zero_index=int(zeros[0]),
        max_iters=max_iters, tol=tol, accuracy=accuracy,
    )  # fmt: skip


def regulator_from_data(
    data: BellmanData, C, C_s, Q, R, K0, *, start_index, zero_index: int, max_iters: int, tol, accuracy
) -> RegulatorResult:
    """:func:`learn_regulator` without its checks, usable inside ``jax.jit`` (and ``shard_map``).

    The discount factors' positions in the data are given, not read: ``zero_index`` (γ = 0) and
    ``start_index`` (the start's γ > 0, from K0; or None to start the undiscounted policy
    iteration from K0 itself). Arguments as checked by :func:`learn_regulator`.
    """
    x_data = follower_data(data, C, Q)
    axis = data.max_abs_state.ndim
    options = dict(max_iters=max_iters, tol=tol, accuracy=accuracy)
    # The learner's own compiled call, shared by the start and the gain (same shapes).
    start = None
    if start_index is not None:
        start = _squeeze_gamma(learn(_take_gamma(x_data, start_index), R, K0, **options), axis)
        K0 = start.K
    gain = _squeeze_gamma(learn(_take_gamma(x_data, zero_index), R, K0, **options), axis)
    undiscounted = jax.tree.map(lambda x: jnp.squeeze(x, axis) if x.ndim > axis else x, _take_gamma(data, zero_index))
    start_status = start.status if start is not None else jnp.zeros_like(gain.status)
    Pi, Gamma, stats, status = _regulators(
        undiscounted, C, C_s, Q, R, gain, start_status, jnp.asarray(accuracy, jnp.float64)
    )
    return RegulatorResult(gain.K, Pi, Gamma, status, stats, gain, start)
