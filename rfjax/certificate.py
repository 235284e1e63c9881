"""Stability certificate of any gain from the data of eq. (28), and the critical discount from data (DESIGN §8).

For a gain K on the plant's own states x (the leading ``s`` states of the recorded X) and
any PD weight W, policy evaluation of K at a discount γ_e solves the Lyapunov equation

    (A + B K - γ_e/2 I)ᵀ P + P (A + B K - γ_e/2 I) + W = 0,

and P ≻ 0 exactly when max Re λ(A + B K) < γ_e/2 (for γ_e below that, P is indefinite).
The data recorded at any one discount γ0 evaluate K at every γ_e: for every symmetric P,

    vech2(δ)·vech(P) = ⟨L(P) - γ0 P, Ixx⟩ + 2⟨P B, Ixu - Ixx Kᵀ⟩,    L(P) = (A + B K)ᵀ P + P (A + B K),

so the Bellman rows of eq. (28) (Ixx, Ixu and δ on x only) determine, by one least-squares
solve, the closed loop's Lyapunov operator L̂ on vech(P), whose eigenvalues are the sums
λ_i + λ_j of eigenvalues of A + B K; its columns at P = e_i e_iᵀ hold the rows of A + B K,
whose eigenvalues give the estimate of the abscissa. The bracket around it comes from
Lyapunov certificates: P(γ_e) = -(L̂ - γ_e)⁻¹ vech(W) is
tested at discounts on both sides of the estimate, λ_min(P) against its error read off the
rows' residual (the learner's error model, :mod:`rfjax.learner`). Near the boundary
L̂ - γ_e is singular and no test decides: that is the band.

Nothing of the model enters: only the data and K.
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

from ._vech import off_diagonal_weights, unvech, vech, vech_indices, vech_size
from .data import BellmanData, at_smallest_discount
from .learner import (
    DEFAULT_MAX_ITERS,
    DEFAULT_TOL,
    DIVERGENCE_LIMIT,
    _column_scale,
    _noise_level_factor,
    _triangular_cond,
    default_rank_rtol,
)

# Test discounts: γ_e = 2 (α̂ ± d r) over the rungs r, d the largest |λ| of the identified
# A + B K (the closed loop's own rate); γ_e = α̂, halfway between the estimate and 0, the test
# that decides the verdict with the widest distance from both singular points (the boundary
# γ_e = 2 α̂, and γ_e = 0 where pairs of eigenvalues sum to 0); and γ_e = 0, the plain Lyapunov
# certificate of stability. On random plants with measurement noise of 1e-4 (docs/certificate.md)
# these 10 left 86 of 1,600 gains with |max Re λ| > 1e-3 undecided, against 205 with the 19
# tests of the ladder 10^-k, k = 0..8, alone (both before the linear-range condition below).
# The rungs run in stages, nearest first, the midpoint and 0 with the first (_certify_gains):
# on the default study's data the first stage settles 86 % of the 4-state channels' gains.
RUNG_STAGES = ((1e-7,), (1e-5,), (1e-3, 1e-1))
# A test decides when |λ_min(P)| exceeds this many standard deviations of its error (the
# rows' error level already at its upper 99.9 % confidence bound) plus roundoff.
CONFIDENCE_FACTOR = 4.0
# γ_c from data: an interior maximum of the certified abscissa over the grid within this
# distance of 0 [s⁻¹] is searched between its neighbours for an excursion above 0. On the
# default study every follower whose max Re λ rose above 0 and fell back between grid
# points showed one within 0.051 of 0 (372 of 4,329 with γ_c inside the grid).
EXCURSION_REACH = 0.1
# Regula falsi stops once the bracket of γ_c is this narrow (relative).
BRACKET_RTOL = 1e-3


class Verdict(enum.IntEnum):
    """What the data say about A + B K: ``Verdict(code).label`` is 'stable', 'unstable' or 'undecided'."""

    STABLE = 0  # a certified P ≻ 0 at some γ_e ≤ 0: max Re λ < γ_e/2 ≤ 0 (γ_e = 0: Lyapunov's theorem)
    UNSTABLE = 1  # a certified indefinite P at some γ_e ≥ 0: max Re λ > γ_e/2 ≥ 0 (the inertia theorem)
    UNDECIDED = 2  # neither: the abscissa is within the data's band of 0, or the data are unusable

    @property
    def label(self) -> str:
        return self.name.lower()


def verdict_of_bracket(low, high):
    """The :class:`Verdict` codes of brackets ``low < max Re λ < high``: stable where high ≤ 0, unstable where low ≥ 0.

    Both ends are strict (a certified P at γ_e bounds the abscissa strictly on its side of
    γ_e/2), so the plain Lyapunov test at γ_e = 0 decides on its own.
    """
    return jnp.where(high <= 0, Verdict.STABLE, jnp.where(low >= 0, Verdict.UNSTABLE, Verdict.UNDECIDED)).astype(jnp.int32)


class CertificateStatus(enum.IntEnum):
    """Whether the data determine the closed loop's Lyapunov operator; ``.label`` reads it."""

    CERTIFIED = 0  # they do: the verdict and the bracket hold (at the error model's confidence)
    RANK_DEFICIENT = 1  # [Ixx, Ixu] on x is rank deficient: more episodes, excite every input
    NON_FINITE = 2  # NaN or inf in the data or in K, or a diverged trajectory

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


class CertificateStats(NamedTuple):
    """Diagnostics of one certificate, all from the data (shapes without batch axes)."""

    rank: jax.Array  # []  numerical rank of the column-scaled identification regressor [vec(Ixuᵀ) | vech2(Ixx)] on x
    unknowns: jax.Array  # []  its columns: m s + s(s+1)/2
    cond: jax.Array  # []  its σ_max / σ_min (estimated when clearly full rank)
    consistent: jax.Array  # []  bool: no certified PD test lies below a certified indefinite one


