"""Occlusion decided from fewer than three delivered obstacle points (issue 20): vmrrt.model_free.obstacle.

Hand-built cases on a linear camera (every point moves by the same A dq, so the memory's local
models are exact), the kernels against float64 NumPy references, the planner's node rule, and the
confusion matrix against the simulated world's ground truth on a fixed sample.
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_validity as ref

from vmrrt.model_free import obstacle, validity
from vmrrt.model_free.geometry import signed_distance
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.validity import UNDECIDED_PX, check_points
from vmrrt.types import Reason, Spec

SPEC = Spec(q_low=(-2.6, -2.0, -2.8, -0.9), q_high=(2.6, 2.0, 2.8, 3.1), image_size=(640, 480), ntarget=4, nobstacle=8)
A = np.array([[600.0, 0.0, 150.0, 0.0], [0.0, 600.0, 0.0, 120.0]])  # px/rad: every point moves by A dq
_PX_TOL = 0.05  # float32 least squares on pixel data of a few hundred px, extrapolated 150 px
_DISC_TOL = 1e-2  # float32 hull arithmetic on coordinates up to ~1e3 px (the float64 reference is within 1e-4)
_LS_TOL = 0.5  # px: float32 normal equations, offsets 0.2 rad from the query (cond ~ 1e2), readings ~ 500 px


def _box(u0, v0, size=80.0):
    """Eight corners: the front square at (u0, v0) .. (u0 + size, v0 + size), the back one inside it
    (0.6 of its size, same centre: a box seen head-on)."""
    front = np.array([[u0, v0], [u0 + size, v0], [u0 + size, v0 + size], [u0, v0 + size]], float)
    c = front.mean(0)
    return np.concatenate([front, c + 0.6 * (front - c)])


def _camera(target, box, hide_back=True):
    """Delivered readings of target (4, 2) and box (8, 2): points outside the image missing, the back
    corners hidden (inside the front square, as a box seen from the front hides them)."""
    w, h = SPEC.image_size
    pts = np.concatenate([target, box]).copy()
    out = (pts[:, 0] < 0) | (pts[:, 0] > w) | (pts[:, 1] < 0) | (pts[:, 1] > h)
    pts[out] = np.nan
    if hide_back:
        pts[SPEC.ntarget + 4:] = np.nan
    return pts.reshape(-1)


def _memory_and_query(target, box_at_query, shift_px, q_star=np.zeros(4), n=64, seed=0):
    """A memory of n samples around the configuration where the scene looked ``shift_px`` moved
    (box and target), and the query's readings at ``q_star``. Linear camera: y(q) = y* + A (q - q*)."""
    rng = np.random.default_rng(seed)
    dq0 = np.linalg.lstsq(A, np.asarray(shift_px, float), rcond=None)[0]  # A dq0 = shift
    qm = q_star + dq0 + rng.normal(0, 0.03, (n, 4))
    ym = np.stack([_camera(target + A @ (qi - q_star), box_at_query + A @ (qi - q_star)) for qi in qm])
    y = _camera(target, box_at_query)
    return Memory.from_samples(jnp.asarray(qm, jnp.float32), jnp.asarray(ym, jnp.float32)), q_star[None], y[None]


def _decide(memory, q, y, **kw):
    yp, sig = obstacle.predict_obstacle(SPEC, memory, q, y, estimator="ls", **kw)
    return check_points(SPEC, q, yp, o_sigma=sig), np.asarray(yp), np.asarray(sig)


_TARGET = np.array([[120, 200], [200, 200], [200, 280], [120, 280]], float)


def test_obstacle_half_outside_beside_the_target_is_clear():
    box = _box(-40.0, 190.0)  # front corners at u = -40 (outside) and 40 (delivered); back ones hidden
    memory, q, y = _memory_and_query(_TARGET, box, shift_px=(150.0, 0.0))  # the data saw it 150 px to the right
    assert np.sum(np.isfinite(y[0, 2 * SPEC.ntarget:])) == 4  # two corners delivered
    old = check_points(SPEC, q, y)
    assert float(old.occlusion_margin[0]) == UNDECIDED_PX and int(old.reasons[0]) == Reason.OCCLUSION
    new, yp, sig = _decide(memory, q, y)
    o = yp[0, 2 * SPEC.ntarget:].reshape(-1, 2)
    np.testing.assert_allclose(o[[0, 3]], box[[0, 3]], atol=_PX_TOL)  # the outside corners, predicted
    assert np.all(np.isnan(o[4:]))  # the hidden back corners: predicted inside the image, left out
    assert bool(new.valid[0]) and int(new.n_obstacle[0]) == 4
    true = float(signed_distance(jnp.asarray(_TARGET), jnp.asarray(box)))
    assert true - 10.0 <= float(new.occlusion_margin[0]) <= true + _PX_TOL  # a lower bound, discs of a few px


