"""Partial images: only the pixels near the expected edges are real (the tracker's fast path).

The fast path (:mod:`common.vision.refit`) reads nothing but intensity profiles across the two
edges it re-measures: a strip of ``profile_half_width_px + GUARD_SAMPLES`` px on each side of
each edge, over the edge's straight part. A frame source that can make pixels on demand (the
simulated camera, whose cost is the rendering) therefore renders only a *band* around those
edges first, and the rest of the window only when the fast path cannot answer from the band.

A :class:`Band` is a union of capsules: the points within ``radius_px`` of one of its segments.
The fast path checks, before each of its passes, that every profile it is about to sample lies
in its edge's capsule (:meth:`Band.holds`); if one does not, it declines ("uncovered") and the
tracker completes the image (:class:`PartialImage`) and starts again. So a corner measured from
a partial image is the corner measured from the whole image, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

BILINEAR_REACH_PX = 1.5  # a bilinear sample reads pixels up to sqrt(2) px away


@dataclass(frozen=True)
class Band:
    """The points within ``radius_px`` of segment ``k`` of ``segments_px`` (k, 2, 2): start and
    end (x, y) px, one segment per edge in the fast path's edge order."""

    segments_px: np.ndarray
    radius_px: float

    def __post_init__(self) -> None:
        seg = np.asarray(self.segments_px, float)
        if seg.ndim != 3 or seg.shape[1:] != (2, 2) or not np.all(np.isfinite(seg)):
            raise ValueError(f"Band segments must be finite (k, 2, 2) px, got shape {seg.shape}")
        if not self.radius_px > 0:
            raise ValueError(f"Band radius must be > 0 px, got {self.radius_px}")
        object.__setattr__(self, "segments_px", seg)

    def shifted(self, offset_px: np.ndarray | tuple[float, float]) -> Band:
        """The same band with every point moved by ``offset_px`` (2,) (e.g. frame -> crop)."""
        return Band(self.segments_px + np.asarray(offset_px, float), self.radius_px)

    def distance_px(self, k: int, points_px: np.ndarray) -> np.ndarray:
        """Distance (m,) of ``points_px`` (m, 2) from segment ``k``:
        ``|p - a - clip(((p - a) . (b - a)) / |b - a|^2, 0, 1) (b - a)|``."""
        a, b = self.segments_px[k]
        ab = b - a
        ap = np.asarray(points_px, float).reshape(-1, 2) - a
        t = np.clip(ap @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        return np.hypot(*(ap - t[:, None] * ab).T)

    def holds(self, k: int, points_px: np.ndarray, reach_px: float = BILINEAR_REACH_PX) -> bool:
        """True when every point of ``points_px`` (m, 2), grown by ``reach_px``, lies in capsule
        ``k``. A capsule is convex: the vertices of a profile strip decide for the whole strip."""
        if not 0 <= k < len(self.segments_px):
            return False
        return bool(np.all(self.distance_px(k, points_px) <= self.radius_px - reach_px))

    def tiles(self, box_px: tuple[int, int, int, int], tile_px: int) -> np.ndarray:
        """Top-left corners (n, 2) int of the ``tile_px`` tiles of ``box_px`` (x0, y0, w, h; w
        and h multiples of ``tile_px``) that hold a point of the band: a tile is taken when its
        centre is within ``radius + half its diagonal`` of a segment (a superset)."""
        x0, y0, w, h = box_px
        if w % tile_px or h % tile_px:
            raise ValueError(f"box {box_px} is not a whole number of {tile_px} px tiles")
        gx, gy = np.meshgrid(x0 + tile_px * np.arange(w // tile_px),
                             y0 + tile_px * np.arange(h // tile_px))
        origins = np.column_stack([gx.ravel(), gy.ravel()])
        centres = origins + 0.5 * (tile_px - 1)
        reach = self.radius_px + (tile_px - 1) / np.sqrt(2.0)
        near = np.zeros(len(origins), bool)
        for k in range(len(self.segments_px)):
            near |= self.distance_px(k, centres) <= reach
        return origins[near]


@dataclass(frozen=True)
class PartialImage:
    """An image whose pixels are real only inside ``band`` (image px), and how to get the
    whole of it: ``complete()`` returns the image with every pixel real (the same values
    inside the band). What a tracker is given when the frame source renders on demand."""

    image: np.ndarray
    band: Band
    complete: Callable[[], np.ndarray]