class Certificate(NamedTuple):
    """max Re λ(A + B K) from data, its bracket and the verdict (shapes without batch axes)."""

    abscissa: jax.Array  # []  the estimate max Re λ of the identified A + B K, inside [low, high] (NaN: data not finite)
    low: jax.Array  # []   the abscissa exceeds this (a certified indefinite P); -inf if no test says so
    high: jax.Array  # []  the abscissa is below this (a certified P ≻ 0); inf if no test says so
    verdict: jax.Array  # []  a Verdict code
    status: jax.Array  # []  a CertificateStatus code
    stats: CertificateStats


class GammaCritical(NamedTuple):
    """The critical discount from data, per follower (shapes without batch axes)."""

    estimate: jax.Array  # []  γ where the certified abscissa crosses 0 (log-linear between grid points); inf beyond
    low: jax.Array  # []   every learned gain of the grid up to this γ is certified stable (0 if none is)
    high: jax.Array  # []  the first grid γ whose learned gain is certified unstable; inf if none is


def _state_block(n: int, s: int) -> np.ndarray:
    """Positions in vech(X Xᵀ) (n states) of vech(x xᵀ) for x = X[:s], in vech order."""
    _, cols = vech_indices(n)
    return np.flatnonzero(cols < s)  # rows ≤ cols, so cols < s keeps both indices in the block


class _Identified(NamedTuple):
    """The δ columns of one problem regressed on [vec(Ixuᵀ) | vech2(Ixx)] on x: δ·P = U Y_U p + I Y_I p + residual.

    The span of [U | I] is that of [gain block of K | I] for every K, so this one regression
    serves every gain (``_certify_gain``). Coefficients in unscaled units; the triangle and the
    residual block in the column-scaled ones.
    """

    Y_U: jax.Array  # [m s, nv]  Y_U p = 2 vec(BᵀP) (row-major, as the learner's H)
    Y_I: jax.Array  # [nv, nv]   Y_I p = vech(AᵀP + P A - γ0 P)
    triangle: jax.Array  # [m s + nv, m s + nv]  R of the scaled [U | I]
    scale: jax.Array  # [m s + nv]  their column norms
    residual_block: jax.Array  # [rows, nv]  the scaled δ columns off the span of [U | I]
    delta_scale: jax.Array  # [nv]
    finite: jax.Array  # []


def _identify(delta, ixx, ixu, s: int) -> _Identified:
    """One Householder QR of the column-scaled [U | I | D] (the plant's block of the data)."""
    N, m = delta.shape[0], ixu.shape[-1]
    nv, mn = vech_size(s), m * s
    keep = _state_block(ixu.shape[-2], s)
    w2 = off_diagonal_weights(s)
    U = jnp.swapaxes(ixu[:, :s, :], -1, -2).reshape(N, mn)  # column a*s + q holds Ixu[q, a]
    Z = jnp.concatenate([U, ixx[:, keep] * w2, delta[:, keep] * w2], axis=1)
    finite = jnp.all(jnp.isfinite(Z))
    Z = jnp.where(finite, Z, 0.0)
    scale = _column_scale(Z)
    Rz = jnp.linalg.qr(Z / scale, mode="r")
    Rz = jnp.zeros((max(Rz.shape[0], Z.shape[1]), Z.shape[1]), Z.dtype).at[: Rz.shape[0]].set(Rz)  # N < width: 0 = 0 rows
    p = mn + nv
    triangle, c_UI, c_D = Rz[:p, :p], scale[:p], scale[p:]
    Y = jsl.solve_triangular(triangle, Rz[:p, p:], lower=False) * c_D[None, :] / c_UI[:, None]
    return _Identified(Y[:mn], Y[mn:], triangle, c_UI, Rz[p:, p:], c_D, finite)


def _feedback_term(K, y_u):
    """vech(sym(Kᵀ M)) with M = unvec(y_u) [m, s] row-major: what u = K x adds to the operator."""
    m, s = K.shape
    KtM = K.T @ y_u.reshape(m, s)
    return vech(0.5 * (KtM + KtM.T))


def _smallest_eigenpair(S):
    """λ_min of a symmetric ``S [s, s]`` and a unit eigenvector: closed form for s ≤ 2, LAPACK's eigh above.

    The closed form is 15 times faster than eigh on the 2 × 2 matrices of the z and ψ
    channels, and as accurate: its error is a few ε ‖S‖, eigh's bound.
    """
    s = S.shape[-1]
    if s == 1:
        return S[0, 0], jnp.ones(1, S.dtype)
    if s > 2:
        vec, lam = jax.lax.linalg.eigh(S, symmetrize_input=False)  # S is symmetric by construction (unvech)
        return lam[0], vec[:, 0]
    a, b, c = S[0, 0], S[0, 1], S[1, 1]
    lam = 0.5 * (a + c) - jnp.hypot(0.5 * (a - c), b)
    # (S - λ I) v = 0 from either row; the longer candidate is the accurate one (both 0: S = λ I).
    first, second = jnp.stack([-b, a - lam]), jnp.stack([c - lam, -b])
    v = jnp.where(jnp.linalg.norm(first) >= jnp.linalg.norm(second), first, second)
    norm = jnp.linalg.norm(v)
    return lam, jnp.where(norm > 0, v / jnp.where(norm > 0, norm, 1.0), jnp.array([1.0, 0.0], S.dtype))


class _ClosedLoop(NamedTuple):
    """One gain's closed loop read off the identification: what all its Lyapunov tests share."""

    L: jax.Array  # [nv, nv]  L̂ vech(P) = vech((A + B K)ᵀ P + P (A + B K)), the closed loop's Lyapunov operator
    abscissa: jax.Array  # []  max Re λ of the identified A + B K (the estimate, before the tests sharpen it)
    scale: jax.Array  # []  |λ|_max of the identified A + B K: the unit of the rungs
    propagated: jax.Array  # [nv, m s + nv]  J R⁻¹ (below)
    finite: jax.Array  # []  K and the data finite


