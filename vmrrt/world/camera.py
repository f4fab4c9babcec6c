"""The simulated world: an MJX eye-in-hand camera that produces measurements and grades results.

Pure JAX: the kinematics of ``mjx.kinematics`` + ``mjx.camlight``, pinhole projection from the
camera's ``fovy`` and resolution, and 3D visibility by the rays of ``mjx.ray``, each reduced to
what the camera needs (``vmrrt.world.kinematics.Chain`` and ``Rays``: only the bodies that move the camera or
carry a site or a geom the rays can hit, only the geoms that can hide a point; checked against
MJX and C MuJoCo in ``tests/test_world.py``). Two faces:

* ``World.observer()`` for the planning side: ``(key, q) -> y``, readings only.
* ``World.observe`` and the ground-truth methods for grading.

Every batched method takes ``q`` of shape (B, nq). Called from the host, batches are padded
to the next power of two, so a method compiles once per bucket, not per batch size; called
inside a trace (``jit``, ``scan``), it runs on the traced batch as it is.
"""

from __future__ import annotations

import functools
import hashlib
import os
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vmrrt.world.kinematics import Chain, Rays, quat_mat, ray_geoms
from vmrrt.world.scene import Scene, load_scene
from vmrrt.types import Observation


RAY_GROUPS = (1, 1, 1, 0, 0, 0)  # geom groups the visibility rays see: markers (group 3) are excluded
OCCLUSION_EPS = 1e-3              # a point is hidden iff 0 <= ray distance < 1 - eps (points lie on surfaces)
BEHIND_M = 1e-4                   # a geom on the camera's body this far behind the image plane can hide nothing in front


class SceneParams(NamedTuple):
    """The numbers of a scene that its camera's programs take as arguments (float32): where the geoms and feature
    sites welded to the world are, and how big the ray geoms are. Scenes that differ only in these (the target
    and the obstacle of ``vmrrt.world.scenegen``'s variants) share every compiled program, the planner's included.

    Rows of sites and geoms on moving bodies are not used: those come from the joints.

    Attributes:
      site_xpos: world position of each feature site                               (npts, 3)
      geom_xpos: world position of each geom the rays are cast against              (G, 3)
      geom_xmat: its orientation, rows of the rotation matrix                         (G, 3, 3)
      geom_size: its ``geom_size``                                                    (G, 3)
    """

    site_xpos: jax.Array
    geom_xpos: jax.Array
    geom_xmat: jax.Array
    geom_size: jax.Array


