"""The corner extractor on the synthetic fixture: accuracy, polarity, angles, rounding,
images without a corner, and disturbances (glare, streaks)."""

import numpy as np
import pytest
from scipy.special import ndtr

from common.vision import ExtractorParams, calibrate_lens, extract_corner
from common.vision.lens import LensStats, RadialLens, edge_normal_equations
from common.vision.subpixel import robust_line_fit
from tests.vision_fixture import (
    add_lamp,
    add_streaks,
    corner_image,
    finish,
    wedge_signed_distance_at,
)

WINDOW = (0, 0, 200, 160)  # the fixture's whole image


def _err(res, corner):
    return float(np.hypot(res.x - corner[0], res.y - corner[1]))


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_either_polarity_is_found_to_a_small_fraction_of_a_pixel(polarity):
    corner = (97.3, 81.6)
    res = extract_corner(corner_image(corner_px=corner, polarity=polarity, seed=1),
                         window=WINDOW)
    assert res.valid and res.reason == ""
    assert _err(res, corner) < 0.1
    assert res.polarity == polarity
    assert 0.5 < res.quality <= 1.0


@pytest.mark.parametrize("angles", [(10.0, 62.0), (-30.0, 95.0), (200.0, 310.0)])
def test_non_perpendicular_edges(angles):
    corner = (101.7, 77.2)
    img = corner_image(corner_px=corner, angle1_deg=angles[0], angle2_deg=angles[1], seed=2)
    res = extract_corner(img, window=WINDOW)
    assert res.valid, res.reason
    assert _err(res, corner) < 0.15
    got = sorted(a % 360 for a in res.edge_angles_deg)
    assert np.allclose(got, sorted(a % 360 for a in angles), atol=0.5)


def test_rounded_corner_gives_the_intersection_of_the_straight_edges_not_the_tip():
    corner, radius = (60.4, 50.8), 25.0
    img = corner_image(shape_hw=(240, 260), corner_px=corner, angle1_deg=5, angle2_deg=88,
                       radius_px=radius, seed=3)
    res = extract_corner(img, window=(0, 0, 260, 240))
    assert res.valid, res.reason
    assert _err(res, corner) < 0.1  # the rounded tip itself lies ~10 px inside the wedge


def test_window_result_is_in_full_image_coordinates():
    corner = (97.3, 81.6)
    res = extract_corner(corner_image(corner_px=corner, seed=4), window=(20, 10, 170, 140))
    assert res.valid and _err(res, corner) < 0.1


def test_required_polarity_rejects_the_other_one():
    img = corner_image(polarity="dark", seed=5)
    assert extract_corner(img, window=WINDOW, params=ExtractorParams(polarity="dark")).valid
    res = extract_corner(img, window=WINDOW, params=ExtractorParams(polarity="bright"))
    assert not res.valid and res.reason == "no-corner"
    assert np.isnan(res.x) and np.isnan(res.y) and res.quality == 0.0


def _half_plane(angle_deg, offset_px, shape_hw=(160, 200)):
    h, w = shape_hw
    X, Y = np.meshgrid(np.arange(w), np.arange(h))
    a = np.radians(angle_deg)
    sd = (X - w / 2) * np.cos(a) + (Y - h / 2) * np.sin(a) - offset_px
    return sd


@pytest.mark.parametrize("kind", ["blank", "noise", "single-edge", "parallel-band"])
def test_images_without_a_corner_are_invalid(kind):
    rng = np.random.default_rng(6)
    if kind == "blank":
        img = finish(np.full((160, 200), 128.0), noise=1.0)
        expected = {"no-edges"}
    elif kind == "noise":
        img = finish(rng.uniform(60, 200, (160, 200)), noise=20.0)
        expected = {"no-edges", "one-edge", "no-corner", "edges-parallel", "outside-window"}
    elif kind == "single-edge":
        img = finish(np.where(_half_plane(23.0, 4.3) > 0, 170.0, 60.0), noise=2.0)
        expected = {"one-edge"}
    else:
        sd = np.abs(_half_plane(-35.0, 0.0)) - 12.0
        img = finish(np.where(sd < 0, 60.0, 170.0), noise=2.0)
        expected = {"edges-parallel"}
    res = extract_corner(img, window=(0, 0, 200, 160))
    assert not res.valid and res.reason in expected
    res_full = extract_corner(img)
    assert not res_full.valid


def test_an_edge_pair_crossing_outside_the_window_is_not_a_corner():
    img = corner_image(corner_px=(100.0, 30.0), angle1_deg=40.0, angle2_deg=140.0, seed=7)
    res = extract_corner(img, window=(0, 60, 200, 100))  # holds both edges, not the corner
    assert not res.valid and res.reason == "outside-window"


def test_glare_next_to_the_corner_never_gives_a_gross_error_claimed_valid():
    corner = (97.3, 81.6)
    for k, centre in enumerate([(80.0, 60.0), (130.0, 70.0), (100.0, 120.0)]):
        img = add_lamp(corner_image(corner_px=corner, seed=10 + k), centre, 14.0)
        res = extract_corner(img, window=WINDOW)
        assert not (res.valid and _err(res, corner) > 1.0), (centre, res)


def test_spark_streaks_do_not_move_the_corner():
    corner = (97.3, 81.6)
    streaks = [((40, 30), (70, 45)), ((120, 120), (150, 100)), ((60, 140), (90, 150))]
    res = extract_corner(add_streaks(corner_image(corner_px=corner, seed=8), streaks),
                         window=WINDOW)
    assert res.valid, res.reason
    assert _err(res, corner) < 0.2


