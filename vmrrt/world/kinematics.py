"""MJX, imported quietly, and reduced counterparts of ``mjx.kinematics`` + ``mjx.camlight`` and ``mjx.ray``.

``import mujoco.mjx`` prints "Failed to import warp" on CPU machines (harmless); it is silenced here.

The world needs, per configuration, the camera pose, the feature sites and the poses of the geoms
its rays can hit, and rays from one origin (the camera) to a dozen points. MJX computes every
body, geom and site of the model through generic tree scans and gathers, and ``mjx.ray`` maps every
geom of the model into its frame for every ray. ``Chain`` and ``Rays`` compute only that, with the
same formulas (MuJoCo's ``mj_kinematics``, ``mj_camlight`` of a fixed camera, ``mj_ray``'s
primitive intersectors as ``mjx.ray`` writes them), as plain broadcast arithmetic:

* ``Chain``: poses of the bodies a joint moves, by rotation matrices (hinge and slide joints);
  everything welded to the world is a constant taken from C MuJoCo.
* ``Rays``: ray casting from one origin against a static list of geoms (plane, sphere, capsule,
  ellipsoid, box), the distances and geom ids that ``mjx.ray`` returns for that list.

``tests/test_world.py`` checks both against ``mjx.kinematics``/``mjx.camlight``/``mjx.ray`` and C MuJoCo.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

MINVAL = mujoco.mjMINVAL
# mjx.ray's order of geom types: ties between equal distances go to the first in this order
RAY_TYPES = (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
             mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX)


# Vectors are tuples of 3 scalars, matrices tuples of 3 rows; a scalar is a Python float (a constant,
# folded while tracing; exact zeros and ones are skipped) or a traced array (batched by vmap).


def _zero(a) -> bool:
    return isinstance(a, float) and a == 0.0


def _mul(a, b):
    if _zero(a) or _zero(b):
        return 0.0
    if isinstance(a, float) and a == 1.0:
        return b
    if isinstance(b, float) and b == 1.0:
        return a
    return a * b


def _add(*terms):
    out = 0.0
    for t in terms:
        out = t if _zero(out) else out if _zero(t) else out + t
    return out


def _mv(R, v):
    """R v."""
    return tuple(_add(*(_mul(R[i][k], v[k]) for k in range(3))) for i in range(3))


def _mtv(R, v):
    """Rᵀ v."""
    return tuple(_add(*(_mul(R[k][i], v[k]) for k in range(3))) for i in range(3))


def _mm(A, B):
    return tuple(tuple(_add(*(_mul(A[i][k], B[k][j]) for k in range(3))) for j in range(3)) for i in range(3))


def _const(a):
    """Nested Python floats of a numpy array (exact: float64 constants, rounded to the traced dtype when used)."""
    return tuple(_const(x) for x in a) if np.ndim(a) else float(a)


def quat_mat(quat: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return out.reshape(3, 3)


class Chain:
    """Poses of selected bodies as functions of the controlled joints (``mj_kinematics``, reduced).

    Bodies welded to the world are constants from C MuJoCo; the others are composed from their
    parents by rotation matrices (``R · Rodrigues(axis, angle)`` for a hinge, as MuJoCo's
    ``quat · axis_angle`` does).

    Args:
      model:  compiled C model
      qpos:   full qpos; its entries beyond the controlled ones are used as they are   (model.nq,)
      nq:     controlled joints: ``qpos[:nq]`` comes from ``q``
      bodies: ids of the bodies whose poses are wanted
    """

    def __init__(self, model: mujoco.MjModel, qpos: np.ndarray, nq: int, bodies):
        d = mujoco.MjData(model)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(model, d)
        self.static = {int(b) for b in range(model.nbody) if model.body_weldid[b] == 0}
        self.const = {b: (_const(d.xpos[b]), _const(d.xmat[b].reshape(3, 3))) for b in self.static}
        need = set()
        for b in bodies:
            b = int(b)
            while b not in self.static and b not in need:
                need.add(b)
                b = int(model.body_parentid[b])
        self.moving = sorted(need)  # MuJoCo orders bodies so that parents come first
        self.steps = {}
        for b in self.moving:
            joints = []
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                typ, adr = int(model.jnt_type[j]), int(model.jnt_qposadr[j])
                if typ not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                    raise ValueError(f"the world's kinematics handles hinge and slide joints; joint {j} has type {typ}")
                axis = np.asarray(model.jnt_axis[j], np.float64)
                K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
                joints.append((typ, adr, float(model.qpos0[adr]), float(qpos[adr]), _const(model.jnt_pos[j]),
                               _const(axis), _const(K), _const(K @ K)))
            self.steps[b] = (int(model.body_parentid[b]), _const(model.body_pos[b]), _const(quat_mat(model.body_quat[b])), joints)
        self.nq = nq

    def __call__(self, q: jax.Array) -> dict:
        """Body id -> (xpos, xmat) for every static body and the moving ones wanted; q (nq,)."""
        poses = dict(self.const)
        for b in self.moving:
            parent, pos, mat, joints = self.steps[b]
            xp, Rp = poses[parent]
            x, R = tuple(_add(a, c) for a, c in zip(xp, _mv(Rp, pos))), _mm(Rp, mat)
            for typ, adr, qpos0, fixed, jpos, axis, K, K2 in joints:
                angle = q[adr] - qpos0 if adr < self.nq else fixed - qpos0
                if typ == mujoco.mjtJoint.mjJNT_HINGE:
                    anchor = tuple(_add(a, c) for a, c in zip(x, _mv(R, jpos)))
                    s, c1 = jnp.sin(angle), 1 - jnp.cos(angle)
                    RK, RK2 = _mm(R, K), _mm(R, K2)
                    R = tuple(tuple(_add(R[i][j], _mul(s, RK[i][j]), _mul(c1, RK2[i][j])) for j in range(3)) for i in range(3))
                    x = tuple(_add(a, -c) if not _zero(c) else a for a, c in zip(anchor, _mv(R, jpos)))
                else:
                    x = tuple(_add(a, _mul(c, angle)) for a, c in zip(x, _mv(R, axis)))
            poses[b] = (x, R)
        return poses

    @staticmethod
    def frame(poses: dict, body: int, pos, mat) -> tuple:
        """World pose of a frame fixed to ``body`` at ``pos``, ``mat`` (body frame): (xpos, xmat)."""
        x, R = poses[int(body)]
        return tuple(_add(a, c) for a, c in zip(x, _mv(R, _const(pos)))), _mm(R, _const(mat))


def _safe_div(num, den):
    return num / (den + MINVAL * (den == 0))


def _quad(a, b, c):
    """Both roots of a x² + 2 b x + c = 0, inf where none or negative (mjx ``_ray_quad``)."""
    det = b * b - a * c
    det_2 = jnp.sqrt(jnp.maximum(det, 0))
    x0, x1 = _safe_div(-b - det_2, a), _safe_div(-b + det_2, a)
    x0 = jnp.where((det < MINVAL) | (x0 < 0), jnp.inf, x0)
    x1 = jnp.where((det < MINVAL) | (x1 < 0), jnp.inf, x1)
    return x0, x1


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _plane(size, pnt, vec):
    x = -_safe_div(pnt[2], vec[2])
    valid = (vec[2] <= -MINVAL) & (x >= 0)
    for i in (0, 1):
        valid &= (size[i] <= 0) | (jnp.abs(pnt[i] + x * vec[i]) <= size[i])
    return jnp.where(valid, x, jnp.inf)


def _sphere(size, pnt, vec):
    x0, x1 = _quad(_dot(vec, vec), _dot(vec, pnt), _dot(pnt, pnt) - size[0] * size[0])
    return jnp.where(jnp.isinf(x0), x1, x0)


def _capsule(size, pnt, vec):
    a = vec[0] * vec[0] + vec[1] * vec[1]
    b = vec[0] * pnt[0] + vec[1] * pnt[1]
    c = pnt[0] * pnt[0] + pnt[1] * pnt[1] - size[0] * size[0]
    x0, x1 = _quad(a, b, c)
    x = jnp.where(jnp.isinf(x0), x1, x0)
    x = jnp.where(jnp.abs(pnt[2] + x * vec[2]) <= size[1], x, jnp.inf)
    vv = _dot(vec, vec)
    for sign in (1.0, -1.0):  # top cap (upper half sphere), bottom cap (lower half)
        dif = (pnt[0], pnt[1], pnt[2] - sign * size[1])
        x0, x1 = _quad(vv, _dot(vec, dif), _dot(dif, dif) - size[0] * size[0])
        for xi in (x0, x1):
            z = pnt[2] + xi * vec[2]
            on_cap = z >= size[1] if sign > 0 else z <= -size[1]
            x = jnp.where(on_cap & (xi < x), xi, x)
    return x


def _ellipsoid(size, pnt, vec):
    s = [_safe_div(1, size[i] * size[i]) for i in range(3)]
    a = sum(s[i] * vec[i] * vec[i] for i in range(3))
    b = sum(s[i] * vec[i] * pnt[i] for i in range(3))
    c = sum(s[i] * pnt[i] * pnt[i] for i in range(3)) - 1
    x0, x1 = _quad(a, b, c)
    return jnp.where(jnp.isinf(x0), x1, x0)


def _box(size, pnt, vec):
    best = None
    for i, (j, k) in enumerate(((1, 2), (0, 2), (0, 1))):
        for x in (_safe_div(size[i] - pnt[i], vec[i]), -_safe_div(size[i] + pnt[i], vec[i])):
            valid = (jnp.abs(pnt[j] + x * vec[j]) <= size[j]) & (jnp.abs(pnt[k] + x * vec[k]) <= size[k]) & (x >= 0)
            x = jnp.where(valid, x, jnp.inf)
            best = x if best is None else jnp.minimum(best, x)
    return best


_INTERSECT = {mujoco.mjtGeom.mjGEOM_PLANE: _plane, mujoco.mjtGeom.mjGEOM_SPHERE: _sphere,
              mujoco.mjtGeom.mjGEOM_CAPSULE: _capsule, mujoco.mjtGeom.mjGEOM_ELLIPSOID: _ellipsoid,
              mujoco.mjtGeom.mjGEOM_BOX: _box}


def ray_geoms(model: mujoco.MjModel, geomgroup) -> np.ndarray:
    """The geoms ``mjx.ray(m, d, ..., geomgroup)`` tests (flg_static, no body excluded), in its order.

    Raises ValueError for a geom of a type ``Rays`` does not intersect (mesh); cylinders and height
    fields are skipped, as ``mjx.ray`` skips them.
    """
    group = np.asarray(geomgroup, bool)
    keep = group[np.clip(model.geom_group, 0, mujoco.mjNGROUP - 1)] if len(group) else np.ones(model.ngeom, bool)
    mat = model.geom_matid
    keep &= (mat != -1) | (model.geom_rgba[:, 3] != 0)
    keep &= (mat == -1) | (model.mat_rgba[np.maximum(mat, 0), 3] != 0)
    if np.any(keep & (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)):
        raise ValueError("the world's rays do not intersect meshes: use boxes and capsules in the ray groups")
    return np.concatenate([np.flatnonzero(keep & (model.geom_type == t)) for t in RAY_TYPES]).astype(np.int64)


class Rays:
    """Rays from one origin to n points against a static list of geoms (``mjx.ray`` for that list).

    The geoms' types are static; their sizes and poses are arguments, so scenes that differ only in
    where their geoms are and how big share one compiled program.

    Args:
      model: compiled C model
      geoms: geom ids in ``mjx.ray``'s order (``ray_geoms``): ties go to the first
    """

    def __init__(self, model: mujoco.MjModel, geoms):
        self.geoms = np.asarray(geoms, np.int64)
        self.items = [(int(g), _INTERSECT[int(model.geom_type[g])]) for g in self.geoms]

    def __call__(self, origin, points, frames, sizes):
        """Distance along ``points − origin`` (1 = at the point; −1 no hit) and geom id hit (−1): (n,), (n,).

        Args:
          origin: ray origin, 3 scalars
          points: ray ends, 3 arrays (x, y, z) of shape (n,)
          frames: world pose (xpos, xmat) of each geom of ``self.geoms``
          sizes:  ``geom_size`` of each geom of ``self.geoms``, 3 scalars each
        """
        vec = tuple(p - o for p, o in zip(points, origin))
        best = jnp.full_like(points[0], jnp.inf)
        gid = jnp.full(points[0].shape, -1, jnp.int32)
        for (g, fn), (x, R), size in zip(self.items, frames, sizes):
            pnt = _mtv(R, tuple(_add(o, -c) if not _zero(c) else o for o, c in zip(origin, x)))
            d = fn(size, pnt, _mtv(R, vec))
            closer = d < best  # strict: the first of equal distances wins, as argmin does
            best, gid = jnp.where(closer, d, best), jnp.where(closer, g, gid)
        hit = jnp.isfinite(best)
        return jnp.where(hit, best, -1.0), jnp.where(hit, gid, -1)


__all__ = ["Chain", "RAY_TYPES", "Rays", "mjx", "quat_mat", "ray_geoms"]