def _lyapunov_operator(ident: _Identified, gamma0, K):
    """L̂_K [nv, nv]: L̂_K vech(P) = vech((A + B K)ᵀ P + P (A + B K)), from the data recorded at ``gamma0``."""
    nv = ident.Y_I.shape[0]
    feedback = jax.vmap(partial(_feedback_term, K), in_axes=1, out_axes=1)(ident.Y_U)
    return ident.Y_I + feedback + gamma0 * jnp.eye(nv, dtype=K.dtype)


def _closed_loop(ident: _Identified, gamma0, K) -> _ClosedLoop:
    """The closed loop of gain ``K [m, s]`` on one problem's identification (data recorded at ``gamma0``)."""
    m, s = K.shape
    nv, mn = vech_size(s), m * s
    finite = jnp.all(jnp.isfinite(K)) & ident.finite
    K = jnp.where(finite, K, 0.0)
    eye = jnp.eye(nv, dtype=K.dtype)
    L = _lyapunov_operator(ident, gamma0, K)
    # Its columns at P = e_i e_iᵀ hold row i of A + B K (doubled on the diagonal).
    diagonal = np.flatnonzero(vech_indices(s)[0] == vech_indices(s)[1])
    rows = unvech(L[:, diagonal].T, s)  # [i] = S_i, S_i[i, j] = (A + B K)[i, j] for j ≠ i
    A_K = jnp.diagonal(rows, axis1=0, axis2=1).T - 0.5 * jnp.diag(jnp.diagonal(L[:, diagonal][diagonal]))
    spectrum = jnp.linalg.eigvals(A_K)
    scale = jnp.maximum(jnp.max(jnp.abs(spectrum)), jnp.finfo(K.dtype).tiny)

    def coefficient_error(e):  # scaled coefficient error [m s + nv] -> error of L̂ p's image [nv]
        e = e / ident.scale
        return e[mn:] + _feedback_term(K, e[:mn])

    # J R⁻¹: how the rows' error ε, through the identification's triangle, moves L̂ p (J: the
    # map from coefficient errors to operator errors, built from its adjoint row by row). Every
    # test uses it twice: for λ_min's spread and for P's own error.
    adjoint = jax.linear_transpose(coefficient_error, jnp.zeros(mn + nv, K.dtype))
    J_adjoint = jax.vmap(lambda row: adjoint(row)[0])(eye)  # [nv, m s + nv]: row i is Jᵀ e_i
    propagated = jsl.solve_triangular(ident.triangle, J_adjoint.T, trans="T", lower=False).T
    return _ClosedLoop(L, jnp.max(spectrum.real), scale, propagated, finite)


def _lyapunov_test(ident: _Identified, loop: _ClosedLoop, weight, level, cond, gamma_e):
    """(certified P ≻ 0, certified indefinite) for the Lyapunov equation of ``loop`` at ``gamma_e``."""
    s = weight.shape[0]
    nv = vech_size(s)
    eps = jnp.finfo(weight.dtype).eps
    shifted = loop.L - gamma_e * jnp.eye(nv, dtype=weight.dtype)
    # One inverse serves both solves (P, and the sensitivity through the transpose): at
    # these sizes a factorisation's two solves cost more than the products.
    inverse = jnp.linalg.inv(shifted)
    p = -inverse @ vech(weight)
    lam, vec = _smallest_eigenpair(unvech(p, s))
    g = vech(jnp.outer(vec, vec)) * jnp.asarray(off_diagonal_weights(s), weight.dtype)  # ∂λ_min / ∂vech(P)
    sensitivity = inverse.T @ g  # (L̂ - γ_e)⁻ᵀ g
    # δλ_min = -gᵀ(L̂ - γ_e)⁻¹ δL̂ p; δL̂ p maps the rows' error ε (white, at the level of p's
    # residual) through the identification's triangle: δcoef = R⁻¹ ε.
    sigma = level * jnp.linalg.norm(ident.residual_block @ (ident.delta_scale * p))
    spread = jnp.linalg.norm(loop.propagated.T @ sensitivity)  # ‖R⁻ᵀ Jᵀ (L̂ - γ_e)⁻ᵀ g‖
    roundoff = (nv * eps * jnp.linalg.norm(sensitivity) * (jnp.linalg.norm(shifted) + cond * jnp.linalg.norm(loop.L))
                * jnp.linalg.norm(p))  # fmt: skip
    margin = CONFIDENCE_FACTOR * sigma * spread + roundoff
    # The margin is first order: it holds only while P's own first-order error, δp =
    # -(L̂ - γ_e)⁻¹ J R⁻¹ ε at the same confidence, is smaller than P. Nearer to a singular
    # point of L̂ - γ_e, L̂'s error can carry that point across γ_e and flip P's inertia beyond
    # any first-order margin: without this condition 52 of 6,400 brackets on noisy random
    # plants missed the truth (DESIGN §8).
    moved = CONFIDENCE_FACTOR * sigma * jnp.linalg.norm(inverse @ loop.propagated)
    ok = jnp.isfinite(lam) & jnp.isfinite(margin) & (moved < jnp.linalg.norm(p))
    return ok & (lam > margin), ok & (lam < -margin)


def _untested(gamma_e):
    """(False, False) for tests skipped at ``gamma_e``: they certify nothing."""
    return jnp.zeros(gamma_e.shape, bool), jnp.zeros(gamma_e.shape, bool)


def _bracket_of_tests(alphas, pd, indefinite):
    """``(low, high)``: the largest tested α certified indefinite, the smallest certified PD (last axis: the tests)."""
    return jnp.max(jnp.where(indefinite, alphas, -jnp.inf), -1), jnp.min(jnp.where(pd, alphas, jnp.inf), -1)


class _Problem(NamedTuple):
    """One problem's identification and what it says of the data: shared by every gain certified on it."""

    ident: _Identified
    gamma0: jax.Array  # []  the discount the data were recorded at
    dof: jax.Array  # []  rows beyond the unknowns
    rank: jax.Array  # []
    cond: jax.Array  # []


