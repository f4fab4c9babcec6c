"""``vmrrt report DB``: tables and figures from a sweep database.

One row per planner configuration and parameter point (the experiment's name and its parameter
columns): trials, plan success with its 95 % Wilson interval, median and interquartile range of the
plan time and of the Jacobian error, the fraction of solved paths that pass the ground-truth re-check,
execution success (mean over the trials that were executed) with its Wilson interval over the
rollouts, ground-truth violations, and the median and interquartile range of the smallest true
occlusion margin of the executed trials (px, ground truth along the servo's motion). Written as ``report.md`` and ``report.csv``; figures
``<parameter>.png`` (success and plan time against each parameter that takes several values, one
line per planner configuration).

Quantiles are numpy's default (linear interpolation between order statistics).
"""

from __future__ import annotations

import csv
import math
import os
import sqlite3

import numpy as np

from vmrrt.app.db import EXPERIMENT_COLUMNS

Z95 = 1.959963984540054  # two-sided 95 % normal quantile

COLUMNS = ("planner", "experiment", "trials", "solved", "success", "success_lo", "success_hi", "time_median",
           "time_q1", "time_q3", "time_all_median", "correct", "violations", "jacobian_error_median", "jacobian_error_q1",
           "jacobian_error_q3", "executed", "execution_success", "execution_lo", "execution_hi",
           "true_margin_median", "true_margin_q1", "true_margin_q3")


