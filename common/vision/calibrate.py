"""Plumb-line self-calibration of the lens's radial distortion from whole frames of the corner.

The two edges of the sunroof opening are images of straight roof edges, and in a whole frame
they run far beyond the corner (hundreds of px). Their bending there is what the division
model of :mod:`common.vision.lens` straightens: the information on ``k`` of an edge grows with
about the fifth power of its length, so one whole frame says more than a hundred tracking
windows. :func:`calibrate_lens` finds the corner (:func:`~common.vision.corners.locate_corner`),
samples each edge from its straight part out to ``max_edge_px`` along the ray
(:func:`~common.vision.subpixel.sample_edge`), fits a robust line to the undistorted samples and
accumulates the plumb-line normal equations, re-linearised at the new ``k`` each iteration.
Nothing is read from a camera model; only the images.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from common.vision.corners import (
    ExtractorParams,
    check_image,
    frame_lens_equations,
    locate_corner,
)
from common.vision.lens import LensStats, RadialLens


@dataclass(frozen=True)
class LensCalibration:
    """Result of :func:`calibrate_lens`: ``k`` the division coefficient (None if no frame gave
    a long enough edge), ``stderr`` its standard error (:attr:`LensStats.stderr`), ``edges``
    the number of edges used, ``frames`` the frames with a valid corner."""

    k: float | None
    stderr: float
    edges: int
    frames: int


def calibrate_lens(images: Iterable[np.ndarray], params: ExtractorParams | None = None, *,
                   iterations: int = 2, max_edge_px: float = 700.0) -> LensCalibration:
    """The lens coefficient ``k`` that straightens the corner's edges in whole frames
    ``images`` (each (H, W) uint8, one camera, the corner anywhere; disturbed frames are
    tolerated through the robust fits and the information weighting). See the module
    docstring; the result goes into ``ExtractorParams(lens_k=...)``."""
    p = replace(params or ExtractorParams(), lens_k=None, lens_from_frame=False)
    if iterations < 1 or not max_edge_px > 0:
        raise ValueError("calibrate_lens needs iterations >= 1 and max_edge_px > 0")
    frames = [(im, im.astype(np.float32)) for im in map(check_image, images)]
    k, stats, n_frames = 0.0, LensStats(), 0
    for _ in range(iterations):
        stats, n_frames = LensStats(), 0
        for im, im_f in frames:
            lens = RadialLens.for_image(k, (im.shape[1], im.shape[0]))
            fit = locate_corner(im, params=p, lens=lens)[1]
            if fit is None:
                continue
            n_frames += 1
            for eq in frame_lens_equations(im_f, fit, lens, p, max_edge_px):
                stats = stats.add(*eq)
        est = stats.estimate()
        if est is None:
            return LensCalibration(None, math.inf, 0, n_frames)
        k = max(min(est, 0.25), -0.25)
    return LensCalibration(k, stats.stderr, stats.edges, n_frames)
