"""Small symmetric positive definite solves by a Cholesky factorisation unrolled over the (static) size.

Scalar arithmetic on batch arrays, which XLA fuses across a vmapped batch where a LAPACK call per
system does not. Used by the robust fits (``jacobian``: many 5×5 normal equations per neighbourhood)
and the servo's control law (one 4×4 damped system per step).
"""

from __future__ import annotations

import jax.numpy as jnp


def cholesky_solve(G, b, floor=1e-30, with_pivot: bool = False):
    """Solves ``G θ = b`` for small SPD ``G`` over a batch of systems.

    Args:
      G:          ``G[i][j]`` for i >= j (the upper triangle is not read): batch arrays (...,),
                  or a matrix (m, m) for one system
      b:          ``b[i]``: right-hand sides (..., r), one per row of G
      floor:      lower bound on the Cholesky pivots ``d_j²`` (clamped against rounding; for a
                  damped system ``G + μI`` pass μ, which bounds every pivot in exact arithmetic)
      with_pivot: also return the smallest relative pivot ``min_j d_j² / max(G_jj, tr(G) / m)``
                  (...,): about the squared sine of the angle between a column of the design and
                  the span of the columns before it, ~0 for a degenerate design

    Returns:
      θ (..., m, r), and the pivot (...,) with ``with_pivot``.
    """
    m = len(b)
    L = [[None] * m for _ in range(m)]
    mean_diag = sum(G[i][i] for i in range(m)) / m
    pivot = None
    for j in range(m):
        d = G[j][j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros_like(G[j][j]))
        d = jnp.sqrt(jnp.maximum(d, floor))
        L[j][j] = d
        if with_pivot:
            ratio = d * d / jnp.maximum(jnp.maximum(G[j][j], mean_diag), 1e-30)
            pivot = ratio if j == 0 else jnp.minimum(pivot, ratio)
        for i in range(j + 1, m):
            L[i][j] = (G[i][j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(d))) / d
    z = []
    for i in range(m):
        acc = b[i] - sum((L[i][k][..., None] * z[k] for k in range(i)), jnp.zeros_like(b[i]))
        z.append(acc / L[i][i][..., None])
    x = [None] * m
    for i in reversed(range(m)):
        acc = z[i] - sum((L[k][i][..., None] * x[k] for k in range(i + 1, m)), jnp.zeros_like(z[i]))
        x[i] = acc / L[i][i][..., None]
    theta = jnp.stack(x, axis=-2)
    return (theta, pivot) if with_pivot else theta


__all__ = ["cholesky_solve"]
