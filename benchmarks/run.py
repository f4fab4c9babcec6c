"""The benchmark suite: every kernel figure of the README, one JSON layout (``benchmarks/results_io.py``).

  python benchmarks/run.py                      # every benchmark at its README sizes (make bench)
  python benchmarks/run.py --only fits knn      # some of them
  python benchmarks/run.py --smoke --out DIR    # each at tiny sizes (a test in make test runs this)

Benchmarks (one result file each, ``benchmarks/results/<name>_<device>.json``):

  fits        robust Jacobians (``estimate_jacobians``, Tukey) at B = 4096, K = 32, memories 1e4 and 1e6,
              complete data and gappy data (30 % of obstacle readings missing), beside the reference
              to beat: a plain JAX Huber IRLS (8 iterations, no robust start) over brute-force top_k
  knn         the memory's kNN alone, memories 1e4 ... 1e6
  observe     ``World.observe`` with rays, noise and outliers (flagship), B = 1e4
  validity    ``check_points`` (with and without J) at B = 1e5, ``check_edges`` (L = 16) at B = 1e4
  servo       servo steps through the observer, 1e4 rollouts of T = 300 steps (flagship, 20 % outliers)
  planner     flagship plans at 20 % outliers after compilation (plan time, rounds); smoke: one plan
              at the smallest settings (LS, 3 rounds, no shortcut or smoothing), solved or not
  cold_start  ``vmrrt plan`` in a fresh process with an empty persistent cache, then a second one and a third
              on a generated variant
              (``benchmarks/cold_start.py``; smoke: ``vmrrt scene``)

``--large`` (the default on an accelerator) runs the sizes of the README's one-H100 goals: fits and kNN at
B = 65536, ``observe`` at B = 1e6, ``check_points`` at B = 4e6 (edges 4e5), servo 1e5 rollouts.

Timings are after compilation, the least disturbed (minimum) of ``repeats`` calls (the machine is
shared); the first call is reported apart (``first_call_s``). No timing is asserted anywhere.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import results_io  # noqa: E402

ROOT = results_io.ROOT
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
NQ, NY, NT = 4, 24, 4  # joints, coordinates, target points (the flagship's sizes)


def _best(fn, repeats: int) -> tuple[float, float]:
    """(minimum seconds over ``repeats`` calls after a first one, first call's seconds) of ``fn()``."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times), first


# ---- fits and kNN --------------------------------------------------------------------------------

def synthetic(n: int, seed: int = 0, ratio: float = 0.2, missing: float = 0.0):
    """n samples of a smooth 4-joint, 12-point map in a 0.1 rad ball, 0.5 px noise, ``ratio`` corrupted
    rows (half their points each), and ``missing`` of the obstacle points' readings NaN."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(NY, NQ)) * 300.0
    d = rng.normal(size=(n, NQ))
    q = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.1 * rng.random((n, 1)) ** (1 / NQ)
    y = 320.0 + q @ A.T + 40.0 * np.sin(3 * q).sum(1, keepdims=True) + 0.5 * rng.normal(size=(n, NY))
    y = y.reshape(n, NY // 2, 2)
    bad = (rng.random((n, 1)) < ratio) & (rng.random((n, NY // 2)) < 0.5)
    y[bad] = rng.uniform(0, 640, size=(bad.sum(), 2))
    gone = np.zeros((n, NY // 2), bool)
    gone[:, NT:] = rng.random((n, NY // 2 - NT)) < missing
    y[gone] = np.nan
    return q.astype(np.float32), y.reshape(n, NY).astype(np.float32)


@functools.lru_cache(maxsize=8)
def huber_reference(k: int, n_iter: int = 8, chunk: int = 64):
    """The reference to beat: plain JAX Huber IRLS (MAD scale, no robust start) per coordinate over
    brute-force ``top_k`` neighbours, vmapped over queries, ``chunk`` queries per ``lax.map`` step."""

    def one(mq, my, q0, idx):
        A = jnp.concatenate([jnp.ones((k, 1)), mq[idx] - q0], axis=1)  # (k, nq + 1)
        Y = my[idx]  # (k, ny)
        ok = jnp.isfinite(Y)
        Y0 = jnp.where(ok, Y, 0.0)
        w = ok.astype(Y.dtype)
        for _ in range(n_iter):
            G = jnp.einsum("ki,kc,kj->cij", A, w, A) + 1e-6 * jnp.eye(A.shape[1])
            b = jnp.einsum("ki,kc,kc->ci", A, w, Y0)
            theta = jnp.linalg.solve(G, b[..., None])[..., 0]  # (ny, nq + 1)
            r = Y0 - A @ theta.T
            s = 1.4826 * jnp.nanmedian(jnp.where(ok, jnp.abs(r), jnp.nan), axis=0) + 1e-6
            u = jnp.abs(r) / (1.345 * s)
            w = jnp.where(ok, jnp.minimum(1.0, 1.0 / jnp.maximum(u, 1e-12)), 0.0)
        return theta[:, 1:]

    @jax.jit
    def run(mq, my, q):
        B = q.shape[0]
        c = min(chunk, B)
        qs = q.reshape(B // c, c, q.shape[1])

        def block(qb):
            d2 = jnp.sum((qb[:, None, :] - mq[None]) ** 2, axis=-1)
            idx = jax.lax.top_k(-d2, k)[1]
            return jax.vmap(one, in_axes=(None, None, 0, 0))(mq, my, qb, idx)

        return jax.lax.map(block, qs).reshape(B, NY, NQ)

    return run


def _interleaved(cells: dict, repeats: int) -> dict:
    """{name: (min seconds, first call's seconds, min process CPU seconds)} of each ``cells[name]()``, the
    repeats of all cells interleaved (a drifting load falls on each alike)."""
    first, wall, cpu = {}, {name: [] for name in cells}, {name: [] for name in cells}
    for name, fn in cells.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first[name] = time.perf_counter() - t0
    for _ in range(repeats):
        for name, fn in cells.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return {name: (min(wall[name]), first[name], min(cpu[name])) for name in cells}


def bench_fits(smoke: bool, repeats: int, large: bool = False, baseline: str | None = None, memories=None):
    """Tukey fits (and, with ``baseline``, the same call at that commit: before/after in one run) beside the
    plain-JAX Huber IRLS reference, complete and gappy data."""
    from vmrrt.model_free.estimate import estimate_jacobians
    from vmrrt.model_free.memory import Memory

    base = None
    if baseline:
        import baseline as baseline_mod

        base = baseline_mod.load(baseline)
    B, k = (64, 16) if smoke else (65_536 if large else 4096, 32)
    memories = memories or ([512] if smoke else [10_000, 1_000_000])
    rows = []
    for n in memories:
        for missing in (0.0, 0.3):
            q, y = synthetic(n, seed=n, missing=missing)
            mem = Memory.from_samples(q, y)
            queries = jnp.asarray(q[np.random.default_rng(1).integers(0, n, B)] + 1e-3)
            cells = {"tukey": lambda: estimate_jacobians(mem, queries, k=k, estimator="tukey").J}
            if base is not None:
                base_est, base_mem = base
                mem_b = base_mem.Memory.from_samples(q, y)
                cells[f"tukey@{baseline}"] = lambda: base_est.estimate_jacobians(mem_b, queries, k=k, estimator="tukey").J
            if n <= 100_000 or smoke:  # the reference's brute force at 1e6 would take minutes per call
                ref = huber_reference(k, chunk=min(64, B))
                cells["huber_irls_reference"] = lambda: ref(mem.q, mem.y, queries)
            for name, (t, first, c) in _interleaved(cells, repeats).items():
                rows.append(dict(kernel=name, B=B, memory=n, k=k, obstacle_missing=missing, seconds=t,
                                 first_call_s=first, cpu_seconds=c, estimates_per_s=B / t))
                _line(rows[-1], "estimates_per_s")
    return dict(estimator="tukey", n_subsets=16, n_iter=8, synthetic="20 % corrupted rows, 0.5 px noise",
                baseline=baseline, timing_order="repeats interleaved across kernels"), rows


def bench_knn(smoke: bool, repeats: int, large: bool = False):
    """``knn`` through the memory's grid index (memories of at least ``INDEX_CAPACITY`` rows) beside the
    brute force on the same memory and queries; the share of queries the index answers itself."""
    from vmrrt.model_free import cell_index
    from vmrrt.model_free.memory import INDEX_CAPACITY, Memory, knn

    B, k = (64, 16) if smoke else (65_536 if large else 4096, 32)
    rows = []
    for n in ([512] if smoke else [10_000, 100_000, 1_000_000]):
        q, y = synthetic(n, seed=n)
        mem = Memory.from_samples(q, y, capacity=max(n, INDEX_CAPACITY) if n >= 100_000 or smoke else n)
        queries = jnp.asarray(q[np.random.default_rng(1).integers(0, n, B)] + 1e-3)
        f = jax.jit(lambda m, x: knn(m, x, k).idx)
        cells = {"knn_brute": lambda: f(mem.replace(index=None), queries)}
        extra = {}
        if mem.index is not None:
            cells["knn_index"] = lambda: f(mem, queries)
            exact = cell_index.search(mem.index, mem.q, mem.valid, queries, k, jnp.inf, jnp.full(B, -1))[2]
            same = np.mean([set(a) == set(b) for a, b in zip(np.asarray(f(mem, queries)),
                                                             np.asarray(f(mem.replace(index=None), queries)))])
            extra = dict(index_exact_share=float(jnp.mean(exact)), same_sets_as_brute=float(same),
                         capacity=mem.capacity, cell_side=float(mem.index.h))
        for name, (t, first, c) in _interleaved(cells, repeats).items():
            rows.append(dict(kernel=name, B=B, memory=n, k=k, seconds=t, first_call_s=first, cpu_seconds=c,
                             queries_per_s=B / t, **(extra if name == "knn_index" else {})))
            _line(rows[-1], "queries_per_s")
    return dict(synthetic="a 0.1 rad ball, uniform", index_capacity=INDEX_CAPACITY,
                timing_order="repeats interleaved across kernels"), rows


# ---- the camera, validity, servo -----------------------------------------------------------------

def bench_observe(smoke: bool, repeats: int, large: bool = False):
    import vmrrt

    scene = vmrrt.load_scene(FLAGSHIP)
    world = vmrrt.World(scene, noise_px=0.5, outlier_ratio=0.2)
    rows = []
    for B in ([16] if smoke else [10_000, 1_000_000] if large else [10_000]):
        q = (scene.start_q + np.random.default_rng(0).uniform(-0.2, 0.2, (B, scene.spec.nq))).astype(np.float32)
        q = jax.device_put(q)
        t, first = _best(lambda: world.observe(jax.random.key(1), q).y, repeats)
        rows.append(dict(kernel="observe", B=B, seconds=t, first_call_s=first, configs_per_s=B / t))
        _line(rows[-1], "configs_per_s")
    return dict(scene="wam_occlusion", noise_px=0.5, outlier_ratio=0.2), rows


def bench_validity(smoke: bool, repeats: int, large: bool = False):
    from bench_validity import SPEC, make_inputs
    from vmrrt.model_free.validity import check_edges, check_points

    B, Be, L = (64, 16, 4) if smoke else (4_000_000, 400_000, 16) if large else (100_000, 10_000, 16)
    q, y, J, q_b = make_inputs(0, B)
    rows = []
    cells = {"check_points": (lambda: check_points(SPEC, q, y).valid, B),
             "check_points+J": (lambda: check_points(SPEC, q, y, J=J).valid, B),
             "check_edges": (lambda: check_edges(SPEC, q[:Be], y[:Be], J[:Be], q_b[:Be], L=L).valid, Be * L)}
    for name, (fn, n) in cells.items():
        t, first = _best(fn, repeats)
        rows.append(dict(kernel=name, B=B if name != "check_edges" else Be, L=L if name == "check_edges" else 1,
                         seconds=t, first_call_s=first, points_per_s=n / t))
        _line(rows[-1], "points_per_s")
    return dict(missing_points=0.1), rows


def bench_servo(smoke: bool, repeats: int, large: bool = False):
    from bench_servo import run

    B, T = (2, 5) if smoke else (100_000 if large else 10_000, 300)
    rows = run([B], T, repeats, 0, FLAGSHIP)
    return dict(scene="wam_occlusion", noise_px=0.5, outlier_ratio=0.2, T=T), [dict(kernel="servo", **r) for r in rows]


# ---- planner and cold start ------------------------------------------------------------------------

def bench_planner(smoke: bool, repeats: int, large: bool = False):
    import vmrrt

    scene = vmrrt.load_scene(FLAGSHIP)
    # smoke: the smallest programs that still run every stage (LS fits, no shortcut or smoothing, a few rounds)
    settings = (vmrrt.PlannerSettings(estimator="ls", batch=8, fit_slots=8, connect_slots=4, connect_fit_slots=2,
                                      shortcut=False, smooth=False, max_rounds=3, memory_capacity=2048,
                                      tree_capacity=256, prefill_centres=8)
                if smoke else vmrrt.PlannerSettings())
    seeds = range(1) if smoke else range(10)
    t0 = time.perf_counter()
    vmrrt.plan(scene, seed=10_000, outlier_ratio=0.2, noise_px=0.5, settings=settings)  # compiles
    first = time.perf_counter() - t0
    rows = []
    for seed in seeds:
        p = vmrrt.plan(scene, seed=seed, outlier_ratio=0.2, noise_px=0.5, settings=settings)
        rows.append(dict(kernel="plan", seed=seed, solved=bool(p.solved), plan_time_s=p.plan_time_s, rounds=p.rounds,
                         samples=p.samples, device_time_s=p.device_time_s, mode=p.mode, first_call_s=first))
        _line(rows[-1], "plan_time_s")
    return dict(scene="wam_occlusion", outlier_ratio=0.2, noise_px=0.5, settings=repr(settings)), rows


def bench_cold_start(smoke: bool, repeats: int, large: bool = False):
    import cold_start

    return cold_start.measure(scene_only=smoke)


BENCHES = {"fits": bench_fits, "knn": bench_knn, "observe": bench_observe, "validity": bench_validity,
           "servo": bench_servo, "planner": bench_planner, "cold_start": bench_cold_start}


def _line(row: dict, figure: str) -> None:
    keys = [k for k in row if k not in (figure, "first_call_s")]
    print("  " + " ".join(f"{k}={row[k]}" for k in keys[:6]) + f"  {figure}={row[figure]:.4g}", flush=True)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="every benchmark at tiny sizes, 1 repeat")
    p.add_argument("--only", nargs="+", choices=sorted(BENCHES), default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--out", default=results_io.RESULTS, help="folder of the result files")
    p.add_argument("--baseline", default=None, metavar="COMMIT",
                   help="fits: also time that commit's estimate_jacobians in the same run (benchmarks/baseline.py)")
    p.add_argument("--memories", type=int, nargs="+", default=None, help="fits: memory sizes (default 1e4 1e6)")
    p.add_argument("--tag", default="", help="suffix of the result file names")
    p.add_argument("--large", action=argparse.BooleanOptionalAction, default=None,
                   help="the one-H100 goals' sizes (default: on an accelerator, off on a CPU)")
    a = p.parse_args(argv)
    large = (jax.default_backend() != "cpu") if a.large is None else a.large
    repeats = a.repeats or (1 if a.smoke else 3)
    device, count = results_io.device()
    print(f"device {device} x{count}, jax {jax.__version__}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}{', smoke sizes' if a.smoke else ''}", flush=True)
    written = {}
    for name in a.only or BENCHES:
        print(name, flush=True)
        begun = results_io.start()
        t0 = time.perf_counter()
        extra = dict(baseline=a.baseline, memories=a.memories) if name == "fits" else {}
        settings, rows = BENCHES[name](a.smoke, repeats, large=large, **extra)
        wall = time.perf_counter() - t0
        settings = dict(settings, smoke=a.smoke, large=large, repeats=repeats, timing="min over repeats (wall), after a first call",
                        benchmark_wall_s=wall)
        obj = results_io.result(name, settings, rows, begun)
        written[name] = results_io.write(os.path.join(a.out, f"{name}_{results_io.device_tag()}{'_smoke' if a.smoke else ''}{a.tag}.json"), obj)
        print(f"  wrote {written[name]} ({wall:.1f} s)", flush=True)
    return written


if __name__ == "__main__":
    main()
