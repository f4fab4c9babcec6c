"""Planner benchmark: plan time (median, p95, after compilation), success with a Wilson interval,
samples per second, cold start; single plans in device or host mode, or batches (plans per second).

  python benchmarks/bench_planner.py --seeds 200 --outliers 0 0.2 [--variants 0] [--workers W]
  python benchmarks/bench_planner.py --no-flagship --variants 4 --variant-seeds 50 --tag variants
  python benchmarks/bench_planner.py --mode host --seeds 20          # host mode (rounds driven from Python)
  python benchmarks/bench_planner.py --batch 16 --seeds 64 --outliers 0.2   # vmrrt.plan_batch, 16 slots

Writes benchmarks/results/bench_planner[_TAG].json and prints a table (with several variants, one
more row per level pools them). Each row of the JSON's
"trials" is one plan with its seed and settings; timings name the device they came from.

``--workers W`` spreads the seeds of each (scene, outlier level) over W processes, each pinned to
its own share of the CPU cores (for success statistics over many seeds on a many-core host); the
per-plan times are then those of one process on ``cores/W`` cores, beside W - 1 others.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import platform
import subprocess
import tempfile
import time

import vmrrt  # before JAX: one JAX device per CPU core (vmrrt.cpu_devices), as the vmrrt command has them

import jax  # noqa: E402, I001
import numpy as np  # noqa: E402
from vmrrt.app.simulate import plan_problem
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner import PlannerSettings, plan_batch_with, plan_with

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.2])
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--variants", type=int, default=0, help="generated scene variants (scenegen seeds 0..N-1) besides the flagship")
    ap.add_argument("--variant-seeds", type=int, default=None, help="seeds per variant and level (default: --seeds)")
    ap.add_argument("--no-flagship", action="store_true", help="only the generated variants")
    ap.add_argument("--max-rounds", type=int, default=None)
    ap.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="PlannerSettings overrides, e.g. --set batch=256 fit_slots=128 (recorded in the JSON)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--workers", type=int, default=1, help="processes sharing the seeds (each pinned to cores/W cores)")
    ap.add_argument("--mode", choices=("device", "host"), default="device", help="single plans: the whole plan in one "
                    "compiled loop (device) or rounds driven from Python (host)")
    ap.add_argument("--batch", type=int, default=0, help="plan the seeds with vmrrt.plan_batch in this many slots")
    ap.add_argument("--cold-rounds", type=int, default=0, help="with --batch: the cold (compiling) call plans the first "
                    "group's problems with this round budget (rounds are a value: the same programs compile) instead "
                    "of other seeds to the end; its time is then compilation and that many rounds")
    ap.add_argument("--problems", type=int, default=0, help="with --batch: problems per plan_batch call (default 4 x the slots)")
    args = ap.parse_args(argv)
    overrides = _overrides(args.set, args.max_rounds)
    st = PlannerSettings(**overrides)
    scenes = [] if args.no_flagship else [os.path.join(ROOT, "scenes", "wam_occlusion.xml")]
    if args.variants:
        from vmrrt.world.scenegen import generate

        tmp = tempfile.mkdtemp()
        scenes += [generate(v, tmp)[0].path for v in range(args.variants)]
    device = (f"{jax.devices()[0].device_kind} ({jax.default_backend()}) x{jax.local_device_count()}, {os.cpu_count()} CPU cores, "
              f"{platform.processor() or platform.machine()}")
    if args.workers > 1:
        device += f"; {args.workers} worker processes, each pinned to {max(1, os.cpu_count() // args.workers)} cores"
        # the spawned workers import vmrrt before they are pinned: one JAX device per core of their share
        os.environ["VMRRT_CPU_DEVICES"] = str(max(1, (os.cpu_count() or 1) // args.workers))
    trials, table = [], []
    for path in scenes:
        scene = vmrrt.load_scene(path)
        n_seeds = args.seeds if scene.name == "wam_occlusion" or args.variant_seeds is None else args.variant_seeds
        for outliers in args.outliers:
            job = (path, outliers, args.noise, overrides, args.mode, args.batch, args.cold_rounds,
                   args.problems or 4 * args.batch)
            if args.workers > 1:
                shares = [(job, list(range(w, n_seeds, args.workers)), w, args.workers) for w in range(args.workers)]
                with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
                    parts = pool.map(_worker, shares)
                cold_s, cold_compile_s = float(np.median([c for c, _, _ in parts])), float(np.median([c for _, c, _ in parts]))
                rows = sorted((r for _, _, rs in parts for r in rs), key=lambda r: r["seed"])
            else:  # every finished plan is written at once (a run cut off keeps its trials)
                meta = dict(device=device, jax=jax.__version__, settings=st.__dict__, summary=table, partial=True)
                cold_s, cold_compile_s, rows = _plans(job, range(n_seeds),
                                                      lambda done: _write(args.tag, dict(meta, trials=trials + done)))
            trials += rows
            table.append(_row(scene.name, outliers, rows, cold_s, cold_compile_s))
            _print(table[-1])
            _write(args.tag, dict(device=device, jax=jax.__version__, commit=_commit(), load_average=os.getloadavg(),
                                  mode=args.mode, batch=args.batch, cold_rounds=args.cold_rounds,
                                  problems_per_call=args.problems or 4 * args.batch, settings=st.__dict__, summary=table,
                                  trials=trials))  # after every level: a cut-off run keeps its rows
    if args.variants > 1:  # the variants pooled per level
        for outliers in args.outliers:
            rows = [r for r in trials if r["scene"].startswith("variant_") and r["outliers"] == outliers]
            levels = [t for t in table if t["scene"].startswith("variant_") and t["outliers"] == outliers]
            table.append(_row(f"{args.variants} variants", outliers, rows, float(np.median([t["cold_start_s"] for t in levels])),
                              float(np.median([t["cold_compile_s"] for t in levels]))))
            _print(table[-1])
        _write(args.tag, dict(device=device, jax=jax.__version__, commit=_commit(), load_average=os.getloadavg(),
                              mode=args.mode, batch=args.batch, settings=st.__dict__, summary=table, trials=trials))


def _commit() -> str:
    """The commit of the vmrrt package that runs: its checkout's HEAD (the checkout the package lies at the top
    of, not this script's, which may differ in an A/B run); "" for a copy outside git, unless ``VMRRT_COMMIT``
    names it (a copy whose .git is absent or stale: results_io.git_state)."""
    if os.environ.get("VMRRT_COMMIT"):
        return os.environ["VMRRT_COMMIT"]
    root = os.path.dirname(os.path.dirname(os.path.abspath(vmrrt.__file__)))
    try:
        top = subprocess.run(["git", "-C", root, "rev-parse", "--show-toplevel"], capture_output=True, text=True).stdout.strip()
        if not top or os.path.realpath(top) != os.path.realpath(root):
            return ""
        return subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def _overrides(pairs: list[str], max_rounds: int | None) -> dict:
    """``NAME=VALUE`` pairs as PlannerSettings keyword arguments, typed by the field's default."""
    out = {} if max_rounds is None else {"max_rounds": max_rounds}
    fields = {f.name: f for f in dataclasses.fields(PlannerSettings)}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name not in fields or not value:
            raise SystemExit(f"--set takes NAME=VALUE with a PlannerSettings field, got {pair!r}")
        default = fields[name].default
        if isinstance(default, bool):
            out[name] = value.lower() in ("1", "true", "yes")
        elif isinstance(default, str):
            out[name] = value
        else:  # int, float, or None (max_samples: int, max_time_s: float)
            out[name] = int(value) if isinstance(default, int) or value.isdigit() else float(value)
    return out


