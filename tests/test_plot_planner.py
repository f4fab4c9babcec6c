"""The plan-time curves of benchmarks/plot_planner.py: fractions over all plans, unsolved ones never reached."""

import importlib.util
import json
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("plot_planner", os.path.join(ROOT, "benchmarks", "plot_planner.py"))
plot_planner = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(plot_planner)


def _rows():
    times = [(0.9, True), (0.3, True), (5.0, False), (0.6, True)]
    return [dict(scene="s", outliers=o, plan_time_s=t, solved=ok) for o in (0.0, 0.2) for t, ok in times]


def test_solved_within_counts_unsolved_plans_in_the_total_only():
    rows = [r for r in _rows() if r["outliers"] == 0.0]
    t, frac = plot_planner.solved_within(rows)
    np.testing.assert_array_equal(t, [0.3, 0.6, 0.9])
    np.testing.assert_array_equal(frac, [0.25, 0.5, 0.75])
    g = plot_planner.groups(_rows())
    assert list(g) == [("s", 0.0), ("s", 0.2)] and all(len(v) == 4 for v in g.values())


def test_main_writes_the_figure(tmp_path):
    res = tmp_path / "bench_planner_x.json"
    res.write_text(json.dumps(dict(device="cpu (cpu), 2 CPU cores", trials=_rows())))
    out = tmp_path / "cdf.png"
    plot_planner.main([str(res), "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
