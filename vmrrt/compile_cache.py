"""JAX's persistent compilation cache for vmrrt, turned on when ``vmrrt`` is imported.

A second process then loads vmrrt's compiled programs (the camera, the estimators, the planner's
round) from disk instead of compiling them again. One environment variable says where the cache
lives, for this process and for the sweep workers it starts (``vmrrt.app.executors``):

  VMRRT_CACHE_DIR unset   the user cache folder: $XDG_CACHE_HOME/vmrrt/jax (~/.cache/vmrrt/jax)
  VMRRT_CACHE_DIR=PATH    PATH
  VMRRT_CACHE_DIR=        off (nothing read or written)

  VMRRT_CACHE_MAX_MB=N    the folder's size bound in MiB (default 2048): when a process turns the cache on,
                          the least recently used files beyond it are deleted (``prune``)

Unset, a cache folder the user already gave JAX (``JAX_COMPILATION_CACHE_DIR``) is kept. Every
program is written, however short its compile (JAX's default skips those under a second, and a
plan compiles dozens of them). The test suite points ``VMRRT_CACHE_DIR`` at a fresh folder per
session (``tests/conftest.py``), never the user's.

``cache_hits()`` counts the programs loaded from the cache: JAX reports a load as a backend
compilation too (``vmrrt.model_free.compile_clock.compile_count``), so
``compile_count() - cache_hits()`` is what this process really compiled.
"""

from __future__ import annotations

import os
import pathlib

import jax
from jax import monitoring

ENV = "VMRRT_CACHE_DIR"
MAX_ENV = "VMRRT_CACHE_MAX_MB"
DEFAULT_MAX_MB = 2048
_HIT = "/jax/compilation_cache/cache_hits"
_hits = [0]


def default_dir() -> pathlib.Path:
    """The user cache folder for vmrrt's compiled programs."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "vmrrt" / "jax"


def configured_dir() -> pathlib.Path | None:
    """The folder ``VMRRT_CACHE_DIR`` asks for (the user cache folder where unset); None where set empty (off)."""
    value = os.environ.get(ENV)
    if value is None:
        return default_dir()
    return pathlib.Path(value).expanduser() if value.strip() else None


def enable(path: str | os.PathLike | None = ..., ) -> pathlib.Path | None:
    """Points JAX's persistent cache at ``path`` (default: ``configured_dir()``), or turns it off
    (``path=None``); returns the folder in use, None when off. Safe to call again with another folder."""
    ours = True  # a folder vmrrt owns, pruned to its bound; not a folder the user gave JAX
    if path is ...:
        if ENV not in os.environ and jax.config.jax_compilation_cache_dir:
            path, ours = jax.config.jax_compilation_cache_dir, False  # the user's own JAX setting
        else:
            path = configured_dir()
    if path is not None:
        path = pathlib.Path(path)
    if path == cache_dir():
        return path
    _reset()  # JAX decides once per process whether the cache is used: let it decide again
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if ours:
        prune(path, max_bytes())
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def max_bytes() -> int:
    """The cache folder's size bound, bytes, from ``VMRRT_CACHE_MAX_MB`` (default ``DEFAULT_MAX_MB``)."""
    value = os.environ.get(MAX_ENV, "").strip() or str(DEFAULT_MAX_MB)
    try:
        mb = float(value)
    except ValueError:
        raise ValueError(f"{MAX_ENV} must be a size in MiB, got {value!r}") from None
    if not mb >= 0:
        raise ValueError(f"{MAX_ENV} must be a size in MiB >= 0, got {value!r}")
    return int(mb * 2**20)


def prune(path: str | os.PathLike, limit: int) -> int:
    """Deletes the least recently used files under ``path`` (latest of access and modification time, oldest
    first) until the files left hold at most ``limit`` bytes; returns the bytes freed. A file another process
    deletes or reads meanwhile is skipped; a program whose file is gone is compiled (or traced) again."""
    files = []
    for f in pathlib.Path(path).rglob("*"):
        try:
            st = f.stat()
        except OSError:
            continue
        if f.is_file():
            files.append((max(st.st_atime, st.st_mtime), st.st_size, f))
    total, freed = sum(size for _, size, _ in files), 0
    for _, size, f in sorted(files, key=lambda t: t[0]):
        if total - freed <= limit:
            break
        try:
            f.unlink()
            freed += size
        except OSError:
            pass
    return freed


def cache_dir() -> pathlib.Path | None:
    """The folder JAX's persistent cache uses now, None when it is off."""
    if not jax.config.jax_enable_compilation_cache or not jax.config.jax_compilation_cache_dir:
        return None
    return pathlib.Path(jax.config.jax_compilation_cache_dir)


def cache_hits() -> int:
    """Programs this process loaded from the persistent cache so far."""
    return _hits[0]


def _reset() -> None:
    try:
        from jax._src import compilation_cache
    except ImportError:  # a JAX without it: the first setting of the process stays
        return
    compilation_cache.reset_cache()


def _listener(event: str, **_) -> None:
    _hits[0] += event == _HIT


monitoring.register_event_listener(_listener)

__all__ = ["DEFAULT_MAX_MB", "ENV", "MAX_ENV", "cache_dir", "cache_hits", "configured_dir", "default_dir", "enable",
           "max_bytes", "prune"]
