"""Wall time spent compiling (tracing, lowering, XLA compilation), process-wide, as a running total.

JAX reports each trace, MLIR lowering and backend compilation as a time span through
``jax.monitoring``. Spans nest (tracing a function traces the jitted functions it calls, lowering
runs inside ``.lower()``), so the total is the length of the union of the spans: no second counts
twice. The planner takes the difference of two readings, excludes it from ``plan_time_s`` and
reports it as ``compile_time_s``, whichever kernel compiled: the round kernel, a smoother bucket,
the checks, the camera's.

  c0 = compile_seconds()
  ...                                  # host code that may compile
  compiled = compile_seconds() - c0    # s
"""

from __future__ import annotations

import bisect

from jax import monitoring

_EVENTS = frozenset(("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                     "/jax/core/compile/backend_compile_duration"))
_union: list[list[float]] = []  # disjoint [start, end] spans, sorted by start
_total = [0.0]  # their summed length, s


def _add(start: float, end: float) -> None:
    """Merges the span [start, end] into the union and updates the total."""
    i = bisect.bisect_left(_union, [start, start])
    if i > 0 and _union[i - 1][1] >= start:
        i -= 1
    j = i
    lo, hi = start, end
    while j < len(_union) and _union[j][0] <= end:
        lo, hi = min(lo, _union[j][0]), max(hi, _union[j][1])
        _total[0] -= _union[j][1] - _union[j][0]
        j += 1
    _union[i:j] = [[lo, hi]]
    _total[0] += hi - lo


def _listener(event: str, start: float, end: float, **_) -> None:
    if event in _EVENTS and end > start:
        _add(start, end)


monitoring.register_event_time_span_listener(_listener)


def compile_seconds() -> float:
    """Compile time of this process so far (union of JAX's compile spans), s."""
    return _total[0]


__all__ = ["compile_seconds"]
