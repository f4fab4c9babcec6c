"""The planner's pixel safety margin from the data: the camera's noise, measured on repeated readings.

Teaching by showing reads the camera several times at the same joint angles (start and goal), so
the memory holds groups of readings of one configuration. Within a group, the difference of two
clean readings of a coordinate is ``N(0, 2 σ²)``; corrupted readings (random pixels, swapped
points) lie far away. ``repeat_noise`` takes the MAD scale of those differences and trims them
at ``TRIM`` scales until it settles (outliers leave, the clean core stays), so it measures ``σ``
at 40 % outliers too. ``margin_for`` turns it into the margin: ``max(floor_px, base_px + sigmas · σ̂)``.

Why ``7 σ̂`` by default (``base_px`` 0): the servo reaches an intermediate waypoint within
``max(6 px, 2 σ̂)`` and the plan's readings carry their own noise (about ``4 σ`` on a hull
distance); ``7 σ ≥ 6 + 4 σ`` for ``σ ≥ 2`` px, and below about 1.4 px the 10 px floor (today's
margin) rules. Measured on the flagship at 2 px and 20 % outliers, seeds 0–29, one rollout each:
``7 σ̂`` (13–16 px) 30 of 30 succeed, every joint path clean in ground truth (with the goal image
taught to 0.3 px, ``teach_refined``, and the servo's joint pull at 200 px/rad; before those, the
misses were a goal image 2–4 px off and the servo leaving the planned corridor, not the margin).

Model-free: only joint readings and the image readings delivered at them.

References:
  F. R. Hampel, JASA 1974 (the MAD scale); P. J. Huber, *Robust Statistics*, 1981 (trimming).
"""

from __future__ import annotations

import numpy as np

MAD_NORMAL = 0.6744897501960817  # Φ⁻¹(3/4): median |x| of a standard normal
TRIM = 4.0  # differences beyond this many scales are outliers
MIN_PAIRS = 8  # fewer clean pairwise differences than this: no estimate
DEFAULT_SIGMAS = 7.0
DEFAULT_BASE_PX = 0.0


def repeat_noise(q, y, *, max_iter: int = 10) -> float:
    """Robust per-coordinate pixel noise ``σ̂`` (px) of readings repeated at identical joint angles.

    Args:
      q:        joint angles of the samples, rad                                   (N, nq)
      y:        their readings, NaN where not delivered, px                          (N, ny)
      max_iter: trimming passes at most

    Returns:
      σ̂, px; NaN when fewer than ``MIN_PAIRS`` differences exist (no configuration read twice).
    """
    q, y = np.asarray(q, np.float64), np.asarray(y, np.float64)
    if q.ndim != 2 or y.ndim != 2 or len(q) != len(y):
        raise ValueError(f"repeat_noise needs q (N, nq) and y (N, ny) with one row per sample, got {q.shape}, {y.shape}")
    _, group = np.unique(q, axis=0, return_inverse=True)
    group = group.reshape(-1)
    diffs = []
    for g in np.unique(group):
        Y = y[group == g]
        if len(Y) < 2:
            continue
        a, b = np.triu_indices(len(Y), 1)
        d = np.abs(Y[a] - Y[b]).reshape(-1)
        diffs.append(d[np.isfinite(d)])
    d = np.concatenate(diffs) if diffs else np.zeros(0)
    if len(d) < MIN_PAIRS:
        return float("nan")
    scale = np.median(d) / MAD_NORMAL  # of N(0, 2σ²): σ√2
    for _ in range(max_iter):
        kept = d[d <= TRIM * scale]
        if len(kept) < MIN_PAIRS:
            break
        new = np.median(kept) / MAD_NORMAL
        if abs(new - scale) <= 1e-6 * max(scale, 1e-12):
            scale = new
            break
        scale = new
    return float(scale / np.sqrt(2.0))


def margin_for(noise_px: float, floor_px: float, sigmas: float = DEFAULT_SIGMAS, base_px: float = DEFAULT_BASE_PX) -> float:
    """The pixel safety margin for a camera of measured noise ``noise_px``: ``max(floor_px, base_px + sigmas · noise_px)``.

    A NaN noise (not measured) gives ``floor_px``. Raises ValueError for a negative floor, base or multiple.
    """
    if not (floor_px >= 0 and sigmas >= 0 and base_px >= 0):
        raise ValueError(f"margin_for needs floor_px, sigmas and base_px >= 0, got {floor_px}, {sigmas}, {base_px}")
    if not np.isfinite(noise_px):
        return float(floor_px)
    return float(max(floor_px, base_px + sigmas * noise_px))


__all__ = ["DEFAULT_BASE_PX", "DEFAULT_SIGMAS", "margin_for", "repeat_noise"]
