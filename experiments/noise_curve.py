"""Execution against camera noise: success, OCCLUSION, TIMEOUT and INACCURATE rates, planned and direct, on the flagship.

For each (outlier ratio, noise) cell: ``--seeds`` plans (``vmrrt.plan`` with seed s; the margin follows
the measured noise, ``vmrrt.model_free.margin``), each executed ``--rollouts`` times in one batched call
(``vmrrt.app.run.execute_plans``, rollout seed ``s * rollouts + j``), and as many direct UVS rollouts
(``vmrrt.run(direct=True)``). The servo is never told the noise; it measures it (``vmrrt.model_free.track``).
An unsolved plan counts its rollouts as UNSOLVED.

  python experiments/noise_curve.py                       # 4 seeds x 4 rollouts, noise 0-3 px, 0/20/40 % outliers
  python experiments/noise_curve.py --seeds 30 --rollouts 8 --outliers 0.3   # the issue's benchmark (hours on 2 CPU cores)

Writes one JSON row per rollout (its seeds and settings), a summary per cell and the device to
``experiments/results/noise_curve.json``, and the figure to ``docs/noise_curve.png``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import vmrrt  # noqa: E402
from vmrrt.app.provenance import git_commit  # noqa: E402
from vmrrt.app.run import DEFAULT_HORIZON, execute_plans, horizon_for, run  # noqa: E402
from vmrrt.world.grade import Outcome  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
SHOWN = ("SUCCESS", "OCCLUSION", "TIMEOUT", "INACCURATE")


def cell(noise: float, outliers: float, seeds: int, rollouts: int, horizon: int | None) -> list[dict]:
    """The rows of one (noise, outliers) cell: planned then direct rollouts (``horizon`` None: the plans' own,
    ``vmrrt.app.run.horizon_for``; each row records the horizon it ran with)."""
    rows = []
    plans = [vmrrt.plan(FLAGSHIP, seed=s, noise_px=noise, outlier_ratio=outliers) for s in range(seeds)]
    base = dict(noise_px=noise, outlier_ratio=outliers, horizon=horizon if horizon is not None else DEFAULT_HORIZON)
    for p in plans:
        if not p.solved:
            rows += [dict(base, mode="planned", plan_seed=int(p.seed), rollout_seed=int(p.seed) * rollouts + j,
                          outcome="UNSOLVED", final_error_px=None, servo_noise_px=None, margin_px=p.settings["margin_px"])
                     for j in range(rollouts)]
    solved = [p for p in plans if p.solved]
    if solved:
        P = [p for p in solved for _ in range(rollouts)]
        rs = [int(p.seed) * rollouts + j for p in solved for j in range(rollouts)]
        g, r = execute_plans(FLAGSHIP, P, seeds=rs, noise_px=noise, outlier_ratio=outliers, horizon=horizon)
        used = horizon if horizon is not None else horizon_for(max(len(p.q) for p in solved))
        for i, (p, s) in enumerate(zip(P, rs)):
            rows.append(dict(base, horizon=used, mode="planned", plan_seed=int(p.seed), rollout_seed=s,
                             outcome=Outcome(int(g.outcome[i])).name,
                             final_error_px=float(g.final_error_px[i]), servo_noise_px=float(r.noise[i]),
                             margin_px=float(p.settings["margin_px"]), plan_measured_noise_px=p.settings.get("measured_noise_px"),
                             plan_time_s=float(p.plan_time_s)))
    d = run(FLAGSHIP, seed=0, rollouts=seeds * rollouts, noise_px=noise, outlier_ratio=outliers, direct=True, horizon=horizon)
    for i in range(seeds * rollouts):
        rows.append(dict(base, horizon=int(d.horizon), mode="direct", plan_seed=None, rollout_seed=i, outcome=Outcome(int(d.grades.outcome[i])).name,
                         final_error_px=float(d.grades.final_error_px[i]), servo_noise_px=None, margin_px=None))
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    keys = sorted({(r["mode"], r["outlier_ratio"], r["noise_px"]) for r in rows})
    for mode, ratio, noise in keys:
        sel = [r for r in rows if (r["mode"], r["outlier_ratio"], r["noise_px"]) == (mode, ratio, noise)]
        c = collections.Counter(r["outcome"] for r in sel)
        est = [r["servo_noise_px"] for r in sel if r.get("servo_noise_px") is not None]
        out.append(dict(mode=mode, outlier_ratio=ratio, noise_px=noise, n=len(sel),
                        rates={k: c[k] / len(sel) for k in sorted(c)},
                        servo_noise_px_p5_50_95=np.percentile(est, [5, 50, 95]).tolist() if est else None,
                        margin_px_median=float(np.median([r["margin_px"] for r in sel if r["margin_px"] is not None]))
                        if mode == "planned" else None))
    return out


def figure(summary: list[dict], path: str) -> None:
    ratios = sorted({s["outlier_ratio"] for s in summary})
    fig, axes = plt.subplots(1, len(ratios), figsize=(4.2 * len(ratios), 3.6), sharey=True, squeeze=False)
    colors = dict(SUCCESS="tab:green", OCCLUSION="tab:red", TIMEOUT="tab:orange", INACCURATE="tab:purple")
    for ax, ratio in zip(axes[0], ratios):
        for mode, ls in (("planned", "-"), ("direct", "--")):
            sel = sorted((s for s in summary if s["mode"] == mode and s["outlier_ratio"] == ratio), key=lambda s: s["noise_px"])
            x = [s["noise_px"] for s in sel]
            for k in SHOWN:
                ax.plot(x, [s["rates"].get(k, 0.0) for s in sel], ls, marker="o", color=colors[k], label=f"{mode} {k}")
        n = max(s["n"] for s in summary if s["outlier_ratio"] == ratio)
        ax.set(title=f"{ratio:.0%} outliers ({n} rollouts per point)", xlabel="camera noise, px", ylim=(-0.03, 1.03))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("fraction of rollouts")
    axes[0][-1].legend(fontsize=7, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0, 2.0, 3.0])
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.2, 0.4])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--rollouts", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=None,
                    help="control steps per rollout (default: from the plan's length, vmrrt.app.run.horizon_for; "
                         f"{DEFAULT_HORIZON} for direct UVS)")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "results", "noise_curve.json"))
    ap.add_argument("--fig", default=os.path.join(ROOT, "docs", "noise_curve.png"))
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from --out")
    a = ap.parse_args()
    if a.replot:
        with open(a.out) as fh:
            figure(json.load(fh)["summary"], a.fig)
        return
    t0, rows = time.time(), []
    device = dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                  jax=jax.__version__, devices=[str(d) for d in jax.devices()], commit=git_commit())
    for ratio in a.outliers:
        for noise in a.noise:
            t = time.time()
            rows += cell(noise, ratio, a.seeds, a.rollouts, a.horizon)
            print(f"outliers {ratio:.0%} noise {noise} px: {time.time() - t:.0f} s", flush=True)
            summary = summarise(rows)
            for s in summary:
                if s["outlier_ratio"] == ratio and s["noise_px"] == noise:
                    print("  ", s["mode"], {k: round(v, 2) for k, v in s["rates"].items()}, flush=True)
            with open(a.out, "w") as fh:  # after every cell: an interrupted sweep keeps what it measured
                json.dump(dict(settings=vars(a), device=device, wall_s=time.time() - t0, summary=summary, rows=rows), fh,
                          indent=1)
            figure(summary, a.fig)
    print(f"wrote {a.out} and {a.fig} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
