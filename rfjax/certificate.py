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
from .data import BellmanData
from .learner import (
    DIVERGENCE_LIMIT,
    Status,
    _column_scale,
    _noise_level_factor,
    _triangular_cond,
    default_rank_rtol,
    learn,
)

# Test discounts: γ_e = 2 (α̂ ± d), d = scale · LADDER (scale: half the largest |λ(L̂)|, the
# closed loop's own rate), and γ_e = 0, the plain Lyapunov certificate of stability.
LADDER = 10.0 ** -np.arange(9.0)
# A test decides when |λ_min(P)| exceeds this many standard deviations of its error (the
# rows' error level already at its upper 99.9 % confidence bound) plus roundoff.
CONFIDENCE_FACTOR = 4.0


class Verdict(enum.IntEnum):
    """What the data say about A + B K: ``Verdict(code).label`` is 'stable', 'unstable' or 'undecided'."""

    STABLE = 0  # a certified P ≻ 0 at some γ_e < 0: max Re λ < γ_e/2 < 0
    UNSTABLE = 1  # a certified indefinite P at some γ_e > 0: max Re λ > γ_e/2 > 0
    UNDECIDED = 2  # neither: the abscissa is within the data's band of 0, or the data are unusable

    @property
    def label(self) -> str:
        return self.name.lower()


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


