"""vmrrt.geometry against shapely (float64) on random convex pairs and named edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_validity as ref

from vmrrt.model_free.geometry import convex_hull, polygon_area, signed_distance, smallest_singular_value

# float32 in image coordinates (|u|, |v| < 1e3 px, centred on the target first): the
# issue's bar is 1e-3 px; observed errors are ~1e-4 px.
_SD_TOL = 1e-3
_AREA_RTOL = 1e-4  # relative, float32 shoelace over ~1e4 px^2

_sd_batched = jax.jit(jax.vmap(signed_distance))
_sd_jit = jax.jit(signed_distance)


def _pairs(seed, n_each):
    rng = np.random.default_rng(seed)
    A, B, kinds = [], [], []
    for kind in ("separated", "overlapping", "nested", "touching"):
        for _ in range(n_each):
            a, b = ref.random_convex_pair(rng, kind)
            A.append(a)
            B.append(b)
            kinds.append(kind)
    return np.array(A), np.array(B), np.array(kinds)


def test_signed_distance_matches_shapely_on_random_pairs():
    A, B, kinds = _pairs(seed=0, n_each=300)
    # Drop up to 5 obstacle points in a third of the pairs (NaN = not delivered).
    rng = np.random.default_rng(1)
    for k in range(0, len(B), 3):
        B[k, rng.choice(8, size=rng.integers(1, 6), replace=False)] = np.nan
    want = np.array([ref.signed_distance(a, b) for a, b in zip(A, B)])
    got = np.asarray(_sd_batched(jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)))
    assert np.all(np.isfinite(got))
    err = np.abs(got - want)
    worst = int(np.argmax(err))
    assert err.max() < _SD_TOL, f"{kinds[worst]} pair {worst}: got {got[worst]}, shapely {want[worst]}"
    # On the unmasked pairs the categories are what they claim, so every regime was exercised.
    full = np.arange(len(B)) % 3 != 0
    assert np.all(want[full & (kinds == "separated")] > 0)
    assert np.all(want[full & (kinds == "nested")] < 0)
    assert np.all(np.abs(want[full & (kinds == "touching")]) < 1e-9)
    assert np.all(want[full & (kinds == "overlapping")] < 0)


def test_signed_distance_named_cases():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    sd = lambda a, b: float(_sd_jit(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))  # noqa: E731
    assert sd(sq, sq + [3, 0]) == pytest.approx(2.0, abs=1e-6)
    assert sd(sq, sq + [3, 4]) == pytest.approx(np.hypot(2, 3), abs=1e-6)  # vertex-vertex
    assert sd(sq, sq + [0.5, 0]) == pytest.approx(-0.5, abs=1e-6)  # overlap by half a side
    assert sd(sq, sq) == pytest.approx(-1.0, abs=1e-6)  # coincident: depth = one side
    assert sd(sq, sq + [1, 0]) == pytest.approx(0.0, abs=1e-6)  # sharing an edge
    assert sd(sq, sq * 0.2 + 0.4) == pytest.approx(-0.6, abs=1e-6)  # nested
    # Degenerate sets: a point, a segment, two collinear segments on one line.
    assert sd([[0.5, 0.5]], sq) == pytest.approx(-0.5, abs=1e-6)
    assert sd([[3.0, 0.5]], sq) == pytest.approx(2.0, abs=1e-6)
    assert sd([[0, 0], [1, 0]], [[3, 0], [5, 0]]) == pytest.approx(2.0, abs=1e-6)
    assert sd([[0, 0], [1, 0]], [[0.5, 0], [5, 0]]) == pytest.approx(0.0, abs=1e-6)
    assert sd([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(5.0, abs=1e-6)
    # No delivered point on one side: undefined, +inf.
    assert sd(sq, np.full((4, 2), np.nan)) == np.inf


def test_signed_distance_is_symmetric_and_masks_nan():
    A, B, _ = _pairs(seed=2, n_each=25)
    A, B = jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)
    ab = np.asarray(_sd_batched(A, B))
    ba = np.asarray(_sd_batched(B, A))
    np.testing.assert_allclose(ab, ba, atol=_SD_TOL)
    # A NaN point equals a point removed by the mask.
    B_nan = B.at[:, 0].set(jnp.nan)
    mask = jnp.ones(8, bool).at[0].set(False)
    masked = jax.jit(jax.vmap(lambda a, b: signed_distance(a, b, None, mask)))
    np.testing.assert_allclose(_sd_batched(A, B_nan), masked(A, B), atol=0)


def test_vmap_equals_loop_and_jit_equals_eager():
    A, B, _ = _pairs(seed=3, n_each=5)
    A, B = jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)
    stacked = np.array([float(_sd_jit(a, b)) for a, b in zip(A, B)])
    np.testing.assert_allclose(_sd_batched(A, B), stacked, atol=1e-4)
    np.testing.assert_allclose(signed_distance(A[0], B[0]), stacked[0], atol=1e-4)  # eager


def test_gradient_is_finite_with_undelivered_points():
    a = jnp.array([[0, 0], [10, 0], [10, 10], [0, 10]], jnp.float32)
    b = jnp.array([[12, 2], [20, 2], [20, 8], [12, 8], [jnp.nan, jnp.nan]], jnp.float32)
    grad = jax.jit(jax.grad(signed_distance))
    g = grad(a, b)
    assert np.all(np.isfinite(g))
    # Apart along x by 2: moving the target's right edge right closes the gap one for one.
    np.testing.assert_allclose(g[:, 0].sum(), -1.0, atol=1e-5)
    g_in = grad(a, b - jnp.array([5.0, 0.0]))  # overlapping by 3
    assert np.all(np.isfinite(g_in))


def test_convex_hull_matches_shapely():
    rng = np.random.default_rng(4)
    hull_b = jax.jit(jax.vmap(convex_hull))
    P = rng.uniform(0, 640, size=(200, 8, 2))
    P[::4, :3] = np.nan  # masked points take no part
    P[1::7, 5] = P[1::7, 4]  # duplicated points
    V, M = hull_b(jnp.asarray(P, jnp.float32))
    for p, v, m in zip(P, np.asarray(V), np.asarray(M)):
        want = ref.hull(p)
        wanted = np.asarray(want.exterior.coords)[:-1]
        got = v[m]
        assert len(got) == len(wanted)
        assert np.abs(got[:, None] - wanted[None]).max(-1).min(1).max() < 1e-3  # each got is a wanted
        assert float(polygon_area(jnp.asarray(v), jnp.asarray(m))) == pytest.approx(want.area, rel=_AREA_RTOL)


def test_smallest_singular_value_matches_numpy_svd():
    rng = np.random.default_rng(5)
    J = rng.normal(0, 300, size=(400, 8, 4))
    J[::4, :, 0] *= 1e-3  # nearly singular
    J[1::4, :, 1] = J[1::4, :, 2] * 0.999 + J[1::4, :, 1] * 0.001  # nearly dependent columns
    J[2::4, :, 3] = 0.0  # exactly singular
    want = np.linalg.svd(J, compute_uv=False)[:, -1]
    got = np.asarray(jax.jit(jax.vmap(smallest_singular_value))(jnp.asarray(J, jnp.float32)))
    # One-sided Jacobi works on J, not J^T J: the float32 error scales with sigma_max (measured
    # 1.3e-7 sigma_max; eigvalsh of J^T J is off by 0.5 px/rad on the nearly singular ones).
    sigma_max = np.linalg.svd(J, compute_uv=False)[:, 0].max()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * sigma_max)
    assert np.all(got[2::4] == 0.0)
    wide = jnp.asarray(J[:3].transpose(0, 2, 1), jnp.float32)  # (4, 8): min(m, n) = 4 singular values
    np.testing.assert_allclose(jax.vmap(smallest_singular_value)(wide), want[:3], rtol=1e-4, atol=1e-2)


def test_cheap_gradient_signed_distance_has_the_value_and_the_gradient():
    """The smoothing's hull distance: the value of ``signed_distance`` to the bit, its gradient through the
    winning axis only equal to reverse mode through every axis (apart, overlapping, missing points).
    Gradients are compared in float64 and against the reference run op by op: in float32, and in a compiled
    program (which fuses products), a near tie between two axes may go either way, and each choice is a
    valid gradient of the nearly tied maximum."""
    from vmrrt.model_free.geometry import signed_distance_cheap_grad

    rng = np.random.default_rng(0)
    grad_full = jax.grad(signed_distance, argnums=(0, 1))
    grad_cheap = jax.jit(jax.grad(signed_distance_cheap_grad, argnums=(0, 1)))
    signs = set()
    for t in range(200):
        a = (rng.normal(size=(4, 2)) * 50 + 200).astype(np.float32)
        b = (rng.normal(size=(8, 2)) * 50 + 200 + rng.normal(size=2) * 80).astype(np.float32)
        if t % 5 == 0:
            a[rng.integers(4)] = np.nan
        if t % 3 == 0:
            b[rng.integers(8, size=3)] = np.nan
        v = float(signed_distance(a, b))
        signs.add(v > 0)
        assert float(signed_distance_cheap_grad(a, b)) == v
        with jax.enable_x64(True):
            a64, b64 = jnp.asarray(a, jnp.float64), jnp.asarray(b, jnp.float64)
            for g, h in zip(grad_full(a64, b64), grad_cheap(a64, b64)):
                np.testing.assert_allclose(np.nan_to_num(np.asarray(h)), np.nan_to_num(np.asarray(g)), atol=1e-9)
    assert signs == {True, False}  # both regimes were met
