"""The README's sweep figures, drawn from the sweep databases.

  vmrrt sweep experiments/outliers.toml --db experiments/results/outliers.db   # (and the other four)
  python experiments/figures.py                    # every experiments/results/<name>.db found
  python experiments/figures.py outliers margin    # some of them

For each database: ``experiments/results/<name>.json`` (the report's statistics, one object per
planner configuration and parameter point, with the database's path and its trials' commits and
devices) and ``docs/sweep_<name>.png`` (the figure the README shows; its title names the database).
Each panel is one statistic of ``vmrrt.app.report.summarise`` against the sweep's varying
parameter, one line per planner configuration (median with the interquartile range as a band, or a
rate with its 95 % Wilson interval); the direct-against-planned sweep, whose parameter is the scene,
is drawn as bars per scene.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sqlite3
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vmrrt.app.report import COLUMNS, load_runs, summarise, wilson  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
DOCS = os.path.join(ROOT, "docs")

RATE = lambda k, n: (k / n if n else math.nan, *wilson(k, n))  # noqa: E731
PANELS = {  # panel: (y label, log scale)
    "jacobian": ("Jacobian error (median, IQR)", True),
    "success": ("plan success (95 % Wilson)", False),
    "execution": ("execution success (95 % Wilson)", False),
    "reached": ("goal reached, of all trials (95 % Wilson)", False),
    "clean": ("GT-clean solved paths (95 % Wilson)", False),
    "time": ("plan time, s (median, IQR)", True),
    "time_all": ("plan time, s, every trial (median)", True),
    "margin": ("min true occlusion margin, px", False),
}
FIGURES = {  # sweep name: (x parameter, panels)
    "outliers": ("outlier_ratio", ("jacobian", "success", "execution", "clean", "time")),
    "noise": ("noise_px", ("jacobian", "success", "execution", "margin", "time")),
    "margin": ("margin_px", ("success", "execution", "clean", "margin", "time")),
    "ompl": ("outlier_ratio", ("success", "clean", "time", "time_all")),
    "direct_vs_planned": ("experiment", ("reached", "margin")),
    "ompl_single": ("outlier_ratio", ("success", "time")),
    "ompl_zero": ("outlier_ratio", ("success", "clean", "time", "time_all")),
}
# a sweep whose figure also draws the planners of another database, renamed: ompl_single.toml is ompl.toml's
# vmrrt side run alone, one plan a call
COMPANIONS = {"ompl": ("ompl_single", "run alone")}


def _point(stat: dict, panel: str) -> tuple[float, float, float]:
    """(value, low, high) of one statistic row for one panel."""
    if panel == "jacobian":
        return stat["jacobian_error_median"], stat["jacobian_error_q1"], stat["jacobian_error_q3"]
    if panel == "time":
        return stat["time_median"], stat["time_q1"], stat["time_q3"]
    if panel == "time_all":  # failed trials at the time they spent (OMPL's: its limit)
        return stat["time_all_median"], stat["time_all_median"], stat["time_all_median"]
    if panel == "margin":
        return stat["true_margin_median"], stat["true_margin_q1"], stat["true_margin_q3"]
    if panel == "success":
        return stat["success"], stat["success_lo"], stat["success_hi"]
    if panel == "execution":
        return stat["execution_success"], stat["execution_lo"], stat["execution_hi"]
    if panel == "reached":  # executions that reached the goal over every trial: an unsolved plan is a failure
        return RATE(round(stat["execution_success"] * stat["executed"]) if stat["executed"] else 0, stat["trials"])
    if panel == "clean":  # solved paths that pass the ground-truth re-check
        return RATE(round(stat["correct"] * stat["solved"]) if stat["solved"] else 0, stat["solved"])
    raise ValueError(panel)


def provenance(db: str) -> dict:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        commits = sorted({r[0] for r in conn.execute("SELECT DISTINCT git_commit FROM runs")} - {None})
        devices = sorted({r[0] for r in conn.execute("SELECT DISTINCT device FROM runs")} - {None})
        hosts = sorted({r[0] for r in conn.execute("SELECT DISTINCT hostname FROM experiments")} - {None})
    finally:
        conn.close()
    return dict(git_commits=commits, devices=devices, hostnames=hosts)


def draw(name: str, db: str, stats: list[dict], out: str, also: str | None = None) -> str:
    """One figure of a sweep's statistics (and of the database ``also``, whose rows are among ``stats``); returns its path."""
    x, panels = FIGURES.get(name, (None, ("success", "time")))
    params = _params(stats)
    if x is None or (x != "experiment" and x not in params):
        x = next((p for p in params if len({s[p] for s in stats}) > 1), "experiment")
    wide = x == "experiment"  # bars per scene: one panel a row
    fig, axes = plt.subplots(len(panels) if wide else 1, 1 if wide else len(panels),
                             figsize=(10.0, 3.0 * len(panels)) if wide else (max(3.6 * len(panels), 8.0), 3.4), squeeze=False)
    axes = axes.T if wide else axes
    planners = list(dict.fromkeys(s["planner"] for s in stats))
    if x == "experiment":  # bars per scene
        scenes = list(dict.fromkeys(s["experiment"] for s in stats))
        w = 0.8 / len(planners)
        for ax, panel in zip(axes[0], panels):
            for i, p in enumerate(planners):
                pts = [next((_point(s, panel) for s in stats if s["planner"] == p and s["experiment"] == sc),
                            (math.nan,) * 3) for sc in scenes]
                v = np.array(pts, float)
                ax.bar(np.arange(len(scenes)) + i * w, v[:, 0], w, label=p,
                       yerr=[v[:, 0] - v[:, 1], v[:, 2] - v[:, 0]], capsize=2)
            ax.set_xticks(np.arange(len(scenes)) + w * (len(planners) - 1) / 2, scenes, rotation=90, fontsize=6)
            ax.set(ylabel=PANELS[panel][0])
            if panel == "margin":
                ax.axhline(0.0, color="k", lw=0.8)
            else:
                ax.set_ylim(-0.05, 1.05)
    else:
        for ax, panel in zip(axes[0], panels):
            for p in planners:
                rows = sorted((s for s in stats if s["planner"] == p), key=lambda s: s[x])
                xs = [s[x] for s in rows]
                v = np.array([_point(s, panel) for s in rows], float)
                ax.plot(xs, v[:, 0], marker="o", label=p)
                ax.fill_between(xs, v[:, 1], v[:, 2], alpha=0.2)
            label, log = PANELS[panel]
            ax.set(xlabel=x, ylabel=label)
            if log:
                ax.set_yscale("log")
            elif panel != "margin":
                ax.set_ylim(-0.05, 1.05)
    axes[0][0].legend(fontsize=7)
    n = sum(s["trials"] for s in stats)
    dbs = os.path.relpath(db, ROOT) + (f" and {os.path.relpath(also, ROOT)}" if also else "")
    fig.suptitle(f"sweep {name}: {n} trials, {dbs}", fontsize=9)
    fig.tight_layout()
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"sweep_{name}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _params(stats) -> list[str]:
    """The parameter columns of the statistics rows."""
    return [k for k in stats[0] if k not in COLUMNS]


