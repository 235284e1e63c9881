"""The model-based oracle: what the learner should find when the model is known (DESIGN §3).

Every function here uses the model (A, B, C); the learner never calls them. All of them
take leading batch axes (``[...]``) and broadcast them.

The discounted cost ∫ e^{-γ(τ-t)} (xᵀ Q x + uᵀ R u) dτ = xᵀ P x gives the discounted ARE

    (A - γ/2 I)ᵀ P + P (A - γ/2 I) + Q - P B R⁻¹ Bᵀ P = 0,    K = -R⁻¹ Bᵀ P,   u = K x

that is, the standard CARE for (A - γ/2 I, B). Its gain only guarantees
Re λ(A + B K) < γ/2: stability must be checked from eigenvalues.

Where a discounted ARE has no stabilising solution (A - γ/2 I not stabilisable, a mode on
the imaginary axis), P and K are NaN for that problem alone, never a finite wrong answer;
:func:`discounted_lqr_checked` gives a :class:`CareStatus` per problem. Weights that
break the contract (Q not PSD, R not PD) are refused with a ``ValueError`` when concrete.
"""

from __future__ import annotations

import enum
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import lu_factor, lu_solve

from . import _checks
from ._checks import require_x64
from ._defaults import GAMMA_MAX
from .formation import leader_matrices

_SIGN_MAX_ITERS = 100
_SIGN_TOL = 1e-10  # relative change of the sign iterate that ends the iteration (see _sign_iteration)
_KRONECKER_MAX_N = 5  # Lyapunov equations up to this size by the Kronecker form (see _lyapunov)
# Acceptance of a solution (relative, see _care): residual after refinement, closed-loop
# margin, and the most negative eigenvalue of P tolerated as roundoff. The margin is above
# √ε ≈ 1.5e-8: a mode of H on the imaginary axis that is a Jordan pair (an oscillator Q does
# not see) splits by O(√ε ‖H‖) under roundoff: its closed-loop image came out at -6.7e-10
# ‖A - S P‖_F in one build of XLA (unoptimised) and as no solution in another (test_oracle's
# oscillators).
_RESIDUAL_RTOL = 1e-8
_MARGIN_RTOL = 1e-7
_PSD_RTOL = 1e-8
# critical_discount: a local maximum of the scanned margin within this distance of 0 [s⁻¹] is
# climbed. On its log grid (96 points to γ = 1000, 7.6 % apart) a top that rises above 0 between
# two points lies at most about 1e-3 above them on the default study's followers.
PEAK_REACH = 0.05
GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
# siso_abscissa: a Markov parameter C Aᵏ B (k < n - 1) above this of ‖C‖ ‖A‖ᵏ ‖B‖ is a zero of the plant.
# The rotorcraft's channels have exact zeros there; a plant given in other coordinates keeps them
# to roundoff times the transformation's condition number.
SISO_DEGREE_RTOL = 1e-10


class CareStatus(enum.IntEnum):
    """Outcome of one CARE, in order of precedence (highest last). P and K are NaN unless SOLVED."""

    SOLVED = 0
    INACCURATE = 1  # the refined residual is not small: the sign iteration found no solution
    INDEFINITE = 2  # P is not PSD: Q was indefinite (only traced inputs get past the argument checks)
    NOT_STABILISING = 3  # none exists: (A, B) not stabilisable, or H has eigenvalues on the imaginary axis
    NON_FINITE = 4  # NaN or inf in A, B, Q or R⁻¹ (a singular R)


def solve_sylvester(A: jax.Array, B: jax.Array, C: jax.Array) -> jax.Array:
    """X with A X + X B = C, for ``A [n, n]``, ``B [m, m]``, ``C [n, m]`` (Kronecker form)."""
    n, m = C.shape
    lhs = jnp.kron(jnp.eye(m, dtype=A.dtype), A) + jnp.kron(B.T, jnp.eye(n, dtype=A.dtype))
    return jnp.linalg.solve(lhs, C.T.reshape(-1)).reshape(m, n).T


def solve_sylvester_triangular(A: jax.Array, T: np.ndarray, C: jax.Array) -> jax.Array:
    """X with A X + X T = C for a constant upper-triangular ``T [m, m]`` (a NumPy array), ``A [n, n]``, ``C [n, m]``.

    Bartels and Stewart's column recursion with T already triangular: column j solves
    (A + T_jj I) x_j = c_j - Σ_{i<j} T_ij x_i. Columns that depend only on earlier levels and
    share T_jj are solved together, with one LU per distinct T_jj: for the leader's
    A_s = [[0, I], [0, 0]] two solves with one LU of A, where the Kronecker form solves one
    system n m times as large.
    """
    T = np.asarray(T, dtype=np.float64)
    m = T.shape[0]
    if np.any(np.tril(T, -1)):
        raise ValueError("solve_sylvester_triangular: T must be upper triangular")
    level = np.zeros(m, int)
    for j in range(m):
        level[j] = 1 + max((level[i] for i in range(j) if T[i, j] != 0), default=-1)
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    factors = {d: lu_factor(A + d * eye) for d in dict.fromkeys(np.diag(T).tolist())}
    X = jnp.zeros(C.shape, jnp.result_type(A, C))
    for lev in range(level.max() + 1):
        for d, lu in factors.items():
            cols = np.flatnonzero((level == lev) & (np.diag(T) == d))
            if cols.size:
                rhs = C[:, cols] - X @ jnp.asarray(np.triu(T, 1)[:, cols])
                X = X.at[:, cols].set(lu_solve(lu, rhs))
    return X


