"""The one JSON layout of every benchmark result, and its writer.

  {"benchmark": NAME, "commit": "abc1234", "dirty": false, "time": "...Z", "device": "cpu:cpu",
   "device_count": 1, "host": {...}, "versions": {"python", "jax", "jaxlib", "mujoco", "mujoco_mjx", "numpy"},
   "load_average": {"start": [1m, 5m, 15m], "end": [...]}, "settings": {...}, "rows": [{...}, ...]}

A row is one measured cell (its sizes and figures); settings are what every row shares. Files are
written whole (a temporary file, then a rename), so a cut-off run never leaves half a file.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import re
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")


def git_state() -> tuple[str | None, bool | None]:
    """(short commit of this checkout's HEAD, uncommitted changes to tracked files); (None, None) outside git.

    ``VMRRT_COMMIT`` names the commit of a copy whose ``.git`` is absent or stale (a remote machine's): it wins,
    with the dirty flag None (unknown)."""
    if os.environ.get("VMRRT_COMMIT"):
        return os.environ["VMRRT_COMMIT"], None
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None, None
    return head.stdout.strip(), bool(dirty.stdout.strip())


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[name.replace("-", "_")] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name.replace("-", "_")] = None
    return out


def device() -> tuple[str, int]:
    """("platform:device kind", device count) of JAX's default backend."""
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax.device_count()


def device_tag() -> str:
    """Short name of the device for result file names: "cpu", "h100", "h200", ..."""
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return "cpu"
    kind = getattr(dev, "device_kind", "") or dev.platform  # "NVIDIA H100 80GB HBM3" -> "h100"
    model = re.search(r"\b[A-Z]{1,2}\d{2,4}[A-Z]?\b", kind)
    return (model.group(0) if model else kind.split()[-1]).lower()


def start() -> dict:
    """What a run records before measuring: the load average at its start."""
    return {"load_start": list(os.getloadavg())}


def result(name: str, settings: dict, rows: list[dict], begun: dict) -> dict:
    """The result object of benchmark ``name`` (``begun``: ``start()``'s record)."""
    commit, dirty = git_state()
    dev, count = device()
    return dict(
        benchmark=name, commit=commit, dirty=dirty,
        time=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        device=dev, device_count=count,
        host=dict(machine=platform.machine(), processor=platform.processor(), cpu_count=os.cpu_count()),
        versions=versions(), load_average=dict(start=begun["load_start"], end=list(os.getloadavg())),
        settings=settings, rows=rows,
    )


def write(path: str, obj: dict) -> str:
    """Writes ``obj`` as JSON at ``path`` whole (temporary file, then rename); returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)
    return path


__all__ = ["RESULTS", "ROOT", "device", "device_tag", "git_state", "result", "start", "versions", "write"]