def _identify_problem(delta, ixx, ixu, gamma, peak, s: int, rtol) -> _Problem:
    """The identification of one problem's data on its first ``s`` states, with its rank and condition."""
    m = ixu.shape[-1]
    p = vech_size(s) + m * s
    ident = _identify(delta, ixx, ixu, s)
    ident = ident._replace(finite=ident.finite & jnp.isfinite(gamma) & jnp.isfinite(peak) & (peak < DIVERGENCE_LIMIT))
    estimate = _triangular_cond(ident.triangle)

    def by_svd():
        sv = jnp.linalg.svd(ident.triangle, compute_uv=False)
        return jnp.sum(sv > rtol * sv[0]), sv[0] / sv[-1]

    # The estimate is a lower bound of the condition: a margin of 10 sends every doubtful case to the SVD.
    rank, cond = jax.lax.cond(estimate < 0.1 / rtol, lambda: (jnp.asarray(p), estimate), by_svd)
    return _Problem(ident, gamma, delta.shape[0] - p, rank, cond)


def _certify_gains(problem: _Problem, K, weight) -> Certificate:
    """Gains ``K [k, m, s]`` on one identified problem: a Certificate with a leading axis [k].

    The tests run in stages (``RUNG_STAGES``), nearest rungs first. A later stage runs only
    where some gain's bracket could still move: a test farther out than both ends can only
    find them inconsistent, never narrow them. Where every gain's ends are within the next
    stage's rung, or the problem's data are rank deficient, it is skipped, so the
    certificate is the full ladder's unless a skipped test would have contradicted a nearer one.
    """
    m, s = K.shape[-2:]
    unknowns = m * s + vech_size(s)
    ident, rank, cond = problem.ident, problem.rank, problem.cond
    # The gains of one problem as one batch: their tests are small, and batched they took 20 %
    # less time than one after another (the sweep's channels, 8 gains each).
    loops = jax.vmap(partial(_closed_loop, ident, problem.gamma0))(K)
    level = _noise_level_factor(problem.dof) / jnp.sqrt(jnp.maximum(problem.dof, 1).astype(K.dtype))
    by_test = jax.vmap(partial(_lyapunov_test, ident), in_axes=(None, None, None, None, 0))
    tests = jax.vmap(by_test, in_axes=(0, None, None, None, 0))  # [gains, tests]
    a, d = loops.abscissa[:, None], loops.scale[:, None]

    def rungs(stage):
        offsets = d * jnp.asarray(RUNG_STAGES[stage], K.dtype)
        return jnp.concatenate([a + offsets, a - offsets], axis=-1)

    alphas = jnp.concatenate([rungs(0), 0.5 * a, jnp.zeros_like(a)], axis=-1)
    pd, indefinite = tests(loops, weight, level, cond, 2.0 * alphas)
    for stage in range(1, len(RUNG_STAGES)):
        low, high = _bracket_of_tests(alphas, pd, indefinite)
        reach = loops.scale * RUNG_STAGES[stage][0]
        settled = (high <= loops.abscissa + reach) & (low >= loops.abscissa - reach)
        skip = jnp.all(settled | ~loops.finite) | (rank < unknowns)
        more = rungs(stage)
        new_pd, new_indefinite = jax.lax.cond(
            skip, _untested, lambda gamma_e: tests(loops, weight, level, cond, gamma_e), 2.0 * more
        )
        alphas = jnp.concatenate([alphas, more], axis=-1)
        pd, indefinite = jnp.concatenate([pd, new_pd], axis=-1), jnp.concatenate([indefinite, new_indefinite], axis=-1)
    low, high = _bracket_of_tests(alphas, pd, indefinite)
    consistent = low <= high

    status = jnp.where(rank < unknowns, CertificateStatus.RANK_DEFICIENT, CertificateStatus.CERTIFIED)
    status = jnp.where(loops.finite & jnp.isfinite(loops.abscissa), status, CertificateStatus.NON_FINITE)
    status = status.astype(jnp.int32)
    usable = (status == CertificateStatus.CERTIFIED) & consistent
    low, high = jnp.where(usable, low, -jnp.inf), jnp.where(usable, high, jnp.inf)
    k = K.shape[0]
    stats = CertificateStats(jnp.full(k, rank, jnp.int32), jnp.full(k, unknowns, jnp.int32),
                             jnp.full(k, cond), consistent)  # fmt: skip
    estimate = jnp.clip(loops.abscissa, low, high)  # the tests are sharper than the identified A + B K's reading
    return Certificate(
        jnp.where(status == CertificateStatus.NON_FINITE, jnp.nan, estimate), low, high, verdict_of_bracket(low, high),
        status, stats,
    )  # fmt: skip


def _cost_weight(ixx, cost, s: int, rtol):
    """The recorded cost's weight on the plant's own states, from the data: Ic = vech2(Ixx)·vech(Q_X).

    ``ixx [N, n(n+1)/2]`` on the whole recorded X, ``cost [N]``; returns ``(Q̄ [s, s], determined)``:
    the leading block of the least-squares Q_X (one column-scaled Householder QR), and whether the
    rows determine Q_X (the triangle's estimated condition below ``0.1 / rtol``; a doubtful case
    counts as not determined).
    """
    N, nx = ixx.shape
    n = int(round((math.sqrt(8 * nx + 1) - 1) / 2))
    Z = ixx * off_diagonal_weights(n)
    scale = _column_scale(Z)
    Rz = jnp.linalg.qr(jnp.concatenate([Z / scale, cost[:, None]], axis=1), mode="r")
    Rz = jnp.zeros((max(N, nx + 1), nx + 1), Z.dtype).at[: Rz.shape[0]].set(Rz)  # N < width: 0 = 0 rows
    triangle = Rz[:nx, :nx]
    q = jsl.solve_triangular(triangle, Rz[:nx, nx], lower=False) / scale
    determined = (_triangular_cond(triangle) < 0.1 / rtol) & jnp.all(jnp.isfinite(q))
    return unvech(q, n)[:s, :s], determined


