"""Corner extraction: the corner of the sunroof opening as the intersection of the two straight
edges (paper, section 4), sub-pixel, robust to sparks and glare, and a tracker around it.

    from common.vision import extract_corner, CornerTracker
    res = extract_corner(image)                     # whole frame, coarse-to-fine
    res = extract_corner(image, window=(x0, y0, w, h))
    tracker = CornerTracker(); res = tracker.update(image, predicted_px=None)
    res.x, res.y, res.valid, res.quality, res.reason
"""

from common.vision.corners import CornerResult, ExtractorParams, extract_corner
from common.vision.tracker import CornerTracker, TrackerParams

__all__ = ["CornerResult", "CornerTracker", "ExtractorParams", "TrackerParams",
           "extract_corner"]