def _certify_gain(ident: _Identified, gamma0, K, weight, dof, rtol, rank, cond) -> Certificate:
    """One gain on one problem's identification (data recorded at discount ``gamma0``)."""
    m, s = K.shape
    nv, mn = vech_size(s), m * s
    eps = jnp.finfo(K.dtype).eps
    finite = jnp.all(jnp.isfinite(K)) & ident.finite
    K = jnp.where(finite, K, 0.0)
    eye = jnp.eye(nv, dtype=K.dtype)
    # L̂ vech(P) = vech((A + B K)ᵀ P + P (A + B K)): the closed loop's Lyapunov operator.
    L = ident.Y_I + jax.vmap(partial(_feedback_term, K), in_axes=1, out_axes=1)(ident.Y_U) + gamma0 * eye
    # Its columns at P = e_i e_iᵀ hold row i of A + B K (doubled on the diagonal).
    diagonal = np.flatnonzero(vech_indices(s)[0] == vech_indices(s)[1])
    rows = unvech(L[:, diagonal].T, s)  # [i] = S_i, S_i[i, j] = (A + B K)[i, j] for j ≠ i
    A_K = jnp.diagonal(rows, axis1=0, axis2=1).T - 0.5 * jnp.diag(jnp.diagonal(L[:, diagonal][diagonal]))
    spectrum = jnp.linalg.eigvals(A_K)
    abscissa = jnp.max(spectrum.real)
    scale = jnp.maximum(jnp.max(jnp.abs(spectrum)), jnp.finfo(K.dtype).tiny)

    def coefficient_error(e):  # scaled coefficient error [m s + nv] -> error of L̂ p's image [nv]
        e = e / ident.scale
        return e[mn:] + _feedback_term(K, e[:mn])

    adjoint = jax.linear_transpose(coefficient_error, jnp.zeros(mn + nv, K.dtype))
    w = vech(weight)
    w2 = jnp.asarray(off_diagonal_weights(s), K.dtype)
    level = _noise_level_factor(dof) / jnp.sqrt(jnp.maximum(dof, 1).astype(K.dtype))
    L_norm = jnp.linalg.norm(L)

    def test(gamma_e):
        """(certified P ≻ 0, certified indefinite) for the Lyapunov equation at γ_e."""
        shifted = L - gamma_e * eye
        lu = jsl.lu_factor(shifted)
        p = jsl.lu_solve(lu, -w)
        lam, vec = jnp.linalg.eigh(unvech(p, s))
        g = vech(jnp.outer(vec[:, 0], vec[:, 0])) * w2  # ∂λ_min / ∂vech(P)
        sensitivity = jsl.lu_solve(lu, g, trans=1)  # (L̂ - γ_e)⁻ᵀ g
        # δλ_min = -gᵀ(L̂ - γ_e)⁻¹ δL̂ p; δL̂ p maps the rows' error ε (white, at the level of p's
        # residual) through the identification's triangle: δcoef = R⁻¹ ε.
        sigma = level * jnp.linalg.norm(ident.residual_block @ (ident.delta_scale * p))
        (through,) = adjoint(sensitivity)
        spread = jnp.linalg.norm(jsl.solve_triangular(ident.triangle, through, trans="T", lower=False))
        roundoff = nv * eps * jnp.linalg.norm(sensitivity) * (jnp.linalg.norm(shifted) + cond * L_norm) * jnp.linalg.norm(p)
        margin = CONFIDENCE_FACTOR * sigma * spread + roundoff
        ok = jnp.isfinite(lam[0]) & jnp.isfinite(margin)
        return ok & (lam[0] > margin), ok & (lam[0] < -margin)

    offsets = scale * jnp.asarray(LADDER, K.dtype)
    alphas = jnp.concatenate([abscissa + offsets, abscissa - offsets, jnp.zeros(1, K.dtype)])
    pd, indefinite = jax.vmap(test)(2.0 * alphas)
    high = jnp.min(jnp.where(pd, alphas, jnp.inf))
    low = jnp.max(jnp.where(indefinite, alphas, -jnp.inf))
    consistent = low <= high

    status = jnp.where(rank < mn + nv, CertificateStatus.RANK_DEFICIENT, CertificateStatus.CERTIFIED)
    status = jnp.where(finite & jnp.isfinite(abscissa), status, CertificateStatus.NON_FINITE).astype(jnp.int32)
    usable = (status == CertificateStatus.CERTIFIED) & consistent
    low, high = jnp.where(usable, low, -jnp.inf), jnp.where(usable, high, jnp.inf)
    verdict = jnp.where(high < 0, Verdict.STABLE, jnp.where(low > 0, Verdict.UNSTABLE, Verdict.UNDECIDED))
    stats = CertificateStats(rank.astype(jnp.int32), jnp.asarray(mn + nv, jnp.int32), cond, consistent)
    estimate = jnp.clip(abscissa, low, high)  # the tests are sharper than the 12 × 12 reading
    return Certificate(
        jnp.where(status == CertificateStatus.NON_FINITE, jnp.nan, estimate), low, high, verdict.astype(jnp.int32), status,
        stats,
    )  # fmt: skip


def _certify_problem(delta, ixx, ixu, gamma, peak, K, weight, rtol) -> Certificate:
    """All gains ``K [k, m, s]`` on one problem's data at one discount (fields without the G axis)."""
    m, s = K.shape[-2:]
    p = vech_size(s) + m * s
    ident = _identify(delta, ixx, ixu, s)
    ident = ident._replace(finite=ident.finite & jnp.isfinite(gamma) & jnp.isfinite(peak) & (peak < DIVERGENCE_LIMIT))
    dof = delta.shape[0] - p
    estimate = _triangular_cond(ident.triangle)

    def by_svd():
        sv = jnp.linalg.svd(ident.triangle, compute_uv=False)
        return jnp.sum(sv > rtol * sv[0]), sv[0] / sv[-1]

    # The estimate is a lower bound of the condition: a margin of 10 sends every doubtful case to the SVD.
    rank, cond = jax.lax.cond(estimate < 0.1 / rtol, lambda: (jnp.asarray(p), estimate), by_svd)
    return jax.lax.map(lambda K: _certify_gain(ident, gamma, K, weight, dof, rtol, rank, cond), K)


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
def _certify(data: BellmanData, K, weight, rtol, *, extra) -> Certificate:
    batch = data.max_abs_state.shape
    size, k = math.prod(batch), math.prod(extra)
    m, s = K.shape[-2:]
    K = jnp.broadcast_to(K, batch + extra + (m, s)).reshape(size, k, m, s)
    # One recorded discount serves every γ_e: the smallest (the widest weight over each interval).
    g0 = jnp.argmin(data.gamma, axis=-1).reshape(size)

    def pick(x):  # [..., G, *rest] -> [size, *rest]
        x = x.reshape((size,) + x.shape[len(batch) :])
        return jax.vmap(lambda a, i: a[i])(x, g0)

    args = (pick(data.delta_xx), pick(data.int_xx), pick(data.int_xu), pick(data.gamma), data.max_abs_state.reshape(size), K)
    out = jax.lax.map(lambda a: _certify_problem(*a, weight, rtol), args)
    return jax.tree.map(lambda x: x.reshape(batch + extra + x.shape[2:]), out)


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
    return _certify(data, jnp.asarray(K, jnp.float64), jnp.asarray(weight), rtol, extra=tuple(extra))


