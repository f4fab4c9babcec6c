"""Teaching by showing: the robot is put at a configuration and the camera's readings there are
taken several times; what is taught is robust to outlier readings. Two rules, for two users:

* ``teach_median`` (the servo's goal image): the per-coordinate median of ``repeats`` readings.
* ``teach_consensus`` (the planner's keyframes and memory): per point, the median of the largest
  group of mutually agreeing readings, with readings re-taken where no majority agrees.
* ``teach_refined`` (the planner's keyframes on a noisy camera): more readings, as many as the
  measured noise asks for (``readings_for``), averaged per point around the consensus with the
  readings beyond a few noise scales trimmed away. Five readings of a 2 px camera teach a goal
  image whose worst point is 2-4 px from the true one; the servo then reaches a wrong view.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.types import Observer


def median_observer(observer: Observer, repeats: int) -> Observer:
    """An observer that returns the per-coordinate median of ``repeats`` readings of each ``q``.

    With outliers in a fraction p of the readings of a point, the median is wrong only when at least
    half the repeats are (for p = 0.11 and 9 repeats, about 1e-3).
    """

    def observe(key, q):
        n = q.shape[0]
        y = observer(key, jnp.tile(q, (repeats, 1)))
        return jnp.nanmedian(y.reshape(repeats, n, -1), axis=0)

    return observe


def teach_median(key, observer: Observer, q, ns: int, repeats: int = 9) -> jax.Array:
    """Teach by showing (the servo's goal image): the per-coordinate median of ``repeats`` readings of the target at ``q`` (nq,) -> (ns,)."""
    q = jnp.asarray(q, jnp.float32)
    return median_observer(observer, repeats)(key, q[None])[0, :ns]


def teach_consensus(key: jax.Array, observer: Observer, q, n: int = 5, pad_to: int | None = None, agree_px: float = 3.0,
          max_repeats: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Teach by showing (the planner's keyframes): the consensus of agreeing readings at each configuration,
    taken ``n`` at a time and re-taken where they disagree.

    A point's taught reading is the median of its readings that lie within ``agree_px`` of their
    per-coordinate median; when fewer than a majority of the ``n`` readings agree (outliers have
    corrupted the median), ``n`` more readings are taken there, up to ``max_repeats`` times in all.

    Args:
      key:         PRNG key passed to the observer
      observer:    ``(key, q (B, nq)) -> y (B, ny)``
      q:           configurations to teach, rad                          (m, nq)
      n:           readings per configuration and repeat
      pad_to:      call the observer with this many rows (extra rows repeat the last
                   configuration and are discarded), so a jitted camera sees one batch size
      agree_px:    readings of a point within this distance of its median agree, px
      max_repeats: rounds of ``n`` readings at most

    Returns:
      taught reading per configuration (NaN pair where most readings miss the point) (m, ny),
      the raw configurations (m * n * repeats, nq) and readings (same rows, ny).
    """
    q = np.asarray(q, np.float32)
    m = q.shape[0]
    qs, ys, todo = [], [], np.arange(m)
    per = [[] for _ in range(m)]  # readings per configuration
    for r, kr in enumerate(jax.random.split(key, max_repeats)):
        reps = np.repeat(q[todo], n, axis=0)
        call = reps if pad_to is None or pad_to <= len(reps) else np.concatenate([reps, np.repeat(reps[-1:], pad_to - len(reps), 0)])
        y = np.asarray(observer(kr, jnp.asarray(call)), np.float32)[: len(reps)]
        qs.append(reps)
        ys.append(y)
        for j, i in enumerate(todo):
            per[i].append(y[j * n:(j + 1) * n])
        taught, agreed = zip(*(consensus(np.concatenate(per[i]), n, agree_px) for i in range(m)))
        todo = np.array([i for i in range(m) if not agreed[i]], np.int64)
        if len(todo) == 0:
            break
    return np.stack(taught).astype(np.float32), np.concatenate(qs), np.concatenate(ys)


def consensus(y: np.ndarray, n: int, agree_px: float) -> tuple[np.ndarray, bool]:
    """Per point, the median of the largest group of agreeing readings (NaN where most readings miss it),
    and whether every seen point has a group of more than ``n / 2`` readings. ``y``: (r, ny).

    A reading's group: the readings of the point within ``agree_px`` of it. Corrupted readings
    scatter, so they rarely agree with each other; the median of five is wrong once three of them
    are corrupted, the largest group is not.
    """
    r, ny = y.shape
    Y = y.reshape(r, ny // 2, 2).transpose(1, 0, 2)  # (npts, r, 2)
    seen = np.all(np.isfinite(Y), axis=-1)  # (npts, r)
    with np.errstate(invalid="ignore"):
        close = np.linalg.norm(Y[:, :, None] - Y[:, None, :], axis=-1) <= agree_px  # (npts, r, r), False for NaN
    support = close.sum(-1)
    best = np.argmax(support, axis=1)
    group = close[np.arange(len(Y)), best]  # (npts, r)
    out = np.full((len(Y), 2), np.nan)
    ok = True
    for i in range(len(Y)):
        if seen[i].sum() * 2 <= r:
            continue  # most readings miss the point: not delivered there
        out[i] = np.median(Y[i][group[i]], axis=0)
        ok &= bool(group[i].sum() * 2 > n)
    return out.reshape(ny), ok


def readings_for(noise_px: float, precision_px: float, max_readings: int) -> int:
    """Readings whose mean has standard error ``precision_px`` at noise ``noise_px`` (per coordinate):
    ``ceil((σ̂ / precision)²)``, at most ``max_readings``; 0 where the noise is not measured (NaN)."""
    if not precision_px > 0 or max_readings < 1:
        raise ValueError(f"readings_for needs precision_px > 0 and max_readings >= 1, got {precision_px}, {max_readings}")
    if not np.isfinite(noise_px):
        return 0
    return int(min(max_readings, np.ceil((max(float(noise_px), 0.0) / precision_px) ** 2)))


def teach_refined(key: jax.Array, observer: Observer, q, taught, noise_px: float, readings: int, pad_to: int,
                  cut_sigmas: float = 4.0, floor_px: float = 3.0, passes: int = 3) -> tuple[np.ndarray, int]:
    """Refines taught readings with ``readings`` more readings per configuration: per point, the mean of the
    new readings within ``max(floor_px, cut_sigmas σ̂)`` of the current estimate, ``passes`` times from the
    taught reading (a trimmed mean: outliers lie beyond, a clean 2-D reading lies within 4 σ with
    probability 1 − 3e-4).

    A point keeps its taught reading where fewer than half its new readings fall within the radius (or it
    was not taught: NaN).

    Args:
      key:       PRNG key (the observer's)
      observer:  ``(key, q (B, nq)) -> y (B, ny)``, called with ``pad_to`` rows at a time
      q:         configurations, rad                                  (m, nq)
      taught:    their taught readings, px                            (m, ny)
      noise_px:  the measured noise σ̂, px
      readings:  new readings per configuration

    Returns:
      (refined readings (m, ny), readings taken m · readings)
    """
    q, taught = np.asarray(q, np.float32), np.asarray(taught, np.float64)
    m, ny = taught.shape
    if q.shape[0] != m or readings < 1 or pad_to < 1:
        raise ValueError(f"teach_refined needs q (m, nq) and taught (m, ny) with readings, pad_to >= 1, got {q.shape}, "
                         f"{taught.shape}, {readings}, {pad_to}")
    reps = np.repeat(q, readings, axis=0)
    calls = -(-len(reps) // pad_to)
    padded = np.concatenate([reps, np.repeat(reps[-1:], calls * pad_to - len(reps), 0)])
    y = np.concatenate([np.asarray(observer(jax.random.fold_in(key, c), jnp.asarray(padded[c * pad_to:(c + 1) * pad_to])))
                        for c in range(calls)])[: len(reps)].astype(np.float64)
    Y = y.reshape(m, readings, ny // 2, 2)
    centre = taught.reshape(m, 1, ny // 2, 2)
    radius = max(floor_px, cut_sigmas * float(noise_px))
    out = centre
    for _ in range(passes):
        with np.errstate(invalid="ignore"):
            keep = np.linalg.norm(Y - out, axis=-1) <= radius  # (m, r, npts), False for NaN
        n = keep.sum(axis=1)[:, None, :, None]
        mean = np.where(keep[..., None], Y, 0.0).sum(axis=1, keepdims=True) / np.maximum(n, 1)
        out = np.where(n * 2 > readings, mean, centre)
    return out.reshape(m, ny).astype(np.float32), int(len(reps))


__all__ = ["consensus", "median_observer", "readings_for", "teach_consensus", "teach_median", "teach_refined"]