def _identified_policy_iteration(problem: _Problem, gamma, cost_weight, R, K0, *, max_iters: int, tol):
    """Algorithm 1's policy iteration on the plant's own states, each evaluation through the identification.

    Policy evaluation of K at γ solves (L̂_K - γ) vech(P) = -vech(Q̄ + Kᵀ R K), the data's own
    Lyapunov operator (the identity of DESIGN §8: the same least squares as eq. (28) on x,
    solved once for every gain); improvement is K = -R⁻¹ BᵀP with 2 vec(BᵀP) = Y_U vech(P).
    ``K0 [m, s]`` must be admissible at γ. Returns ``(K, converged)``: the last change of K
    relative to K at most ``tol`` within ``max_iters`` steps, everything finite.
    """
    m, s = K0.shape
    nv = vech_size(s)
    ident = problem.ident

    def improve(K):
        L = _lyapunov_operator(ident, problem.gamma0, K)
        p = jnp.linalg.solve(L - gamma * jnp.eye(nv, dtype=K.dtype), -vech(cost_weight + K.T @ R @ K))
        return -0.5 * jnp.linalg.solve(R, (ident.Y_U @ p).reshape(m, s))

    def more(state):
        i, _, change = state
        return (i < max_iters) & (change > tol)

    def step(state):
        i, K, _ = state
        new = improve(K)
        return i + 1, new, jnp.linalg.norm(new - K) / jnp.maximum(jnp.linalg.norm(new), jnp.finfo(K.dtype).tiny)

    _, K, change = jax.lax.while_loop(more, step, (0, K0, jnp.asarray(jnp.inf, K0.dtype)))
    return K, (change <= tol) & jnp.all(jnp.isfinite(K))


def _check_gain(data: BellmanData, K) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Batch and extra axes of K; ValueError naming K where its shape does not fit the data."""
    batch = tuple(np.shape(data.max_abs_state))
    n, m = np.shape(data.int_xu)[-2:]
    shape = tuple(np.shape(K))
    if len(shape) < 2 or shape[-2] != m or not 1 <= shape[-1] <= n:
        raise ValueError(
            f"K: must be [..., {m}, s], a gain on the first s <= {n} recorded states (the plant's own, e.g."
            f" K[..., :12] of a tracking gain), got shape {shape}"
        )
    lead = shape[:-2]
    if lead[: len(batch)] != batch and lead != ():
        raise ValueError(f"K: leading axes {lead} must start with the data's batch axes {batch} (then any gain axes)")
    return batch, lead[len(batch) :] if lead else ()


@partial(jax.jit, static_argnames=("extra",))
def _certify(data: BellmanData, K, weight, rtol, *, extra) -> tuple[Certificate, _Problem]:
    """The certificates ``[..., *extra]`` and each problem's identification ``[...]`` (for the refinement)."""
    batch = data.max_abs_state.shape
    size, k = math.prod(batch), math.prod(extra)
    m, s = K.shape[-2:]
    K = jnp.broadcast_to(K, batch + extra + (m, s)).reshape(size, k, m, s)

    # One recorded discount serves every γ_e: the smallest (the widest weight over each interval).
    def pick(x):  # [..., G, *rest] -> [size, *rest]
        return at_smallest_discount(data, x).reshape((size,) + x.shape[len(batch) + 1 :])

    args = (pick(data.delta_xx), pick(data.int_xx), pick(data.int_xu), pick(data.gamma), data.max_abs_state.reshape(size))

    def one(a):
        problem = _identify_problem(*a[:-1], s, rtol)
        return _certify_gains(problem, a[-1], weight), problem

    cert, problems = jax.lax.map(one, args + (K,))
    return (jax.tree.map(lambda x: x.reshape(batch + extra + x.shape[2:]), cert),
            jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), problems))  # fmt: skip


def certify(data: BellmanData, K, *, weight=None, rank_rtol=None) -> Certificate:
    """Certify max Re λ(A + B K) from data alone: estimate, bracket and verdict, per gain.

    ``data`` has batch axes ``[...]`` in front of its ``[G, N, ...]`` (as from
    :func:`rfjax.tracking.collect_tracking` or :func:`rfjax.rollout.collect_problems`); only
    its slice at the smallest γ is used (one recorded discount serves every test). ``K
    [..., *gains, m, s]`` acts on the first ``s`` recorded states, which must be the plant's
    own (``K[..., :12]`` of a rotorcraft's tracking gain: the leader's states are not driven
    by u and their modes, at 0, would hide the follower's); its leading axes start with the
    data's ``[...]`` and may add axes of gains certified on the same data (e.g. one per γ of
    the grid learned from them), or K has no leading axes and serves every problem.
    ``weight [s, s]`` (default I) is the PD weight W of the Lyapunov tests; ``rank_rtol``
    (default max(N, p) ε) judges the rank of the identification regressor.

    Returns a :class:`Certificate` of shape ``[..., *gains]``: ``abscissa`` (the estimate),
    ``low < max Re λ(A + B K) < high`` (±inf where no test decides), ``verdict``
    (:class:`Verdict`), ``status`` (:class:`CertificateStatus`) and ``stats``. Needs
    rank[Ixx, Ixu] on x = s(s+1)/2 + m s, as learning does.
    """
    batch, extra = _check_gain(data, K)
    s = np.shape(K)[-1]
    if weight is None:
        weight = np.eye(s)
    weight = np.asarray(weight, dtype=np.float64)
    if weight.shape != (s, s) or not np.all(np.isfinite(weight)):
        raise ValueError(f"weight: must be a finite [{s}, {s}] matrix (the gain's state count), got shape {weight.shape}")
    if np.max(np.abs(weight - weight.T)) > 1e-12 * max(1.0, np.max(np.abs(weight))) or np.linalg.eigvalsh(weight)[0] <= 0:
        raise ValueError("weight: must be symmetric positive definite, so that the cost sees every mode")
    N = np.shape(data.delta_xx)[-2]
    rtol = default_rank_rtol(N, vech_size(s) + np.shape(K)[-2] * s) if rank_rtol is None else float(rank_rtol)
    return _certify(data, jnp.asarray(K, jnp.float64), jnp.asarray(weight), rtol, extra=tuple(extra))[0]


