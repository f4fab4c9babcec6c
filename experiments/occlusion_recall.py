"""Occlusion decided from fewer than three delivered obstacle points (issue 20), graded against ground truth.

For the flagship and ``--variants`` generated scenes (``vmrrt.world.scenegen``): a memory of
``--memory`` noisy camera readings near the start-goal region (the "neighbouring data"), and
``--n`` other configurations with the whole target in view, each decided from its own readings
twice: the old rule (``check_points`` on the delivered points; < 3 obstacle points: undecidable,
occupied) and the new one (undelivered obstacle points predicted from the memory by
``vmrrt.model_free.obstacle.predict_obstacle``, each a disc of its uncertainty). Ground truth: a
target feature point hidden by the obstacle in 3D (C ``mj_ray``) is *occluded*; no point of the
target's polygon hidden (exact ray-box slabs) and a true image margin (hull of the true
projections of target and all obstacle corners) of at least ``--margin-px`` is *clear*.

Figures: recall (clear configurations called free), missed occlusions (occluded ones called
free), false alarms among clear configurations the rule could decide. Writes JSON:

    python experiments/occlusion_recall.py                       # flagship + 5 variants, 400 each
    python experiments/occlusion_recall.py --variants 0 --n 200  # flagship only, quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import jax
import numpy as np

from vmrrt.model_free import obstacle
from vmrrt.model_free.geometry import signed_distance
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.validity import check_points
from vmrrt.types import Reason

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
BATCH = 1024  # world calls in buckets of this size (each world function compiles once)


def sample(scene, world, rng, n):
    from vmrrt.world.occlusion_truth import sample_in_view

    out = []
    while sum(len(x) for x in out) < n:
        out.append(sample_in_view(scene, world, rng, min(BATCH, n), BATCH))
    return np.concatenate(out)[:n]


def observe(world, key, q):
    pad = -len(q) % BATCH
    qp = np.concatenate([q, np.repeat(q[:1], pad, 0)]) if pad else q
    return np.asarray(world.observe(key, qp).y)[: len(q)], np.asarray(world.features(qp))[: len(q)]


def grade_scene(scene, seed, a) -> dict:
    """Truth and both decisions for one scene: per-configuration arrays."""
    from vmrrt.world.camera import World
    from vmrrt.world.occlusion_truth import polygon_hidden_by_obstacle, target_hidden_by_obstacle

    spec = scene.spec
    world = World(scene, noise_px=a.noise_px, outlier_ratio=a.outlier_ratio)
    rng = np.random.default_rng(seed)
    qm = sample(scene, world, rng, a.memory)
    ym, _ = observe(world, jax.random.key(2 * seed), qm)
    memory = Memory.from_samples(qm, ym)
    q = sample(scene, world, rng, a.n)
    y, f = observe(world, jax.random.key(2 * seed + 1), q)
    old = check_points(spec, q, y, margin_px=a.margin_px)
    t0 = time.perf_counter()
    yp, sig = obstacle.predict_obstacle(spec, memory, q, y, key=jax.random.key(seed), k=a.k, radius=a.radius,
                                        kappa=a.kappa, gamma=a.gamma, max_sigma=a.max_sigma, estimator=a.estimator)
    new = check_points(spec, q, yp, margin_px=a.margin_px, o_sigma=sig)
    jax.block_until_ready(new.valid)
    dt = time.perf_counter() - t0
    pts = f.reshape(len(q), spec.npts, 2)
    sd = jax.jit(jax.vmap(signed_distance))
    true_margin = np.asarray(sd(pts[:, : spec.ntarget], pts[:, spec.ntarget:]))
    flag = lambda r: (np.asarray(r.reasons) & (Reason.OCCLUSION | Reason.MISSING)) != 0  # noqa: E731
    return dict(
        occluded=target_hidden_by_obstacle(scene, q).any(1), polygon_clear=~polygon_hidden_by_obstacle(scene, q),
        true_margin=true_margin, flag_old=flag(old), flag_new=flag(new),
        decidable_old=np.asarray(old.n_obstacle) >= 3, decidable_new=np.asarray(new.n_obstacle) >= 3,
        delivered=np.sum(np.isfinite(y.reshape(len(q), spec.npts, 2)[:, spec.ntarget:, 0]), 1),
        predict_s=np.full(len(q), dt / len(q)), q=q,
    )


def figures(g: dict, margin_px: float) -> dict:
    occ = g["occluded"]
    clear = g["polygon_clear"] & (g["true_margin"] >= margin_px) & ~occ
    out = dict(configurations=int(len(occ)), occluded=int(occ.sum()), clear=int(clear.sum()),
               grazing=int((~occ & ~clear).sum()))
    for rule in ("old", "new"):
        flag, dec = g[f"flag_{rule}"], g[f"decidable_{rule}"]
        fair = clear & dec
        out[rule] = dict(
            recall=float(np.mean(~flag[clear])) if clear.any() else None,
            missed_occlusions=int(np.sum(occ & ~flag)),
            false_alarms=float(np.mean(flag[fair])) if fair.any() else None,
            clear_decidable=int(fair.sum()), clear_undecidable=int((clear & ~dec).sum()),
            confusion=dict(occluded_flagged=int(np.sum(occ & flag)), occluded_free=int(np.sum(occ & ~flag)),
                           clear_flagged=int(np.sum(clear & flag)), clear_free=int(np.sum(clear & ~flag))),
            recall_by_delivered={str(k): float(np.mean(~flag[clear & (g["delivered"] == k)]))
                                 for k in range(9) if np.any(clear & (g["delivered"] == k))},
        )
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", type=int, default=5, help="generated scenes beside the flagship (seeds 0..)")
    p.add_argument("--n", type=int, default=400, help="graded configurations per scene")
    p.add_argument("--memory", type=int, default=8192, help="memory samples per scene")
    p.add_argument("--noise-px", type=float, default=0.5)
    p.add_argument("--outlier-ratio", type=float, default=0.0)
    p.add_argument("--margin-px", type=float, default=5.0)
    p.add_argument("--k", type=int, default=obstacle.K)
    p.add_argument("--radius", type=float, default=obstacle.RADIUS)
    p.add_argument("--kappa", type=float, default=obstacle.KAPPA)
    p.add_argument("--gamma", type=float, default=obstacle.GAMMA)
    p.add_argument("--max-sigma", type=float, default=obstacle.MAX_SIGMA_PX)
    p.add_argument("--estimator", default="ls", help="the fits of the predictions (ls: the memory holds no outliers)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "occlusion_recall.json"))
    return p


def main(argv=None):
    a = parser().parse_args(argv)
    from vmrrt.world import scenegen
    from vmrrt.world.scene import load_scene

    directory = tempfile.mkdtemp(prefix="vmrrt_variants_")
    scenes = [load_scene(FLAGSHIP)] + [scenegen.generate(s, directory)[0] for s in range(a.variants)]
    rows, per_scene = [], []
    for i, scene in enumerate(scenes):
        g = grade_scene(scene, a.seed + i, a)
        rows.append(g)
        per_scene.append(dict(scene=scene.name, **figures(g, a.margin_px)))
        s = per_scene[-1]
        print(f"{scene.name}: n={s['configurations']} clear={s['clear']} occluded={s['occluded']}  "
              f"old recall {s['old']['recall']:.3f} missed {s['old']['missed_occlusions']}  "
              f"new recall {s['new']['recall']:.3f} missed {s['new']['missed_occlusions']} "
              f"false alarms {s['new']['false_alarms']:.3f}", flush=True)
    g = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    total = figures(g, a.margin_px)
    summary = dict(settings=vars(a) | dict(out=os.path.relpath(a.out, ROOT)), scenes=[s.name for s in scenes],
                   total=total, per_scene=per_scene, device=str(jax.devices()[0]), host=platform.node(),
                   predict_ms_per_config=float(1e3 * np.mean(g["predict_s"])))
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(summary, fh, indent=1)
    print(json.dumps(total, indent=1))
    print(f"wrote {a.out}")
    return summary


if __name__ == "__main__":
    main()
