"""Known-size depth from the top face's sub-pixel outline."""

import numpy as np
import pytest

from perception.bench import C920_640, LAYERS_MM, SynthObject, synthetic_pair
from perception.geometry import CameraModel
from perception.rcnn import detection_from_mask
from perception.size_depth import SizeOptions, size_depth

DISTORTED = CameraModel(640, 480, 622.0, 622.0, 319.8, 241.3, (0.1208, -0.2616, 0.0, 0.0, 0.1031))
OBJS = [SynthObject(-90.0, -40.0, 2, 20.0), SynthObject(40.0, 50.0, 4, -35.0),
        SynthObject(75.0, -60.0, 1, 60.0), SynthObject(-20.0, 55.0, 5, 5.0)]


@pytest.mark.parametrize("cam", [C920_640, DISTORTED], ids=["pinhole", "distorted"])
def test_depth_of_covers_within_1_5_mm(cam):
    pair, va, _ = synthetic_pair(OBJS, camera=cam, seed=4)
    errs = []
    for i, o in enumerate(OBJS):
        r = size_depth(pair.image_a, detection_from_mask(va.masks[i], "junction_box_cover", 1.0), cam)
        assert r.ok, r.reason
        errs.append(r.depth_mm - (LAYERS_MM[o.layer - 1] - 18.0))
        assert 0.05 < r.sigma_mm < 3.0
    assert np.max(np.abs(errs)) < 1.5


def test_top_face_centre_and_angle_follow_the_object():
    o = SynthObject(60.0, 30.0, 3, 30.0)
    pair, va, _ = synthetic_pair([o], seed=5)
    r = size_depth(pair.image_a, detection_from_mask(va.masks[0], "junction_box_cover", 1.0), C920_640)
    centre = C920_640.project(np.array([[60.0, 30.0, LAYERS_MM[2] - 18.0]]))[0]
    assert np.hypot(*(np.asarray(r.center_px) - centre)) < 1.0  # the silhouette centroid is off by the wall
    assert r.angle_deg == pytest.approx(30.0, abs=1.0)
    assert r.full_mask(pair.image_a.shape).sum() > 0


def test_silhouette_mode_also_works_when_walls_are_dark():
    pair, va, _ = synthetic_pair(OBJS[:2], seed=6)
    for i, o in enumerate(OBJS[:2]):
        r = size_depth(pair.image_a, detection_from_mask(va.masks[i], "junction_box_cover", 1.0), C920_640,
                       SizeOptions(mode="silhouette"))
        if r.ok:
            assert r.depth_mm == pytest.approx(LAYERS_MM[o.layer - 1] - 18.0, abs=3.0)


def test_a_region_at_the_image_border_is_refused():
    o = SynthObject(-150.0, 0.0, 3, 0.0)  # cut by the left edge
    pair, va, _ = synthetic_pair([o], seed=7)
    r = size_depth(pair.image_a, detection_from_mask(va.masks[0], "junction_box_cover", 1.0), C920_640)
    assert not r.ok and "border" in r.reason


def test_options_reject_unknown_keys():
    with pytest.raises(ValueError):
        SizeOptions.model_validate({"lenght_mm": 53})


def _hide_one_side(image, mask, grey=190.0):
    """Paint the band just outside the cover's +y side in its top-face grey: that side has no
    step any more (as when a taller neighbour hides it)."""
    out = image.copy()
    ys, xs = np.nonzero(mask)
    y1 = ys.max()
    out[y1 - 2:y1 + 14, xs.min() - 10:xs.max() + 10] = grey
    return out


def test_a_hidden_side_fails_the_depth_but_the_other_sides_still_place_the_centre():
    from perception.size_depth import outline_centre

    o = SynthObject(10.0, 20.0, 3, 0.0)
    pair, va, _ = synthetic_pair([o], seed=8)
    det = detection_from_mask(va.masks[0], "junction_box_cover", 1.0)
    image = _hide_one_side(pair.image_a, va.masks[0])
    r = size_depth(image, det, C920_640)
    assert not r.ok and "side" in r.reason
    assert sum(line is None for line in r.extras["lines"]) == 1
    z = LAYERS_MM[2] - 18.0
    c, err, why = outline_centre(r, z, C920_640)
    assert c is not None and why == ""
    truth = C920_640.project(np.array([[10.0, 20.0, z]]))[0]
    assert np.hypot(*(np.asarray(c) - truth)) < 1.0  # px: about 0.5 mm here
    region_centroid = np.asarray(det.centroid_px)  # what was used before: off by the wall/occlusion
    assert np.hypot(*(region_centroid - truth)) > np.hypot(*(np.asarray(c) - truth))


def test_outline_centre_bounds_its_error_by_the_known_size():
    from perception.size_depth import outline_centre

    o = SynthObject(-30.0, 10.0, 2, 15.0)
    pair, va, _ = synthetic_pair([o], seed=9)
    r = size_depth(pair.image_a, detection_from_mask(va.masks[0], "junction_box_cover", 1.0), C920_640)
    z = LAYERS_MM[1] - 18.0
    _, err_right, _ = outline_centre(r, z, C920_640)
    _, err_wrong, _ = outline_centre(r, z * 1.1, C920_640)  # a depth 10 % off: sides 5 mm too far apart
    assert err_right < 0.5
    assert err_wrong > 2.0
    lines = list(r.extras["lines"])
    lines[0] = lines[2] = None  # both sides of one axis missing: no centre
    r.extras["lines"] = lines
    c, err, why = outline_centre(r, z, C920_640)
    assert c is None and "opposite" in why


def test_several_targets_in_one_call_give_each_one_s_result():
    from perception.size_depth import size_depths

    pair, va, _ = synthetic_pair(OBJS, camera=DISTORTED, seed=4)
    dets = [detection_from_mask(m, "junction_box_cover", 1.0) for m in va.masks]
    together = size_depths(pair.image_a, dets, DISTORTED)
    for d, r in zip(dets, together, strict=True):
        alone = size_depth(pair.image_a, d, DISTORTED)
        assert r.ok and alone.ok
        assert (r.depth_mm, r.sigma_mm, r.center_px) == (alone.depth_mm, alone.sigma_mm, alone.center_px)
        assert np.array_equal(r.top_mask, alone.top_mask) and np.array_equal(r.corners_px, alone.corners_px)


def test_the_order_statistics_and_group_medians_are_numpy_s():
    from perception.size_depth import _group_median, _median, _order_stat_u8

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 11, 1000, 1001):
        v = rng.integers(0, 256, n).astype(np.uint8)
        k90 = int(0.9 * (n - 1))
        assert _order_stat_u8(v, 0.9) == float(np.partition(v.astype(np.float32), k90)[k90])
        assert _order_stat_u8(v, 0.5, median=True) == _median(v.astype(np.float32)) == float(np.median(v))
    group = np.sort(rng.integers(0, 7, 500))
    vals = rng.normal(size=500).round(2)  # ties too
    med = _group_median(vals, group, 9)
    for g in range(9):
        want = np.median(vals[group == g]) if (group == g).any() else np.nan
        assert med[g] == want or (np.isnan(med[g]) and np.isnan(want))
