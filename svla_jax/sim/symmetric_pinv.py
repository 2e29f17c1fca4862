"""Pseudo-inverse of a small symmetric matrix in elementwise JAX ops (cyclic Jacobi eigen-decomposition).

OSC needs three pseudo-inverses per physics substep (the 6x6 task-space inertia and its two 3x3
blocks). `jnp.linalg.pinv` goes through an SVD, which on a GPU is cuSOLVER's batched Jacobi SVD:
about 0.4 ms per call for 2048 worlds of 6x6 matrices, 1.2 ms of each 6.5 ms substep (H200 profile,
docs/BENCHMARKS.md, "Where a control step's time goes"). Here one sweep of rotations holds the
matrix as n x n separate scalars (arrays over the vmapped batch), so every rotation is a few
multiply-adds that XLA fuses across the whole batch, with no library call.

For a symmetric A = V diag(w) V^T the SVD's singular values are |w|, so the pseudo-inverse is
V diag(1 / w) V^T over the eigenvalues with |w| > rtol * max|w| (rtol as `jnp.linalg.pinv`'s
default: 10 * n * eps), the others dropped: the same result as `jnp.linalg.pinv(A)`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

SWEEPS = 6  # cyclic Jacobi converges quadratically: 6x6 matrices reach float32 round-off after 5 sweeps


def _rotation(a_pp, a_qq, a_pq):
    """(c, s) of the Jacobi rotation that zeroes a_pq (Golub & Van Loan, sym.schur2)."""
    nonzero = a_pq != 0.0
    tau = (a_qq - a_pp) / (2.0 * jnp.where(nonzero, a_pq, 1.0))
    t = jnp.where(tau >= 0.0, 1.0, -1.0) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
    t = jnp.where(nonzero, t, 0.0)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    return c, t * c


def _sweep(a: list, v: list) -> tuple[list, list]:
    """One cyclic Jacobi sweep over every (p, q), p < q: a, v as n x n nested lists of scalars."""
    n = len(a)
    a, v = [list(row) for row in a], [list(row) for row in v]
    for p in range(n - 1):
        for q in range(p + 1, n):
            c, s = _rotation(a[p][p], a[q][q], a[p][q])
            # A <- J^T A J and V <- V J, J the identity with [[c, s], [-s, c]] at rows/columns p, q
            a[p], a[q] = [c * x - s * y for x, y in zip(a[p], a[q])], [s * x + c * y for x, y in zip(a[p], a[q])]
            for row in a + v:
                row[p], row[q] = c * row[p] - s * row[q], s * row[p] + c * row[q]
    return a, v


def eigh(matrix: jnp.ndarray, sweeps: int = SWEEPS) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(w (n,), v (n, n)) with matrix = v @ diag(w) @ v.T, for a symmetric (n, n) matrix (the upper
    triangle is read). Unsorted eigenvalues; vmap over leading axes.

    The sweeps run in a fori_loop (one sweep's rotations unrolled in its body): unrolling all of them
    gives XLA a graph of ~15k scalar ops that takes minutes to compile on CPU."""
    n = matrix.shape[-1]
    if matrix.shape != (n, n):
        raise ValueError(f"eigh takes one square matrix (vmap over batches), got shape {matrix.shape}")
    upper = jnp.triu(matrix)
    symmetric = upper + jnp.triu(matrix, 1).T

    def body(_, carry):
        a, v = carry
        a, v = _sweep([[a[i, j] for j in range(n)] for i in range(n)], [[v[i, j] for j in range(n)] for i in range(n)])
        return jnp.stack([jnp.stack(row) for row in a]), jnp.stack([jnp.stack(row) for row in v])

    a, v = jax.lax.fori_loop(0, sweeps, body, (symmetric, jnp.eye(n, dtype=matrix.dtype)))
    return jnp.diagonal(a), v


def symmetric_pinv(matrix: jnp.ndarray, sweeps: int = SWEEPS) -> jnp.ndarray:
    """Moore-Penrose pseudo-inverse of a symmetric (n, n) matrix; equals jnp.linalg.pinv(matrix)."""
    n = matrix.shape[-1]
    w, v = eigh(matrix, sweeps)
    cutoff = 10.0 * n * jnp.finfo(matrix.dtype).eps * jnp.max(jnp.abs(w))
    inv_w = jnp.where(jnp.abs(w) > cutoff, 1.0 / jnp.where(w == 0.0, 1.0, w), 0.0)
    # sum_k v[i, k] / w[k] v[j, k] as a multiply and a short reduction (fused; a 6x6 dot would be a
    # library GEMM call per use under vmap)
    return jnp.sum(v[:, None, :] * (v * inv_w)[None, :, :], axis=-1)
