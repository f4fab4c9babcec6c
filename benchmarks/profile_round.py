"""Where a planner round's time goes: a ``jax.profiler`` trace of jitted rounds at a mid-plan state, each
kernel launch mapped back to the source function that emitted it (the compiled module's stack frames).

  python benchmarks/profile_round.py [--rounds 10] [--tag cpu]
  python benchmarks/profile_round.py --slots 1024 --tag h100_slots1024   # a batch's round: vmap over 1024 plans

Writes benchmarks/results/profile_round[_TAG].json: kernel launches per round, kernel time per round,
and both per source function and per part of the round (robust fits, edge checks, nearest-node and kNN
searches, the rest), and the untraced wall time of a round. Kernel times come from the trace (the profiler
adds per-launch overhead, so they sum to more than the untraced round); compare shares, not absolute figures.
With ``--slots S`` a round is what a batch of S plans runs: ``plan_step`` (the round and its exploration
through the observer) ``vmap``-ed over the mid-plan states of seeds ``seed .. seed + S - 1``, every branch
of it a select.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

import vmrrt
from vmrrt.app.simulate import plan_problem
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner import PlannerSettings, loop
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.rounds import explore_rows
from vmrrt.types import as_pytree

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_io  # noqa: E402

ROOT = results_io.ROOT
PARTS = {  # source function -> part of the round
    "fits": ("cholesky_solve", "_masked_median", "_draw_subsets", "_wls", "_lmeds_start", "reweighted", "fit",
             "_residuals", "estimate_one", "_valid_order", "datapoint"),
    "edge checks": ("extent", "signed_distance", "smallest_singular_value", "_unit", "_pair_normals", "edge_points",
                    "check_point", "check_edge", "singular_margin", "occlusion_margin", "fov_margin", "joint_margin"),
    "nearest node and kNN": ("knn", "d2", "argmin_filled", "body", "nearest", "nearest_image", "group_min", "dist2"),
    "path re-check": ("resolve", "first_failing_edge", "consistent_jacobians", "path_nodes", "ancestors", "err", "errors"),
    "observer": ("_features_one", "_occlusion_one", "_visible_one", "_corrupt_one", "_observe_batch", "_rays",
                 "_geom_pose", "camera_points", "_project", "readings", "_uniform"),
}


def frames(hlo: str) -> dict[str, str]:
    """Instruction name -> innermost source function, from the module's stack-frame tables."""
    def section(name):
        return hlo.split("\n" + name + "\n")[1].split("\n\n")[0].splitlines()

    funcs = {int(l.split()[0]): l.split('"')[1] for l in section("FunctionNames")}
    locs = {int(l.split()[0]): int(dict(re.findall(r"(\w+)=(\d+)", l))["function_name_id"]) for l in section("FileLocations")}
    stack = {int(l.split()[0]): int(dict(re.findall(r"(\w+)=(\d+)", l))["file_location_id"]) for l in section("StackFrames")}
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%(\S+) = .*?stack_frame_id=(\d+)", hlo, re.M):
        fid = int(m.group(2))
        if fid in stack:
            out[m.group(1)] = funcs[locs[stack[fid]]].split(".")[-1]
    return out


