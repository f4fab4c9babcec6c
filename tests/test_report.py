"""``vmrrt report``: its statistics equal a hand-computed example; tables and figures are written."""

import csv
import math

import pytest

from conftest import FLAGSHIP
from vmrrt.app import cli
from vmrrt.app.db import RUN_NAMES, Database
from vmrrt.app.report import report, wilson
from vmrrt.app.sweep import load_sweep

SWEEP = f"""
name = "hand"
scenes = ["{FLAGSHIP}"]
seeds = 4
run = "plan+execute"
[grid]
margin_px = [10.0, 20.0]
"""

# margin 10 px, four trials: (solved, time, jacobian error, correct, violations, rollouts, success fraction)
HAND = [(1, 1.0, 0.1, 1, 0, 2, 1.0), (1, 2.0, 0.2, 1, 0, 2, 0.5), (1, 4.0, 0.4, 0, 2, 1, 0.0),
        (0, 9.0, None, None, None, 0, None)]
OTHER = [(1, 3.0, 0.3, 1, 0, 1, 1.0), (0, 5.0, None, None, None, 0, None), (0, 5.0, None, None, None, 0, None),
         (1, 1.0, 0.3, 1, 0, 1, 1.0)]


def _row(seed, solved, t, jerr, correct, viol, executed, success):
    row = dict.fromkeys(RUN_NAMES)
    row.update(seed=seed, solved=solved, time=t, jacobian_error=jerr, correct_solution=correct,
               gt_violation_count=viol, executed=executed, execution_success=success, status=6 if solved else 4,
               wall_time=t)
    return row


@pytest.fixture
def hand_db(tmp_path):
    spec = tmp_path / "hand.toml"
    spec.write_text(SWEEP)
    sw = load_sweep(spec)
    trials = sw.trials()
    db = tmp_path / "hand.db"
    with Database(db) as store:
        exps, planners = store.prepare(sw, trials)
        for t in trials:
            values = (HAND if t.params == (("margin_px", 10.0),) else OTHER)[t.seed]
            row = _row(t.seed, *values)
            if t.params == (("margin_px", 10.0),) and values[5]:
                row["min_true_occlusion_margin_px"] = (5.0, 1.0, 3.0)[t.seed]  # the three executed trials
            assert store.write(t.id, exps[t.cell], planners[(t.planner, t.estimator)], row)
    return db


def test_wilson_against_tables():
    # 3 of 4 and 3 of 5 at 95 %: [0.3006, 0.9544] and [0.2307, 0.8824] (Wilson 1927; e.g. Newcombe 1998, method 3)
    assert wilson(3, 4) == pytest.approx((0.3006, 0.9544), abs=1e-4)
    assert wilson(3, 5) == pytest.approx((0.2307, 0.8824), abs=1e-4)
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert all(math.isnan(v) for v in wilson(0, 0))
    # every trial a success: the interval ends exactly at 1 and holds the rate (30 of 30 once gave 0.9999999999999999)
    for n in (1, 7, 30, 150, 540):
        lo, hi = wilson(n, n)
        assert hi == 1.0 and lo < 1.0
        assert wilson(0, n)[0] == 0.0


def test_report_statistics_equal_the_hand_computed_example(hand_db, tmp_path):
    out = tmp_path / "rep"
    r = report(hand_db, str(out))
    s = next(x for x in r["stats"] if x["margin_px"] == 10.0)
    assert s["planner"] == "vmrrt_tukey" and s["experiment"] == "wam_occlusion" and s["trials"] == 4
    assert s["solved"] == 3 and s["success"] == 0.75
    assert (s["success_lo"], s["success_hi"]) == pytest.approx((0.3006, 0.9544), abs=1e-4)
    # plan time over the solved trials 1, 2, 4 s: median 2, quartiles (linear) 1.5 and 3
    assert (s["time_median"], s["time_q1"], s["time_q3"]) == pytest.approx((2.0, 1.5, 3.0))
    # every trial's time, the unsolved one's 9 s too (OMPL's convention): 1, 2, 4, 9 s, median 3
    assert s["time_all_median"] == pytest.approx(3.0)
    assert (s["jacobian_error_median"], s["jacobian_error_q1"], s["jacobian_error_q3"]) == pytest.approx((0.2, 0.15, 0.3))
    assert s["correct"] == pytest.approx(2 / 3) and s["violations"] == 2
    # rollouts 2 + 2 + 1 with successes 2 + 1 + 0: 3 of 5
    assert s["executed"] == 5 and s["execution_success"] == pytest.approx(0.6)
    assert (s["execution_lo"], s["execution_hi"]) == pytest.approx((0.2307, 0.8824), abs=1e-4)
    # smallest true occlusion margins of the executed trials 5, 1, 3 px: median 3, quartiles 2 and 4
    assert (s["true_margin_median"], s["true_margin_q1"], s["true_margin_q3"]) == pytest.approx((3.0, 2.0, 4.0))
    names = {p.rsplit("/", 1)[-1] for p in r["files"]}
    assert {"report.md", "report.csv", "margin_px.png"} <= names
    with open(out / "report.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and float(rows[0]["time_median"]) == 2.0
    md = (out / "report.md").read_text()
    assert "| vmrrt_tukey | wam_occlusion | 10 | 4 | 75% [0.301, 0.954] | 2 [1.5, 3] | 3 |" in md


def test_report_command(hand_db, tmp_path, capsys):
    assert cli.main(["report", str(hand_db), "--out", str(tmp_path / "o")]) == 0
    assert "report.md" in capsys.readouterr().out
    assert cli.main(["report", str(tmp_path / "none.db")]) == 2
    assert "no database" in capsys.readouterr().err


def test_experiment_figures_script(hand_db, tmp_path):
    """``experiments/figures.py`` writes the statistics JSON and the figure of a sweep database."""
    import importlib.util
    import json
    import os
    import shutil

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "figures.py")
    spec = importlib.util.spec_from_file_location("experiment_figures", path)
    figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(figures)
    results, docs = tmp_path / "results", tmp_path / "docs"
    results.mkdir()
    shutil.copy(hand_db, results / "margin.db")
    assert figures.main(["--results", str(results), "--docs", str(docs)]) == 0
    data = json.loads((results / "margin.json").read_text())
    assert data["db"].endswith("margin.db") and data["git_commits"] == [] and len(data["stats"]) == 2
    s = next(x for x in data["stats"] if x["margin_px"] == 10.0)
    assert s["success"] == 0.75 and s["time_median"] == 2.0 and s["execution_success"] == pytest.approx(0.6)
    assert (docs / "sweep_margin.png").stat().st_size > 10_000
