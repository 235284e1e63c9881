"""Algorithm 1: off-policy policy iteration by least squares on the data of eq. (28), and its verdict.

For the policy K^k being evaluated, every interval of every trajectory satisfies the
Bellman equation (28), written with its signs as in DESIGN §4::

    vech2(δ) · vech(D^k) + 2 ⟨Ixuᵀ - K^k Ixx, H⟩ = -Ic - ⟨K^kᵀ R K^k, Ixx⟩,   H = R K^{k+1}

(⟨·,·⟩ is the Frobenius product; B_fsᵀ D^k = -R K^{k+1}). The unknowns θ = (vech(D^k), vec(H))
number p = n(n+1)/2 + m n; stacked over the rows, (28) reads M(K^k) θ = b(K^k), with
``regressor`` giving M and b. The same data serve every iteration: only K^k changes.

Solving it soundly and fast. All data columns go into one matrix
Z = [vech2(δ) | vec(Ixuᵀ) | vech2(Ixx) | Ic], scaled to unit column norms and reduced by
one Householder QR, Z = Q R_Z (never the normal equations, which would square a condition
number of 1e10). M(K) and b(K) are linear images of Z's columns, so the rows of R_Z
diag(s) stand in for the data rows: the same least-squares problem, exactly, with at most
2 n(n+1)/2 + m n + 1 rows. In them M(K) is block upper triangular, with the value block
R11 (from the QR, the same for every K) and the gain block, which one small QR per
iteration makes triangular: T(K) = [[R11, X12(K)], [0, R22(K)]], column-scaled like M.

- When R11 is well conditioned, D is eliminated exactly by back substitution and each
  iteration solves only the small problem in H (rows ≤ p + 1, m n columns) by QR.
- When R11 is not (the data leave directions of D undetermined), or the fast iteration
  ends on a gain the data do not determine, policy iteration is run (again) with the
  minimum-norm solve at every step, by the SVD of T(K) or of its gain block.

The verdict (:class:`Status`, :class:`LearnStats`) is read off T(K) at the returned gain:
its singular values give ``rank`` and ``cond`` (estimated from triangular solves when
clearly full rank, exact by an SVD of the small triangle otherwise), its null space the
entries of K that the data determine (``identifiable``), and its inverse with the fit's
residual the gain's forward-error estimate, which stands only where the learned value
matrix is semidefinite to within its own error (:func:`_finish`). Nothing of the model enters.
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

DEFAULT_MAX_ITERS = 30
DEFAULT_TOL = 1e-9  # on the relative change of K between iterations
DEFAULT_ACCURACY = 1e-6  # on the estimated relative error of K: worse is `ill-conditioned`
DIVERGENCE_LIMIT = 1e8  # |X| or ‖K‖ beyond this: the behaviour policy or the iteration diverged
IDENTIFIABLE_RTOL = 1e-6  # an entry of K whose functional keeps this much of its norm in the null space is undetermined
# K0 is judged not admissible when its value matrix has λ_min(D⁰) < -ADMISSIBLE_RTOL ‖D⁰‖ (or below 10×
# the gain's estimated relative error of ‖D⁰‖, or 10 standard deviations of λ_min(D⁰) from the data, if
# larger): an observable mode with Re λ(A + B K0) > γ/2 makes D⁰ indefinite.
ADMISSIBLE_RTOL = 1e-6
# A line-searched fixed point stands if its value matrix is not indefinite beyond this: a
# non-stabilising solution's value is indefinite by a finite amount, while the data's D of the
# stabilising one can dip below zero by its error in its smallest eigenvalues (-3e-6 ‖D‖ seen
# on a 290-unknown problem, its gain right to 1e-7).
FIXED_POINT_RTOL = 1e-3
_COND_STEPS = 6  # Lanczos steps of each end of the condition estimate (closer than 10 power steps: bench/README.md)
_LANCZOS_STOP = 1e-13  # a Lanczos step whose new direction is below this of the operator's scale ends the run
# The line search (_step_length): a step may cancel at most one digit of the gain; its length is
# bracketed on a grid of this many points, then refined by this many Newton steps.
STEP_CANCELLATION = 0.1
_STEP_GRID = 65
_STEP_NEWTON = 8
# The error estimate reads the data's error level off the residual's k = N - rank degrees of
# freedom; with few of them the residual can be small by chance, so the level is taken at
# its upper confidence bound σ̂ sqrt(k / χ²_k(α)), exact below _CHI2_EXACT_DOF degrees.
NOISE_LEVEL_CONFIDENCE = 1e-3  # α
_CHI2_EXACT_DOF = 30


def _chi2_lower_quantile(k: int, alpha: float) -> float:
    """x with P(χ²_k < x) = alpha, by bisection on the series of the regularised lower incomplete gamma."""

    def cdf(x):
        a, half = 0.5 * k, 0.5 * x
        term = total = 1.0 / a
        for j in range(1, 500):
            term *= half / (a + j)
            total += term
            if term < 1e-17 * total:
                break
        return math.exp(a * math.log(half) - half - math.lgamma(a)) * total

    low, high = 0.0, float(k)
    for _ in range(100):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if cdf(mid) < alpha else (low, mid)
    return 0.5 * (low + high)


_CHI2_FACTOR = np.array(
    [np.inf] + [math.sqrt(k / _chi2_lower_quantile(k, NOISE_LEVEL_CONFIDENCE)) for k in range(1, _CHI2_EXACT_DOF + 1)]
)


def _noise_level_factor(dof):
    """sqrt(k / χ²_k(α)) for k = dof (traced): the table above, then Wilson–Hilferty (accurate for k > 30)."""
    k = jnp.maximum(dof, 1).astype(jnp.float64)
    z = -3.090232306167813  # the α = 1e-3 quantile of the standard normal
    wilson_hilferty = 1.0 / jnp.sqrt((1.0 - 2.0 / (9.0 * k) + z * jnp.sqrt(2.0 / (9.0 * k))) ** 3)
    exact = jnp.asarray(_CHI2_FACTOR)[jnp.clip(dof, 0, _CHI2_EXACT_DOF)]
    return jnp.where(dof <= _CHI2_EXACT_DOF, exact, wilson_hilferty)


def default_rank_rtol(rows: int, unknowns: int) -> float:
    """numpy's ``matrix_rank`` convention: singular values below max(N, p) ε σ_max count as zero."""
    return max(rows, unknowns) * float(np.finfo(np.float64).eps)


