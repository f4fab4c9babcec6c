"""The persistent compilation cache (``vmrrt.compile_cache``): a second process loads every program a
first one compiled, ``VMRRT_CACHE_DIR`` moves the cache, ``VMRRT_CACHE_DIR=`` turns it off, and the test
process itself uses its session's fresh folder; ``prune`` keeps the folder under ``VMRRT_CACHE_MAX_MB``. Each case runs fresh Python processes with the cache in a
temporary folder (the user's cache is never touched). The program is small on purpose (a robust-fit call
and a validity check on a tiny memory, a few seconds to compile); ``benchmarks/cold_start.py`` measures
the same on the flagship plan of ``vmrrt plan``."""

import json
import os
import subprocess
import sys
import tempfile
import time

import pytest

from vmrrt import compile_cache
from vmrrt.app.executors import compilation_cache_dir

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# vmrrt kernels a plan compiles too (a robust fit and a validity check), at tiny sizes.
_PROGRAM = """
import json, jax, numpy as np, vmrrt
from vmrrt.compile_cache import cache_dir, cache_hits
from vmrrt.model_free.compile_clock import compile_count
rng = np.random.default_rng(0)
q = rng.uniform(-0.1, 0.1, (64, 4)).astype(np.float32)
y = (320.0 + q @ rng.normal(size=(4, 24)) * 300.0).astype(np.float32)
memory = vmrrt.Memory.create(128, 4, 24).add(q, y)
est = vmrrt.estimate_jacobians(memory, q[:8], y[:8], exclude=np.arange(8), k=12, estimator="ls",
                               key=jax.random.key(1))
spec = vmrrt.Spec(q_low=(-3.0,) * 4, q_high=(3.0,) * 4, image_size=(640, 480), ntarget=4, nobstacle=8)
ok = vmrrt.check_points(spec, q[:8], y[:8], J=est.J, margin_px=5.0)
print(json.dumps(dict(compiles=compile_count(), hits=cache_hits(), dir=str(cache_dir()),
                      J=np.asarray(est.J).round(3).tolist(), valid=np.asarray(ok.valid).tolist())))
"""


def _run(env_update):
    env = {k: v for k, v in os.environ.items() if k not in (compile_cache.ENV, "JAX_COMPILATION_CACHE_DIR")}
    env.update(env_update, PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", _PROGRAM], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _files(path):
    return sorted(os.listdir(path)) if os.path.isdir(path) else []


def test_the_test_process_uses_a_fresh_session_folder():
    session = os.environ[compile_cache.ENV]
    assert os.path.basename(session).startswith("vmrrt-test-jax-cache-")
    assert os.path.dirname(os.path.abspath(session)) == os.path.abspath(tempfile.gettempdir())
    assert str(compile_cache.cache_dir()) == session != str(compile_cache.default_dir())
    assert compilation_cache_dir() == session  # what the sweep executors hand their workers


def test_second_process_compiles_nothing_the_first_compiled(tmp_path):
    cache = str(tmp_path / "cache")
    first = _run({compile_cache.ENV: cache})
    assert first["dir"] == cache and first["hits"] == 0 and first["compiles"] >= 2
    assert len(_files(cache)) >= first["compiles"]  # every program written, however short its compile
    second = _run({compile_cache.ENV: cache})
    assert second["hits"] == second["compiles"] == first["compiles"], (first["compiles"], second)
    assert second["J"] == first["J"] and second["valid"] == first["valid"]


def test_default_folder_and_empty_value_turns_it_off(tmp_path):
    home = tmp_path / "xdg"
    default = _run({"XDG_CACHE_HOME": str(home)})  # unset: the user cache folder
    assert default["dir"] == str(home / "vmrrt" / "jax")
    assert _files(default["dir"]), "nothing written to the default cache folder"
    off_home = tmp_path / "off"
    for _ in range(2):  # off twice: the second compiles everything again
        off = _run({"XDG_CACHE_HOME": str(off_home), compile_cache.ENV: ""})
        assert off["dir"] == "None" and off["hits"] == 0 and off["compiles"] == default["compiles"]
        assert off["J"] == default["J"]
    assert not off_home.exists()  # nothing written anywhere under the default place


def _aged(path, size, age_s):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_prune_deletes_the_least_recently_used_files_beyond_the_bound(tmp_path):
    old = _aged(tmp_path / "jit_a-cache", 400, 300)
    older_exported = _aged(tmp_path / "exported" / "plan-1.bin", 300, 400)
    new = _aged(tmp_path / "jit_b-cache", 500, 10)
    newest_exported = _aged(tmp_path / "exported" / "plan-2.bin", 200, 1)
    assert compile_cache.prune(tmp_path, 1000) == 700  # 1400 bytes: the two oldest go, oldest first
    assert not old.exists() and not older_exported.exists() and new.exists() and newest_exported.exists()
    assert compile_cache.prune(tmp_path, 1000) == 0  # within the bound: nothing more
    assert compile_cache.prune(tmp_path, 0) == 700 and not any(p.is_file() for p in tmp_path.rglob("*"))


def test_enable_prunes_its_folder_to_the_bound_and_names_a_bad_bound(tmp_path, monkeypatch):
    session = compile_cache.cache_dir()
    folder = tmp_path / "cache"
    stale = _aged(folder / "jit_old-cache", 3 * 2**20, 3600)
    fresh = _aged(folder / "jit_new-cache", 2**20, 1)
    monkeypatch.setenv(compile_cache.MAX_ENV, "2")
    try:
        assert compile_cache.enable(folder) == folder
        assert fresh.exists() and not stale.exists()
        monkeypatch.setenv(compile_cache.MAX_ENV, "lots")
        with pytest.raises(ValueError, match="VMRRT_CACHE_MAX_MB must be a size in MiB, got 'lots'"):
            compile_cache.max_bytes()
        monkeypatch.setenv(compile_cache.MAX_ENV, "-1")
        with pytest.raises(ValueError, match=">= 0"):
            compile_cache.max_bytes()
    finally:
        monkeypatch.delenv(compile_cache.MAX_ENV)
        compile_cache.enable(session)
    assert compile_cache.cache_dir() == session
