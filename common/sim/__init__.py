"""The simulated sunroof-fitting cell (paper section 4): scene, four tool cameras, rendering,
disturbances and ground truth. Pure code, no I/O; a real cell replaces all of it.

Quick use (the extractor and the camera worker code against these names)::

    from common.sim import SimCell, DisturbanceConfig, Disturber, Frame
    cell = SimCell.default(polarity="dark")
    d = Disturber(DisturbanceConfig(lamp_rate=0.02, spark_rate=0.05), seed=0)
    frame = cell.render(camera=1, tool_pose_mm_deg=cell.nominal_tool_pose_mm_deg,
                        rng=np.random.default_rng(0), disturbances=d.next_frame(1),
                        roi=(x0, y0, 240, 240))
    frame.image          # (768, 1024) uint8
    frame.corner_px      # (2,) true straight-edge intersection, px (evaluation only)
    frame.disturbances   # e.g. ("lamp",)

See :mod:`common.sim.cell` for frames and pose semantics, :mod:`common.sim.render` for the
image model and :mod:`common.sim.disturb` for the disturbances.
"""

from common.sim.cell import Frame, SimCell, SimCellConfig
from common.sim.disturb import (
    KINDS,
    DisturbanceConfig,
    Disturber,
    Lamp,
    Occlusion,
    Reflection,
    Sparks,
    sample_disturbance,
)
from common.sim.geometry import SunroofGeometry

__all__ = ["KINDS", "DisturbanceConfig", "Disturber", "Frame", "Lamp", "Occlusion",
           "Reflection", "SimCell", "SimCellConfig", "Sparks", "SunroofGeometry",
           "sample_disturbance"]