def _sign_iteration(Z: jax.Array, W: jax.Array | None, tol: float):
    """sign(Z) by the scaled Newton iteration Z ← (cZ + (cZ)⁻¹)/2, c = |det Z|^(-1/dim).

    With ``W``, it also carries Roberts' companion W ← (cW + Z⁻¹ W Z⁻ᵀ / c)/2, which tends
    to 2X where Z X + X Zᵀ + W = 0 when Z is Hurwitz (then sign(Z) = -I). One LU gives both
    Z⁻¹ and the scale. Convergence is quadratic: the step whose change is below ``tol``
    (1e-10) lands at roundoff, so no polishing steps follow.
    """
    eye = jnp.eye(Z.shape[-1], dtype=Z.dtype)

    def step(state):
        Z, W, _, it = state
        lu, piv = lu_factor(Z)
        c = jnp.exp(-jnp.mean(jnp.log(jnp.abs(jnp.diagonal(lu)))))
        Z_inv = lu_solve((lu, piv), eye)
        Z_new = 0.5 * (c * Z + Z_inv / c)
        W_new = None if W is None else 0.5 * (c * W + Z_inv @ W @ Z_inv.T / c)
        change = jnp.linalg.norm(Z_new - Z) / jnp.linalg.norm(Z_new)
        return Z_new, W_new, change, it + 1

    def keep_going(state):
        _, _, change, it = state
        return (change > tol) & (it < _SIGN_MAX_ITERS) & jnp.isfinite(change)

    Z, W, _, _ = jax.lax.while_loop(keep_going, step, (Z, W, jnp.asarray(1.0, Z.dtype), 0))
    return Z, W


def _lyapunov(F: jax.Array, E: jax.Array) -> jax.Array:
    """X with F X + X Fᵀ + E = 0 for Hurwitz ``F [n, n]``; meaningless where F is not (the caller checks).

    Up to n = 5 the Kronecker form (:func:`solve_sylvester`, an n² × n² solve, O(n⁶)); above,
    the sign iteration (Roberts 1971; O(n³) a step, about ten steps, no Schur form). Measured
    on batches of 1000: 4 states 4 ms against 14 ms, 6 states 17 against 13, 12 states 210
    against 46, and 20 states (300 problems) 590 against 41.
    """
    if F.shape[-1] <= _KRONECKER_MAX_N:
        return solve_sylvester(F, F.T, -E)
    return 0.5 * _sign_iteration(F, E, _SIGN_TOL)[1]


def _riccati_residual(A, S, Q, P):
    """Aᵀ P + P A + Q - P S P, symmetrised, and the sum of the norms of its terms (its roundoff scale)."""
    AtP = A.T @ P
    PSP = P @ S @ P
    residual = AtP + AtP.T + Q - PSP
    scale = 2 * jnp.linalg.norm(AtP) + jnp.linalg.norm(Q) + jnp.linalg.norm(PSP)
    return 0.5 * (residual + residual.T), scale