def _clean(v):
    """JSON-safe: NaN as null."""
    return None if isinstance(v, float) and math.isnan(v) else v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="sweep names (default: every experiments/results/*.db)")
    ap.add_argument("--results", default=RESULTS)
    ap.add_argument("--docs", default=DOCS)
    args = ap.parse_args(argv)
    names = args.names or sorted(f[:-3] for f in os.listdir(args.results) if f.endswith(".db"))
    for name in names:
        db = os.path.join(args.results, f"{name}.db")
        params, runs = load_runs(db)
        if not runs:
            print(f"{db}: no runs", file=sys.stderr)
            continue
        stats = summarise(params, runs)
        with open(os.path.join(args.results, f"{name}.json"), "w") as fh:
            json.dump(dict(db=os.path.relpath(db, ROOT), **provenance(db),
                           stats=[{k: _clean(v) for k, v in s.items()} for s in stats]), fh, indent=1)
        shown, also = stats, None
        if name in COMPANIONS and os.path.exists(os.path.join(args.results, f"{COMPANIONS[name][0]}.db")):
            other, label = COMPANIONS[name]
            also = os.path.join(args.results, f"{other}.db")
            o_params, o_runs = load_runs(also)
            shown = stats + [dict(s, planner=f"{s['planner']} ({label})") for s in summarise(o_params, o_runs)]
        print(draw(name, db, shown, args.docs, also))
    return 0


if __name__ == "__main__":
    sys.exit(main())
