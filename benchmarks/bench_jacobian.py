"""Throughput of ``estimate_jacobians``: estimates per second over batch, memory size, K, estimator.

Synthetic data with the WAM scene's sizes (nq = 4, ny = 24), 20 % corrupted rows, so the
benchmark needs no MuJoCo and runs as is on a GPU machine. Prints a table and writes JSON.

  python benchmarks/bench_jacobian.py --quick          # B = 4096, memory 1e4, K = 32, three estimators
  python benchmarks/bench_jacobian.py                  # the full grid (minutes on a CPU)

Arithmetic per estimate is counted analytically (``flops_per_estimate``: the multiply-adds of
the two-stage kNN, the minimal-subset fits, their residuals over the N_SCORE scored neighbours,
and the IRLS normal equations, Cholesky solves, residuals and weights, a multiply-add counted as
2 flops), because XLA's cost analysis counts a loop body once. The comparisons of the
counting medians (``K²`` per median: S·P LMedS scores, and one MAD per point per rescaling
step) are counted apart (``compares_per_estimate``); sorts and top_k are not counted.
The fraction of peak is that of the CPU's nominal fp32 FMA peak (an assumed 2.6 GHz, two
AVX-512 FMA ports), so it is an upper bound on how much of the machine is used.

  python benchmarks/bench_jacobian.py --quick --n-subsets 16 8   # the default start and a cheaper one
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.estimate import estimate_jacobians
from vmrrt.model_free.jacobian import N_SCORE
from vmrrt.model_free.memory import Memory, _group_size

NQ, NY = 4, 24
N_SUBSETS, N_ITER, N_RESCALE = 16, 8, 3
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


def flops_per_estimate(estimator: str, k: int, capacity: int, n_subsets: int = N_SUBSETS, n_iter: int = N_ITER,
                       nq: int = NQ, ny: int = NY) -> float:
    """Analytic arithmetic of one estimate (see the module docstring)."""
    P, m = ny // 2, nq + 1
    g = _group_size(capacity, k)
    knn = 3 * nq * (capacity + min(k, -(-capacity // g)) * g)  # stage 1 over all rows, stage 2 over k groups
    chol = m**3 / 3 + 2 * m * m * 2  # factor + two triangular solves, 2 right-hand sides
    normal = 2 * k * (m * (m + 1) // 2) + 2 * k * m * 2  # G (lower triangle) and b of one point
    resid = k * (2 * m * 2 + 6)  # prediction (u, v), difference, norm of one point's K residuals
    wls = P * (normal + chol)
    total = knn + wls + P * resid  # the LS fit and its final residuals
    if estimator != "ls":
        ns = min(N_SCORE, k)
        subset = 2 * m * (m * (m + 1) // 2) + 2 * m * m * 2 + chol  # normal equations of m members, solve
        total += n_subsets * P * (subset + ns * (2 * m * 2 + 6))
        total += n_iter * (wls + P * (resid + 4 * k))  # + weights
    return float(total)


def compares_per_estimate(estimator: str, k: int, n_subsets: int = N_SUBSETS, n_iter: int = N_ITER, ny: int = NY) -> float:
    """Comparisons of the counting medians of one estimate (K² each)."""
    P = ny // 2
    if estimator == "ls":
        return float(P * k * k)
    ns = min(N_SCORE, k)
    return float(n_subsets * P * ns * ns + (min(N_RESCALE, n_iter) + 1) * P * k * k)


def bench(B: int, capacity: int, k: int, estimator: str, repeats: int, query_chunk: int = 1024,
          n_subsets: int = N_SUBSETS, n_iter: int = N_ITER) -> dict:
    q, y = synthetic(capacity, seed=capacity)
    mem = Memory.from_samples(q, y)
    queries = jnp.asarray(q[np.random.default_rng(1).integers(0, capacity, B)] + 1e-3)
    t0 = time.perf_counter()
    kw = dict(k=k, estimator=estimator, query_chunk=query_chunk, n_subsets=n_subsets, n_iter=n_iter)
    jax.block_until_ready(estimate_jacobians(mem, queries, **kw).J)
    compile_s = time.perf_counter() - t0
    times, cpu = [], []
    for r in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(estimate_jacobians(mem, queries, key=jax.random.key(r), **kw).J)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t = float(np.min(times))  # the least disturbed repeat: the machine is shared
    flops = flops_per_estimate(estimator, k, capacity, n_subsets, n_iter)
    return dict(
        B=B, memory=capacity, k=k, estimator=estimator, n_subsets=n_subsets if estimator != "ls" else None,
        n_iter=n_iter if estimator != "ls" else None, query_chunk=query_chunk, seconds=t,
        seconds_median=float(np.median(times)), cpu_seconds=float(np.min(cpu)), first_call_s=compile_s,
        estimates_per_s=B / t, flops_per_estimate=flops, compares_per_estimate=compares_per_estimate(estimator, k, n_subsets, n_iter),
        gflops=flops * B / t / 1e9,
    )


def _git_commit() -> str | None:
    """Short hash of this checkout's HEAD, with ``+dirty`` for uncommitted changes; None outside git."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="B=4096, memory 1e4, K=32 only")
    p.add_argument("--batch", type=int, nargs="+", default=[100, 1000, 4096, 10_000, 100_000])
    p.add_argument("--memory", type=int, nargs="+", default=[1000, 10_000, 100_000])
    p.add_argument("--k", type=int, nargs="+", default=[16, 32])
    p.add_argument("--estimators", nargs="+", default=["ls", "huber", "tukey"])
    p.add_argument("--n-subsets", type=int, nargs="+", default=[N_SUBSETS], help="robust-start subsets (Huber, Tukey)")
    p.add_argument("--n-iter", type=int, default=N_ITER, help="IRLS iterations")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--query-chunk", type=int, default=1024, help="queries per lax.map step (larger on a GPU)")
    p.add_argument("--commit", default=None, help="commit of the code measured (default: git rev-parse of this checkout)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_jacobian.json"))
    a = p.parse_args(argv)
    if a.quick:
        a.batch, a.memory, a.k = [4096], [10_000], [32]
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    cores = os.cpu_count() or 1
    peak = CPU_PEAK_GFLOPS_PER_CORE * cores if dev.platform == "cpu" else None
    load0 = os.getloadavg()
    print(f"device {device}, {cores} CPU cores, jax {jax.__version__}, load average {load0[0]:.1f}")
    print(f"{'est':>6} {'S':>3} {'B':>7} {'memory':>7} {'K':>3} {'s/call':>9} {'est/s':>10} {'kflop/est':>10} "
          f"{'kcmp/est':>9} {'GFLOP/s':>8} {'%peak':>6}")
    rows = []
    for mem in a.memory:
        for k in a.k:
            for est in a.estimators:
                for S in (a.n_subsets if est != "ls" else [N_SUBSETS]):
                    for B in a.batch:
                        r = bench(B, mem, k, est, a.repeats, a.query_chunk, S, a.n_iter)
                        r["fraction_of_peak"] = r["gflops"] / peak if peak else None
                        r["load_average"] = os.getloadavg()[0]
                        rows.append(r)
                        frac = f"{100 * r['fraction_of_peak']:6.2f}" if peak else "     -"
                        print(f"{est:>6} {S if est != 'ls' else '-':>3} {B:>7} {mem:>7} {k:>3} {r['seconds']:9.4f} "
                              f"{r['estimates_per_s']:10.0f} {r['flops_per_estimate'] / 1e3:10.1f} "
                              f"{r['compares_per_estimate'] / 1e3:9.1f} {r['gflops']:8.2f} {frac}", flush=True)
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    meta = dict(device=device, platform=platform.platform(), cpu_cores=cores, jax=jax.__version__,
                load_average_start=load0, load_average_end=os.getloadavg(), cpu_peak_gflops=peak,
                n_subsets=a.n_subsets, n_iter=a.n_iter, n_score=N_SCORE, repeats=a.repeats, timing="min over repeats (wall)",
                commit=a.commit or _git_commit(),
                time=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    os.replace(tmp, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
