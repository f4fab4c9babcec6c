"""A sweep driver whose executor replays the rows of a finished sweep (the SIGKILL test's child).

  python tests/sweep_replay.py SWEEP.toml DB REFERENCE.db

The driver, the database and the resume logic are the real ones; only the trials' rows come from
REFERENCE.db (rows a real executor computed), so the child can be killed many times cheaply. Each
transaction holds for ``HOLD_S`` after BEGIN, so that kills land inside transactions too.
"""

import sqlite3
import sys
import time

from vmrrt.app import db as dbmod
from vmrrt.app.driver import sweep
from vmrrt.app.sweep import load_sweep

HOLD_S = 0.03
GAP_S = 0.02


def replay(reference: str):
    ref = dbmod.Database(reference).rows()
    names = dbmod.RUN_NAMES

    def executor(groups):
        for g in groups:
            time.sleep(GAP_S)
            yield [(t.id, {n: ref[t.id][n] for n in names}) for t in g]

    return executor


def slow_transactions():
    original = dbmod.Database.transaction

    def transaction(self):
        tx = original(self)

        class Held:
            def __enter__(self):
                tx.__enter__()
                time.sleep(HOLD_S)

            def __exit__(self, *exc):
                return tx.__exit__(*exc)

        return Held()

    dbmod.Database.transaction = transaction


if __name__ == "__main__":
    spec, path, reference = sys.argv[1:4]
    sqlite3.connect(reference).close()
    slow_transactions()
    print("ready", flush=True)
    sweep(load_sweep(spec), path, executor=replay(reference), progress=None)
    print("done", flush=True)
