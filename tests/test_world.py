"""The MJX world against C MuJoCo: projection, camprojection sensor, Jacobian, rays, contacts."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import BLOCKED, FLAGSHIP, FREE, around
from vmrrt.world.scene import load_scene
from vmrrt.world.truth import Truth
from vmrrt.model_free.compile_clock import compile_count
from vmrrt.world.camera import OCCLUSION_EPS, RAY_GROUPS, World

FEATURE_TOL_PX = 1e-3   # float32 MJX vs float64 C, for points in the image (round-off ~1e-4 px there;
                        # a point 1 mm in front of the lens lands 1e5 px away, where float32 gives ~10 px)
SENSOR_TOL_PX = 1e-9    # relative: float64 pinhole vs MuJoCo's own camprojection sensor (same arithmetic)
JACOBIAN_RTOL = 1e-4    # float64 jacfwd vs central differences with h = 1e-6 (error ~h^2 and 1e-10/h)
POSE_TOL = 2e-6         # m and unit rotations: float32 rotation matrices vs MJX's float32 quaternions (~1e-7 each)
RAY_DIST_TOL = 2e-6     # ray distance (1 = at the point): the same intersectors on poses within POSE_TOL


def _with_sensors(scene):
    """The scene's model with a camprojection sensor per feature site (MjSpec)."""
    spec = mujoco.MjSpec.from_file(scene.path)
    for sid in scene.site_ids:
        name = mujoco.mj_id2name(scene.model, mujoco.mjtObj.mjOBJ_SITE, int(sid))
        spec.add_sensor(type=mujoco.mjtSensor.mjSENS_CAMPROJECTION, objtype=mujoco.mjtObj.mjOBJ_SITE,
                        objname=name, reftype=mujoco.mjtObj.mjOBJ_CAMERA, refname="eye")
    return spec.compile()


@pytest.mark.parametrize("path", [FLAGSHIP, FREE, BLOCKED])
def test_features_match_c_mujoco_and_camprojection(path):
    scene = load_scene(path)
    q = around(scene, 256, spread=0.12, seed=1)
    mjx_uv = np.asarray(World(scene).features(q)).reshape(len(q), -1, 2)
    c = Truth(scene)
    model = _with_sensors(scene)
    data = mujoco.MjData(model)
    worst_c, worst_sensor, n_inside = 0.0, 0.0, 0
    for qi, uv in zip(q.astype(np.float64), mjx_uv):
        ref = c.features(qi)
        data.qpos[:] = scene.qpos_default
        data.qpos[: len(qi)] = qi
        mujoco.mj_forward(model, data)
        sensor = data.sensordata.reshape(-1, 2)
        front = np.isfinite(ref[:, 0])
        assert np.array_equal(np.isfinite(uv[:, 0]), front)
        inside = front & np.all((ref >= 0) & (ref <= scene.spec.image_size), axis=1)
        worst_sensor = max(worst_sensor, np.max(np.abs(sensor[front] - ref[front]) / np.maximum(1, np.abs(ref[front])), initial=0))
        worst_c = max(worst_c, np.max(np.abs(uv[inside] - ref[inside]), initial=0))
        n_inside += inside.sum()
    assert n_inside >= 128 * scene.spec.ntarget, "most sampled target points must be in the image"
    assert worst_sensor <= SENSOR_TOL_PX, worst_sensor
    assert worst_c <= FEATURE_TOL_PX, worst_c


def test_true_jacobian_matches_central_differences(flagship):
    q = around(flagship, 8, seed=2).astype(np.float64)
    c = Truth(flagship)
    with jax.enable_x64(True):
        J = np.asarray(World(flagship).jacobian(jnp.asarray(q)))
        assert J.dtype == np.float64
    for qi, Ji in zip(q, J):
        ref = c.jacobian(qi)
        ok = np.isfinite(ref).all(axis=1)
        rel = np.linalg.norm(Ji[ok] - ref[ok]) / np.linalg.norm(ref[ok])
        assert rel <= JACOBIAN_RTOL, rel


