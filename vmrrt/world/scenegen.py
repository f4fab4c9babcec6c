"""Seeded scene variants that keep the flagship property, and the property's check.

The flagship property (issue "Foundation"): at both keyframes all target points are in view
and unoccluded; noise-free direct servoing from start to the goal image with the true
Jacobian has a target point truly occluded by the obstacle on >= 10 % of its steps; and a
path exists whose true occlusion margin stays >= 10 px (``FlagshipReport.clear_path``).

World side only: kinematics, rays and contacts come from the C-MuJoCo reference (``vmrrt.world.truth``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import mujoco
import numpy as np
from scipy.optimize import least_squares

from vmrrt.world.scene import Scene, load_scene
from vmrrt.world.truth import Truth

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "scenes")
TARGET_POINTS = ((0.08, 0.06), (-0.09, 0.07), (-0.07, -0.06), (0.06, -0.08))  # (y, z) on the face, not symmetric
MIN_OCCLUDED_FRACTION, MIN_PATH_MARGIN_PX = 0.10, 10.0


@dataclasses.dataclass(frozen=True)
class Layout:
    """Geometry of a variant (metres, radians).

    The keyframes swing J1 by +-``swing`` (and J3 against it) about a middle pose whose camera
    sits ``camera`` = (distance before, height above) the target, looking at it. The camera
    moves sideways; the near obstacle moves across the image faster than the far target.
    """

    target_pos: tuple[float, float, float] = (1.55, 0.0, 0.62)
    target_yaw: float = 0.0
    obstacle_along: float = 0.32  # obstacle centre on the middle camera's line of sight to the target (fraction)
    obstacle_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    obstacle_half: tuple[float, float, float] = (0.01125, 0.0225, 0.0225)
    camera: tuple[float, float] = (0.95, 0.25)
    swing: float = 0.4
    counter: float = 0.75         # J3 turns by -counter * swing against J1


@dataclasses.dataclass(frozen=True)
class FlagshipReport:
    """Result of ``check_flagship``; ``ok`` when every part of the property holds."""

    keyframes_clear: bool
    occluded_fraction: float
    direct_steps: int
    clear_path: np.ndarray        # joint waypoints of a path with margin >= 10 px (K, nq), or empty
    clear_path_margin_px: float

    @property
    def ok(self) -> bool:
        return (self.keyframes_clear and self.occluded_fraction >= MIN_OCCLUDED_FRACTION
                and self.clear_path_margin_px >= MIN_PATH_MARGIN_PX)


class NotConverged(RuntimeError):
    """The true-Jacobian direct servo stalled before the goal image (a local minimum)."""


def direct_servo(c: Truth, q0, s_star, gain=0.1, tol_px=0.5, max_steps=400) -> np.ndarray:
    """Noise-free UVS with the true Jacobian, q <- q - gain J_s^+ (s - s*): joint path (T, nq)."""
    lo, hi = c.scene.spec.limits
    nt, path, q = c.scene.spec.ntarget, [np.asarray(q0, float)], np.asarray(q0, float)
    for _ in range(max_steps):
        e = c.features(q)[:nt].ravel() - s_star
        if np.max(np.abs(e)) <= tol_px:
            return np.array(path)
        J = c.jacobian(q)[: 2 * nt]
        q = np.clip(q - gain * np.linalg.pinv(J) @ e, lo, hi)
        path.append(q)
    raise NotConverged(f"direct servo did not reach the goal image within {max_steps} steps "
                       f"(error {np.max(np.abs(e)):.2f} px)")


def _look_at(c: Truth, cam_pos, look, q0, row=None) -> np.ndarray:
    """Joint angles that put the camera near ``cam_pos``, ``look`` at image row ``row`` (default the
    centre) of the middle column, and image up = world up."""
    lo, hi = c.scene.spec.limits
    centre = c.size / 2 if row is None else np.array([c.size[0] / 2, row])

    def residual(q):
        _, pos, rot = c.kinematics(q)
        uv = c.project(look, pos, rot, mask_behind=False)[0]
        return np.concatenate([2 * (pos - cam_pos), 5 * (uv - centre) / c.f, [0.5 * (1 - rot[2, 1])]])

    return least_squares(residual, q0, bounds=(lo, hi)).x


def _clear_over(c: Truth, a, b, n=40) -> float:
    """Smallest true occlusion margin along the joint-space segment a-b, -inf if any FOV/contact violation."""
    worst = np.inf
    for t in np.linspace(0, 1, n):
        q = (1 - t) * a + t * b
        occ, fov = c.margins(q)
        if fov < 0 or c.contact(q):
            return -np.inf
        worst = min(worst, occ)
    return worst


def check_flagship(scene: Scene, lifts=(0.1, 0.15, 0.2, 0.25, -0.1, -0.15, -0.2)) -> FlagshipReport:
    """Check the flagship property with C MuJoCo ground truth (float64)."""
    c = Truth(scene)
    nt = scene.spec.ntarget
    clear = True
    for q in (scene.start_q, scene.goal_q):
        occ, fov = c.margins(q)
        clear &= bool(fov > 0 and occ > 0 and not c.hidden_by_obstacle(q)[:nt].any() and not c.contact(q))
    s_star = c.features(scene.goal_q)[:nt].ravel()
    try:
        path = direct_servo(c, scene.start_q, s_star)
    except NotConverged:
        return FlagshipReport(clear, 0.0, -1, np.zeros((0, scene.spec.nq)), -np.inf)
    occluded = np.mean([c.hidden_by_obstacle(q)[:nt].any() for q in path])
    best, best_margin = np.zeros((0, scene.spec.nq)), -np.inf
    look = scene.model.body_pos[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "target")]
    for lift in lifts:  # rise (or sink) at the start, swing across, come back at the goal
        ends = []
        for q in (scene.start_q, scene.goal_q):
            _, pos, _ = c.kinematics(q)
            ends.append(_look_at(c, pos + np.array([0.0, 0.0, lift]), look, q))
        waypoints = np.stack([scene.start_q, ends[0], ends[1], scene.goal_q])
        margin = min(_clear_over(c, a, b) for a, b in zip(waypoints[:-1], waypoints[1:]))
        if margin > best_margin:
            best, best_margin = waypoints, margin
        if margin >= MIN_PATH_MARGIN_PX:
            break
    return FlagshipReport(keyframes_clear=clear, occluded_fraction=float(occluded), direct_steps=len(path),
                          clear_path=best, clear_path_margin_px=float(best_margin))


def scene_xml(layout: Layout, obstacle_pos, start_q, goal_q, arm_file: str = "wam.xml") -> str:
    """MJCF text of a variant that includes the arm file."""
    tx, ty, tz = layout.target_pos
    ox, oy, oz = obstacle_pos
    hx, hy, hz = layout.obstacle_half
    quat = (np.cos(layout.target_yaw / 2), 0.0, 0.0, np.sin(layout.target_yaw / 2))
    sites = "\n".join(f'      <site name="target_{i}" pos="-0.005 {y} {z}"/>\n'
                      f'      <geom class="marker" pos="-0.005 {y} {z}" material="track_{i}"/>'
                      for i, (y, z) in enumerate(TARGET_POINTS))
    corners = [(sx * hx, sy * hy, sz * hz) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)]
    # the corners facing the camera (x = -half) carry a tracker marker: material track_<point index>
    csites = "\n".join(f'      <site name="obstacle_{i}" pos="{x:.5f} {y:.5f} {z:.5f}"/>'
                        + (f'\n      <geom class="marker" pos="{x:.5f} {y:.5f} {z:.5f}" size="0.003" material="track_{len(TARGET_POINTS) + i}"/>'
                           if x < 0 else "")
                        for i, (x, y, z) in enumerate(corners))
    fmt = lambda q: " ".join(f"{v:.6f}" for v in q)
    return f"""<mujoco model="wam_variant">
  <include file="{arm_file}"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="{tx:.5f} {ty:.5f} {tz:.5f}" quat="{' '.join(f'{v:.6f}' for v in quat)}">
      <geom name="target_plate" type="box" size="0.005 0.14 0.11" material="target_mat" class="env"/>
{sites}
    </body>
    <body name="obstacle" pos="{ox:.5f} {oy:.5f} {oz:.5f}">
      <geom name="obstacle_box" type="box" size="{hx:.5f} {hy:.5f} {hz:.5f}" material="obstacle_mat" class="env"/>
{csites}
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="{fmt(start_q)}"/>
    <key name="goal" qpos="{fmt(goal_q)}"/>
  </keyframe>
