"""A colour-blob tracker: image points with identities found in an RGB image, from pixels alone.

Each tracked point carries a small marker of its own colour (a flat-shaded, fully saturated hue,
as printed markers would be). Per identity the tracker keeps the pixels of its hue band
(OpenCV HSV thresholds), takes the largest connected blob, and reports its centroid with
sub-pixel precision; a blob that is not round enough (a marker half hidden behind the box or cut
by the image border) is not reported, since its centroid would be displaced. Nothing here knows a
model, a projection or a pose: the readings come from the pixels and the colour table only.

Pixel convention: the centre of pixel (row r, column c) is at ``(u, v) = (c + 0.5, r + 0.5)``, the
convention of ``vmrrt.world.camera`` (u to the right, v down, the image spans [0, W] x [0, H]).
"""

from __future__ import annotations

import colorsys
import dataclasses

import cv2
import numpy as np

HUE_BAND = 8            # OpenCV hue units (0-179) either side of a marker's hue
MIN_SATURATION = 120    # of 255: markers are fully saturated, the scene's surfaces are not
MIN_VALUE = 80          # of 255
MIN_AREA_PX = 12        # smallest blob reported, pixels (a marker in view covers 25 or more)
MIN_FILL = 0.8          # blob area over its enclosing circle's: a whole disc 0.83 or more, a part of one less


@dataclasses.dataclass(frozen=True)
class Tracker:
    """What the tracker knows: one marker colour per tracked point.

    Attributes:
      colours:  RGB in [0, 1] per point index, None for a point that carries no marker
                (never reported)                                                  (npts,)
      min_fill: blob area over the area of its smallest enclosing circle below which a blob is
                not reported (partial occlusion)
      min_area: smallest blob reported, pixels
    """

    colours: tuple[tuple[float, float, float] | None, ...]
    min_fill: float = MIN_FILL
    min_area: int = MIN_AREA_PX

    def __post_init__(self):
        hues = [self.hue(i) for i in range(len(self.colours)) if self.colours[i] is not None]
        for i, h in enumerate(hues):
            for g in hues[i + 1:]:
                if min(abs(h - g), 180 - abs(h - g)) <= 2 * HUE_BAND:
                    raise ValueError(f"marker hues {h} and {g} (OpenCV units) are closer than 2 x {HUE_BAND}: "
                                     "the tracker could not tell them apart")

    @property
    def npts(self) -> int:
        return len(self.colours)

    def hue(self, i: int) -> int:
        """OpenCV hue (0-179) of point i's marker."""
        h, _, _ = colorsys.rgb_to_hsv(*self.colours[i])
        return int(round(h * 180)) % 180

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """Tracked points of one image: (H, W, 3) uint8 RGB -> (npts * 2,) pixels, NaN pair where not found."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"the tracker expects an RGB image (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        out = np.full((self.npts, 2), np.nan)
        # the saturated, bright pixels (every band's candidates) are found in one pass over the image; each band
        # is then thresholded and labelled only inside the bounding box of its candidates (markers are small)
        xy = cv2.findNonZero(cv2.inRange(hsv, (0, MIN_SATURATION, MIN_VALUE), (179, 255, 255)))
        if xy is None:
            return out.reshape(-1)
        xy = xy[:, 0]
        hues = hsv[xy[:, 1], xy[:, 0], 0].astype(np.int32)
        for i, colour in enumerate(self.colours):
            if colour is not None:
                h = self.hue(i)
                inband = np.abs((hues - h + 90) % 180 - 90) <= HUE_BAND  # circular hue distance
                if inband.any():
                    out[i] = self._find(hsv, h, xy[inband])
        return out.reshape(-1)

    def _find(self, hsv: np.ndarray, hue: int, xy: np.ndarray) -> np.ndarray:
        """Centroid (u, v) of the largest round blob of one hue band, NaN pair when none; ``xy`` (N, 2): the band's
        pixels (column, row)."""
        x0, y0 = xy.min(0)
        bw, bh = xy.max(0) - (x0, y0) + 1
        roi = hsv[y0:y0 + bh, x0:x0 + bw]
        lo, hi = hue - HUE_BAND, hue + HUE_BAND
        mask = cv2.inRange(roi, (max(lo, 0), MIN_SATURATION, MIN_VALUE), (min(hi, 179), 255, 255))
        if lo < 0 or hi > 179:  # the band wraps around red
            wrap = (lo + 180, 179) if lo < 0 else (0, hi - 180)
            mask |= cv2.inRange(roi, (wrap[0], MIN_SATURATION, MIN_VALUE), (wrap[1], 255, 255))
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return np.full(2, np.nan)
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[best, cv2.CC_STAT_AREA])
        if area < self.min_area:
            return np.full(2, np.nan)
        x, y, w, h = (int(stats[best, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        H, W = hsv.shape[:2]
        if x + x0 == 0 or y + y0 == 0 or x + x0 + w == W or y + y0 + h == H:
            return np.full(2, np.nan)  # cut by the image border: the centre is unknown
        ys, xs = np.nonzero(labels[y:y + h, x:x + w] == best)
        pts = np.stack([xs + x, ys + y], axis=1).astype(np.float32)
        _, radius = cv2.minEnclosingCircle(pts)
        fill = area / (np.pi * max(radius, 0.5) ** 2)
        if fill < self.min_fill:
            return np.full(2, np.nan)
        return centroids[best] + (x0 + 0.5, y0 + 0.5)


def palette(n: int, start_deg: float = 40.0, stop_deg: float = 320.0) -> list[tuple[float, float, float]]:
    """n fully saturated marker colours, hues evenly spaced in [start, stop] degrees (red, the
    obstacle's colour, left out)."""
    hues = np.linspace(start_deg, stop_deg, n) / 360.0 if n > 1 else [start_deg / 360.0]
    return [tuple(float(c) for c in colorsys.hsv_to_rgb(h, 1.0, 1.0)) for h in hues]


__all__ = ["Tracker", "palette"]
