"""The corner extractor and tracker on frames of the simulated cell (common.sim)."""

from dataclasses import replace

import numpy as np
import pytest

from common.sim import KINDS, SimCell, SimCellConfig, sample_disturbance
from common.sim.camera import Intrinsics
from common.sim.disturb import Lamp, Reflection
from common.vision import CornerTracker, ExtractorParams, TrackerParams, extract_corner
from common.vision.calibrate import calibrate_lens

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


# --- lens self-calibration (plumb line): the sim's k1 is read here as ground truth only ---

def _true_division_k(cell):
    """The division coefficient that matches the sim's Brown k1 to first order:
    ``k ~ k1 (R / f)^2`` (R half the image diagonal, f the focal length in px)."""
    intr = cell.config.intrinsics
    radius_px = np.hypot(intr.width_px, intr.height_px) / 2
    return intr.k1 * (radius_px / intr.f_px) ** 2


def _random_frames(cell, n, seed, camera=None):
    rng = np.random.default_rng(seed)
    nominal = np.asarray(cell.nominal_tool_pose_mm_deg, float)
    for k in range(n):
        pose = nominal + np.r_[rng.uniform(-10, 10, 3), rng.uniform(-2.5, 2.5, 3)]
        yield cell.render(camera=camera or 1 + k % 4, tool_pose_mm_deg=pose,
                          rng=np.random.default_rng(seed * 100 + k))


def test_lens_calibration_from_whole_frames_finds_the_sims_lens():
    cell = SimCell.default()
    truth = _true_division_k(cell)
    cal = calibrate_lens([f.image for f in _random_frames(cell, 4, seed=3, camera=2)])
    assert cal.frames == 4 and cal.edges == 8
    assert abs(cal.k - truth) < 0.15 * abs(truth), (cal, truth)
    assert cal.stderr < 0.1 * abs(truth)


def test_lens_calibration_of_a_distortion_free_cell_is_about_zero():
    cell = SimCell(replace(SimCellConfig(), intrinsics=Intrinsics(k1=0.0, k2=0.0)))
    cal = calibrate_lens([f.image for f in _random_frames(cell, 3, seed=4)])
    assert abs(cal.k) < 0.1 * abs(_true_division_k(SimCell.default()))


def _rms_px(frames, params):
    errs = [np.hypot(*(extract_corner(f.image, params=params).corner_px - f.corner_px))
            for f in frames]
    return float(np.sqrt(np.mean(np.square(errs))))


def test_whole_frame_search_straightens_the_edges_through_the_frames_own_lens():
    """12 frames: the own-lens RMS is near the known lens's and well below the straight
    edges' (the benchmark checks the 0.05 px target on 96 frames)."""
    frames = list(_random_frames(SimCell.default(), 12, seed=5))
    straight = _rms_px(frames, ExtractorParams(lens_from_frame=False))
    own = _rms_px(frames, ExtractorParams())
    known = _rms_px(frames, ExtractorParams(lens_k=_true_division_k(SimCell.default())))
    assert own < 0.06 and known < 0.06 and own < known + 0.01, (own, known)
    assert own < 0.85 * straight, (own, straight)


def test_tracker_self_calibrates_the_lens_on_a_sequence_and_uses_it():
    cell = SimCell.default()
    truth = _true_division_k(cell)
    nominal = np.asarray(cell.nominal_tool_pose_mm_deg, float)
    trackers = {on: CornerTracker(TrackerParams(self_calibrate=on)) for on in (True, False)}
    errs = {True: [], False: []}
    for camera in (1, 2, 3, 4):
        for tr in trackers.values():
            tr.reset()
        for k in range(8):
            pose = nominal + np.r_[0.7 * k, -0.4 * k, 0.3 * k, 0, 0, 0.07 * k]
            frame = cell.render(camera=camera, tool_pose_mm_deg=pose,
                                rng=np.random.default_rng(10 * camera + k))
            for on, tr in trackers.items():
                res = tr.update(frame.image)
                assert res.valid, res.reason
                errs[on].append(np.hypot(*(res.corner_px - frame.corner_px)))
    calibrated = trackers[True]
    assert calibrated.lens_k is not None and trackers[False].lens_k is None
    assert abs(calibrated.lens_k - truth) < 0.2 * abs(truth), (calibrated.lens_k, truth)
    assert calibrated.lens_stats.stderr < 0.1 * abs(truth)
    rms = {on: float(np.sqrt(np.mean(np.square(e)))) for on, e in errs.items()}
    assert rms[True] < 0.05 and rms[True] < 0.9 * rms[False], rms