def test_obstacle_overlapping_the_target_with_two_corners_outside_is_occluded():
    target = _TARGET - [100.0, 0.0]  # u 20 .. 100
    box = _box(-30.0, 190.0, size=90.0)  # u -30 (outside) .. 60 (delivered): covers the target's left half
    memory, q, y = _memory_and_query(target, box, shift_px=(150.0, 0.0))
    assert np.sum(np.isfinite(y[0, 2 * SPEC.ntarget:])) == 4
    assert float(check_points(SPEC, q, y).occlusion_margin[0]) == UNDECIDED_PX
    new, _, _ = _decide(memory, q, y)
    m = float(new.occlusion_margin[0])
    assert UNDECIDED_PX < m < 0 and int(new.reasons[0]) & Reason.OCCLUSION
    assert m <= float(signed_distance(jnp.asarray(target), jnp.asarray(box))) + _PX_TOL


def test_no_corner_delivered_and_no_data_nearby_is_undecidable():
    target = _TARGET + [100.0, 0.0]
    box = _box(-200.0, 190.0)  # all corners outside the image
    memory, q, y = _memory_and_query(target, box, shift_px=(800.0, 0.0))  # data ~1.3 rad away
    dist = np.min(np.linalg.norm(np.asarray(memory.q) - q, axis=1))
    assert dist > obstacle.RADIUS and np.all(np.isnan(y[0, 2 * SPEC.ntarget:]))
    new, _, sig = _decide(memory, q, y)
    assert np.all(np.isnan(sig)) and int(new.n_obstacle[0]) == 0
    assert float(new.occlusion_margin[0]) == UNDECIDED_PX and int(new.reasons[0]) == Reason.OCCLUSION
    # the same box with data near: every corner predicted from where the data saw it, far from the target
    memory, q, y = _memory_and_query(target, box, shift_px=(220.0, 0.0))  # the data saw the box at u 20 .. 100
    new, _, sig = _decide(memory, q, y)
    assert int(new.n_obstacle[0]) == 4 and bool(new.valid[0])
    assert np.all(sig[0, :4] > obstacle.GAMMA * 200)  # absolute predictions: the disc grows with the travel


def _ls_reference(dq, y, valid, o_query, i, gamma):
    """float64 loops: each obstacle point's LS fit on the valid neighbours, then the prediction of point i
    (absolute, or through a delivered point j) with the smallest gamma * travel (kappa = 0)."""
    nob = o_query.shape[0]
    dq, y = np.asarray(dq, np.float64), np.asarray(y, np.float64)
    c = dq[valid].mean(0)
    fits = {}
    for j in range(nob):
        ok = valid & np.isfinite(y[:, 2 * j]) & np.isfinite(y[:, 2 * j + 1])
        if ok.sum() >= dq.shape[1] + 1:
            X = np.c_[np.ones(ok.sum()), dq[ok]]
            fits[j] = np.linalg.lstsq(X, y[ok][:, 2 * j: 2 * j + 2], rcond=None)[0]  # (nq + 1, 2)
    fi = fits[i]
    best = (gamma * np.linalg.norm(fi[1:].T @ c), fi[0])
    for j, fj in fits.items():
        if j != i and np.all(np.isfinite(o_query[j])):
            s = gamma * np.linalg.norm((fi[1:] - fj[1:]).T @ c)
            if s < best[0]:
                best = (s, o_query[j] + fi[0] - fj[0])
    return best[1], best[0]


def test_predict_points_matches_float64_reference():
    rng = np.random.default_rng(3)
    K, nob, nq = 16, 8, 4
    kernel = jax.jit(lambda dq, y, v, oq, i: obstacle.predict_points(None, dq, y, v, oq, i, "ls", 0.0, 0.7))
    for trial in range(30):
        dq = rng.normal(0.2, 0.1, (K, nq))
        base, Jt = rng.uniform(-100, 700, (nob, 2)), rng.normal(0, 300, (nob, 2, nq))
        y = (base[None] + np.einsum("pcj,kj->kpc", Jt, dq) + 3 * np.einsum("kj,kj->k", dq, dq)[:, None, None]
             + rng.normal(0, 0.5, (K, nob, 2)))
        y[rng.random((K, nob)) < 0.2] = np.nan
        valid = rng.random(K) < 0.9
        o_query = np.where(rng.random((nob, 1)) < 0.5, rng.uniform(0, 600, (nob, 2)), np.nan)
        i = trial % nob
        y = y.reshape(K, 2 * nob)
        if np.sum(valid & np.isfinite(y[:, 2 * i])) < nq + 1:
            continue
        want_p, want_s = _ls_reference(dq, y, valid, o_query, i, 0.7)
        p, s, ok = kernel(jnp.asarray(dq, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(valid),
                          jnp.asarray(o_query, jnp.float32), i)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(p), want_p, atol=_LS_TOL)  # kappa = 0: no scale involved
        np.testing.assert_allclose(float(s), want_s, atol=_LS_TOL)


