"""Throughput of vmrrt.validity: points (and edge points) checked per second for B = 1e3 ... 1e6.

Synthetic visual-motor points with the flagship scene's counts (nq=4, 4 target and 8
obstacle points, 640x480, ~10 % of readings missing); model-free, so it runs wherever JAX
does. Each cell: one warm-up call (compilation), then the median of ``--repeats`` timed
calls with ``block_until_ready``. Prints a table and writes JSON.

    python benchmarks/bench_validity.py            # B = 1e3 ... 1e6
    python benchmarks/bench_validity.py --quick    # B = 1e3 ... 1e5, fewer repeats
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import jax
import numpy as np

from vmrrt.types import Spec
from vmrrt.model_free.validity import check_edges, check_points

SPEC = Spec(q_low=(-2.6, -2.0, -2.8, -0.9), q_high=(2.6, 2.0, 2.8, 3.1), image_size=(640, 480), ntarget=4, nobstacle=8)


def make_inputs(seed: int, B: int, spec: Spec = SPEC):
    """Random q (B, nq), y (B, ny) with 10 % NaN points, J (B, ny, nq), q_b (B, nq), on the default device."""
    rng = np.random.default_rng(seed)
    lo, hi = spec.limits
    q = rng.uniform(lo, hi, (B, spec.nq)).astype(np.float32)
    w, h = spec.image_size
    centre = rng.uniform([0, 0], [w, h], (B, 1, 2))
    pts = centre + rng.uniform(10, 80, (B, 1, 1)) * rng.normal(size=(B, spec.npts, 2))
    pts[:, spec.ntarget :] += rng.normal(0, 120, (B, 1, 2))
    pts[rng.random((B, spec.npts)) < 0.1] = np.nan
    y = pts.reshape(B, spec.ny).astype(np.float32)
    J = rng.normal(0, 300, (B, spec.ny, spec.nq)).astype(np.float32)
    q_b = (q + rng.normal(0, 0.2, q.shape)).astype(np.float32)
    return tuple(jax.device_put(x) for x in (q, y, J, q_b))


def _time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile + warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(sizes, repeats: int, L: int, seed: int, edge_max: int):
    rows = []
    for B in sizes:
        q, y, J, q_b = make_inputs(seed, B)
        cells = {
            "points": lambda: check_points(SPEC, q, y),
            "points+J": lambda: check_points(SPEC, q, y, J=J),
        }
        if B * L <= edge_max:
            cells[f"edges(L={L})"] = lambda: check_edges(SPEC, q, y, J, q_b, L=L)
        for name, fn in cells.items():
            t = _time(fn, repeats)
            n = B * (L if name.startswith("edges") else 1)
            rows.append(dict(kind=name, B=B, seconds=t, points_per_s=n / t, seed=seed, L=L if name.startswith("edges") else 1))
            print(f"{name:>12} {B:>9d} {t * 1e3:>11.2f} {n / t:>14.3e}", flush=True)
        del q, y, J, q_b
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="B = 1e3 ... 1e5 and 3 repeats")
    p.add_argument("--sizes", type=int, nargs="*", default=None, help="batch sizes (override)")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--L", type=int, default=16, help="interpolated points per edge")
    p.add_argument("--edge-max", type=int, default=2_000_000, help="largest B*L for the edge cells")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_validity.json"))
    a = p.parse_args(argv)
    sizes = a.sizes or ([1_000, 10_000, 100_000] if a.quick else [1_000, 10_000, 100_000, 1_000_000])
    repeats = a.repeats or (3 if a.quick else 5)
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device} x{jax.device_count()}, jax {jax.__version__}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'kind':>12} {'B':>9} {'ms/call':>11} {'points/s':>14}")
    rows = run(sizes, repeats, a.L, a.seed, a.edge_max)
    result = dict(
        benchmark="bench_validity", date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        device=device, device_count=jax.device_count(), jax=jax.__version__, cpus=os.cpu_count(),
        machine=platform.machine(), load_average=os.getloadavg(), quick=a.quick, repeats=repeats, rows=rows,
    )
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    tmp = a.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp, a.out)
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
