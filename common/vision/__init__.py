"""Corner extraction: the corner of the sunroof opening as the intersection of the two straight
edges (paper, section 4), sub-pixel, robust to sparks and glare, and a tracker around it.

    from common.vision import extract_corner, CornerTracker
    res = extract_corner(image)                     # whole frame, coarse-to-fine
    res = extract_corner(image, window=(x0, y0, w, h))
    tracker = CornerTracker(); res = tracker.update(image, predicted_px=None)
    res.x, res.y, res.valid, res.quality, res.reason

Radial lens distortion bends the straight edges; it is estimated from the images (plumb line,
:mod:`common.vision.lens`): a whole-frame search from the frame's own edges, a tracker from the
edges it tracks (``tracker.lens_k``), :func:`calibrate_lens` from a few whole frames for
``ExtractorParams(lens_k=...)``.
"""

from common.vision.calibrate import LensCalibration, calibrate_lens
from common.vision.corners import CornerResult, ExtractorParams, extract_corner
from common.vision.lens import RadialLens
from common.vision.tracker import CornerTracker, TrackerParams

__all__ = ["CornerResult", "CornerTracker", "ExtractorParams", "LensCalibration", "RadialLens",
           "TrackerParams", "calibrate_lens", "extract_corner"]