def test_signed_distance_with_discs_matches_float64_reference():
    rng = np.random.default_rng(1)
    f = jax.jit(lambda a, b, r: signed_distance(a, b, b_radius=r))
    apart = 0
    for k in range(200):
        a, b = ref.random_convex_pair(rng, ("separated", "overlapping", "nested", "touching")[k % 4])
        r = rng.uniform(0, 30, len(b)) * (rng.random(len(b)) < 0.7)
        got = float(f(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(r, jnp.float32)))
        want = ref.support_distance(a, b, r)
        if want > 0:  # apart: exact
            apart += 1
            assert got == pytest.approx(want, abs=_DISC_TOL)
        else:  # overlapping: a lower bound of minus the depth
            assert got <= want + _DISC_TOL
        assert got <= float(signed_distance(jnp.asarray(a), jnp.asarray(b))) + 1e-3  # discs only shrink it
    assert apart > 40


def test_check_points_with_predicted_points_matches_reference():
    rng = np.random.default_rng(2)
    w, h = SPEC.image_size
    n = 200
    t = rng.uniform([100, 100], [540, 380], (n, 1, 2)) + rng.uniform(10, 40, (n, 1, 1)) * rng.normal(size=(n, 4, 2))
    o = rng.uniform([-300, -200], [w + 300, h + 200], (n, 1, 2)) + rng.uniform(10, 80, (n, 1, 1)) * rng.normal(size=(n, 8, 2))
    o[rng.random((n, 8)) < 0.3] = np.nan
    y = np.concatenate([t, o], 1).reshape(n, -1)
    sig = np.where(np.isfinite(o[..., 0]), rng.uniform(0, 20, (n, 8)), np.nan)
    q = np.zeros((n, 4))
    got = check_points(SPEC, q, y, o_sigma=sig)
    for k in range(n):
        r = ref.check_point(SPEC, q[k], y[k], band=validity.PREDICTED_BAND_PX, growth=validity.PREDICTED_GROWTH,
                            o_sigma=sig[k])
        g = float(got.occlusion_margin[k])
        if r["occlusion_margin"] >= 0 or r["occlusion_margin"] == UNDECIDED_PX:
            assert g == pytest.approx(r["occlusion_margin"], abs=_DISC_TOL)
        else:
            assert g <= r["occlusion_margin"] + _DISC_TOL
        assert int(got.n_obstacle[k]) == r["n_obstacle"]


def test_node_inherits_predicted_obstacle_points():
    nt = SPEC.ntarget
    o = np.full((8, 2), np.nan)
    o[1], o[2] = (40.0, 190.0), (40.0, 270.0)  # delivered
    y = np.concatenate([_TARGET.reshape(-1), o.reshape(-1)])
    J = np.zeros((SPEC.ny, 4))
    p = np.full((8, 2), np.nan)
    p[0], p[3], p[4], p[1] = (-31.0, 199.0), (5.0, 279.0), (300.0, 300.0), (99.0, 99.0)
    src = np.concatenate([np.full(2 * nt, 7.0), p.reshape(-1)])
    J_src = np.ones((SPEC.ny, 4))
    y2, J2 = obstacle.inherit(SPEC, jnp.asarray(y), jnp.asarray(J), jnp.asarray(src), jnp.asarray(J_src))
    y2, J2 = np.asarray(y2).reshape(-1, 2), np.asarray(J2).reshape(-1, 2, 4)
    o2, Jo = y2[nt:], J2[nt:]
    np.testing.assert_array_equal(o2[[0, 3]], p[[0, 3]])  # beyond the border, or within HIDDEN_PX of it: taken
    assert np.all(Jo[[0, 3]] == 1.0)  # ... with the source's Jacobian rows
    np.testing.assert_array_equal(o2[[1, 2]], o[[1, 2]])  # delivered: kept
    assert np.all(Jo[[1, 2]] == 0.0)
    assert np.all(np.isnan(o2[4:])) and np.all(Jo[4:] == 0.0)  # 4: deep inside (hidden); 5-7: no prediction
    np.testing.assert_array_equal(y2[:nt], _TARGET)  # targets are never touched
    np.testing.assert_array_equal(J2[:nt], 0.0)


# ---- against the simulated world's ground truth --------------------------------------------

N_CONFIGS, N_MEMORY = 600, 8192


@pytest.fixture(scope="module")
def graded():
    pytest.importorskip("mujoco")
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments"))
    import occlusion_recall
    from vmrrt.world.scene import load_scene

    args = occlusion_recall.parser().parse_args(["--n", str(N_CONFIGS), "--memory", str(N_MEMORY), "--variants", "0"])
    g = occlusion_recall.grade_scene(load_scene(occlusion_recall.FLAGSHIP), 0, args)
    return occlusion_recall.figures(g, args.margin_px)


def test_confusion_matrix_against_ground_truth(graded):
    f = graded
    print(f)
    assert f["configurations"] >= 500 and f["occluded"] >= 100 and f["clear"] >= 150
    assert f["old"]["missed_occlusions"] == 0 and f["new"]["missed_occlusions"] == 0
    assert f["old"]["recall"] < 0.7  # the old rule loses the configurations with < 3 corners
    assert f["new"]["recall"] >= 0.9, f["new"]
    assert f["new"]["false_alarms"] <= 0.02, f["new"]
