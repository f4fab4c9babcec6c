"""The float64 C-MuJoCo reference of a scene: kinematics, projection, finite-difference Jacobian,
rays, margins and contacts, one configuration at a time.

It is the independent check of the batched MJX camera (``vmrrt.world.camera``): the tests grade
the MJX world against it, ``scenegen`` builds and checks variants with it, and the demo draws its
figures from it. World side only: it reads the model the planning side never sees.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np

from vmrrt.model_free.geometry import border_distance, signed_distance
from vmrrt.world.camera import OCCLUSION_EPS, RAY_GROUPS
from vmrrt.world.scene import Scene

_signed_distance = jax.jit(signed_distance)


class Truth:
    """C MuJoCo kinematics, projection and rays of one scene, float64.

    Attributes:
      scene: the ``Scene``
      size:  image (W, H), px                        (2,)
      f:     focal length from the camera's ``fovy``, px
    """

    def __init__(self, scene: Scene):
        self.scene, self.m = scene, scene.model
        self.d = mujoco.MjData(self.m)
        w, h = scene.spec.image_size
        self.size = np.array([w, h], float)
        self.f = (h / 2) / np.tan(np.deg2rad(scene.fovy) / 2)
        self.groups = np.array(RAY_GROUPS, np.uint8)

    def kinematics(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Feature sites in the world (npts, 3), camera position (3,) and orientation (3, 3) at ``q`` (nq,)."""
        self.d.qpos[:] = self.scene.qpos_default
        self.d.qpos[: len(q)] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_camlight(self.m, self.d)
        c = self.scene.camera_id
        return self.d.site_xpos[self.scene.site_ids].copy(), self.d.cam_xpos[c].copy(), self.d.cam_xmat[c].reshape(3, 3).copy()

    def project(self, points, pos, rot, mask_behind: bool = True) -> np.ndarray:
        """Pinhole pixels of world points (n, 3) seen from a camera at ``pos`` with axes ``rot``: (n, 2).

        Points behind the camera are NaN, or, with ``mask_behind=False``, projected through it (smooth
        residuals for a solver that may pass there)."""
        pc = (np.atleast_2d(points) - pos) @ rot
        depth = -pc[:, 2]
        uv = np.stack([self.size[0] / 2 + self.f * pc[:, 0] / depth, self.size[1] / 2 - self.f * pc[:, 1] / depth], -1)
        if mask_behind:
            uv[depth <= 1e-6] = np.nan
        return uv

    def features(self, q) -> np.ndarray:
        """Noise-free pixels of every point (npts, 2), NaN behind the camera."""
        pts, pos, rot = self.kinematics(q)
        return self.project(pts, pos, rot)

    def jacobian(self, q, h=1e-6) -> np.ndarray:
        """Central finite-difference ``dy/dq``: (ny, nq)."""
        cols = [(self.features(q + h * e) - self.features(q - h * e)).ravel() / (2 * h) for e in np.eye(len(q))]
        return np.stack(cols, -1)

    def hidden(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Per point, hidden in 3D by ``mj_ray`` from the camera (npts,), and the body hit (-1 where none) (npts,)."""
        pts, pos, _ = self.kinematics(q)
        hidden, body, gid = np.zeros(len(pts), bool), np.full(len(pts), -1), np.zeros(1, np.int32)
        for i, p in enumerate(pts):
            dist = mujoco.mj_ray(self.m, self.d, pos, p - pos, self.groups, 1, -1, gid)
            hidden[i] = 0 <= dist < 1 - OCCLUSION_EPS
            body[i] = self.m.geom_bodyid[gid[0]] if hidden[i] else -1
        return hidden, body

    def hidden_by_obstacle(self, q) -> np.ndarray:
        """Per point, hidden in 3D by the obstacle body: (npts,)."""
        hidden, body = self.hidden(q)
        return hidden & (body == self.scene.obstacle_body)

    def margins(self, q) -> tuple[float, float]:
        """True (occlusion margin, FOV margin) in px from noise-free features; -inf both with a target point behind."""
        uv = self.features(q)
        nt = self.scene.spec.ntarget
        s = uv[:nt]
        if not np.all(np.isfinite(s)):
            return -np.inf, -np.inf
        fov = float(np.min(border_distance(s, self.scene.spec.image_size)))
        if self.scene.spec.nobstacle == 0:
            return np.inf, fov
        return float(_signed_distance(s, uv[nt:])), fov

    def contact(self, q) -> bool:
        """Arm-environment contact (a penetrating contact) at ``q``."""
        self.kinematics(q)
        mujoco.mj_collision(self.m, self.d)
        return bool(np.any(self.d.contact.dist[: self.d.ncon] < 0))


__all__ = ["Truth"]
