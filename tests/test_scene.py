"""load_scene: each broken convention fails with a message naming the problem."""

import re

import pytest

from conftest import FLAGSHIP, SCENES
from vmrrt.world.scene import SceneError, load_scene


def _variant(tmp_path, edit, arm_edit=None):
    """Write the flagship scene (and its arm file) with edits into tmp_path."""
    arm = open(f"{SCENES}/wam.xml").read()
    (tmp_path / "wam.xml").write_text(arm_edit(arm) if arm_edit else arm)
    path = tmp_path / "scene.xml"
    path.write_text(edit(open(FLAGSHIP).read()))
    return path


def test_flagship_loads(flagship):
    spec = flagship.spec
    assert (spec.nq, spec.ntarget, spec.nobstacle, spec.image_size) == (4, 4, 8, (640, 480))
    assert spec.q_low == (-2.6, -2.0, -2.8, -0.9) and spec.q_high == (2.6, 2.0, 2.8, 3.1)


def test_missing_path():
    with pytest.raises(SceneError, match="does not exist"):
        load_scene("/no/such/scene.xml")


def test_not_mjcf(tmp_path):
    path = tmp_path / "notes.xml"
    path.write_text("this is not a robot")
    with pytest.raises(SceneError, match="not a valid MJCF"):
        load_scene(path)


def test_no_camera(tmp_path):
    path = _variant(tmp_path, lambda s: s, lambda a: a.replace('name="eye"', 'name="webcam"'))
    with pytest.raises(SceneError, match="no camera named 'eye'"):
        load_scene(path)


def test_missing_target_sites(tmp_path):
    path = _variant(tmp_path, lambda s: re.sub(r'<site name="target_[123]"[^>]*/>', "", s))
    with pytest.raises(SceneError, match="target_0.*target_2.*found 1 target sites"):
        load_scene(path)


@pytest.mark.parametrize("old, new", [('name="target_3"', 'name="target_x"'), ('name="obstacle_5"', 'name="obstacle_five"'),
                                      ('name="target_1"', 'name="target_01"')])
def test_site_with_a_mistyped_suffix_is_named(tmp_path, old, new):
    path = _variant(tmp_path, lambda s: s.replace(old, new))
    with pytest.raises(SceneError, match=f"site '{new[6:-1]}' must be named"):
        load_scene(path)


@pytest.mark.parametrize("site", ["target_2", "obstacle_3"])
def test_site_numbering_with_a_gap_is_named(tmp_path, site):
    path = _variant(tmp_path, lambda s: re.sub(rf'<site name="{site}"[^>]*/>', "", s))
    with pytest.raises(SceneError, match=f"leave out \\['{site}'\\]"):
        load_scene(path)


def test_missing_keyframe(tmp_path):
    path = _variant(tmp_path, lambda s: re.sub(r'<key name="goal"[^>]*/>', "", s))
    with pytest.raises(SceneError, match="no keyframe named 'goal'"):
        load_scene(path)


def test_unlimited_joint(tmp_path):
    path = _variant(tmp_path, lambda s: s, lambda a: a.replace('range="-2.0 2.0" limited="true"', 'limited="false"'))
    with pytest.raises(SceneError, match="joint 'j2' is not limited"):
        load_scene(path)


def test_cylinder_geom(tmp_path):
    path = _variant(tmp_path, lambda s: s.replace('name="obstacle_box" type="box"', 'name="obstacle_box" type="cylinder"'))
    with pytest.raises(SceneError, match=r"cylinder geoms \['obstacle_box'\]"):
        load_scene(path)


def test_degrees(tmp_path):
    path = _variant(tmp_path, lambda s: s, lambda a: a.replace('angle="radian"', 'angle="degree"'))
    with pytest.raises(SceneError, match="degrees"):
        load_scene(path)


def test_keyframe_outside_limits(tmp_path):
    path = _variant(tmp_path, lambda s: re.sub(r'<key name="start" qpos="[^"]*"', '<key name="start" qpos="0 0 0 3.5"', s))
    with pytest.raises(SceneError, match="keyframe 'start'.*outside the joint limits"):
        load_scene(path)


def test_directory_is_not_a_scene(tmp_path):
    with pytest.raises(SceneError, match="is a directory"):
        load_scene(tmp_path)