class Status(enum.IntEnum):
    """Outcome of one learning problem, in order of precedence (highest last); ``.message`` names the fix."""

    def __new__(cls, value: int, message: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.message = message
        return member

    CONVERGED = 0, "the data determine the gain to the requested accuracy and policy iteration has settled"
    ITERATION_CAP = (
        1,
        (
            "policy iteration stopped at max_iters before the change of K fell below tol: raise max_iters, or raise tol "
            "to the data's noise floor (stats.change shows where it stalled)"
        ),
    )
    ILL_CONDITIONED = (
        2,
        (
            "the data fix the gain only to stats.error_estimate, worse than the requested accuracy: add episodes or "
            "lengthen the intervals, excite more (a larger or wider exploration), or reduce the measurement noise"
        ),
    )
    RANK_DEFICIENT = (
        3,
        (
            "the data leave entries of the gain undetermined (see identifiable): add episodes from other initial "
            "states or lengthen the intervals, and excite every input"
        ),
    )
    NOT_ADMISSIBLE = (
        4,
        (
            "K0 is not admissible: its value matrix from the data is indefinite beyond the data's error, so "
            "A + B K0 - γ/2 I is not Hurwitz; pass a stabilising K0"
        ),
    )
    DIVERGED = 5, "the trajectory or the iteration diverged: K0 is not admissible, or the data are too inaccurate"
    NON_FINITE = 6, "the data contain NaN or inf: check the plant and the recorded signals"

    @property
    def label(self) -> str:
        """'converged', 'iteration-cap', 'ill-conditioned', 'rank-deficient', ..."""
        return self.name.lower().replace("_", "-")


STATUS_NAMES = {s.value: s.label for s in Status}


def status_name(code) -> str:
    """Readable name of a status code: 'converged', 'iteration-cap', 'rank-deficient', ..."""
    return Status(int(code)).label


class LearnStats(NamedTuple):
    """Diagnostics of one problem, all from the data (shapes without batch axes)."""

    iterations: jax.Array  # []  policy-iteration steps taken
    change: jax.Array  # []  last relative change of K
    rank: jax.Array  # []  numerical rank of the column-scaled regressor M(K) at rank_rtol
    unknowns: jax.Array  # []  p = n(n+1)/2 + m n
    cond: jax.Array  # []  σ_max / σ_min of the column-scaled M(K) (estimated when clearly full rank)
    value_determined: jax.Array  # []  bool: the data determine D too (rank < unknowns with this False: D only)
    residual: jax.Array  # []  ‖M θ - b‖ / ‖b‖: the Bellman residual (28) of the fit, relative
    error_estimate: jax.Array  # []  estimated ‖K - K_true‖ / ‖K‖ from the residual and the conditioning


class LearnResult(NamedTuple):
    """Result of Algorithm 1 for one problem (shapes without batch axes)."""

    K: jax.Array  # [m, n]  learned gain, u = K X (restricted to the determined part: see learn)
    P: jax.Array  # [n, n]  value matrix D of K, from the data
    status: jax.Array  # []  a Status code; Status(code).label / .message
    stats: LearnStats
    identifiable: jax.Array  # [m, n] bool: entries of K the data determine
    history: jax.Array  # [max_iters + 1, m, n] K^0, K^1, ... (NaN after the last) if kept, else [0, m, n]
    blocks: tuple = ()  # learned block by block (rfjax.blocks): each block's own LearnResult, in partition order

    def check(self) -> LearnResult:
        """Host-side: raise :class:`LearningError` naming every problem that is not ``converged``; else return self."""
        status = np.asarray(self.status)
        failed = np.argwhere(status != Status.CONVERGED)
        by_block = [np.asarray(block.status) for block in self.blocks]

        def line(index):
            index = tuple(int(i) for i in index)
            blocks = ", ".join(Status(int(b[index])).label for b in by_block)
            return f"{index}: {Status(int(status[index])).label}" + (f" (blocks: {blocks})" if blocks else "")

        if failed.size:
            lines = [line(index) for index in failed[:10]]
            kinds = sorted({Status(int(status[tuple(index)])) for index in failed})
            more = f" (and {len(failed) - 10} more)" if len(failed) > 10 else ""
            fixes = "; ".join(f"{s.label}: {s.message}" for s in kinds)
            raise LearningError(f"{len(failed)} of {status.size} problems not converged{more}: {', '.join(lines)}. {fixes}")
        return self


class LearningError(RuntimeError):
    """Raised by :meth:`LearnResult.check` for problems whose status is not ``converged``."""


def _data_matrix(data: BellmanData):
    """Z (one γ): [vech2(δ) | vec(Ixuᵀ) | vech2(Ixx) | Ic], ``[N, 2 n(n+1)/2 + m n + 1]``."""
    N, nv = data.delta_xx.shape
    n, m = data.int_xu.shape[-2:]
    w2 = off_diagonal_weights(n)
    U = jnp.swapaxes(data.int_xu, -1, -2).reshape(N, m * n)  # column a*n + q holds Ixu[q, a]
    return jnp.concatenate([data.delta_xx * w2, U, data.int_xx * w2, data.int_cost[:, None]], axis=1)


def _all_finite(Z, data: BellmanData):
    """Whether the data matrix Z and the flight's largest |X| are finite, by one reduction over Z (a NaN or an
    inf makes its largest |entry| so; an array of isfinite(Z) costs 0.3 ms a 290-unknown problem)."""
    return jnp.isfinite(jnp.max(jnp.abs(Z))) & jnp.isfinite(data.max_abs_state)


def _column_scale(M):
    norms = jnp.linalg.norm(M, axis=0)
    return jnp.where(norms > 0, norms, 1.0)


def _symmetric_rows(cols, n: int):
    """Row r of ``cols [r, nv]`` is vech2(S_r) of a symmetric S_r; returns S_r[p, q] at ``[p, q, r]``.

    The layout makes ⟨S_r, Kᵀ H⟩'s coefficient of vec(H), (K S_r)[a, q], one matrix product,
    K @ ·, for all rows, and leaves it in the layout the gain block's QR reads (:func:`_gain_columns`).
    Built by a gather of whole rows of the transposed columns (a scatter, as in unvech, or a
    gather of columns is much slower on CPU).
    """
    rows, cols_ = vech_indices(n)
    position = np.zeros((n, n), dtype=np.int32)
    position[rows, cols_] = position[cols_, rows] = np.arange(rows.size)
    S = jnp.take((cols / off_diagonal_weights(n)).T, position.reshape(-1), axis=0, mode="clip")
    return S.reshape(n, n, -1)


class _Rows(NamedTuple):
    """Rows laid out like Z, split by block once (slicing inside the iteration would copy them every step)."""

    D: jax.Array  # [r, nv]    vech2(δ) columns
    U_t: jax.Array  # [m n, r]   vec(Ixuᵀ) columns, transposed (as _gain_columns returns the gain block)
    cost: jax.Array  # [r]     Ic
    S: jax.Array  # [n, n, r]  _symmetric_rows of the vech2(Ixx) columns

    @classmethod
    def split(cls, Zrows, n: int, m: int) -> _Rows:
        nv = vech_size(n)
        S = _symmetric_rows(Zrows[:, nv + m * n : -1], n)
        return cls(Zrows[:, :nv], Zrows[:, nv : nv + m * n].T, Zrows[:, -1], S)


def _gain_columns(rows: _Rows, K, R):
    """The gain block of eq. (28) and its right-hand side on ``rows``, the block transposed.

    Returns ``(M_Hᵀ [m n, r], b [r])``: M_H = 2 (vec(Ixuᵀ) - coefficient of vec(H) in ⟨K S_r, H⟩),
    b = -(Ic + ⟨KᵀRK, S_r⟩), with ⟨KᵀRK, S_r⟩ = ⟨K S_r, R K⟩ read off the same coefficients.
    M_Hᵀ in row-major order is M_H in column-major order, the layout LAPACK's QR reads, so the
    block is not transposed in every iteration (bench/README.md).
    """
    m, n = K.shape
    coeff_t = (K @ rows.S.reshape(n, -1)).reshape(m * n, -1)  # [a*n + q, r] = (K S_r)[a, q]
    return 2.0 * (rows.U_t - coeff_t), -(rows.cost + (R @ K).reshape(-1) @ coeff_t)


def regressor(data: BellmanData, K, R) -> tuple[jax.Array, jax.Array]:
    """Eq. (28) for evaluating the policy K: ``M [N, p]`` and ``b [N]`` with M θ = b, θ = (vech(D), vec(H)).

    One problem and one γ: ``data`` fields without the ``G`` axis (``delta_xx [N, nv]``, ...).
    vec(H) is row-major (entry a*n + q is H[a, q]), H = R K⁺. The learner's ``rank`` and
    ``cond`` are those of M column-scaled to unit norms, evaluated at the returned K.
    """
    m, n = K.shape
    rows = _Rows.split(_data_matrix(data), n, m)
    M_H_t, b = _gain_columns(rows, K, R)
    return jnp.concatenate([rows.D, M_H_t.T], axis=1), b


def _triangular_cond(T):
    """σ_max / σ_min of an upper-triangular T by Lanczos on TᵀT and on its inverse (triangular solves only).

    Each end is the largest eigenvalue of the tridiagonal that :data:`_COND_STEPS` Lanczos
    steps give (:func:`_lanczos_top`): a lower bound of σ_max² and of 1/σ_min², so the
    estimate is ≤ the exact condition number, and from a start with a component along the
    extreme singular vectors it converges much faster than the power iteration it replaces
    (10 steps of power and inverse iteration: 42 passes over T, these 6 steps 24, and closer);
    the tests hold it against numpy's SVD. ``inf`` for a numerically singular T.
    """
    p = T.shape[-1]
    start = jnp.cos(1.0 + jnp.arange(p, dtype=T.dtype) * 0.7548776662466927)  # no sign pattern, no key needed
    start = start / jnp.linalg.norm(start)
    top = _lanczos_top(lambda v: T.T @ (T @ v), start)
    bottom = _lanczos_top(lambda v: jsl.solve_triangular(T, jsl.solve_triangular(T, v, trans="T"), lower=False), start)
    cond = jnp.sqrt(top * bottom)
    return jnp.where(jnp.isfinite(cond), cond, jnp.inf)


def _lanczos_top(apply, start):
    """The largest eigenvalue of the tridiagonal of :data:`_COND_STEPS` Lanczos steps on the symmetric
    operator ``apply`` from the unit vector ``start``: ≤ the operator's largest eigenvalue. Where the
    Krylov space closes (a new direction below :data:`_LANCZOS_STOP` of the largest diagonal entry so far,
    e.g. when it is smaller than the step count) the remaining steps add zeros, which leave it unchanged."""

    def step(j, state):
        previous, v, beta, alphas, betas = state
        w = apply(v) - beta * previous
        alpha = v @ w
        w = w - alpha * v
        alphas = alphas.at[j].set(alpha)
        beta = jnp.linalg.norm(w)
        go_on = beta > _LANCZOS_STOP * jnp.max(jnp.abs(alphas))
        beta = jnp.where(go_on, beta, 0.0)
        return v, jnp.where(go_on, w / jnp.where(go_on, beta, 1.0), 0.0), beta, alphas, betas.at[j].set(beta)

    zeros = jnp.zeros(_COND_STEPS, start.dtype)
    state = (jnp.zeros_like(start), start, jnp.zeros((), start.dtype), zeros, zeros)
    _, _, _, alphas, betas = jax.lax.fori_loop(0, _COND_STEPS, step, state)
    off = betas[:-1]
    return jnp.linalg.eigvalsh(jnp.diag(alphas) + jnp.diag(off, 1) + jnp.diag(off, -1))[-1]


def _min_norm(T, rhs, rtol):
    """Minimum-norm least squares by SVD, singular values below rtol σ_max dropped: ``(x, sv, Vt, keep)``."""
    U, sv, Vt = jnp.linalg.svd(T, full_matrices=False)
    keep = sv > rtol * sv[0]
    x = Vt.T @ jnp.where(keep, (U.T @ rhs) / jnp.where(keep, sv, 1.0), 0.0)
    return x, sv, Vt, keep


class _Triangle(NamedTuple):
    """T(K) θ_c ≈ rhs: the column-scaled regressor at K made upper triangular (θ = θ_c / c)."""

    T: jax.Array  # [p, p]
    rhs: jax.Array  # [p]
    scale: jax.Array  # [p]  column norms c of M(K)
    residual_rest: jax.Array  # []  the part of the residual no θ can reach
    b_norm: jax.Array  # []  ‖b(K)‖


def _reduced(data: BellmanData):
    """The once-per-problem part of the solve: R_Z diag(s) (the data rows, exactly) split into the
    value block's rows and the rest."""
    nv = data.delta_xx.shape[-1]
    n, m = data.int_xu.shape[-2:]
    Z = _data_matrix(data)
    finite = _all_finite(Z, data)
    s = jnp.where(finite, _column_scale(Z), 1.0)  # Z is zeroed where not finite: the factorisation stays finite
    Rz = jnp.linalg.qr(jnp.where(finite, Z / s, 0.0), mode="r")  # [min(N, width), width]
    # The triangle T(K) needs at least p + 1 rows: pad with zero rows (equations 0 = 0) if N is smaller.
    height = max(Rz.shape[0], nv + m * n + 1)
    Rz = jnp.zeros((height, Z.shape[1]), Z.dtype).at[: Rz.shape[0]].set(Rz)
    rows = Rz * s
    return finite, _Rows.split(rows[:nv], n, m), _Rows.split(rows[nv:], n, m)


def _triangle(top: _Rows, bottom: _Rows, K, R) -> _Triangle:
    mn = K.size
    M_top_t, b_top = _gain_columns(top, K, R)
    M_bottom_t, b_bottom = _gain_columns(bottom, K, R)
    nv = top.D.shape[0]
    c_D = _column_scale(top.D)
    c_H = jnp.sqrt(_column_scale(M_top_t.T) ** 2 + _column_scale(M_bottom_t.T) ** 2)
    Rb = _gain_qr(M_bottom_t, b_bottom, c_H)  # [m n + 1, m n + 1]: _reduced leaves p + 1 rows at least
    T = jnp.block([[top.D / c_D, M_top_t.T / c_H], [jnp.zeros((mn, nv), top.D.dtype), Rb[:mn, :mn]]])
    b_norm = jnp.sqrt(jnp.sum(b_top**2) + jnp.sum(b_bottom**2))
    return _Triangle(T, jnp.concatenate([b_top, Rb[:mn, mn]]), jnp.concatenate([c_D, c_H]), jnp.abs(Rb[mn, mn]), b_norm)


def _gain_qr(M_H_t, b, c=None):
    """R of the Householder QR of [M_H / c | b] (``M_H_t`` = M_Hᵀ; unscaled without ``c``): the gain block made
    triangular, with Qᵀb in its last column."""
    scaled = M_H_t if c is None else M_H_t / c[:, None]
    return jnp.linalg.qr(jnp.concatenate([scaled, b[None, :]], axis=0).T, mode="r")


def _solve_triangle(tri: _Triangle, nv: int, eliminate, rtol):
    """θ = (vech(D), vec(H)) from T(K): back substitution when D can be eliminated (R11 well
    conditioned) and the gain block is well conditioned; otherwise the minimum-norm solution
    (SVD) of the gain block, or of the whole triangle when D cannot be eliminated."""
    T11, T12, T22 = tri.T[:nv, :nv], tri.T[:nv, nv:], tri.T[nv:, nv:]

    def by_elimination():
        x_H = _solve_gain_block(T22, tri.rhs[nv:], rtol)
        x_D = jsl.solve_triangular(T11, tri.rhs[:nv] - T12 @ x_H, lower=False)
        return jnp.concatenate([x_D, x_H])

    return jax.lax.cond(eliminate, by_elimination, lambda: _min_norm(tri.T, tri.rhs, rtol)[0]) / tri.scale


def _solve_gain_block(T22, rhs, rtol):
    """The gain block's triangular solve, or its minimum-norm solve where its diagonal shows it near singular.

    The diagonal ratio is only a lower bound of the condition number: it chooses the solver
    of an iteration cheaply; the verdict at the end is read off the whole triangle.
    """
    d = jnp.abs(jnp.diag(T22))
    return jax.lax.cond(
        jnp.min(d) > 1e3 * rtol * jnp.max(d),
        lambda: jsl.solve_triangular(T22, rhs, lower=False),
        lambda: _min_norm(T22, rhs, rtol)[0],
    )


def _improved_gain(bottom: _Rows, K, R):
    """H(K) = R K⁺ from the gain block alone (D eliminated) by a triangular solve: the fast step.

    Valid when the value block is well conditioned and the gain block is not singular; where
    it is, the result is not finite or the verdict finds the gain undetermined, and the
    iteration is redone by minimum-norm solves (:func:`_learn_qr`). The columns are not scaled here:
    Householder QR and back substitution are invariant to column scaling up to roundoff, and their
    norms cost up to a tenth of the step (bench/README.md); the verdict is read off the scaled triangle.
    """
    mn = K.size
    M_H_t, b = _gain_columns(bottom, K, R)
    Rb = _gain_qr(M_H_t, b)
    return jsl.solve_triangular(Rb[:mn, :mn], Rb[:mn, mn], lower=False)


def _triangle_residual(tri: _Triangle, theta):
    """‖M θ - b‖ of the whole problem from its triangle: the triangle's misfit and the part no θ reaches."""
    return jnp.sqrt(jnp.sum((tri.T @ (theta * tri.scale) - tri.rhs) ** 2) + tri.residual_rest**2)


def _eliminated(tri: _Triangle, nv: int):
    """θ = (vech(D), vec(H)) from T(K) by back substitution (D eliminable, the gain block not singular), and
    the fit's residual: ``(θ, residual)``."""
    x_H = jsl.solve_triangular(tri.T[nv:, nv:], tri.rhs[nv:], lower=False)
    x_D = jsl.solve_triangular(tri.T[:nv, :nv], tri.rhs[:nv] - tri.T[:nv, nv:] @ x_H, lower=False)
    theta = jnp.concatenate([x_D, x_H]) / tri.scale
    return theta, _triangle_residual(tri, theta)


def _step_length(K, step, residual, curvature):
    """The t at which the gain K + t·step minimises ‖Ric‖_F along the Newton step: Ric(t) = (1 - t) residual - t² curvature.

    ``residual`` is the Riccati residual where the gain is K, ``curvature`` = stepᵀ R step.
    The quartic's minimiser lies in [0, 2] (its slope is -2‖residual‖² at 0 and ≥ 0 at 2);
    it is bracketed on a grid and refined by Newton's method on the slope. The length is
    capped where the new gain would cancel more than one digit (‖K + t step‖ <
    STEP_CANCELLATION t ‖step‖): a gain that is the small difference of large ones carries
    their evaluation's error, magnified. All from the learned gains: nothing of the model.
    """
    a = jnp.sum(residual * residual)
    b, c = jnp.sum(residual * curvature) / a, jnp.sum(curvature * curvature) / a  # the quartic over ‖residual‖²
    kk, ks, ss = jnp.sum(K * K), jnp.sum(K * step), jnp.sum(step * step)
    qa, qb = (1.0 - STEP_CANCELLATION**2) * ss, 2.0 * ks  # ‖K + t step‖² - (STEP_CANCELLATION t ‖step‖)²
    disc = qb * qb - 4.0 * qa * kk
    root = (-qb - jnp.sqrt(jnp.maximum(disc, 0.0))) / (2.0 * jnp.where(qa > 0, qa, 1.0))
    longest = jnp.where((disc > 0) & (root > 0), jnp.minimum(root, 2.0), 2.0)
    grid = jnp.linspace(0.0, 1.0, _STEP_GRID) * longest
    quartic = (1 - grid) ** 2 - 2 * b * (1 - grid) * grid**2 + c * grid**4
    i = jnp.argmin(quartic)
    low, high, t = grid[jnp.maximum(i - 1, 0)], grid[jnp.minimum(i + 1, _STEP_GRID - 1)], grid[i]
    for _ in range(_STEP_NEWTON):  # on the slope / 2 = 2 c t³ + 3 b t² + (1 - 2 b) t - 1, inside the bracket
        slope = 2 * c * t**3 + 3 * b * t**2 + (1 - 2 * b) * t - 1
        rate = 6 * c * t**2 + 6 * b * t + (1 - 2 * b)
        t = jnp.clip(t - slope / jnp.where(rate > 0, rate, jnp.inf), low, high)
    return jnp.where((a > 0) & jnp.isfinite(t), t, 1.0)


def _policy_iteration(improve, K0, *, max_iters: int, tol, keep_history: bool, line_search_R=None):
    """K^{k+1} = improve(K^k) until the relative change is below ``tol`` or a stop fires.

    With ``line_search_R`` (the input weight R): Newton's method with exact line search
    (Benner and Byers, IEEE TAC 43(1), 1998) in a model-free form. Policy iteration is
    Newton's method on the Riccati equation. Where the gain K was improved from the value
    matrix D_prev, the Riccati residual is -(K - K_prev)ᵀ R (K - K_prev); along the Newton
    step D_prev + t (D - D_prev), whose gains are K + t (K_new - K), it is (1 - t) Ric - t² V
    with V = (K_new - K)ᵀ R (K_new - K). The next policy is the one at the t that minimises its
    norm (:func:`_step_length`); the first step and the last (change ≤ tol) are plain. The
    fixed point is the same; far from it, where plain steps only halve a large gain, it is
    reached in fewer evaluations.

    Returns (K_last, iterations, change, history).
    """
    m, n = K0.shape
    history = jnp.full((max_iters + 1 if keep_history else 0, m, n), jnp.nan, K0.dtype)
    if keep_history:
        history = history.at[0].set(K0)

    def step(state):
        K, it, _, history, residual = state
        K_new = improve(K)
        change = jnp.linalg.norm(K_new - K) / jnp.maximum(jnp.linalg.norm(K_new), jnp.finfo(K.dtype).tiny)
        if line_search_R is not None:
            direction = K_new - K
            curvature = direction.T @ line_search_R @ direction
            plain = (it == 0) | (change <= tol)
            t = jnp.where(plain, 1.0, _step_length(K, direction, residual, curvature))
            K_new, residual = K + t * direction, (1.0 - t) * residual - t * t * curvature
        if keep_history:
            history = history.at[it + 1].set(K_new)
        return K_new, it + 1, change, history, residual

    def keep_going(state):
        K, it, change, _, _ = state
        sane = jnp.all(jnp.isfinite(K)) & (jnp.linalg.norm(K) < DIVERGENCE_LIMIT)
        return (it < max_iters) & (change > tol) & sane

    state = (K0, jnp.asarray(0), jnp.asarray(jnp.inf, K0.dtype), history, jnp.zeros((n, n), K0.dtype))
    return jax.lax.while_loop(keep_going, step, state)[:4]


class _Verdict(NamedTuple):
    """What the column-scaled regressor at the returned K says, before the status is decided."""

    rank: jax.Array
    cond: jax.Array
    identifiable: jax.Array  # [m, n]
    value_determined: jax.Array
    error_estimate: jax.Array


def _noise_level(residual_norm, dof):
    """The rows' error level σ from the fit's residual over its ``dof`` spare rows, at its upper confidence
    bound (see NOISE_LEVEL_CONFIDENCE); infinite without spare rows, whatever the residual (an exact fit of
    as many rows as unknowns has residual 0, and 0 × ∞ would be NaN)."""
    sigma = _noise_level_factor(dof) * residual_norm / jnp.sqrt(jnp.maximum(dof, 1).astype(residual_norm.dtype))
    return jnp.where(dof > 0, sigma, jnp.inf)


def _triangle_value_sd(tri: _Triangle, residual_norm, dof: int):
    """g ↦ the standard deviation of g · vech(D), D learned from the triangle's problem T θ_c = rhs
    (θ = θ_c / scale): σ ‖T⁻ᵀ (g / scale, 0)‖, σ the rows' error level (:func:`_noise_level`)."""
    sigma = _noise_level(residual_norm, dof)

    def sd(g):
        g_c = jnp.zeros(tri.T.shape[-1], tri.T.dtype).at[: g.size].set(g / tri.scale[: g.size])
        return sigma * jnp.linalg.norm(jsl.solve_triangular(tri.T, g_c, trans="T", lower=False))

    return sd


def _assess(T, scale, sv, Vt, keep, cond, residual_norm, rows_used: int, K, R, nv: int):
    """Rank, identifiability and the forward-error estimate from the SVD of the scaled regressor T
    (``sv``, ``Vt``, ``keep``), or, where ``Vt`` is None, from T's triangle when it is clearly full rank.

    Forward error: treating the rows' errors as independent with the variance the residual
    shows (at its upper confidence bound: without spare rows it is unknown, and the estimate
    infinite), Cov(θ_c) = σ² (TᵀT)⁺ and δK = R⁻¹ δH; plus roundoff, ε σ_1/σ_r over the kept directions. Newton's method
    (policy iteration) has a zero Jacobian at its fixed point, so the evaluation's error is the gain's.
    """
    m, n = K.shape
    p = nv + m * n
    eps = jnp.finfo(T.dtype).eps
    R_inv = jnp.linalg.inv(R)
    if Vt is None:  # full rank: the gain rows of T⁻¹ are those of the gain block's inverse
        rank = jnp.asarray(p)
        amplification = cond
        W = jsl.solve_triangular(T[nv:, nv:], jnp.eye(m * n, dtype=T.dtype), lower=False)  # [m n, m n]
        identifiable = jnp.ones((m, n), bool)
        value_determined = jnp.asarray(True)
    else:
        rank = jnp.sum(keep)
        amplification = sv[0] / jnp.min(jnp.where(keep, sv, jnp.inf))  # what the solution feels: kept directions only
        W = Vt[:, nv:].T * jnp.where(keep, 1.0 / jnp.where(keep, sv, 1.0), 0.0)  # gain rows of T⁺ = V Σ⁺ Uᵀ
        null = jnp.where(keep[:, None], 0.0, Vt)  # rows: the null space's directions
        # K[a, q] = Σ_b R⁻¹[a, b] H[b, q] = f · θ_c with f on the gain coordinates: determined iff f ⟂ null space.
        f = jnp.kron(R_inv, jnp.eye(n, dtype=T.dtype)) / scale[None, nv:]
        leak = jnp.linalg.norm(f @ null[:, nv:].T, axis=1) / jnp.linalg.norm(f, axis=1)
        identifiable = (leak < IDENTIFIABLE_RTOL).reshape(m, n)
        value_determined = jnp.max(jnp.linalg.norm(null[:, :nv], axis=0)) < IDENTIFIABLE_RTOL
    dof = rows_used - rank
    sigma = _noise_level(residual_norm, dof)
    dH = (W / scale[nv:, None]).reshape(m, n, -1)
    dK = jnp.einsum("ab,bqj->aqj", R_inv, dH)
    K_norm = jnp.maximum(jnp.linalg.norm(K), jnp.finfo(T.dtype).tiny)
    statistical = sigma * jnp.linalg.norm(dK) / K_norm
    roundoff = eps * amplification
    return _Verdict(rank, cond, identifiable, value_determined, jnp.sqrt(statistical**2 + roundoff**2))


def _verdict_from_triangle(tri: _Triangle, rows_used: int, K, R, nv: int, rtol, theta) -> _Verdict:
    """_assess on T(K): triangle estimates when the estimated condition is clearly below 1/rtol, the SVD otherwise."""
    T = tri.T
    residual = _triangle_residual(tri, theta)
    estimate = _triangular_cond(T)

    def by_triangle():
        return _assess(T, tri.scale, None, None, None, estimate, residual, rows_used, K, R, nv)

    def by_svd():
        _, sv, Vt, keep = _min_norm(T, tri.rhs, rtol)
        return _assess(T, tri.scale, sv, Vt, keep, sv[0] / sv[-1], residual, rows_used, K, R, nv)

    # The estimate is a lower bound: a margin of 10 keeps every doubtful case for the SVD.
    return jax.lax.cond(estimate < 0.1 / rtol, by_triangle, by_svd), residual


def _decide(finite, diverged, admissible, verdict: _Verdict, change, tol, accuracy, K):
    """The status of one problem: the single place where it is decided (precedence of Status)."""
    status = jnp.where(change <= tol, Status.CONVERGED, Status.ITERATION_CAP)
    # not "> accuracy": an error estimate that is NaN must not leave a gain converged
    status = jnp.where(~(verdict.error_estimate <= accuracy), Status.ILL_CONDITIONED, status)
    status = jnp.where(jnp.all(verdict.identifiable), status, Status.RANK_DEFICIENT)
    status = jnp.where(admissible, status, Status.NOT_ADMISSIBLE)
    diverged = diverged | (jnp.linalg.norm(K) >= DIVERGENCE_LIMIT)
    status = jnp.where(diverged, Status.DIVERGED, status)
    status = jnp.where(finite & jnp.all(jnp.isfinite(K)), status, Status.NON_FINITE)
    return status.astype(jnp.int32)


def _admissible(P, value_determined, error_estimate, rtol=ADMISSIBLE_RTOL, value_sd=None):
    """Model-free admissibility of a gain (K0, or a line search's fixed point at FIXED_POINT_RTOL): its value
    matrix P from the data is not indefinite beyond ``rtol`` ‖P‖ or 10× the estimated relative error of the
    returned gain, or, with ``value_sd`` (g ↦ the standard deviation of g · vech(P) from the data), beyond
    10× the standard deviation of P's smallest eigenvalue, vᵀ P v to first order: data too noisy to fix the
    sign of P say nothing about K0 (it is then their error that the status reports)."""
    P = 0.5 * (P + P.T)
    eig, vectors = jnp.linalg.eigh(P)
    margin = jnp.maximum(rtol, 10.0 * error_estimate) * jnp.max(jnp.abs(eig))
    if value_sd is not None:
        v = vectors[:, 0]
        sd = value_sd(vech(jnp.outer(v, v)) * off_diagonal_weights(P.shape[-1]))  # vᵀ P v = g · vech(P)
        margin = jnp.maximum(margin, jnp.where(jnp.isfinite(sd), 10.0 * sd, 0.0))
    return ~value_determined | (eig[0] >= -margin)


def _learn_qr(data: BellmanData, R, K0, *, max_iters, tol, accuracy, rank_rtol, keep_history):
    """One problem, one γ, by the reduced QR scheme of the module docstring, where the fast path does not stand.

    Policy iteration with the minimum-norm solve at every step where D cannot be
    eliminated (:func:`_solve_triangle`), so that K is the solution restricted to what the
    data determine; the verdict by the triangle's estimate or, where that is doubtful, by
    its SVD. :func:`learn` runs it on the problems that :func:`_learn_qr_fast` flags.
    """
    nv = data.delta_xx.shape[-1]
    m, n = K0.shape
    finite, top, bottom = _reduced(data)
    eliminate = _triangular_cond(top.D / _column_scale(top.D)) < 0.1 / rank_rtol  # R11, columns of unit norm

    def evaluate(K):
        tri = _triangle(top, bottom, K, R)
        return tri, _solve_triangle(tri, nv, eliminate, rank_rtol)

    def step(K):
        return jnp.linalg.solve(R, evaluate(K)[1][nv:].reshape(m, n))

    K, it, change, history = _policy_iteration(step, K0, max_iters=max_iters, tol=tol, keep_history=keep_history)
    tri, theta = evaluate(K)
    rows_used = data.delta_xx.shape[0]
    verdict, residual = _verdict_from_triangle(tri, rows_used, K, R, nv, rank_rtol, theta)
    P_sd = _triangle_value_sd(tri, residual, rows_used - theta.size)
    tri0, theta0 = evaluate(K0)
    P0_sd = _triangle_value_sd(tri0, _triangle_residual(tri0, theta0), rows_used - theta0.size)
    return _finish(data, finite, K, unvech(theta[:nv], n), P_sd, unvech(theta0[:nv], n), P0_sd, it, change, history,
                   verdict, residual / tri.b_norm, R, tol, accuracy)  # fmt: skip


def _learn_qr_fast(data: BellmanData, R, K0, *, max_iters, tol, accuracy, rank_rtol, keep_history, line_search):
    """The fast path, without a branch, and whether its answer stands: one problem, one γ.

    Policy iteration with D eliminated and triangular solves (:func:`_improved_gain`), the
    verdict from the triangle's condition estimate. Where the value block, the gain block
    or the final triangle is too close to singular for that, or K is not finite, ``sound``
    is False and :func:`learn` solves the problem again by :func:`_learn_qr`. Without
    branches it vectorises: small problems are solved many at a time. With ``line_search``
    (:func:`_policy_iteration`) the answer stands only if the value matrix of the returned
    gain is not clearly indefinite either: a line search may leave the stabilising gains,
    which plain steps from an admissible K0 never do, and a fixed point with a
    semidefinite value is the stabilising solution (of a detectable problem).
    """
    nv = data.delta_xx.shape[-1]
    m, n = K0.shape
    finite, top, bottom = _reduced(data)

    def step(K):
        return jnp.linalg.solve(R, _improved_gain(bottom, K, R).reshape(m, n))

    K, it, change, history = _policy_iteration(step, K0, max_iters=max_iters, tol=tol, keep_history=keep_history,
                                               line_search_R=R if line_search else None)  # fmt: skip
    rows_used = data.delta_xx.shape[0]
    tri = _triangle(top, bottom, K, R)
    theta, residual = _eliminated(tri, nv)
    estimate = _triangular_cond(tri.T)
    verdict = _assess(tri.T, tri.scale, None, None, None, estimate, residual, rows_used, K, R, nv)
    tri0 = _triangle(top, bottom, K0, R)
    theta0, residual0 = _eliminated(tri0, nv)
    P0_sd = _triangle_value_sd(tri0, residual0, rows_used - theta0.size)
    d = jnp.abs(jnp.diag(tri.T[nv:, nv:]))
    # T's first nv columns are [R11; 0] (unit column norms), so cond(T) ≥ cond(R11): where the
    # triangle's estimate passes, D can be eliminated too (as _learn_qr's test of R11 would find).
    sound = (
        (jnp.min(d) > 1e3 * rank_rtol * jnp.max(d))  # the gain block's triangular solve (_solve_gain_block)
        & (estimate < 0.1 / rank_rtol)  # the verdict by the triangle (_verdict_from_triangle), and D's elimination
        & jnp.all(jnp.isfinite(K))
    )
    P = unvech(theta[:nv], n)
    P_sd = _triangle_value_sd(tri, residual, rows_used - theta.size)
    if line_search:  # and plain steps decide what a line search does not settle
        admissible = _admissible(P, verdict.value_determined, verdict.error_estimate, FIXED_POINT_RTOL)
        sound = sound & admissible & (change <= tol)
    result = _finish(data, finite, K, P, P_sd, unvech(theta0[:nv], n), P0_sd, it, change, history, verdict,
                     residual / tri.b_norm, R, tol, accuracy)  # fmt: skip
    return result, sound


def _learn_svd(data: BellmanData, R, K0, *, max_iters, tol, accuracy, rank_rtol, keep_history):
    """One problem, one γ: minimum-norm least squares on the full N-row regressor, by SVD per iteration.

    Slower than "qr" (an SVD of the N × p regressor per iteration) and independent of its
    reductions: the reference the tests hold "qr" against.
    """
    nv = data.delta_xx.shape[-1]
    m, n = K0.shape
    finite = _all_finite(_data_matrix(data), data)
    clean = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), data)

    def evaluate(K):
        M, b = regressor(clean, K, R)
        c = _column_scale(M)
        x, sv, Vt, keep = _min_norm(M / c, b, rank_rtol)
        return x / c, (M, b, c, sv, Vt, keep)

    def improve(K):
        return jnp.linalg.solve(R, evaluate(K)[0][nv:].reshape(m, n))

    K, it, change, history = _policy_iteration(improve, K0, max_iters=max_iters, tol=tol, keep_history=keep_history)
    theta, (M, b, c, sv, Vt, keep) = evaluate(K)
    residual = jnp.linalg.norm(M @ theta - b)
    verdict = _assess(M / c, c, sv, Vt, keep, sv[0] / sv[-1], residual, M.shape[0], K, R, nv)
    theta0, (M0, b0, c0, sv0, Vt0, keep0) = evaluate(K0)

    def value_sd(residual, M, c, sv, Vt, keep):  # g ↦ σ ‖·‖ of Cov(θ_c) = σ² V Σ⁻² Vᵀ over the kept directions
        sigma = _noise_level(residual, M.shape[0] - jnp.sum(keep))
        return lambda g: (
            sigma * jnp.linalg.norm(jnp.where(keep, 1.0 / jnp.where(keep, sv, 1.0), 0.0) * (Vt[:, :nv] @ (g / c[:nv])))
        )  # (θ = θ_c / c)

    P_sd = value_sd(residual, M, c, sv, Vt, keep)
    P0_sd = value_sd(jnp.linalg.norm(M0 @ theta0 - b0), M0, c0, sv0, Vt0, keep0)
    return _finish(data, finite, K, unvech(theta[:nv], n), P_sd, unvech(theta0[:nv], n), P0_sd, it, change, history,
                   verdict, residual / jnp.linalg.norm(b), R, tol, accuracy)  # fmt: skip


