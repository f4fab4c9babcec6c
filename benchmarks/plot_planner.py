"""Plan-time curves from planner benchmark results: the fraction of plans solved within t seconds.

  python benchmarks/plot_planner.py                     # the CPU flagship and variant results
  python benchmarks/plot_planner.py RESULT.json ... --out docs/plan_time_cdf.png

One curve per (scene, outlier level) of each ``bench_planner*.json`` (``bench_planner.py``'s
"trials" rows); unsolved plans count in the total but never reach the curve, so a curve ends at
its success rate; the legend's median is that of the solved plans (as ``bench_planner.py`` reports it).
The dashed line is the issue's goal for the median on the dev CPU (1 s).
"""

from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT = [os.path.join(ROOT, "benchmarks", "results", f) for f in ("bench_planner_cpu.json", "bench_planner_cpu_variants.json")]


def solved_within(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Sorted plan times of the solved rows (n,) and the fraction of all rows solved within each (n,)."""
    t = np.sort([r["plan_time_s"] for r in rows if r["solved"]])
    return t, np.arange(1, len(t) + 1) / max(len(rows), 1)


def groups(trials: list[dict]) -> dict[tuple[str, float], list[dict]]:
    """Rows per (scene, outlier level), in first-seen order."""
    out: dict[tuple[str, float], list[dict]] = {}
    for r in trials:
        out.setdefault((r["scene"], float(r["outliers"])), []).append(r)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="*", default=DEFAULT)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "plan_time_cdf.png"))
    a = ap.parse_args(argv)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    device = set()
    for path in a.results:
        with open(path) as f:
            d = json.load(f)
        device.add(d["device"])
        for (scene, level), rows in groups(d["trials"]).items():
            t, frac = solved_within(rows)
            ax = axes[0 if level == 0.0 else 1]
            ax.step(np.concatenate([[0.0], t]), np.concatenate([[0.0], frac]), where="post",
                    label=f"{scene}: {len(t)}/{len(rows)} solved, median {np.median(t):.2f} s")
    for ax, level in zip(axes, ("0 %", "20 %")):
        ax.axvline(1.0, color="k", ls="--", lw=0.8)
        ax.axhline(0.5, color="grey", ls=":", lw=0.8)
        ax.set(xlim=(0, None), xlabel="plan time after compilation, s", title=f"{level} outliers, 0.5 px noise")
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of plans solved within t")
    fig.suptitle(f"planner, {' / '.join(sorted(device))}", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