def gamma_critical_from_data(gammas, certificate: Certificate) -> GammaCritical:
    """The critical discount of each follower from the certificates of its gains learned over ``gammas``.

    ``gammas [G]`` ascending, ``certificate`` of shape ``[..., G]`` (from :func:`certify` on
    the gains learned at each γ of the grid). γ_c lies between ``low`` (every gain up to it
    certified stable; 0 when the first is not) and ``high`` (the first certified unstable;
    inf: none in the grid, "beyond the grid"). ``estimate`` is where the certified abscissa,
    log-linearly interpolated between the grid points around the first sign change, crosses
    0 inside that bracket; inf beyond the grid. An excursion of max Re λ above 0 between two
    grid points whose gains are both stable is not seen: the grid decides the resolution.
    """
    gammas = np.asarray(gammas, dtype=np.float64)
    if gammas.ndim != 1 or gammas.size < 1 or np.any(np.diff(gammas) <= 0) or np.any(gammas <= 0):
        raise ValueError(f"gammas: must be a 1-D ascending grid of discounts > 0, got {gammas}")
    if np.shape(certificate.verdict)[-1:] != gammas.shape:
        raise ValueError(
            f"certificate: last axis must be the grid's ({gammas.size}), got shape {np.shape(certificate.verdict)}"
        )
    return _gamma_critical(jnp.asarray(gammas), certificate.verdict, certificate.abscissa)


@jax.jit
def _gamma_critical(gammas, verdict, abscissa) -> GammaCritical:
    G = gammas.shape[0]
    index = jnp.arange(G)
    first_other = jnp.min(jnp.where(verdict != Verdict.STABLE, index, G), axis=-1)
    first_unstable = jnp.min(jnp.where(verdict == Verdict.UNSTABLE, index, G), axis=-1)
    low = jnp.where(first_other > 0, gammas[jnp.maximum(first_other - 1, 0)], 0.0)
    high = jnp.where(first_unstable < G, gammas[jnp.minimum(first_unstable, G - 1)], jnp.inf)
    # The first sign change of the estimate at or after the last certified-stable point.
    start = jnp.maximum(first_other - 1, 0)
    crossing = (index >= start[..., None] + 1) & (abscissa >= 0) & (index <= first_unstable[..., None])
    k = jnp.min(jnp.where(crossing, index, G), axis=-1)
    k = jnp.clip(k, 1, G - 1)
    a0 = jnp.take_along_axis(abscissa, (k - 1)[..., None], -1)[..., 0]
    a1 = jnp.take_along_axis(abscissa, k[..., None], -1)[..., 0]
    l0, l1 = jnp.log(gammas[k - 1]), jnp.log(gammas[k])
    t = jnp.clip(-a0 / jnp.where(a1 != a0, a1 - a0, 1.0), 0.0, 1.0)
    estimate = jnp.clip(jnp.exp(l0 + t * (l1 - l0)), low, high)
    estimate = jnp.where(first_unstable == 0, gammas[0], estimate)  # unstable at once: γ_c ≤ the grid's first
    return GammaCritical(jnp.where(jnp.isfinite(high), estimate, jnp.inf), low, high)


def refine_gamma_critical(
    data: BellmanData, R, gammas, K, certificate: Certificate, *, states: int, steps: int = 6, search_steps: int = 4,
    needed_below=None,
) -> GammaCritical:  # fmt: skip
    """:func:`gamma_critical_from_data`, then narrowed by learning and certifying between the grid's points.

    ``data`` (batch ``[...]``) and ``K [..., G, m, n]`` (the full gains learned from them at
    each γ of ``gammas``, e.g. a tracking gain's 20 columns) and ``certificate [..., G]`` (of
    their first ``states`` columns, the plant's own). Every probe learns K_f at a γ between
    grid points from the same data (no new flight) and certifies it: Algorithm 1's policy
    iteration through the identification of the plant's block (DESIGN §8), with the cost's
    weight on those states read off the recorded cost (where the rows do not determine it,
    the grid's answer stands), warm-started from a certified-stable neighbour. Two searches
    use them:

    - where no grid gain is certified unstable but the certified abscissa has an interior
      maximum within ``EXCURSION_REACH`` of 0 (max Re λ may rise above 0 and fall back
      between two grid points), up to ``search_steps`` probes look for its top
      (successive parabolic interpolation in log γ, safeguarded by golden sections); a
      probe certified unstable brackets γ_c, one undecided (within the band of 0) locates it;
    - where γ_c is bracketed between a certified-stable and a certified-unstable gain,
      ``steps`` steps of regula falsi (Illinois) on the certified abscissa in log γ narrow it.

    Regula falsi stops at a relative width of ``BRACKET_RTOL`` or at a probe within the band
    of 0. ``needed_below`` (``[...]``, default inf) skips problems whose γ_c cannot be below it: of
    a plant made of blocks (the rotorcraft's channels), only the block with the smallest γ_c
    counts, so every block whose grid bracket starts at or above another's certified-unstable
    γ keeps the grid's answer. Elsewhere the grid's answer stands. The policy iteration
    stops as the learner's does by default (``DEFAULT_TOL``, ``DEFAULT_MAX_ITERS``).

    γ_c from data describes the learned gains: where they are far from the optimal ones
    (measurement noise: the learner calls them ``ill-conditioned``), so is it from the
    follower's γ_c (docs/certificate.md).
    """
    found = gamma_critical_from_data(gammas, certificate)
    batch = tuple(np.shape(data.max_abs_state))
    if tuple(np.shape(K))[: len(batch) + 1] != batch + (len(gammas),):
        raise ValueError(f"K: must be [..., {len(gammas)}, m, n] with the data's batch {batch} in front, got {np.shape(K)}")
    needed_below = jnp.full(batch, jnp.inf) if needed_below is None else jnp.asarray(needed_below, jnp.float64)
    if needed_below.shape != batch:
        raise ValueError(f"needed_below: must have the data's batch shape {batch}, got {needed_below.shape}")
    return _refine(data, jnp.asarray(R, jnp.float64), jnp.asarray(gammas, jnp.float64), jnp.asarray(K), certificate.abscissa,
                   found, needed_below, steps=int(steps), search_steps=int(search_steps), states=int(states))  # fmt: skip


