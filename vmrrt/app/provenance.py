"""Where a result came from: vmrrt's version, the git commit of its source, the device that ran it."""

from __future__ import annotations

import functools
import importlib.metadata
import os
import subprocess


@functools.cache
def vmrrt_version() -> str:
    try:
        return importlib.metadata.version("vmrrt")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def git_commit() -> str:
    """The commit of the source tree vmrrt runs from (``+dirty`` with uncommitted changes), or "unknown".

    ``VMRRT_COMMIT`` overrides it, for copies of a checkout that carry no ``.git`` (a remote machine's
    working tree); the override is taken as given.
    """
    if os.environ.get("VMRRT_COMMIT"):
        return os.environ["VMRRT_COMMIT"]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        head = subprocess.run(["git", "-C", root, "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.cache
def device() -> str:
    """The JAX device that ran the kernels, e.g. ``cpu x 1`` or ``NVIDIA H100 80GB HBM3 x 1``."""
    import jax

    d = jax.devices()
    return f"{getattr(d[0], 'device_kind', d[0].platform)} x {len(d)}"


__all__ = ["device", "git_commit", "vmrrt_version"]
