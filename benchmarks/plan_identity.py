"""Plan identity check: save the plans of seeds 0..N-1 at given outlier levels, or compare with saved ones.

  PYTHONPATH=<old tree> python benchmarks/plan_identity.py save old.npz
  PYTHONPATH=<new tree> python benchmarks/plan_identity.py compare old.npz

Compares plan.q, plan.s, solved, rounds, samples and measurements bit for bit (NaN equal to NaN);
prints the largest waypoint difference where they differ.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import vmrrt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIELDS = ("q", "s", "solved", "rounds", "samples", "measurements")


def plans(seeds: int, outliers, noise: float) -> dict[str, np.ndarray]:
    """Every compared field of every plan, keyed ``<outliers>_<seed>_<field>``."""
    scene = vmrrt.load_scene(os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    out = {}
    for r in outliers:
        for seed in range(seeds):
            t = time.perf_counter()
            p = vmrrt.plan(scene, seed=seed, outlier_ratio=r, noise_px=noise)
            print(f"outliers {r:.0%} seed {seed}: solved {p.solved} rounds {p.rounds} {time.perf_counter() - t:.2f} s "
                  f"(plan_time_s {p.plan_time_s:.2f}, compile {p.compile_time_s:.2f})", flush=True)
            for f in FIELDS:
                out[f"{r}_{seed}_{f}"] = np.asarray(getattr(p, f))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("mode", choices=("save", "compare"))
    ap.add_argument("path")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.2])
    ap.add_argument("--noise", type=float, default=0.5)
    args = ap.parse_args(argv)
    new = plans(args.seeds, args.outliers, args.noise)
    if args.mode == "save":
        np.savez(args.path, **new)
        print("saved", args.path)
        return
    with np.load(args.path) as z:
        old = dict(z)
    bad = 0
    for name in sorted(old):
        a, b = old[name], new[name]
        same = a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        if not same:
            bad += 1
            diff = float(np.nanmax(np.abs(a - b))) if a.shape == b.shape and a.size else float("nan")
            print(f"DIFFERS {name}: shapes {a.shape} vs {b.shape}, largest difference {diff:.3g}")
    print(f"{len(old) - bad}/{len(old)} fields identical")


if __name__ == "__main__":
    main()
