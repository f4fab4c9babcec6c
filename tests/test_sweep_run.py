"""Sweeps end to end: the three executors give the same rows, Planner Arena's loader opens the
database, and a sweep killed with SIGKILL at random moments resumes to exactly the rows of an
uninterrupted run.

The sweep is small and real: OMPL's RRTConnect checking ground truth (``ompl-oracle``) on the
flagship, 3 seeds x 2 safety margins, stopping on a count of validity checks (reproducible). Budget:
about 1-2 minutes on 2 cores, most of it the fresh worker processes' imports and compilations.
"""

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from conftest import FLAGSHIP
from sweep_replay import HOLD_S
from vmrrt.app import trials
from vmrrt.app.db import RUN_NAMES, TIMING_COLUMNS, Database, Status
from vmrrt.app.driver import sweep

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SWEEP = f"""
name = "oracle-tiny"
scenes = ["{FLAGSHIP}"]
seeds = 3
run = "plan"
planners = ["ompl-oracle"]
group = 2
time_limit = 120.0
[grid]
margin_px = [10.0, 14.0]
[settings]
max_rounds = 20
"""
KILLS = 12
VMRRT_SWEEP = f"""
name = "vmrrt-tiny"
scenes = ["{FLAGSHIP}"]
seeds = 2
run = "plan+execute"
group = 2
[grid]
outlier_ratio = [0.2]
noise_px = [0.5]
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
    return env


def _stable(rows: dict) -> dict:
    """Rows without their timings, and without the source commit (a commit made while the test runs
    changes it between the reference and a later run, rightly)."""
    drop = (*TIMING_COLUMNS, "git_commit")
    return {tid: {k: v for k, v in r.items() if k not in drop} for tid, r in rows.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted local sweep: (sweep file, database, rows)."""
    d = tmp_path_factory.mktemp("sweep")
    spec = d / "oracle.toml"
    spec.write_text(SWEEP)
    db = d / "local.db"
    s = sweep(str(spec), str(db), executor="local", progress=None)
    assert s.trials == 6 and s.ran == 6 and s.skipped == 0
    with Database(db) as store:
        rows = store.rows()
    return spec, db, rows


def test_local_rows_are_real(reference):
    _, _, rows = reference
    assert len(rows) == 6
    for r in rows.values():
        assert set(RUN_NAMES) <= set(r)
        assert r["solved"] == 1 and r["correct_solution"] == 1 and r["gt_violations"] == ""  # the oracle's paths
        assert r["collision_checks"] > 0 and r["time"] > 0 and r["planner"] == "ompl-oracle"
    assert {r["margin_px"] for r in rows.values()} == {10.0, 14.0}
    assert sorted(r["seed"] for r in rows.values()) == [0, 0, 1, 1, 2, 2]


def test_vmrrt_plans_a_group_in_one_call_and_executes(tmp_path, monkeypatch):
    """vmrrt's trials of a group go to ``plan_cell`` together; a group that raises is retried trial by
    trial, so that only the failing trial is stored as failed; solved plans are executed and graded."""
    spec = tmp_path / "vmrrt.toml"
    spec.write_text(VMRRT_SWEEP)
    calls, original = [], trials.plan_cell

    def plan_cell(scene, seeds, **kw):
        calls.append(list(seeds))
        if 1 in seeds:
            raise ValueError("goal features are not all seen (injected for seed 1)")
        return original(scene, seeds, **kw)

    monkeypatch.setattr(trials, "plan_cell", plan_cell)
    s = sweep(str(spec), str(tmp_path / "vmrrt.db"), progress=None)
    assert s.ran == 2 and s.failed == 1
    assert calls == [[0, 1], [0], [1]]
    with Database(tmp_path / "vmrrt.db") as store:
        rows = {r["seed"]: r for r in store.rows().values()}
    bad = rows.pop(1)
    assert bad["status"] == Status.INVALID_GOAL and bad["solved"] == 0 and "injected" in bad["failure_reason"]
    for r in rows.values():
        assert r["planner"] == "vmrrt_tukey" and r["solved"] == 1 and r["status"] == Status.EXACT_SOLUTION
        assert r["iterations"] > 0 and r["measurements"] > 0 and r["time"] > 0 and r["solution_length"] > 0
        assert 0 < r["jacobian_error"] < 1 and r["correct_solution"] in (0, 1)
        assert r["executed"] == 1 and r["execution_success"] in (0.0, 1.0) and r["outcome"] is not None
        assert r["final_error_px"] is not None and r["device"] and r["git_commit"]


def test_rerun_skips_everything(reference):
    spec, db, rows = reference
    s = sweep(str(spec), str(db), progress=None)
    assert s.ran == 0 and s.skipped == 6
    with Database(db) as store:
        assert store.rows() == rows


@pytest.mark.parametrize("executor", ["process", "ray"])
def test_executors_give_the_same_rows(reference, tmp_path, executor, monkeypatch):
    spec, _, rows = reference
    db = tmp_path / f"{executor}.db"
    # left to themselves the workers would ask for one JAX device per core; they take this process's count
    monkeypatch.delenv("VMRRT_CPU_DEVICES", raising=False)
    s = sweep(str(spec), str(db), executor=executor, workers=2, progress=None)
    assert s.ran == 6
    with Database(db) as store:
        assert _stable(store.rows()) == _stable(rows)


