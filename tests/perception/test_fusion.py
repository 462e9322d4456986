"""The production (fused) layer decision."""

import math

import numpy as np
import pytest

from perception.bench import LAYERS_MM, SynthObject, synthetic_pair
from perception.fusion import FusedLayerEstimator, FusedOptions, SizeLayerEstimator, snap_to_layer
from perception.rcnn import detection_from_mask
from perception.types import NON_TARGET, TARGET

OBJS = [SynthObject(-100.0, -50.0, 1, 20.0), SynthObject(0.0, -60.0, 2, -35.0),
        SynthObject(100.0, -40.0, 3, 70.0), SynthObject(-80.0, 50.0, 4, 5.0),
        SynthObject(60.0, 60.0, 5, -60.0)]


def _dets(view, objs, kinds=None):
    return [detection_from_mask(m, (kinds or {}).get(i, TARGET), 0.99) for i, m in enumerate(view.masks)]


def test_fused_puts_every_cover_on_its_layer():
    pair, va, _ = synthetic_pair(OBJS, displacement_mm=(30.0, 1.0, -0.5), seed=10)
    out = FusedLayerEstimator().estimate(pair, _dets(va, OBJS))
    for o, t in zip(OBJS, out, strict=True):
        assert not t.ambiguous, t.reason
        assert t.layer == o.layer
        assert t.depth_mm == pytest.approx(LAYERS_MM[o.layer - 1] - 18.0)
        assert abs(t.cues["fused"]["depth_mm"] - t.depth_mm) < 1.5
        assert t.xyz_cam_mm[0] == pytest.approx(o.x_mm, abs=1.5)
        assert t.xyz_cam_mm[1] == pytest.approx(o.y_mm, abs=1.5)


def test_a_wrong_baseline_makes_the_cues_disagree_and_the_target_ambiguous():
    pair, va, _ = synthetic_pair(OBJS[1:3], displacement_mm=(30.0, 0.0, 0.0), seed=11)
    pair.displacement_cam_mm = (36.0, 0.0, 0.0)  # the robot reported the wrong shift
    out = FusedLayerEstimator().estimate(pair, _dets(va, OBJS[1:3]))
    assert all(t.ambiguous and t.layer is None for t in out)
    assert all("disagree" in t.reason for t in out)


def test_a_depth_between_two_layers_is_rejected_not_rounded():
    layer, reason, off = snap_to_layer(328.0, 0.5, LAYERS_MM, decision_sigma=3.0, max_offset_mm=3.5)
    assert layer is None and reason
    layer, reason, _ = snap_to_layer(326.0, 0.8, LAYERS_MM, decision_sigma=3.0, max_offset_mm=3.5)
    assert layer is None  # 3 sigma reaches past the midpoint at 328
    layer, _, off = snap_to_layer(324.0, 0.5, LAYERS_MM, decision_sigma=3.0, max_offset_mm=3.5)
    assert layer == 2 and off == pytest.approx(1.0)
    assert snap_to_layer(380.0, 0.5, LAYERS_MM, decision_sigma=3.0, max_offset_mm=3.5)[0] is None


def test_a_blurred_pair_leaves_every_target_ambiguous():
    pair, va, _ = synthetic_pair(OBJS[:2], seed=12, motion_blur_px=14.0)
    est = FusedLayerEstimator()
    out = est.estimate(pair, _dets(va, OBJS[:2]))
    assert all(t.ambiguous and "re-capture" in t.reason for t in out)


def test_non_targets_get_no_layer_and_are_not_ambiguous():
    pair, va, _ = synthetic_pair(OBJS[:2], seed=13)
    out = FusedLayerEstimator().estimate(pair, _dets(va, OBJS[:2], {1: NON_TARGET}))
    assert out[1].layer is None and not out[1].ambiguous and out[1].reason == "non-target"
    assert out[0].layer == OBJS[0].layer


def test_size_alone_also_decides():
    pair, va, _ = synthetic_pair(OBJS[:3], seed=14)
    out = SizeLayerEstimator().estimate(pair, _dets(va, OBJS[:3]))
    assert [t.layer for t in out] == [o.layer for o in OBJS[:3]]
    assert all(t.cues["fused"]["cues"] == ["size"] for t in out)


