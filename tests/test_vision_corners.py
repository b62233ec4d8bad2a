"""The corner extractor on the synthetic fixture: accuracy, polarity, angles, rounding,
images without a corner, and disturbances (glare, streaks)."""

import numpy as np
import pytest

from common.vision import ExtractorParams, extract_corner
from tests.vision_fixture import add_lamp, add_streaks, corner_image, finish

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