@jax.custom_jvp
def _care(A: jax.Array, B: jax.Array, Q: jax.Array, R: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(P [n, n], status []) of one CARE; see :func:`care`. P is NaN unless status is SOLVED."""
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=A.dtype)
    S = B @ jnp.linalg.solve(R, B.T)
    S = 0.5 * (S + S.T)
    H = jnp.block([[A, -S], [-Q, -A.T]])
    Z, _ = _sign_iteration(H, None, _SIGN_TOL)
    # The stable subspace is range([I; P]) = null(Z + I), hence [Z12; Z22 + I] P = -[Z11 + I; Z21].
    lhs = jnp.concatenate([Z[:n, n:], Z[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([Z[:n, :n] + eye, Z[n:, :n]], axis=0)
    # Least squares by QR (a third of the time of lstsq's SVD). Where lhs is singular, the
    # stable subspace is no graph and P comes out non-finite: no stabilising solution.
    q, r = jnp.linalg.qr(lhs)
    P = jax.scipy.linalg.solve_triangular(r, q.T @ rhs)
    P = 0.5 * (P + P.T)
    # Near the imaginary axis sign(H) is ill-conditioned and P loses digits (a residual of
    # 7e-5 ‖Q‖ in the oscillator test). One Newton (Kleinman) step on the residual squares
    # the error: (A - S P)ᵀ X + X (A - S P) = -Res(P), P ← P + X.
    residual, _ = _riccati_residual(A, S, Q, P)
    X = _lyapunov((A - S @ P).T, residual)
    P = P + 0.5 * (X + X.T)

    data_finite = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(S)) & jnp.all(jnp.isfinite(Q))
    # With finite data a non-finite P means no stabilising solution: the sign iteration breaks
    # down only on eigenvalues of H on the imaginary axis, the QR solve only where the stable
    # subspace is no graph [I; P] (an unstabilisable mode).
    finite = jnp.all(jnp.isfinite(P))
    P_safe = jnp.where(finite, P, 0.0)
    residual, scale = _riccati_residual(A, S, Q, P_safe)
    accurate = jnp.linalg.norm(residual) <= _RESIDUAL_RTOL * scale
    A_closed = A - S @ P_safe
    # Stabilising means A - S P Hurwitz; a margin under roundoff's reach is a mode on the axis.
    stabilising = finite & (jnp.max(jnp.linalg.eigvals(A_closed).real) < -_MARGIN_RTOL * jnp.linalg.norm(A_closed))
    # With Q ⪰ 0 the stabilising P is PSD; Cholesky of P + ε‖P‖ I fails (NaN) otherwise.
    shifted = P_safe + _PSD_RTOL * jnp.linalg.norm(P_safe) * eye
    psd = jnp.all(jnp.isfinite(jnp.linalg.cholesky(shifted)))
    status = jnp.where(accurate, CareStatus.SOLVED, CareStatus.INACCURATE)
    status = jnp.where(psd, status, CareStatus.INDEFINITE)
    status = jnp.where(stabilising, status, CareStatus.NOT_STABILISING)
    status = jnp.where(data_finite, status, CareStatus.NON_FINITE).astype(jnp.int32)
    return jnp.where(status == CareStatus.SOLVED, P, jnp.nan), status


@_care.defjvp
def _care_jvp(primals, tangents):
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    P, status = _care(A, B, Q, R)
    Rinv_Bt = jnp.linalg.solve(R, B.T)
    A_closed = A - B @ (Rinv_Bt @ P)
    dS = dB @ Rinv_Bt + Rinv_Bt.T @ dB.T - Rinv_Bt.T @ dR @ Rinv_Bt
    E = dA.T @ P + P @ dA + dQ - P @ dS @ P
    # Kronecker form, not the sign iteration: reverse mode transposes this linear solve.
    dP = solve_sylvester(A_closed.T, A_closed, -E)
    return (P, status), (0.5 * (dP + dP.T), np.zeros(status.shape, jax.dtypes.float0))


def care(A: jax.Array, B: jax.Array, Q: jax.Array, R: jax.Array) -> jax.Array:
    """Stabilising solution P [n, n] of Aᵀ P + P A + Q - P B R⁻¹ Bᵀ P = 0 (one problem).

    Equivalent to ``scipy.linalg.solve_continuous_are(A, B, Q, R)``. Solved with the
    matrix sign function of the Hamiltonian, so Jordan blocks (the leader's double
    integrators) are no obstacle, then refined by one Newton (Kleinman) step, whose
    Lyapunov equation is solved by the Kronecker form up to 5 states and by the sign
    iteration above (O(n³), no Schur form; see ``_lyapunov``): the residual reaches scipy's
    even with Hamiltonian eigenvalues near the imaginary axis.

    All NaN unless it is found (:class:`CareStatus` says why; ``discounted_lqr_checked``
    returns it): the data must be finite, A - S P (S = B R⁻¹ Bᵀ) Hurwitz with a margin of
    1e-7 ‖A - S P‖_F, P PSD, and the refined residual within 1e-8 of the size of its terms.
    Differentiable (forward and reverse) by the implicit function theorem: the tangent
    solves a Lyapunov equation of the closed loop.
    """
    return _care(A, B, Q, R)[0]


def _shift(A, gamma):
    return A - 0.5 * gamma[..., None, None] * jnp.eye(A.shape[-1], dtype=A.dtype)


class LQRSolution(NamedTuple):
    """Discounted LQR of :func:`discounted_lqr_checked` (batch shape ``[...]``)."""

    P: jax.Array  # [..., n, n] value matrix, NaN where status is not SOLVED
    K: jax.Array  # [..., m, n] gain, u = K x, NaN likewise
    status: jax.Array  # [...] int32 CareStatus code; CareStatus(int(code)).name reads it


@jax.jit
def _discounted_lqr(A, B, Q, R, gamma) -> LQRSolution:
    require_x64()
    A, B, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, Q, R))
    gamma = jnp.asarray(gamma, dtype=jnp.float64)
    batch = jnp.broadcast_shapes(A.shape[:-2], B.shape[:-2], Q.shape[:-2], R.shape[:-2], gamma.shape)
    A, B, Q, R = (jnp.broadcast_to(x, batch + x.shape[-2:]) for x in (A, B, Q, R))
    gamma = jnp.broadcast_to(gamma, batch)
    solve = jnp.vectorize(_care, signature="(n,n),(n,m),(n,n),(m,m)->(n,n),()")
    P, status = solve(_shift(A, gamma), B, Q, R)
    K = -jnp.linalg.solve(R, jnp.swapaxes(B, -1, -2) @ P)
    return LQRSolution(P, K, status)


def _check_weights(Q, R) -> None:
    """Q ⪰ 0 and R ≻ 0 where their values are known; a tracer (inside jit, vmap, grad) is checked by nobody."""
    if not isinstance(Q, jax.core.Tracer):
        Q = _checks.as_float_array("Q", Q, 2)
        _checks.square("Q", Q)
        _checks.positive_semidefinite("Q", Q, strict=False)
    if not isinstance(R, jax.core.Tracer):
        R = _checks.as_float_array("R", R, 2)
        _checks.square("R", R)
        _checks.positive_semidefinite("R", R, strict=True)


def discounted_lqr_checked(A, B, Q, R, gamma) -> LQRSolution:
    """:func:`discounted_lqr` with a per-problem :class:`CareStatus`: ``LQRSolution(P, K, status)``."""
    _check_weights(Q, R)
    return _discounted_lqr(A, B, Q, R, gamma)


def discounted_lqr(A, B, Q, R, gamma) -> tuple[jax.Array, jax.Array]:
    """Discounted LQR: ``(P [..., n, n], K [..., m, n])`` with u = K x.

    Equivalent to ``scipy.linalg.solve_continuous_are(A - γ/2 I, B, Q, R)`` and
    K = -R⁻¹ Bᵀ P. ``A [..., n, n]``, ``B [..., n, m]``, ``Q [..., n, n]`` (PSD allowed),
    ``R [..., m, m]`` (PD), ``gamma [...]``; leading axes broadcast. The solve is jitted
    (:func:`care` per problem); the function is usable inside jit, vmap and grad.

    A concrete Q that is not symmetric PSD, or a concrete R that is not symmetric PD,
    raises ``ValueError`` naming it (traced weights cannot be checked here; the solve flags
    what it can). A problem without a stabilising solution, where no P makes
    A - γ/2 I - B R⁻¹ Bᵀ P Hurwitz (an unstabilisable plant, a mode on the shifted
    imaginary axis, the augmented tracking system at γ = 0), gets NaN in P and K while the
    rest of the batch is solved; :func:`discounted_lqr_checked` says why.
    """
    solution = discounted_lqr_checked(A, B, Q, R, gamma)
    return solution.P, solution.K


class TrackingSystem(NamedTuple):
    """Augmented tracking system of eqs. (11)-(15) for X = [x; ς] (shapes without batch)."""

    A: jax.Array  # A_fs [n+8, n+8] = blockdiag(A, A_s)
    B: jax.Array  # B_fs [n+8, m] = [B; 0]
    C: jax.Array  # C_fs [p, n+8] = [C, -C_s]; the tracking error is e = C_fs X
    Q: jax.Array  # Q̄ [n+8, n+8] = C_fsᵀ Q C_fs, so eᵀ Q e = Xᵀ Q̄ X


def tracking_system(A, B, C, Q) -> TrackingSystem:
    """Augmented follower-plus-reference system (A_fs, B_fs, C_fs, Q̄), batched over ``[...]``."""
    A, B, C, Q = (jnp.asarray(x) for x in (A, B, C, Q))
    A_s, C_s = leader_matrices(A.dtype)
    batch = jnp.broadcast_shapes(A.shape[:-2], B.shape[:-2], C.shape[:-2])
    n, m, r = A.shape[-1], B.shape[-1], A_s.shape[-1]
    A_fs = jnp.zeros(batch + (n + r, n + r), A.dtype)
    A_fs = A_fs.at[..., :n, :n].set(A).at[..., n:, n:].set(A_s)
    B_fs = jnp.zeros(batch + (n + r, m), A.dtype).at[..., :n, :].set(B)
    C_fs = jnp.concatenate([jnp.broadcast_to(C, batch + C.shape[-2:]), -jnp.broadcast_to(C_s, batch + C_s.shape)], -1)
    Q_bar = jnp.swapaxes(C_fs, -1, -2) @ Q @ C_fs
    return TrackingSystem(A_fs, B_fs, C_fs, Q_bar)


class TrackingGain(NamedTuple):
    """Optimal discounted tracker u = K_f x + K_s ς (eq. 12) and its value matrix (eq. 13)."""

    K_f: jax.Array  # [..., m, n]
    K_s: jax.Array  # [..., m, 8]
    D: jax.Array  # [..., n+8, n+8], the solution of the discounted ARE (16)

    @property
    def K(self) -> jax.Array:
        """K_fs = [K_f, K_s], shape ``[..., m, n+8]``."""
        return jnp.concatenate([self.K_f, self.K_s], -1)


def tracking_lqr(A, B, C, Q, R, gamma) -> TrackingGain:
    """Solution of the augmented discounted ARE (16), block by block.

    D11 solves the follower's own discounted ARE (18) with Q̄11 = Cᵀ Q C, which gives
    K_f (19); D12 then solves a Sylvester equation with the closed loop A + B K_f, and
    D22 a Lyapunov equation. Equal to ``discounted_lqr`` on ``tracking_system``, at a
    fraction of the cost. Needs γ > 0 (at γ = 0 the leader part of D is unbounded).
    """
    return tracking_lqr_for_leader(A, B, C, Q, R, gamma, *leader_matrices(jnp.float64))


@jax.jit
def tracking_lqr_for_leader(A, B, C, Q, R, gamma, A_s, C_s) -> TrackingGain:
    """:func:`tracking_lqr` for any leader ς̇ = A_s ς, y_r = C_s ς (``A_s [r, r]``, ``C_s [p, r]``), e.g. one axis of it."""
    A, B, C, Q, R, A_s, C_s = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, C, Q, R, A_s, C_s))
    gamma = jnp.asarray(gamma, dtype=jnp.float64)

    def one(A, B, C, Q, R, gamma):
        n, r = A.shape[-1], A_s.shape[-1]
        D11, K_f = discounted_lqr(A, B, C.T @ Q @ C, R, gamma)
        S = B @ jnp.linalg.solve(R, B.T)
        A_cl = A + B @ K_f - 0.5 * gamma * jnp.eye(n)
        A_sg = A_s - 0.5 * gamma * jnp.eye(r)
        Q12 = -C.T @ Q @ C_s
        Q22 = C_s.T @ Q @ C_s
        D12 = solve_sylvester(A_cl.T, A_sg, -Q12)
        D22 = solve_sylvester(A_sg.T, A_sg, -(Q22 - D12.T @ S @ D12))
        K_s = -jnp.linalg.solve(R, B.T @ D12)
        D = jnp.block([[D11, D12], [D12.T, 0.5 * (D22 + D22.T)]])
        return TrackingGain(K_f, K_s, D)

    batched = jnp.vectorize(one, signature="(n,n),(n,m),(p,n),(p,p),(m,m),()->(m,n),(m,r),(k,k)")
    return TrackingGain(*batched(A, B, C, Q, R, gamma))


def spectral_abscissa(M: jax.Array) -> jax.Array:
    """max Re λ(M) over the last two axes; M is Hurwitz iff this is negative."""
    return jnp.max(jnp.linalg.eigvals(M).real, axis=-1)


def gain_error(K, K_ref) -> jax.Array:
    """‖K − K_ref‖_F / ‖K_ref‖_F over the last two axes: how far a learned gain is from the oracle's."""
    return jnp.linalg.norm(K - K_ref, axis=(-2, -1)) / jnp.linalg.norm(K_ref, axis=(-2, -1))


def closed_loop_abscissa(A, B, K_f) -> jax.Array:
    """max Re λ(A + B K_f): the follower's stability margin under the gain K_f."""
    return spectral_abscissa(A + B @ K_f)


@jax.jit
def regulator_equations(A, B, C) -> tuple[jax.Array, jax.Array]:
    """Solution (χ [..., n, 8], Λ [..., m, 8]) of the output-regulation equations (8).

    A χ + B Λ = χ A_s and C χ = C_s, solved as one square linear system in vec(χ), vec(Λ).
    """
    A, B, C = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, C))
    A_s, C_s = leader_matrices(A.dtype)

    def one(A, B, C):
        n, m, r = A.shape[-1], B.shape[-1], A_s.shape[-1]
        eye_r = jnp.eye(r)
        top = jnp.concatenate([jnp.kron(eye_r, A) - jnp.kron(A_s.T, jnp.eye(n)), jnp.kron(eye_r, B)], 1)
        bottom = jnp.concatenate([jnp.kron(eye_r, C), jnp.zeros((C.shape[0] * r, m * r))], 1)
        rhs = jnp.concatenate([jnp.zeros(n * r), C_s.T.reshape(-1)])
        sol = jnp.linalg.solve(jnp.concatenate([top, bottom], 0), rhs)
        return sol[: n * r].reshape(r, n).T, sol[n * r :].reshape(r, m).T

    return jnp.vectorize(one, signature="(n,n),(n,m),(p,n)->(n,r),(m,r)")(A, B, C)