def test_fis_is_recorded_for_the_first_four_targets():
    pair, va, _ = synthetic_pair(OBJS, seed=15)
    out = FusedLayerEstimator().estimate(pair, _dets(va, OBJS))
    assert all("fis" in t.cues for t in out[:4]) and "fis" not in out[4].cues


def test_unknown_option_keys_are_rejected():
    with pytest.raises(ValueError):
        FusedOptions.model_validate({"decision_sigmas": 3})
    assert math.isfinite(FusedOptions().decision_sigma)


def test_empty_detections_give_no_targets():
    pair, _, _ = synthetic_pair(OBJS[:1], seed=16)
    assert FusedLayerEstimator().estimate(pair, []) == []
    assert np.isfinite(pair.baseline_mm)


def test_a_region_that_is_not_one_cover_is_skipped_not_picked_off_centre():
    # the detection region: one cover plus a third of a touching neighbour (a wrong split piece)
    objs = [SynthObject(0.0, -20.0, 3, 0.0), SynthObject(0.0, 18.5, 3, 0.0)]
    pair, va, _ = synthetic_pair(objs, displacement_mm=(40.0, 0.0, 0.0), seed=12)
    ys, xs = np.nonzero(va.masks[1])
    piece = va.masks[0] | (va.masks[1] & (ys.min() + 0.35 * (ys.max() - ys.min()) > np.arange(va.masks[1].shape[0]))[:, None])
    det = detection_from_mask(piece, TARGET, 0.99)
    t = FusedLayerEstimator().estimate(pair, [det])[0]
    # either skipped, or placed at the true cover's centre (from its top face), never at the
    # region's centroid (which is several mm towards the neighbour)
    true_ys, true_xs = np.nonzero(va.masks[0])
    assert math.dist(det.centroid_px, (true_xs.mean(), true_ys.mean())) > 6.0
    if not t.ambiguous:
        assert t.xyz_cam_mm[0] == pytest.approx(objs[0].x_mm, abs=1.5)
        assert t.xyz_cam_mm[1] == pytest.approx(objs[0].y_mm, abs=1.5)


def test_a_failed_size_fit_far_from_the_region_centroid_makes_the_target_ambiguous(monkeypatch):
    import perception.fusion as fusion
    from perception.size_depth import SizeDepthResult

    pair, va, _ = synthetic_pair([SynthObject(0.0, 0.0, 3, 10.0)], displacement_mm=(40.0, 0.0, 0.0), seed=13)
    det = detection_from_mask(va.masks[0], TARGET, 0.99)
    c = det.centroid_px
    monkeypatch.setattr(fusion, "size_depths", lambda image, dets, *a, **k: [SizeDepthResult(
        False, 300.0, 1.0, (c[0], c[1] + 12.0), reason="the two sizes disagree") for _ in dets])
    t = FusedLayerEstimator().estimate(pair, [det])[0]
    assert t.cues["disparity"]["ok"], t.cues["disparity"]  # a depth, but no top face to pinch at
    assert t.ambiguous and t.layer is None and "top face" in t.reason


def test_overlapping_detections_are_skipped_but_keep_a_depth_for_the_planner():
    pair, va, _ = synthetic_pair(OBJS[:2], displacement_mm=(40.0, 0.0, 0.0), seed=14)
    dets = _dets(va, OBJS[:2])
    dets[0].extras["conflict"] = True
    out = FusedLayerEstimator().estimate(pair, dets)
    assert out[0].ambiguous and out[0].layer is None and "overlaps" in out[0].reason
    assert math.isfinite(out[0].depth_mm) and all(map(math.isfinite, out[0].xyz_cam_mm))
    assert not out[1].ambiguous and out[1].layer == OBJS[1].layer


