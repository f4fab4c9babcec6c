"""Planning on the rendered camera (MuJoCo's renderer and the marker tracker, host mode) against ground truth.

  python experiments/rendered_planner.py [--seeds 3] [--frames 5200]

Each seed is one ``vmrrt.plan(camera="rendered")`` with a budget of ``--frames`` readings (39 of 40 flagship
plans on the simulated camera take fewer than 5200); a solved path is re-checked densely against the world's
ground truth (``path_violations``, 20 points per edge). Writes one row per seed (solved, frames, rounds, plan
time, the failure reason with its most frequent rejections, the ground-truth violations) to
``experiments/results/rendered_planner.json``. Minutes per seed on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import jax

import vmrrt
from vmrrt.app.provenance import device, git_commit
from vmrrt.app.worlds import close_rendered
from vmrrt.model_free.planner import PlannerSettings
from vmrrt.world.grade import path_violations

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "experiments", "results", "rendered_planner.json")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=5200)
    ap.add_argument("--out", default=OUT)
    a = ap.parse_args(argv)
    scene = vmrrt.load_scene(a.scene)
    grader = vmrrt.World(scene)
    rows = []
    try:
        for seed in range(a.seeds):
            p = vmrrt.plan(scene, seed=seed, camera="rendered", settings=PlannerSettings(max_measurements=a.frames))
            bad = path_violations(grader, p.q, 20) if p.solved else []
            rows.append(dict(seed=seed, solved=bool(p.solved), mode=p.mode, frames=int(p.measurements),
                             rounds=int(p.rounds), plan_time_s=float(p.plan_time_s), failure_reason=p.failure_reason,
                             violations=bad))
            print(json.dumps(rows[-1]), flush=True)
    finally:
        close_rendered()
    result = dict(commit=git_commit(), device=device(), host=platform.node(), jax=jax.__version__,
                  scene=os.path.basename(a.scene), frames_budget=a.frames, rows=rows,
                  solved=sum(r["solved"] for r in rows), clean=sum(r["solved"] and not r["violations"] for r in rows))
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out + ".tmp", "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(a.out + ".tmp", a.out)
    print(f"{result['solved']}/{len(rows)} solved, {result['clean']} clean; wrote {a.out}")


if __name__ == "__main__":
    main()