def regulator_gain(K_hat, chi, Lam) -> jax.Array:
    """Model-based law (9), u = K̂_f (x - χ ς) + Λ ς, as an augmented gain [K̂_f, Λ - K̂_f χ]."""
    return jnp.concatenate([K_hat, Lam - K_hat @ chi], -1)


@jax.jit
def tracking_bias(A, B, C, K_f, K_s) -> jax.Array:
    """Steady-state error matrix E = C Π - C_s [..., p, 8] of the tracker u = K_f x + K_s ς.

    Π solves (A + B K_f) Π + B K_s = Π A_s (DESIGN §3); once transients die out, the
    tracking error is e = E ς. Its velocity columns give the bias of a constant-velocity
    leader; its position columns vanish when the plant holds position without input (a4 = 0).
    """
    with jax.ensure_compile_time_eval():  # constants: the solve's structure is read off A_s
        A_s, C_s = (np.asarray(x) for x in leader_matrices(jnp.float64))

    def one(A, B, C, K_f, K_s):
        Pi = solve_sylvester_triangular(A + B @ K_f, -A_s, -B @ K_s)  # A_s is upper triangular (eq. 6)
        return C @ Pi - C_s

    return jnp.vectorize(one, signature="(n,n),(n,m),(p,n),(m,n),(m,r)->(p,r)")(A, B, C, K_f, K_s)


