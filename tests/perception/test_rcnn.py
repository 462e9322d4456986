"""The R-CNN-style detector: proposals, crops, masks, AP, and the packaged weights."""

import numpy as np
import pytest

from perception.bench import SynthObject, synthetic_pair
from perception.rcnn import (
    DEFAULT_WEIGHTS,
    RcnnDetector,
    RcnnOptions,
    average_precision,
    build_net,
    crops,
    detection_from_mask,
    mask_iou,
    propose,
)

OBJS = [SynthObject(-90.0, -40.0, 2, 20.0), SynthObject(40.0, 50.0, 4, -35.0), SynthObject(75.0, -60.0, 1, 60.0)]


def test_proposals_cover_every_separate_object():
    pair, va, _ = synthetic_pair(OBJS, seed=30)
    props = propose(pair.image_a, RcnnOptions(classical_proposals=False))
    for m in va.masks:
        assert max(mask_iou(p.mask, m) for p in props) > 0.9


def test_touching_objects_are_also_proposed_one_by_one():
    touching = [SynthObject(-27.0, 0.0, 3, 0.0, top_gray=200.0), SynthObject(27.0, 0.0, 3, 0.0, top_gray=170.0)]
    pair, va, _ = synthetic_pair(touching, seed=31)
    props = propose(pair.image_a, RcnnOptions(classical_proposals=False))
    for m in va.masks:
        assert max(mask_iou(p.mask, m) for p in props) > 0.7


def test_an_empty_table_gives_no_proposals():
    pair, _, _ = synthetic_pair([], seed=32)
    assert propose(pair.image_a) == []


def test_crops_are_four_channel_and_fixed_scale():
    pair, va, _ = synthetic_pair(OBJS, seed=33)
    x = crops(pair.image_a, va.masks, crop_px=48, window_px=128)
    assert x.shape == (3, 4, 48, 48) and x.dtype == np.float32
    # fixed scale: the nearer (layer 1) cover fills more of its crop than the layer-4 one
    assert x[2, 3].sum() > x[1, 3].sum()


def test_the_cnn_has_three_conv_pool_stages_with_5_5_3_kernels():
    import torch

    net = build_net(48, 3)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(5, 5), (5, 5), (3, 3)]
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in net.modules()) == 3
    assert net(torch.zeros(2, 4, 48, 48)).shape == (2, 3)


def test_detection_from_mask_has_the_regionprops():
    pair, va, _ = synthetic_pair(OBJS[:1], seed=34)
    d = detection_from_mask(va.masks[0], "junction_box_cover", 0.9)
    ys, xs = np.nonzero(va.masks[0])
    assert d.centroid_px == pytest.approx((xs.mean(), ys.mean()), abs=1e-6)
    assert d.area_px == pytest.approx(va.masks[0].sum(), rel=0.01)
    assert 230 < d.perimeter_px < 5000
    assert d.contour_px is not None and d.contour_px.shape[1] == 2


