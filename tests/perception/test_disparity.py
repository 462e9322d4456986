"""Disparity: rectification geometry, the paper's block matching, the production matcher."""

import cv2
import numpy as np
import pytest

from perception.bench import C920_640, LAYERS_MM, SynthObject, synthetic_pair
from perception.disparity import (
    MatchOptions,
    block_match,
    coarse_match,
    dense_object_disparity,
    depth_from_disparity_mm,
    match_object,
    rectification,
    triangulate_midpoint,
)
from perception.geometry import CameraModel, rot_z
from perception.rcnn import detection_from_mask

DISTORTED = CameraModel(640, 480, 622.0, 622.0, 319.8, 241.3, (0.1208, -0.2616, 0.0, 0.0, 0.1031))


@pytest.mark.parametrize("t", [(30.0, 0.0, 0.0), (30.0, 2.0, -1.5), (40.0, -3.0, 2.0)], ids=["x", "xyz", "xyz2"])
@pytest.mark.parametrize("cam", [C920_640, DISTORTED], ids=["pinhole", "distorted"])
def test_rectified_disparity_triangulates_exactly(t, cam):
    rect = rectification(cam, t)
    for p in ([-100.0, 20.0, 300.0], [80.0, -60.0, 350.0]):
        p = np.array(p)
        ua, ub = cam.project(p)[0], cam.project(p - np.array(t))[0]
        ra, rb = rect.to_rect(cam, ua[None])[0], rect.to_rect(cam, ub[None], view="b")[0]
        assert ra[1] == pytest.approx(rb[1], abs=1e-6)  # same rectified row
        assert rect.triangulate(ra[0], ra[1], ra[0] - rb[0]) == pytest.approx(p, abs=1e-6)


def test_rectification_handles_a_rotated_second_view():
    r_ab = rot_z(1.0)
    t = np.array([30.0, 0.5, 0.0])
    rect = rectification(C920_640, t, r_ab)
    p = np.array([50.0, 30.0, 320.0])
    ua = C920_640.project(p)[0]
    ub = C920_640.project(r_ab.T @ (p - t))[0]
    ra, rb = rect.to_rect(C920_640, ua[None])[0], rect.to_rect(C920_640, ub[None], view="b")[0]
    assert rect.triangulate(ra[0], ra[1], ra[0] - rb[0]) == pytest.approx(p, abs=1e-6)


def test_midpoint_triangulation_agrees():
    t = np.array([30.0, 2.0, -1.5])
    p = np.array([40.0, -20.0, 310.0])
    assert triangulate_midpoint(p, p - t, t) == pytest.approx(p)


def test_depth_from_disparity_pure_x():
    assert depth_from_disparity_mm(600.0, 30.0, 60.0) == pytest.approx(300.0)
    with pytest.raises(ValueError):
        depth_from_disparity_mm(600.0, 30.0, 0.0)


def test_rectification_refuses_a_backwards_shift():
    with pytest.raises(ValueError):
        rectification(C920_640, (-30.0, 0.0, 0.0))


def test_block_match_recovers_a_known_shift_both_ways():
    rng = np.random.default_rng(0)
    import cv2

    tex = cv2.GaussianBlur(rng.uniform(0, 255, (80, 160)).astype(np.float32), (0, 0), 1.0) + 20
    left = tex[:, 20:140]
    right = tex[:, 27:147]  # right x matches left x + 7 ... i.e. left x matches right x - 7
    bm = block_match(left, right, d_min=0, d_max=15, block_px=9)
    inner = (slice(10, -10), slice(30, -10))
    assert np.median(bm.d_lr[inner][bm.valid[inner]]) == 7
    assert bm.valid[inner].mean() > 0.9
    # right->left (eq. 5) finds the negative of it, and the minimum matching error is near zero
    assert np.median(bm.d_rl[10:-10, 10:-30]) == -7
    assert np.median(bm.mme[inner][bm.valid[inner]]) < 0.01


def _det(view, i):
    return detection_from_mask(view.masks[i], "junction_box_cover", 0.99)


@pytest.mark.parametrize("t", [(30.0, 0.0, 0.0), (30.0, 2.0, -1.5)], ids=["x", "xyz"])
def test_match_object_depth_is_sub_millimetre(t):
    objs = [SynthObject(-90.0, -40.0, 2, 20.0), SynthObject(40.0, 50.0, 4, -35.0), SynthObject(70.0, -60.0, 1, 80.0)]
    pair, va, _ = synthetic_pair(objs, displacement_mm=t, seed=1)
    for i, o in enumerate(objs):
        r = match_object(pair, _det(va, i), MatchOptions(mask_dilate_px=0),
                         weight_mask=va.top_masks[i].astype(np.uint8) * 255)
        assert r.ok, r.reason
        assert r.depth_mm == pytest.approx(LAYERS_MM[o.layer - 1] - 18.0, abs=1.0)
        assert 0.0 < r.sigma_px < 0.2
        assert abs(r.epipolar_px) < 0.5


