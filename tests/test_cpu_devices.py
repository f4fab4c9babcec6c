"""One JAX device per CPU core (``vmrrt.cpu_devices``): asked for when vmrrt is imported before JAX, so that a
batch of plans shards over the cores; ``VMRRT_CPU_DEVICES`` sets the count, and JAX imported first or a count
already in ``XLA_FLAGS`` is left alone."""

import json
import os
import subprocess
import sys

import pytest

from vmrrt import cpu_devices

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_PROGRAM = """
import json, os, sys
if sys.argv[1] == "jax-first":
    import jax
import vmrrt, jax
from vmrrt.model_free.planner import batch
print(json.dumps(dict(devices=jax.local_device_count(), flags=os.environ.get("XLA_FLAGS", ""),
                      slots=batch.default_slots())))
"""


def _run(mode="vmrrt-first", **env):
    full = {k: v for k, v in os.environ.items() if k not in (cpu_devices.ENV, "XLA_FLAGS")}
    full.update(env, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _PROGRAM, mode], cwd=ROOT, env=full, capture_output=True, text=True,
                         timeout=300)
    return out.returncode, out.stdout.strip().splitlines()[-1] if out.stdout.strip() else "", out.stderr


def test_one_device_per_core_by_default_and_the_batch_takes_a_slot_on_each():
    rc, line, err = _run()
    assert rc == 0, err[-2000:]
    got = json.loads(line)
    n = 1 << (cpu_devices.cores().bit_length() - 1)
    assert got["devices"] == n and got["slots"] == n
    assert (f"{cpu_devices.FLAG}={n}" in got["flags"]) == (n > 1)


def test_the_count_is_an_environment_setting_and_jax_imported_first_is_left_alone():
    rc, line, err = _run(**{cpu_devices.ENV: "1"})
    assert rc == 0, err[-2000:]
    assert json.loads(line) == dict(devices=1, flags="", slots=1)
    rc, line, err = _run("jax-first", **{cpu_devices.ENV: "4"})
    assert rc == 0, err[-2000:]
    assert json.loads(line)["devices"] == 1
    rc, line, err = _run(**{cpu_devices.ENV: "3", "XLA_FLAGS": f"{cpu_devices.FLAG}=4"})  # the user's count wins
    assert rc == 0, err[-2000:]
    assert json.loads(line)["devices"] == 4


def test_configure_adds_the_flag_once_and_names_a_bad_count(monkeypatch):
    monkeypatch.setitem(sys.modules, "jax", sys.modules.get("jax"))
    monkeypatch.setenv(cpu_devices.ENV, "3")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert cpu_devices.configure() is None  # JAX is imported here: nothing to do
    monkeypatch.delitem(sys.modules, "jax")
    assert cpu_devices.configure() == 3
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {cpu_devices.FLAG}=3"
    assert cpu_devices.configure() is None  # set already
    for bad in ("two", "0", "-1", "1.5"):
        monkeypatch.setenv(cpu_devices.ENV, bad)
        with pytest.raises(ValueError, match=f"VMRRT_CPU_DEVICES must be a whole number of devices >= 1, got '{bad}'"):
            cpu_devices.wanted()
