"""Edge points and straight-line hypotheses (paper section 4: the corners are the intersections
of the monitored edges).

Pixel convention everywhere in ``common.vision``: pixel ``(col, row)`` has its centre at
``x = col, y = row`` (OpenCV's convention), so ``x`` runs right and ``y`` down, in px.

Pipeline of this module (all vectorised, no loop over pixels):

1. :func:`edge_points`: Gaussian smoothing, 3x3 Sobel, Canny on those derivatives; every edge
   pixel keeps its unit gradient direction ``n`` (pointing from dark to bright).
2. :func:`line_hypotheses`: a Hough transform restricted to gradient-consistent angles. A line
   is ``n . (p - o) = rho`` with ``n = (cos theta, sin theta)`` the *signed* gradient direction,
   so the two edges of a thin bright streak (opposite gradients) are different lines. Each
   point votes only for ``theta`` within a few bins of its own gradient angle.
3. :func:`fit_line_tls`: total least squares through inlier points, giving a :class:`Line`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class EdgePoints:
    """Edge pixels of an image: ``xy`` (N, 2) px, ``normal`` (N, 2) unit gradient directions
    (dark -> bright), ``magnitude`` (N,) Sobel gradient magnitude (grey levels x 8 per px)."""

    xy: np.ndarray
    normal: np.ndarray
    magnitude: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, mask: np.ndarray) -> EdgePoints:
        """The points where ``mask`` (N,) is true."""
        return EdgePoints(self.xy[mask], self.normal[mask], self.magnitude[mask])


@dataclass(frozen=True)
class Line:
    """A straight edge ``n . p = c`` fitted to edge points.

    ``point`` (2,) px is the centroid of its inliers, ``direction`` (2,) the unit tangent,
    ``normal`` (2,) the unit normal oriented like the image gradient (dark -> bright),
    ``inliers`` (M, 2) px the supporting points, ``magnitude`` their mean gradient magnitude.
    """

    point: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    inliers: np.ndarray
    magnitude: float

    @property
    def support(self) -> int:
        """Number of supporting edge points (about the supported length in px)."""
        return int(self.inliers.shape[0])

    def angle_deg(self) -> float:
        """Angle of the gradient normal, ``atan2(n_y, n_x)`` in degrees (-180, 180]."""
        return float(np.degrees(np.arctan2(self.normal[1], self.normal[0])))


def edge_points(image: np.ndarray, *, smooth_sigma_px: float, canny_low: float,
                canny_high: float) -> EdgePoints:
    """Canny edge pixels of ``image`` (H, W) uint8 with their Sobel gradient directions.

    The image is smoothed with a Gaussian of ``smooth_sigma_px``; thresholds apply to the L2
    magnitude of the 3x3 Sobel derivatives (a blurred step of C grey levels gives about
    ``8 C / (sqrt(2 pi) sigma_total)``).
    """
    smooth = cv2.GaussianBlur(image, (0, 0), smooth_sigma_px) if smooth_sigma_px > 0 else image
    dx = cv2.Sobel(smooth, cv2.CV_16S, 1, 0, ksize=3)
    dy = cv2.Sobel(smooth, cv2.CV_16S, 0, 1, ksize=3)
    edges = cv2.Canny(dx, dy, canny_low, canny_high, L2gradient=True)
    nz = cv2.findNonZero(edges)
    if nz is None:
        empty = np.zeros((0, 2))
        return EdgePoints(empty, empty, np.zeros(0))
    nz = nz.reshape(-1, 2)  # (N, 1, 2) in OpenCV 4, (N, 2) in OpenCV 5
    cols, rows = nz[:, 0], nz[:, 1]
    g = np.stack([dx[rows, cols], dy[rows, cols]], axis=1).astype(np.float64)
    mag = np.hypot(g[:, 0], g[:, 1])
    keep = mag > 0
    xy = np.stack([cols, rows], axis=1).astype(np.float64)[keep]
    return EdgePoints(xy, g[keep] / mag[keep, None], mag[keep])


def _hough_votes(pts: EdgePoints, origin: np.ndarray, n_theta: int, rho_step_px: float,
                 n_rho: int, spread_bins: int) -> np.ndarray:
    """Accumulator (n_theta, n_rho) of votes ``rho = n(theta) . (p - origin)`` for the
    ``2 spread_bins + 1`` angle bins around each point's own gradient angle."""
    theta_pt = np.arctan2(pts.normal[:, 1], pts.normal[:, 0])
    step = 2 * np.pi / n_theta
    k = np.rint(theta_pt / step).astype(np.int64)[:, None] + np.arange(-spread_bins,
                                                                      spread_bins + 1)
    theta = k * step
    rel = pts.xy - origin
    rho = rel[:, 0:1] * np.cos(theta) + rel[:, 1:2] * np.sin(theta)
    ri = np.rint(rho / rho_step_px).astype(np.int64) + n_rho // 2
    ok = (ri >= 0) & (ri < n_rho)
    flat = (k % n_theta)[ok] * n_rho + ri[ok]
    return np.bincount(flat, minlength=n_theta * n_rho).reshape(n_theta, n_rho)


