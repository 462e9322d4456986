"""The blur check."""

import numpy as np
import pytest

from perception.bench import SynthObject, synthetic_pair
from perception.blur import BlurCheck, BlurOptions, laplacian_variance, sharpness_ratio

OBJS = [SynthObject(-60.0, 0.0, 2, 10.0), SynthObject(60.0, 30.0, 3, 50.0)]


def test_motion_blur_lowers_both_scores():
    sharp, _, _ = synthetic_pair(OBJS, seed=0)
    blurred, _, _ = synthetic_pair(OBJS, seed=0, motion_blur_px=9.0)
    assert laplacian_variance(blurred.image_a) < 0.7 * laplacian_variance(sharp.image_a)
    assert sharpness_ratio(blurred.image_a) < 0.7 * sharpness_ratio(sharp.image_a)


def test_the_normalised_score_does_not_depend_on_contrast():
    box = [(250.0, 180.0, 390.0, 300.0)]  # around the object (the score is meant for object regions)
    bright, _, _ = synthetic_pair([SynthObject(0.0, 0.0, 3, 10.0, top_gray=220.0, wall_gray=150.0)], seed=1)
    dim, _, _ = synthetic_pair([SynthObject(0.0, 0.0, 3, 10.0, top_gray=110.0, wall_gray=80.0)], seed=1)
    assert abs(sharpness_ratio(bright.image_a, box) / sharpness_ratio(dim.image_a, box) - 1.0) < 0.1
    assert laplacian_variance(bright.image_a, box) > 3.0 * laplacian_variance(dim.image_a, box)


def test_a_sharp_pair_passes_and_a_blurred_one_asks_for_a_recapture():
    sharp, _, _ = synthetic_pair(OBJS, seed=1)
    blurred, _, _ = synthetic_pair(OBJS, seed=1, motion_blur_px=8.0)
    check = BlurCheck()
    assert not check.check([sharp.image_a, sharp.image_b]).blurred
    v = check.check([blurred.image_a, blurred.image_b])
    assert v.blurred and "re-capture" in v.reason


def test_one_blurred_capture_of_a_pair_is_caught_by_the_ratio():
    sharp, _, _ = synthetic_pair(OBJS, seed=2)
    blurred, _, _ = synthetic_pair(OBJS, seed=2, motion_blur_px=8.0)
    v = BlurCheck(BlurOptions(min_score=0.0)).check([sharp.image_a, blurred.image_b])
    assert v.blurred and "capture 2" in v.reason
    assert np.isfinite(v.scores).all()


def test_the_plain_variance_metric_is_available():
    sharp, _, _ = synthetic_pair(OBJS, seed=3)
    v = BlurCheck(BlurOptions(metric="variance", min_score=1.0)).check([sharp.image_a, sharp.image_b])
    assert not v.blurred and v.scores[0] > 1.0


def test_the_pair_check_scores_are_the_single_image_scores():
    from perception.bench import SynthObject, synthetic_pair
    from perception.blur import BlurCheck, sharpness_ratio
    from perception.rcnn import detection_from_mask

    pair, va, _ = synthetic_pair([SynthObject(-40.0, 0.0, 2, 10.0)], seed=42)
    dets = [detection_from_mask(m, "junction_box_cover", 0.99) for m in va.masks]
    v = BlurCheck().check([pair.image_a, pair.image_b], dets)
    want = (sharpness_ratio(pair.image_a, [d.box_px for d in dets]), sharpness_ratio(pair.image_a),
            sharpness_ratio(pair.image_b))
    assert v.scores == pytest.approx(want, rel=1e-5)


def test_the_score_is_laplacian_variance_over_central_difference_gradient_energy():
    import cv2

    sharp, _, _ = synthetic_pair(OBJS, seed=3)
    g = cv2.GaussianBlur(cv2.cvtColor(sharp.image_a, cv2.COLOR_BGR2GRAY).astype(np.float64), (0, 0), 1.0)
    inner = (slice(1, -1), slice(1, -1))
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4.0 * g[inner]
    dx = (g[:, 2:] - g[:, :-2]) / 2.0  # central differences, smoothed across by [1, 2, 1] / 4
    dy = (g[2:, :] - g[:-2, :]) / 2.0
    gx = (dx[:-2, :] + 2.0 * dx[1:-1, :] + dx[2:, :]) / 4.0
    gy = (dy[:, :-2] + 2.0 * dy[:, 1:-1] + dy[:, 2:]) / 4.0
    want = lap.var() / np.mean(gx * gx + gy * gy)
    assert sharpness_ratio(sharp.image_a) == pytest.approx(want, rel=2e-3)


def test_prepared_maps_give_the_same_verdict_as_a_check_from_scratch():
    from perception.rcnn import detection_from_mask

    for blur_px in (0.0, 8.0):
        pair, va, _ = synthetic_pair(OBJS, seed=4, motion_blur_px=blur_px)
        dets = [detection_from_mask(m, "junction_box_cover", 0.99) for m in va.masks]
        check = BlurCheck()
        prepared = check.prepare([pair.image_a, pair.image_b])
        assert prepared is not None and len(prepared.maps) == 2
        a = check.check([pair.image_a, pair.image_b], dets, prepared=prepared)
        b = check.check([pair.image_a, pair.image_b], dets)
        assert (a.blurred, a.scores, a.reason) == (b.blurred, b.scores, b.reason)
    assert BlurCheck(BlurOptions(metric="variance")).prepare([pair.image_a]) is None