def wilson(successes: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (nan, nan for n = 0).

    References:
      E. B. Wilson, *Probable inference*, JASA 1927.
    """
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    # exact at the ends (p = 1 gives c + h = 1 up to rounding, which put 1 outside its own interval)
    lo = 0.0 if successes <= 0 else max(0.0, c - h)
    hi = 1.0 if successes >= n else min(1.0, c + h)
    return lo, hi


def _quartiles(x) -> tuple[float, float, float]:
    x = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if not len(x):
        return math.nan, math.nan, math.nan
    q1, m, q3 = np.percentile(x, [25, 50, 75])
    return float(m), float(q1), float(q3)


def load_runs(path) -> tuple[list[str], list[dict]]:
    """(parameter names, one dict per run with its planner name, experiment name and parameters)."""
    if not os.path.isfile(path):
        raise ValueError(f"no database at {path}")
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        cols = [r[1] for r in conn.execute("PRAGMA table_info(experiments)")]
        if cols[: len(EXPERIMENT_COLUMNS)] != list(EXPERIMENT_COLUMNS):
            raise ValueError(f"{path} is not an OMPL benchmark database (experiments columns {cols[:12]})")
        params = cols[len(EXPERIMENT_COLUMNS):]
        run_cols = [r[1] for r in conn.execute("PRAGMA table_info(runs)")][3:]
        sel = ", ".join([f"r.{c}" for c in run_cols] + ["p.name", "e.name"] + [f"e.{p}" for p in params])
        rows = conn.execute(f"SELECT {sel} FROM runs r JOIN plannerConfigs p ON p.id = r.plannerid "
                            "JOIN experiments e ON e.id = r.experimentid ORDER BY r.id").fetchall()
    except sqlite3.DatabaseError as e:
        raise ValueError(f"{path}: {e}") from None
    finally:
        conn.close()
    names = [*run_cols, "planner", "experiment", *params]
    return params, [dict(zip(names, r)) for r in rows]


def summarise(params: list[str], runs: list[dict]) -> list[dict]:
    """The statistics of each (planner, experiment, parameters) group, in order of first appearance."""
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["planner"], r["experiment"], *(r[p] for p in params)), []).append(r)
    out = []
    for key, rs in groups.items():
        n = len(rs)
        solved = sum(1 for r in rs if r.get("solved"))
        lo, hi = wilson(solved, n)
        tm, t1, t3 = _quartiles(r["time"] for r in rs if r.get("solved"))
        # OMPL's convention for comparing planners of unequal success: every run's time, a failed one at what it
        # spent (its time limit, for OMPL), so a planner cannot look fast by failing the hard problems
        ta = _quartiles(r["time"] for r in rs)[0]
        jm, j1, j3 = _quartiles(r.get("jacobian_error") for r in rs)
        paths = [r for r in rs if r.get("solved")]
        correct = sum(1 for r in paths if r.get("correct_solution"))
        ex = [r for r in rs if (r.get("executed") or 0) > 0]
        rollouts = sum(r["executed"] for r in ex)
        ok = sum(r["execution_success"] * r["executed"] for r in ex)
        elo, ehi = wilson(ok, rollouts)
        mm, m1, m3 = _quartiles(r.get("min_true_occlusion_margin_px") for r in ex)
        row = dict(planner=key[0], experiment=key[1], trials=n, solved=solved, success=solved / n, success_lo=lo,
                   success_hi=hi, time_median=tm, time_q1=t1, time_q3=t3, time_all_median=ta,
                   correct=correct / len(paths) if paths else math.nan,
                   violations=sum(r.get("gt_violation_count") or 0 for r in rs),
                   jacobian_error_median=jm, jacobian_error_q1=j1, jacobian_error_q3=j3, executed=rollouts,
                   execution_success=ok / rollouts if rollouts else math.nan, execution_lo=elo, execution_hi=ehi,
                   true_margin_median=mm, true_margin_q1=m1, true_margin_q3=m3)
        row.update(zip(params, key[2:]))
        out.append(row)
    return out


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def markdown(params: list[str], stats: list[dict]) -> str:
    head = ["planner", "scene", *params, "trials", "plan success [95 % CI]", "time s median [IQR]",
            "time s median, all trials", "GT-clean paths", "violations", "Jacobian error median [IQR]", "rollouts", "execution success [95 % CI]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stats:
        cells = [s["planner"], s["experiment"], *(_fmt(s[p]) for p in params), str(s["trials"]),
                 f"{s['success']:.0%} [{_fmt(s['success_lo'])}, {_fmt(s['success_hi'])}]",
                 f"{_fmt(s['time_median'])} [{_fmt(s['time_q1'])}, {_fmt(s['time_q3'])}]",
                 _fmt(s["time_all_median"]), _fmt(s["correct"]), str(s["violations"]),
                 f"{_fmt(s['jacobian_error_median'])} [{_fmt(s['jacobian_error_q1'])}, {_fmt(s['jacobian_error_q3'])}]",
                 str(s["executed"]),
                 f"{_fmt(s['execution_success'])} [{_fmt(s['execution_lo'])}, {_fmt(s['execution_hi'])}]"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figures(params: list[str], stats: list[dict], out: str) -> list[str]:
    """One PNG per parameter with several numeric values: success (with Wilson bars) and median plan time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for p in params:
        values = sorted({s[p] for s in stats if isinstance(s[p], (int, float))})
        if len(values) < 2:
            continue
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
        for planner in dict.fromkeys(s["planner"] for s in stats):
            rows = {}
            for s in stats:  # pool the other parameters and scenes at each value of p
                if s["planner"] == planner and s[p] in values:
                    rows.setdefault(s[p], []).append(s)
            xs = sorted(rows)
            n = [sum(r["trials"] for r in rows[x]) for x in xs]
            k = [sum(r["solved"] for r in rows[x]) for x in xs]
            ci = [wilson(ki, ni) for ki, ni in zip(k, n)]
            y = [ki / ni for ki, ni in zip(k, n)]
            a.errorbar(xs, y, yerr=[[max(yi - c[0], 0.0) for yi, c in zip(y, ci)], [max(c[1] - yi, 0.0) for yi, c in zip(y, ci)]],
                       marker="o", capsize=3, label=planner)
            tm = [np.nanmedian([r["time_median"] for r in rows[x]]) if any(math.isfinite(r["time_median"])
                  for r in rows[x]) else math.nan for x in xs]
            b.plot(xs, tm, marker="o", label=planner)
        a.set(xlabel=p, ylabel="plan success (95 % Wilson)", ylim=(-0.05, 1.05))
        b.set(xlabel=p, ylabel="median plan time, s", yscale="log")
        a.legend(fontsize=8)
        fig.tight_layout()
        path = os.path.join(out, f"{p}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def report(db, out: str | None = None) -> dict:
    """Writes ``report.md``, ``report.csv`` and the figures of a database to ``out`` (default: beside it).

    Returns:
      {"stats": [...], "files": [paths]}.
    """
    params, runs = load_runs(os.fspath(db))
    if not runs:
        raise ValueError(f"{db} holds no runs")
    stats = summarise(params, runs)
    out = out or os.path.splitext(os.fspath(db))[0] + "-report"
    os.makedirs(out, exist_ok=True)
    md, cs = os.path.join(out, "report.md"), os.path.join(out, "report.csv")
    with open(md, "w") as fh:
        fh.write(markdown(params, stats))
    with open(cs, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*COLUMNS[:2], *params, *COLUMNS[2:]])
        w.writeheader()
        w.writerows(stats)
    return dict(stats=stats, files=[md, cs, *figures(params, stats, out)])


__all__ = ["COLUMNS", "load_runs", "markdown", "report", "summarise", "wilson"]