def _finish(data, finite, K, P, P_sd, P0, P0_sd, it, change, history, verdict: _Verdict, residual, R, tol,
            accuracy) -> LearnResult:  # fmt: skip
    """The LearnResult of a learned problem; K0 judged admissible from its value P0 and P0's error (``P0_sd``).

    The returned gain is judged the same way, from its value P and P's error (``P_sd``): a
    stabilising gain's value matrix is semidefinite. Plain steps from an admissible K0 stay
    stabilising in exact arithmetic, but on data too noisy for the problem they can leave (a
    first step far too large, evaluated from the data inaccurately) and settle on a
    non-stabilising solution of the data's equations, whose error the first-order estimate
    does not see (a follower at γ = 0.1 with noise 1e-6: its gain 36 % off, estimated at 1.8e-3,
    its y channel's value eigenvalues down to -39.8 against 1.88 at the top; docs/verdict.md). Where the
    value is indefinite beyond its own error, the gain's error is unknown: the estimate is
    infinite, and the status never ``converged``.
    """
    # K0 is judged with the first-order estimate, before an unknown error makes it infinite (an
    # infinite margin would pass every K0).
    admissible = _admissible(P0, verdict.value_determined, verdict.error_estimate, value_sd=P0_sd)
    stabilising = _admissible(P, verdict.value_determined, verdict.error_estimate, value_sd=P_sd)
    verdict = verdict._replace(error_estimate=jnp.where(stabilising, verdict.error_estimate, jnp.inf))
    status = _decide(finite, data.max_abs_state > DIVERGENCE_LIMIT, admissible, verdict, change, tol, accuracy, K)
    bad = status == Status.NON_FINITE
    stats = LearnStats(
        iterations=it.astype(jnp.int32),
        change=change,
        rank=verdict.rank.astype(jnp.int32),
        unknowns=jnp.asarray(vech_size(P.shape[-1]) + K.size, jnp.int32),
        cond=verdict.cond,
        value_determined=verdict.value_determined,
        residual=residual,
        error_estimate=verdict.error_estimate,
    )
    return LearnResult(
        K=jnp.where(bad, jnp.nan, K),
        P=jnp.where(bad, jnp.nan, P),
        status=status,
        stats=stats,
        identifiable=verdict.identifiable & ~bad,
        history=history,
    )