def discount_bound(B, C, Q, R) -> jax.Array:
    """The printed bound γ* = 2 ‖(B R⁻¹ Bᵀ Q̄)^{1/2}‖ of eq. (20), with Q̄ = Cᵀ Q C.

    M = B R⁻¹ Bᵀ Q̄ is not symmetric; its eigenvalues are those of
    (Q^{1/2} C B R^{-1/2})(Q^{1/2} C B R^{-1/2})ᵀ, so the norm of its square root is read
    as ‖Q^{1/2} C B R^{-1/2}‖₂. Every reading vanishes when C B = 0, as it does for every
    rotorcraft (each channel has relative degree two or more): the bound is then γ* = 0.
    """
    B, C, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (B, C, Q, R))

    def sqrt_psd(M):
        w, V = jnp.linalg.eigh(M)
        return (V * jnp.sqrt(jnp.clip(w, 0.0))) @ jnp.swapaxes(V, -1, -2)

    inv_sqrt_R = jnp.linalg.inv(sqrt_psd(R))
    M = sqrt_psd(Q) @ C @ B @ inv_sqrt_R
    return 2.0 * jnp.linalg.norm(M, ord=2, axis=(-2, -1))


def optimal_abscissa(A, B, Q, R, gamma) -> jax.Array:
    """max Re λ(A + B K(γ)) of the discounted-LQR gain K(γ), from the Hamiltonian's eigenvalues, without the CARE.

    The closed loop of the stabilising solution, A - γ/2 I + B K, has as eigenvalues the n
    stable eigenvalues of H = [[A - γ/2 I, -B R⁻¹ Bᵀ], [-Q, -(A - γ/2 I)ᵀ]], whose spectrum is
    symmetric about the imaginary axis. So the abscissa is γ/2 plus the n-th smallest real
    part of λ(H): one eigenvalue problem of size 2n instead of a CARE and a closed-loop
    eigenvalue problem. It equals ``closed_loop_abscissa(A, B, discounted_lqr(A, B, Q, R, γ)[1])``
    where (A - γ/2 I, B) is stabilisable and Q sees every mode of A - γ/2 I on or right of the
    imaginary axis (then the stabilising solution is the PSD one the CARE returns); every
    rotorcraft channel is controllable and observable from its position, so there it holds
    for every γ (tested against the CARE). ``A [..., n, n]``, ``B [..., n, m]``, ``Q [..., n, n]``,
    ``R [..., m, m]``, ``gamma [...]``.
    """
    A, B, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, Q, R))
    gamma = jnp.asarray(gamma, dtype=jnp.float64)
    n = A.shape[-1]
    shifted = _shift(A, gamma)
    S = B @ jnp.linalg.solve(R, jnp.swapaxes(B, -1, -2))
    batch = jnp.broadcast_shapes(shifted.shape[:-2], S.shape[:-2], Q.shape[:-2])
    shifted, S, Q = (jnp.broadcast_to(x, batch + x.shape[-2:]) for x in (shifted, S, Q))
    H = jnp.concatenate([jnp.concatenate([shifted, -S], -1), jnp.concatenate([-Q, -jnp.swapaxes(shifted, -1, -2)], -1)], -2)
    real = jnp.sort(jnp.linalg.eigvals(H).real, axis=-1)
    return 0.5 * gamma + real[..., n - 1]