def test_occlusion_matches_mj_ray(flagship, world):
    from vmrrt.world.scenegen import direct_servo
    c = Truth(flagship)
    path = direct_servo(c, flagship.start_q, c.features(flagship.goal_q)[:4].ravel())
    q = np.concatenate([around(flagship, 160, seed=3), path[:: max(1, len(path) // 40)].astype(np.float32)])
    hidden, by_obstacle = (np.asarray(a) for a in world.occlusion(q))
    nt = flagship.spec.ntarget
    for qi, h, b in zip(q.astype(np.float64), hidden, by_obstacle):
        ref, body = c.hidden(qi)
        assert np.array_equal(h, ref), (qi, h, ref)
        assert np.array_equal(b, ref & (body == flagship.obstacle_body))
    assert len(q) >= 200
    assert by_obstacle[:, :nt].any(axis=1).sum() >= 10, "the sample must contain truly occluded targets"
    assert by_obstacle[:, nt:].any(axis=1).mean() > 0.5, "the box must hide its own far corners"


def test_contacts(world, flagship):
    q = np.array([flagship.start_q, flagship.goal_q, [0.0, 2.0, 0.0, 1.5]])
    assert world.contacts(q).tolist() == [False, False, True]


def test_bad_input_is_named(world):
    with pytest.raises(ValueError, match=r"shape \(B, 4\)"):
        world.features(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="NaN"):
        world.observe(jax.random.key(0), np.full((2, 4), np.nan))
    with pytest.raises(ValueError, match="outlier_ratio"):
        World(world.scene, outlier_ratio=1.5)
    with pytest.raises(TypeError, match="Scene or the path"):
        World(42)
    assert World(FLAGSHIP).camera is world.camera  # a path is loaded: the same scene, the same camera


def test_jit_and_batch_sizes_compile_once(world, flagship):
    q = around(flagship, 5, seed=4)
    a = world.features(q)
    b = jnp.stack([world.features(q[i : i + 1])[0] for i in range(5)])
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-3)  # float32, other fusion order
    n = compile_count()
    world.features(q + 0.01)
    world.features(around(flagship, 6, seed=5))      # 5 and 6 rows share the bucket of 6
    assert World(flagship, noise_px=2.0, outlier_ratio=0.5).camera is world.camera  # compiled once per scene
    assert compile_count() == n


def _full_range(scene, n, seed):
    lo, hi = scene.spec.limits
    return np.random.default_rng(seed).uniform(lo, hi, (n, scene.spec.nq)).astype(np.float32)


@pytest.mark.parametrize("path", [FLAGSHIP, FREE])
def test_reduced_kinematics_and_rays_match_mjx(path):
    """vmrrt.world.kinematics.Chain and Rays (what the world computes) against mjx.kinematics + camlight + mjx.ray."""
    from vmrrt.world.kinematics import Chain, Rays, mjx, quat_mat, ray_geoms
    scene = load_scene(path)
    w = World(scene)
    cam, m = w.camera, scene.model
    mm = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mm)
    geoms = ray_geoms(m, RAY_GROUPS)
    rays = Rays(m, geoms)
    sites = jnp.asarray(scene.site_ids)

    def ref(q):
        d = mjx.camlight(mm, mjx.kinematics(mm, d0.replace(qpos=jnp.asarray(scene.qpos_default, q.dtype).at[: q.shape[0]].set(q))))
        pos, pts = d.cam_xpos[scene.camera_id], d.site_xpos[sites]
        dist, gid = jax.vmap(lambda p: mjx.ray(mm, d, pos, p - pos, geomgroup=RAY_GROUPS))(pts)
        return pos, d.cam_xmat[scene.camera_id], pts, d.geom_xpos[geoms], d.geom_xmat[geoms], dist, gid

    def mine(q):
        poses, world, _, pos = cam.camera_points(w.params, q)
        _, rot = Chain.frame(poses, *cam.cam_frame)
        frames = [Chain.frame(poses, m.geom_bodyid[g], m.geom_pos[g], quat_mat(m.geom_quat[g])) for g in geoms]
        dist, gid = rays(pos, world, frames, [m.geom_size[g] for g in geoms])
        gpos = jnp.stack([jnp.stack([jnp.asarray(c, q.dtype) for c in f[0]]) for f in frames])
        gmat = jnp.stack([jnp.asarray(f[1], q.dtype) for f in frames])
        return jnp.stack(pos), jnp.asarray(rot, q.dtype), jnp.stack(world, -1), gpos, gmat, dist, gid

    q = np.concatenate([_full_range(scene, 400, 8), around(scene, 100, seed=9)])
    a = [np.asarray(x) for x in jax.jit(jax.vmap(ref))(q)]
    b = [np.asarray(x) for x in jax.jit(jax.vmap(mine))(q)]
    for name, x, y in zip(("cam_xpos", "cam_xmat", "site_xpos", "geom_xpos", "geom_xmat"), a, b):
        np.testing.assert_allclose(y, x, atol=POSE_TOL, err_msg=name)
    hid_a, hid_b = (a[5] >= 0) & (a[5] < 1 - OCCLUSION_EPS), (b[5] >= 0) & (b[5] < 1 - OCCLUSION_EPS)
    assert np.array_equal(hid_a, hid_b)
    # a ray to a point on an edge or corner hits or grazes past by rounding: compare where it clearly hits
    clear = hid_a & hid_b
    np.testing.assert_allclose(b[5][clear], a[5][clear], atol=RAY_DIST_TOL)
    assert np.array_equal(b[6][clear], a[6][clear])
    assert len(np.unique(a[6][clear])) >= 4, "the sample must hit the obstacle and several arm geoms"


def test_observed_visibility_matches_mj_ray(flagship, world):
    """observe's visible (rays against the reduced geom set) == in front, in the image, not hidden by C mj_ray."""
    q = np.concatenate([_full_range(flagship, 4000, 10), around(flagship, 100, seed=11)])  # the arm hides points in view rarely
    visible = np.asarray(world.observe(jax.random.key(0), q).visible)
    c = Truth(flagship)
    w, h = flagship.spec.image_size
    arm = 0
    for qi, v in zip(q.astype(np.float64), visible):
        uv = c.features(qi)
        hidden, body = c.hidden(qi)
        inside = np.isfinite(uv[:, 0]) & np.all((uv >= 0) & (uv <= [w, h]), axis=1)
        assert np.array_equal(v, inside & ~hidden), (qi, v, inside & ~hidden)
        arm += np.sum(inside & hidden & (body != flagship.obstacle_body))
    assert arm >= 1, "the sample must contain points in view hidden by the arm itself"
