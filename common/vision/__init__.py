"""Corner extraction: the corner of the sunroof opening as the intersection of the two straight
edges (paper, section 4), sub-pixel, robust to sparks and glare, with a tracker."""

from common.vision.corners import CornerResult, ExtractorParams, extract_corner

__all__ = ["CornerResult", "ExtractorParams", "extract_corner"]
