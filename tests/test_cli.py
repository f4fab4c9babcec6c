"""The vmrrt command: one-line errors and exit status 2 for bad input; scene checking."""

import json
import subprocess
import sys
import types

import pytest

from conftest import FLAGSHIP
from vmrrt.app import cli


@pytest.fixture
def vmrrt(capsys):
    """Run the command in this process; returns (returncode, stdout, stderr)."""
    def run(*args):
        try:
            code = cli.main(list(args))
        except SystemExit as e:
            code = e.code
        out = capsys.readouterr()
        return types.SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)
    return run


@pytest.mark.parametrize("args, message", [
    (("plan", FLAGSHIP, "--outliers", "2"), "--outliers: must be in [0, 1]"),
    (("plan", FLAGSHIP, "--noise", "-1"), "--noise: must be >= 0"),
    (("run", FLAGSHIP, "--rollouts", "0"), "--rollouts: must be >= 1"),
    (("plan", FLAGSHIP, "--estimator", "median"), "invalid choice: 'median'"),
    (("scene", "/no/such/file.xml"), "does not exist"),
    (("plan", "/no/such/file.xml"), "does not exist"),
    (("frobnicate",), "invalid choice"),
    (("run", FLAGSHIP, "--direct", "--plan", "p.npz"), "do not give --plan"),
    (("plan", FLAGSHIP, "--seeds", "5-2"), "--seeds: must be a range A-B with 0 <= A <= B"),
    (("plan", FLAGSHIP, "--seeds", "a-b"), "--seeds: must be a seed range A-B"),
    (("plan", FLAGSHIP, "--seeds", "0-3", "--out", "p.npz"), "--out saves one plan"),
])
def test_bad_input_is_one_line_and_exit_2(vmrrt, args, message):
    r = vmrrt(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vmrrt: error:") and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_scene_prints_spec(vmrrt):
    r = vmrrt("scene", FLAGSHIP)
    assert r.returncode == 0
    assert "ntarget=4, nobstacle=8" in r.stdout and "image_size=(640, 480)" in r.stdout


def test_installed_command_fails_without_traceback():
    r = subprocess.run([sys.executable, "-m", "vmrrt", "scene", "/no/such/file.xml"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().startswith("vmrrt: error:") and "Traceback" not in r.stderr


def test_plan_seeds_plans_one_batch_and_writes_a_json_array(vmrrt, tmp_path):
    out = tmp_path / "plans.json"
    r = vmrrt("plan", FLAGSHIP, "--seeds", "0-7", "--outliers", "0.2", "--noise", "0.5", "--json", str(out))
    assert r.returncode in (0, None), r.stderr
    assert "/8 solved in" in r.stdout
    plans = json.loads(out.read_text())
    assert [p["seed"] for p in plans] == list(range(8)) and all(p["mode"] == "device" for p in plans)
    assert sum(p["solved"] for p in plans) >= 7, [p["failure_reason"] for p in plans]
    assert len({p["batch_time_s"] for p in plans}) == 1