def siso_abscissa(A, B, C, q, r, gamma) -> jax.Array:
    """:func:`optimal_abscissa` of a plant with one input and one output whose relative degree is
    its order n (C Aᵏ B = 0 for k < n - 1), with Q̄ = q CᵀC and R = r, from an n × n problem.

    With the transfer function N/Δ = C A^{n-1} B / det(zI - A), the closed-loop poles z of the
    discounted optimum (Chang and Letov's return difference, shifted by c = γ/2) are the roots
    with Re z < c of Δ(z) Δ(2c - z) + (q/r) N² = 0. In u = z (2c - z) that is
    det(uI - (2cA - A²)) + (q/r) N² = 0, a polynomial of degree n whose roots the companion
    matrix gives, and each root u gives z = u / (c + √(c² - u)) without cancellation. The
    polynomial's coefficients come from A's eigenvalues λ, as Π (u - λ (2c - λ)): built from
    traces of powers of 2cA - A² (Faddeev and LeVerrier) they lost the small roots where A's
    modes lie far apart, as at the edges of the worst-case search's box (α off by up to 1.6e-2).
    Against 40-digit eigenvalues of the Hamiltonian, for γ from 0.01 to 1000, it erred by at most
    2.7e-12 on 120 lateral channels at and near the corners of that box (the Hamiltonian route:
    1.8e-7) and 5.3e-15 on 60 channels of sampled draws (1.7e-11). NaN for a plant whose relative
    degree is below n (a Markov parameter C Aᵏ B, k < n - 1, above :data:`SISO_DEGREE_RTOL` of
    ‖C‖ ‖A‖ᵏ ‖B‖): it has zeros, which the formula leaves out.
    ``A [..., n, n]``, ``B [..., n, 1]``, ``C [..., 1, n]``, ``q``, ``r``, ``gamma`` ``[...]``.
    """

    def one(A, B, C, q, r, gamma):
        return _siso_margin(*_siso_plant(A, B, C), q / r, gamma)

    args = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, C, q, r, gamma))
    return jnp.vectorize(one, signature="(n,n),(n,m),(p,n),(),(),()->()")(*args)


