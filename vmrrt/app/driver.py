"""``vmrrt.sweep``: the driver of a sweep. It alone writes the database, one transaction per trial.

Order: the sweep file is checked whole (``load_sweep``), generated scenes are built, the experiments
and planner rows are added, the trials already stored are skipped, the rest are cut into groups
and handed to the executor; every finished trial is committed as it comes back. A driver killed at
any moment loses at most the trials in flight; rerunning the same command resumes.

Progress: a bar (trials done, failed, rate, time left) on a terminal; plain lines otherwise.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from vmrrt.app.db import Database, Status
from vmrrt.app.executors import EXECUTORS, execute
from vmrrt.app.sweep import Sweep, load_sweep, materialise

FAILED = (int(Status.CRASH), int(Status.INVALID_START), int(Status.INVALID_GOAL))


@dataclasses.dataclass(frozen=True)
class SweepSummary:
    """What one call of ``sweep`` did.

    Attributes:
      db:      the database path
      trials:  trials in the sweep
      skipped: already stored before this call
      ran:     run and stored by this call
      failed:  of those, crashed or invalid problems
      seconds: wall time of this call
    """

    db: str
    trials: int
    skipped: int
    ran: int
    failed: int
    seconds: float


class _Progress:
    """tqdm on a terminal; otherwise a plain line per finished group."""

    def __init__(self, name: str, total: int, stream):
        self.name, self.total, self.stream = name, total, stream
        self.done = self.failed = 0
        self.t0 = time.perf_counter()
        self.bar = None
        if total and getattr(stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=name, unit="trial", file=stream)

    def update(self, n: int, failed: int):
        self.done += n
        self.failed += failed
        if self.bar is not None:
            self.bar.set_postfix(failed=self.failed)
            self.bar.update(n)
            return
        dt = time.perf_counter() - self.t0
        rate = self.done / dt if dt > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        print(f"sweep {self.name}: {self.done}/{self.total} trials, {self.failed} failed, {rate:.2f} trials/s, "
              f"{left:.0f} s left", file=self.stream, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def default_db(sweep: Sweep) -> str:
    return os.path.join("results", f"{sweep.name}.db")


def sweep(spec, db: str | None = None, *, executor: str = "local", workers: int | None = None,
          address: str | None = None, progress=sys.stderr) -> SweepSummary:
    """Runs (or resumes) a sweep into an OMPL benchmark database.

    Args:
      spec:     a sweep file path or a ``Sweep``
      db:       the SQLite file (default ``results/<name>.db``)
      executor: "local", "process" or "ray" (``vmrrt.app.executors``), or a function of the list of
                groups yielding each group's [(trial id, row), ...] (another executor)
      workers:  processes or Ray CPUs (default: the CPU count)
      address:  a Ray cluster's address (None: a local Ray)
      progress: stream for the progress bar or lines, None for silence

    Returns:
      ``SweepSummary``.
    """
    t0 = time.perf_counter()
    sw = spec if isinstance(spec, Sweep) else load_sweep(spec)
    if not callable(executor) and executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; expected one of {', '.join(EXECUTORS)}")
    if workers is not None and int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    path = db or default_db(sw)
    with Database(path) as store:
        scenes = materialise(sw, os.path.join(os.path.dirname(os.path.abspath(path)), f"{sw.name}-scenes"))
        trials = sw.trials(scenes)
        experiments, planners = store.prepare(sw, trials)
        stored = store.done()
        todo = [t for t in trials if t.id not in stored]
        by_id = {t.id: t for t in todo}
        bar = _Progress(sw.name, len(todo), progress) if progress is not None else None
        ran = failed = 0
        try:
            groups = sw.groups(todo)
            results = executor(groups) if callable(executor) else execute(groups, executor, workers, address)
            for rows in results:
                bad = 0
                for tid, row in rows:
                    t = by_id[tid]
                    if store.write(tid, experiments[t.cell], planners[(t.planner, t.estimator)], row):
                        ran += 1
                        bad += row["status"] in FAILED
                failed += bad
                if bar is not None:
                    bar.update(len(rows), bad)
        finally:
            if bar is not None:
                bar.close()
    return SweepSummary(db=path, trials=len(trials), skipped=len(trials) - len(todo), ran=ran, failed=failed,
                        seconds=time.perf_counter() - t0)


__all__ = ["SweepSummary", "default_db", "sweep"]
