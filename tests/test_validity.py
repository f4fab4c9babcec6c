"""vmrrt.validity against the float64 loop reference, named edge cases, edges, compilation.

The ground-truth test against the simulated world (MJX rays, C MuJoCo poses) is at the end.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_validity as ref

from vmrrt.model_free import validity
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.types import Reason, Spec
from vmrrt.model_free.validity import UNBOUNDED, UNDECIDED_PX, check_edges, check_points, edge_points

SPEC = Spec(q_low=(-2.6, -2.0, -2.8, -0.9), q_high=(2.6, 2.0, 2.8, 3.1), image_size=(640, 480), ntarget=4, nobstacle=8)
_PX_TOL = 1e-3  # float32 pixel coordinates < 1e3 (the bar for the signed distance)
_RAD_TOL = 1e-6  # float32 angles of a few rad
_SIG_RTOL = 1e-4  # float32 one-sided Jacobi: error ~1e-7 sigma_max (sigma_max ~ 300 here)


def _random_points(rng, n, spec=SPEC, nan_rate=0.1):
    """n visual-motor points spread over and slightly beyond limits and image, some readings missing."""
    lo, hi = spec.limits
    q = rng.uniform(lo - 0.2, hi + 0.2, size=(n, spec.nq))
    w, h = spec.image_size
    centre = rng.uniform([-40, -40], [w + 40, h + 40], size=(n, 1, 2))
    t = centre + rng.uniform(10, 60, (n, 1, 1)) * rng.normal(size=(n, spec.ntarget, 2))
    o = centre + rng.normal(0, 120, (n, 1, 2)) + rng.uniform(10, 90, (n, 1, 1)) * rng.normal(size=(n, spec.nobstacle, 2))
    pts = np.concatenate([t, o], axis=1)
    pts[rng.random(pts.shape[:2]) < nan_rate] = np.nan
    return q, pts.reshape(n, spec.ny)


def _near_threshold(r, margin_px, margin_rad, min_singular):
    return (
        abs(r["joint_margin"] - margin_rad) < 1e-4
        or abs(r["fov_margin"] - margin_px) < 1e-2
        or abs(r["occlusion_margin"] - margin_px) < 1e-2
        or abs(r["singular_margin"] - min_singular) < 1e-2
    )


@pytest.mark.parametrize("with_J", [False, True])
def test_check_points_matches_reference(with_J):
    rng = np.random.default_rng(0)
    q, y = _random_points(rng, 400)
    J = rng.normal(0, 50, size=(400, SPEC.ny, SPEC.nq)) if with_J else None
    if with_J:
        J[::5, :, 0] *= 1e-3  # make some nearly singular
        J[3, 0, 0] = np.nan
    got = jax.tree.map(np.asarray, check_points(SPEC, q, y, J=J, margin_px=5.0, margin_rad=0.05, min_singular=1.0))
    n_reasons = np.zeros(6, int)
    for k in range(len(q)):
        r = ref.check_point(SPEC, q[k], y[k], None if J is None else J[k], 5.0, 0.05, 1.0)
        assert got.joint_margin[k] == pytest.approx(r["joint_margin"], abs=_RAD_TOL)
        assert got.fov_margin[k] == pytest.approx(r["fov_margin"], abs=_PX_TOL)
        assert got.occlusion_margin[k] == pytest.approx(r["occlusion_margin"], abs=_PX_TOL)
        assert got.singular_margin[k] == pytest.approx(r["singular_margin"], rel=_SIG_RTOL, abs=1e-4)
        assert got.n_obstacle[k] == r["n_obstacle"]
        if not _near_threshold(r, 5.0, 0.05, 1.0):
            assert got.reasons[k] == r["reasons"], f"point {k}: {Reason.describe(got.reasons[k])} vs {Reason.describe(r['reasons'])}"
            assert got.valid[k] == r["valid"]
        n_reasons += [(r["reasons"] >> b) & 1 for b in range(6)]
    for field in ("joint_margin", "fov_margin", "occlusion_margin", "singular_margin"):
        assert np.all(np.isfinite(getattr(got, field))), field
    # Every reason bit the kernel sets was exercised (OUTLIER is the planner's), and some points are free.
    assert np.all(n_reasons[:4] > 10) and (n_reasons[4] > 10) == with_J
    assert 0 < got.valid.sum() < len(q)


def _single(pts_t, pts_o, q=None, spec=SPEC):
    """One point (q (1, nq), y (1, ny)) from target and obstacle points."""
    y = np.concatenate([np.asarray(pts_t, float).reshape(-1), np.asarray(pts_o, float).reshape(-1)])
    q = np.zeros(spec.nq) if q is None else q
    return q[None], y[None]


_FAR_BOX = np.array([[600, 20], [630, 20], [630, 40], [600, 40]] * 2, float)  # a delivered obstacle, far from the target
_SQUARE = np.array([[100, 100], [200, 100], [200, 200], [100, 200]], float)


def test_points_on_the_image_border():
    t = np.array([[0, 100], [640, 200], [300, 0], [300, 480]], float)  # one point on each border
    q, y = _single(t, _FAR_BOX)
    r = check_points(SPEC, q, y, margin_px=0.0)
    assert float(r.fov_margin[0]) == 0.0 and bool(r.valid[0])
    r = check_points(SPEC, q, y, margin_px=1.0)
    assert int(r.reasons[0]) == Reason.FOV
    q, y = _single(t + [[-1, 0], [0, 0], [0, 0], [0, 0]], _FAR_BOX)  # one pixel outside
    assert float(check_points(SPEC, q, y, margin_px=0.0).fov_margin[0]) == -1.0


def test_missing_target_reading_is_flagged_with_finite_margins():
    t = _SQUARE.copy()
    t[2] = np.nan
    q, y = _single(t, _FAR_BOX)
    r = check_points(SPEC, q, y)
    assert int(r.reasons[0]) == Reason.MISSING and not bool(r.valid[0])
    assert float(r.fov_margin[0]) == UNDECIDED_PX
    assert 0 < float(r.occlusion_margin[0]) < UNBOUNDED  # decided on the delivered target points
    q, y = _single(np.full((4, 2), np.nan), _FAR_BOX)  # nothing of the target delivered
    r = check_points(SPEC, q, y)
    assert int(r.reasons[0]) == Reason.MISSING | Reason.OCCLUSION
    assert np.isfinite(float(r.fov_margin[0])) and float(r.occlusion_margin[0]) == UNDECIDED_PX


def test_occlusion_needs_three_obstacle_points():
    o = _FAR_BOX.copy()
    o[2:] = np.nan  # two corners delivered: occlusion cannot be decided
    q, y = _single(_SQUARE, o)
    r = check_points(SPEC, q, y)
    assert int(r.reasons[0]) == Reason.OCCLUSION and float(r.occlusion_margin[0]) == UNDECIDED_PX
    assert int(r.n_obstacle[0]) == 2
    assert bool(check_points(SPEC, q, y, min_obstacle=2).valid[0])  # the threshold is settable
    q0, y0 = _single(_SQUARE, np.full_like(o, np.nan))
    r0 = check_points(SPEC, q0, y0, min_obstacle=0)  # nothing of the obstacle seen, and allowed: free
    assert bool(r0.valid[0]) and float(r0.occlusion_margin[0]) == UNBOUNDED
    o[2] = _FAR_BOX[2]  # three corners: decided, far away, free
    assert bool(check_points(SPEC, *_single(_SQUARE, o)).valid[0])


def test_occlusion_margin_and_safety_margin():
    o = _SQUARE + [104.0, 0.0]  # 4 px to the right of the target
    q, y = _single(_SQUARE, np.concatenate([o, o]))
    r = check_points(SPEC, q, y, margin_px=5.0)
    assert float(r.occlusion_margin[0]) == pytest.approx(4.0, abs=_PX_TOL) and int(r.reasons[0]) == Reason.OCCLUSION
    assert bool(check_points(SPEC, q, y, margin_px=3.0).valid[0])
    q, y = _single(_SQUARE, np.concatenate([_SQUARE + 30, _SQUARE + 30]))
    assert float(check_points(SPEC, q, y).occlusion_margin[0]) == pytest.approx(-70.0, abs=_PX_TOL)


def test_scene_without_obstacle_is_never_occluded():
    spec = Spec(q_low=SPEC.q_low, q_high=SPEC.q_high, image_size=(640, 480), ntarget=4, nobstacle=0)
    q, y = _single(_SQUARE, np.zeros((0, 2)), spec=spec)
    r = check_points(spec, q, y)
    assert float(r.occlusion_margin[0]) == UNBOUNDED and bool(r.valid[0])


def test_joint_limits_and_safety_margin():
    lo, hi = SPEC.limits
    q = np.array([lo + 0.05, hi - 0.05, lo + 0.04, hi + 0.1, (lo + hi) / 2])
    _, y = _single(_SQUARE, _FAR_BOX)
    r = check_points(SPEC, q, np.repeat(y, 5, 0), margin_rad=0.05)
    np.testing.assert_allclose(r.joint_margin, [ref.joint_margin(x, lo, hi) for x in q], atol=_RAD_TOL)
    # float32 rounding of q - q_low puts "exactly on the margin" within 1e-7 of it: check the sign only.
    assert list(np.asarray(r.reasons)[2:]) == [Reason.JOINT_LIMIT, Reason.JOINT_LIMIT, 0]


def test_singular_jacobian_rows():
    rng = np.random.default_rng(1)
    J = rng.normal(0, 40, size=(3, SPEC.ny, SPEC.nq))
    J[1, : SPEC.ns, 3] = 0.0  # the target does not move with joint 4: singular
    J[2, SPEC.ns :] = np.nan  # obstacle rows unknown: irrelevant for conditioning
    q, y = _single(_SQUARE, _FAR_BOX)
    q, y = np.repeat(q, 3, 0), np.repeat(y, 3, 0)
    full = check_points(SPEC, q, y, J=J)
    target = check_points(SPEC, q, y, J=J[:, : SPEC.ns])
    np.testing.assert_allclose(full.singular_margin, target.singular_margin, rtol=1e-6)
    assert list(np.asarray(full.reasons)) == [0, Reason.SINGULAR, 0]
    assert float(check_points(SPEC, q, y).singular_margin[0]) == UNBOUNDED


def test_errors_name_the_problem():
    q, y = _single(_SQUARE, _FAR_BOX)
    with pytest.raises(ValueError, match=r"q must have shape \(B, 4\), got \(4,\)"):
        check_points(SPEC, q[0], y)
    with pytest.raises(ValueError, match=r"y must have shape \(1, 24\), got \(1, 22\)"):
        check_points(SPEC, q, y[:, :22])
    with pytest.raises(ValueError, match=r"J must have shape"):
        check_points(SPEC, q, y, J=np.zeros((1, 5, 4)))
    with pytest.raises(TypeError, match="spec must be a vmrrt.types.Spec"):
        check_points({"nq": 4}, q, y)
    with pytest.raises(ValueError, match="L must be an integer >= 2"):
        check_edges(SPEC, q, y, np.zeros((1, 24, 4)), q, L=1)


def _edges(rng, n):
    q_a, y_a = _random_points(rng, n, nan_rate=0.0)
    y_a = y_a.reshape(n, SPEC.npts, 2)
    y_a[:, :4] = rng.uniform(150, 330, (n, 1, 2)) + rng.uniform(-40, 40, (n, 4, 2))  # start mostly in view
    y_a = y_a.reshape(n, SPEC.ny)
    q_b = q_a + rng.normal(0, 0.3, q_a.shape)
    J_a = rng.normal(0, 300, (n, SPEC.ny, SPEC.nq))
    J_b = J_a + rng.normal(0, 30, J_a.shape)
    y_b = y_a + np.einsum("bij,bj->bi", J_a, q_b - q_a) + rng.normal(0, 3, y_a.shape)
    return q_a, y_a, J_a, q_b, y_b, J_b


@pytest.mark.parametrize("blend", [False, True])
def test_edges_equal_checking_the_points_one_by_one(blend):
    rng = np.random.default_rng(2)
    L, n = 8, 60
    q_a, y_a, J_a, q_b, y_b, J_b = _edges(rng, n)
    yb, Jb = (y_b, J_b) if blend else (None, None)
    e = jax.tree.map(np.asarray, check_edges(SPEC, q_a, y_a, J_a, q_b, yb, Jb, L=L, singular=True))
    args = [jnp.asarray(x, jnp.float32) for x in (q_a, y_a, J_a, q_b)]
    extra = [None if x is None else jnp.asarray(x, jnp.float32) for x in (yb, Jb)]
    t, q_t, y_t, J_t = jax.vmap(lambda qa, ya, Ja, qb, yb_, Jb_: edge_points(qa, ya, Ja, qb, yb_, Jb_, L))(*args, *extra)
    p = jax.tree.map(
        lambda x: np.asarray(x).reshape(n, L),
        check_points(SPEC, q_t.reshape(-1, SPEC.nq), y_t.reshape(-1, SPEC.ny), J=J_t.reshape(-1, SPEC.ny, SPEC.nq)),
    )
    for k in range(n):
        bad = np.flatnonzero(~p.valid[k])
        assert e.valid[k] == (bad.size == 0)
        assert e.first_invalid[k] == (1.0 if bad.size == 0 else pytest.approx(bad[0] / (L - 1)))
        assert e.last_valid[k] == (1.0 if bad.size == 0 else pytest.approx(max(bad[0] - 1, 0) / (L - 1)))
        assert e.reasons[k] == np.bitwise_or.reduce(p.reasons[k])
        assert e.first_reasons[k] == (0 if bad.size == 0 else p.reasons[k, bad[0]])
        for field in ("joint_margin", "fov_margin", "occlusion_margin", "singular_margin"):
            assert getattr(e, field)[k] == pytest.approx(getattr(p, field)[k].min(), rel=1e-5, abs=1e-4)
    assert 0 < e.valid.sum() < n and np.any((e.first_invalid > 0) & ~e.valid)
    # jit and vmap do not change the results: one edge at a time gives the same answers.
    for k in range(0, n, 15):
        one = check_edges(SPEC, q_a[k : k + 1], y_a[k : k + 1], J_a[k : k + 1], q_b[k : k + 1],
                          None if yb is None else yb[k : k + 1], None if Jb is None else Jb[k : k + 1], L=L, singular=True)
        for field in ("valid", "first_invalid", "reasons", "occlusion_margin"):
            np.testing.assert_allclose(getattr(one, field)[0], getattr(e, field)[k], rtol=1e-5, atol=1e-4)


def test_zero_length_edge_is_valid_iff_its_point_is():
    rng = np.random.default_rng(3)
    q, y, J, _, _, _ = _edges(rng, 40)
    e = check_edges(SPEC, q, y, J, q, L=5)
    p = check_points(SPEC, q, y)
    np.testing.assert_array_equal(e.valid, p.valid)
    np.testing.assert_array_equal(e.reasons, p.reasons)
    assert 0 < int(np.sum(e.valid)) < 40
    np.testing.assert_array_equal(np.asarray(e.first_invalid)[~np.asarray(p.valid)], 0.0)


def test_edge_leaving_joint_range_stops_at_the_limit():
    q_a = np.array([[0.0, 0.0, 0.0, 0.0]])
    q_b = np.array([[3.0, 0.0, 0.0, 0.0]])  # J1 limit 2.6, margin 0.05: invalid from t = 2.55 / 3 = 0.85
    _, y = _single(_SQUARE, _FAR_BOX)
    e = check_edges(SPEC, q_a, y, np.zeros((1, SPEC.ny, SPEC.nq)), q_b, L=21)
    assert not bool(e.valid[0]) and int(e.first_reasons[0]) == Reason.JOINT_LIMIT
    assert float(e.first_invalid[0]) == pytest.approx(0.85) and float(e.last_valid[0]) == pytest.approx(0.8)
    assert float(e.joint_margin[0]) == pytest.approx(-0.4, abs=_RAD_TOL)


def test_no_recompilation_for_the_same_batch_bucket():
    rng = np.random.default_rng(4)
    q_a, y_a, J_a, q_b, y_b, J_b = _edges(rng, 32)
    check_points(SPEC, q_a, y_a, J=J_a)
    check_edges(SPEC, q_a, y_a, J_a, q_b, L=8)
    before = dict(TRACES)
    for k in range(3):  # new values, new margins, numpy and jax inputs: same bucket, no new trace
        q_a, y_a, J_a, q_b, y_b, J_b = _edges(rng, 32)
        check_points(SPEC, q_a, jnp.asarray(y_a, jnp.float32), J=J_a, margin_px=2.0 + k, min_singular=0.5 * k)
        check_edges(SPEC, q_a, y_a, J_a, q_b, L=8, margin_rad=0.01 * k)
    assert dict(TRACES) == before
    check_points(SPEC, q_a[:16], y_a[:16])  # a new bucket traces once
    assert TRACES["check_points"] == before["check_points"] + 1


def test_chunked_batches_equal_one_vmap(monkeypatch):
    """Large batches run as lax.map over chunks (CPU); the padding and reassembly change nothing."""
    monkeypatch.setattr(validity, "CPU_CHUNK", 8)
    monkeypatch.setattr(validity, "ACCELERATOR_CHUNK", 8)
    rng = np.random.default_rng(5)
    q, y = _random_points(rng, 37)  # 5 chunks, the last one padded; a batch size no other test uses
    J = rng.normal(0, 50, size=(37, SPEC.ny, SPEC.nq))
    got = check_points(SPEC, q, y, J=J)
    th = validity.thresholds(5.0, 0.05, 1.0, 3)
    one = jax.jit(jax.vmap(lambda q, y, J: validity.check_point(SPEC, q, y, J, th)))
    want = one(*(jnp.asarray(x, jnp.float32) for x in (q, y, J)))
    for field in ("valid", "reasons", "joint_margin", "fov_margin", "occlusion_margin", "singular_margin", "n_obstacle"):
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-6, err_msg=field)
    q_a, y_a, J_a, q_b, _, _ = _edges(rng, 37)
    e = check_edges(SPEC, q_a, y_a, J_a, q_b, L=3)
    ones = [check_edges(SPEC, q_a[k : k + 1], y_a[k : k + 1], J_a[k : k + 1], q_b[k : k + 1], L=3) for k in (0, 17, 36)]
    for k, one_e in zip((0, 17, 36), ones):
        assert float(one_e.first_invalid[0]) == float(e.first_invalid[k]) and int(one_e.reasons[0]) == int(e.reasons[k])


# ---- against the simulated world's ground truth --------------------------------------------

FLAGSHIP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "wam_occlusion.xml")
N_PER_SCENE = 384  # 6 scenes -> >= 2000 configurations with the whole target in view
N_VARIANTS = 5
GRID = 16  # ray grid over the target's feature polygon: GRID * (GRID + 1) / 2 rays per fan triangle


def _polygon_grid(p, n=GRID):
    """Points covering the convex hull of coplanar 3D points p (k, 3): a barycentric grid per fan triangle."""
    from scipy.spatial import ConvexHull

    c = p.mean(0)
    _, _, vt = np.linalg.svd(p - c)
    hv = ConvexHull((p - c) @ vt[:2].T).vertices
    s, t = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = s + t <= 1
    s, t = s[keep][:, None], t[keep][:, None]
    o = p[hv[0]]
    return np.concatenate([o + s * (p[hv[i]] - o) + t * (p[hv[i + 1]] - o) for i in range(1, len(hv) - 1)])


def _polygon_hidden_by_obstacle(scene, q, n=GRID):
    """Per configuration: does the obstacle hide any point of the target's feature polygon? (B,) bool.

    Exact ray-box (slab) intersection against the obstacle's box geoms posed by C MuJoCo;
    the same rule as the world's rays: hidden iff 0 <= t < 1 - OCCLUSION_EPS.
    """
    import mujoco
    from vmrrt.world.camera import OCCLUSION_EPS

    m, d = scene.model, mujoco.MjData(scene.model)
    from vmrrt.world.camera import RAY_GROUPS

    # the geoms the world's rays see (the markers of the rendered camera, group 3, are not among them)
    boxes = [g for g in range(m.ngeom) if m.geom_bodyid[g] == scene.obstacle_body and RAY_GROUPS[m.geom_group[g]]]
    assert boxes and all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX for g in boxes), "obstacle must be boxes"
    out = np.zeros(len(q), bool)
    for i, qi in enumerate(np.asarray(q, np.float64)):
        cam = _posed(scene, d, qi)
        pts = _polygon_grid(d.site_xpos[scene.site_ids[: scene.spec.ntarget]], n)
        for g in boxes:
            R, size = d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
            o, v = (cam - d.geom_xpos[g]) @ R, (pts - cam) @ R
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-size - o) / v, (size - o) / v
            t_in, t_out = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
            out[i] |= bool(np.any((t_out >= np.maximum(t_in, 0.0)) & (t_in < 1.0 - OCCLUSION_EPS)))
    return out


def _posed(scene, d, qi):
    """C MuJoCo's data ``d`` posed at joint angles ``qi`` (kinematics and camera poses); the camera's position (3,)."""
    import mujoco

    d.qpos[:] = scene.qpos_default
    d.qpos[: len(qi)] = qi
    mujoco.mj_kinematics(scene.model, d)
    mujoco.mj_camlight(scene.model, d)
    return d.cam_xpos[scene.camera_id].copy()


def _target_hidden_by_obstacle(scene, q):
    """Per configuration and target point: hidden by the obstacle? The world's rule, cast by C
    ``mj_ray`` (hidden iff 0 <= dist < 1 - OCCLUSION_EPS, hit geom on the obstacle body). (B, nt)."""
    import mujoco
    from vmrrt.world.camera import OCCLUSION_EPS, RAY_GROUPS

    m, d = scene.model, mujoco.MjData(scene.model)
    groups, gid = np.array(RAY_GROUPS, np.uint8), np.zeros(1, np.int32)
    out = np.zeros((len(q), scene.spec.ntarget), bool)
    for i, qi in enumerate(np.asarray(q, np.float64)):
        cam = _posed(scene, d, qi)
        for k, site in enumerate(scene.site_ids[: scene.spec.ntarget]):
            dist = mujoco.mj_ray(m, d, cam, d.site_xpos[site] - cam, groups, 1, -1, gid)
            out[i, k] = 0 <= dist < 1 - OCCLUSION_EPS and m.geom_bodyid[gid[0]] == scene.obstacle_body
    return out


def _target_in_view(spec, f):
    w, h = spec.image_size
    p = np.asarray(f).reshape(len(f), spec.npts, 2)[:, : spec.ntarget]
    return np.all(np.isfinite(p).all(-1) & (p[..., 0] >= 0) & (p[..., 0] <= w) & (p[..., 1] >= 0) & (p[..., 1] <= h), 1)


def _sample_in_view(scene, world, rng, n, batch):
    """n configurations with every target point in view: broad proposals (around the start-goal
    line and uniform in the limits), then perturbations around half occluded, half clear seeds.
    Every world call has ``batch`` rows, so each world function compiles once."""
    spec = scene.spec
    lo, hi = spec.limits
    t = rng.uniform(-0.3, 1.3, (batch // 2, 1))
    line = scene.start_q + t * (scene.goal_q - scene.start_q) + rng.normal(0, 0.3, (batch // 2, spec.nq))
    q1 = np.clip(np.concatenate([line, rng.uniform(lo, hi, (batch - len(line), spec.nq))]), lo, hi).astype(np.float32)
    q1 = q1[_target_in_view(spec, world.features(q1))]
    assert len(q1) > 10, f"{scene.name}: the target is almost never in view; the sampler needs a look"
    occluded = _polygon_hidden_by_obstacle(scene, q1, n=6)
    groups = [np.flatnonzero(occluded), np.flatnonzero(~occluded)]
    seeds = np.concatenate([rng.choice(g, batch // 2) for g in groups if len(g)])
    q2 = np.clip(q1[seeds] + rng.normal(0, 0.08, (len(seeds), spec.nq)), lo, hi)
    q2 = np.concatenate([q2, np.repeat(q2[:1], batch - len(q2), 0)]).astype(np.float32)
    q2 = q2[_target_in_view(spec, world.features(q2))]
    q = np.concatenate([q2, q1])
    return q[rng.permutation(len(q))[:n]]


def _grade(scene, seed, n=N_PER_SCENE, batch=1024, margin_px=5.0):
    from vmrrt.world.camera import World

    world, spec = World(scene), scene.spec
    rng = np.random.default_rng(seed)
    q = _sample_in_view(scene, world, rng, n, batch)
    pad = np.concatenate([q, np.repeat(q[:1], batch - len(q), 0)])
    y = np.asarray(world.observe(jax.random.key(seed), pad).y)[: len(q)]  # noise-free readings
    f = np.asarray(world.features(pad))[: len(q)].reshape(len(q), spec.npts, 2)
    res = check_points(spec, q, y, margin_px=margin_px)
    res0 = check_points(spec, q, y, margin_px=margin_px, min_obstacle=0)  # reported, not asserted
    return dict(
        scene=scene.name,
        occluded=_target_hidden_by_obstacle(scene, q).any(1),  # a target point hidden by the obstacle
        clear=~_polygon_hidden_by_obstacle(scene, q),  # no point of the feature polygon hidden
        true_margin=np.array([ref.signed_distance(p[: spec.ntarget], p[spec.ntarget :]) for p in f]),
        flagged=(np.asarray(res.reasons) & (Reason.OCCLUSION | Reason.MISSING)) != 0,
        flagged_min0=(np.asarray(res0.reasons) & (Reason.OCCLUSION | Reason.MISSING)) != 0,
        decidable=np.asarray(res.n_obstacle) >= 3,
    )


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    pytest.importorskip("mujoco")
    from vmrrt.world import scenegen
    from vmrrt.world.scene import load_scene

    directory = str(tmp_path_factory.mktemp("variants"))
    scenes = [load_scene(FLAGSHIP)] + [scenegen.generate(seed, directory)[0] for seed in range(N_VARIANTS)]
    rows = [_grade(scene, seed) for seed, scene in enumerate(scenes)]
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0] if k != "scene"} | {"scenes": [r["scene"] for r in rows]}


def confusion(g) -> str:
    """Confusion matrix of the image-space test (flagged OCCLUSION|MISSING) against ground truth."""
    occ, clear, flag, tm, dec = g["occluded"], g["clear"], g["flagged"], g["true_margin"], g["decidable"]
    rows = [
        ("occluded (a target point hidden)", occ),
        ("grazed (polygon hidden, no point)", ~occ & ~clear),
        ("clear, true margin >= 5 px", clear & (tm >= 5) & dec),
        ("clear, true margin 0-5 px", clear & (tm >= 0) & (tm < 5) & dec),
        ("clear, image overlap < 0 px", clear & (tm < 0) & dec),
        ("clear, < 3 obstacle points", clear & ~dec),
    ]
    f0 = g["flagged_min0"]
    lines = [f"{'truth':<36}{'n':>6}{'flagged':>9}{'passed':>8}   {'flagged with min_obstacle=0':>10}"]
    lines += [f"{name:<36}{m.sum():>6}{(m & flag).sum():>9}{(m & ~flag).sum():>8}   {(m & f0).sum():>10}" for name, m in rows]
    return "\n".join(lines)


@pytest.mark.slow
def test_image_occlusion_against_ground_truth(graded):
    g = graded
    occ, clear, flag, tm, dec = g["occluded"], g["clear"], g["flagged"], g["true_margin"], g["decidable"]
    print(f"\nscenes {g['scenes']}\n{confusion(g)}")
    assert len(occ) >= 2000 and len(g["scenes"]) >= 1 + N_VARIANTS
    assert occ.mean() >= 0.15, f"only {occ.mean():.1%} truly occluded"
    assert not np.any(occ & clear), "the polygon grid must see every hidden target point"
    # (a) zero missed occlusions.
    assert np.sum(occ & ~flag) == 0, f"{np.sum(occ & ~flag)} truly occluded configurations passed"
    # (b) false alarms among truly clear configurations outside the safety band where the test can decide.
    fair = clear & dec & (tm >= 5)
    assert fair.sum() >= 100, f"only {fair.sum()} truly clear, decidable configurations: the sampler needs a look"
    assert flag[fair].mean() <= 0.02, f"false alarms {flag[fair].mean():.1%} among truly clear configurations"
