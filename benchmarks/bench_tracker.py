"""The rendered camera's tracker against ground truth, and the synthetic camera setting fitted to it.

Over configurations near the keyframes and across the box (the straight joint path and a band
around it) on the flagship and generated variants: pixel error of the found points, detection rate
of visible points, false detections (reported where the true point is hidden: ray blocked, behind
the camera or outside the image), displaced points (found and visible but more than
``DISPLACED_PX`` off: the tracker's outliers), and frames per second (render, track). The fitted
synthetic setting: ``noise_px`` = the RMS per-axis error of the good points, ``outlier_ratio`` =
the fraction of frames holding a displaced or false point.

  python benchmarks/bench_tracker.py [--configs 2000] [--variants 2]

Writes benchmarks/results/bench_tracker.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time

import jax
import numpy as np

import vmrrt
from vmrrt.world import scenegen
from vmrrt.world.rendered import RenderedCamera

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DISPLACED_PX = 3.0


def configurations(scene, n: int, seed: int) -> np.ndarray:
    """Half near the keyframes (0.15 rad box), half along the straight joint path (+- 0.05 rad)."""
    rng = np.random.default_rng(seed)
    lo, hi = scene.spec.limits
    a = n // 2
    centre = np.where(rng.random((a, 1)) < 0.5, scene.start_q, scene.goal_q)
    near = centre + rng.uniform(-0.15, 0.15, (a, scene.spec.nq))
    t = rng.random((n - a, 1))
    path = scene.start_q + t * (scene.goal_q - scene.start_q) + rng.uniform(-0.05, 0.05, (n - a, scene.spec.nq))
    return np.clip(np.concatenate([near, path]), lo, hi).astype(np.float32)


def measure(scene, q: np.ndarray) -> dict:
    world, cam = vmrrt.World(scene), RenderedCamera(scene)
    t_render = t_track = 0.0
    ys = []
    for qi in q:
        t = time.perf_counter()
        img = cam.render(qi)
        t_render += time.perf_counter() - t
        t = time.perf_counter()
        ys.append(cam.tracker(img))
        t_track += time.perf_counter() - t
    cam.close()
    y = np.stack(ys).reshape(len(q), -1, 2)
    truth = np.asarray(world.features(q)).reshape(len(q), -1, 2)
    visible = np.asarray(world.observe(jax.random.key(0), q).visible)
    marked = np.array([c is not None for c in cam.tracker.colours])
    found = np.isfinite(y[..., 0])
    err = np.linalg.norm(y - truth, axis=-1)
    good = found & visible
    displaced = good & (err > DISPLACED_PX)
    false = found & ~visible
    clean = good & ~displaced
    axis_err = (y - truth)[clean]
    nt = scene.spec.ntarget
    row = dict(scene=scene.name, configs=len(q),
               frames_per_s=len(q) / (t_render + t_track), render_ms=1e3 * t_render / len(q), track_ms=1e3 * t_track / len(q))
    for part, sl in (("target", slice(0, nt)), ("obstacle", slice(nt, None))):
        vm = (visible & marked)[:, sl]
        row[part] = dict(
            visible=int(vm.sum()), found_visible=int(good[:, sl].sum()),
            detection_rate=float(good[:, sl].sum() / max(vm.sum(), 1)),
            median_error_px=float(np.median(err[:, sl][good[:, sl]])) if good[:, sl].any() else None,
            p95_error_px=float(np.percentile(err[:, sl][good[:, sl]], 95)) if good[:, sl].any() else None,
            false=int(false[:, sl].sum()), found=int(found[:, sl].sum()), displaced=int(displaced[:, sl].sum()),
            hidden_marked=int((~visible & marked)[:, sl].sum()))
    row["fitted"] = dict(noise_px=float(np.sqrt(np.mean(axis_err ** 2))) if len(axis_err) else None,
                         outlier_ratio=float(np.mean(np.any(displaced | false, axis=1))))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", type=int, default=2000, help="configurations in all, split over the scenes")
    ap.add_argument("--variants", type=int, default=2, help="generated variants beside the flagship")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_tracker.json"))
    a = ap.parse_args(argv)
    scenes = [vmrrt.load_scene(os.path.join(ROOT, "scenes", "wam_occlusion.xml"))]
    tmp = tempfile.mkdtemp()
    scenes += [scenegen.generate(seed, tmp)[0] for seed in range(a.variants)]
    per = a.configs // len(scenes)
    rows = []
    for i, sc in enumerate(scenes):
        rows.append(measure(sc, configurations(sc, per, seed=i)))
        r = rows[-1]
        print(f"{r['scene']:>14}: {r['configs']} frames, {r['frames_per_s']:.1f} fps (render {r['render_ms']:.1f} ms, "
              f"track {r['track_ms']:.1f} ms); target median {r['target']['median_error_px']:.3f} px, detection "
              f"{r['target']['detection_rate']:.1%}, false {r['target']['false']}/{r['target']['found']}, displaced "
              f"{r['target']['displaced']}; obstacle median {r['obstacle']['median_error_px']:.3f} px, detection "
              f"{r['obstacle']['detection_rate']:.1%}, false {r['obstacle']['false']}/{r['obstacle']['found']}; "
              f"fitted noise {r['fitted']['noise_px']:.3f} px, outliers {r['fitted']['outlier_ratio']:.2%}", flush=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                                cwd=ROOT).stdout.strip())
    out = dict(benchmark="tracker", commit=commit, dirty=dirty, device=platform.processor() or platform.machine(),
               cpus=os.cpu_count(), load_average=os.getloadavg(), settings=dict(configs=a.configs, variants=a.variants,
               displaced_px=DISPLACED_PX, mujoco_gl=os.environ.get("MUJOCO_GL")), rows=rows)
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
