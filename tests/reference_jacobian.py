"""Slow, obviously correct float64 NumPy references for the Jacobian estimators, and a synthetic camera.

The reference fit follows the documented algorithm of ``vmrrt.model_free.jacobian.fit`` with plain
loops over points, subsets, iterations and neighbours; it takes the minimal subsets
as an argument (drawn by ``vmrrt.model_free.jacobian.subset_indices``) so both see the same ones.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

HUBER_C = 2.0
TUKEY_C = 4.685
RAYLEIGH_MEDIAN = np.sqrt(2.0 * np.log(2.0))

# ------------------------------------------------------------------------- synthetic camera

_POINTS = np.array(
    [[-0.3, -0.2, 0.0], [0.3, -0.2, 0.0], [0.3, 0.2, 0.0], [-0.3, 0.2, 0.05], [0.0, 0.0, 0.3], [0.1, -0.1, -0.2]]
)
NQ, NPTS = 4, len(_POINTS)
NY = 2 * NPTS


def _rot(axis: int, a):
    c, s = jnp.cos(a), jnp.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = jnp.eye(3).at[i, i].set(c).at[j, j].set(c).at[i, j].set(-s).at[j, i].set(s)
    return R


def synthetic_features(q):
    """A pinhole camera on a 4-joint pan/tilt/roll/dolly mount viewing 6 points: (4,) -> (12,) pixels."""
    R = _rot(1, q[0]) @ _rot(0, q[1]) @ _rot(2, q[2])
    cam = jnp.array([0.0, 0.0, -2.0]) + R @ jnp.array([0.0, 0.0, 0.5 * q[3]])
    pc = (jnp.asarray(_POINTS) - cam) @ R  # camera frame, looking along +z
    uv = jnp.stack([320.0 + 500.0 * pc[:, 0] / pc[:, 2], 240.0 + 500.0 * pc[:, 1] / pc[:, 2]], -1)
    return uv.reshape(-1)


def corrupt(rng: np.random.Generator, y: np.ndarray, ratio: float, noise: float = 0.5):
    """Gaussian noise, and in a fraction ``ratio`` of rows each point replaced by a random pixel w.p. 1/2."""
    y = y + noise * rng.normal(size=y.shape)
    n, ny = y.shape
    rows = rng.random(n) < ratio
    pts = (rng.random((n, ny // 2)) < 0.5) & rows[:, None]
    yp = y.reshape(n, ny // 2, 2).copy()
    yp[pts] = rng.uniform([0, 0], [640, 480], size=(pts.sum(), 2))
    return yp.reshape(n, ny), pts


# ---------------------------------------------------------------------------- reference fit


def _weight(estimator, u):
    if estimator == "huber":
        return 1.0 if u <= HUBER_C else HUBER_C / u
    if estimator == "tukey":
        return (1.0 - (u / TUKEY_C) ** 2) ** 2 if u < TUKEY_C else 0.0
    return 1.0


def reference_fit(estimator, dq, y, valid, subsets=None, n_iter=8, n_rescale=3, min_scale=0.5, n_score=16):
    """Float64 loop reference of ``vmrrt.model_free.jacobian.fit``.

    Returns a dict: J (ny, nq), y0 (ny,), weights (K, npts), scale (npts,), point_ok (npts,).
    """
    dq, y = np.asarray(dq, np.float64), np.asarray(y, np.float64)
    valid = np.asarray(valid, bool)
    K, nq = dq.shape
    ny = y.shape[1]
    npts, m = ny // 2, nq + 1
    J = np.zeros((ny, nq))
    y0 = np.zeros(ny)
    weights = np.zeros((K, npts))
    scale = np.full(npts, min_scale)
    point_ok = np.zeros(npts, bool)
    X = np.concatenate([np.ones((K, 1)), dq], axis=1)
    nbr = valid & np.all(np.isfinite(dq), axis=1)
    rms = np.sqrt(np.sum(np.where(nbr[:, None], dq, 0.0) ** 2) / max(nbr.sum() * nq, 1)) + 1e-12
    X_unit = np.concatenate([np.ones((K, 1)), np.where(nbr[:, None], dq, 0.0) / rms], axis=1)  # as the fit scales it
    for p in range(npts):
        Y = y[:, 2 * p : 2 * p + 2]
        rows = [k for k in range(K) if valid[k] and np.all(np.isfinite(Y[k])) and np.all(np.isfinite(dq[k]))]
        n = len(rows)
        if n < m:
            continue
        point_ok[p] = True

        def solve(w):
            A = sum(w[i] * np.outer(X[k], X[k]) for i, k in enumerate(rows))
            b = sum(w[i] * np.outer(X[k], Y[k]) for i, k in enumerate(rows))
            return np.linalg.solve(A, b)  # (m, 2)

        def resid(theta):
            return np.array([np.linalg.norm(Y[k] - X[k] @ theta) for k in rows])

        def mad(r):
            return max(np.median(r) * (1.0 + 5.0 / max(n - m, 1)) / RAYLEIGH_MEDIAN, min_scale)

        if estimator == "ls":
            theta = solve(np.ones(n))
        else:
            best, theta = np.inf, None
            for s in range(subsets.shape[0]):
                sub = [int(k) for k in subsets[s, p]]
                G = X_unit[sub].T @ X_unit[sub]
                G = G + (1e-6 * np.trace(G) / len(G) + 1e-9) * np.eye(len(G))
                d = np.diag(np.linalg.cholesky(G))
                if np.min(d * d / np.maximum(np.diag(G), np.trace(G) / len(G))) < 1e-4:  # degenerate subset (repeated or collinear configurations)
                    continue
                th = np.linalg.solve(X[sub], Y[sub])
                score = np.median(resid(th)[:n_score])  # the first n_score valid neighbours
                if score < best:
                    best, theta = score, th
            if theta is None:  # every subset degenerate: the least-squares start
                theta = solve(np.ones(n))
            sc = 1.0
            for it in range(n_iter):
                r = resid(theta)
                if it < n_rescale:
                    sc = mad(r)
                w = np.array([_weight(estimator, ri / sc) for ri in r])
                if np.sum(w > 1e-6) >= m:
                    theta = solve(w)
        r = resid(theta)
        scale[p] = mad(r)
        for i, k in enumerate(rows):
            weights[k, p] = _weight(estimator, r[i] / scale[p])
        y0[2 * p : 2 * p + 2] = theta[0]
        J[2 * p : 2 * p + 2] = theta[1:].T
    return dict(J=J, y0=y0, weights=weights, scale=scale, point_ok=point_ok)


def reference_broyden(J, dq, dy, alpha=1.0):
    """One unguarded Broyden update, float64."""
    J, dq, dy = (np.asarray(a, np.float64) for a in (J, dq, dy))
    return J + alpha * np.outer(dy - J @ dq, dq) / (dq @ dq)
