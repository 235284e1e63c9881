"""Half-vectorisation of symmetric matrices: the unique (vech) basis of D in eq. (28).

``vech(M)`` lists the upper triangle row by row, n(n+1)/2 entries. For symmetric M and S,
⟨M, S⟩ = Σ_ij M_ij S_ij = vech2(M) · vech(S), where vech2 doubles the off-diagonal
entries; so a quadratic form Xᵀ D X is vech2(X Xᵀ) · vech(D).
"""

import jax.numpy as jnp
import numpy as np


def vech_size(n: int) -> int:
    return n * (n + 1) // 2


def vech_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n)


def vech(M):
    """``[..., n, n] -> [..., n(n+1)/2]``, by static slices (a gather is slower on CPU)."""
    return jnp.concatenate([M[..., i, i:] for i in range(M.shape[-1])], axis=-1)


def vech_outer(x):
    """vech(x xᵀ) for ``x [..., n]`` without forming the full outer product."""
    rows, cols = vech_indices(x.shape[-1])
    return x[..., rows] * x[..., cols]


def off_diagonal_weights(n: int) -> np.ndarray:
    """1 on the diagonal, 2 off it: vech2(M) = vech(M) * off_diagonal_weights(n)."""
    rows, cols = vech_indices(n)
    return np.where(rows == cols, 1.0, 2.0)


def unvech(v, n: int):
    """Symmetric ``[..., n, n]`` from its vech ``[..., n(n+1)/2]``, by a gather (a scatter is slower on CPU)."""
    rows, cols = vech_indices(n)
    position = np.zeros((n, n), dtype=np.int32)
    position[rows, cols] = position[cols, rows] = np.arange(rows.size)
    return v[..., position]
