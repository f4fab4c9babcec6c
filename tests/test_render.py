"""The projection against MuJoCo's own offscreen renderer (segmentation of small marker spheres)."""

import mujoco
import numpy as np
import pytest

from vmrrt.world.truth import Truth

MARKER_GROUP, RADIUS = 5, 0.003
CENTROID_TOL_PX = 1.0   # sphere silhouettes are ~3-6 px wide; perspective shifts their centroid < 0.1 px


def _marker_model(scene):
    """The scene plus a tiny sphere at every feature site, alone in geom group 5."""
    spec = mujoco.MjSpec.from_file(scene.path)
    names = []
    for sid in scene.site_ids:
        site = scene.model.site(int(sid))
        body = spec.body(scene.model.body(int(site.bodyid[0])).name)
        g = body.add_geom(name=f"probe_{site.name}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[RADIUS, 0, 0],
                          pos=site.pos, group=MARKER_GROUP, contype=0, conaffinity=0)
        names.append(g.name)
    model = spec.compile()
    return model, [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]


@pytest.mark.parametrize("which", ["start_q", "goal_q"])
def test_projection_matches_rendered_marker_centroids(flagship, which):
    q = getattr(flagship, which)
    model, geoms = _marker_model(flagship)
    data = mujoco.MjData(model)
    data.qpos[: len(q)] = q
    mujoco.mj_forward(model, data)
    width, height = flagship.spec.image_size
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[MARKER_GROUP] = 1
    option.sitegroup[:] = 0          # sites are drawn as spheres too: hide them
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="eye", scene_option=option)
        seg = renderer.render()[..., 0]
    uv = Truth(flagship).features(q)
    checked = 0
    for g, p in zip(geoms, uv):
        rows, cols = np.nonzero(seg == g)
        inside = np.all((p >= 3) & (p <= np.array([width, height]) - 3))
        if not inside:
            continue
        assert len(rows) >= 3, f"marker at {p} not rendered"
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
        assert np.linalg.norm(centroid - p) <= CENTROID_TOL_PX, (centroid, p)
        checked += 1
    assert checked >= flagship.spec.ntarget + 4
