"""Ground truth of target occlusion for grading image-space occlusion tests (world side).

Moved here from ``tests/test_validity.py`` so that experiments grade with the same rules:
``polygon_hidden_by_obstacle`` (any point of the target's feature polygon hidden: exact
ray-box slabs), ``target_hidden_by_obstacle`` (a target feature point hidden, C ``mj_ray``),
``target_in_view`` and ``sample_in_view`` (configurations near the start-goal region with the
whole target in view, half around occluded and half around clear seeds).
"""

from __future__ import annotations

import numpy as np

GRID = 16  # ray grid over the target's feature polygon: GRID * (GRID + 1) / 2 rays per fan triangle


def polygon_grid(p, n=GRID):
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


def polygon_hidden_by_obstacle(scene, q, n=GRID):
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
        d.qpos[:] = scene.qpos_default
        d.qpos[: len(qi)] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        cam = d.cam_xpos[scene.camera_id].copy()
        pts = polygon_grid(d.site_xpos[scene.site_ids[: scene.spec.ntarget]], n)
        for g in boxes:
            R, size = d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
            o, v = (cam - d.geom_xpos[g]) @ R, (pts - cam) @ R
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-size - o) / v, (size - o) / v
            t_in, t_out = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
            out[i] |= bool(np.any((t_out >= np.maximum(t_in, 0.0)) & (t_in < 1.0 - OCCLUSION_EPS)))
    return out


def target_hidden_by_obstacle(scene, q):
    """Per configuration and target point: hidden by the obstacle? The world's rule, cast by C
    ``mj_ray`` (hidden iff 0 <= dist < 1 - OCCLUSION_EPS, hit geom on the obstacle body). (B, nt)."""
    import mujoco
    from vmrrt.world.camera import OCCLUSION_EPS, RAY_GROUPS

    m, d = scene.model, mujoco.MjData(scene.model)
    groups, gid = np.array(RAY_GROUPS, np.uint8), np.zeros(1, np.int32)
    out = np.zeros((len(q), scene.spec.ntarget), bool)
    for i, qi in enumerate(np.asarray(q, np.float64)):
        d.qpos[:] = scene.qpos_default
        d.qpos[: len(qi)] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        cam = d.cam_xpos[scene.camera_id].copy()
        for k, site in enumerate(scene.site_ids[: scene.spec.ntarget]):
            dist = mujoco.mj_ray(m, d, cam, d.site_xpos[site] - cam, groups, 1, -1, gid)
            out[i, k] = 0 <= dist < 1 - OCCLUSION_EPS and m.geom_bodyid[gid[0]] == scene.obstacle_body
    return out


def target_in_view(spec, f):
    w, h = spec.image_size
    p = np.asarray(f).reshape(len(f), spec.npts, 2)[:, : spec.ntarget]
    return np.all(np.isfinite(p).all(-1) & (p[..., 0] >= 0) & (p[..., 0] <= w) & (p[..., 1] >= 0) & (p[..., 1] <= h), 1)


def sample_in_view(scene, world, rng, n, batch):
    """n configurations with every target point in view: broad proposals (around the start-goal
    line and uniform in the limits), then perturbations around half occluded, half clear seeds.
    Every world call has ``batch`` rows, so each world function compiles once."""
    spec = scene.spec
    lo, hi = spec.limits
    t = rng.uniform(-0.3, 1.3, (batch // 2, 1))
    line = scene.start_q + t * (scene.goal_q - scene.start_q) + rng.normal(0, 0.3, (batch // 2, spec.nq))
    q1 = np.clip(np.concatenate([line, rng.uniform(lo, hi, (batch - len(line), spec.nq))]), lo, hi).astype(np.float32)
    q1 = q1[target_in_view(spec, world.features(q1))]
    assert len(q1) > 10, f"{scene.name}: the target is almost never in view; the sampler needs a look"
    occluded = polygon_hidden_by_obstacle(scene, q1, n=6)
    groups = [np.flatnonzero(occluded), np.flatnonzero(~occluded)]
    seeds = np.concatenate([rng.choice(g, batch // 2) for g in groups if len(g)])
    q2 = np.clip(q1[seeds] + rng.normal(0, 0.08, (len(seeds), spec.nq)), lo, hi)
    q2 = np.concatenate([q2, np.repeat(q2[:1], batch - len(q2), 0)]).astype(np.float32)
    q2 = q2[target_in_view(spec, world.features(q2))]
    q = np.concatenate([q2, q1])
    return q[rng.permutation(len(q))[:n]]


__all__ = ["GRID", "polygon_grid", "polygon_hidden_by_obstacle", "target_hidden_by_obstacle", "target_in_view", "sample_in_view"]
