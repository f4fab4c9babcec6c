"""The results store: SQLite in OMPL's benchmark schema, which Planner Arena opens unchanged.

Tables, as OMPL's ``ompl_benchmark_statistics.py`` makes them: ``experiments`` (OMPL's 12 columns
``id, name, totaltime, timelimit, memorylimit, runcount, version, hostname, cpuinfo, date, seed, setup``,
then one column per swept parameter), ``plannerConfigs`` (``id, name, settings``), ``runs`` (``id,
experimentid, plannerid``, then ``RUN_COLUMNS``: OMPL's attribute names where they exist, vmrrt's
figures beside them), ``progress`` and ``enums`` (``status``: OMPL's ``PlannerStatus``; ``outcome``:
``vmrrt.world.grade.Outcome``). Bookkeeping: ``vmrrt_trials`` (trial id -> run id, the resume key),
``vmrrt_experiments`` and ``vmrrt_planners`` (keys of the rows above).

Only the driver writes. Each finished trial is one transaction (its ``runs`` row, its
``vmrrt_trials`` row, its experiment's ``totaltime``): a process killed at any moment, SIGKILL
included, leaves every trial either wholly stored or absent, and a trial id is stored at most once.
"""

from __future__ import annotations

import datetime
import enum
import json
import os
import platform
import socket
import sqlite3

from vmrrt.app.provenance import vmrrt_version
from vmrrt.world.grade import Outcome

EXPERIMENT_COLUMNS = ("id", "name", "totaltime", "timelimit", "memorylimit", "runcount", "version", "hostname",
                      "cpuinfo", "date", "seed", "setup")

# (name, SQL type); OMPL's names and types first (Benchmark.cpp: "time REAL", "status ENUM", "solved BOOLEAN", ...)
RUN_COLUMNS = (
    ("time", "REAL"),                      # plan time, s (compilation excluded)
    ("solved", "BOOLEAN"),                 # a path was found (NULL: the direct baseline plans nothing)
    ("status", "ENUM"),                    # OMPL PlannerStatus
    ("seed", "INTEGER"),
    ("iterations", "INTEGER"),             # planner rounds (vmrrt)
    ("graph_states", "INTEGER"),           # tree nodes
    ("solution_length", "REAL"),           # joint-space path length, rad
    ("solution_segments", "INTEGER"),
    ("correct_solution", "BOOLEAN"),       # the path passes the dense ground-truth re-check
    ("simplification_time", "REAL"),       # OMPL's path simplification, s
    ("collision_checks", "INTEGER"),       # validity queries (OMPL peers)
    ("compile_time", "REAL"),              # s
    ("wall_time", "REAL"),                 # the whole trial in its worker, s
    ("measurements", "INTEGER"),           # camera readings taken to plan
    ("exploratory_motions", "INTEGER"),
    ("outliers_detected", "INTEGER"),
    ("jacobian_error", "REAL"),            # median relative Frobenius error of the waypoint target Jacobians
    ("gt_violations", "TEXT"),             # ground-truth violations of the path, comma-separated ('' none)
    ("gt_violation_count", "INTEGER"),
    ("min_fov_margin_px", "REAL"),         # predicted along the path
    ("min_occlusion_margin_px", "REAL"),
    ("failure_reason", "TEXT"),
    ("executed", "INTEGER"),               # servo rollouts executed
    ("execution_success", "REAL"),         # fraction of them that succeeded (ground truth)
    ("outcome", "ENUM"),                   # Outcome of rollout 0
    ("final_error_px", "REAL"),
    ("min_true_occlusion_margin_px", "REAL"),
    ("min_true_fov_margin_px", "REAL"),
    ("occlusion_events", "INTEGER"),
    ("joint_limit_violations", "INTEGER"),
    ("device", "TEXT"),
    ("vmrrt_version", "TEXT"),
    ("git_commit", "TEXT"),
)
RUN_NAMES = tuple(n for n, _ in RUN_COLUMNS)
TIMING_COLUMNS = ("time", "simplification_time", "compile_time", "wall_time")


class Status(enum.IntEnum):
    """OMPL's ``ompl::base::PlannerStatus::StatusType`` (its ``status`` enum in the database)."""

    UNKNOWN = 0
    INVALID_START = 1
    INVALID_GOAL = 2
    UNRECOGNIZED_GOAL_TYPE = 3
    TIMEOUT = 4
    APPROXIMATE_SOLUTION = 5
    EXACT_SOLUTION = 6
    CRASH = 7
    ABORT = 8
    INFEASIBLE = 9


