"""The round's cost: XLA operations after optimisation, time per round in host mode (the jitted round
alone) and per round inside the device-mode loop, on the flagship at a mid-plan state.

  python benchmarks/bench_round.py [--rounds 20] [--outliers 0.2] [--tag cpu]

Writes benchmarks/results/bench_round[_TAG].json (commit, device, settings) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

import vmrrt
from vmrrt.app.simulate import plan_problem
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner import PlannerSettings, Status, loop
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.rounds import explore_rows

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def hlo_ops(compiled) -> dict:
    """Instructions of the optimised module: all, and those of its entry and loop bodies outside fusions."""
    text = compiled.as_text()
    total = len(re.findall(r"^\s+\S+ = ", text, re.M))
    fusions = len(re.findall(r"^\s+\S+ = \S+ fusion\(", text, re.M))
    return dict(instructions=total, fusion_calls=fusions)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=20, help="rounds timed from the mid-plan state")
    ap.add_argument("--warm", type=int, default=10, help="rounds run before (the mid-plan state)")
    ap.add_argument("--outliers", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    scene = vmrrt.load_scene(os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    st = PlannerSettings(max_rounds=10_000)
    obs = world_for(scene, 0.5, args.outliers).observer()
    pr = plan_problem(scene, obs, args.seed, st)
    s = loop.initial_state(scene.spec, pr["start_y"], pr["goal_s"], pr["memory"], start_q=pr["start_q"],
                           goal_q=pr["goal_q"], settings=st, key=jax.random.key(args.seed))
    cst, pvec = loop.compiled_settings(st), jnp.asarray(param_vector(st))
    t = time.perf_counter()
    compiled = loop.jit_round.lower(scene.spec, cst, s, pvec).compile()
    compile_s = time.perf_counter() - t
    ops = hlo_ops(compiled)

    def host_round(s):
        s = loop.jit_round(scene.spec, cst, s, pvec)
        if int(s.req_n) > 0:
            y = obs(s.explore_key, explore_rows(scene.spec, cst, s))
            s = loop.jit_absorb(scene.spec, cst, s, y, pvec)
        return s

    for _ in range(args.warm):
        s = host_round(s)
    jax.block_until_ready(s)
    if int(s.status) != Status.RUNNING:
        raise SystemExit(f"the plan ended within {args.warm} warm-up rounds ({Status(int(s.status)).name}): pick another seed")
    times = {"round call": [], "exploration": []}
    for _ in range(args.rounds):
        t = time.perf_counter()
        s2 = loop.jit_round(scene.spec, cst, s, pvec)
        jax.block_until_ready(s2.status)
        times["round call"].append(time.perf_counter() - t)
        t = time.perf_counter()
        if int(s2.req_n) > 0:
            y = obs(s2.explore_key, explore_rows(scene.spec, cst, s2))
            s2 = loop.jit_absorb(scene.spec, cst, s2, y, pvec)
            jax.block_until_ready(s2.status)
        times["exploration"].append(time.perf_counter() - t)
        s = s2.replace(status=jnp.int32(Status.RUNNING), path_n=jnp.int32(0))  # keep the loop going past a solution
    row = {k: float(np.median(v)) for k, v in times.items()}
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()}), {os.cpu_count()} CPU cores"
    commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = dict(device=device, jax=jax.__version__, commit=commit, load_average=os.getloadavg(), outliers=args.outliers,
               seed=args.seed, warm_rounds=args.warm, timed_rounds=args.rounds, round_compile_s=compile_s, **ops,
               median_s=row, settings=st.__dict__)
    print(f"round: {ops['instructions']} XLA instructions after optimisation ({ops['fusion_calls']} fusion calls), "
          f"compile {compile_s:.1f} s; median round call {1e3 * row['round call']:.1f} ms, exploration "
          f"{1e3 * row['exploration']:.1f} ms (load {os.getloadavg()[0]:.1f})")
    path = os.path.join(ROOT, "benchmarks", "results", f"bench_round{('_' + args.tag) if args.tag else ''}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
