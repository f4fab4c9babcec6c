"""The servo's noise median (``track.nan_median_nonneg``, sort-free) against NumPy's ``nanmedian``: random
windows over six decades, ties, zeros, NaN gaps, a single value and none."""

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.track import MAD_NORMAL, SECOND_DIFF_VAR, nan_median_nonneg, noise_scale


def test_median_equals_numpy_nanmedian():
    rng = np.random.default_rng(0)
    f = jax.jit(nan_median_nonneg)
    for _ in range(400):
        N = int(rng.integers(1, 300))
        a = np.abs(rng.normal(size=N) * 10 ** rng.uniform(-3, 3)).astype(np.float32)
        if rng.random() < 0.3:
            a = np.round(a, 1)  # ties
        if rng.random() < 0.2:
            a[rng.random(N) < 0.5] = 0.0
        a[rng.random(N) < rng.random()] = np.nan
        ref = np.float32(np.nanmedian(a)) if np.isfinite(a).any() else np.float32(0.0)
        np.testing.assert_allclose(float(f(jnp.asarray(a))), ref, rtol=1e-6, atol=0)
    assert float(f(jnp.asarray([3.5], jnp.float32))) == 3.5
    assert float(f(jnp.full(8, jnp.nan, jnp.float32))) == 0.0


def test_noise_scale_is_the_mad_of_the_window():
    rng = np.random.default_rng(1)
    w = np.abs(rng.normal(size=(32, 4, 2))).astype(np.float32)
    w[:10] = np.nan
    expect = np.nanmedian(w) / (MAD_NORMAL * np.sqrt(SECOND_DIFF_VAR))
    np.testing.assert_allclose(float(noise_scale(jnp.asarray(w), 16)), expect, rtol=1e-6)
    assert float(noise_scale(jnp.asarray(w), 10_000)) == 0.0  # too few samples: not measured yet