def test_tracker_on_window_crops_centres_the_lens_on_the_camera_frame():
    """As a window-only frame source hands them out: the whole first frame, then 320x320
    crops. With their origin the lens is centred on the frame and straightens the edges;
    without it (the crop's place unknown) the tracker keeps to straight edges."""
    cell = SimCell.default()
    nominal = np.asarray(cell.nominal_tool_pose_mm_deg, float)
    trackers = {"origin": CornerTracker(), "no origin": CornerTracker(),
                "straight": CornerTracker(TrackerParams(self_calibrate=False))}
    errs = {name: [] for name in trackers}
    for camera in (1, 3):
        first = cell.render(camera=camera, rng=np.random.default_rng(camera))
        last = {}  # frame px
        for name, tr in trackers.items():
            tr.reset()
            res = tr.update(first.image)
            assert res.valid
            last[name] = res.corner_px
        for k in range(1, 9):
            frame = cell.render(camera=camera, tool_pose_mm_deg=nominal + np.r_[
                1.2 * k, -0.8 * k, 0.5 * k, 0, 0, 0.1 * k], rng=np.random.default_rng(50 + k))
            x0, y0, w, h = _window(frame.corner_px, (7.0, -5.0))
            crop = frame.image[y0:y0 + h, x0:x0 + w]
            for name, tr in trackers.items():
                res = tr.update(crop, last[name] - (x0, y0),
                                origin_px=(x0, y0) if name == "origin" else None)
                assert res.valid, (name, res.reason)
                last[name] = res.corner_px + np.array([x0, y0])
                errs[name].append(np.hypot(*(last[name] - frame.corner_px)))
    rms = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in errs.items()}
    assert trackers["origin"].lens_k is not None
    # a lens centred on the crop instead of the frame gives ~0.12 px here
    assert rms["origin"] < 0.05 and rms["origin"] < rms["straight"], rms
    assert abs(rms["no origin"] - rms["straight"]) < 0.01, rms


def _tracked_after(cell, camera, disturbances, params):
    """The tracker's result on a disturbed frame after 12 clean frames at the same pose (the
    fast path re-measures the edges), and the frame."""
    tr = CornerTracker(TrackerParams(extractor=params))
    for k in range(12):
        tr.update(cell.render(camera=camera, rng=np.random.default_rng(k)).image)
    frame = cell.render(camera=camera, rng=np.random.default_rng(99), disturbances=disturbances)
    return tr.update(frame.image), frame


def test_a_lamp_halo_that_clips_the_bright_side_does_not_move_the_corner():
    # A lamp's soft halo (no glare disc) lifting the opening's bright rim to 255 near one
    # edge: the clipped profiles' steps are lopsided. Kept (saturation test off) they moved
    # the corner by ~0.6 px; dropped, the corner stays on the truth or is reported invalid.
    cell = SimCell.default(polarity="dark")
    halo = Lamp(center_px=(55.7, 14.1), semi_axes_px=(10.0, 6.0), angle_rad=0.0, peak=0.0,
                halo_sigma_px=47.4, halo_peak=128.2)
    params = ExtractorParams(polarity="dark")
    res, frame = _tracked_after(cell, 1, (halo,), params)
    assert int(frame.image.max()) == 255
    assert not res.valid or np.hypot(*(res.corner_px - frame.corner_px)) < 0.15
    blind, _ = _tracked_after(cell, 1, (halo,), replace(params, saturation_grey=256.0))
    assert blind.valid and np.hypot(*(blind.corner_px - frame.corner_px)) > 0.3


def test_a_reflection_along_one_edge_that_lifts_its_step_makes_the_corner_invalid():
    # bench_demo's one steady-RMS miss: a glossy band 7 px beside edge 1 on the bright roof,
    # for 40 frames. It raised that edge's step by ~40 % and moved the corner by ~0.6 px,
    # valid; the two edges' steps no longer agree, so the corner is refused.
    cell = SimCell.default(polarity="dark")
    band = Reflection(edge=1, offset_px=-7.03, start_px=11.0, length_px=176.1, sigma_px=3.57,
                      peak=65.9)
    params = ExtractorParams(polarity="dark")
    res, frame = _tracked_after(cell, 1, (band,), params)
    assert not res.valid and res.reason == "edges-differ"
    blind, _ = _tracked_after(cell, 1, (band,), replace(params, edge_step_tolerance=1.0))
    assert blind.valid and np.hypot(*(blind.corner_px - frame.corner_px)) > 0.3
    clean, frame = _tracked_after(cell, 1, (), params)
    assert clean.valid and np.hypot(*(clean.corner_px - frame.corner_px)) < 0.15
