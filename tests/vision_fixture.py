"""A small synthetic corner image for the vision tests (independent of the simulated cell).

A wedge with apex ``corner_px`` between the rays at ``angle1_deg`` and ``angle2_deg`` (image
axes, y down), its tip rounded with ``radius_px``, blurred, noised and quantised. The true
corner is the intersection of the straight edges.

The edge is drawn analytically, ``I = hi + (lo - hi) Phi(-sd / sigma)`` with ``sd`` the signed
distance to the rounded wedge and ``sigma^2 = blur^2 + 1/12`` (Gaussian blur of a pixel-area
average): exact for the straight edges. (Point supersampling would quantise the edge position
to 1/s px along near-axis edges, ~0.1 px at s = 4, more than the accuracy under test.)
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtr


def _unit(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([np.cos(a), np.sin(a)])


def wedge_signed_distance(shape_hw, corner_px, angle1_deg, angle2_deg, radius_px):
    """Signed distance (H, W) px of each pixel centre to the rounded wedge (< 0 inside)."""
    h, w = shape_hw
    X, Y = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    return wedge_signed_distance_at(np.stack([X, Y], axis=-1), corner_px, angle1_deg,
                                    angle2_deg, radius_px)


def wedge_signed_distance_at(xy, corner_px, angle1_deg, angle2_deg, radius_px):
    """Signed distance (...) px of the points ``xy`` (..., 2) to the rounded wedge."""
    d1, d2 = _unit(angle1_deg), _unit(angle2_deg)
    half = 0.5 * np.arccos(np.clip(np.dot(d1, d2), -1, 1))
    bis = (d1 + d2) / np.linalg.norm(d1 + d2)
    apex = np.asarray(corner_px, float) + radius_px / np.sin(half) * bis
    P = np.asarray(xy, float) - apex
    n1 = np.array([-d1[1], d1[0]]) * np.sign(np.dot([-d1[1], d1[0]], d2))
    n2 = np.array([-d2[1], d2[0]]) * np.sign(np.dot([-d2[1], d2[0]], d1))
    depth = np.minimum(P @ n1, P @ n2)  # > 0 inside the inner wedge
    dist = np.full(P.shape[:-1], np.inf)
    for d in (d1, d2):  # distance to each ray of the inner (shrunken) wedge
        t = np.clip(P @ d, 0, None)
        dist = np.minimum(dist, np.hypot(P[..., 0] - t * d[0], P[..., 1] - t * d[1]))
    return np.where(depth > 0, -depth, dist) - radius_px


def corner_image(shape_hw=(160, 200), corner_px=(97.3, 81.6), angle1_deg=3.0,
                 angle2_deg=95.0, radius_px=8.0, polarity="dark", inside=60.0, outside=170.0,
                 blur_px=1.2, noise=2.0, seed=0):
    """uint8 (H, W) image of a rounded wedge; ``polarity`` "dark": wedge darker than around."""
    sd = wedge_signed_distance(shape_hw, corner_px, angle1_deg, angle2_deg, radius_px)
    lo, hi = (inside, outside) if polarity == "dark" else (outside, inside)
    img = hi + (lo - hi) * ndtr(-sd / np.sqrt(blur_px**2 + 1.0 / 12.0))
    return finish(img, noise=noise, seed=seed)


def finish(img, *, noise=2.0, seed=0):
    """Add Gaussian noise (seeded), clip and quantise a float image to uint8."""
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def add_lamp(img, center_px, radius_px, level=250.0):
    """A saturated bright disc with a soft rim (glare with its own, curved, edges)."""
    h, w = img.shape
    X, Y = np.meshgrid(np.arange(w), np.arange(h))
    r = np.hypot(X - center_px[0], Y - center_px[1])
    a = np.clip((radius_px * 1.4 - r) / (radius_px * 0.4), 0, 1)
    return np.clip(img * (1 - a) + level * a, 0, 255).astype(np.uint8)


def add_streaks(img, segments, level=255, thickness=2):
    """Bright straight streaks (welding sparks): ``segments`` ((x0, y0), (x1, y1)) px."""
    out = img.copy()
    for (a, b) in segments:
        cv2.line(out, tuple(map(int, a)), tuple(map(int, b)), int(level), thickness, cv2.LINE_AA)
    return out
