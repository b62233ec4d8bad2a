"""CornerTracker: window search around the anchor, full-frame fallback, jump rejection, lost."""

import numpy as np
import pytest

from common.vision import CornerTracker, TrackerParams
from tests.vision_fixture import corner_image, finish

SHAPE = (400, 480)  # big enough for a 160x160 window to miss the corner


def _frame(corner, seed=0):
    return corner_image(shape_hw=SHAPE, corner_px=corner, angle1_deg=8, angle2_deg=101,
                        radius_px=6, seed=seed)


def _tracker(**kw):
    return CornerTracker(TrackerParams(window_px=(160, 160), max_jump_px=20.0, **kw))


def test_first_frame_searches_the_whole_frame_then_the_window():
    tr = _tracker()
    first = tr.update(_frame((200.4, 150.7)))
    assert first.valid and first.search == "full"
    second = tr.update(_frame((203.1, 152.2), seed=1))
    assert second.valid and second.search == "window"
    assert np.hypot(second.x - 203.1, second.y - 152.2) < 0.1
    assert (tr.n_full, tr.n_window) == (1, 1)


def test_corner_outside_the_window_falls_back_to_the_whole_frame():
    tr = _tracker(max_misses=3)
    tr.update(_frame((200.4, 150.7)))
    moved = (330.2, 260.9)  # 170 px away: outside the 160x160 window around the last corner
    res = tr.update(_frame(moved, seed=2), predicted_px=np.add(moved, (3.0, -2.0)))
    assert res.valid and res.search == "window"  # the prediction put the window on it
    tr2 = _tracker()
    tr2.update(_frame((200.4, 150.7)))
    res2 = tr2.update(_frame(moved, seed=2))
    assert res2.search == "full" and tr2.n_full == 2
    assert not res2.valid and res2.reason == "jump"  # found, but too far from the anchor


def test_jump_from_the_prediction_is_invalid():
    tr = _tracker()
    tr.update(_frame((200.4, 150.7)))
    res = tr.update(_frame((200.4, 150.7), seed=3), predicted_px=np.array([230.0, 150.0]))
    assert not res.valid and res.reason == "jump" and tr.n_jumps == 1
    assert np.allclose(tr.last_valid_px, [200.4, 150.7], atol=0.1)  # anchor kept


def test_lost_after_misses_then_reacquires_without_jump_test():
    tr = _tracker(max_misses=2)
    tr.update(_frame((200.4, 150.7)))
    blank = finish(np.full(SHAPE, 120.0))
    assert tr.update(blank).reason == "no-edges"
    assert not tr.lost
    assert not tr.update(blank).valid
    assert tr.lost
    res = tr.update(_frame((330.2, 260.9), seed=4))  # far away, but nothing to jump from
    assert res.valid and res.search == "full"


def test_bad_prediction_raises():
    with pytest.raises(ValueError, match="predicted_px"):
        _tracker().update(_frame((200.4, 150.7)), predicted_px=np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match="window_px"):
        TrackerParams(window_px=(8, 8))
