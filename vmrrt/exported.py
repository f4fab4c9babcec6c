"""vmrrt's large programs kept on disk as traced programs (``jax.export``), beside JAX's compilation cache.

JAX's persistent cache (``vmrrt.compile_cache``) stores compiled code, but finding it there means
tracing and lowering the Python function again: for the planner's programs (the whole plan, the
roots' fits, the path smoothing) that is most of a second process's start. ``exported_jit`` is
``jax.jit`` for such a function whose first call for a signature also writes the traced program
(StableHLO, ``jax.export``) to ``<cache folder>/exported/``; a later process reads it back and
compiles it (a persistent-cache hit) without running the function's Python.

A program's file name hashes everything it depends on: the function's name, its static arguments,
the pytree structure, shapes and dtypes of the others, the JAX version, the backend and device
kind, and the source of every ``vmrrt`` module (an edit makes new files; old ones are never read again, and
``compile_cache.prune`` deletes the least recently used once the cache folder outgrows its bound).
With the cache off (``VMRRT_CACHE_DIR=``) it is plain ``jax.jit``. Calls whose arguments it cannot
describe (a leaf that is not an array) also go to plain ``jax.jit``.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import pathlib
import pickle
import tempfile
import threading
import warnings

import jax
import numpy as np

from vmrrt import compile_cache

_SOURCE: list[str] = []  # the hash of vmrrt's source, computed once


def source_hash() -> str:
    """sha256 of every ``vmrrt`` module's path and text (the programs' code)."""
    if not _SOURCE:
        root = pathlib.Path(__file__).resolve().parent
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
        _SOURCE.append(h.hexdigest())
    return _SOURCE[0]


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray))


def _shape_dtype(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype, weak_type=bool(getattr(x, "weak_type", False)))


def _function_name(f) -> str | None:
    """A name that identifies ``f``'s code across processes: a module-level function's, or a method's of an
    object with a ``key`` string (a ``Camera``'s structure digest); None for anything else (a closure, a lambda)."""
    if inspect.ismethod(f) and isinstance(getattr(f.__self__, "key", None), str):
        cls = type(f.__self__)
        return f"{cls.__module__}.{cls.__qualname__}.{f.__name__}@{f.__self__.key}"
    if inspect.isfunction(f) and f.__closure__ is None and "<" not in f.__qualname__:
        return f"{f.__module__}.{f.__qualname__}"
    return None


def _structure(arg) -> str | None:
    """The pytree structure of an argument as a string that means the same in every process; None where it
    holds an object known by its identity only."""
    if isinstance(arg, jax.tree_util.Partial):
        name = _function_name(arg.func)
        return None if name is None else f"Partial[{name}]{jax.tree.structure((arg.args, arg.keywords))!r}"
    text = repr(jax.tree.structure(arg))
    return None if " at 0x" in text else text


def exported_jit(fun=None, *, static_argnums: tuple[int, ...] = (), donate_argnums: tuple[int, ...] = ()):
    """``jax.jit(fun, static_argnums=..., donate_argnums=...)`` whose traced programs persist (module docstring).

    Positional arguments only. Returns a callable with ``fun``'s signature and result."""
    if fun is None:
        return functools.partial(exported_jit, static_argnums=static_argnums, donate_argnums=donate_argnums)
    static_argnums, donate_argnums = tuple(static_argnums), tuple(donate_argnums)
    jitted = jax.jit(fun, static_argnums=static_argnums, donate_argnums=donate_argnums)
    name = f"{fun.__module__}.{fun.__qualname__}"
    loaded: dict[str, tuple] = {}  # file key -> (jitted program of the flat arguments, output tree)
    lock = threading.Lock()  # callers on several threads (a batch's device threads) trace or read a program once

    @functools.wraps(fun)
    def call(*args):
        folder = compile_cache.cache_dir()
        dynamic = [i for i in range(len(args)) if i not in static_argnums]
        flat = [jax.tree.flatten(args[i]) for i in dynamic]
        leaves = [leaf for lv, _ in flat for leaf in lv]
        if folder is None or not all(_is_array(leaf) for leaf in leaves):
            return jitted(*args)
        try:
            static = repr(tuple(args[i] for i in static_argnums))
        except Exception:  # noqa: BLE001 - an argument without a repr: nothing to key a file on
            return jitted(*args)
        if " at 0x" in static:  # an object's identity, not its value: no stable key
            return jitted(*args)
        trees = tuple(t for _, t in flat)
        structures = tuple(_structure(args[i]) for i in dynamic)
        if None in structures:
            return jitted(*args)
        sig = (name, static, structures, tuple(map(repr, map(_shape_dtype, leaves))), jax.__version__,
               jax.default_backend(), jax.devices()[0].device_kind, source_hash())
        key = hashlib.sha256(repr(sig).encode()).hexdigest()[:32]
        with lock:
            if key not in loaded:
                loaded[key] = _load_or_export(folder / "exported" / f"{fun.__name__}-{key}", fun, args, dynamic,
                                              trees, leaves, donate_argnums)
        program, out_tree = loaded[key]
        if program is None:
            return jitted(*args)
        return jax.tree.unflatten(out_tree, program(*leaves))

    call.jitted = jitted
    return call


def _load_or_export(path: pathlib.Path, fun, args, dynamic, trees, leaves, donate_argnums):
    """(the program of the flat leaves, output tree) read from ``path`` or traced and written there; (None, None)
    where ``jax.export`` cannot take the function (then plain jit runs it)."""
    sizes = [t.num_leaves for t in trees]
    starts = np.cumsum([0] + sizes)
    donated = tuple(j for pos, i in enumerate(dynamic) if i in donate_argnums for j in range(starts[pos], starts[pos + 1]))
    try:
        blob = path.with_suffix(".bin").read_bytes()
        out_tree = pickle.loads(path.with_suffix(".tree").read_bytes())
        exp = jax.export.deserialize(blob)
        for f in (path.with_suffix(".bin"), path.with_suffix(".tree")):
            os.utime(f)  # used now: ``compile_cache.prune`` deletes the least recently used files first
    except Exception:  # noqa: BLE001 - missing, half-written by an older vmrrt, damaged: traced again
        exp = None
    if exp is None:
        def flat_fun(*flat_leaves):
            parts = [jax.tree.unflatten(t, flat_leaves[starts[p]:starts[p + 1]]) for p, t in enumerate(trees)]
            full = list(args)
            for p, i in enumerate(dynamic):
                full[i] = parts[p]
            out = fun(*full)
            out_leaves, tree = jax.tree.flatten(out)
            out_tree_box.append(tree)
            return tuple(out_leaves)

        out_tree_box: list = []
        try:
            exp = jax.export.export(jax.jit(flat_fun))(*[_shape_dtype(x) for x in leaves])
            blob, tree_blob = exp.serialize(), pickle.dumps(out_tree_box[0])
        except Exception as e:  # noqa: BLE001 - e.g. a primitive export does not take: the function still runs
            warnings.warn(f"vmrrt: {path.name} is not kept on disk ({type(e).__name__}: {e}); it is traced in every process",
                          RuntimeWarning, stacklevel=3)
            return None, None
        out_tree = out_tree_box[0]
        _write(path.with_suffix(".tree"), tree_blob)
        _write(path.with_suffix(".bin"), blob)
    return jax.jit(exp.call, donate_argnums=donated), out_tree


def _write(path: pathlib.Path, data: bytes) -> None:
    """Writes ``data`` atomically (a reader never sees half a file); an unwritable folder is skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except OSError:
        pass


__all__ = ["exported_jit", "source_hash"]
