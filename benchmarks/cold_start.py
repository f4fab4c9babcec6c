"""Cold start: wall time from a fresh process to its first flagship plan (``vmrrt plan``), with an empty
persistent compilation cache, then a second process on the cache the first one filled, then a third that plans
a generated variant (``vmrrt.world.scenegen``, seed 0) on that cache: the variant's programs are the flagship's
(its scene numbers are arguments), so it too should compile nothing.

  python benchmarks/cold_start.py                       # flagship, seed 0 -> results/cold_start_<device>.json
  python benchmarks/cold_start.py --scene-only --out /tmp/cs.json   # tiny: load and check a scene

Each process runs ``vmrrt plan SCENE --seed 0 --json PATH`` (``vmrrt.app.cli.main``, the command's own
entry point) inside ``python -c`` so that it can also print its compile count and cache hits when it
ends; the wall time is taken here, around the whole process (interpreter start, imports, compiling,
planning). The cache is a temporary folder (``VMRRT_CACHE_DIR``), never the user's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_io  # noqa: E402

sys.path.insert(0, results_io.ROOT)

ROOT = results_io.ROOT
FLAGSHIP = os.path.join("scenes", "wam_occlusion.xml")

_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from vmrrt.app.cli import main
import_s = time.perf_counter() - t0
rc = main(sys.argv[1:])
from vmrrt.compile_cache import cache_dir, cache_hits
from vmrrt.model_free.compile_clock import compile_count, compile_seconds
print("COLD " + json.dumps(dict(rc=rc, import_s=import_s, in_process_s=time.perf_counter() - t0, compiles=compile_count(),
                                cache_hits=cache_hits(), compiled=compile_count() - cache_hits(),
                                compile_span_s=compile_seconds(), cache_dir=str(cache_dir()))))
"""


def measure(scene_only: bool = False, scene: str = FLAGSHIP, seed: int = 0) -> tuple[dict, list[dict]]:
    """(settings, rows): one row per process, fresh (empty cache) then second (the cache the first filled)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="vmrrt-cold-") as tmp:
        cache = os.path.join(tmp, "cache")
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
        env.update({"VMRRT_CACHE_DIR": cache, "PYTHONPATH": ROOT + os.pathsep + env.get("PYTHONPATH", "")})
        runs = [("fresh process, empty cache", scene), ("second process, persistent cache", scene)]
        if not scene_only:
            from vmrrt.world import scenegen

            variant, _ = scenegen.generate(0, os.path.join(tmp, "variants"))
            runs.append(("third process, a generated variant, persistent cache", variant.path))
        for n, (name, path) in enumerate(runs):
            plan_json = os.path.join(tmp, f"plan{n}.json")
            argv = ["scene", path] if scene_only else ["plan", path, "--seed", str(seed), "--json", plan_json]
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", _CHILD, *argv], cwd=ROOT, env=env, capture_output=True,
                                 text=True)
            wall = time.perf_counter() - t0
            if out.returncode != 0:
                raise RuntimeError(f"vmrrt {' '.join(argv)} failed:\n{out.stderr[-3000:]}")
            child = json.loads(next(l for l in out.stdout.splitlines() if l.startswith("COLD "))[5:])
            row = dict(process=name, command="vmrrt " + " ".join(argv[:3 if scene_only else 4]), wall_s=wall, **child,
                       cache_files=len(os.listdir(cache)) if os.path.isdir(cache) else 0)
            if not scene_only:
                with open(plan_json) as fh:
                    plan = json.load(fh)
                row.update({k: plan.get(k) for k in ("solved", "plan_time_s", "compile_time_s", "rounds",
                                                     "measurements", "waypoints")})
            rows.append(row)
            print(f"  {name}: {wall:.1f} s wall, {child['compiled']} programs compiled, {child['cache_hits']} loaded"
                  + ("" if scene_only else f", solved={row['solved']}"), flush=True)
    settings = dict(scene=scene, seed=seed, work="scene" if scene_only else "plan",
                    timing="wall time of the whole process, measured by the parent")
    return settings, rows


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene-only", action="store_true", help="load a scene instead of planning (tiny)")
    p.add_argument("--out", default=None, help="result file (default benchmarks/results/cold_start_<device>.json)")
    a = p.parse_args(argv)
    begun = results_io.start()
    settings, rows = measure(a.scene_only)
    path = a.out or os.path.join(results_io.RESULTS, f"cold_start_{results_io.device_tag()}.json")
    print("wrote", results_io.write(path, results_io.result("cold_start", settings, rows, begun)))
    return path


if __name__ == "__main__":
    main()