def part_of(func: str) -> str:
    return next((p for p, fs in PARTS.items() if func in fs), "the rest")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--warm", type=int, default=10, help="rounds run before (the mid-plan state)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="")
    ap.add_argument("--slots", type=int, default=1, help="plans in one vmapped round (a batch's round) ")
    ap.add_argument("--out", default=None, help="the result file (default benchmarks/results/profile_round[_TAG].json)")
    args = ap.parse_args(argv)
    begun = results_io.start()
    scene = vmrrt.load_scene(os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    st = PlannerSettings(max_rounds=10_000)
    obs = world_for(scene, 0.5, 0.2).observer()
    cst, pvec = loop.compiled_settings(st), jnp.asarray(param_vector(st))
    going = lambda s: s.replace(status=jnp.zeros_like(s.status), path_n=jnp.zeros_like(s.path_n))  # noqa: E731 - past a solution
    if args.slots == 1:
        pr = plan_problem(scene, obs, args.seed, st)
        s = loop.initial_state(scene.spec, pr["start_y"], pr["goal_s"], pr["memory"], start_q=pr["start_q"],
                               goal_q=pr["goal_q"], settings=st, key=jax.random.key(args.seed))

        def round_(s):
            return loop.jit_round(scene.spec, cst, s, pvec)

        def host_round(s):
            s = round_(s)
            if int(s.req_n) > 0:
                s = loop.jit_absorb(scene.spec, cst, s, obs(s.explore_key, explore_rows(scene.spec, cst, s)), pvec)
            return going(s)
    else:
        problems = [dict(plan_problem(scene, obs, seed, st), key=jax.random.key(seed))
                    for seed in range(args.seed, args.seed + args.slots)]
        s = jax.device_put(loop.initial_states(scene.spec, problems, st, chunk=min(args.slots, 128)))
        step = loop.plan_step(scene.spec, cst)
        round_ = jax.jit(jax.vmap(lambda x: step(x, pvec, as_pytree(obs))))
        host_round = lambda s: going(round_(s))  # noqa: E731

    for _ in range(args.warm):
        s = host_round(s)
    states = []
    for _ in range(args.rounds):
        states.append(jax.tree.map(jnp.copy, s))
        s = host_round(s)
    jax.block_until_ready(states)
    walls = []
    for x in states:
        x = jax.block_until_ready(jax.tree.map(jnp.copy, x))  # the single-slot round donates its input
        t = time.perf_counter()
        jax.block_until_ready(round_(x))
        walls.append(time.perf_counter() - t)
    lowered = (loop.jit_round.lower(scene.spec, cst, states[0], pvec) if args.slots == 1 else round_.lower(states[0]))
    where = frames(lowered.compile().as_text())
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for x in states:
                jax.block_until_ready(round_(x))
        trace = json.load(gzip.open(glob.glob(f"{d}/**/*.json.gz", recursive=True)[0]))
    launches, us = collections.Counter(), collections.Counter()
    where.update({n.replace(".", "_"): f for n, f in list(where.items())})  # a GPU kernel is named fusion_3 for fusion.3
    kinds = {n.split(".")[0] for n in where}  # kernel names; the trace's other events are the runtime's
    # on an accelerator, the device's own streams only (the host's launch events carry the same names)
    devices = {e["pid"] for e in trace["traceEvents"] if e.get("ph") == "M" and e.get("name") == "process_name"
               and "/device:" in str(e.get("args", {}).get("name", ""))}
    for e in trace["traceEvents"]:
        name = e.get("name", "")
        if jax.default_backend() != "cpu" and devices and e.get("pid") not in devices:
            continue
        if e.get("ph") != "X" or (name not in where and name.split(".")[0] not in kinds):
            continue
        if name.startswith(("while", "conditional", "call")):
            continue  # containers: their kernels are counted on their own
        func = where.get(name, "?")
        launches[func] += 1
        us[func] += e["dur"]
    R = args.rounds
    by_part = collections.defaultdict(lambda: [0, 0.0])
    for f in launches:
        by_part[part_of(f)][0] += launches[f]
        by_part[part_of(f)][1] += us[f]
    total_us = sum(us.values())
    rows = [dict(part=p, launches_per_round=n / R, kernel_ms_per_round=t / R / 1e3, share=t / total_us)
            for p, (n, t) in sorted(by_part.items(), key=lambda kv: -kv[1][1])]
    rows += [dict(function=f, part=part_of(f), launches_per_round=launches[f] / R, kernel_ms_per_round=us[f] / R / 1e3)
             for f, _ in us.most_common(25)]
    settings = dict(rounds=R, warm=args.warm, seed=args.seed, slots=args.slots, outliers=0.2, noise_px=0.5,
                    launches_per_round=sum(launches.values()) / R, kernel_ms_per_round=total_us / R / 1e3,
                    wall_ms_per_round=1e3 * sorted(walls)[len(walls) // 2])
    print(f"{args.slots} slot(s): {settings['launches_per_round']:.0f} kernel launches a round, "
          f"{settings['kernel_ms_per_round']:.1f} ms of kernel time (traced), {settings['wall_ms_per_round']:.1f} ms "
          f"a round untraced (median; load {os.getloadavg()[0]:.1f})")
    for r in rows:
        if "function" not in r:
            print(f"  {r['part']:24s} {r['share']:6.1%}  {r['launches_per_round']:7.0f} launches  {r['kernel_ms_per_round']:6.2f} ms")
    path = args.out or os.path.join(results_io.RESULTS, f"profile_round{('_' + args.tag) if args.tag else ''}.json")
    print("wrote", results_io.write(path, results_io.result("profile_round", settings, rows, begun)))
    return path


if __name__ == "__main__":
    main()