def _row(name: str, outliers: float, rows: list[dict], cold_s: float, cold_compile_s: float) -> dict:
    """One summary row: success with its Wilson interval, plan time of the solved plans, samples/s, device share."""
    ok = [r for r in rows if r["solved"]]
    times = np.array([r["plan_time_s"] for r in ok]) if ok else np.array([np.nan])
    dev = sum(r["device_time_s"] for r in rows)
    tot = sum(r["plan_time_s"] for r in rows)
    batch_s = sum({r.get("batch", 0): r.get("batch_time_s", 0.0) for r in rows}.values())
    return dict(scene=name, outliers=outliers, n=len(rows), solved=len(ok), wilson95=wilson(len(ok), len(rows)),
                median_s=float(np.median(times)), p95_s=float(np.percentile(times, 95)),
                plans_per_s=len(rows) / batch_s if batch_s > 0 else len(rows) / max(tot, 1e-9),
                samples_per_s=sum(r["samples"] for r in rows) / max(dev, 1e-9), device_fraction=dev / max(tot, 1e-9),
                cold_start_s=cold_s, cold_compile_s=cold_compile_s)


def _print(r: dict):
    lo, hi = r["wilson95"]
    print(f"{r['scene']:>16} {r['outliers']:4.0%}  solved {r['solved']:3d}/{r['n']:<3d} [{lo:.2f},{hi:.2f}]  "
          f"median {r['median_s']:.3f} s  p95 {r['p95_s']:.3f} s  {r['plans_per_s']:.2f} plans/s  {r['samples_per_s']:.0f} samples/s  "
          f"device {r['device_fraction']:.0%}  cold {r['cold_start_s']:.1f} s (compile {r['cold_compile_s']:.1f} s)",
          flush=True)


