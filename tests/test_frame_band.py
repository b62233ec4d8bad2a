"""Partial frames: the simulated camera renders only the fast path's band, and nothing changes.

The tiles of the band equal the whole frame's pixels, a band covers every pixel it promises,
and a camera pipeline fed partial frames measures the very corners (bit for bit) a pipeline fed
whole windows measures, disturbances and motion included.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.sim import DisturbanceConfig, Disturber, SimCell
from common.sim.disturb import KINDS
from common.sim.render import exact_margin_px, render_tiles, render_with_noise
from common.vision.band import Band, PartialImage
from services.camera_worker import make_pipeline
from services.cellconfig import load_cell_config
from tests.test_sim_disturb import ALWAYS

ROOT_CONFIG = "deploy/cell.toml"
BUSY = DisturbanceConfig(lamp_rate=0.01, lamp_frames=(5, 15), spark_rate=0.2,
                         reflection_rate=0.01, reflection_frames=(5, 10), occlusion_rate=0.01,
                         occlusion_frames=(5, 10))


@pytest.fixture(scope="module")
def cfg():
    return load_cell_config(ROOT_CONFIG)


@pytest.fixture(scope="module")
def cell(cfg):
    return SimCell(cfg.sim)


def _nominal(cfg) -> np.ndarray:
    return np.array(cfg.sim.nominal_tool_pose_mm_deg)


@pytest.mark.parametrize("kind", (None, *KINDS))
def test_tiles_equal_the_whole_frame_render(cell, cfg, kind):
    view = cell.camera_view(2, _nominal(cfg), None)
    active = () if kind is None else Disturber(ALWAYS[kind], seed=5).next_frame(2)
    scene, look = cell.config.scene(), cell.config.look
    whole = render_with_noise(view, scene, look, (17, 40), active)
    cx, cy = np.round(view.corner_px).astype(int)
    origins = np.array([[cx - 64, cy - 64], [cx - 32, cy], [cx, cy - 32], [cx + 32, cy + 32]])
    tiles = render_tiles(view, scene, look, origins, 32, (17, 40), active)
    assert tiles.shape == (4, 32, 32) and tiles.dtype == np.uint8
    for (x, y), tile in zip(origins, tiles, strict=True):
        assert np.array_equal(tile, whole[y:y + 32, x:x + 32])


def test_tiles_whose_margin_leaves_the_frame_are_refused(cell, cfg):
    view = cell.camera_view(1, _nominal(cfg), None)
    m = exact_margin_px(cell.config.look)
    with pytest.raises(ValueError, match="inside"):
        render_tiles(view, cell.config.scene(), cell.config.look, np.array([[m - 1, 100]]), 32,
                     (0, 0))


def test_band_distances_and_holds_by_hand():
    band = Band(np.array([[[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [0.0, 10.0]]]), 3.0)
    assert band.distance_px(0, np.array([[5.0, 2.0], [13.0, 4.0], [-3.0, 0.0]])) == \
        pytest.approx([2.0, 5.0, 3.0])
    assert band.holds(0, np.array([[5.0, 1.5]]))          # 1.5 + 1.5 bilinear reach <= 3
    assert not band.holds(0, np.array([[5.0, 1.6]]))
    assert band.holds(1, np.array([[1.0, 9.0]])) and not band.holds(1, np.array([[5.0, 5.0]]))
    assert not band.holds(2, np.array([[0.0, 0.0]]))      # no such edge
    moved = band.shifted((100.0, -1.0))
    assert moved.holds(0, np.array([[105.0, 0.0]])) and not moved.holds(0, np.array([[5.0, 0.0]]))
    with pytest.raises(ValueError):
        Band(np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError):
        Band(np.zeros((1, 2, 2)), 0.0)


def test_band_tiles_hold_every_pixel_within_the_radius():
    band = Band(np.array([[[160.0, 150.0], [230.0, 290.0]], [[160.0, 150.0], [300.0, 118.0]]]),
                18.5)
    box = (40, 30, 320, 320)
    tiles = band.tiles(box, 32)
    covered = np.zeros((320, 320), bool)
    for x, y in tiles - np.array(box[:2]):
        covered[y:y + 32, x:x + 32] = True
    ys, xs = np.mgrid[0:320, 0:320]
    pts = np.column_stack([xs.ravel() + box[0], ys.ravel() + box[1]]).astype(float)
    near = np.minimum(band.distance_px(0, pts), band.distance_px(1, pts)) <= band.radius_px
    assert near.any() and np.all(covered.ravel()[near])
    assert len(tiles) < 40  # far fewer than the window's 100
    with pytest.raises(ValueError, match="whole number"):
        band.tiles((0, 0, 100, 96), 32)


def _pipelines(cfg, camera: int):
    cfg = replace(cfg, disturbances=BUSY)
    partial, whole = make_pipeline(cfg, camera, "sim"), make_pipeline(cfg, camera, "sim")
    whole.tracker.fast_band = lambda _anchor: None  # never asks for a band: whole windows
    for p in (partial, whole):
        p.source.set_scene(None, True, 11)
    return partial, whole


@pytest.mark.parametrize("camera", (1, 3))
def test_a_pipeline_fed_partial_frames_measures_the_same_corners(cfg, camera):
    partial, whole = _pipelines(cfg, camera)
    grabbed = []
    grab = partial.source.grab
    partial.source.grab = lambda *a: grabbed.append(grab(*a)) or grabbed[-1]
    start = _nominal(cfg)
    for i in range(120):  # a slow sweep with a jerk: moves of a few px per frame
        rist = start + np.array([3.0 * np.sin(i / 9), 2.0 * np.cos(i / 13), 0.5 * (i > 60), 0,
                                 0, 0.1 * np.sin(i / 17)])
        a, b = partial.process(2 * i, rist), whole.process(2 * i, rist)
        assert np.array_equal(np.array(a[:4], float), np.array(b[:4], float), equal_nan=True)
        assert a[4] == b[4]
    t = partial.tracker
    n_partial = sum(g.complete is not None for g in grabbed)
    assert n_partial > 90                       # nearly every frame started from the band
    assert 0 < t.n_completed < n_partial / 2    # sparks made some complete it, most did not
    assert t.n_fast == whole.tracker.n_fast and t.n_full == whole.tracker.n_full


def test_a_band_too_narrow_is_completed_and_gives_the_whole_images_corner(cfg):
    partial, whole = _pipelines(cfg, 2)
    for p in (partial, whole):
        p.source.set_scene(None, False, 0)
        for i in range(3):
            p.process(2 * i, _nominal(cfg))
    anchor = partial.tracker.last_valid_px
    grabbed = whole.source.grab(6, _nominal(cfg), whole._roi(anchor))
    origin = np.asarray(grabbed.origin_px, float)
    band = partial.tracker.fast_band(anchor).shifted(-origin)
    narrow = Band(band.segments_px, 3.0)  # thinner than the profiles: the first pass is refused
    image = PartialImage(np.zeros_like(grabbed.image), narrow, lambda: grabbed.image)
    got = partial.tracker.update(image, anchor - origin, origin_px=grabbed.origin_px)
    want = whole.tracker.update(grabbed.image, anchor - origin, origin_px=grabbed.origin_px)
    assert got.valid and (got.x, got.y) == (want.x, want.y)
    assert partial.tracker.n_completed == 1 and partial.tracker.fast_declined == {}


@pytest.mark.parametrize("per_cycle, valid", [(65.0, True), (25.0, False)])
def test_a_corner_moved_by_a_full_servo_step_is_tracked_not_taken_for_a_jump(cfg, per_cycle,
                                                                            valid):
    cfg = replace(cfg, camera=replace(cfg.camera, max_jump_px_per_cycle=per_cycle))
    pipeline = make_pipeline(cfg, 3, "sim")
    start = _nominal(cfg)
    for i in range(2):
        x0, y0, *_ = pipeline.process(2 * i, start)
    # two cycles of the servo's largest x and y steps (3.9 mm) and c (0.29 deg): 63 px
    x, y, ok, _q, reason = pipeline.process(4, start + np.array([7.8, 7.8, 0, 0, 0, 0.58]))
    assert ok == valid
    if valid:
        assert 55.0 < np.hypot(x - x0, y - y0) < 75.0  # beyond the old 2 x 25 px
    else:
        assert reason == "jump"
