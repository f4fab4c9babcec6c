"""Jacobian relative error against the outlier ratio for least squares, Huber and Tukey.

The standard data set of issue 3, one per seed: memory samples uniform in a 0.1 rad ball
around an in-view configuration of the scene, measured by the world's observer with
0.5 px noise and ``outlier_ratio`` corrupted rows; queries inside the ball; k = 32. The
error of a query is ‖Ĵ − J‖F / ‖J‖F over its target rows (and, separately, over its
obstacle rows with enough readings), graded against ``World.jacobian``.

  python experiments/jacobian_vs_outliers.py            # 5 seeds, ratios 0-50 %
  python experiments/jacobian_vs_outliers.py --quick    # 2 seeds, 2e3 samples, 64 queries

Writes one JSON row per (seed, ratio, estimator) with its settings, a percentile summary,
and a PNG (median and interquartile band over seeds) under ``experiments/results/`` (the README shows
its copy in ``docs/``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vmrrt.model_free.estimate import estimate_jacobians  # noqa: E402
from vmrrt.model_free.memory import Memory  # noqa: E402
from vmrrt.world.scene import load_scene  # noqa: E402
from vmrrt.world.camera import World  # noqa: E402

ESTIMATORS = ("ls", "huber", "tukey")
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def ball(rng, n, nq, r):
    d = rng.normal(size=(n, nq))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.random((n, 1)) ** (1 / nq)


def in_view_centre(scene, world, batch):
    """The point of the start-goal segment where the whole target and most obstacle corners are delivered."""
    cand = np.stack([scene.start_q + t * (scene.goal_q - scene.start_q) for t in np.linspace(0, 1, 11)])
    vis = np.asarray(world.observe(jax.random.key(0), np.resize(cand, (batch, cand.shape[1])).astype(np.float32)).visible)[:11]
    nt = scene.spec.ntarget
    return cand[int(np.argmax(np.where(vis[:, :nt].all(1), vis.sum(1), -1)))]


def relative_errors(J, Jt, ok, nt):
    """Per-query relative errors over target rows and over obstacle rows (NaN where not available)."""
    rows = np.repeat(ok, 2, axis=1)[..., None]
    d, t = np.where(rows, J - Jt, 0.0), np.where(rows, Jt, 0.0)
    tgt = np.linalg.norm(d[:, : 2 * nt], axis=(1, 2)) / np.linalg.norm(t[:, : 2 * nt], axis=(1, 2))
    tgt = np.where(ok[:, :nt].all(1), tgt, np.nan)
    on = np.linalg.norm(t[:, 2 * nt :], axis=(1, 2))
    obs = np.where(on > 0, np.linalg.norm(d[:, 2 * nt :], axis=(1, 2)) / np.maximum(on, 1e-30), np.nan)
    return tgt, obs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    p.add_argument("--ratios", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--memory", type=int, default=10_000)
    p.add_argument("--queries", type=int, default=256)
    p.add_argument("--k", type=int, default=32)
    p.add_argument("--noise", type=float, default=0.5)
    p.add_argument("--quick", action="store_true", help="2 seeds, 2000 samples, 64 queries")
    p.add_argument("--out-dir", default=os.path.join(ROOT, "experiments", "results"))
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.memory, a.queries = 2, 2000, 64
    scene = load_scene(a.scene)
    nq, nt = scene.spec.nq, scene.spec.ntarget
    n = a.memory + a.queries
    clean = World(scene)
    centre = in_view_centre(scene, clean, n)
    worlds = {r: World(scene, noise_px=a.noise, outlier_ratio=r) for r in a.ratios}
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    rows, t0 = [], time.time()
    for seed in range(a.seeds):
        rng = np.random.default_rng(seed)
        qa = np.concatenate([centre + ball(rng, a.memory, nq, 0.1), centre + ball(rng, a.queries, nq, 0.08)])
        qa = qa.astype(np.float32)
        Jt = np.asarray(clean.jacobian(qa[a.memory :]))
        for ratio in a.ratios:
            y = np.asarray(worlds[ratio].observe(jax.random.key(1000 * seed + int(round(100 * ratio))), qa).y)
            mem = Memory.from_samples(qa[: a.memory], y[: a.memory])
            for est in ESTIMATORS:
                e = estimate_jacobians(mem, qa[a.memory :], k=a.k, estimator=est, key=jax.random.key(seed))
                tgt, obs = relative_errors(np.asarray(e.J), Jt, np.asarray(e.point_ok), nt)
                row = dict(
                    seed=seed, outlier_ratio=ratio, estimator=est, k=a.k, memory=a.memory, queries=a.queries,
                    noise_px=a.noise, centre=centre.tolist(), n_target=int(np.isfinite(tgt).sum()),
                    target_median=float(np.nanmedian(tgt)), target_p25=float(np.nanpercentile(tgt, 25)),
                    target_p75=float(np.nanpercentile(tgt, 75)), obstacle_median=float(np.nanmedian(obs)),
                    device=device,
                )
                rows.append(row)
                print(f"seed {seed} ratio {ratio:.2f} {est:>5}: target {row['target_median']:.4f} "
                      f"obstacle {row['obstacle_median']:.4f} ({row['n_target']} queries)", flush=True)
    summary = {}
    for est in ESTIMATORS:
        for ratio in a.ratios:
            med = [r["target_median"] for r in rows if r["estimator"] == est and r["outlier_ratio"] == ratio]
            obs = [r["obstacle_median"] for r in rows if r["estimator"] == est and r["outlier_ratio"] == ratio]
            summary[f"{est}@{ratio:.2f}"] = dict(
                target_median=float(np.median(med)), target_q25=float(np.percentile(med, 25)),
                target_q75=float(np.percentile(med, 75)), obstacle_median=float(np.median(obs)),
            )
    os.makedirs(a.out_dir, exist_ok=True)
    out = os.path.join(a.out_dir, "jacobian_vs_outliers.json")
    with open(out + ".tmp", "w") as f:
        json.dump(dict(device=device, seconds=time.time() - t0, summary=summary, rows=rows), f, indent=1)
    os.replace(out + ".tmp", out)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, part in zip(axes, ("target", "obstacle")):
        for est, colour in zip(ESTIMATORS, ("tab:red", "tab:orange", "tab:blue")):
            per_seed = np.array([[r[f"{part}_median"] for r in rows if r["estimator"] == est and r["outlier_ratio"] == x]
                                 for x in a.ratios])  # (ratios, seeds)
            x = 100 * np.asarray(a.ratios)
            ax.plot(x, np.median(per_seed, 1), "o-", color=colour, label=est)
            ax.fill_between(x, np.percentile(per_seed, 25, 1), np.percentile(per_seed, 75, 1), color=colour, alpha=0.25)
        ax.set_yscale("log")
        ax.set_xlabel("outlier ratio (% of measurements)")
        ax.set_title(f"{part} rows")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median relative error ‖Ĵ−J‖F/‖J‖F")
    axes[0].legend()
    fig.suptitle(f"{scene.name}: k={a.k}, {a.memory} samples, {a.noise} px noise, {a.seeds} seeds (band: IQR over seeds)")
    fig.tight_layout()
    png = os.path.join(a.out_dir, "jacobian_vs_outliers.png")
    fig.savefig(png, dpi=120)
    print(f"wrote {out} and {png}")


if __name__ == "__main__":
    main()