def _plans(job, seeds, on_row=None) -> tuple[float, float, list[dict]]:
    """A cold plan (seed 10000: compilation), then the seeds' plans, one by one or in batches: (cold_s, cold
    compile_s, rows). With a batch and ``cold_rounds``, the cold call is the first group's problems under
    that round budget (the same programs, each problem defined once).

    ``on_row(rows)`` is called with the rows so far after every plan (every batch)."""
    path, outliers, noise, overrides, mode, batch, cold_rounds, per_call = job
    st = PlannerSettings(**overrides)
    scene = vmrrt.load_scene(path)
    observer = world_for(scene, noise, outliers).observer()
    problems = {}

    def problem(seed):
        if seed not in problems:
            problems[seed] = plan_problem(scene, observer, seed, st)
        return dict(problems[seed])

    def one(seed):
        pr = problem(seed)
        return plan_with(observer, scene.spec, pr.pop("start_y"), pr.pop("goal_s"), pr.pop("memory"), settings=st,
                         mode=mode, **pr)

    def many(seeds, settings=st):
        return plan_batch_with(observer, scene.spec, [problem(s) for s in seeds], settings=settings, max_slots=batch)

    t = time.perf_counter()
    if batch and cold_rounds:
        cold = many(list(seeds)[:per_call], st.replace(max_rounds=cold_rounds))[0]
    else:
        cold = many([10_000 + i for i in range(min(per_call, len(seeds)))])[0] if batch else one(10_000)  # a group's shape
    cold_s = time.perf_counter() - t
    rows, seeds = [], list(seeds)
    groups = [seeds[i:i + per_call] for i in range(0, len(seeds), per_call)] if batch else [[s] for s in seeds]
    for g, group in enumerate(groups):
        plans = many(group) if batch else [one(group[0])]
        for seed, p in zip(group, plans):
            rows.append(dict(scene=scene.name, outliers=outliers, seed=seed, solved=p.solved, plan_time_s=p.plan_time_s,
                             device_time_s=p.device_time_s, explore_time_s=p.explore_time_s, rounds=p.rounds,
                             samples=p.samples, measurements=p.measurements, waypoints=p.waypoints, mode=p.mode,
                             batch=g if batch else 0, batch_time_s=p.batch_time_s, failure_reason=p.failure_reason))
        if on_row is not None:
            on_row(rows)
    return cold_s, cold.compile_time_s, rows


def _worker(share) -> tuple[float, float, list[dict]]:
    """One pool process: pinned to its share of the cores, plans its seeds (``_plans``)."""
    job, seeds, w, n = share
    cores = sorted(os.sched_getaffinity(0))
    per = max(1, len(cores) // n)
    os.sched_setaffinity(0, cores[w * per:(w + 1) * per] or cores)
    return _plans(job, seeds)


def _write(tag: str, result: dict):
    out = os.path.join(ROOT, "benchmarks", "results", f"bench_planner{('_' + tag) if tag else ''}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out + ".tmp", "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(out + ".tmp", out)
    if not result.get("partial"):
        print("wrote", out, flush=True)


if __name__ == "__main__":
    main()