class _Probe(NamedTuple):
    verdict: jax.Array  # [] a Verdict code, or -1 when the policy iteration or the certificate failed
    abscissa: jax.Array  # []
    K: jax.Array  # [m, s] the gain K_f learned there


class _Bracket(NamedTuple):
    """γ_c in (lo, hi), the certified abscissas at both ends and the stable end's gain, for regula falsi."""

    lo: jax.Array
    hi: jax.Array  # inf: no end certified unstable
    a_lo: jax.Array
    a_hi: jax.Array
    K_lo: jax.Array
    weight_lo: jax.Array  # [] Illinois: an end kept while the other moves twice counts half, so neither stalls
    weight_hi: jax.Array
    side: jax.Array  # [] int: the end the last step moved (+1 lo, -1 hi, 0 none)
    estimate: jax.Array  # [] γ of a probe found undecided (γ_c within its band), NaN if none


def _parabola_vertex(x, f):
    """Where the parabola through (x_i, f_i), i = 0, 1, 2, peaks (x[1] if it does not)."""
    d0, d2 = x[1] - x[0], x[1] - x[2]
    num = d0**2 * (f[1] - f[2]) - d2**2 * (f[1] - f[0])
    den = d0 * (f[1] - f[2]) - d2 * (f[1] - f[0])
    return jnp.where(den > 0, x[1] - 0.5 * num / jnp.where(den > 0, den, 1.0), x[1])


def _interpolated(b: _Bracket):
    """Where the certified abscissa, linear in log γ between the bracket's ends, crosses 0 (log γ)."""
    t = jnp.clip(-b.a_lo / (b.a_hi - b.a_lo), 0.0, 1.0)
    return jnp.log(b.lo) + t * (jnp.log(b.hi) - jnp.log(b.lo))


def _excursion_triple(gammas, abscissa, found: GammaCritical, needed_below):
    """The excursion search's start: three certified-stable grid points in log γ, the middle highest, and whether to search.

    A search runs where no grid gain is certified unstable and an interior maximum of the
    certified abscissa lies within ``EXCURSION_REACH`` of 0, below ``needed_below``.
    """
    G = gammas.shape[0]
    if G < 3:
        return jnp.zeros(3, jnp.int32), jnp.asarray(False)
    interior = jnp.arange(1, G - 1)
    peaked = ((abscissa[1:-1] >= abscissa[:-2]) & (abscissa[1:-1] >= abscissa[2:]) & (gammas[2:] <= found.low)
              & (abscissa[1:-1] > -EXCURSION_REACH))  # fmt: skip
    k = interior[jnp.argmax(jnp.where(peaked, abscissa[1:-1], -jnp.inf))]
    pick = jnp.clip(k + jnp.arange(-1, 2), 0, G - 1)
    return pick, jnp.any(peaked) & ~jnp.isfinite(found.high) & (gammas[pick[0]] < needed_below)


def _grid_bracket(gammas, found: GammaCritical, needed_below):
    """The grid's bracket of γ_c: the indices of its certified-stable and certified-unstable ends, and whether it is one."""
    G = gammas.shape[0]
    hi_index = jnp.clip(jnp.searchsorted(gammas, found.high), 0, G - 1)
    lo_index = jnp.clip(hi_index - 1, 0, G - 1)
    on_grid = jnp.isfinite(found.high) & (found.low > 0) & (gammas[lo_index] == found.low) & (found.low < needed_below)
    return lo_index, hi_index, on_grid


