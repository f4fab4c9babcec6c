"""A sweep driver whose executor replays the rows of a finished sweep (the SIGKILL test's child).

  python tests/sweep_replay.py SWEEP.toml DB REFERENCE.db

The driver, the database and the resume logic are the real ones; only the trials' rows come from
REFERENCE.db (rows a real executor computed), so the child can be killed many times cheaply. Each
transaction prints "tx" at BEGIN and holds ``HOLD_S`` before COMMIT, so that kills land inside
transactions too.
"""

import sys
import time

from vmrrt.app import db as dbmod
from vmrrt.app.driver import sweep
from vmrrt.app.sweep import load_sweep

HOLD_S = 0.05
GAP_S = 0.02


def replay(reference: str):
    with dbmod.Database(reference, readonly=True) as store:
        ref = store.rows()
    names = dbmod.RUN_NAMES

    def executor(groups):
        for g in groups:
            time.sleep(GAP_S)
            yield [(t.id, {n: ref[t.id][n] for n in names}) for t in g]

    return executor


def announced_transactions():
    """Each write transaction prints "tx" when it begins and holds ``HOLD_S`` before its COMMIT (its rows
    written, not yet committed), so that the parent can kill the driver inside one."""
    original = dbmod.Database.transaction

    def transaction(self):
        tx = original(self)

        class Held:
            def __enter__(self):
                tx.__enter__()
                print("tx", flush=True)

            def __exit__(self, *exc):
                if exc[0] is None:
                    time.sleep(HOLD_S)
                return tx.__exit__(*exc)

        return Held()

    dbmod.Database.transaction = transaction


if __name__ == "__main__":
    spec, path, reference = sys.argv[1:4]
    announced_transactions()
    print("ready", flush=True)
    sweep(load_sweep(spec), path, executor=replay(reference), progress=None)
    print("done", flush=True)