def test_match_object_rejects_an_object_leaving_the_second_view():
    objs = [SynthObject(-110.0, 0.0, 1, 0.0)]  # near the left edge: it leaves view B
    pair, va, _ = synthetic_pair(objs, displacement_mm=(60.0, 0.0, 0.0), seed=2)
    r = match_object(pair, _det(va, 0))
    assert not r.ok


def test_dense_block_matching_is_within_a_few_mm():
    objs = [SynthObject(-40.0, 20.0, 3, 25.0)]
    pair, va, _ = synthetic_pair(objs, seed=3)
    r = dense_object_disparity(pair, _det(va, 0))
    assert r.ok
    assert r.depth_mm == pytest.approx(LAYERS_MM[2] - 18.0, abs=5.0)


def test_grid_maps_are_the_same_rays_as_maps():
    import numpy as np

    from perception.disparity import rectification
    from perception.geometry import CameraModel

    cam = CameraModel(640, 480, 622.0, 622.0, 319.8, 241.3, (0.12, -0.26, 0.001, -0.002, 0.10))
    rect = rectification(cam, (40.0, 0.5, -0.3))
    xs, ys = np.arange(-30.25, 70.0, 1.0)[None, :], np.arange(100.5, 140.0, 1.0)[:, None]
    for view in ("a", "b"):
        mx, my = rect.maps(cam, xs, ys, view=view)
        gx, gy = rect.grid_maps(cam, -30.25, 100.5, xs.shape[1], ys.shape[0], view=view)
        assert np.abs(mx - gx).max() < 1e-3 and np.abs(my - gy).max() < 1e-3


def test_the_frame_disparity_map_clusters_like_the_per_object_one():
    from perception.bench import SynthObject, synthetic_pair
    from perception.disparity import (
        BlockOptions,
        dense_frame_disparity,
        dense_object_disparity,
        object_from_frame,
    )
    from perception.rcnn import detection_from_mask

    pair, va, _ = synthetic_pair([SynthObject(-60.0, 10.0, 2, 15.0), SynthObject(70.0, -30.0, 5, -40.0)],
                                 displacement_mm=(40.0, 0.0, 0.0), seed=41)
    frame = dense_frame_disparity(pair, BlockOptions(scope="frame"))
    for m in va.masks:
        d = detection_from_mask(m, "junction_box_cover", 0.99)
        a, b = object_from_frame(pair, d, frame), dense_object_disparity(pair, d)
        assert a.ok and b.ok
        assert abs(a.disparity_px - b.disparity_px) <= 1.0


def test_a_coarse_match_done_earlier_gives_the_same_result():
    objs = [SynthObject(-90.0, -40.0, 2, 20.0), SynthObject(40.0, 50.0, 4, -35.0)]
    pair, va, _ = synthetic_pair(objs, displacement_mm=(30.0, 2.0, -1.5), seed=5)
    for i in range(len(objs)):
        w = va.top_masks[i].astype(np.uint8) * 255
        c = coarse_match(pair, _det(va, i))
        a = match_object(pair, _det(va, i), weight_mask=w, coarse=c)
        b = match_object(pair, _det(va, i), weight_mask=w)
        assert a.ok and a == b
        assert c.coarse_px == pytest.approx(a.disparity_px, abs=0.5)  # the coarse peak, then LK


def test_the_lk_start_done_with_the_coarse_match_is_what_the_lk_would_compute():
    """The coarse stage (on the layer stage's worker) hands the LK its start: the template's
    gradients, the first warp of image B at the coarse shift, the centroid's ray; each is
    bit-for-bit what the LK and the triangulation computed themselves before."""
    from perception.disparity import _remap

    objs = [SynthObject(-90.0, -40.0, 2, 20.0), SynthObject(40.0, 50.0, 4, -35.0)]
    pair, va, _ = synthetic_pair(objs, camera=DISTORTED, displacement_mm=(30.0, 2.0, -1.5), seed=5)
    rect = rectification(pair.camera, pair.displacement_cam_mm, pair.rotation_ab)
    gb = cv2.cvtColor(pair.image_b, cv2.COLOR_BGR2GRAY).astype(np.float32)
    for i in range(len(objs)):
        d = _det(va, i)
        c = coarse_match(pair, d)
        gy, gx = np.gradient(c.templ.astype(np.float64))
        assert np.array_equal(c.grad[0], gx) and np.array_equal(c.grad[1], gy)
        th, tw = c.templ.shape
        mx, my = rect.grid_maps(pair.camera, c.tx0 + c.shift[0], c.ty0 + c.shift[1], tw, th, view="b")
        assert np.array_equal(c.warp[0], mx) and np.array_equal(c.warp[1], my)
        assert np.array_equal(c.warp[2], _remap(gb, mx, my).astype(np.float64))
        assert np.array_equal(c.centroid_ray, pair.camera.undistort_pixels(np.array([d.centroid_px]))[0])


def test_the_template_gradient_is_numpy_s():
    from perception.disparity import _gradient

    rng = np.random.default_rng(4)
    for shape in ((2, 2), (3, 7), (105, 139)):
        f = rng.uniform(0, 255, shape)
        gy, gx = np.gradient(f)
        assert all(np.array_equal(a, b) for a, b in zip(_gradient(f), (gx, gy), strict=True))