def line_hypotheses(pts: EdgePoints, shape_hw: tuple[int, int], *, theta_step_deg: float,
                    rho_step_px: float, spread_bins: int, min_votes: int,
                    max_lines: int) -> list[tuple[float, float, np.ndarray]]:
    """Peaks of the gradient-restricted Hough accumulator, strongest first.

    Returns up to ``max_lines`` tuples ``(theta_rad, rho_px, origin)`` with the line
    ``(cos theta, sin theta) . (p - origin) = rho``; ``origin`` is the image centre.
    """
    if len(pts) < min_votes:
        return []
    h, w = shape_hw
    origin = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    n_theta = round(360.0 / theta_step_deg)
    n_rho = int(np.ceil(np.hypot(w, h) / rho_step_px)) + 3
    acc = _hough_votes(pts, origin, n_theta, rho_step_px, n_rho, spread_bins).astype(np.float32)
    peaks = (acc >= cv2.dilate(acc, np.ones((5, 5), np.uint8))) & (acc >= min_votes)
    ti, ri = np.nonzero(peaks)
    order = np.argsort(-acc[ti, ri], kind="stable")[:max_lines]
    step = np.radians(theta_step_deg)
    return [(float(ti[i] * step), float((ri[i] - n_rho // 2) * rho_step_px), origin)
            for i in order]


def fit_line_tls(xy: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """Total-least-squares line through ``xy`` (N, 2): returns (centroid (2,), unit direction (2,)).

    The direction is the major axis of the weighted scatter matrix,
    ``phi = 0.5 atan2(2 Sxy, Sxx - Syy)``.
    """
    if weights is None:
        c = np.add.reduce(xy, axis=0) / len(xy)  # xy.mean(axis=0) without its wrapper
        d = xy - c
        S = d.T @ d
    else:
        c = weights @ xy / np.add.reduce(weights)
        d = xy - c
        S = (d * weights[:, None]).T @ d
    phi = 0.5 * np.arctan2(2.0 * S[0, 1], S[0, 0] - S[1, 1])
    return c, np.array([np.cos(phi), np.sin(phi)])


def refine_hypothesis(pts: EdgePoints, theta_rad: float, rho_px: float, origin: np.ndarray, *,
                      inlier_px: float, max_normal_dev_deg: float,
                      min_support: int) -> Line | None:
    """Gather the points of a Hough peak and fit them by TLS, twice (a wide then a tight band).

    Inliers are within ``inlier_px`` of the line (``2 inlier_px`` in the first round) with a
    gradient within ``max_normal_dev_deg`` of the line's normal. None if fewer than
    ``min_support`` points remain.
    """
    n = np.array([np.cos(theta_rad), np.sin(theta_rad)])
    p0 = origin + rho_px * n
    cos_tol = np.cos(np.radians(max_normal_dev_deg))
    for band in (2.0 * inlier_px, inlier_px):
        mask = (np.abs((pts.xy - p0) @ n) < band) & (pts.normal @ n > cos_tol)
        if int(mask.sum()) < min_support:
            return None
        p0, d = fit_line_tls(pts.xy[mask])
        n_new = np.array([-d[1], d[0]])
        n = n_new if np.dot(n_new, n) >= 0 else -n_new
    inl = pts.subset(mask)
    return Line(point=p0, direction=np.array([n[1], -n[0]]), normal=n, inliers=inl.xy,
                magnitude=float(inl.magnitude.mean()))


def same_line(a: Line, b: Line, *, angle_deg: float = 3.0, offset_px: float = 2.0) -> bool:
    """Whether two fitted lines are the same edge (same signed normal, same offset)."""
    if np.dot(a.normal, b.normal) < np.cos(np.radians(angle_deg)):
        return False
    return abs(float(np.dot(b.point - a.point, a.normal))) < offset_px


def detect_lines(pts: EdgePoints, shape_hw: tuple[int, int], *, theta_step_deg: float,
                 rho_step_px: float, spread_bins: int, inlier_px: float,
                 max_normal_dev_deg: float, min_support: int, max_lines: int) -> list[Line]:
    """Distinct straight edges in ``pts``, strongest Hough peak first (duplicates merged)."""
    hyps = line_hypotheses(pts, shape_hw, theta_step_deg=theta_step_deg,
                           rho_step_px=rho_step_px, spread_bins=spread_bins,
                           min_votes=min_support, max_lines=3 * max_lines)
    lines: list[Line] = []
    for theta, rho, origin in hyps:
        line = refine_hypothesis(pts, theta, rho, origin, inlier_px=inlier_px,
                                 max_normal_dev_deg=max_normal_dev_deg, min_support=min_support)
        if line is None or any(same_line(line, other) for other in lines):
            continue
        lines.append(line)
        if len(lines) == max_lines:
            break
    return lines
