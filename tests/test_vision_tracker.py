"""CornerTracker: window search around the anchor, full-frame fallback, jump rejection, lost,
and the fast path (re-measuring last frame's edges) with its fallback to the search."""

import numpy as np
import pytest

from common.vision import CornerTracker, ExtractorParams, TrackerParams
from common.vision.refit import RefitChecks
from tests.vision_fixture import add_streaks, corner_image, finish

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


LOOSE = RefitChecks(min_seed_points=20)  # the 160x160 window holds only ~37 px of one edge


def test_fast_path_re_measures_the_edges_and_matches_the_search():
    fast, slow = _tracker(refit=LOOSE), _tracker(fast_path=False)
    corners = [(200.4 + 0.7 * k, 150.7 - 0.4 * k) for k in range(6)]
    for k, c in enumerate(corners):
        img = _frame(c, seed=10 + k)
        a, b = fast.update(img), slow.update(img)
        assert a.valid and b.valid and a.search == b.search
        assert np.hypot(a.x - c[0], a.y - c[1]) < 0.1
        assert np.hypot(b.x - c[0], b.y - c[1]) < 0.1
    assert fast.n_fast == 5 and slow.n_fast == 0  # every frame after the first
    assert (fast.n_window, fast.n_full) == (slow.n_window, slow.n_full) == (5, 1)


def test_fast_path_declines_a_streak_across_an_edge_and_the_search_takes_over():
    tr = _tracker(refit=LOOSE)
    corner = (200.4, 150.7)
    tr.update(_frame(corner))
    # a bright streak across the edge at 8 deg, 40 px from the corner: profiles there overshoot
    streaked = add_streaks(_frame(corner, seed=5), [((235, 130), (245, 185))], thickness=3)
    res = tr.update(streaked)
    assert tr.n_fast == 0 and sum(tr.fast_declined.values()) == 1
    assert set(tr.fast_declined) <= {"points-lost", "outliers", "residual", "few-points"}
    assert not (res.valid and np.hypot(res.x - corner[0], res.y - corner[1]) > 0.3)


def test_fast_path_is_not_seeded_by_a_weak_search():
    tr = _tracker(refit=RefitChecks(min_seed_points=200))  # more than any edge here has
    for k in range(3):
        res = tr.update(_frame((200.4, 150.7), seed=k))
        assert res.valid and max(res.n_points) < 200
    assert tr.n_fast == 0 and tr.fast_declined == {"weak-seed": 2}


def test_fast_path_declines_a_corner_that_moved_more_than_its_reach():
    tr = _tracker(refit=LOOSE)
    tr.update(_frame((200.4, 150.7)))
    res = tr.update(_frame((207.4, 150.7), seed=7))  # 7 px: beyond max_shift_px
    assert res.valid and np.hypot(res.x - 207.4, res.y - 150.7) < 0.1
    assert tr.n_fast == 0 and tr.n_window == 1


def test_refit_checks_validate():
    with pytest.raises(ValueError, match="max_shift_px"):
        RefitChecks(max_shift_px=0.0)
    with pytest.raises(ValueError, match="min_point_ratio"):
        RefitChecks(min_point_ratio=1.5)


def test_lens_params_validate_and_a_known_lens_is_not_re_estimated():
    with pytest.raises(ValueError, match="lens_every"):
        TrackerParams(lens_every=0)
    known = CornerTracker(TrackerParams(window_px=(160, 160),
                                        extractor=ExtractorParams(lens_k=0.004)))
    plain = _tracker()
    for k in range(6):  # the fast path adds its equations every lens_every = 4 frames
        frame = _frame((200.4 + k, 150.7), seed=k)
        assert known.update(frame).valid and plain.update(frame).valid
    assert known.lens_k == 0.004 and known.lens_stats.edges == 0
    assert plain.lens_stats.edges > 2  # the first whole frame's edges, then frame 4's
    assert plain.lens_k is not None and abs(plain.lens_k) < 0.003  # the fixture is not bent
