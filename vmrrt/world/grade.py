"""Ground-truth grading of servo rollouts: what really happened, from the true joint trajectory.

World side only: noise-free features, ray-cast occlusion and C MuJoCo contacts of every
configuration the robot passed through (``World.features``, ``World.occlusion``,
``World.contacts``). The controller never sees any of it.

A rollout succeeds when, at the end, the largest per-point true error against the true
goal features is at most ``SUCCESS_PX``, and on the way no target point was ever truly
occluded or out of view, no joint limit was crossed and the arm touched nothing.
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.geometry import border_distance, signed_distance
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.model_free.servo import Stop

SUCCESS_PX = 2.0  # largest per-point true final error of a success, px
CHUNK = 4096  # configurations per ground-truth call: one compilation per world, whatever B and T
BEHIND_PX = -1.0e4  # FOV margin of a configuration with a target point behind the camera


class Outcome(enum.IntEnum):
    """Outcome of one rollout; failures name the first thing that went wrong.

    SUCCESS:     within ``SUCCESS_PX`` of the true goal features at the end, no event on the way.
    OCCLUSION:   a target point was truly hidden (ray cast) at some step.
    FOV:         a target point was truly outside the image (or behind the camera) at some step.
    LOST:        the controller stopped with too few trusted target points (``Stop.LOST``).
    JOINT_LIMIT: a joint crossed its limit.
    CONTACT:     the arm touched the environment.
    TIMEOUT:     no event, but not within ``SUCCESS_PX`` when the horizon ended.
    INACCURATE:  the controller declared the goal reached, but the true error exceeds ``SUCCESS_PX``.

    Events (OCCLUSION, FOV, JOINT_LIMIT, CONTACT) take precedence over LOST, TIMEOUT and
    INACCURATE; among events the earliest wins, ties in the order CONTACT, JOINT_LIMIT,
    OCCLUSION, FOV.
    """

    SUCCESS = 0
    OCCLUSION = 1
    FOV = 2
    LOST = 3
    JOINT_LIMIT = 4
    CONTACT = 5
    TIMEOUT = 6
    INACCURATE = 7


@dataclasses.dataclass(frozen=True)
class Grades:
    """Ground truth of B rollouts (numpy arrays, leading axis B).

    Attributes:
      outcome:             ``Outcome`` code                                          (B,)
      success:             outcome is SUCCESS                                        (B,)
      final_error_px:      largest per-point true error against the true goal, px    (B,)
      steps:               motions made                                              (B,)
      image_path_px:       summed mean per-point motion of the true target features  (B,)
      joint_path_rad:      summed joint motion ‖Δq‖                                  (B,)
      min_occlusion_margin_px: smallest true image occlusion margin (hull distance); +inf without obstacle (B,)
      min_fov_margin_px:   smallest true FOV margin of the target points             (B,)
      first_occluded:      first step with a target point truly hidden, −1 if never  (B,)
      first_out_of_view:   first step with a target point truly out of view, −1      (B,)
      first_joint_limit:   first step beyond a joint limit, −1                       (B,)
      first_contact:       first step in contact, −1                                 (B,)
      s_true:              true target features at each step                         (B, T+1, ns)
      hidden:              target points truly hidden at each step                   (B, T+1, nt)
    """

    outcome: np.ndarray
    success: np.ndarray
    final_error_px: np.ndarray
    steps: np.ndarray
    image_path_px: np.ndarray
    joint_path_rad: np.ndarray
    min_occlusion_margin_px: np.ndarray
    min_fov_margin_px: np.ndarray
    first_occluded: np.ndarray
    first_out_of_view: np.ndarray
    first_joint_limit: np.ndarray
    first_contact: np.ndarray
    s_true: np.ndarray
    hidden: np.ndarray


_TRUTH: dict = {}


def _truth_fn(world):
    """True features (N, ny), hidden points (N, npts), occlusion margin (N,) of ``q`` (N, nq): one program per camera
    (every scene of one arm and camera; the scene's numbers are an argument)."""
    cam, params = world.camera, world.params
    if cam not in _TRUTH:
        _TRUTH[cam] = _make_truth_fn(cam)
    program = _TRUTH[cam]
    return lambda q: program(params, q)


def _make_truth_fn(cam):
    nt, nob = cam.spec.ntarget, cam.spec.nobstacle

    def margin(y):
        p = y.reshape(-1, 2)
        return signed_distance(p[:nt], p[nt:]) if nob else jnp.asarray(jnp.inf, y.dtype)

    def truth(params, q):
        TRACES["truth"] += 1
        y = cam._features(params, q)
        return y, cam._occlusion(params, q)[0], jax.vmap(margin)(y)

    return jax.jit(truth)


def _chunked(fn, q: np.ndarray) -> list[np.ndarray]:
    """``fn`` over ``q`` (N, nq) in fixed chunks of ``CHUNK`` rows (the last one padded); outputs concatenated."""
    n = len(q)
    outs = []
    for i in range(0, n, CHUNK):
        part = q[i:i + CHUNK]
        pad = np.concatenate([part, np.repeat(part[-1:], CHUNK - len(part), axis=0)])
        res = fn(jnp.asarray(pad))
        res = res if isinstance(res, tuple) else (res,)
        outs.append([np.asarray(r)[: len(part)] for r in res])
    return [np.concatenate(parts) for parts in zip(*outs)]


def target_in_view(y: np.ndarray, spec) -> np.ndarray:
    """Every target point in front of the camera and inside the image (border included): (B, ny) -> (B,)."""
    s = np.asarray(y)[:, : spec.ns].reshape(len(y), spec.ntarget, 2)
    with np.errstate(invalid="ignore"):
        return np.all(border_distance(s, spec.image_size) >= 0, axis=1)


def path_violations(world, q: np.ndarray, points_per_edge: int = 20) -> list[str]:
    """Ground-truth violations of a joint-space path, densely re-checked (empty: clean).

    Each edge is sampled at ``points_per_edge`` points (ends included): every target point in
    view (true features), none hidden by the obstacle in 3D (ray casts), joint limits, and no
    arm-environment contact (C MuJoCo).

    Args:
      world: the ``World`` of the scene
      q:     joint waypoints                                         (K, nq)

    Returns:
      the names of the violated constraints, of "FOV", "OCCLUSION", "JOINT_LIMIT", "CONTACT".
    """
    spec = world.spec
    q = np.asarray(q, np.float32)
    if q.ndim != 2 or q.shape[1] != spec.nq or len(q) < 1:
        raise ValueError(f"path_violations expects joint waypoints of shape (K >= 1, {spec.nq}), got {q.shape}")
    t = np.linspace(0.0, 1.0, points_per_edge, dtype=np.float32)
    pts = q if len(q) == 1 else np.concatenate([a + t[:, None] * (b - a) for a, b in zip(q[:-1], q[1:])])
    lo, hi = spec.limits
    out = []
    if not np.all(target_in_view(np.asarray(world.features(pts)), spec)):
        out.append("FOV")
    if np.any(np.asarray(world.occlusion(pts)[1])[:, : spec.ntarget]):
        out.append("OCCLUSION")
    if np.any(pts < lo) or np.any(pts > hi):
        out.append("JOINT_LIMIT")
    if np.any(world.contacts(pts)):
        out.append("CONTACT")
    return out


def _first(flags: np.ndarray) -> np.ndarray:
    """First True index along axis 1, −1 where none: (B, T) -> (B,)."""
    any_ = flags.any(axis=1)
    return np.where(any_, flags.argmax(axis=1), -1)


def grade(world, q: np.ndarray, stop: np.ndarray, steps: np.ndarray, goal_q=None) -> Grades:
    """Grades B rollouts from their true joint trajectories.

    Args:
      world:  the ``World`` the rollouts ran in
      q:      true joint angles per step, q[:, 0] the start              (B, T+1, nq)
      stop:   the controller's ``Stop`` codes                            (B,)
      steps:  motions made                                               (B,)
      goal_q: joint angles of the true goal (default the scene's ``goal`` keyframe) (nq,)

    Returns:
      ``Grades``.
    """
    q = np.asarray(q, np.float32)
    spec, scene = world.spec, world.scene
    if q.ndim != 3 or q.shape[2] != spec.nq:
        raise ValueError(f"grade expects a joint trajectory of shape (B, T+1, {spec.nq}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("the joint trajectory holds NaN or inf")
    B, T1, nq = q.shape
    nt, ns = spec.ntarget, spec.ns
    goal_q = scene.goal_q if goal_q is None else np.asarray(goal_q)
    s_goal = np.asarray(world.features(jnp.asarray(goal_q, jnp.float32)[None]))[0, :ns]
    if not np.all(np.isfinite(s_goal)):
        raise ValueError("the true goal features hold NaN: the target is behind the camera at the goal")

    flat = q.reshape(B * T1, nq)
    y, hidden, occ = _chunked(_truth_fn(world), flat)
    y = y.astype(np.float64)
    hidden = hidden[:, :nt].reshape(B, T1, nt)
    occ = occ.astype(np.float64).reshape(B, T1)
    s = y[:, :ns].reshape(B, T1, nt, 2)
    per = border_distance(s, spec.image_size)
    fov = np.where(np.isfinite(per), per, BEHIND_PX).min(axis=-1)  # (B, T1)
    lo, hi = spec.limits
    beyond = np.any((q < lo) | (q > hi), axis=-1)
    contact = world.contacts(q.reshape(B * T1, nq)).reshape(B, T1)

    final = np.linalg.norm(s[:, -1] - s_goal.reshape(nt, 2), axis=-1)
    final = np.where(np.isfinite(final), final, np.inf).max(axis=-1)
    ds = np.linalg.norm(np.diff(s, axis=1), axis=-1)
    image_path = np.where(np.isfinite(ds), ds, 0.0).mean(axis=-1).sum(axis=-1)
    joint_path = np.linalg.norm(np.diff(q.astype(np.float64), axis=1), axis=-1).sum(axis=-1)

    firsts = {Outcome.CONTACT: _first(contact), Outcome.JOINT_LIMIT: _first(beyond),
              Outcome.OCCLUSION: _first(hidden.any(-1)), Outcome.FOV: _first(fov < 0)}
    stop = np.asarray(stop)
    outcome = np.where(final <= SUCCESS_PX, Outcome.SUCCESS,
                       np.where(stop == Stop.LOST, Outcome.LOST,
                                np.where(stop == Stop.GOAL, Outcome.INACCURATE, Outcome.TIMEOUT)))
    best = np.full(B, np.iinfo(np.int64).max)
    for reason, first in firsts.items():  # priority order: earlier wins, ties keep the first listed
        earlier = (first >= 0) & (first < best)
        outcome = np.where(earlier, reason, outcome)
        best = np.where(earlier, first, best)
    outcome = outcome.astype(np.int32)
    return Grades(outcome=outcome, success=outcome == Outcome.SUCCESS, final_error_px=final,
                  steps=np.asarray(steps), image_path_px=image_path, joint_path_rad=joint_path,
                  min_occlusion_margin_px=occ.min(axis=1), min_fov_margin_px=fov.min(axis=1),
                  first_occluded=firsts[Outcome.OCCLUSION], first_out_of_view=firsts[Outcome.FOV],
                  first_joint_limit=firsts[Outcome.JOINT_LIMIT], first_contact=firsts[Outcome.CONTACT],
                  s_true=s.reshape(B, T1, ns).astype(np.float32), hidden=hidden)


__all__ = ["BEHIND_PX", "Grades", "Outcome", "SUCCESS_PX", "grade"]