_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS experiments
  (id INTEGER PRIMARY KEY AUTOINCREMENT, name VARCHAR(512), totaltime REAL, timelimit REAL, memorylimit REAL,
   runcount INTEGER, version VARCHAR(128), hostname VARCHAR(1024), cpuinfo TEXT, date DATETIME, seed VARCHAR(24),
   setup TEXT);
CREATE TABLE IF NOT EXISTS plannerConfigs
  (id INTEGER PRIMARY KEY AUTOINCREMENT, name VARCHAR(512) NOT NULL, settings TEXT);
CREATE TABLE IF NOT EXISTS enums (name VARCHAR(512), value INTEGER, description TEXT, PRIMARY KEY (name, value));
CREATE TABLE IF NOT EXISTS runs
  (id INTEGER PRIMARY KEY AUTOINCREMENT, experimentid INTEGER, plannerid INTEGER,
   {", ".join(f"{n} {t}" for n, t in RUN_COLUMNS)},
   FOREIGN KEY (experimentid) REFERENCES experiments(id) ON DELETE CASCADE,
   FOREIGN KEY (plannerid) REFERENCES plannerConfigs(id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS progress
  (runid INTEGER, time REAL, PRIMARY KEY (runid, time), FOREIGN KEY (runid) REFERENCES runs(id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS vmrrt_trials (trial TEXT PRIMARY KEY, runid INTEGER NOT NULL UNIQUE REFERENCES runs(id));
CREATE TABLE IF NOT EXISTS vmrrt_experiments (key TEXT PRIMARY KEY, experimentid INTEGER NOT NULL UNIQUE);
CREATE TABLE IF NOT EXISTS vmrrt_planners (key TEXT PRIMARY KEY, plannerid INTEGER NOT NULL UNIQUE);
"""


def _cpuinfo() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        return f"{names[0]} x {len(names)}" if names else platform.processor()
    except OSError:
        return platform.processor()


def planner_config_name(planner: str, estimator: str) -> str:
    """The ``plannerConfigs.name`` of a planner and estimator, e.g. ``vmrrt_tukey``, ``ompl-oracle``."""
    return planner if estimator == "-" else f"{planner}_{estimator}"


class Database:
    """An OMPL benchmark database, opened (and created) for one driver.

    Args:
      path:     the SQLite file (its folder is created)
      readonly: open an existing database to read it only (no schema, no writes)
    """

    def __init__(self, path, readonly: bool = False):
        self.path = os.fspath(path)
        if readonly:
            if not os.path.isfile(self.path):
                raise ValueError(f"no database at {self.path}")
            self.conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, isolation_level=None)
            return
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self.conn = sqlite3.connect(self.path, isolation_level=None)  # transactions are explicit
        self.conn.execute("PRAGMA foreign_keys = ON")
        self.conn.execute("PRAGMA synchronous = FULL")
        self.conn.executescript("BEGIN IMMEDIATE;" + _SCHEMA + "COMMIT;")  # executescript runs its own transaction
        with self.transaction():
            for name, members in (("status", Status), ("outcome", Outcome)):
                self.conn.executemany("INSERT OR IGNORE INTO enums VALUES (?, ?, ?)",
                                      [(name, int(m), m.name.replace("_", " ").lower()) for m in members])

    def close(self):
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def transaction(self):
        """``with db.transaction():`` one BEGIN IMMEDIATE ... COMMIT (ROLLBACK on an exception)."""
        conn = self.conn

        class _Tx:
            def __enter__(self):
                conn.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, *_):
                conn.execute("ROLLBACK" if exc_type else "COMMIT")

        return _Tx()

    # ---- setup: one experiment row per scene x cell, one planner row per planner x estimator ----

    def _columns(self, table: str) -> list[str]:
        return [r[1] for r in self.conn.execute(f"PRAGMA table_info({table})")]

    def prepare(self, sweep, trials) -> tuple[dict, dict]:
        """Adds the experiments and plannerConfigs rows the trials need (one transaction).

        Returns:
          ({trial.cell: experiment id}, {(planner, estimator): planner config id})
        """
        experiments, planners = {}, {}
        with self.transaction():
            have = self._columns("experiments")
            for name in sweep.parameter_names():
                if name not in have:
                    kind = "TEXT" if any(isinstance(v, str) for k, vs in sweep.grid if k == name for v in vs) else "REAL"
                    self.conn.execute(f"ALTER TABLE experiments ADD {name} {kind}")
            runcount = len(sweep.seeds)
            seeds = ",".join(str(s) for s in sweep.seeds)
            for t in trials:
                if t.cell in experiments:
                    continue
                key = json.dumps([sweep.name, t.scene_name, t.run, t.params])
                row = self.conn.execute("SELECT experimentid FROM vmrrt_experiments WHERE key = ?", (key,)).fetchone()
                if row is None:
                    names = ["name", "totaltime", "timelimit", "memorylimit", "runcount", "version", "hostname", "cpuinfo",
                             "date", "seed", "setup"] + [k for k, _ in t.params]
                    values = [t.scene_name, 0.0, t.time_limit, 0.0, runcount, f"vmrrt {vmrrt_version()}",
                              socket.gethostname(), _cpuinfo(), datetime.datetime.now().isoformat(" ", "seconds"),
                              seeds, sweep.text] + [v for _, v in t.params]
                    cur = self.conn.execute(f"INSERT INTO experiments ({', '.join(names)}) VALUES "
                                            f"({', '.join('?' * len(names))})", values)
                    self.conn.execute("INSERT INTO vmrrt_experiments VALUES (?, ?)", (key, cur.lastrowid))
                    row = (cur.lastrowid,)
                else:  # the same cell run again, on more seeds perhaps (``--seeds N`` first, then all)
                    self.conn.execute("UPDATE experiments SET runcount = ?, seed = ? WHERE id = ? AND runcount < ?",
                                      (runcount, seeds, row[0], runcount))
                experiments[t.cell] = row[0]
            for t in trials:
                pk = (t.planner, t.estimator)
                if pk in planners:
                    continue
                settings = dict(t.settings)
                if t.estimator != "-":
                    settings["estimator"] = t.estimator
                key = json.dumps([t.planner, t.estimator, t.run, sorted(settings.items()), t.rollouts, t.time_limit])
                row = self.conn.execute("SELECT plannerid FROM vmrrt_planners WHERE key = ?", (key,)).fetchone()
                if row is None:
                    text = json.dumps(dict(settings=settings, run=t.run, rollouts=t.rollouts, time_limit=t.time_limit),
                                      sort_keys=True)
                    cur = self.conn.execute("INSERT INTO plannerConfigs (name, settings) VALUES (?, ?)",
                                            (planner_config_name(t.planner, t.estimator), text))
                    self.conn.execute("INSERT INTO vmrrt_planners VALUES (?, ?)", (key, cur.lastrowid))
                    row = (cur.lastrowid,)
                planners[pk] = row[0]
        return experiments, planners

    # ---- trials ----

    def done(self) -> set[str]:
        """Ids of the trials stored."""
        return {r[0] for r in self.conn.execute("SELECT trial FROM vmrrt_trials")}

    def write(self, trial_id: str, experiment_id: int, planner_id: int, row: dict) -> bool:
        """Stores one finished trial in its own transaction; False (nothing written) when already stored."""
        missing = [n for n in RUN_NAMES if n not in row]
        extra = [n for n in row if n not in RUN_NAMES]
        if missing or extra:
            raise ValueError(f"a run row must have exactly the columns RUN_COLUMNS; missing {missing}, unknown {extra}")
        with self.transaction():
            if self.conn.execute("SELECT 1 FROM vmrrt_trials WHERE trial = ?", (trial_id,)).fetchone():
                return False
            names = ["experimentid", "plannerid", *RUN_NAMES]
            cur = self.conn.execute(f"INSERT INTO runs ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                                    [experiment_id, planner_id, *(row[n] for n in RUN_NAMES)])
            self.conn.execute("INSERT INTO vmrrt_trials VALUES (?, ?)", (trial_id, cur.lastrowid))
            self.conn.execute("UPDATE experiments SET totaltime = totaltime + ? WHERE id = ?",
                              (float(row["wall_time"] or 0.0), experiment_id))
        return True

    def rows(self) -> dict[str, dict]:
        """Every stored trial: {trial id: {planner, estimator-free experiment fields, run columns}}."""
        params = self._columns("experiments")[len(EXPERIMENT_COLUMNS):]
        cols = ", ".join([f"r.{n}" for n in RUN_NAMES] + ["p.name", "e.name"] + [f"e.{p}" for p in params])
        q = (f"SELECT t.trial, {cols} FROM vmrrt_trials t JOIN runs r ON r.id = t.runid "
             "JOIN plannerConfigs p ON p.id = r.plannerid JOIN experiments e ON e.id = r.experimentid")
        out = {}
        for rec in self.conn.execute(q):
            names = [*RUN_NAMES, "planner", "experiment", *params]
            out[rec[0]] = dict(zip(names, rec[1:]))
        return out


__all__ = ["Database", "EXPERIMENT_COLUMNS", "RUN_COLUMNS", "RUN_NAMES", "Status", "TIMING_COLUMNS", "planner_config_name"]
