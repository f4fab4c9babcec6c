"""Throughput of ``estimate_jacobians``: estimates per second over batch, memory size, K, estimator.

Synthetic data with the WAM scene's sizes (nq = 4, ny = 24), 20 % corrupted rows, so the
benchmark needs no MuJoCo and runs as is on a GPU machine. Prints a table and writes JSON.

  python benchmarks/bench_jacobian.py --quick          # B = 4096, memory 1e4, K = 32, three estimators
  python benchmarks/bench_jacobian.py                  # the full grid (minutes on a CPU)

Arithmetic per estimate is counted analytically (``flops_per_estimate``: multiply-adds of
kNN, subset fits, residuals and IRLS, counted as 2 flops; selections and compares excluded),
because XLA's cost analysis counts a loop body once.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.estimate import estimate_jacobians
from vmrrt.memory import Memory

NQ, NY = 4, 24
N_SUBSETS, N_ITER = 16, 8
CPU_PEAK_GFLOPS_PER_CORE = 2.6 * 2 * 16 * 2  # 2.6 GHz x 2 AVX-512 FMA ports x 16 fp32 lanes x 2 flops


def synthetic(n: int, seed: int = 0, ratio: float = 0.2):
    """n samples of a smooth 4-joint, 12-point map in a 0.1 rad ball, 0.5 px noise, outliers."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(NY, NQ)) * 300.0
    d = rng.normal(size=(n, NQ))
    q = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.1 * rng.random((n, 1)) ** (1 / NQ)
    y = 320.0 + q @ A.T + 40.0 * np.sin(3 * q).sum(1, keepdims=True) + 0.5 * rng.normal(size=(n, NY))
    bad = (rng.random((n, 1)) < ratio) & (rng.random((n, NY // 2)) < 0.5)
    y = y.reshape(n, NY // 2, 2)
    y[bad] = rng.uniform(0, 640, size=(bad.sum(), 2))
    return q.astype(np.float32), y.reshape(n, NY).astype(np.float32)


def flops_per_estimate(estimator: str, k: int, capacity: int, nq: int = NQ, ny: int = NY) -> float:
    """Analytic arithmetic of one estimate (see the module docstring)."""
    P, m = ny // 2, nq + 1
    knn = 3 * capacity * nq
    chol = m**3 / 3 + 2 * m * m * 2  # factor + two triangular solves, 2 right-hand sides
    wls = P * (2 * k * m * m + 2 * k * m * 2 + chol)
    resid = P * k * (2 * m * 2 + 6)
    total = knn + wls + resid
    if estimator != "ls":
        subsets = N_SUBSETS * P * (2 * m * m * m + 2 * m * m * 2 + chol + k * (2 * m * 2 + 6))
        total += subsets + N_ITER * (wls + resid + P * k * 4)
    return float(total)


def bench(B: int, capacity: int, k: int, estimator: str, repeats: int, query_chunk: int = 1024) -> dict:
    q, y = synthetic(capacity, seed=capacity)
    mem = Memory.from_samples(q, y)
    queries = jnp.asarray(q[np.random.default_rng(1).integers(0, capacity, B)] + 1e-3)
    t0 = time.perf_counter()
    jax.block_until_ready(estimate_jacobians(mem, queries, k=k, estimator=estimator, query_chunk=query_chunk).J)
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(estimate_jacobians(mem, queries, k=k, estimator=estimator, key=jax.random.key(r), query_chunk=query_chunk).J)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    flops = flops_per_estimate(estimator, k, capacity)
    return dict(
        B=B, memory=capacity, k=k, estimator=estimator, query_chunk=query_chunk, seconds=t, first_call_s=compile_s,
        estimates_per_s=B / t, flops_per_estimate=flops, gflops=flops * B / t / 1e9,
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="B=4096, memory 1e4, K=32 only")
    p.add_argument("--batch", type=int, nargs="+", default=[100, 1000, 4096, 10_000, 100_000])
    p.add_argument("--memory", type=int, nargs="+", default=[1000, 10_000, 100_000])
    p.add_argument("--k", type=int, nargs="+", default=[16, 32])
    p.add_argument("--estimators", nargs="+", default=["ls", "huber", "tukey"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--query-chunk", type=int, default=1024, help="queries per lax.map step (larger on a GPU)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_jacobian.json"))
    a = p.parse_args(argv)
    if a.quick:
        a.batch, a.memory, a.k = [4096], [10_000], [32]
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    cores = os.cpu_count() or 1
    peak = CPU_PEAK_GFLOPS_PER_CORE * cores if dev.platform == "cpu" else None
    print(f"device {device}, {cores} CPU cores, jax {jax.__version__}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'est':>6} {'B':>7} {'memory':>7} {'K':>3} {'s/call':>9} {'est/s':>10} {'kflop/est':>10} {'GFLOP/s':>8} {'%peak':>6}")
    rows = []
    for mem in a.memory:
        for k in a.k:
            for est in a.estimators:
                for B in a.batch:
                    r = bench(B, mem, k, est, a.repeats, a.query_chunk)
                    r["fraction_of_peak"] = r["gflops"] / peak if peak else None
                    rows.append(r)
                    frac = f"{100 * r['fraction_of_peak']:6.2f}" if peak else "     -"
                    print(f"{est:>6} {B:>7} {mem:>7} {k:>3} {r['seconds']:9.4f} {r['estimates_per_s']:10.0f} "
                          f"{r['flops_per_estimate'] / 1e3:10.1f} {r['gflops']:8.2f} {frac}", flush=True)
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    meta = dict(device=device, platform=platform.platform(), cpu_cores=cores, jax=jax.__version__,
                load_average=os.getloadavg(),
                cpu_peak_gflops=peak, n_subsets=N_SUBSETS, n_iter=N_ITER, time=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    os.replace(tmp, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
