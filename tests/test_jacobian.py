"""Estimators (LS / Huber / Tukey) against the float64 reference, degenerate cases, Broyden."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reference_jacobian import NQ, NY, corrupt, reference_broyden, reference_fit, synthetic_features
from vmrrt.model_free.jacobian import MIN_SCALE_PX, broyden, fit, fit_huber, fit_ls, fit_tukey, subset_indices

K = 32
_REF_TOL = 2e-3  # relative: float32 normal equations vs float64 solves on unit-scaled offsets
_SCALE_TOL = 1e-2  # relative: MAD scales from float32 residuals; two subsets whose LMedS scores tie within
# 0.3 % (seed 2, 30 %) can start float32 and float64 from different subsets, and the IRLS then fixes
# its scale 0.7 % apart
_NOISEFREE_TOL = 2e-2  # the bound for noise-free data (curvature of the true map is the error)
_BROYDEN_SECANT_TOL = 1e-4
_JIT_TOL = 1e-4  # relative Frobenius: XLA fuses float32 reductions differently when jitted  # float32 rounding of J dq for pixel-sized entries

_true_J = jax.jit(jax.jacfwd(synthetic_features))
_features = jax.jit(jax.vmap(synthetic_features))
_fit = {
    est: jax.jit(functools.partial(fit, estimator=est)) for est in ("ls", "huber", "tukey")
}


def neighbourhood(seed, ratio=0.0, noise=0.5, k=K, radius=0.03):
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(-0.2, 0.2, NQ)
    dq = rng.uniform(-radius, radius, (k, NQ))
    y, bad = corrupt(rng, np.asarray(_features(jnp.asarray(q0 + dq, jnp.float32))), ratio, noise)
    return q0, dq.astype(np.float32), y.astype(np.float32), bad


def relerr(J, Jt):
    return float(np.linalg.norm(np.asarray(J) - Jt) / np.linalg.norm(Jt))


@pytest.mark.parametrize("estimator", ["ls", "huber", "tukey"])
@pytest.mark.parametrize("ratio", [0.0, 0.3])
def test_matches_float64_reference(estimator, ratio):
    for seed in range(3):
        q0, dq, y, _ = neighbourhood(seed, ratio)
        y[3, 4:6] = np.nan  # a missing reading
        valid = np.ones(K, bool)
        valid[-2:] = False  # padded neighbours
        key = jax.random.key(seed)
        f = _fit[estimator](key, dq, y, valid)
        pvalid = valid[:, None] & np.isfinite(y.reshape(K, -1, 2)).all(-1)
        subsets = np.asarray(subset_indices(key, jnp.asarray(pvalid), 16, NQ + 1))
        ref = reference_fit(estimator, dq, y, valid, subsets)
        for p in range(NY // 2):
            rows = slice(2 * p, 2 * p + 2)
            assert relerr(f.J[rows], ref["J"][rows]) < _REF_TOL, (estimator, seed, p)
        np.testing.assert_allclose(f.y0, ref["y0"], rtol=_REF_TOL, atol=1e-2)
        np.testing.assert_allclose(f.scale, ref["scale"], rtol=_SCALE_TOL, atol=1e-4)
        np.testing.assert_allclose(f.weights, ref["weights"], atol=3e-2)  # 0.7 % in scale: 0.02 in a Tukey weight
        np.testing.assert_array_equal(f.point_ok, ref["point_ok"])


@pytest.mark.parametrize("estimator", ["huber", "tukey"])
def test_shared_subsets_equal_per_point_subsets(estimator):
    """Every point read at every (real) neighbour: one set of subsets for all points is the same fit,
    compared at the robust start itself (no IRLS step: the start is what the subsets decide)."""
    per_point = jax.jit(functools.partial(fit, estimator=estimator, shared_subsets=False, n_iter=0))
    shared = jax.jit(functools.partial(fit, estimator=estimator, shared_subsets=True, n_iter=0))
    _, dq, y, _ = neighbourhood(0, 0.3)
    other = per_point(jax.random.key(99), dq, y, np.ones(K, bool))
    assert relerr(other.J, np.asarray(per_point(jax.random.key(0), dq, y, np.ones(K, bool)).J)) > 1e-3  # keys matter
    for seed in range(3):
        _, dq, y, _ = neighbourhood(seed, 0.3)
        valid = np.ones(K, bool)
        valid[-3:] = False  # padded neighbours
        key = jax.random.key(seed)
        a, b = per_point(key, dq, y, valid), shared(key, dq, y, valid)
        assert relerr(b.J, np.asarray(a.J)) < 1e-4, (estimator, seed)
        np.testing.assert_allclose(b.weights, a.weights, atol=1e-4)
        np.testing.assert_allclose(b.scale, a.scale, rtol=1e-4)
        np.testing.assert_array_equal(b.point_ok, a.point_ok)


def test_subsets_are_distinct_and_valid():
    rng = np.random.default_rng(0)
    pvalid = rng.random((K, 6)) < 0.6
    idx = np.asarray(subset_indices(jax.random.key(1), jnp.asarray(pvalid), 64, NQ + 1))
    for s in range(64):
        for p in range(6):
            if pvalid[:, p].sum() >= NQ + 1:
                assert len(set(idx[s, p])) == NQ + 1
                assert pvalid[idx[s, p], p].all()


@pytest.mark.parametrize("estimator", ["ls", "huber", "tukey"])
def test_noise_free_recovers_true_jacobian(estimator):
    for seed in range(3):
        q0, dq, y, _ = neighbourhood(seed, 0.0, noise=0.0)
        f = _fit[estimator](jax.random.key(0), dq, y, np.ones(K, bool))
        assert relerr(f.J, np.asarray(_true_J(jnp.asarray(q0, jnp.float32)))) < _NOISEFREE_TOL


def test_scale_floor_with_few_neighbours_per_parameter():
    # 8 neighbours for 5 parameters, noise-free: the MAD of an interpolating fit is ~0; the floor holds.
    q0, dq, y, _ = neighbourhood(5, 0.0, noise=0.0, k=8)
    f = _fit["tukey"](jax.random.key(0), dq, y, np.ones(8, bool))
    np.testing.assert_allclose(f.scale, MIN_SCALE_PX)
    assert np.all(np.asarray(f.weights) > 0.9)  # curvature residuals are not down-weighted as outliers
    f = jax.jit(functools.partial(fit, estimator="tukey", min_scale=1e-3))(jax.random.key(0), dq, y, np.ones(8, bool))
    assert np.all(np.asarray(f.scale) < 0.1)  # without it, the scale collapses


def test_tukey_survives_40_percent_outliers_ls_does_not():
    err = {"ls": [], "tukey": []}
    for seed in range(20):
        q0, dq, y, _ = neighbourhood(100 + seed, 0.4)
        Jt = np.asarray(_true_J(jnp.asarray(q0, jnp.float32)))
        for est in err:
            err[est].append(relerr(_fit[est](jax.random.key(seed), dq, y, np.ones(K, bool)).J, Jt))
    assert np.median(err["tukey"]) < 0.1
    assert np.median(err["ls"]) > 3 * np.median(err["tukey"])


def test_tukey_weights_flag_the_corrupted_readings():
    q0, dq, y, bad = neighbourhood(7, 0.3)
    f = _fit["tukey"](jax.random.key(0), dq, y, np.ones(K, bool))
    far = bad & (np.asarray(f.u) > 0)  # every corrupted reading; random pixels are far off
    assert np.all(np.asarray(f.weights)[far] < 0.05)
    assert np.median(np.asarray(f.weights)[~bad]) > 0.8


@pytest.mark.parametrize("estimator", ["ls", "huber", "tukey"])
def test_degenerate_neighbourhoods_are_finite_and_flagged(estimator):
    q0, dq, y, _ = neighbourhood(3)
    key = jax.random.key(0)
    line = np.outer(np.linspace(-0.02, 0.02, K), [1.0, 0.5, -0.3, 0.2]).astype(np.float32)
    y_line = np.asarray(_features(jnp.asarray(q0 + line, jnp.float32)))
    few = np.zeros(K, bool)
    few[:NQ] = True
    nan_pt = y.copy()
    nan_pt[:, :2] = np.nan
    cases = {
        "fewer than nq+1": (dq, y, few),
        "on a line": (line, y_line, np.ones(K, bool)),
        "NaN readings": (dq, nan_pt, np.ones(K, bool)),
        "empty": (np.zeros_like(dq), np.full_like(y, np.nan), np.zeros(K, bool)),
        "all NaN": (dq * np.nan, y, np.ones(K, bool)),
    }
    for name, (a, b, v) in cases.items():
        f = _fit[estimator](key, a, b, v)
        for field in ("J", "y0", "weights", "u", "scale", "cond"):
            assert np.all(np.isfinite(np.asarray(getattr(f, field)))), (name, field)
        if name in ("fewer than nq+1", "empty", "all NaN"):
            assert not np.any(f.point_ok), name
            assert np.all(np.asarray(f.J) == 0), name
        if name == "NaN readings":
            assert not f.point_ok[0] and np.all(f.point_ok[1:])
        if name == "on a line":
            assert float(f.cond) > 1e3, name
    assert float(_fit[estimator](key, dq, y, np.ones(K, bool)).cond) < 10


def test_vmap_equals_loop_and_jit_equals_eager():
    data = [neighbourhood(s, 0.2) for s in range(4)]
    dq = np.stack([d[1] for d in data])
    y = np.stack([d[2] for d in data])
    valid = np.ones((4, K), bool)
    keys = jax.random.split(jax.random.key(0), 4)
    batched = jax.jit(jax.vmap(functools.partial(fit, estimator="tukey")))(keys, dq, y, valid)
    for i in range(4):
        jitted = _fit["tukey"](keys[i], dq[i], y[i], valid[i])
        assert relerr(batched.J[i], np.asarray(jitted.J)) < _JIT_TOL
    # Eager (op by op) against jitted: LS, the cheapest kernel to run op by op.
    eager = fit_ls(dq[0], y[0], valid[0])
    assert relerr(_fit["ls"](None, dq[0], y[0], valid[0]).J, np.asarray(eager.J)) < _JIT_TOL
    for wrapper, args in ((fit_huber, (keys[0],)), (fit_tukey, (keys[0],))):
        shapes = jax.eval_shape(wrapper, *args, dq[0], y[0], valid[0])
        assert shapes.J.shape == (NY, NQ) and shapes.weights.shape == (K, NY // 2)


def test_bad_input_raises():
    q0, dq, y, _ = neighbourhood(0)
    with pytest.raises(ValueError, match="unknown estimator"):
        fit(None, dq, y, np.ones(K, bool), estimator="ransac")
    with pytest.raises(ValueError, match="needs a PRNG key"):
        fit(None, dq, y, np.ones(K, bool), estimator="tukey")
    with pytest.raises(ValueError, match="fit expects"):
        fit_ls(dq, y[:, :-1], np.ones(K, bool))
    with pytest.raises(ValueError, match="fit expects"):
        fit_ls(dq, y, np.ones(K - 1, bool))


# ------------------------------------------------------------------------------------ Broyden


def test_broyden_secant_equation_and_reference():
    rng = np.random.default_rng(0)
    J0 = rng.normal(size=(NY, NQ)).astype(np.float32) * 100
    dq = rng.normal(size=NQ).astype(np.float32) * 0.01
    dy = rng.normal(size=NY).astype(np.float32)
    b = broyden(alpha=1.0)
    s = b.update(b.init(J0), dq, dy)
    np.testing.assert_allclose(np.asarray(s.J) @ dq, dy, atol=_BROYDEN_SECANT_TOL * 100)
    np.testing.assert_allclose(s.J, reference_broyden(J0, dq, dy), rtol=1e-5, atol=1e-3)
    assert int(s.count) == 1 and bool(np.all(s.accepted))
    half = broyden(alpha=0.5).update(b.init(J0), dq, dy)
    np.testing.assert_allclose(half.J, reference_broyden(J0, dq, dy, 0.5), rtol=1e-5, atol=1e-3)


def test_broyden_guards():
    rng = np.random.default_rng(1)
    J0 = rng.normal(size=(NY, NQ)).astype(np.float32)
    dq = np.full(NQ, 0.01, np.float32)
    b = broyden(min_step=1e-3, max_innovation=10.0)
    s0 = b.init(J0)
    tiny = b.update(s0, dq * 1e-3, np.ones(NY, np.float32))
    np.testing.assert_array_equal(tiny.J, J0)
    assert int(tiny.count) == 0
    dy = J0 @ dq + 1.0
    dy[2] = np.nan  # point 1 missing
    dy[6:8] += 100.0  # point 3: outlier innovation
    s = b.update(s0, dq, dy)
    J = np.asarray(s.J)
    np.testing.assert_array_equal(J[2:4], J0[2:4])
    np.testing.assert_array_equal(J[6:8], J0[6:8])
    keep = np.ones(NY, bool)
    keep[[2, 3, 6, 7]] = False
    np.testing.assert_allclose(J[keep] @ dq, dy[keep], atol=1e-4)
    assert np.all(np.isfinite(J))
    np.testing.assert_array_equal(s.accepted, keep)
    with pytest.raises(ValueError, match="alpha"):
        broyden(alpha=0.0)
    with pytest.raises(ValueError, match="broyden update expects"):
        b.update(s0, dq[:2], dy)


def test_broyden_jits_and_vmaps():
    b = broyden()
    J0 = jnp.zeros((3, NY, NQ))
    dq = jnp.ones((3, NQ)) * 0.01
    dy = jnp.ones((3, NY))
    s = jax.jit(jax.vmap(b.update))(jax.vmap(b.init)(J0), dq, dy)
    np.testing.assert_allclose(jnp.einsum("bij,bj->bi", s.J, dq), dy, atol=1e-5)


def _track(path, J0, steps):
    b = broyden()
    state = b.init(J0)
    ys = np.asarray(_features(jnp.asarray(path, jnp.float32)))
    update = jax.jit(b.update)
    for i in range(steps):
        state = update(state, jnp.asarray(path[i + 1] - path[i]), jnp.asarray(ys[i + 1] - ys[i]))
    return np.asarray(state.J), np.asarray(_true_J(jnp.asarray(path[steps], jnp.float32)))


def test_broyden_tracks_the_jacobian_along_paths():
    # Broyden corrects J only in the directions it moves: a smooth path whose direction turns
    # by e rad per step removes the error across it at rate ~e^2 per step. So the convergence
    # paths excite every joint: a staircase (one joint per step) and a random walk.
    q0 = np.array([0.05, -0.05, 0.1, 0.0])
    J0 = np.asarray(_true_J(jnp.asarray(q0, jnp.float32))) * 1.3  # 30 % wrong start
    stairs = np.zeros((NQ, NQ))
    stairs[np.arange(NQ), np.arange(NQ)] = 0.01
    J, Jt = _track(np.concatenate([q0[None], q0 + np.cumsum(stairs, 0)]), J0, NQ)
    assert relerr(J, Jt) <= 0.05  # within nq = 4 steps of 0.01 rad
    walk = np.random.default_rng(0).normal(size=(20, NQ))
    walk = 0.005 * walk / np.linalg.norm(walk, axis=1, keepdims=True)
    J, Jt = _track(np.concatenate([q0[None], q0 + np.cumsum(walk, 0)]), J0, 20)
    assert relerr(J, Jt) <= 0.05  # within 20 random steps of 0.005 rad
    # Straight path: the error in the direction of motion vanishes.
    d = np.array([1.0, -0.5, 0.3, 0.8]) / np.linalg.norm([1.0, -0.5, 0.3, 0.8])
    line = 0.05 * np.linspace(-1, 1, 21)[:, None] * d
    J, Jt = _track(line, J0 * 0.5, 20)
    assert np.linalg.norm((J - Jt) @ d) / np.linalg.norm(Jt @ d) <= 1e-2


def test_repeated_configurations_do_not_start_a_degenerate_fit():
    """A keyframe's neighbourhood: 6 readings at the keyframe itself (teaching), an exploration cross at
    +-0.02 rad and two farther samples. Minimal subsets with repeated configurations fit their own
    members exactly; they must never win the robust start."""
    rng = np.random.default_rng(0)
    Jt = rng.normal(size=(NY, NQ)) * 500.0
    dq = np.concatenate([np.zeros((6, NQ)), 0.02 * np.eye(NQ), -0.02 * np.eye(NQ), rng.normal(size=(2, NQ)) * 0.06])
    errs = []
    for seed in range(8):
        y = dq @ Jt.T + 300.0 + 0.5 * np.random.default_rng(seed).normal(size=(len(dq), NY))
        f = fit_tukey(jax.random.key(seed), jnp.asarray(dq, jnp.float32), jnp.asarray(y, jnp.float32),
                      jnp.ones(len(dq), bool))
        ls = fit_ls(jnp.asarray(dq, jnp.float32), jnp.asarray(y, jnp.float32), jnp.ones(len(dq), bool))
        errs.append((relerr(f.J, Jt), relerr(ls.J, Jt)))
    # 0.5 px noise over 0.02 rad motions: least squares itself is off by ~0.1 here; a degenerate start by 0.6-11
    assert all(t < 0.25 for t, _ in errs), errs