class Camera:
    """The compiled MJX kinematics, projection, rays and measurement model of one arm and camera (the one batched camera).

    Shared by every ``World`` whose scene has the same arm, camera and kinds of ray geoms: the scene's own
    numbers (``SceneParams``), the noise and the outlier ratio are traced arguments, so a second world of
    the scene, or of a variant, compiles nothing. Only what the camera needs is computed
    (``vmrrt.world.kinematics.Chain``, ``Rays``): the bodies that move the camera or carry a feature site or a
    geom the rays can hit; rays are cast against the geoms ``mjx.ray`` would test with ``RAY_GROUPS``,
    less those that provably never hide a point (see ``_ray_sets``).
    """

    def __init__(self, scene: Scene):
        self.spec = scene.spec
        m = scene.model
        _check_camera(scene)
        width, height = scene.spec.image_size
        self._size = jnp.array([width, height], jnp.float32)
        self._f = float((height / 2.0) / np.tan(np.deg2rad(scene.fovy) / 2.0))
        self._occl_geoms, self._vis_geoms = _ray_sets(scene, _cdata_at(scene))
        self._row = {int(g): i for i, g in enumerate(self._occl_geoms)}
        static = m.body_weldid == 0
        self._site_frame = [None if static[m.site_bodyid[i]] else (int(m.site_bodyid[i]), m.site_pos[i], np.eye(3))
                            for i in scene.site_ids]
        self._geom_frame = {int(g): None if static[m.geom_bodyid[g]] else (int(m.geom_bodyid[g]), m.geom_pos[g], quat_mat(m.geom_quat[g]))
                            for g in self._occl_geoms}
        cam = scene.camera_id
        bodies = [int(m.cam_bodyid[cam])] + [f[0] for f in self._site_frame + list(self._geom_frame.values()) if f is not None]
        self._chain = Chain(m, scene.qpos_default, scene.spec.nq, bodies)
        self.cam_frame = (int(m.cam_bodyid[cam]), m.cam_pos[cam], quat_mat(m.cam_quat[cam]))
        self._occl_rays, self._vis_rays = Rays(m, self._occl_geoms), Rays(m, self._vis_geoms)
        self._obstacle_geom = np.asarray(m.geom_bodyid) == scene.obstacle_body  # (ngeom,)
        self._observe = jax.jit(self._observe_batch)
        self._features = jax.jit(jax.vmap(self._features_one, in_axes=(None, 0)))
        self._jacobian = jax.jit(jax.vmap(jax.jacfwd(self._features_one, argnums=1), in_axes=(None, 0)))
        self._occlusion = jax.jit(jax.vmap(self._occlusion_one, in_axes=(None, 0)))
        self.key = _structure_key(self)  # what the programs fold in as constants: equal keys, one Camera

    @staticmethod
    def params(scene: Scene) -> SceneParams:
        """The scene's ``SceneParams`` (C MuJoCo at the default qpos; float32 device arrays)."""
        m, d = scene.model, _cdata_at(scene)
        occl, _ = _ray_sets(scene, d)
        f32 = lambda a: jnp.asarray(np.asarray(a, np.float64), jnp.float32)  # noqa: E731
        return SceneParams(site_xpos=f32(d.site_xpos[scene.site_ids]), geom_xpos=f32(d.geom_xpos[occl]),
                           geom_xmat=f32(d.geom_xmat[occl].reshape(-1, 3, 3)), geom_size=f32(m.geom_size[occl]))

    # ---- kinematics and projection (one configuration) -------------------------------

    def _check(self, q) -> jax.Array | np.ndarray:
        """q (B, nq) as given (numpy stays numpy: no device round trip for the checks), or a ValueError."""
        xp = jnp if isinstance(q, jax.Array) else np
        q = xp.asarray(q)
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must have shape (B, {self.spec.nq}), got {tuple(q.shape)}")
        if not isinstance(q, jax.core.Tracer) and not bool(xp.all(xp.isfinite(q))):
            raise ValueError("q contains NaN or inf joint angles")
        return q

    def camera_points(self, params: SceneParams, q: jax.Array):
        """Body poses, the points in the world and camera frames (3 arrays (npts,) each), camera position (3 scalars)."""
        poses = self._chain(q)
        pos, rot = Chain.frame(poses, *self.cam_frame)
        sites = [tuple(params.site_xpos[i, k] for k in range(3)) if f is None else Chain.frame(poses, *f)[0]
                 for i, f in enumerate(self._site_frame)]
        world = tuple(jnp.stack([jnp.asarray(p[k], q.dtype) for p in sites]) for k in range(3))
        rel = tuple(w - c for w, c in zip(world, pos))
        p_cam = tuple(rel[0] * rot[0][k] + rel[1] * rot[1][k] + rel[2] * rot[2][k] for k in range(3))  # rotᵀ (p − pos)
        return poses, world, p_cam, pos

    def _project(self, p_cam) -> tuple[jax.Array, jax.Array]:
        """Pinhole projection of camera-frame points (3 arrays (npts,)): pixels (npts,2), in-front mask (npts,). NaN behind."""
        depth = -p_cam[2]
        front = depth > 1e-6
        safe = jnp.where(front, depth, 1.0)
        width, height = self.spec.image_size
        u = width / 2.0 + self._f * p_cam[0] / safe
        v = height / 2.0 - self._f * p_cam[1] / safe
        uv = jnp.stack([u, v], axis=-1)
        return jnp.where(front[:, None], uv, jnp.nan), front

    def _features_one(self, params: SceneParams, q: jax.Array) -> jax.Array:
        _, _, p_cam, _ = self.camera_points(params, q)
        return self._project(p_cam)[0].reshape(-1)

    def _geom_pose(self, params: SceneParams, poses, g: int) -> tuple:
        """World pose (xpos, xmat) of ray geom ``g``: from the joints, or from ``params`` for a geom welded to the world."""
        frame, r = self._geom_frame[g], self._row[g]
        if frame is not None:
            return Chain.frame(poses, *frame)
        return tuple(params.geom_xpos[r, k] for k in range(3)), tuple(tuple(params.geom_xmat[r, i, k] for k in range(3)) for i in range(3))

    def _rays(self, params: SceneParams, poses, world, cam_pos, visible_only: bool) -> tuple[jax.Array, jax.Array]:
        """Ray distance and hit geom from the camera to each point: (npts,), (npts,).

        With ``visible_only`` the geoms that can hide no point in front of the camera are left out:
        right for every point in front of it, which are the only ones that can be visible.
        """
        rays = self._vis_rays if visible_only else self._occl_rays
        geoms = [int(g) for g in rays.geoms]
        frames = [self._geom_pose(params, poses, g) for g in geoms]
        sizes = [tuple(params.geom_size[self._row[g], k] for k in range(3)) for g in geoms]
        return rays(cam_pos, world, frames, sizes)

    def _occlusion_one(self, params: SceneParams, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Per-point 3D occlusion: (hidden (npts,), hidden by the obstacle body (npts,))."""
        poses, world, _, pos = self.camera_points(params, q)
        dist, geom = self._rays(params, poses, world, pos, visible_only=False)
        hidden = (dist >= 0) & (dist < 1.0 - OCCLUSION_EPS)
        by_obstacle = hidden & jnp.asarray(self._obstacle_geom)[jnp.maximum(geom, 0)]
        return hidden, by_obstacle

    # ---- measurement model ------------------------------------------------------------

    def _visible_one(self, params: SceneParams, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Noise-free pixels (npts,2) and visibility (npts,): in front, inside the image, unoccluded."""
        poses, world, p_cam, pos = self.camera_points(params, q)
        uv, front = self._project(p_cam)
        inside = jnp.all((uv >= 0) & (uv <= self._size), axis=-1)
        dist, _ = self._rays(params, poses, world, pos, visible_only=True)
        hidden = (dist >= 0) & (dist < 1.0 - OCCLUSION_EPS)
        return uv, front & inside & ~hidden

    def _corrupt_one(self, key: jax.Array, uv: jax.Array, visible: jax.Array, noise_px, outlier_ratio):
        """Noise and outliers for one measurement: (y (ny,), corrupted_points (npts,), corrupted ()).

        Random bits are most of the cost here, so one draw of 32-bit words serves the whole
        measurement: a uniform each for the Gaussian noise (as ``jax.random.normal`` makes it), the
        random pixels, the swap partners, the row and the forced point, and one bit each for the
        points picked and the kind of corruption (Bernoulli ½). A uniform choice among the m
        candidates of a mask takes the candidate of rank floor(u m).
        """
        npts = uv.shape[0]
        n_bit_words = -(-2 * npts // 32)
        words = jax.random.bits(key, (5 * npts + 2 + n_bit_words,), jnp.uint32)
        u = _uniform(words[: 5 * npts + 2])
        noise = _normal(u[: 2 * npts]).reshape(npts, 2).astype(uv.dtype)
        u_pix = u[2 * npts:4 * npts].reshape(npts, 2).astype(uv.dtype)
        u_partner, u_row, u_force = u[4 * npts:5 * npts], u[5 * npts], u[5 * npts + 1]
        bit = jnp.arange(2 * npts)
        coin = ((words[5 * npts + 2 + bit // 32] >> (bit % 32).astype(jnp.uint32)) & 1) == 1
        pick, swap = coin[:npts] & visible, coin[npts:]
        noisy = uv + noise_px * noise
        vis = visible.astype(jnp.int32)
        n_vis, ranks = 0, []
        for i in range(npts):                              # prefix count, unrolled (elementwise under vmap)
            n_vis = n_vis + vis[i]
            ranks.append(n_vis - 1)
        rank = jnp.stack(ranks)                            # rank of each delivered point among the delivered
        row = (u_row < outlier_ratio) & (n_vis > 0)
        forced = visible & (rank == _choose(u_force, n_vis))
        pick = jnp.where(jnp.any(pick), pick, forced) & row
        count = n_vis - vis                                # delivered points other than this one
        k = _choose(u_partner, count)
        k = k + (visible & (k >= rank)).astype(jnp.int32)  # skip the point itself
        swapped = jnp.zeros_like(noisy)
        for j in range(npts):                              # the partner's reading: delivered point of rank k
            swapped = jnp.where((visible[j] & (rank[j] == k))[:, None], noisy[j][None, :], swapped)
        swap = swap & (count > 0)
        pixel = u_pix * self._size.astype(uv.dtype)
        bad = jnp.where(swap[:, None], swapped, pixel)
        y = jnp.where(pick[:, None], bad, noisy)
        y = jnp.where(visible[:, None], y, jnp.nan)
        return y.reshape(-1), pick, jnp.any(pick)

    def _observe_batch(self, params: SceneParams, key: jax.Array, q: jax.Array, noise_px, outlier_ratio) -> Observation:
        keys = jax.random.split(key, q.shape[0])
        corrupt = functools.partial(self._corrupt_one, noise_px=noise_px, outlier_ratio=outlier_ratio)
        if q.shape[0] == 1:  # one configuration (the servo's call, batched outside by vmap): no inner batch of 1
            uv, visible = self._visible_one(params, q[0])
            out = corrupt(keys[0], uv, visible)
            y, points, rows = (a[None] for a in out)
            visible = visible[None]
        else:
            uv, visible = jax.vmap(self._visible_one, in_axes=(None, 0))(params, q)
            y, points, rows = jax.vmap(corrupt)(keys, uv, visible)
        return Observation(y=y, visible=visible, corrupted_points=points, corrupted=rows)

    def readings(self, params: SceneParams, noise_px, outlier_ratio, key: jax.Array, q) -> jax.Array:
        """The planning side's readings ``y`` (B, ny) of configurations q (B, nq): ``World.observer()``'s function."""
        return _bucketed(lambda qq: self._observe(params, key, qq, noise_px, outlier_ratio).y, self._check(q))


def _ray_sets(scene: Scene, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """The geoms the rays are cast against: (for occlusion of any point, for visibility of points in front).

    Both start from what ``mjx.ray`` tests with ``RAY_GROUPS`` (``vmrrt.world.kinematics.ray_geoms``) and leave
    out only geoms that can never make ``0 <= dist < 1 - OCCLUSION_EPS``, so the result is exact:

    * a plane welded to the world with every feature site (all on static bodies) strictly on its
      front side: a ray from a camera in front of it to a point in front of it hits the plane, if
      at all, beyond the point (dist >= 1); from behind it, it hits only its back (no hit);
    * for visibility only: a geom welded to the camera's body that lies wholly behind the image
      plane (depth < -``BEHIND_M``). The segment from the camera to a point in front of it, and
      the ray beyond, lie in depth >= 0. Points behind the camera are never visible anyway.
    """
    m = scene.model
    geoms = ray_geoms(m, RAY_GROUPS)
    sites = np.asarray(scene.site_ids)
    static_sites = bool(np.all(m.body_weldid[m.site_bodyid[sites]] == 0))
    occl = []
    for g in geoms:
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE and static_sites and m.body_weldid[m.geom_bodyid[g]] == 0:
            local_z = (d.site_xpos[sites] - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)[:, 2]
            if np.all(local_z > 0):
                continue
        occl.append(g)
    cam = scene.camera_id
    cam_weld = m.body_weldid[m.cam_bodyid[cam]]
    cam_pos, cam_rot = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    vis = []
    for g in occl:
        if m.body_weldid[m.geom_bodyid[g]] == cam_weld and m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE:
            R = cam_rot.T @ d.geom_xmat[g].reshape(3, 3)        # geom axes in the camera frame
            centre = cam_rot.T @ (d.geom_xpos[g] - cam_pos)
            size, t = m.geom_size[g], m.geom_type[g]
            zr = R[2]                                           # camera z of each geom axis
            if t == mujoco.mjtGeom.mjGEOM_BOX:
                reach = np.sum(size * np.abs(zr))
            elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
                reach = size[0] + size[1] * abs(zr[2])
            elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
                reach = size[0]
            else:  # ellipsoid
                reach = float(np.sqrt(np.sum((size * zr) ** 2)))
            if -centre[2] + reach < -BEHIND_M:              # deepest point of the geom, depth = -z
                continue
        vis.append(g)
    return np.asarray(occl, np.int64), np.asarray(vis, np.int64)


def _check_camera(scene: Scene) -> None:
    if int(scene.model.cam_mode[scene.camera_id]) != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise ValueError(f"{scene.path!r}: camera 'eye' must be fixed to its body (mode 'fixed')")


def _cdata_at(scene: Scene) -> mujoco.MjData:
    """C-MuJoCo data at the scene's default qpos, kinematics and camera poses computed."""
    d = mujoco.MjData(scene.model)
    d.qpos[:] = scene.qpos_default
    mujoco.mj_kinematics(scene.model, d)
    mujoco.mj_camlight(scene.model, d)
    return d


def _plain(x):
    """Nested Python values of x (arrays as lists, dicts as sorted items): an exact ``repr``."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return sorted((k, _plain(v)) for k, v in x.items())
    if isinstance(x, (tuple, list)):
        return [_plain(v) for v in x]
    return getattr(x, "__name__", x)


def _structure_key(cam: Camera) -> str:
    """Digest of everything a ``Camera``'s programs fold in as constants (the arm's kinematic chain and the poses of
    the static bodies it hangs from, the camera's frame and intrinsics, which geoms the rays test, of what type and
    on which body, the sites and geoms on moving bodies); not ``SceneParams``, which are arguments."""
    ch = cam._chain
    held = {ch.steps[b][0] for b in ch.moving} | {cam.cam_frame[0]}
    parts = (cam.spec, cam._f, ch.nq, ch.moving, ch.steps, {b: ch.const[b] for b in held if b in ch.const}, cam.cam_frame,
             cam._site_frame, cam._geom_frame, cam._occl_rays.items, cam._vis_rays.items, cam._obstacle_geom)
    return hashlib.sha1(repr(_plain(parts)).encode()).hexdigest()


_SCENE_KEYS: "weakref.WeakKeyDictionary[Scene, tuple]" = weakref.WeakKeyDictionary()
_CAMERAS: dict = {}   # structure key -> Camera
_BY_SCENE: dict = {}  # scene key -> (Camera, SceneParams)


def scene_key(scene: Scene) -> tuple:
    """What makes two scenes the same world: the file and a digest of the compiled model and default qpos.

    Compiled functions are cached on it, so a scene loaded twice (two ``Scene`` objects of one
    file) shares them; an edited file gets new ones.
    """
    key = _SCENE_KEYS.get(scene)
    if key is None:
        m = scene.model
        buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
        mujoco.mj_saveModel(m, None, buf)
        digest = hashlib.sha1(buf.tobytes())
        digest.update(np.asarray(scene.qpos_default, np.float64).tobytes())
        key = _SCENE_KEYS[scene] = (os.path.abspath(scene.path), digest.hexdigest())
    return key


def camera_of(scene: Scene) -> tuple[Camera, SceneParams]:
    """The scene's shared ``Camera`` (one per structure key) and its ``SceneParams``."""
    key = scene_key(scene)
    if key not in _BY_SCENE:
        cam = Camera(scene)
        _BY_SCENE[key] = (_CAMERAS.setdefault(cam.key, cam), Camera.params(scene))
    return _BY_SCENE[key]


class World:
    """The simulated robot and camera of one scene.

    Args:
      scene:         a loaded ``Scene``, or the path of a scene file (loaded with ``load_scene``)
      noise_px:      standard deviation of the Gaussian pixel noise
      outlier_ratio: fraction of measurements (rows of ``y``) that are corrupted
    """

    def __init__(self, scene: Scene | str | os.PathLike, noise_px: float = 0.0, outlier_ratio: float = 0.0):
        if isinstance(scene, (str, os.PathLike)):
            scene = load_scene(os.fspath(scene))
        if not hasattr(scene, "spec"):
            raise TypeError(f"World needs a Scene or the path of a scene file, got {type(scene).__name__}")
        if not np.isfinite(noise_px) or noise_px < 0:
            raise ValueError(f"noise_px must be a finite number >= 0, got {noise_px}")
        if not 0.0 <= outlier_ratio <= 1.0:
            raise ValueError(f"outlier_ratio must be in [0, 1], got {outlier_ratio}")
        self.scene, self.spec = scene, scene.spec
        self.noise_px, self.outlier_ratio = float(noise_px), float(outlier_ratio)
        self.camera, self.params = camera_of(scene)  # the camera is shared by every World of the scene and its variants

    def observe(self, key: jax.Array, q: jax.Array) -> Observation:
        """Readings with grading labels for a batch ``q`` (B, nq); see ``Observation``."""
        cam = self.camera
        return _bucketed(lambda qq: cam._observe(self.params, key, qq, self.noise_px, self.outlier_ratio), cam._check(q))

    def features(self, q: jax.Array) -> jax.Array:
        """Noise-free projection of every point, no visibility masking, NaN behind: (B, ny)."""
        return _bucketed(functools.partial(self.camera._features, self.params), self.camera._check(q))

    def jacobian(self, q: jax.Array) -> jax.Array:
        """True visual-motor Jacobian dy/dq by ``jax.jacfwd``: (B, ny, nq)."""
        return _bucketed(functools.partial(self.camera._jacobian, self.params), self.camera._check(q))

    def occlusion(self, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """True 3D occlusion by ray casting: (hidden (B, npts), hidden by the obstacle (B, npts))."""
        return _bucketed(functools.partial(self.camera._occlusion, self.params), self.camera._check(q))

    def observer(self) -> jax.tree_util.Partial:
        """The planning side's camera: ``(key, q (B, nq)) -> y (B, ny)``, readings only.

        A pytree (``jax.tree_util.Partial`` of ``Camera.readings``) whose leaves are the scene's numbers, the noise
        and the outlier ratio: traced arguments of any compiled program it is passed to (the plan, the servo), so
        one compilation serves every world of the scene and of its variants."""
        return jax.tree_util.Partial(self.camera.readings, self.params, jnp.float32(self.noise_px), jnp.float32(self.outlier_ratio))

    def camera_observer(self, tracker=None):
        """A camera that sees pixels: ``(key, q (B, nq)) -> y (B, ny)`` from images rendered by MuJoCo and a
        marker tracker (``vmrrt.world.rendered.RenderedCamera``; ``tracker`` None: the scene's markers).
        A host function (numpy), not a JAX one: the planner runs it in host mode."""
        from vmrrt.world.rendered import RenderedCamera  # OpenCV and the renderer load only when used

        return RenderedCamera(self.scene, tracker)

    def contacts(self, q: np.ndarray) -> np.ndarray:
        """Arm-environment contact per configuration, by C MuJoCo collision: (B,) bool."""
        q = np.asarray(q, np.float64)
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must have shape (B, {self.spec.nq}), got {q.shape}")
        return _contacts(self.scene, q)


def _bucketed(fn, q: jax.Array):
    """fn(q) with q padded (last row repeated) to the next bucket, sliced back to B rows.

    Buckets are the powers of two and their 1.5 multiples (1, 2, 3, 4, 6, 8, 12, ...): at most two
    compilations per octave of batch sizes, at most a third of the rows wasted (144 rows: 192)."""
    if isinstance(q, jax.core.Tracer) or q.shape[0] == 0:
        return fn(q)
    b = q.shape[0]
    bucket = 1 << (b - 1).bit_length()
    if b > 2 and 3 * bucket // 4 >= b:
        bucket = 3 * bucket // 4
    if bucket != b:
        xp = jnp if isinstance(q, jax.Array) else np
        q = xp.concatenate([q, xp.repeat(q[-1:], bucket - b, axis=0)])
    return jax.tree_util.tree_map(lambda a: a[:b], fn(q))


_NORMAL_LO = np.nextafter(np.float32(-1.0), np.float32(0.0))


def _uniform(words: jax.Array) -> jax.Array:
    """Uniforms in [0, 1) from 32-bit words, as ``jax.random.uniform`` makes them (float32)."""
    return jax.lax.bitcast_convert_type((words >> 9) | np.uint32(0x3F800000), jnp.float32) - 1.0


def _normal(u: jax.Array) -> jax.Array:
    """Standard normals from uniforms in [0, 1), as ``jax.random.normal`` makes them (float32)."""
    lo = jnp.float32(_NORMAL_LO)
    return np.float32(np.sqrt(2)) * jax.lax.erf_inv(jnp.maximum(lo, u * (1.0 - lo) + lo))


def _choose(u: jax.Array, m: jax.Array) -> jax.Array:
    """Uniform index in 0 … m − 1 from a uniform ``u`` in [0, 1) (0 when m is 0)."""
    return jnp.clip(jnp.floor(u * m).astype(jnp.int32), 0, jnp.maximum(m - 1, 0))


def _contacts(scene: Scene, q: np.ndarray) -> np.ndarray:
    m = scene.model
    d = _cdata(m)
    out = np.zeros(len(q), bool)
    for i, qi in enumerate(q):
        d.qpos[:] = scene.qpos_default
        d.qpos[: len(qi)] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        out[i] = bool(np.any(d.contact.dist[: d.ncon] < 0)) if d.ncon else False
    return out


@functools.lru_cache(maxsize=8)
def _cdata(model: mujoco.MjModel) -> mujoco.MjData:
    return mujoco.MjData(model)
