"""The corner extractor and tracker on frames of the simulated cell (common.sim)."""

import numpy as np
import pytest

from common.sim import KINDS, SimCell, sample_disturbance
from common.vision import CornerTracker, ExtractorParams, extract_corner

WINDOW_PX = 320


def _window(corner_px, offset=(0.0, 0.0)):
    c = np.asarray(corner_px) + offset
    return (round(c[0] - WINDOW_PX / 2), round(c[1] - WINDOW_PX / 2), WINDOW_PX, WINDOW_PX)


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_undisturbed_frames_of_each_camera_give_the_corner_sub_pixel(polarity):
    cell = SimCell.default(polarity=polarity)
    for camera in (1, 2, 3, 4):
        frame = cell.render(camera=camera, rng=np.random.default_rng(camera))
        full = extract_corner(frame.image)
        win = extract_corner(frame.image, window=_window(frame.corner_px, (9.0, -13.0)))
        for res in (full, win):
            assert res.valid, (camera, res.reason)
            assert np.hypot(*(res.corner_px - frame.corner_px)) < 0.2
            assert res.polarity == polarity
        assert full.search == "full" and win.search == "window"


def test_the_right_polarity_is_required_when_asked():
    frame = SimCell.default(polarity="bright").render(camera=2)
    res = extract_corner(frame.image, params=ExtractorParams(polarity="dark"))
    assert not res.valid


def test_tracker_follows_a_moving_tool_in_the_window():
    cell = SimCell.default()
    tracker = CornerTracker()
    nominal = np.asarray(cell.nominal_tool_pose_mm_deg, float)
    errs = []
    for k in range(8):
        pose = nominal + np.r_[0.6 * k, -0.4 * k, 0, 0, 0, 0]
        frame = cell.render(camera=3, tool_pose_mm_deg=pose, rng=np.random.default_rng(k))
        res = tracker.update(frame.image)
        assert res.valid, res.reason
        errs.append(np.hypot(*(res.corner_px - frame.corner_px)))
    assert max(errs) < 0.2
    assert tracker.n_full == 1 and tracker.n_window == 7


@pytest.mark.parametrize("kind", KINDS)
def test_each_disturbance_kind_rarely_gives_a_gross_error_claimed_valid(kind):
    """Per kind, 16 seeded disturbed frames (both polarities, random poses): at most one may
    be > 1 px off while valid (the benchmark gives the rates), most stay accurate."""
    rng = np.random.default_rng(100 + KINDS.index(kind))
    gross = good = 0
    for k in range(16):
        cell = SimCell.default(polarity=("dark", "bright")[k % 2])
        pose = np.asarray(cell.nominal_tool_pose_mm_deg, float) + np.r_[
            rng.uniform(-10, 10, 3), rng.uniform(-2.5, 2.5, 3)]
        frame = cell.render(camera=1 + k % 4, tool_pose_mm_deg=pose,
                            rng=np.random.default_rng(k),
                            disturbances=[sample_disturbance(kind, rng)])
        assert frame.disturbances == (kind,)
        res = extract_corner(frame.image, window=_window(frame.corner_px, rng.uniform(-15, 15, 2)))
        err = np.hypot(*(res.corner_px - frame.corner_px)) if res.valid else np.nan
        gross += bool(err > 1.0)
        good += bool(err <= 1.0)
        if not res.valid:
            assert res.reason and res.quality == 0.0
    assert gross <= 1
    assert good >= 10
