"""Programs kept on disk as traced programs (``vmrrt.exported``): a later process runs them without tracing
them, with the same results; a changed signature, the cache turned off, or an argument known only by its
identity fall back to plain ``jax.jit``; an unreadable file is traced again."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt import compile_cache, exported
from vmrrt.exported import exported_jit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_traced = []


@exported_jit(static_argnums=(0,))
def _affine(scale: float, x, key):
    _traced.append(scale)
    return {"y": x * scale + jax.random.uniform(key, x.shape), "n": jnp.sum(x > 0)}


def test_a_second_call_reads_the_file_and_equals_plain_jit(tmp_path):
    session = compile_cache.cache_dir()
    compile_cache.enable(tmp_path)
    try:
        x, key = jnp.arange(6.0) - 2.0, jax.random.key(3)
        _traced.clear()
        out = _affine(2.0, x, key)
        files = sorted(p.suffix for p in (tmp_path / "exported").iterdir())
        assert files == [".bin", ".tree"] and _traced == [2.0]
        ref = _affine.jitted(2.0, x, key)
        np.testing.assert_array_equal(out["y"], ref["y"])
        assert int(out["n"]) == int(ref["n"]) == 3
        _affine(2.0, x + 1.0, key)  # same signature: neither traced nor written again
        assert _traced == [2.0, 2.0]  # (the second trace is plain jit's reference above)
        _affine(3.0, x, key)  # another static value: its own file
        assert len(list((tmp_path / "exported").glob("*.bin"))) == 2
    finally:
        compile_cache.enable(session)


def test_identity_only_arguments_and_cache_off_use_plain_jit(tmp_path):
    class Opaque:  # hashable by its identity: no key that means the same in another process
        pass

    @exported_jit(static_argnums=(0,))
    def f(tag, x):
        return x + 1

    @exported_jit()
    def h(x, fn):
        return fn(x)

    session = compile_cache.cache_dir()
    compile_cache.enable(tmp_path)
    try:
        bins = lambda: sorted(p.name.split("-")[0] for p in (tmp_path / "exported").glob("*.bin"))  # noqa: E731
        assert int(f(Opaque(), jnp.int32(1))) == 2
        assert int(h(jnp.int32(1), jax.tree_util.Partial(lambda v: v * 3))) == 3  # a lambda: no stable name
        assert not (tmp_path / "exported").exists()
        assert int(f(1, jnp.int32(1))) == 2  # keyed by a value: kept
        assert bins() == ["f"]
        compile_cache.enable(None)
        assert int(f(2, jnp.int32(1))) == 2
        assert bins() == ["f"]  # off: nothing written
    finally:
        compile_cache.enable(session)


def test_a_damaged_file_is_traced_again(tmp_path):
    @exported_jit(static_argnums=(0,))
    def g(k, x):
        return x * k

    session = compile_cache.cache_dir()
    compile_cache.enable(tmp_path)
    try:
        g(2, jnp.ones(3))
        blob = next((tmp_path / "exported").glob("g-*.bin"))
        blob.write_bytes(b"not a program")

        @exported_jit(static_argnums=(0,))
        def g(k, x):  # noqa: F811 - the same function in a new process: nothing loaded yet
            return x * k

        np.testing.assert_array_equal(g(2, jnp.ones(3)), 2 * np.ones(3))
        assert blob.read_bytes() != b"not a program"  # written again
    finally:
        compile_cache.enable(session)


def test_source_hash_covers_every_module():
    h = exported.source_hash()
    assert len(h) == 64 and h == exported.source_hash()


_PLAN = """
import json, sys, numpy as np, vmrrt
from vmrrt.model_free.compile_clock import TRACES
scene = vmrrt.load_scene("scenes/wam_occlusion.xml")
st = vmrrt.PlannerSettings(max_rounds=6, batch=8, fit_slots=8, connect_slots=4, connect_fit_slots=2,
                           memory_capacity=2048, tree_capacity=256, prefill_centres=8, smooth_steps=2)
p = vmrrt.plan(scene, seed=1, outlier_ratio=0.2, noise_px=0.5, settings=st)
print(json.dumps(dict(traces=dict(TRACES), rounds=p.rounds, samples=p.samples, measurements=p.measurements,
                      q=np.asarray(p.q).tolist(), sizes=np.asarray(p.tree_sizes).tolist())))
"""


def test_a_second_process_plans_without_tracing_the_plan(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update({compile_cache.ENV: str(tmp_path), "PYTHONPATH": ROOT + os.pathsep + env.get("PYTHONPATH", "")})

    def run():
        out = subprocess.run([sys.executable, "-c", _PLAN], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["traces"].get("plan", 0) == 1
    assert second["traces"].get("plan", 0) == 0, second["traces"]  # read from disk, not traced
    assert {k: v for k, v in second.items() if k != "traces"} == {k: v for k, v in first.items() if k != "traces"}
