"""The simulated world: an MJX eye-in-hand camera that produces measurements and grades results.

Pure JAX over MJX (``impl="jax"``): kinematics, ``mjx.camlight`` (kinematics alone leaves
camera poses at zero), pinhole projection from the camera's ``fovy`` and resolution, and
3D visibility by ``mjx.ray``. Two faces:

* ``World.observer()`` for the planning side: ``(key, q) -> y``, readings only.
* ``World.observe`` and the ground-truth methods for grading.

Every batched method takes ``q`` of shape (B, nq). Called from the host, batches are padded
to the next power of two, so a method compiles once per bucket, not per batch size; called
inside a trace (``jit``, ``scan``), it runs on the traced batch as it is.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vmrrt._mjx import mjx
from vmrrt.scene import Scene
from vmrrt.types import Observation

Observer = Callable[[jax.Array, jax.Array], jax.Array]

RAY_GROUPS = (1, 1, 1, 0, 0, 0)  # geom groups the visibility rays see: markers (group 3) are excluded
OCCLUSION_EPS = 1e-3              # a point is hidden iff 0 <= ray distance < 1 - eps (points lie on surfaces)


class _Camera:
    """The compiled kinematics, projection, rays and measurement model of one scene.

    Shared by every ``World`` of the scene (noise and outlier ratio are traced arguments), so a
    second world of the same scene compiles nothing.
    """

    def __init__(self, scene: Scene):
        self.scene, self.spec = scene, scene.spec
        self._m = mjx.put_model(scene.model, impl="jax")
        self._d0 = mjx.make_data(self._m)
        self._qpos0 = jnp.asarray(scene.qpos_default)
        width, height = scene.spec.image_size
        self._size = jnp.array([width, height], jnp.float32)
        self._f = (height / 2.0) / np.tan(np.deg2rad(scene.fovy) / 2.0)
        self._sites = jnp.asarray(scene.site_ids)
        self._geom_body = np.asarray(scene.model.geom_bodyid)
        self._observe = jax.jit(self._observe_batch)
        self._features = jax.jit(jax.vmap(self._features_one))
        self._jacobian = jax.jit(jax.vmap(jax.jacfwd(self._features_one)))
        self._occlusion = jax.jit(jax.vmap(self._occlusion_one))

    # ---- kinematics and projection (one configuration) -------------------------------

    def _check(self, q) -> jax.Array:
        q = jnp.asarray(q)
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must have shape (B, {self.spec.nq}), got {tuple(q.shape)}")
        if not isinstance(q, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(q))):
            raise ValueError("q contains NaN or inf joint angles")
        return q

    def _data(self, q: jax.Array):
        qpos = self._qpos0.astype(q.dtype).at[: self.spec.nq].set(q)
        d = mjx.kinematics(self._m, self._d0.replace(qpos=qpos))
        return mjx.camlight(self._m, d)

    def _camera_points(self, d) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Points in world and camera frames, and the camera position: (npts,3), (npts,3), (3,)."""
        cam = self.scene.camera_id
        pos, rot = d.cam_xpos[cam], d.cam_xmat[cam]
        world = d.site_xpos[self._sites]
        return world, (world - pos) @ rot, pos

    def _project(self, p_cam: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Pinhole projection: pixels (npts,2) and in-front mask (npts,). NaN behind the camera."""
        depth = -p_cam[:, 2]
        front = depth > 1e-6
        safe = jnp.where(front, depth, 1.0)
        width, height = self.spec.image_size
        u = width / 2.0 + self._f * p_cam[:, 0] / safe
        v = height / 2.0 - self._f * p_cam[:, 1] / safe
        uv = jnp.stack([u, v], axis=-1)
        return jnp.where(front[:, None], uv, jnp.nan), front

    def _features_one(self, q: jax.Array) -> jax.Array:
        _, p_cam, _ = self._camera_points(self._data(q))
        return self._project(p_cam)[0].reshape(-1)

    def _rays(self, d, world: jax.Array, cam_pos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Ray distance and hit geom from the camera to each point: (npts,), (npts,)."""
        cast = lambda p: mjx.ray(self._m, d, cam_pos, p - cam_pos, geomgroup=RAY_GROUPS)
        return jax.vmap(cast)(world)

    def _occlusion_one(self, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Per-point 3D occlusion: (hidden (npts,), hidden by the obstacle body (npts,))."""
        d = self._data(q)
        world, _, pos = self._camera_points(d)
        dist, geom = self._rays(d, world, pos)
        hidden = (dist >= 0) & (dist < 1.0 - OCCLUSION_EPS)
        by_obstacle = hidden & (jnp.asarray(self._geom_body)[jnp.maximum(geom, 0)] == self.scene.obstacle_body)
        return hidden, by_obstacle

    # ---- measurement model ------------------------------------------------------------

    def _visible_one(self, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Noise-free pixels (npts,2) and visibility (npts,): in front, inside the image, unoccluded."""
        d = self._data(q)
        world, p_cam, pos = self._camera_points(d)
        uv, front = self._project(p_cam)
        inside = jnp.all((uv >= 0) & (uv <= self._size), axis=-1)
        dist, _ = self._rays(d, world, pos)
        hidden = (dist >= 0) & (dist < 1.0 - OCCLUSION_EPS)
        return uv, front & inside & ~hidden

    def _corrupt_one(self, key: jax.Array, uv: jax.Array, visible: jax.Array, noise_px, outlier_ratio):
        """Noise and outliers for one measurement: (y (ny,), corrupted_points (npts,), corrupted ())."""
        k_noise, k_row, k_pick, k_force, k_kind, k_pix, k_swap = jax.random.split(key, 7)
        npts = uv.shape[0]
        noisy = uv + noise_px * jax.random.normal(k_noise, uv.shape, uv.dtype)
        row = (jax.random.uniform(k_row) < outlier_ratio) & jnp.any(visible)
        pick = jax.random.bernoulli(k_pick, 0.5, (npts,)) & visible
        forced = jax.nn.one_hot(_random_choice(k_force, visible), npts, dtype=bool)
        pick = jnp.where(jnp.any(pick), pick, forced) & row
        others = visible[None, :] & ~jnp.eye(npts, dtype=bool)
        partner = jax.vmap(_random_choice)(jax.random.split(k_swap, npts), others)
        can_swap = jnp.any(others, axis=1)
        swap = jax.random.bernoulli(k_kind, 0.5, (npts,)) & can_swap
        pixel = jax.random.uniform(k_pix, uv.shape, uv.dtype) * self._size.astype(uv.dtype)
        bad = jnp.where(swap[:, None], noisy[partner], pixel)
        y = jnp.where(pick[:, None], bad, noisy)
        y = jnp.where(visible[:, None], y, jnp.nan)
        return y.reshape(-1), pick, jnp.any(pick)

    def _observe_batch(self, key: jax.Array, q: jax.Array, noise_px, outlier_ratio) -> Observation:
        uv, visible = jax.vmap(self._visible_one)(q)
        keys = jax.random.split(key, q.shape[0])
        corrupt = functools.partial(self._corrupt_one, noise_px=noise_px, outlier_ratio=outlier_ratio)
        y, points, rows = jax.vmap(corrupt)(keys, uv, visible)
        return Observation(y=y, visible=visible, corrupted_points=points, corrupted=rows)


@functools.lru_cache(maxsize=32)
def _camera(scene: Scene) -> _Camera:
    return _Camera(scene)


class World:
    """The simulated robot and camera of one scene.

    Args:
      scene:         a loaded ``Scene``
      noise_px:      standard deviation of the Gaussian pixel noise
      outlier_ratio: fraction of measurements (rows of ``y``) that are corrupted
    """

    def __init__(self, scene: Scene, noise_px: float = 0.0, outlier_ratio: float = 0.0):
        if not np.isfinite(noise_px) or noise_px < 0:
            raise ValueError(f"noise_px must be a finite number >= 0, got {noise_px}")
        if not 0.0 <= outlier_ratio <= 1.0:
            raise ValueError(f"outlier_ratio must be in [0, 1], got {outlier_ratio}")
        self.scene, self.spec = scene, scene.spec
        self.noise_px, self.outlier_ratio = float(noise_px), float(outlier_ratio)
        self._cam = _camera(scene)

    def observe(self, key: jax.Array, q: jax.Array) -> Observation:
        """Readings with grading labels for a batch ``q`` (B, nq); see ``Observation``."""
        cam = self._cam
        return _bucketed(lambda qq: cam._observe(key, qq, self.noise_px, self.outlier_ratio), cam._check(q))

    def features(self, q: jax.Array) -> jax.Array:
        """Noise-free projection of every point, no visibility masking, NaN behind: (B, ny)."""
        return _bucketed(self._cam._features, self._cam._check(q))

    def jacobian(self, q: jax.Array) -> jax.Array:
        """True visual-motor Jacobian dy/dq by ``jax.jacfwd``: (B, ny, nq)."""
        return _bucketed(self._cam._jacobian, self._cam._check(q))

    def occlusion(self, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """True 3D occlusion by ray casting: (hidden (B, npts), hidden by the obstacle (B, npts))."""
        return _bucketed(self._cam._occlusion, self._cam._check(q))

    def observer(self) -> Observer:
        """The planning side's camera: ``(key, q (B, nq)) -> y (B, ny)``, readings only."""
        observe = self.observe

        def observer(key: jax.Array, q: jax.Array) -> jax.Array:
            return observe(key, q).y

        return observer

    def contacts(self, q: np.ndarray) -> np.ndarray:
        """Arm-environment contact per configuration, by C MuJoCo collision: (B,) bool."""
        q = np.asarray(q, np.float64)
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must have shape (B, {self.spec.nq}), got {q.shape}")
        return _contacts(self.scene, q)


def _bucketed(fn, q: jax.Array):
    """fn(q) with q padded (last row repeated) to the next power of two, sliced back to B rows."""
    if isinstance(q, jax.core.Tracer) or q.shape[0] == 0:
        return fn(q)
    b = q.shape[0]
    bucket = 1 << (b - 1).bit_length()
    if bucket != b:
        q = jnp.concatenate([q, jnp.repeat(q[-1:], bucket - b, axis=0)])
    return jax.tree_util.tree_map(lambda a: a[:b], fn(q))


def _random_choice(key: jax.Array, mask: jax.Array) -> jax.Array:
    """Uniform index among ``mask``'s True entries (0 when there are none)."""
    scores = jnp.where(mask, jax.random.uniform(key, mask.shape), -1.0)
    return jnp.argmax(scores)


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