def test_bad_input_raises_with_a_message():
    img = corner_image()
    with pytest.raises(ValueError, match="2-D uint8"):
        extract_corner(img.astype(float))
    with pytest.raises(ValueError, match="window"):
        extract_corner(img, window=(500, 500, 50, 50))
    with pytest.raises(ValueError, match="polarity"):
        ExtractorParams(polarity="grey")


# --- the lens model (common.vision.lens) ---

def test_division_lens_round_trips_and_is_the_identity_without_distortion():
    lens = RadialLens.for_image(-0.02, (1024, 768))
    pts = np.random.default_rng(0).uniform([0, 0], [1023, 767], (50, 2))
    assert np.allclose(lens.distort(lens.undistort(pts)), pts, atol=1e-9)
    assert np.allclose(lens.undistort(pts[0]), lens.undistort(pts)[0])
    assert np.allclose(lens.distort_xy(*pts[3]), lens.distort(pts)[3], atol=1e-12)
    assert np.allclose(RadialLens.for_image(0.0, (1024, 768)).undistort(pts), pts)
    assert lens.centre_px == (511.5, 383.5) and lens.radius_px == 640.0
    shifted = lens.shifted((100, 50))
    assert np.allclose(shifted.undistort(pts - (100, 50)), lens.undistort(pts) - (100, 50))


def test_lens_and_its_params_validate():
    with pytest.raises(ValueError, match="lens_k"):
        ExtractorParams(lens_k=0.9)
    with pytest.raises(ValueError, match=r"RadialLens\.k"):
        RadialLens.for_image(float("nan"), (100, 100))
    with pytest.raises(ValueError, match="fold"):
        RadialLens.for_image(0.4, (100, 100)).distort(np.array([[500.0, 500.0]]))


def _bent_line(lens, p0, direction, t):
    """Distorted image (K, 2) of the straight undistorted line ``p0 + t direction``."""
    return lens.distort(np.asarray(p0) + t[:, None] * np.asarray(direction))


def _plumb_line_stats(truth, k0, rng):
    """Plumb-line statistics at ``k0`` of three straight lines imaged through ``truth``."""
    lens, stats = RadialLens.for_image(k0, (1024, 768)), LensStats()
    for p0, d in [((100, 200), (0.96, 0.28)), ((600, 60), (-0.3, 0.95)),
                  ((60, 700), (0.98, -0.2))]:
        xy = _bent_line(truth, p0, d, np.arange(0, 600.0, 2.0))
        xy = xy + rng.normal(0, 0.03, xy.shape)
        fit = robust_line_fit(lens.undistort(xy))
        n = np.array([-fit.direction[1], fit.direction[0]])
        t = (xy - xy[0]) @ fit.direction
        stats = stats.add(*edge_normal_equations(lens, xy, n, fit.residuals_px, t,
                                                 fit.weights))
    return stats


def test_plumb_line_equations_recover_the_lens_from_bent_straight_lines():
    """One linearised step from k0 = 0 lands within 10 % of the lens (the curvature is
    linear in k to first order); re-linearising at the estimate converges from farther."""
    truth = RadialLens.for_image(-0.012, (1024, 768))
    rng = np.random.default_rng(1)
    first = _plumb_line_stats(truth, 0.0, rng)
    assert abs(first.estimate() - truth.k) < 0.1 * abs(truth.k), first
    k = 0.02  # the wrong sign
    for _ in range(3):
        stats = _plumb_line_stats(truth, k, rng)
        k = stats.estimate()
    assert abs(k - truth.k) < 0.02 * abs(truth.k), k
    assert stats.stderr < 0.02 * abs(truth.k)
    assert stats.estimate(max_stderr=stats.stderr / 2) is None


def test_a_known_lens_straightens_bent_edges_in_a_window():
    """The fixture's wedge drawn through a barrel lens far from the image centre: straight
    edges miss the corner, the known lens finds it."""
    lens = RadialLens.for_image(-0.05, (1024, 768))
    corner_u = np.array([880.0, 110.0])
    x0, y0 = 780, 10
    X, Y = np.meshgrid(np.arange(x0, x0 + 240.0), np.arange(y0, y0 + 200.0))
    und = lens.undistort(np.stack([X.ravel(), Y.ravel()], 1)).reshape(*X.shape, 2)
    sd = wedge_signed_distance_at(und - (x0, y0), corner_u - (x0, y0), 8.0, 100.0, 10.0)
    img = finish(170.0 + (60.0 - 170.0) * ndtr(-sd / np.sqrt(1.2**2 + 1 / 12)), seed=3)
    full = np.full((768, 1024), 170, np.uint8)
    full[y0:y0 + 200, x0:x0 + 240] = img
    truth = lens.distort(corner_u)
    win = (x0, y0, 240, 200)
    straight = extract_corner(full, window=win)
    known = extract_corner(full, window=win, params=ExtractorParams(lens_k=lens.k))
    assert straight.valid and known.valid
    assert _err(known, truth) < 0.1
    assert _err(known, truth) < 0.5 * _err(straight, truth), (known, straight)


def test_lens_calibration_without_a_corner_says_so():
    blank = finish(np.full((200, 240), 120.0))
    cal = calibrate_lens([blank, corner_image(seed=2)])  # the fixture's edges are too short
    assert cal.k is None and cal.edges == 0 and cal.frames == 1 and cal.stderr == np.inf
    with pytest.raises(ValueError, match="iterations"):
        calibrate_lens([blank], iterations=0)
