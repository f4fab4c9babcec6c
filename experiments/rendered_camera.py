"""The rendered camera's view with its tracked points: at the start, when the direct servo loses the
target behind the box, and at the goal (docs/rendered_camera.png).

  python experiments/rendered_camera.py [--seed 0] [--out docs/rendered_camera.png]

The direct UVS baseline runs on the rendered camera (every frame rendered and tracked); the
middle panel is its first step with a target point truly hidden (ray cast), the crosses are what
the tracker reported there, labelled with their identities (t0-t3 target, o0-o7 obstacle corners).
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import vmrrt  # noqa: E402
from vmrrt.world.rendered import RenderedCamera  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "rendered_camera.png"))
    a = ap.parse_args(argv)
    scene = vmrrt.load_scene(a.scene)
    run = vmrrt.run(scene, seed=a.seed, direct=True, camera="rendered", horizon=300)
    traj = run.trajectories
    lost = int(traj.first_occluded[0])
    if lost < 0:
        raise SystemExit("the direct servo never lost the target on this seed: nothing to show")
    panels = [("start", scene.start_q), (f"direct UVS, step {lost}: target hidden", traj.q[0, lost]), ("goal", scene.goal_q)]
    cam = RenderedCamera(scene)
    nt = scene.spec.ntarget
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (title, q) in zip(axes, panels):
        img = cam.render(np.asarray(q, np.float64)).copy()
        y = cam.tracker(img).reshape(-1, 2)
        ax.imshow(img)
        for i, (u, v) in enumerate(y):
            if np.isfinite(u):
                name = f"t{i}" if i < nt else f"o{i - nt}"
                ax.plot(u, v, "+", color="white", ms=10, mew=1.5)
                ax.annotate(name, (u, v), xytext=(5, -6), textcoords="offset points", color="white", fontsize=8)
        missing = [f"t{i}" for i in range(nt) if not np.isfinite(y[i, 0])]
        ax.set_title(title + (f" (not found: {', '.join(missing)})" if missing else ""), fontsize=10)
        ax.set_axis_off()
    cam.close()
    fig.suptitle(f"rendered camera, tracked markers (seed {a.seed}; direct UVS outcome "
                 f"{vmrrt.Outcome(int(run.grades.outcome[0])).name})", fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