def rediscount(data: BellmanData, gammas) -> BellmanData:
    """The data of eq. (28) at other discounts, exactly, from the data recorded at the smallest one.

    For every symmetric D, vech2(δ_γ0)·vech(D) + (γ0 - γ) ⟨D, Ixx_γ0⟩ is what δ at γ gives in
    the Bellman equation of a γ-discounted value (the identity of DESIGN §8), so the rows
    (δ_γ0 + (γ0 - γ) Ixx_γ0, Ixx_γ0, Ixu_γ0, Ic_γ0) define the same least-squares problem
    as data recorded with the weights of γ would. ``data`` has ``[..., G, N, ...]``;
    ``gammas [G']`` (any sign); returns BellmanData with ``[..., G', N, ...]``.
    """
    gammas = jnp.asarray(gammas, jnp.float64)
    if gammas.ndim != 1:
        raise ValueError(f"gammas: must be a 1-D list of discounts, got shape {gammas.shape}")
    batch = data.max_abs_state.shape
    g0 = jnp.argmin(data.gamma, axis=-1)

    def pick(x):  # [..., G, *rest] -> [..., 1, *rest]
        index = g0.reshape(batch + (1,) * (x.ndim - len(batch)))
        return jnp.take_along_axis(x, index, axis=len(batch))

    gamma0, ixx = pick(data.gamma), pick(data.int_xx)
    G = gammas.shape[0]

    def spread(x):
        return jnp.broadcast_to(x, batch + (G,) + x.shape[len(batch) + 1 :])

    delta = pick(data.delta_xx) + (gamma0 - gammas)[..., None, None] * ixx
    return BellmanData(
        delta, spread(ixx), spread(pick(data.int_xu)), spread(pick(data.int_cost)), spread(gammas), data.max_abs_state
    )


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
    data: BellmanData, R, gammas, K, certificate: Certificate, *, states: int, steps: int = 3
) -> GammaCritical:
    """:func:`gamma_critical_from_data`, then the bracket narrowed by learning and certifying inside it.

    ``data`` (batch ``[...]``) and ``K [..., G, m, n]`` (the full gains learned from them at
    each γ of ``gammas``, e.g. a tracking gain's 20 columns) and ``certificate [..., G]`` (of
    their first ``states`` columns, the plant's own). Where the grid brackets γ_c between a
    certified-stable and a certified-unstable gain, each of ``steps`` steps learns the gain
    at a γ inside the bracket (regula falsi on the certified abscissa, in log γ) from the
    same data rediscounted to it (no new flight), warm-started from the stable end, and
    certifies it; a certified verdict moves one end. Elsewhere the grid's answer stands.
    Learning options are the learner's defaults.
    """
    found = gamma_critical_from_data(gammas, certificate)
    batch = tuple(np.shape(data.max_abs_state))
    if tuple(np.shape(K))[: len(batch) + 1] != batch + (len(gammas),):
        raise ValueError(f"K: must be [..., {len(gammas)}, m, n] with the data's batch {batch} in front, got {np.shape(K)}")
    return _refine(data, jnp.asarray(R, jnp.float64), jnp.asarray(gammas, jnp.float64), jnp.asarray(K), certificate.abscissa,
                   found, steps=int(steps), states=int(states))  # fmt: skip