def _siso_plant(A, B, C):
    """What :func:`siso_abscissa` needs of the plant at every γ: A's eigenvalues, N = C A^{n-1} B, and
    whether the relative degree is n (every earlier Markov parameter C Aᵏ B zero to :data:`SISO_DEGREE_RTOL`)."""
    n = A.shape[-1]
    A_norm, C_norm = jnp.linalg.norm(A), jnp.linalg.norm(C)  # Frobenius: ‖A‖_Fᵏ ≥ ‖Aᵏ‖
    AkB, bound, full_degree = B, jnp.linalg.norm(B), jnp.asarray(True)
    for _ in range(n - 1):
        full_degree &= jnp.abs(C @ AkB)[0, 0] <= SISO_DEGREE_RTOL * C_norm * bound
        AkB, bound = A @ AkB, bound * A_norm
    return jnp.linalg.eigvals(A), (C @ AkB)[0, 0], full_degree


def _siso_margin(eigenvalues, N, full_degree, weight, gamma):
    """α(γ) of :func:`siso_abscissa` from A's ``eigenvalues``, N and ``weight`` = q / r; NaN where the
    relative degree is not full."""
    n = eigenvalues.shape[-1]
    c = 0.5 * gamma
    phi = _monic_polynomial(eigenvalues * (2.0 * c - eigenvalues)).real.at[0].add(weight * N * N)
    companion = jnp.zeros((n, n), phi.dtype).at[1:, :-1].set(jnp.eye(n - 1, dtype=phi.dtype)).at[:, -1].set(-phi[:-1])
    u = jnp.linalg.eigvals(companion)
    return jnp.where(full_degree, jnp.max((u / (c + jnp.sqrt(c * c - u))).real), jnp.nan)


def _monic_polynomial(roots):
    """Coefficients of Π (u - rootᵢ), constant term first, ``[n + 1]``."""
    coefficients = jnp.zeros(roots.shape[-1] + 1, roots.dtype).at[0].set(1.0)
    for root in roots:  # multiply by (u - root)
        coefficients = jnp.concatenate([jnp.zeros(1, roots.dtype), coefficients[:-1]]) - root * coefficients
    return coefficients


MARGINS = ("care", "hamiltonian", "siso")


