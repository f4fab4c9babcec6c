"""``benchmarks/run.py --smoke``: every benchmark of the suite runs at tiny sizes and writes the one
JSON layout (no timing is asserted), so that none of them can rot."""

import importlib.util
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
_spec = importlib.util.spec_from_file_location("bench_run", os.path.join(ROOT, "benchmarks", "run.py"))
bench_run = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_run)

LAYOUT = {"benchmark", "commit", "dirty", "time", "device", "device_count", "host", "versions", "load_average",
          "settings", "rows"}


def test_smoke_runs_every_benchmark(tmp_path):
    written = bench_run.main(["--smoke", "--out", str(tmp_path)])
    assert set(written) == set(bench_run.BENCHES)
    for name, path in written.items():
        with open(path) as fh:
            obj = json.load(fh)
        assert set(obj) == LAYOUT, (name, set(obj) ^ LAYOUT)
        assert obj["benchmark"] == name and obj["settings"]["smoke"] is True
        assert obj["rows"] and all(isinstance(r, dict) for r in obj["rows"])
        assert obj["versions"]["jax"] and len(obj["load_average"]["start"]) == 3
        assert isinstance(obj["commit"], str) and isinstance(obj["dirty"], bool)
    fits = json.load(open(written["fits"]))["rows"]
    assert {r["kernel"] for r in fits} == {"tukey", "huber_irls_reference"}
    assert {r["obstacle_missing"] for r in fits} == {0.0, 0.3}
    cold = json.load(open(written["cold_start"]))["rows"]
    assert [r["process"] for r in cold] == ["fresh process, empty cache", "second process, persistent cache"]
    assert all(r["rc"] == 0 and r["cache_hits"] == 0 for r in cold)  # smoke: a scene check, nothing compiled
    plan = json.load(open(written["planner"]))["rows"]
    assert len(plan) == 1 and plan[0]["rounds"] >= 1


def test_profile_round_maps_a_round_to_its_parts(tmp_path):
    spec = importlib.util.spec_from_file_location("profile_round", os.path.join(ROOT, "benchmarks", "profile_round.py"))
    profile_round = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(profile_round)
    obj = json.load(open(profile_round.main(["--rounds", "1", "--warm", "1", "--out", str(tmp_path / "p.json")])))
    assert set(obj) == LAYOUT and obj["settings"]["slots"] == 1 and obj["settings"]["wall_ms_per_round"] > 0
    parts = {r["part"]: r for r in obj["rows"] if "function" not in r}
    assert {"fits", "edge checks", "nearest node and kNN"} <= set(parts)  # the trace's kernels found their sources
    assert abs(sum(r["share"] for r in parts.values()) - 1.0) < 1e-6


def test_synthetic_gaps_only_obstacle_points():
    q, y = bench_run.synthetic(2000, seed=3, missing=0.3)
    gone = ~np.isfinite(y.reshape(2000, 12, 2)).all(-1)
    assert not gone[:, : bench_run.NT].any()
    assert abs(gone[:, bench_run.NT :].mean() - 0.3) < 0.02
