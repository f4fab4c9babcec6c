"""Free and occupied visual-motor space of a scene on a 2D slice of joint space, coloured by reason.

Two joints vary over a grid, the others stay at the start keyframe. Left: what the planner
decides from the camera's noise-free readings and the true Jacobian (``check_points``,
image-space occlusion with the safety margin). Right: ground truth from the world (a target
point hidden in 3D by the obstacle, a target point out of view, joint limits). Start and goal
keyframes are marked when they lie on the slice. Writes a PNG and a JSON summary.

    python experiments/free_space_slice.py                       # J1 x J2 of the flagship scene
    python experiments/free_space_slice.py --joints 0 3 --n 160
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from vmrrt.world.scene import load_scene  # noqa: E402
from vmrrt.types import Reason  # noqa: E402
from vmrrt.model_free.validity import UNDECIDED_PX, check_points  # noqa: E402
from vmrrt.world.camera import World  # noqa: E402
from vmrrt.world.grade import target_in_view  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Display classes (name, colour); a point with several reasons shows the first of PRIORITY.
CLASSES = (
    ("free", "#f4f4f4"),
    ("joint limit", "#444444"),
    ("field of view", "#7fb3d5"),
    ("occlusion", "#e67e22"),
    ("missing reading", "#c0392b"),
    ("occlusion undecidable (too few obstacle points)", "#f5cba7"),
    ("singular", "#8e44ad"),
)
PRIORITY = ("joint limit", "field of view", "occlusion", "missing reading",
            "occlusion undecidable (too few obstacle points)", "singular")


def classify(reasons: np.ndarray, undecidable: np.ndarray | None = None) -> np.ndarray:
    """Index into CLASSES for each reason bit set (0 = free).

    ``undecidable`` (bool per point, the occlusion margin is ``UNDECIDED_PX``) splits OCCLUSION
    into the decided hull test and the undecidable cases (too few obstacle points; no target
    point, which then shows as a missing reading, ahead in PRIORITY).
    """
    undecidable = np.zeros(reasons.shape, bool) if undecidable is None else undecidable
    occ = (reasons & Reason.OCCLUSION) != 0
    has = {
        "joint limit": (reasons & Reason.JOINT_LIMIT) != 0,
        "field of view": (reasons & Reason.FOV) != 0,
        "occlusion": occ & ~undecidable,
        "missing reading": (reasons & Reason.MISSING) != 0,
        "occlusion undecidable (too few obstacle points)": occ & undecidable,
        "singular": (reasons & Reason.SINGULAR) != 0,
    }
    names = [n for n, _ in CLASSES]
    out = np.zeros(reasons.shape, int)
    for name in reversed(PRIORITY):
        out = np.where(has[name], names.index(name), out)
    return out


def slice_q(start_q, joints, r0, r1, n):
    """Grid configurations (n * n, nq): joints vary over r0 x r1, the rest stay at start_q."""
    G0, G1 = np.meshgrid(np.linspace(*r0, n), np.linspace(*r1, n))
    q = np.tile(start_q, (G0.size, 1))
    q[:, joints[0]], q[:, joints[1]] = G0.ravel(), G1.ravel()
    return q.astype(np.float32)


def in_view_window(world, start_q, joints, lo, hi, n, pad=0.25):
    """Bounding box (r0, r1) of the slice where the whole target is in view, padded by a fraction."""
    spec = world.spec
    r0, r1 = (lo[joints[0]], hi[joints[0]]), (lo[joints[1]], hi[joints[1]])
    q = slice_q(start_q, joints, r0, r1, n)
    seen = target_in_view(np.asarray(world.features(q)), spec)
    if not seen.any():
        return r0, r1
    out = []
    for j, r in zip(joints, (r0, r1)):
        a, b = q[seen, j].min(), q[seen, j].max()
        step = (r[1] - r[0]) / (n - 1)
        m = pad * (b - a) + 2 * step
        out.append((max(r[0], a - m), min(r[1], b + m)))
    return tuple(out)


def ground_truth(world: World, q: np.ndarray, margin_rad: float) -> np.ndarray:
    """True reason bits: JOINT_LIMIT, FOV (a target point behind or outside the image), OCCLUSION (3D)."""
    spec = world.spec
    lo, hi = spec.limits
    inside = target_in_view(np.asarray(world.features(q)), spec)
    _, by_obstacle = world.occlusion(q)
    bits = np.where(np.min(np.minimum(q - lo, hi - q), 1) < margin_rad, int(Reason.JOINT_LIMIT), 0)
    bits |= np.where(~inside, int(Reason.FOV), 0)
    bits |= np.where(np.asarray(by_obstacle)[:, : spec.ntarget].any(1), int(Reason.OCCLUSION), 0)
    return bits


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    p.add_argument("--joints", type=int, nargs=2, default=(0, 1), help="the two joints that vary (0-based)")
    p.add_argument("--range0", type=float, nargs=2, default=None, help="range of the first joint (default: auto)")
    p.add_argument("--range1", type=float, nargs=2, default=None, help="range of the second joint (default: auto)")
    p.add_argument("--full", action="store_true", help="default ranges are the joint limits, not the in-view window")
    p.add_argument("--n", type=int, default=120, help="grid points per joint")
    p.add_argument("--margin-px", type=float, default=5.0)
    p.add_argument("--margin-rad", type=float, default=0.05)
    p.add_argument("--min-obstacle", type=int, default=3, help="fewest delivered obstacle points that decide occlusion")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(ROOT, "results", "free_space_slice.png"))
    a = p.parse_args(argv)

    scene = load_scene(a.scene)
    spec, world = scene.spec, World(scene)
    lo, hi = spec.limits
    j0, j1 = a.joints
    if a.full:
        auto = ((lo[j0], hi[j0]), (lo[j1], hi[j1]))
    else:  # a first pass over the limits finds where the target is in view
        auto = in_view_window(world, scene.start_q, (j0, j1), lo, hi, a.n)
    r0, r1 = a.range0 or auto[0], a.range1 or auto[1]
    q = slice_q(scene.start_q, (j0, j1), r0, r1, a.n)  # rows: joint j1, columns: joint j0
    shape = (a.n, a.n)

    y = world.observe(jax.random.key(a.seed), q).y  # noise-free: the world was made with noise_px=0
    J = world.jacobian(q)
    res = check_points(spec, q, y, J=J, margin_px=a.margin_px, margin_rad=a.margin_rad, min_obstacle=a.min_obstacle)
    planner = np.asarray(res.reasons)
    truth = ground_truth(world, q, a.margin_rad)

    cmap = ListedColormap([c for _, c in CLASSES])
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.4), sharey=True, constrained_layout=True)
    titles = (f"planner: image-space validity ({a.margin_px:g} px, {a.margin_rad:g} rad, >= {a.min_obstacle} obstacle pts)", "ground truth (3D ray casting)")
    classes = (classify(planner, np.asarray(res.occlusion_margin) == UNDECIDED_PX), classify(truth))
    for ax, cls, title in zip(axes, classes, titles):
        ax.imshow(cls.reshape(shape), origin="lower", cmap=cmap, vmin=-0.5, vmax=len(CLASSES) - 0.5,
                  extent=(r0[0], r0[1], r1[0], r1[1]), aspect="auto", interpolation="nearest")
        others = [k for k in range(spec.nq) if k not in (j0, j1)]
        for name, qk, m in (("start", scene.start_q, "o"), ("goal", scene.goal_q, "*")):
            on = np.allclose(qk[others], scene.start_q[others])
            if not (r0[0] <= qk[j0] <= r0[1] and r1[0] <= qk[j1] <= r1[1]):
                continue
            ax.plot(qk[j0], qk[j1], m, color="k", ms=11, mfc="w" if on else "none",
                    label=name if on else f"{name} (off the slice, projected)")
        ax.set_xlim(*r0)
        ax.set_ylim(*r1)
        ax.set_title(title)
        ax.set_xlabel(f"J{j0 + 1} (rad)")
    axes[0].set_ylabel(f"J{j1 + 1} (rad)")
    fixed = ", ".join(f"J{k + 1}={scene.start_q[k]:.2f}" for k in range(spec.nq) if k not in (j0, j1))
    fig.suptitle(f"{scene.name}: free and occupied space, {fixed}")
    handles = [Patch(color=c, label=n) for n, c in CLASSES] + axes[0].get_legend_handles_labels()[0]
    fig.legend(handles=handles, loc="outside right center")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    fig.savefig(a.out, dpi=120)

    occ_true = (truth & Reason.OCCLUSION) != 0
    flagged = (planner & (Reason.OCCLUSION | Reason.MISSING)) != 0
    summary = dict(
        scene=scene.name, joints=[j0, j1], n=a.n, seed=a.seed, margin_px=a.margin_px, margin_rad=a.margin_rad,
        min_obstacle=a.min_obstacle,
        device=str(jax.devices()[0]),
        ranges=[list(map(float, r0)), list(map(float, r1))],
        planner_fraction={n: float(np.mean(classes[0] == k)) for k, (n, _) in enumerate(CLASSES)},
        truth_fraction={n: float(np.mean(classes[1] == k)) for k, (n, _) in enumerate(CLASSES)},
        missed_occlusions=int(np.sum(occ_true & ~flagged)),
        truly_free=int(np.sum(truth == 0)),
        truly_free_flagged_by=dict(
            fewer_than_min_obstacle_points=int(np.sum((truth == 0) & (np.asarray(res.n_obstacle) < a.min_obstacle))),
            occlusion_margin=int(np.sum((truth == 0) & (np.asarray(res.n_obstacle) >= a.min_obstacle) & ((planner & Reason.OCCLUSION) != 0))),
            missing=int(np.sum((truth == 0) & ((planner & Reason.MISSING) != 0))),
            fov=int(np.sum((truth == 0) & ((planner & Reason.FOV) != 0))),
            any=int(np.sum((truth == 0) & (planner != 0))),
        ),
    )
    with open(os.path.splitext(a.out)[0] + ".json", "w") as fh:
        json.dump(summary, fh, indent=1)
    print(json.dumps(summary, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