@partial(jax.jit, static_argnames=("steps", "states"))
def _refine(data, R, gammas, K, abscissa, found: GammaCritical, *, steps, states) -> GammaCritical:
    batch = data.max_abs_state.shape
    size, G = math.prod(batch), gammas.shape[0]
    m, n = K.shape[-2:]
    flat = jax.tree.map(lambda x: x.reshape((size,) + x.shape[len(batch) :]), (data, K, abscissa, found))
    weight = jnp.eye(states)
    rtol = default_rank_rtol(data.delta_xx.shape[-2], vech_size(states) + m * states)

    def one(args):
        data, K, abscissa, found = args
        g0 = jnp.argmin(data.gamma)
        delta0, ixx0, ixu0, cost0, gamma0 = (
            data.delta_xx[g0],
            data.int_xx[g0],
            data.int_xu[g0],
            data.int_cost[g0],
            data.gamma[g0],
        )
        hi_index = jnp.clip(jnp.searchsorted(gammas, found.high), 0, G - 1)
        lo_index = jnp.clip(hi_index - 1, 0, G - 1)
        bracketed = jnp.isfinite(found.high) & (found.low > 0) & (gammas[lo_index] == found.low)

        def refine():
            def step(_, state):
                lo, hi, a_lo, a_hi, K_lo, estimate = state
                t = jnp.clip(-a_lo / (a_hi - a_lo), 0.1, 0.9)  # kept off the ends: regula falsi stalls on one side
                gamma = jnp.exp(jnp.log(lo) + t * (jnp.log(hi) - jnp.log(lo)))
                shifted = BellmanData((delta0 + (gamma0 - gamma) * ixx0)[None], ixx0[None], ixu0[None], cost0[None],
                                      gamma[None], data.max_abs_state)  # fmt: skip
                result = jax.tree.map(lambda x: x[0], learn(shifted, R, K_lo))
                cert = jax.tree.map(lambda x: x[0], _certify_problem(delta0, ixx0, ixu0, gamma0, data.max_abs_state,
                                                                      result.K[None, :, :states], weight, rtol))  # fmt: skip
                good = (result.status == Status.CONVERGED) & (cert.status == CertificateStatus.CERTIFIED)
                stable, unstable = good & (cert.verdict == Verdict.STABLE), good & (cert.verdict == Verdict.UNSTABLE)
                undecided = good & (cert.verdict == Verdict.UNDECIDED)  # within the band of 0: γ_c is here
                estimate = jnp.where(undecided, gamma, estimate)
                return (jnp.where(stable, gamma, lo), jnp.where(unstable, gamma, hi), jnp.where(stable, cert.abscissa, a_lo),
                        jnp.where(unstable, cert.abscissa, a_hi), jnp.where(stable, result.K, K_lo), estimate)  # fmt: skip

            start = (found.low, found.high, abscissa[lo_index], abscissa[hi_index], K[lo_index], jnp.asarray(jnp.nan))
            lo, hi, a_lo, a_hi, _, estimate = jax.lax.fori_loop(0, steps, step, start)
            t = jnp.clip(-a_lo / (a_hi - a_lo), 0.0, 1.0)
            interpolated = jnp.exp(jnp.log(lo) + t * (jnp.log(hi) - jnp.log(lo)))
            return GammaCritical(jnp.where(jnp.isnan(estimate), interpolated, estimate), lo, hi)

        return jax.lax.cond(bracketed, refine, lambda: found)

    out = jax.lax.map(one, flat)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)