_METHODS = {"qr": _learn_qr, "svd": _learn_svd}


@partial(jax.jit, static_argnames=("max_iters", "method", "keep_history", "batch_size", "warm_start", "line_search"))
def learn(
    data: BellmanData,
    R,
    K0,
    *,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol=DEFAULT_TOL,
    accuracy=DEFAULT_ACCURACY,
    rank_rtol=None,
    method: str = "qr",
    keep_history: bool = False,
    batch_size: int = 1,
    warm_start: bool = False,
    line_search: bool = False,
) -> LearnResult:
    """Algorithm 1 on collected data, for every problem and every discount factor, with its verdict.

    ``data`` has batch axes ``[...]`` in front of its own ``[G, N, ...]`` (as returned by a
    vmapped :func:`rfjax.rollout.collect`); ``R [..., m, m]`` and ``K0 [..., m, n]`` (the
    behaviour policy, also the first policy evaluated) broadcast against ``[...]``. The
    result has shape ``[..., G]`` in front of its fields' own shapes. Nothing of the model
    is used: only the data, the input weight R and K0.

    The verdict (``status``; see :class:`Status` for the fix each one names):

    - ``converged``: the data determine every entry of K, the estimated relative error
      ``stats.error_estimate`` is at most ``accuracy`` and the last change of K at most ``tol``.
    - ``rank_rtol`` (default max(N, p) ε, numpy's ``matrix_rank`` rule) decides ``rank``:
      singular values of the column-scaled M(K) below ``rank_rtol`` σ_max count as missing.
      Missing directions that lie in D alone do not enter K: K is still returned and judged,
      with ``stats.value_determined`` False (D is then the minimum-norm solution). Missing
      directions that enter K give ``rank-deficient``; ``identifiable`` marks the entries
      the data determine, and K is the minimum-norm solution in the column-scaled
      coordinates, i.e. the undetermined part set to zero, never a silent K0.
    - ``ill-conditioned``: determined, but only to an estimated error above ``accuracy``.
    - ``not-admissible``: the value matrix of K0 from the data is indefinite.

    ``method="qr"`` (default) is the reduced scheme of the module docstring;
    ``method="svd"`` the minimum-norm solve of the whole N-row regressor by SVD at every
    iteration (slower, the reference). Problems are independent: one whose data are
    rank-deficient, diverged or non-finite gets its status and leaves the others as if
    solved alone. ``batch_size``: at most this many problems vectorised together on the
    "qr" method's fast path, in batches evened out over the problems; it changes the speed
    (for the 27-unknown channel problems 32 at a time took 0.8x the CPU time of one at a
    time, and 1.6x the compile time), not the answer beyond roundoff.

    ``warm_start``: the discounts of a problem are learned in their order along the γ axis,
    and each policy iteration starts from the gain learned at the previous γ where that
    one is ``converged`` and its γ is not larger (K0 otherwise). That gain is admissible
    there: its A + B K - γ_prev/2 I is Hurwitz, so A + B K - γ/2 I is for every γ ≥ γ_prev.
    The fixed point is the same; on an ascending grid it is reached in fewer iterations.
    The admissibility check of the verdict is then that of the gain the iteration starts
    from. Needs ``data.gamma``.

    ``line_search``: the "qr" method's policy iteration takes Newton steps with exact line
    search on the Riccati residual, which the learned gains give (:func:`_policy_iteration`):
    the same fixed point in fewer iterations (from K0 = 0 at γ = 0.1, 12 instead of 21 for
    the rotorcraft's channels). A problem whose line-searched answer does not stand (not
    converged, or its value matrix indefinite) is solved again with plain steps, so its
    verdict is that of plain policy iteration. The default is plain steps, the paper's
    Algorithm 1; ``method="svd"`` always takes plain steps.
    """
    if method not in _METHODS:
        raise ValueError(f"learn: method must be one of {tuple(_METHODS)}, got {method!r}")
    batch = data.max_abs_state.shape
    size, gammas = math.prod(batch), data.delta_xx.shape[len(batch)]
    rows, nv = data.delta_xx.shape[-2:]
    m, n = jnp.shape(K0)[-2:]
    rank_rtol = default_rank_rtol(rows, nv + m * n) if rank_rtol is None else rank_rtol
    solve = partial(_METHODS[method], max_iters=max_iters, keep_history=keep_history)
    R = jnp.broadcast_to(R, batch + (m, m))
    K0 = jnp.broadcast_to(K0, batch + (m, n))
    tol, accuracy, rank_rtol = (jnp.broadcast_to(jnp.asarray(x, jnp.float64), batch) for x in (tol, accuracy, rank_rtol))

    def per_gamma(x):  # [..., G, *s] -> [size G, *s]
        return x.reshape((size * gammas,) + x.shape[len(batch) + 1 :])

    def per_problem(x):  # [..., *s] -> [size G, *s], repeated for each γ
        shape = x.shape[len(batch) :]
        return jnp.broadcast_to(x.reshape((size, 1) + shape), (size, gammas) + shape).reshape((size * gammas,) + shape)

    def one(args, solve=solve):
        dxx, ixx, ixu, ic, peak, R, K0, tol, accuracy, rank_rtol = args
        data = BellmanData(dxx, ixx, ixu, ic, None, peak)
        return solve(data, R, K0, tol=tol, accuracy=accuracy, rank_rtol=rank_rtol)

    def solve_all(args):
        if method == "svd":
            # One (problem, γ) at a time rather than one vmapped batch: on CPU each keeps its
            # working set in cache, which is faster (bench/README.md).
            return jax.lax.map(one, args)
        # The fast path for all, one (problem, γ) at a time unless batch_size says otherwise:
        # on CPU each keeps its working set in cache (bench/README.md), and every LAPACK call
        # stays unbatched (batched QR inside a multi-device shard_map can hang, DESIGN §6).
        # Then, one by one, _learn_qr where its answer does not stand (_redone), with the
        # branches of the verdict (lax.cond) run only where they are taken.
        fast = partial(_learn_qr_fast, max_iters=max_iters, keep_history=keep_history, line_search=line_search)
        first, sound = _map_in_batches(partial(one, solve=fast), args, batch_size)
        return _redone(one, first, sound, args)

    fields = (data.delta_xx, data.int_xx, data.int_xu, data.int_cost)
    problem_args = (data.max_abs_state, R, K0, tol, accuracy, rank_rtol)
    if not warm_start or gammas == 1:
        out = solve_all(tuple(map(per_gamma, fields)) + tuple(map(per_problem, problem_args)))
        return jax.tree.map(lambda x: x.reshape(batch + (gammas,) + x.shape[1:]), out)
    if data.gamma is None:
        raise ValueError("learn: warm_start needs data.gamma, the discount of each γ (as rfjax.rollout records it)")
    peak_f, R_f, K0_f, *options = (x.reshape((size,) + x.shape[len(batch) :]) for x in problem_args)  # [size, ...]

    def along_gamma(x):  # [..., G, *s] -> [G, size, *s]
        return jnp.moveaxis(x.reshape((size, gammas) + x.shape[len(batch) + 1 :]), 1, 0)

    def next_gamma(previous, at):
        K_prev, converged_prev, gamma_prev = previous
        gamma, *fields_at = at
        start = jnp.where((converged_prev & (gamma_prev <= gamma))[:, None, None], K_prev, K0_f)
        out = solve_all((*fields_at, peak_f, R_f, start, *options))
        return (out.K, out.status == Status.CONVERGED, gamma), out

    gamma = along_gamma(jnp.broadcast_to(data.gamma, batch + (gammas,)))
    previous = (K0_f, jnp.zeros(size, bool), gamma[0])
    out = jax.lax.scan(next_gamma, previous, (gamma,) + tuple(map(along_gamma, fields)))[1]  # [G, size, ...]
    return jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1).reshape(batch + (gammas,) + x.shape[2:]), out)