@partial(jax.jit, static_argnames=("grid_points", "root_steps", "margin"))
def critical_discount(
    A, B, C, Q, R, gamma_max=GAMMA_MAX, grid_points: int = 96, root_steps: int = 60, peak_steps: int = 24,
    margin: str = "care",
) -> jax.Array:  # fmt: skip
    """Exact critical discount γ_c [...]: the smallest γ at which A + B K_f(γ) stops being Hurwitz.

    K_f(γ) is the discounted-LQR gain of the follower (eq. 19). The margin
    α(γ) = max Re λ(A + B K_f(γ)) is scanned on γ = 0 and a log grid up to ``gamma_max``.
    α need not be monotone: it can rise above 0 and fall back between two grid points. So
    the highest local maximum of the scan before its first non-Hurwitz point, when it is
    within ``PEAK_REACH`` of 0, is climbed by ``peak_steps`` golden sections between its
    neighbours; a top above 0 is the first loss of stability. That first sign change is
    then narrowed to roundoff (a relative width of 4ε) by regula falsi, Illinois' variant,
    with bisection where an end's margin is NaN (:func:`_first_crossing`): a median of 11
    evaluations, at most 18, on the default study's lateral channels, where bisection took
    60; never more than ``root_steps``. ``inf`` when the loop stays Hurwitz up to ``gamma_max``
    (typical of followers with fast attitude loops); ``0`` when it is not Hurwitz even at
    γ = 0. A γ without a stabilising solution (NaN gain) counts as not Hurwitz.

    ``margin="care"`` evaluates α(γ) from the CARE's gain; ``"hamiltonian"`` from the
    Hamiltonian's eigenvalues (:func:`optimal_abscissa`: several times cheaper, and equal where
    its conditions hold, as on the rotorcraft's channels); ``"siso"`` from the return
    difference (:func:`siso_abscissa`: one input, one output and full relative degree, as
    every rotorcraft channel has; cheaper and more accurate again).
    """
    if margin not in MARGINS:
        raise ValueError(f"margin: must be one of {MARGINS}, got {margin!r}")
    if margin == "siso" and (jnp.shape(B)[-1], jnp.shape(C)[-2]) != (1, 1):
        raise ValueError(f"margin: 'siso' needs one input and one output, got B {jnp.shape(B)} and C {jnp.shape(C)}")
    A, B, C, Q, R = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, C, Q, R))
    gamma_max = jnp.asarray(gamma_max, dtype=jnp.float64)

    def one(A, B, C, Q, R, gamma_max):
        Q_bar = C.T @ Q @ C
        plant = _siso_plant(A, B, C) if margin == "siso" else None  # the same at every γ

        def alpha(gamma):  # the margin α(γ) = max Re λ(A + B K_f(γ)), by the chosen route
            if margin == "care":
                return closed_loop_abscissa(A, B, discounted_lqr(A, B, Q_bar, R, gamma)[1])
            if margin == "siso":
                return _siso_margin(*plant, Q[0, 0] / R[0, 0], gamma)
            return optimal_abscissa(A, B, Q_bar, R, gamma)

        grid = jnp.concatenate([jnp.zeros(1), jnp.geomspace(1e-3, 1.0, grid_points - 1) * gamma_max])
        margins = jax.vmap(alpha)(grid)
        # NaN: no stabilising solution, a mode of A - γ/2 I with Re λ ≥ 0 that no gain moves (or
        # need move: unobserved), so no gain of the family makes A + B K Hurwitz.
        unstable = ~(margins < 0)
        first = jnp.where(unstable.any(), jnp.argmax(unstable), grid_points)

        # The highest interior local maximum before `first`, climbed in log γ.
        index = jnp.arange(1, grid_points - 1)
        peaked = (margins[1:-1] >= margins[:-2]) & (margins[1:-1] >= margins[2:]) & (index + 1 < first)
        peaked &= margins[1:-1] > -PEAK_REACH
        k = index[jnp.argmax(jnp.where(peaked, margins[1:-1], -jnp.inf))]

        def golden(_, section):  # one new point a step: the kept interior point is the next step's other one
            a, b, c, d, f_c, f_d = section
            left = f_c >= f_d
            a, b = jnp.where(left, a, c), jnp.where(left, d, b)
            x = jnp.where(left, b - GOLDEN * (b - a), a + GOLDEN * (b - a))
            f_x = alpha(jnp.exp(x))
            return (a, b, jnp.where(left, x, d), jnp.where(left, c, x),
                    jnp.where(left, f_x, f_d), jnp.where(left, f_c, f_x))  # fmt: skip

        a, b = jnp.log(grid[k - 1]), jnp.log(grid[k + 1])
        climbs = jnp.where(peaked.any(), peak_steps, 0)
        c, d = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
        f_c, f_d = jax.vmap(alpha)(jnp.exp(jnp.stack([c, d])))
        a, b, *_ = jax.lax.fori_loop(0, climbs, golden, (a, b, c, d, f_c, f_d))
        top = jnp.exp(0.5 * (a + b))
        f_top = alpha(top)
        bump = peaked.any() & ~(f_top < 0)

        lo_index = jnp.clip(first - 1, 0, grid_points - 1)
        hi_index = jnp.clip(first, 0, grid_points - 1)
        lo = jnp.where(bump, grid[k - 1], grid[lo_index])
        hi = jnp.where(bump, top, grid[hi_index])
        f_lo = jnp.where(bump, margins[k - 1], margins[lo_index])
        f_hi = jnp.where(bump, f_top, margins[hi_index])
        bracketed = (unstable.any() | bump) & (first > 0)
        hi = _first_crossing(alpha, lo, hi, f_lo, f_hi, bracketed, root_steps)[0]
        gamma_c = jnp.where(~unstable.any() & ~bump, jnp.inf, jnp.where(first == 0, 0.0, hi))
        return gamma_c if plant is None else jnp.where(plant[-1], gamma_c, jnp.nan)  # "siso": NaN as its margin

    batched = jnp.vectorize(one, signature="(n,n),(n,m),(p,n),(p,p),(m,m),()->()")
    return batched(A, B, C, Q, R, gamma_max)


def _first_crossing(alpha, lo, hi, f_lo, f_hi, bracketed, max_steps: int):
    """The γ in (lo, hi] where α crosses from negative (at lo) to non-negative or NaN (at hi), to roundoff.

    Regula falsi on the bracket, Illinois' variant (an end kept twice in a row has its
    margin halved, so neither end stalls), the point held 2ε γ off either end (as in Brent's method);
    bisection where the unstable end's margin is NaN (no stabilising solution there). Ends at
    a relative width of 4ε or after ``max_steps``, and returns the unstable end (the
    smallest γ found not Hurwitz, as bisection did) and the number of evaluations.
    """
    eps = jnp.finfo(lo.dtype).eps

    def narrower(state):
        it, lo, hi, f_lo, f_hi, side = state
        falsi = jnp.isfinite(f_hi) & (f_hi > f_lo)
        t = jnp.where(falsi, f_lo / jnp.where(falsi, f_lo - f_hi, -1.0), 0.5)
        x = jnp.clip(lo + t * (hi - lo), lo + 2.0 * eps * hi, hi - 2.0 * eps * hi)  # Brent's least step off an end
        f_x = alpha(x)
        stable = f_x < 0
        f_lo = jnp.where(stable, f_x, jnp.where(side == -1, 0.5 * f_lo, f_lo))  # NaN counts as unstable
        f_hi = jnp.where(stable, jnp.where(side == 1, 0.5 * f_hi, f_hi), f_x)
        return it + 1, jnp.where(stable, x, lo), jnp.where(stable, hi, x), f_lo, f_hi, jnp.where(stable, 1, -1)

    def wider(state):
        it, lo, hi = state[:3]
        return bracketed & (it < max_steps) & (hi - lo > 4.0 * eps * hi)

    it, _, hi, *_ = jax.lax.while_loop(wider, narrower, (0, lo, hi, f_lo, f_hi, 0))
    return hi, it
