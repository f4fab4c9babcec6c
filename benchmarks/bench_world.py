"""Throughput of World.observe (kinematics, camlight, projection, 12 rays, noise and outliers).

Prints a table and writes benchmarks/results/bench_world.json. Timings after compilation,
best of ``--repeats``; the compile time is measured apart (first call minus a warm call).

    python benchmarks/bench_world.py [--quick] [--sizes 1 1000 10000 100000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

import vmrrt

HERE = os.path.dirname(os.path.abspath(__file__))
SCENE = os.path.join(os.path.dirname(HERE), "scenes", "wam_occlusion.xml")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 10000, 100000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="sizes 1, 1000, 10000")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_world.json"))
    args = ap.parse_args()
    sizes = [1, 1000, 10000] if args.quick else args.sizes
    scene = vmrrt.load_scene(SCENE)
    world = vmrrt.World(scene, noise_px=0.5, outlier_ratio=0.2)
    rng = np.random.default_rng(0)
    rows = []
    for b in sizes:
        q = (scene.start_q + rng.uniform(-0.2, 0.2, (b, scene.spec.nq))).astype(np.float32)
        q = jax.device_put(q)
        t0 = time.perf_counter()
        jax.block_until_ready(world.observe(jax.random.key(0), q))
        first = time.perf_counter() - t0
        best = np.inf
        for r in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(world.observe(jax.random.key(r + 1), q))
            best = min(best, time.perf_counter() - t0)
        rows.append({"B": b, "seconds": best, "configs_per_s": b / best, "compile_s": first - best})
        print(f"B={b:>7d}  {best * 1e3:9.2f} ms  {b / best:12.0f} configs/s  compile {first - best:6.2f} s", flush=True)
    device = jax.devices()[0]
    out = {"benchmark": "world.observe", "scene": "wam_occlusion", "device": f"{device.platform}:{device.device_kind}",
           "host": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
           "load_average": list(os.getloadavg()), "source": os.path.dirname(os.path.abspath(vmrrt.__file__)), "rows": rows}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(out, fh, indent=2)
    os.replace(tmp, args.out)
    print(f"wrote {args.out} ({out['device']})")


if __name__ == "__main__":
    main()
