"""JAX's persistent compilation cache for vmrrt, turned on when ``vmrrt`` is imported.

A second process then loads vmrrt's compiled programs (the camera, the estimators, the planner's
round) from disk instead of compiling them again. One environment variable says where the cache
lives, for this process and for the sweep workers it starts (``vmrrt.app.executors``):

  VMRRT_CACHE_DIR unset   the user cache folder: $XDG_CACHE_HOME/vmrrt/jax (~/.cache/vmrrt/jax)
  VMRRT_CACHE_DIR=PATH    PATH
  VMRRT_CACHE_DIR=        off (nothing read or written)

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
    if path is ...:
        if ENV not in os.environ and jax.config.jax_compilation_cache_dir:
            path = jax.config.jax_compilation_cache_dir  # the user's own JAX setting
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
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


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

__all__ = ["ENV", "cache_dir", "cache_hits", "configured_dir", "default_dir", "enable"]
