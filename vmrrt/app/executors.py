"""Executors: where groups of trials run. Each hands out the given groups unchanged and yields each
group's rows as it finishes, so rows are the same on every executor (timing fields aside).

* ``local``: in this process, one group after the other (a group is one batched call).
* ``process``: a spawn-based pool over the CPU cores (``workers``, default ``os.cpu_count()``).
* ``ray``: Ray tasks with retries (``max_retries``: a lost worker's group runs again), gathered by the
  driver with ``ray.wait``; ``address=None`` starts a local Ray (``num_cpus=workers``). Optional extra
  ``vmrrt[ray]``.

Workers outside this process use the driver's persistent compilation cache (``vmrrt.compile_cache``:
the folder of ``VMRRT_CACHE_DIR``, or none where the driver has it off), so a kernel compiled by one
worker, or by an earlier sweep, is loaded, not compiled again; and the driver's count of JAX CPU devices
(``vmrrt.cpu_devices``), so that their rows (the ``device`` column among them) are the driver's.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

import jax

from vmrrt import compile_cache, cpu_devices
from vmrrt.app.trials import run_group

EXECUTORS = ("local", "process", "ray")
RAY_RETRIES = 3
_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def compilation_cache_dir() -> str | None:
    """The folder of this process's persistent compilation cache (``vmrrt.compile_cache``), None when off."""
    path = compile_cache.cache_dir()
    return None if path is None else str(path)


def cpu_device_count() -> int:
    """This process's JAX CPU devices (``vmrrt.cpu_devices``), the count its workers are started with."""
    return len(jax.devices("cpu"))


@contextlib.contextmanager
def _environ(**values):
    """``os.environ`` with ``values`` while the block runs (what spawned workers inherit), restored after."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _worker_group(group, cache: str | None):
    compile_cache.enable(cache)
    return run_group(group)


def local(groups) -> Iterator[list]:
    for g in groups:
        yield run_group(g)


def process(groups, workers: int | None = None) -> Iterator[list]:
    groups = list(groups)
    if not groups:
        return
    n = max(1, min(int(workers or os.cpu_count() or 1), len(groups)))
    with _environ(**{cpu_devices.ENV: str(cpu_device_count())}), \
            ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(_worker_group, g, compilation_cache_dir()) for g in groups}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()


def ray_tasks(groups, workers: int | None = None, address: str | None = None) -> Iterator[list]:
    try:
        import ray
    except ImportError:
        raise ValueError("the ray executor needs Ray: pip install 'vmrrt[ray]'") from None
    groups = list(groups)
    if not groups:
        return
    started = not ray.is_initialized()
    if started:
        path = os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH")) if p)
        env = {"PYTHONPATH": path, compile_cache.ENV: compilation_cache_dir() or "",
               cpu_devices.ENV: str(cpu_device_count())}
        kw = dict(num_cpus=int(workers)) if workers and address is None else {}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env}, **kw)
    try:
        task = ray.remote(max_retries=RAY_RETRIES, num_cpus=1)(_worker_group)
        pending = [task.remote(g, compilation_cache_dir()) for g in groups]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def execute(groups, executor: str = "local", workers: int | None = None, address: str | None = None) -> Iterator[list]:
    """Runs ``groups`` on an executor; yields each group's [(trial id, row), ...] as it finishes."""
    if executor == "local":
        if address is not None:
            raise ValueError("--address is for the ray executor")
        return local(groups)
    if executor == "process":
        if address is not None:
            raise ValueError("--address is for the ray executor")
        return process(groups, workers)
    if executor == "ray":
        return ray_tasks(groups, workers, address)
    raise ValueError(f"unknown executor {executor!r}; expected one of {', '.join(EXECUTORS)}")


__all__ = ["EXECUTORS", "compilation_cache_dir", "cpu_device_count", "execute", "local", "process", "ray_tasks"]
