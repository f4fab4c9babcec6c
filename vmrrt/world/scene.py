"""Scene loading: an MJCF file checked against the vmrrt conventions (DESIGN.md, "Scene files").

A scene holds the compiled C ``MjModel`` (for the world and for grading) and the model-free
``Spec`` (for the planning side). ``load_scene`` fails with a ``SceneError`` that names the
missing or wrong element.
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import numpy as np

from vmrrt.types import Spec

CAMERA = "eye"
TARGET_BODY, TARGET_SITE = "target", "target_{}"
OBSTACLE_BODY, OBSTACLE_SITE = "obstacle", "obstacle_{}"
KEYFRAMES = ("start", "goal")
MIN_TARGET_POINTS = 3


class SceneError(ValueError):
    """A scene file that breaks a vmrrt convention; the message names the element."""


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene. Only ``spec`` may be handed to the planning side.

    Attributes:
      path:          the MJCF file
      model:         compiled C model (world and grading side only)
      spec:          model-free facts: joint limits, image size, point counts
      start_q:       joint angles of keyframe ``start``                          (nq,)
      goal_q:        joint angles of keyframe ``goal``                           (nq,)
      site_ids:      MuJoCo site ids of target then obstacle points              (npts,)
      camera_id:     id of camera ``eye``
      obstacle_body: body id of ``obstacle`` (-1 when the scene has none)
      qpos_default:  full qpos used for the uncontrolled joints               (model.nq,)
    """

    path: str
    model: mujoco.MjModel
    spec: Spec
    start_q: np.ndarray
    goal_q: np.ndarray
    site_ids: np.ndarray
    camera_id: int
    obstacle_body: int
    qpos_default: np.ndarray

    @property
    def name(self) -> str:
        return os.path.splitext(os.path.basename(self.path))[0]

    @property
    def fovy(self) -> float:
        """Vertical field of view in degrees (world side only)."""
        return float(self.model.cam_fovy[self.camera_id])


def _compile(path: str) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    if not os.path.exists(path):
        raise SceneError(f"scene file {path!r} does not exist")
    if os.path.isdir(path):
        raise SceneError(f"scene path {path!r} is a directory, not an MJCF file")
    try:
        spec = mujoco.MjSpec.from_file(path)
        model = spec.compile()
    except Exception as e:  # mujoco raises ValueError with its parser's message
        raise SceneError(f"{path!r} is not a valid MJCF scene: {e}") from None
    return spec, model


def _points(model: mujoco.MjModel, fmt: str, body: str, path: str) -> list[int]:
    """Site ids of ``fmt.format(0)``, ``fmt.format(1)``, ...; every site named with the prefix must carry an
    integer suffix, the suffixes must be 0 ... n-1 without a gap, and each site must belong to ``body``."""
    prefix = fmt.format("")
    named = {}
    for sid in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, sid) or ""
        if not name.startswith(prefix):
            continue
        suffix = name[len(prefix):]
        if not suffix.isdigit() or (len(suffix) > 1 and suffix[0] == "0"):
            raise SceneError(f"{path!r}: site {name!r} must be named {prefix}<i> with an integer i in 0..n-1")
        named[int(suffix)] = sid
    missing = sorted(set(range(len(named))) - set(named))
    if missing:
        raise SceneError(f"{path!r}: sites {sorted(fmt.format(i) for i in named)} leave out "
                         f"{[fmt.format(i) for i in missing]}: number them 0..{len(named) - 1} without a gap")
    ids = [named[i] for i in range(len(named))]
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    for i, sid in enumerate(ids):
        if bid < 0 or model.site_bodyid[sid] != bid:
            raise SceneError(f"{path!r}: site {fmt.format(i)!r} must belong to body {body!r}")
    return ids


