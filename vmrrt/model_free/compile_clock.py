"""Compilation, process-wide: wall time spent compiling, the number of XLA compilations, and traces per entry point.

JAX reports each trace, MLIR lowering and backend compilation as a time span through
``jax.monitoring``. Spans nest (tracing a function traces the jitted functions it calls, lowering
runs inside ``.lower()``), so the total is the length of the union of the spans: no second counts
twice. The planner takes the difference of two readings, excludes it from ``plan_time_s`` and
reports it as ``compile_time_s``, whichever kernel compiled: the round kernel, a smoother bucket,
the checks, the camera's.

  c0 = compile_seconds()
  ...                                  # host code that may compile
  compiled = compile_seconds() - c0    # s

``compile_count()`` counts backend (XLA) compilations, and ``TRACES`` counts the traces of vmrrt's
own compiled entry points by name; tests hold both flat where nothing should compile.
"""

from __future__ import annotations

import bisect
import collections

from jax import monitoring

_EVENTS = frozenset(("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                     "/jax/core/compile/backend_compile_duration"))
_BACKEND = "/jax/core/compile/backend_compile_duration"
_union: list[list[float]] = []  # disjoint [start, end] spans of this process, sorted by start
_total = [0.0]  # their summed length, s
_compiles = [0]  # backend compilations
TRACES: collections.Counter = collections.Counter()  # vmrrt entry point -> times traced


def merge_span(union: list[list[float]], start: float, end: float) -> float:
    """Merges the span [start, end] into ``union`` (disjoint spans sorted by start, changed in place);
    returns the seconds it adds to the union's length."""
    i = bisect.bisect_left(union, [start, start])
    if i > 0 and union[i - 1][1] >= start:
        i -= 1
    j, lo, hi, covered = i, start, end, 0.0
    while j < len(union) and union[j][0] <= end:
        lo, hi = min(lo, union[j][0]), max(hi, union[j][1])
        covered += union[j][1] - union[j][0]
        j += 1
    union[i:j] = [[lo, hi]]
    return hi - lo - covered


def _listener(event: str, start: float, end: float, **_) -> None:
    if event in _EVENTS and end > start:
        _total[0] += merge_span(_union, start, end)
        _compiles[0] += event == _BACKEND


monitoring.register_event_time_span_listener(_listener)


def compile_seconds() -> float:
    """Compile time of this process so far (union of JAX's compile spans), s."""
    return _total[0]


def compile_count() -> int:
    """XLA (backend) compilations of this process so far."""
    return _compiles[0]


__all__ = ["TRACES", "compile_count", "compile_seconds", "merge_span"]
