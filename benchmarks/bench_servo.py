"""Throughput of the UVS closed loop (vmrrt.model_free.servo): servo steps per second, observer included.

B parallel direct-UVS rollouts of T control steps on the flagship scene (0.5 px noise, 20 %
outliers), one shared 2-waypoint plan from the baseline's exploratory motions, with the joint
waypoints (start and goal keyframes) so that the law is the one plans execute; every step
measures through ``World.observer()`` (MJX kinematics, camlight, ray-cast visibility, noise and
outliers), gates the readings, Broyden-updates Ĵ and steps q. The horizon is fixed (done-masked
rollouts still measure), so a cell is B·T steps. Trajectories are kept (``Trace``), as ``run``
does. Each cell: the rollout is compiled ahead of time (``compile_s``), then the median of
``--repeats`` timed calls.

What bounds the figure: with ``--breakdown`` each cell also times the same rollout with a
stand-in linear camera ``y = y0 + J0 (q − q0)`` (the controller's own cost: gating, Broyden,
the damped solve, waypoint logic, the trace) and ``World.observe`` alone on B configurations
(the camera: kinematics, projection, 12 rays, noise and outliers); ``camera_share`` is
``1 − controller_s / seconds``.

    python benchmarks/bench_servo.py            # B = 1 ... 1e5, T = 300
    python benchmarks/bench_servo.py --quick    # B = 1 ... 1e3, 1 repeat
    python benchmarks/bench_servo.py --breakdown
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free import servo
from vmrrt.world.scene import load_scene
from vmrrt.world.camera import World

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _time_compiled(f, args, repeats: int) -> tuple[float, float]:
    """(median seconds per call, compile seconds: the first call's time less the median) of ``f`` on ``args``."""
    t, first = _time(lambda: f(*args), repeats)
    return t, first - t


def _time(fn, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())  # compile + warm up
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), first


def run(sizes, T: int, repeats: int, seed: int, scene_path: str, breakdown: bool = False):
    scene = load_scene(scene_path)
    world = World(scene, 0.5, 0.2)
    obs = world.observer()
    settings = servo.ServoSettings()  # the servo measures the noise itself
    ps, pJ = jax.jit(lambda k: servo.direct_start(k, obs, scene.spec, scene.start_q, scene.goal_q))(jax.random.PRNGKey(seed))
    f = servo.make_rollout(obs, scene.spec, settings, T, record=True, shared_plan=True)
    pq = jnp.asarray(np.stack([scene.start_q, scene.goal_q]), jnp.float32)  # joint waypoints: the law as plans run it
    q_start = jnp.asarray(scene.start_q, jnp.float32)[None]
    y0, J0 = world.features(q_start)[0], world.jacobian(q_start)[0]
    linear = lambda key, q: y0[None] + (q - q_start) @ J0.T  # stand-in camera: the controller's own cost
    f_lin = servo.make_rollout(linear, scene.spec, settings, T, record=True, shared_plan=True) if breakdown else None
    rows = []
    for B in sizes:
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + B))
        q0 = jnp.tile(jnp.asarray(scene.start_q, jnp.float32), (B, 1))
        args = (keys, q0, ps, pJ, jnp.int32(2), pq)
        t, compile_s = _time_compiled(f, args, repeats)
        row = dict(B=B, T=T, seconds=t, compile_s=compile_s, steps_per_s=B * T / t, seed=seed)
        line = f"{B:>9d} {T:>5d} {t:>11.3f} {B * T / t:>14.3e} {compile_s:>10.1f}"
        if breakdown:
            t_lin, _ = _time_compiled(f_lin, args, repeats)
            qs = jax.random.uniform(jax.random.PRNGKey(seed), (B, scene.spec.nq), minval=-0.2, maxval=0.2) + q0
            t_obs, _ = _time(lambda: world.observe(jax.random.PRNGKey(seed), qs).y, repeats)
            row.update(controller_s=t_lin, controller_steps_per_s=B * T / t_lin, observe_configs_per_s=B / t_obs,
                       camera_share=1.0 - t_lin / t)
            line += f" {B * T / t_lin:>14.3e} {B / t_obs:>14.3e} {1.0 - t_lin / t:>7.0%}"
        rows.append(row)
        print(line, flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="B = 1 ... 1e3, 1 repeat")
    p.add_argument("--sizes", type=int, nargs="*", default=None, help="batch sizes (override)")
    p.add_argument("--T", type=int, default=300, help="control steps per rollout")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/bench_servo[_<device>].json)")
    p.add_argument("--breakdown", action="store_true", help="also time the controller alone and World.observe alone")
    p.add_argument("--label", default="", help="recorded with the results (e.g. the commit measured)")
    a = p.parse_args(argv)
    sizes = a.sizes or ([1, 10, 100, 1_000] if a.quick else [1, 10, 100, 1_000, 10_000, 100_000])
    repeats = a.repeats or (1 if a.quick else 3)
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    suffix = "" if dev.platform == "cpu" else "_" + getattr(dev, "device_kind", dev.platform).split()[-1].lower()
    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"bench_servo{suffix}.json")
    print(f"device {device} x{jax.device_count()}, jax {jax.__version__}, {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    head = f"{'B':>9} {'T':>5} {'s/call':>11} {'steps/s':>14} {'compile_s':>10}"
    print(head + (f" {'ctrl steps/s':>14} {'observe cfg/s':>14} {'camera':>7}" if a.breakdown else ""))
    load_start = list(os.getloadavg())
    rows = run(sizes, a.T, repeats, a.seed, a.scene, a.breakdown)
    result = dict(
        benchmark="bench_servo", date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        device=device, device_count=jax.device_count(), jax=jax.__version__, cpus=os.cpu_count(),
        machine=platform.machine(), quick=a.quick, repeats=repeats, scene=os.path.basename(a.scene),
        noise_px=0.5, outlier_ratio=0.2, load_average_start=load_start, load_average=list(os.getloadavg()),
        label=a.label, source=os.path.dirname(os.path.abspath(servo.__file__)), rows=rows,
    )
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp, out)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
