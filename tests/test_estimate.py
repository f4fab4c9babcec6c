"""The batched entry point: contract, errors, compilation; accuracy and labels on the world's data."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reference_jacobian import NQ, NY, corrupt, synthetic_features

from vmrrt.model_free.compile_clock import compile_count
from vmrrt.model_free.estimate import estimate_jacobians, estimate_one
from vmrrt.model_free.jacobian import MIN_SCALE_PX
from vmrrt.model_free.memory import Memory

K = 32
_features = jax.jit(jax.vmap(synthetic_features))


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.1, 0.1, (2000, NQ)).astype(np.float32)
    y, _ = corrupt(rng, np.asarray(_features(jnp.asarray(q))), 0.2)
    y[::5, 2:4] = np.nan
    queries = rng.uniform(-0.08, 0.08, (7, NQ)).astype(np.float32)
    return Memory.from_samples(q, y.astype(np.float32), capacity=2500), q, y, queries


def test_contract_fields_and_shapes(synthetic):
    mem, _, _, queries = synthetic
    B = len(queries)
    e = estimate_jacobians(mem, queries, k=K)
    shapes = dict(
        J=(B, NY, NQ), y_pred=(B, NY), point_ok=(B, NY // 2), point_count=(B, NY // 2), n_neighbors=(B,),
        neighbor_idx=(B, K), neighbor_dist=(B, K), neighbor_inlier=(B, K), scale=(B, NY // 2), cond=(B,),
        degenerate=(B,), residual=(B,), labelled=(B,), outlier=(B,),
    )
    for name, shape in shapes.items():
        assert getattr(e, name).shape == shape, name
    assert np.all(np.isfinite(e.J)) and np.all(e.point_ok) and np.all(np.isfinite(e.y_pred))
    assert not np.any(e.labelled) and not np.any(e.outlier)  # no y given: nothing labelled
    assert np.all(e.n_neighbors == K) and not np.any(e.degenerate)
    Jt = np.asarray(jax.vmap(jax.jacfwd(synthetic_features))(jnp.asarray(queries)))
    err = np.linalg.norm(np.asarray(e.J) - Jt, axis=(1, 2)) / np.linalg.norm(Jt, axis=(1, 2))
    assert np.median(err) < 0.05
    # Each inlier neighbour is one whose readings fit: with 20 % corrupted rows most are.
    assert 0.5 < np.mean(e.neighbor_inlier) < 0.95


def test_labels_and_exclude(synthetic):
    mem, q, y, _ = synthetic
    rows = np.arange(10)
    clean = np.asarray(_features(jnp.asarray(q[rows])))
    bad = clean.copy()
    bad[:5, 0:2] += 40.0  # 40 px off in the first five
    e = estimate_jacobians(mem, q[rows], bad, exclude=rows, k=K)
    np.testing.assert_array_equal(e.outlier, [True] * 5 + [False] * 5)
    assert np.all(e.labelled)
    assert not np.any(np.asarray(e.neighbor_idx) == rows[:, None])  # the query's own sample is left out
    kept = estimate_jacobians(mem, q[rows], bad, k=K)
    assert np.all(np.asarray(kept.neighbor_idx)[:, 0] == rows)  # otherwise it is its own nearest


def test_chunking_and_vmap_equal_a_loop(synthetic):
    mem, _, _, queries = synthetic
    key = jax.random.key(3)
    a = estimate_jacobians(mem, queries, k=K, key=key)
    b = estimate_jacobians(mem, queries, k=K, key=key, query_chunk=3, memory_chunk=512)
    np.testing.assert_allclose(a.J, b.J, rtol=1e-4, atol=1e-2)
    np.testing.assert_array_equal(a.neighbor_idx, b.neighbor_idx)
    keys = jax.random.split(key, len(queries))  # the entry point's per-query keys
    nan = jnp.full(NY, jnp.nan)
    one_query = jax.jit(functools.partial(estimate_one, estimator="tukey", n_subsets=16, n_iter=8))
    for i in range(len(queries)):
        one = one_query(keys[i], mem, jnp.asarray(queries[i]), nan, a.neighbor_idx[i], a.neighbor_idx[i] >= 0, 5.0, 1e3)
        np.testing.assert_allclose(one["J"], a.J[i], rtol=1e-3, atol=1e-1)


def test_appending_does_not_recompile(synthetic):
    mem, q, y, queries = synthetic
    grown = mem.add(q[:100] + 1e-4, y[:100])
    e1 = estimate_jacobians(mem, queries, k=K, estimator="huber")
    before = compile_count()
    e2 = estimate_jacobians(grown, queries, k=K, estimator="huber", radius=0.5)
    assert compile_count() == before  # one compilation serves both memories and radii
    assert int(grown.count) == int(mem.count) + 100 and e1.J.shape == e2.J.shape


def test_empty_and_sparse_memory_are_flagged_and_finite():
    mem = Memory.create(64, NQ, NY)
    q = np.zeros((3, NQ), np.float32)
    e = estimate_jacobians(mem, q, np.zeros((3, NY)), k=8, estimator="tukey")
    assert np.all(np.isfinite(e.J)) and np.all(e.J == 0) and np.all(np.isfinite(e.scale))
    assert not np.any(e.point_ok) and np.all(np.isnan(e.y_pred)) and np.all(e.degenerate)
    assert np.all(e.n_neighbors == 0) and not np.any(e.labelled) and not np.any(e.outlier)
    assert np.all(e.neighbor_idx == -1) and not np.any(e.neighbor_inlier)
    few = mem.add(np.random.default_rng(0).normal(size=(NQ, NQ)) * 0.01, np.ones((NQ, NY)))
    e = estimate_jacobians(few, q, k=8)  # nq neighbours: one short of a fit
    assert not np.any(e.point_ok) and np.all(np.isfinite(e.J)) and np.all(e.n_neighbors == NQ)


def test_bad_input_raises(synthetic):
    mem, _, _, queries = synthetic
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_jacobians(mem, queries, estimator="lms")
    with pytest.raises(ValueError, match="k must satisfy"):
        estimate_jacobians(mem, queries, k=mem.capacity + 1)
    with pytest.raises(ValueError, match="k must satisfy"):
        estimate_jacobians(mem, queries, k=NQ)
    with pytest.raises(ValueError, match="q of shape"):
        estimate_jacobians(mem, queries[:, :2])
    with pytest.raises(ValueError, match="y of shape"):
        estimate_jacobians(mem, queries, np.zeros((len(queries) + 1, NY)))
    with pytest.raises(ValueError, match="vmrrt Memory"):
        estimate_jacobians(dict(q=0), queries)
    with pytest.raises(ValueError, match="radius"):
        estimate_jacobians(mem, queries, radius=0.0)


# --------------------------------------------------------------- the world's standard data set

LEVELS = (0.1, 0.2, 0.3, 0.4)
N_MEMORY, N_QUERIES, NOISE = 10_000, 256, 0.5


def _ball(rng, n, nq, r):
    d = rng.normal(size=(n, nq))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.random((n, 1)) ** (1 / nq)


@pytest.fixture(scope="module")
def standard(flagship, world):
    """1e4 samples uniform in a 0.1 rad ball around an in-view configuration; 256 queries inside.

    The centre is the point of the start-goal segment where the whole target (and most
    obstacle corners) is delivered. One observe call per world, all of the same batch size.
    """
    from vmrrt.world.camera import World

    scene, clean = flagship, world  # the session's scene and noise-free world (tests/conftest.py)
    nq, nt = scene.spec.nq, scene.spec.ntarget
    rng = np.random.default_rng(0)
    n = N_MEMORY + N_QUERIES
    cand = np.stack([scene.start_q + t * (scene.goal_q - scene.start_q) for t in np.linspace(0, 1, 11)])
    vis = np.asarray(clean.observe(jax.random.key(0), np.resize(cand, (n, nq)).astype(np.float32)).visible)[:11]
    center = cand[int(np.argmax(np.where(vis[:, :nt].all(1), vis.sum(1), -1)))]
    qm = center + _ball(rng, N_MEMORY, nq, 0.1)
    qq = center + _ball(rng, N_QUERIES, nq, 0.08)
    qa = np.concatenate([qm, qq]).astype(np.float32)
    data = {"clean": np.asarray(clean.observe(jax.random.key(1), qa).y)}
    data[0.0] = np.asarray(World(scene, noise_px=NOISE).observe(jax.random.key(9), qa).y)  # noise, no outliers
    for i, ratio in enumerate(LEVELS):
        noisy = World(scene, noise_px=NOISE, outlier_ratio=ratio)
        data[ratio] = np.asarray(noisy.observe(jax.random.key(2 + i), qa).y)
    truth = np.asarray(clean.features(qa))[N_MEMORY:]
    J = np.asarray(clean.jacobian(qq.astype(np.float32)))
    return dict(qm=qa[:N_MEMORY], qq=qa[N_MEMORY:], data=data, truth=truth, J=J, nt=nt)


def _errors(std, est, level):
    y = std["data"][level]
    mem = Memory.from_samples(std["qm"], y[:N_MEMORY])
    e = estimate_jacobians(mem, std["qq"], y[N_MEMORY:], k=K, estimator=est)
    J, Jt, ok = np.asarray(e.J), std["J"], np.asarray(e.point_ok)
    rows = np.repeat(ok, 2, axis=1)[..., None]
    d, t = np.where(rows, J - Jt, 0.0), np.where(rows, Jt, 0.0)
    ts = slice(0, 2 * std["nt"])
    target = np.linalg.norm(d[:, ts], axis=(1, 2)) / np.linalg.norm(t[:, ts], axis=(1, 2))
    target = target[ok[:, : std["nt"]].all(1)]
    os_ = slice(2 * std["nt"], None)
    has = ok[:, std["nt"] :].any(1)
    obstacle = np.linalg.norm(d[has, os_], axis=(1, 2)) / np.linalg.norm(t[has, os_], axis=(1, 2))
    return np.median(target), np.median(obstacle), len(target), e


def test_noise_free_every_estimator_recovers_the_true_jacobian(standard):
    for est in ("ls", "huber", "tukey"):
        target, obstacle, n, _ = _errors(standard, est, "clean")
        print(f"\nnoise-free {est}: median rel. error target {target:.4f} obstacle {obstacle:.4f} ({n} queries)")
        assert n >= 200
        assert target <= 2e-2 and obstacle <= 2e-2, est


def test_tukey_is_robust_to_outliers_and_least_squares_is_not(standard):
    for level in LEVELS:
        tk, tko, n, _ = _errors(standard, "tukey", level)
        ls, lso, _, _ = _errors(standard, "ls", level)
        print(f"\n{level:.0%} outliers: tukey target {tk:.4f} obstacle {tko:.4f} | ls target {ls:.4f} obstacle {lso:.4f}")
        assert n >= 200
        assert tk <= 0.15 and tko <= 0.15, level
        if level >= 0.2:
            assert ls >= 3 * tk and lso >= 3 * tko, level


def test_outlier_labels_precision_and_recall(standard):
    threshold = max(5.0, 10 * NOISE)
    for level, bound in ((0.2, 0.9), (0.4, 0.8)):
        _, _, _, e = _errors(standard, "tukey", level)
        y = standard["data"][level][N_MEMORY:]
        disp = np.linalg.norm((y - standard["truth"]).reshape(len(y), -1, 2), axis=-1)
        truly = np.any(np.nan_to_num(disp, nan=0.0) > threshold, axis=1)
        labelled, outlier = np.asarray(e.labelled), np.asarray(e.outlier)
        said = np.where(labelled, outlier, ~truly)  # an unlabelled query counts as an error
        tp = np.sum(said & truly)
        precision, recall = tp / max(said.sum(), 1), tp / max(truly.sum(), 1)
        print(f"\n{level:.0%} outliers: labels precision {precision:.3f} recall {recall:.3f} "
              f"({truly.sum()} truly corrupted, {np.sum(~labelled)} unlabelled of {len(y)})")
        assert truly.sum() >= 20
        assert precision >= bound and recall >= bound, level


def test_no_false_outliers_without_outliers(standard):
    """0 % outliers, noise 0 and 0.5 px: the scale floor (``MIN_SCALE_PX``) keeps readings of
    points with few neighbours per parameter, where the MAD collapses, from being labelled."""
    for level in ("clean", 0.0):
        _, _, _, e = _errors(standard, "tukey", level)
        labelled, outlier = np.asarray(e.labelled), np.asarray(e.outlier)
        rate = np.sum(outlier) / max(np.sum(labelled), 1)
        print(f"\n{level} (0 % outliers): {np.sum(outlier)} of {np.sum(labelled)} labelled readings called outliers")
        assert np.sum(labelled) >= 200
        assert rate <= 0.01, level
        assert np.all(np.asarray(e.scale)[np.asarray(e.point_ok)] >= MIN_SCALE_PX)