def test_a_cover_with_a_hidden_side_is_picked_at_its_top_face_not_its_region_centroid():
    o = SynthObject(10.0, 20.0, 3, 0.0)
    pair, va, _ = synthetic_pair([o], displacement_mm=(40.0, 0.0, 0.0), seed=15)
    ys, xs = np.nonzero(va.masks[0])
    img = pair.image_a.copy()
    img[ys.max() - 2:ys.max() + 14, xs.min() - 10:xs.max() + 10] = 190.0  # the +y side has no step
    pair = type(pair)(**{**pair.__dict__, "image_a": img})
    t = FusedLayerEstimator().estimate(pair, [detection_from_mask(va.masks[0], TARGET, 0.99)])[0]
    assert t.cues["size"]["ok"] is False
    assert not t.ambiguous and t.layer == 3, t.reason
    assert t.xyz_cam_mm[0] == pytest.approx(o.x_mm, abs=0.7)
    assert t.xyz_cam_mm[1] == pytest.approx(o.y_mm, abs=0.7)


def _summary(targets):
    return [(t.layer, t.ambiguous, repr(t.depth_mm), t.reason, t.xyz_cam_mm, repr(t.cues)) for t in targets]


def test_prepare_beside_the_detector_gives_the_same_targets():
    pair, va, _ = synthetic_pair(OBJS, displacement_mm=(30.0, 1.0, -0.5), seed=12)
    dets = _dets(va, OBJS, {1: NON_TARGET})
    est = FusedLayerEstimator()
    want = _summary(est.estimate(pair, dets))
    est.prepare(pair)
    assert _summary(est.estimate(pair, dets)) == want
    # the daemon builds a new pair object around the same captures for the layer stage
    est.prepare(pair)
    again = type(pair)(**{k: getattr(pair, k) for k in pair.__dataclass_fields__})
    assert _summary(est.estimate(again, dets)) == want


def test_work_prepared_for_other_images_or_another_motion_is_not_used():
    pair, va, _ = synthetic_pair(OBJS[:3], displacement_mm=(30.0, 0.0, 0.0), seed=13)
    other, _, _ = synthetic_pair(OBJS[2:], displacement_mm=(30.0, 0.0, 0.0), seed=14)
    dets = _dets(va, OBJS[:3])
    est = FusedLayerEstimator()
    want = _summary(FusedLayerEstimator().estimate(pair, dets))
    est.prepare(other)
    assert _summary(est.estimate(pair, dets)) == want
    # the motion changed after the prepare (a corrected shift): the stale rectification is not used
    est.prepare(pair)
    pair.displacement_cam_mm = (36.0, 0.0, 0.0)
    out = _summary(est.estimate(pair, dets))
    assert out == _summary(FusedLayerEstimator().estimate(pair, dets)) != want


def test_an_error_in_the_prepared_work_surfaces_in_estimate():
    pair, va, _ = synthetic_pair(OBJS[:2], displacement_mm=(30.0, 0.0, 0.0), seed=15)
    pair.displacement_cam_mm = (0.0, 0.0, 0.0)  # no baseline: nothing to rectify
    est = FusedLayerEstimator()
    est.prepare(pair)
    with pytest.raises(ValueError, match="coincide"):
        est.estimate(pair, _dets(va, OBJS[:2]))
    with pytest.raises(ValueError, match="coincide"):  # the same without a prepare
        est.estimate(pair, _dets(va, OBJS[:2]))


def test_the_size_fits_run_beside_the_blur_check_and_count_only_on_a_sharp_pair(monkeypatch):
    import perception.fusion as fusion

    def broken(*a, **k):
        raise RuntimeError("size fit failed")

    monkeypatch.setattr(fusion, "size_depths", broken)
    blurred, vb, _ = synthetic_pair(OBJS[:2], seed=12, motion_blur_px=14.0)
    out = FusedLayerEstimator().estimate(blurred, _dets(vb, OBJS[:2]))
    assert all(t.ambiguous and "blurred" in t.reason for t in out)  # as if the fits never ran
    sharp, vs, _ = synthetic_pair(OBJS[:2], seed=12)
    with pytest.raises(RuntimeError, match="size fit failed"):
        FusedLayerEstimator().estimate(sharp, _dets(vs, OBJS[:2]))