def _redone(solve, results, sound, args):
    """``results`` with problem i's replaced by ``solve`` of its ``args`` wherever ``sound[i]`` is False.

    A loop over those problems only, one at a time (most often none): a map over all of them
    with a branch each would slice every problem's data and results in and out.
    """
    size = sound.shape[0]
    unsound = jnp.nonzero(~sound, size=size, fill_value=0)[0]

    def redo(j, results):
        i = unsound[j]
        solved = solve(jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), args))
        return jax.tree.map(lambda x, y: jax.lax.dynamic_update_index_in_dim(x, y, i, 0), results, solved)

    return jax.lax.fori_loop(0, jnp.sum(~sound), redo, results)


def _map_in_batches(f, args, batch_size: int):
    """``lax.map(f, args)``, vmapped over at most ``batch_size`` problems at a time: the fewest batches, evened
    out (100 problems at 32 go as 4 of 25, not 4 of 32 with 28 copies), the last one padded with copies if need be."""
    size = jax.tree.leaves(args)[0].shape[0]
    if batch_size <= 1 or size <= 1:
        return jax.lax.map(f, args)
    chunks = -(-size // batch_size)
    batch_size = -(-size // chunks)
    pad = chunks * batch_size - size

    def batched(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
        return x.reshape((chunks, batch_size) + x.shape[1:])

    out = jax.lax.map(jax.vmap(f), jax.tree.map(batched, args))
    return jax.tree.map(lambda x: x.reshape((chunks * batch_size,) + x.shape[2:])[:size], out)