def _controlled_joints(model: mujoco.MjModel, camera_id: int, path: str) -> int:
    """Number of joints that move the camera; they must be the first hinge joints in qpos."""
    chain, body = [], int(model.cam_bodyid[camera_id])
    while body > 0:
        start, n = model.body_jntadr[body], model.body_jntnum[body]
        chain.extend(range(start, start + n))
        body = int(model.body_parentid[body])
    chain = sorted(chain)
    if not chain:
        raise SceneError(f"{path!r}: camera {CAMERA!r} is on a body that no joint moves")
    if chain != list(range(len(chain))):
        raise SceneError(f"{path!r}: the joints that move camera {CAMERA!r} must be the first joints, got {chain}")
    for j in chain:
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise SceneError(f"{path!r}: joint {name!r} moves the camera but is not a hinge joint")
        if not model.jnt_limited[j]:
            raise SceneError(f"{path!r}: joint {name!r} is not limited: give it limited=\"true\" and a range")
    return len(chain)


def load_scene(path: str | os.PathLike) -> Scene:
    """Load and check an MJCF scene.

    Args:
      path: an MJCF file following DESIGN.md's scene conventions.

    Returns:
      the ``Scene``; ``scene.spec`` is the model-free part.

    Raises:
      SceneError: the file is missing or not MJCF, or breaks a convention (no camera ``eye``,
        missing target/obstacle sites, missing keyframes, unlimited joints, a cylinder geom,
        degrees instead of radians, no camera resolution, a keyframe out of the joint limits).
    """
    path = os.fspath(path)
    mjspec, model = _compile(path)
    if mjspec.compiler.degree:
        raise SceneError(f"{path!r}: angles are in degrees; use <compiler angle=\"radian\"/>")
    cylinders = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
                 for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER]
    if cylinders:
        raise SceneError(f"{path!r}: cylinder geoms {cylinders} are not allowed (mjx.ray cannot hit them); use capsules or boxes")
    if model.nmat == 0:
        raise SceneError(f"{path!r}: the scene needs at least one material (mjx.ray requires one)")
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
    if cam < 0:
        raise SceneError(f"{path!r}: no camera named {CAMERA!r}")
    width, height = (int(v) for v in model.cam_resolution[cam])
    if width < 2 or height < 2:
        raise SceneError(f"{path!r}: camera {CAMERA!r} has resolution {width}x{height}; set resolution=\"W H\"")
    nq = _controlled_joints(model, cam, path)
    target = _points(model, TARGET_SITE, TARGET_BODY, path)
    if len(target) < MIN_TARGET_POINTS:
        raise SceneError(f"{path!r}: needs sites {TARGET_SITE.format(0)!r}..{TARGET_SITE.format(MIN_TARGET_POINTS - 1)!r} "
                         f"on body {TARGET_BODY!r}, found {len(target)} target sites")
    obstacle = _points(model, OBSTACLE_SITE, OBSTACLE_BODY, path)
    obstacle_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBSTACLE_BODY)
    if obstacle_body >= 0 and len(obstacle) < 3:
        raise SceneError(f"{path!r}: body {OBSTACLE_BODY!r} needs at least 3 corner sites "
                         f"{OBSTACLE_SITE.format(0)!r}.., found {len(obstacle)}")
    low, high = model.jnt_range[:nq, 0].copy(), model.jnt_range[:nq, 1].copy()
    keys = {}
    for name in KEYFRAMES:
        k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, name)
        if k < 0:
            raise SceneError(f"{path!r}: no keyframe named {name!r} (<keyframe><key name=\"{name}\" qpos=\"...\"/>)")
        q = model.key_qpos[k, :nq].copy()
        if np.any(q < low) or np.any(q > high):
            raise SceneError(f"{path!r}: keyframe {name!r} qpos {q.round(4).tolist()} is outside the joint limits")
        keys[name] = q
    spec = Spec(q_low=tuple(map(float, low)), q_high=tuple(map(float, high)), image_size=(width, height),
                ntarget=len(target), nobstacle=len(obstacle))
    return Scene(path=path, model=model, spec=spec, start_q=keys["start"], goal_q=keys["goal"],
                 site_ids=np.asarray(target + obstacle, np.int32), camera_id=cam,
                 obstacle_body=int(obstacle_body), qpos_default=model.qpos0.copy())