</mujoco>
"""


def build(layout: Layout, directory: str, name: str) -> tuple[Scene, FlagshipReport]:
    """Write a variant with keyframes solved from its camera poses; return it with its report."""
    os.makedirs(directory, exist_ok=True)
    arm = os.path.join(directory, "wam.xml")
    if not os.path.exists(arm):
        shutil.copy(os.path.join(SCENES, "wam.xml"), arm)
    path = os.path.join(directory, f"{name}.xml")
    q0 = np.array([0.0, 0.8, 0.0, 1.3])
    with open(path, "w") as fh:
        fh.write(scene_xml(layout, (10.0, 0.0, 0.0), q0, q0))
    c = Truth(load_scene(path))
    look = np.asarray(layout.target_pos)
    x, y, z = layout.target_pos
    distance, height = layout.camera
    mid = _look_at(c, np.array([x - distance, y, z + height]), look, q0)
    swing = layout.swing * np.array([1.0, 0.0, -layout.counter, 0.0])
    start, goal = mid + swing, mid - swing
    _, cam_mid, _ = c.kinematics(mid)
    obstacle = cam_mid + layout.obstacle_along * (look - cam_mid) + np.asarray(layout.obstacle_offset)
    with open(path, "w") as fh:
        fh.write(scene_xml(layout, obstacle, start, goal))
    scene = load_scene(path)
    return scene, check_flagship(scene)


def random_layout(rng: np.random.Generator) -> Layout:
    """A random layout around the flagship's defaults."""
    u = rng.uniform
    return Layout(target_pos=(1.55 + u(-0.05, 0.05), u(-0.05, 0.05), 0.62 + u(-0.04, 0.04)), target_yaw=u(-0.1, 0.1),
                  obstacle_along=u(0.26, 0.32), obstacle_offset=(0.0, u(-0.005, 0.005), u(-0.005, 0.005)),
                  obstacle_half=(u(0.009, 0.0135), u(0.019, 0.025), u(0.019, 0.026)),
                  camera=(u(0.92, 0.98), u(0.22, 0.28)), swing=u(0.37, 0.42), counter=u(0.68, 0.8))


def generate(seed: int, directory: str, attempts: int = 40) -> tuple[Scene, FlagshipReport]:
    """A seeded variant that keeps the flagship property (tries up to ``attempts`` layouts)."""
    rng = np.random.default_rng(seed)
    for attempt in range(attempts):
        scene, report = build(random_layout(rng), directory, f"variant_{seed}")
        if report.ok:
            return scene, report
    raise RuntimeError(f"no layout with the flagship property in {attempts} attempts for seed {seed}")