@partial(jax.jit, static_argnames=("steps", "search_steps", "states"))
def _refine(data, R, gammas, K, abscissa, found: GammaCritical, needed_below, problems=None, *, steps, search_steps, states):
    """:func:`refine_gamma_critical`'s work; ``problems`` (batch ``[...]``): the data's identification from
    :func:`_certify` on the same states, or None to identify where a problem is refined."""
    batch = data.max_abs_state.shape
    size, G = math.prod(batch), gammas.shape[0]
    K = K[..., :states]  # the probes learn K_f on the plant's own states
    # The probes read only the data at the smallest recorded discount (rediscounted exactly to theirs).
    fields = (data.delta_xx, data.int_xx, data.int_xu, data.int_cost, data.gamma)
    recorded = tuple(at_smallest_discount(data, x).squeeze(len(batch)) for x in fields)
    args = (recorded + (data.max_abs_state,), K, abscissa, found, needed_below, problems)
    flat = jax.tree.map(lambda x: x.reshape((size,) + x.shape[len(batch) :]), args)
    weight = jnp.eye(states)
    rtol = default_rank_rtol(data.delta_xx.shape[-2], vech_size(states) + K.shape[-2] * states)
    log_grid = jnp.log(gammas)

    def one(args):  # the identification and the loops only where something is refined
        _, _, abscissa, found, needed_below, _ = args
        wanted = _excursion_triple(gammas, abscissa, found, needed_below)[1] | _grid_bracket(gammas, found, needed_below)[2]
        return jax.lax.cond(wanted, refined, lambda args: args[3], args)

    def refined(args):
        (delta0, ixx0, ixu0, cost0, gamma0, peak), K, abscissa, found, needed_below, problem = args

        # Every probe shares one identification of the plant's block and the cost's weight on it.
        if problem is None:
            problem = _identify_problem(delta0, ixx0, ixu0, gamma0, peak, states, rtol)
        cost_weight, determined = _cost_weight(ixx0, cost0, states, default_rank_rtol(*ixx0.shape))

        def probe(log_gamma, K_start) -> _Probe:
            K_f, converged = _identified_policy_iteration(problem, jnp.exp(log_gamma), cost_weight, R, K_start,
                                                          max_iters=DEFAULT_MAX_ITERS, tol=DEFAULT_TOL)  # fmt: skip
            cert = jax.tree.map(lambda x: x[0], _certify_gains(problem, K_f[None], weight))
            good = converged & (cert.status == CertificateStatus.CERTIFIED)
            return _Probe(jnp.where(good, cert.verdict, -1), cert.abscissa, K_f)

        pick, searching = _excursion_triple(gammas, abscissa, found, needed_below)
        searching = searching & determined
        nan, unit, zero = jnp.asarray(jnp.nan), jnp.asarray(1.0), jnp.asarray(0)

        # Both searches are while loops whose condition skips the work where there is none.
        def search_step(state):
            i, x, f, Ks, _, kept = state
            width = x[2] - x[0]
            golden = jnp.where(x[2] - x[1] > x[1] - x[0], x[1] + 0.382 * (x[2] - x[1]), x[1] - 0.382 * (x[1] - x[0]))
            v = _parabola_vertex(x, f)
            ok = (v > x[0] + 0.05 * width) & (v < x[2] - 0.05 * width) & (jnp.abs(v - x[1]) > 0.02 * width)
            v = jnp.where(ok, v, golden)
            p = probe(v, Ks[1])
            right = v > x[1]
            below = jnp.where(right, 1, 0)  # the triple's highest point below v: the stable end of a bracket
            stable, unstable, undecided = (p.verdict == code for code in Verdict)
            crossing = _Bracket(jnp.exp(x[below]), jnp.where(unstable, jnp.exp(v), jnp.inf), f[below], p.abscissa,
                                Ks[below], unit, unit, zero, jnp.where(undecided, jnp.exp(v), nan))  # fmt: skip
            # Keep three points around the highest: v replaces the end on its far side, or becomes an end.
            higher = p.abscissa >= f[1]
            order = jnp.where(right, jnp.where(higher, jnp.array([1, 3, 2]), jnp.array([0, 1, 3])),
                              jnp.where(higher, jnp.array([0, 3, 1]), jnp.array([3, 1, 2])))  # fmt: skip
            xs, fs, Kall = jnp.append(x, v), jnp.append(f, p.abscissa), jnp.concatenate([Ks, p.K[None]])
            kept = jax.tree.map(lambda a, b: jnp.where(unstable | undecided, a, b), crossing, kept)
            return (i + 1, jnp.where(stable, xs[order], x), jnp.where(stable, fs[order], f),
                    jnp.where(stable, Kall[order], Ks), ~stable, kept)  # fmt: skip

        none = _Bracket(found.low, found.high, nan, nan, K[0], unit, unit, zero, nan)
        start = (0, log_grid[pick], abscissa[pick], K[pick], ~searching, none)
        if G > 2:
            *_, from_search = jax.lax.while_loop(lambda s: (s[0] < search_steps) & ~s[4], search_step, start)
        else:
            from_search = none
        excursion = searching & jnp.isfinite(from_search.a_hi)  # a probe crossed 0 or came within its band

        # The grid's own bracket: a certified-stable point next to the first certified-unstable one.
        lo_index, hi_index, on_grid = _grid_bracket(gammas, found, needed_below)
        grid = _Bracket(found.low, found.high, abscissa[lo_index], abscissa[hi_index], K[lo_index], unit, unit, zero, nan)
        bracket = jax.tree.map(lambda a, b: jnp.where(excursion, a, b), from_search, grid)

        def falsi_step(b: _Bracket) -> _Bracket:
            a_lo, a_hi = b.weight_lo * b.a_lo, b.weight_hi * b.a_hi
            t = jnp.clip(-a_lo / (a_hi - a_lo), 0.05, 0.95)
            v = jnp.log(b.lo) + t * (jnp.log(b.hi) - jnp.log(b.lo))
            p = probe(v, b.K_lo)
            stable, unstable = p.verdict == Verdict.STABLE, p.verdict == Verdict.UNSTABLE
            gamma = jnp.exp(v)
            return _Bracket(
                jnp.where(stable, gamma, b.lo), jnp.where(unstable, gamma, b.hi),
                jnp.where(stable, p.abscissa, b.a_lo), jnp.where(unstable, p.abscissa, b.a_hi),
                jnp.where(stable, p.K, b.K_lo),
                jnp.where(stable, 1.0, jnp.where(unstable & (b.side == -1), 0.5 * b.weight_lo, b.weight_lo)),
                jnp.where(unstable, 1.0, jnp.where(stable & (b.side == 1), 0.5 * b.weight_hi, b.weight_hi)),
                jnp.where(stable, 1, jnp.where(unstable, -1, 0)),
                jnp.where(p.verdict == Verdict.UNDECIDED, gamma, b.estimate),
            )  # fmt: skip

        bracketed = (on_grid | excursion) & determined

        def more(state):  # a probe within the band of 0 ends it, and so does a narrow bracket
            b = state[1]
            return bracketed & (state[0] < steps) & jnp.isnan(b.estimate) & (b.hi > (1.0 + BRACKET_RTOL) * b.lo)

        _, b = jax.lax.while_loop(more, lambda s: (s[0] + 1, falsi_step(s[1])), (0, bracket))
        narrowed = GammaCritical(jnp.where(jnp.isnan(b.estimate), jnp.exp(_interpolated(b)), b.estimate), b.lo, b.hi)
        return jax.tree.map(lambda a, b: jnp.where(bracketed, a, b), narrowed, found)

    out = jax.lax.map(one, flat)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)