def test_planner_arena_loader_opens_the_database(reference):
    from plannerarena.database import load_database

    _, db, _ = reference
    data = load_database(str(db))
    assert data["problem_names"] == ["wam_occlusion"]
    assert data["parameters"] == ["margin px"]  # Planner Arena shows names with spaces
    assert set(data["planner_configs"]["planner"].to_list()) == {"ompl-oracle"}
    for attr in ("time", "solved", "status", "seed", "correct solution", "collision checks", "gt violations"):
        assert attr in data["attributes"]
    assert data["runs"].height == 6
    assert set(data["enums"]["name"].cast(str).to_list()) == {"status", "outcome"}


def _integrity(db) -> dict:
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        runs = conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        trials = conn.execute("SELECT COUNT(*), COUNT(DISTINCT trial), COUNT(DISTINCT runid) FROM vmrrt_trials").fetchone()
        orphans = conn.execute("SELECT COUNT(*) FROM runs WHERE id NOT IN (SELECT runid FROM vmrrt_trials)").fetchone()[0]
        return dict(runs=runs, trials=trials, orphans=orphans)
    finally:
        conn.close()


def _kill_sometime(child, rng) -> bool:
    """SIGKILL the replaying driver at a random moment: a random time after its start, or inside its
    1st-4th write transaction (after its rows are written, before COMMIT). False if it ended first."""
    if rng.random() < 0.3:
        time.sleep(rng.uniform(0.0, 0.15))
    else:
        want, seen = rng.randint(1, 4), 0
        while seen < want:
            line = child.stdout.readline()
            if not line or line.strip() == "done":
                return False
            seen += line.strip() == "tx"
        time.sleep(rng.uniform(0.0, 0.8 * HOLD_S))
    if child.poll() is not None:
        return False
    child.send_signal(signal.SIGKILL)
    child.wait()
    return True


def test_sigkill_at_random_moments_then_resume(reference, tmp_path):
    """The driver, killed >= 10 times (some inside a write transaction), then resumed: exact rows."""
    spec, ref_db, rows = reference
    db = tmp_path / "killed.db"
    journal = str(db) + "-journal"
    rng = random.Random(17)
    cmd = [sys.executable, os.path.join(HERE, "sweep_replay.py"), str(spec), str(db), str(ref_db)]
    kills = inside = 0
    for _ in range(3 * KILLS):
        if kills == KILLS:
            break
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=_env())
        assert child.stdout.readline().strip() == "ready"
        if not _kill_sometime(child, rng):
            child.communicate(timeout=120)
            continue
        kills += 1
        inside += os.path.exists(journal) and os.path.getsize(journal) > 0  # a hot journal: killed mid-write
        if os.path.exists(db):
            c = _integrity(db)  # opening rolls a hot journal back, as the next driver's open does
            assert c["orphans"] == 0 and c["trials"][0] == c["trials"][1] == c["trials"][2] == c["runs"]
    assert kills == KILLS, kills
    assert inside >= 3, f"only {inside} kills landed inside a write transaction"
    c = _integrity(db)
    assert c["runs"] < 6, "the killed drivers stored everything: the resume below tests nothing"
    out = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=120)
    assert out.returncode == 0 and "done" in out.stdout, out.stderr
    c = _integrity(db)
    assert c["runs"] == 6 and c["trials"] == (6, 6, 6) and c["orphans"] == 0
    with Database(db) as store:
        assert store.rows() == rows  # every column, the replayed timings included


def test_sigkill_of_the_real_command_then_resume(reference, tmp_path):
    """``vmrrt sweep`` itself (local executor) killed once after its first stored trial, then resumed."""
    spec, _, rows = reference
    db = tmp_path / "real.db"
    cmd = [sys.executable, "-m", "vmrrt", "sweep", str(spec), "--db", str(db)]
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    deadline = time.time() + 300
    while time.time() < deadline and child.poll() is None:
        if os.path.exists(db) and _integrity(db)["runs"] >= 1:
            break
        time.sleep(0.05)
    time.sleep(random.Random(3).uniform(0.0, 0.5))
    assert child.poll() is None, "the sweep finished before it could be killed"
    child.send_signal(signal.SIGKILL)
    child.wait()
    c = _integrity(db)
    assert 1 <= c["runs"] < 6 and c["orphans"] == 0
    r = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{6 - c['runs']} trials run" in r.stdout
    with Database(db) as store:
        assert _stable(store.rows()) == _stable(rows)


def test_plan_cell_plans_one_a_call_on_a_cpu_and_in_one_batch_elsewhere(monkeypatch):
    """On a CPU a batched call plans slower per plan than single calls (``trials.plan_cell``): the group's seeds
    go to ``vmrrt.plan`` one by one, in order; on an accelerator to one ``vmrrt.plan_batch``."""
    calls = []
    monkeypatch.setattr(trials.simulate, "plan", lambda scene, seed, **kw: calls.append(("plan", seed, kw)) or seed)
    monkeypatch.setattr(trials.simulate, "plan_batch",
                        lambda scene, seeds, **kw: calls.append(("batch", seeds, kw)) or list(seeds))
    kw = dict(outlier_ratio=0.2, noise_px=0.5, settings=None)
    monkeypatch.setattr(trials.jax, "default_backend", lambda: "cpu")
    assert trials.plan_cell(FLAGSHIP, [3, 5], **kw) == [3, 5]
    assert calls == [("plan", 3, kw), ("plan", 5, kw)]
    calls.clear()
    monkeypatch.setattr(trials.jax, "default_backend", lambda: "gpu")
    assert trials.plan_cell(FLAGSHIP, [3, 5], **kw) == [3, 5]
    assert calls == [("batch", [3, 5], kw)]