def test_average_precision_of_known_rankings():
    assert average_precision([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    assert average_precision([0.9, 0.8], [False, True], 2) == pytest.approx(0.25)
    assert average_precision([0.9], [True], 2) == pytest.approx(0.5)


def test_thresholds_are_the_papers_by_default():
    o = RcnnOptions()
    assert (o.threshold, o.blurred_threshold) == (0.85, 0.86)
    with pytest.raises(ValueError):
        RcnnOptions.model_validate({"treshold": 0.9})


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no packaged weights (run monopick train-detector)")
def test_packaged_weights_detect_the_covers_of_a_sim_render():
    sim = pytest.importorskip("drivers.sim.render")
    img, truth = sim.render_training_sample(900_000_123, pose_jitter=False, blur_probability=0.0)
    det = RcnnDetector()
    found = det.detect(img)
    assert det.weights_sha256 and len(det.weights_sha256) == 64
    big = [t for t in truth if t.mask_area_px >= 1500]
    hits = 0
    for t in big:
        for d in found:
            import cv2

            m = np.zeros(img.shape[:2], np.uint8)
            cv2.fillPoly(m, [np.round(d.contour_px).astype(np.int32)], 1)
            if d.class_name == t.class_name and mask_iou(m > 0, t.mask) > 0.5:
                hits += 1
                break
    assert hits >= 0.8 * len(big)


def test_roi_proposal_iou_equals_the_full_mask_iou():
    from perception.rcnn import Proposal, proposal_iou

    pair, va, _ = synthetic_pair(OBJS, seed=35)
    a = va.masks[0].copy()
    b = np.roll(a, 9, axis=1)
    pa, pb = Proposal.from_mask(a), Proposal.from_mask(b)
    assert proposal_iou(pa, pb) == pytest.approx(mask_iou(a, b), abs=1e-12)
    assert np.array_equal(pa.mask, a)


def test_touching_objects_without_a_seam_are_still_proposed_one_by_one():
    # same brightness, side by side along their long sides: one region, no edge between them
    touching = [SynthObject(-27.0, 0.0, 3, 0.0), SynthObject(27.0, 0.0, 3, 0.0)]
    pair, va, _ = synthetic_pair(touching, seed=36, noise_sigma=0.5)
    props = propose(pair.image_a, RcnnOptions())
    for m in va.masks:
        assert max(mask_iou(p.mask, m) for p in props) > 0.7


def test_the_inference_net_folds_batch_norm_without_changing_the_scores():
    import torch

    from perception.rcnn import inference_net

    torch.manual_seed(0)
    net = build_net(32, 3)
    for m in net.modules():  # non-trivial running statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    net.eval()
    x = torch.rand(5, 4, 32, 32)
    with torch.no_grad():
        ref = net(x)
        got = inference_net(net)(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(ref, got, atol=1e-4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in inference_net(net).modules())


def test_corrupt_or_missing_weights_raise_a_weights_error(tmp_path):
    from perception.rcnn import WeightsError

    bad = tmp_path / "w.pt"
    bad.write_bytes(b"nonsense")
    pair, _, _ = synthetic_pair(OBJS, seed=37)
    with pytest.raises(WeightsError, match="corrupt"):
        RcnnDetector(RcnnOptions(weights_path=str(bad))).detect(pair.image_a)
    with pytest.raises(WeightsError, match="not found"):
        RcnnDetector(RcnnOptions(weights_path=str(tmp_path / "none.pt"))).detect(pair.image_a)


def test_a_bad_image_is_a_value_error_not_a_crash():
    with pytest.raises(ValueError):
        RcnnDetector().detect(np.zeros((10, 10), np.uint8))


def _rect_prop(x0, y0, w, h):
    from perception.rcnn import Proposal

    m = np.zeros((480, 640), bool)
    m[y0:y0 + h, x0:x0 + w] = True
    return Proposal.from_mask(m)


def test_a_merge_of_two_detected_objects_gives_way_to_the_objects():
    from perception.rcnn import resolve_nesting

    merged, a, b = _rect_prop(100, 100, 180, 80), _rect_prop(100, 100, 90, 80), _rect_prop(190, 100, 90, 80)
    assert resolve_nesting([merged, a, b], ["merged", "a", "b"]) == ["a", "b"]


def test_touching_blocks_split_at_the_seam_not_by_the_largest_piece():
    """Seed 900000000's miss: the largest piece of two touching blocks reached 18 px into the
    neighbour, so the greedy choice (largest first) paired it with a sliver and the right split
    was dropped as fragments of it. For non-targets the best covering, most equal pair wins."""
    from perception.rcnn import resolve_nesting

    merged = _rect_prop(100, 100, 180, 80)
    too_big, sliver = _rect_prop(100, 100, 108, 80), _rect_prop(210, 100, 70, 80)
    left, right = _rect_prop(100, 100, 90, 80), _rect_prop(190, 100, 90, 80)
    props = [merged, too_big, left, right, sliver]
    names = ["merged", "too_big", "left", "right", "sliver"]
    assert resolve_nesting(props, names) == ["too_big", "sliver"]  # greedy: the wrong split
    assert resolve_nesting(props, names, pair_search=[True] * 5) == ["left", "right"]


def test_pieces_chosen_for_a_merge_are_not_dropped_as_fragments_of_a_dropped_region():
    from perception.rcnn import resolve_nesting

    merged = _rect_prop(100, 100, 180, 80)
    left, right = _rect_prop(100, 100, 90, 80), _rect_prop(190, 100, 90, 80)
    too_big = _rect_prop(100, 100, 108, 80)  # holds `left`, itself a fragment of the merge
    got = resolve_nesting([too_big, merged, left, right], ["too_big", "merged", "left", "right"],
                          pair_search=[True] * 4)
    assert got == ["left", "right"]


def test_fragments_of_one_object_give_way_to_the_object():
    from perception.rcnn import resolve_nesting

    whole, half, big_piece = _rect_prop(100, 100, 120, 80), _rect_prop(100, 100, 60, 80), _rect_prop(100, 100, 84, 80)
    assert resolve_nesting([whole, half, big_piece], ["whole", "half", "big"]) == ["whole"]


def test_detections_that_overlap_are_flagged_as_conflicting(monkeypatch):
    import perception.rcnn as rcnn

    a, b = _rect_prop(100, 100, 120, 80), _rect_prop(150, 100, 120, 80)  # overlap 70 of 120 px
    monkeypatch.setattr(rcnn, "propose", lambda image, o=None: [a, b])
    det = RcnnDetector()
    monkeypatch.setattr(det, "scores", lambda image, props: np.array([[0.99, 0.0, 0.01], [0.98, 0.0, 0.02]]))
    out = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert len(out) == 2 and all(d.extras.get("conflict") for d in out)


def test_two_overlapping_guesses_are_replaced_by_the_disjoint_equal_split():
    from perception.rcnn import _resplit_conflicts

    # two touching covers (x 100-190 and 190-280): kept guesses cut at 0.7 and 0.3 overlap
    wrong_a, wrong_b = _rect_prop(100, 100, 126, 80), _rect_prop(154, 100, 126, 80)
    half_a, half_b = _rect_prop(100, 100, 90, 80), _rect_prop(190, 100, 90, 80)
    kept = [(0.99, 0, wrong_a, 0), (0.98, 0, wrong_b, 1)]
    cands = kept + [(0.97, 0, half_a, 2), (0.96, 0, half_b, 3)]
    out = _resplit_conflicts(kept, cands, 0.2)
    assert sorted(o[3] for o in out) == [2, 3]
