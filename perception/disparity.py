"""Disparity between the two captures of the Shift, and depth from it.

Two modes:
- the paper's block matching (normalised SAD, eq. 4; left->right eq. 3, right->left eq. 5,
  minimum matching error eq. 6) as a faithful, dense reference (:func:`block_match`,
  :func:`dense_object_disparity`);
- the production matcher (:func:`match_object`): one disparity per object, by template matching
  (TM_CCOEFF_NORMED) of the object's patch along the epipolar line, then Lucas-Kanade
  (inverse-compositional Gauss-Newton, translation only) refinement, with a quality score and
  a disparity sigma from the residual and the patch's gradient energy.

Geometry. Camera B's centre is ``t`` (mm) in camera A's frame (the Shift along the camera's +x,
measured from the robot's reported poses and rotated into the camera frame), its orientation
``R_ab`` (identity for a pure shift). Both views are rectified by rotating them so that the
baseline becomes the rectified x axis (Bouguet's construction) and undistorted in the same
resampling; then d = x_a - x_b = f b / Z_rect exactly, and a small y/z component of the motion
is handled by the rotation rather than ignored. Depth is returned along camera A's optical axis.

Image A is the "left" image: moving the camera along +x moves the scene to -x in image B.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.geometry import CameraModel
from perception.types import Detection, StereoPair

FloatArray = np.ndarray


class MatchOptions(BaseModel):
    """Options of the production per-object matcher."""

    model_config = ConfigDict(extra="forbid")

    margin_px: int = Field(6, ge=0, le=40, description="context around the object's box")
    vertical_slack_px: int = Field(3, ge=0, le=20, description="search across the epipolar line")
    depth_margin_mm: float = Field(40.0, ge=0.0, description="search beyond the layer depths")
    lk_iterations: int = Field(12, ge=0, le=100)
    lk_tolerance_px: float = Field(1e-2, gt=0.0, description="stop when the update is below this; half the "
                                   "model floor (sigma_floor_px): 1e-3 cost ~15 % more and moved depths by < 0.01 mm")
    mask_dilate_px: int = Field(2, ge=0, le=10, description="weights: object mask grown by this")
    min_quality: float = Field(0.8, ge=-1.0, le=1.0, description="final ZNCC below this -> not ok")
    max_epipolar_px: float = Field(1.5, ge=0.0, description="|dy| above this -> not ok")
    sigma_floor_px: float = Field(0.02, ge=0.0, description="model error added in quadrature")
    baseline_sigma_mm: float = Field(0.1, ge=0.0, description="uncertainty of the measured shift")


@dataclass
class DisparityResult:
    """One object's disparity and the depth it implies (top face, camera A's optical axis)."""

    ok: bool
    disparity_px: float
    sigma_px: float
    depth_mm: float
    depth_sigma_mm: float
    xyz_cam_mm: tuple[float, float, float]
    quality: float  # ZNCC of the refined match (reference mode: fraction of valid pixels)
    epipolar_px: float = 0.0  # residual shift across the epipolar line
    reason: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "ok": self.ok, "disparity_px": round(self.disparity_px, 4), "sigma_px": round(self.sigma_px, 4),
            "depth_mm": round(self.depth_mm, 3), "depth_sigma_mm": round(self.depth_sigma_mm, 3),
            "quality": round(self.quality, 4), "epipolar_px": round(self.epipolar_px, 4),
            "reason": self.reason,
        }


# ---------------------------------------------------------------- rectification


@dataclass(frozen=True)
class Rectification:
    """Rotations that make the baseline the x axis of both views, and the rectified intrinsics."""

    r_a: FloatArray  # rectified <- camera A
    r_b: FloatArray  # rectified <- camera B
    f_px: float
    cx: float
    cy: float
    baseline_mm: float

    def to_rect(self, camera: CameraModel, px: FloatArray, *, view: str = "a") -> FloatArray:
        """Distorted pixels of view a/b (N x 2) to rectified pixels (N x 2)."""
        n = camera.undistort_pixels(px)
        rays = np.column_stack([n, np.ones(len(n))]) @ (self.r_a if view == "a" else self.r_b).T
        return np.column_stack([self.f_px * rays[:, 0] / rays[:, 2] + self.cx,
                                self.f_px * rays[:, 1] / rays[:, 2] + self.cy])

    def maps(self, camera: CameraModel, xs: FloatArray, ys: FloatArray, *, view: str = "a") -> tuple[FloatArray, FloatArray]:
        """cv2.remap maps: rectified pixel grid (xs, ys broadcastable) -> distorted source pixels."""
        gx, gy = np.broadcast_arrays(np.asarray(xs, float), np.asarray(ys, float))
        rays = np.stack([(gx.ravel() - self.cx) / self.f_px, (gy.ravel() - self.cy) / self.f_px,
                         np.ones(gx.size)], axis=1)
        rays = rays @ (self.r_a if view == "a" else self.r_b)  # R^T ray, row-wise
        uv = camera.project(rays)
        return (uv[:, 0].reshape(gx.shape).astype(np.float32), uv[:, 1].reshape(gx.shape).astype(np.float32))

    def grid_maps(self, camera: CameraModel, x0: float, y0: float, w: int, h: int, *,
                  view: str = "a") -> tuple[FloatArray, FloatArray]:
        """:meth:`maps` for the regular grid ``x0 + j, y0 + i`` (h x w; x0, y0 may be fractional),
        by ``cv2.initUndistortRectifyMap`` with the principal point moved to the grid's origin:
        the same rays and the same distortion model as :meth:`maps`, about 100 x faster."""
        import cv2

        k = np.array([[self.f_px, 0.0, self.cx - x0], [0.0, self.f_px, self.cy - y0], [0.0, 0.0, 1.0]])
        dist = (list(camera.dist) + [0.0] * 5)[:5]
        mx, my = cv2.initUndistortRectifyMap(camera.K, np.asarray(dist, float), self.r_a if view == "a" else self.r_b,
                                             k, (int(w), int(h)), cv2.CV_32FC1)
        return mx, my

    def triangulate(self, x_rect_a: float, y_rect_a: float, disparity_px: float) -> FloatArray:
        """Camera-A point (mm) of a rectified pixel in A with disparity d."""
        z_r = self.f_px * self.baseline_mm / disparity_px
        p_r = np.array([(x_rect_a - self.cx) * z_r / self.f_px, (y_rect_a - self.cy) * z_r / self.f_px, z_r])
        return self.r_a.T @ p_r

    def disparity_for_depth(self, depth_mm: float) -> float:
        """Disparity of a point on the optical axis at ``depth_mm`` (for search ranges)."""
        return self.f_px * self.baseline_mm / depth_mm


def rectification(camera: CameraModel, displacement_cam_mm: Sequence[float],
                  rotation_ab: FloatArray | None = None) -> Rectification:
    """Bouguet-style rectifying rotations for a camera displaced by ``t`` (in A's frame)."""
    t = np.asarray(displacement_cam_mm, dtype=float).reshape(3)
    b = float(np.linalg.norm(t))
    if b < 1e-6:
        raise ValueError("the two views coincide: no baseline")
    e1 = t / b
    if e1[0] < 0:
        raise ValueError(f"the second view must move along the camera's +x, got t = {t.tolist()}")
    e2 = np.array([-e1[1], e1[0], 0.0])
    n2 = np.linalg.norm(e2)
    if n2 < 1e-9:
        raise ValueError("baseline along the optical axis cannot be rectified")
    e2 /= n2
    e3 = np.cross(e1, e2)
    r_rect = np.vstack([e1, e2, e3])
    r_ab = np.eye(3) if rotation_ab is None else np.asarray(rotation_ab, dtype=float)
    return Rectification(r_rect, r_rect @ r_ab, float(camera.fx), float(camera.cx), float(camera.cy), b)


def triangulate_midpoint(ray_a: FloatArray, ray_b: FloatArray, t: Sequence[float]) -> FloatArray:
    """Midpoint of the closest approach of ray A (from 0) and ray B (from t), camera-A frame."""
    a = np.asarray(ray_a, float)
    bvec = np.asarray(ray_b, float)
    tt = np.asarray(t, float)
    m = np.array([[a @ a, -a @ bvec], [a @ bvec, -bvec @ bvec]])
    rhs = np.array([a @ tt, bvec @ tt])
    s, u = np.linalg.solve(m, rhs)
    return (s * a + tt + u * bvec) / 2.0


def depth_from_disparity_mm(f_px: float, baseline_mm: float, disparity_px: float) -> float:
    """Z = f b / d for a pure x shift."""
    if disparity_px <= 0:
        raise ValueError("disparity must be positive")
    return f_px * baseline_mm / disparity_px


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return image.astype(np.float32)


def _remap(gray: np.ndarray, mx: np.ndarray, my: np.ndarray, *, nearest: bool = False) -> np.ndarray:
    import cv2

    return cv2.remap(gray, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def _object_mask(det: Detection, shape: tuple[int, int]) -> np.ndarray:
    """The detection's region as a uint8 mask (contour, else its box)."""
    import cv2

    m = np.zeros(shape, np.uint8)
    if det.contour_px is not None and len(det.contour_px) >= 3:
        cv2.fillPoly(m, [np.round(np.asarray(det.contour_px) * 16).astype(np.int32)], 255, shift=4)
    else:
        x0, y0, x1, y1 = (int(round(v)) for v in det.box_px)
        m[max(0, y0):y1 + 1, max(0, x0):x1 + 1] = 255
    return m


def _search_range(rect: Rectification, pair: StereoPair, margin_mm: float) -> tuple[float, float]:
    z_near = max(1.0, min(pair.layer_depths_mm) - pair.object_height_mm - margin_mm)
    z_far = max(pair.layer_depths_mm) + margin_mm
    return rect.disparity_for_depth(z_far), rect.disparity_for_depth(z_near)


def _rect_box(rect: Rectification, camera: CameraModel, det: Detection) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = det.box_px
    pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [(x0 + x1) / 2, y0], [(x0 + x1) / 2, y1],
                    [x0, (y0 + y1) / 2], [x1, (y0 + y1) / 2]])
    r = rect.to_rect(camera, pts)
    return float(r[:, 0].min()), float(r[:, 1].min()), float(r[:, 0].max()), float(r[:, 1].max())


def _finish(rect: Rectification, pair: StereoPair, det: Detection, d: float, sigma_px: float,
            quality: float, epi: float, ok: bool, reason: str, baseline_sigma_mm: float,
            extras: dict[str, Any], at_rect_px: tuple[float, float] | None = None,
            centroid_ray: np.ndarray | None = None) -> DisparityResult:
    """Triangulate at ``at_rect_px`` (where the disparity was measured; default the centroid).

    Where it was measured matters when the baseline has a z component: the rectified views are
    then turned, the top face is tilted in them and its disparity varies across the patch; the
    depth along camera A's axis is the same over a fronto-parallel top face, so triangulating at
    the point the estimate belongs to gives the face's depth.
    """
    if d <= 0 or not math.isfinite(d):
        return DisparityResult(False, d, sigma_px, float("nan"), float("inf"), (math.nan,) * 3, quality,
                               epi, reason or "non-positive disparity", extras)
    if at_rect_px is None:
        c = rect.to_rect(pair.camera, np.array([det.centroid_px]))[0]
        at_rect_px = (float(c[0]), float(c[1]))
    p = rect.triangulate(at_rect_px[0], at_rect_px[1], d)
    z = float(p[2])
    sig_z = math.hypot(z * z / (rect.f_px * rect.baseline_mm) * sigma_px, z * baseline_sigma_mm / rect.baseline_mm)
    ray = pair.camera.undistort_pixels(np.array([det.centroid_px]))[0] if centroid_ray is None else centroid_ray
    return DisparityResult(ok, float(d), float(sigma_px), z, sig_z, (float(ray[0] * z), float(ray[1] * z), z),
                           float(quality), float(epi), reason, extras)


# ---------------------------------------------------------------- production: per-object matching


@dataclass
class CoarseMatch:
    """:func:`coarse_match`: one object's rectified template (image A) and the template
    matching's peak along the epipolar line in image B, before the LK refinement."""

    templ: np.ndarray  # the rectified patch of image A (float32), origin (tx0, ty0)
    mxa: np.ndarray  # its remap grid into image A
    mya: np.ndarray
    tx0: int
    ty0: int
    shift: np.ndarray  # B_rect(x + shift) = A_rect(x), sub-pixel from the score's parabola
    peak: float  # the normalised correlation at the peak, and the best one 3 px or more away
    second: float
    coarse_px: float  # the disparity the coarse stage found
    d_min: float  # the table's disparity range
    d_max: float
    # what the LK refinement needs that depends on no weights, computed here (on the worker, in
    # the layer stage): the template's gradients and the first warp of image B, at ``shift``
    grad: tuple[np.ndarray, np.ndarray]  # (d/dx, d/dy), float64
    warp: tuple[np.ndarray, np.ndarray, np.ndarray]  # (map x, map y, B warped at shift, float64)
    centroid_ray: np.ndarray  # the detection's centroid, undistorted (normalised x, y)


def coarse_match(pair: StereoPair, det: Detection, options: MatchOptions | None = None, *,
                 rect: Rectification | None = None,
                 grays: tuple[np.ndarray, np.ndarray] | None = None) -> CoarseMatch:
    """The first stage of :func:`match_object`: template matching along the epipolar line.

    It needs only the detection's box (no weights): OpenCV work on two small patches that
    releases the GIL, so the layer stage runs it for every target on a worker thread while the
    size fits run (the results are the same as in one call)."""
    import cv2

    o = options or MatchOptions()
    cam = pair.camera
    rect = rect or rectification(cam, pair.displacement_cam_mm, pair.rotation_ab)
    ga, gb = grays or (_gray(pair.image_a), _gray(pair.image_b))
    d_min, d_max = _search_range(rect, pair, o.depth_margin_mm)
    bx0, by0, bx1, by1 = _rect_box(rect, cam, det)
    m = o.margin_px
    tx0, ty0 = math.floor(bx0) - m, math.floor(by0) - m
    tw, th = math.ceil(bx1) + m - tx0 + 1, math.ceil(by1) + m - ty0 + 1
    mxa, mya = rect.grid_maps(cam, tx0, ty0, tw, th, view="a")
    templ = _remap(ga, mxa, mya)
    # template matching over the strip of image B where the object can be
    dlo, dhi = math.floor(d_min) - 1, math.ceil(d_max) + 1
    vs = o.vertical_slack_px
    sx0, sy0 = tx0 - dhi, ty0 - vs
    sw, sh = tw + (dhi - dlo), th + 2 * vs
    mxb, myb = rect.grid_maps(cam, sx0, sy0, sw, sh, view="b")
    strip = _remap(gb, mxb, myb)
    score = cv2.matchTemplate(strip, templ, cv2.TM_CCOEFF_NORMED)
    _, peak, _, (px, py) = cv2.minMaxLoc(score)
    fx = _parabola(score[py, px - 1] if px > 0 else None, score[py, px],
                   score[py, px + 1] if px + 1 < score.shape[1] else None)
    fy = _parabola(score[py - 1, px] if py > 0 else None, score[py, px],
                   score[py + 1, px] if py + 1 < score.shape[0] else None)
    # shift s such that B_rect(x + s) = A_rect(x): s = (strip offset + peak) - template offset
    shift = np.array([sx0 + px + fx - tx0, sy0 + py + fy - ty0], dtype=float)
    second = _second_peak(score, px, py, exclude=3)
    gx, gy = _gradient(templ.astype(np.float64))
    mxw, myw = rect.grid_maps(cam, tx0 + shift[0], ty0 + shift[1], tw, th, view="b")
    return CoarseMatch(templ, mxa, mya, tx0, ty0, shift, float(peak), float(second),
                       float(-(sx0 + px + fx - tx0)), d_min, d_max, (gx, gy),
                       (mxw, myw, _remap(gb, mxw, myw).astype(np.float64)),
                       cam.undistort_pixels(np.array([det.centroid_px]))[0])


def match_object(pair: StereoPair, det: Detection, options: MatchOptions | None = None, *,
                 weight_mask: np.ndarray | None = None,
                 weight_roi: tuple[np.ndarray, int, int] | None = None,
                 rect: Rectification | None = None,
                 grays: tuple[np.ndarray, np.ndarray] | None = None,
                 coarse: CoarseMatch | None = None) -> DisparityResult:
    """One object's sub-pixel disparity: template match along the epipolar line, then LK.

    ``weight_mask`` (image A, H x W, nonzero = use) restricts the photometric fit to the parts
    of the patch that are at the object's depth (e.g. the top face from
    :func:`perception.size_depth.size_depth`); by default the detection's region, grown by
    ``mask_dilate_px``. ``weight_roi`` = (mask, x0, y0) gives the same as an ROI of image A.
    ``coarse``: :func:`coarse_match` of the same pair and detection, done earlier.
    """
    import cv2

    o = options or MatchOptions()
    rect = rect or rectification(pair.camera, pair.displacement_cam_mm, pair.rotation_ab)
    ga, gb = grays or (_gray(pair.image_a), _gray(pair.image_b))
    c = coarse or coarse_match(pair, det, o, rect=rect, grays=(ga, gb))
    mxa, mya = c.mxa, c.mya
    # weights: the object's pixels (grown a little so the outline's gradients count)
    if weight_roi is not None:  # an ROI mask: sample it with the maps moved to its origin
        wm, (wx0, wy0) = weight_roi[0], weight_roi[1:]
    else:
        wm, wx0, wy0 = (weight_mask if weight_mask is not None else _object_mask(det, ga.shape)), 0, 0
    if o.mask_dilate_px > 0:
        k = 2 * o.mask_dilate_px + 1
        wm = cv2.dilate(wm.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    wmf = wm.astype(np.float32)
    if wx0 or wy0:
        mxa, mya = mxa - np.float32(wx0), mya - np.float32(wy0)
    weights = (cv2.remap(wmf, mxa, mya, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
               ).astype(np.float32)
    if weights.sum() < 20:
        return _finish(rect, pair, det, float("nan"), float("inf"), 0.0, 0.0, False, "empty patch",
                       o.baseline_sigma_mm, {})
    # fine: inverse-compositional LK on the weighted, zero-mean patch
    s, sigma_px, zncc, iters, at = _lk_refine(gb, pair.camera, rect, c, weights, o)
    d = -float(s[0])
    ok = True
    reason = ""
    if at is None:
        ok, reason = False, "the object is not wholly inside the second view"
    elif zncc < o.min_quality:
        ok, reason = False, f"weak match (ZNCC {zncc:.2f} < {o.min_quality})"
    elif abs(s[1]) > o.max_epipolar_px:
        ok, reason = False, f"off the epipolar line by {s[1]:.2f} px (check the shift / hand-eye)"
    elif not (c.d_min - 2 <= d <= c.d_max + 2):
        ok, reason = False, f"disparity {d:.2f} px outside the table's range"
    sigma = math.hypot(sigma_px, o.sigma_floor_px)
    extras = {"ncc_peak": c.peak, "ncc_second": c.second, "lk_iterations": iters, "coarse_px": c.coarse_px}
    return _finish(rect, pair, det, d, sigma, zncc, float(s[1]), ok, reason, o.baseline_sigma_mm, extras, at,
                   c.centroid_ray)


def _gradient(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) of a 2-D array (at least 2 x 2), the values of ``np.gradient`` (central
    differences inside, one-sided at the edges) without its generic per-axis bookkeeping."""
    gx, gy = np.empty_like(f), np.empty_like(f)
    gx[:, 1:-1] = (f[:, 2:] - f[:, :-2]) / 2.0
    gx[:, 0], gx[:, -1] = f[:, 1] - f[:, 0], f[:, -1] - f[:, -2]
    gy[1:-1] = (f[2:] - f[:-2]) / 2.0
    gy[0], gy[-1] = f[1] - f[0], f[-1] - f[-2]
    return gx, gy


def _parabola(lo: float | None, mid: float, hi: float | None) -> float:
    """Sub-sample offset of an extremum from three samples (0 at a border)."""
    if lo is None or hi is None:
        return 0.0
    den = lo - 2.0 * mid + hi
    if abs(den) < 1e-12:
        return 0.0
    return float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))


def _second_peak(score: np.ndarray, px: int, py: int, *, exclude: int) -> float:
    s = score.copy()
    s[max(0, py - exclude):py + exclude + 1, max(0, px - exclude):px + exclude + 1] = -1.0
    return float(s.max()) if s.size else -1.0


def _lk_refine(gb: np.ndarray, cam: CameraModel, rect: Rectification, c: CoarseMatch,
               weights: np.ndarray, o: MatchOptions) -> tuple[np.ndarray, float, float, int, tuple[float, float] | None]:
    """Translation-only inverse-compositional Gauss-Newton from the coarse match ``c``.

    Returns (s, sigma_x, zncc, iterations, the rectified point the x shift belongs to: the
    centroid of the weighted x-gradient energy).
    """
    templ, tx0, ty0, s0 = c.templ, c.tx0, c.ty0, c.shift
    th, tw = templ.shape
    gx, gy = c.grad
    w = weights.astype(np.float64)
    sw = w.sum()
    # zero-mean (weighted) template gradients: the mean is removed from both sides each step
    jx, jy = gx, gy
    # sums of products as ufunc reductions, not BLAS dot products: OpenBLAS threads a 10 k-element
    # dot, and on two shared cores its spin-waiting made this loop 30 x slower
    wjx, wjy = w * jx, w * jy
    hxx, hxy, hyy = float(np.sum(wjx * jx)), float(np.sum(wjx * jy)), float(np.sum(wjy * jy))
    h = np.array([[hxx, hxy], [hxy, hyy]])
    # condition number of the symmetric 2 x 2 Hessian from its eigenvalues (np.linalg.cond runs an SVD)
    mid, rad = 0.5 * (hxx + hyy), math.hypot(0.5 * (hxx - hyy), hxy)
    if mid - rad <= 0.0 or (mid + rad) / (mid - rad) > 1e8:
        return s0, float("inf"), 0.0, 0, None
    det_h = hxx * hyy - hxy * hxy
    h_inv = np.array([[hyy, -hxy], [-hxy, hxx]]) / det_h
    t = templ.astype(np.float64)
    t0 = t - np.sum(w * t) / sw
    # J^T W e with e = (b - mean_b) - t0 = J^T W b - mean_b J^T W 1 - J^T W t0: only the first
    # term changes per iteration
    sjx, sjy = float(wjx.sum()), float(wjy.sum())
    jt0 = np.array([np.sum(wjx * t0), np.sum(wjy * t0)])
    xs = np.arange(tx0, tx0 + tw, dtype=float)[None, :]
    ys = np.arange(ty0, ty0 + th, dtype=float)[:, None]
    s = s0.astype(float).copy()
    iters = 0
    converged = False
    mx = my = bw = np.zeros(0)
    for iters in range(1, o.lk_iterations + 1):  # noqa: B007 - the count is reported
        if iters == 1:  # at s0: done with the coarse match
            mx, my, bw = c.warp
        else:
            mx, my = rect.grid_maps(cam, tx0 + s[0], ty0 + s[1], tw, th, view="b")
            bw = _remap(gb, mx, my).astype(np.float64)
        mb = np.sum(w * bw) / sw
        jte = np.array([np.sum(wjx * bw) - mb * sjx, np.sum(wjy * bw) - mb * sjy]) - jt0
        delta = h_inv @ jte
        s -= delta
        if math.hypot(float(delta[0]), float(delta[1])) < o.lk_tolerance_px:
            converged = True
            break
    if not converged:  # the residual statistics at the final shift; after convergence the last
        # warp (less than lk_tolerance_px from it) serves, one resampling fewer per target
        mx, my = rect.grid_maps(cam, tx0 + s[0], ty0 + s[1], tw, th, view="b")
        bw = _remap(gb, mx, my).astype(np.float64)
    outside = (w > 0) & ((mx < 0) | (my < 0) | (mx > gb.shape[1] - 1) | (my > gb.shape[0] - 1))
    if outside.any():  # part of the object is not in the second view: no trustworthy match
        return s, float("inf"), 0.0, iters, None
    b0 = bw - np.sum(w * bw) / sw
    e = b0 - t0
    dof = max(1.0, sw - 3.0)
    var = float(np.sum(w * e * e) / dof)
    cov = var * h_inv
    den = math.sqrt(float(np.sum(w * b0 * b0) * np.sum(w * t0 * t0))) or 1.0
    zncc = float(np.sum(w * b0 * t0) / den)
    ex = w * jx * jx
    at = (float(np.sum(ex * xs) / h[0, 0]), float(np.sum(ex * ys) / h[0, 0]))
    return s, math.sqrt(max(0.0, float(cov[0, 0]))), zncc, iters, at


# ---------------------------------------------------------------- reference: the paper's block matching


@dataclass
class BlockMatchResult:
    """Dense maps of the paper's block matching on a rectified pair (or region)."""

    d_lr: np.ndarray  # eq. 3, >= 0: left pixel x matches right pixel x - d
    d_rl: np.ndarray  # eq. 5, <= 0: right pixel x matches left pixel x - d
    mme: np.ndarray  # eq. 6 at the left pixel
    valid: np.ndarray  # left-right consistent and inside both images
    d_min: int


def block_match(left: np.ndarray, right: np.ndarray, *, d_min: int = 0, d_max: int = 48,
                block_px: int = 9, subpixel: bool = False, consistency_px: float = 1.0) -> BlockMatchResult:
    """The paper's dense block matching with the normalised SAD of eq. 4.

    eps^d(x, y) = sum_W |f_l(x, y) - f_r(x - d, y)| / sum_W (f_l(x, y) + f_r(x - d, y)).
    Eq. 3 minimises it over d in [d_min, d_max] for every left pixel; eq. 5 searches the other
    way (right pixel x against left pixel x + |d|, d in [-d_max, -d_min]). Eq. 6 as printed mixes
    the two directions; it is read here as the left->right error evaluated at the disparity the
    right->left search found at the matching pixel, so MME = min error when the two directions
    agree. Vectorised: one box filter per disparity (a cost volume), so it is exact and slow-ish.
    """
    import cv2

    lf = left.astype(np.float32)
    rf = right.astype(np.float32)
    h, w = lf.shape
    nd = d_max - d_min + 1
    big = np.float32(1e9)
    cost_lr = np.full((nd, h, w), big, np.float32)
    cost_rl = np.full((nd, h, w), big, np.float32)
    ksz = (block_px, block_px)
    for i, d in enumerate(range(d_min, d_max + 1)):
        if d >= w:
            break
        # left x against right x - d (valid for x >= d)
        lseg, rseg = lf[:, d:], rf[:, : w - d]
        num = cv2.boxFilter(np.abs(lseg - rseg), -1, ksz, normalize=False, borderType=cv2.BORDER_REFLECT)
        den = cv2.boxFilter(lseg + rseg, -1, ksz, normalize=False, borderType=cv2.BORDER_REFLECT)
        eps = num / np.maximum(den, 1e-6)
        cost_lr[i, :, d:] = eps
        cost_rl[i, :, : w - d] = eps  # the same pair of windows, indexed at the right pixel
    idx_lr = np.argmin(cost_lr, axis=0)
    idx_rl = np.argmin(cost_rl, axis=0)
    d_lr = (idx_lr + d_min).astype(np.float32)
    d_rl = -(idx_rl + d_min).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    xr = np.clip(xx - d_lr.astype(int), 0, w - 1)
    back = -d_rl[yy, xr]  # the disparity the right->left search found at the matching pixel
    valid = (np.abs(back - d_lr) <= consistency_px) & (xx - d_lr >= 0)
    valid &= cost_lr[idx_lr, yy, xx] < big
    bi = np.clip(back.astype(int) - d_min, 0, nd - 1)
    mme = cost_lr[bi, yy, xx]
    if subpixel:
        lo = cost_lr[np.clip(idx_lr - 1, 0, nd - 1), yy, xx]
        mid = cost_lr[idx_lr, yy, xx]
        hi = cost_lr[np.clip(idx_lr + 1, 0, nd - 1), yy, xx]
        den = lo - 2 * mid + hi
        inner = (idx_lr > 0) & (idx_lr < nd - 1) & (den > 1e-9) & (lo < big) & (hi < big)
        off = np.where(inner, 0.5 * (lo - hi) / np.where(inner, den, 1.0), 0.0)
        d_lr = d_lr + np.clip(off, -0.5, 0.5).astype(np.float32)
    return BlockMatchResult(d_lr, d_rl, mme, valid, d_min)


class BlockOptions(BaseModel):
    """Options of the paper's dense block matching, per object."""

    model_config = ConfigDict(extra="forbid")

    block_px: int = Field(9, ge=3, le=31)
    subpixel: bool = False  # the paper's disparities are whole pixels
    margin_px: int = Field(8, ge=0, le=40)
    depth_margin_mm: float = Field(40.0, ge=0.0)
    min_valid_fraction: float = Field(0.2, ge=0.0, le=1.0)
    baseline_sigma_mm: float = Field(0.1, ge=0.0)
    scope: Literal["object", "frame"] = Field(
        "object", description="object: block matching over each object's box; frame: the paper's "
        "dense disparity map of the whole frame, then per-object clustering (the faithful reference)")


@dataclass
class FrameDisparity:
    """The paper's dense disparity map of a whole rectified frame (eq. 3-6), for clustering."""

    result: BlockMatchResult
    x0: int  # rectified coordinates of the maps' [0, 0]
    y0: int
    d_min: int
    d_max: int


def _block_setup(pair: StereoPair, options: BlockOptions | None, rect: Rectification | None,
                 grays: tuple[np.ndarray, np.ndarray] | None
                 ) -> tuple[BlockOptions, Rectification, np.ndarray, np.ndarray, int, int]:
    """What both block-matching scopes start from: options, rectification, the grey views and
    the whole-pixel disparity range the table allows (one pixel of slack each way)."""
    o = options or BlockOptions()
    rect = rect or rectification(pair.camera, pair.displacement_cam_mm, pair.rotation_ab)
    ga, gb = grays or (_gray(pair.image_a), _gray(pair.image_b))
    d_lo, d_hi = _search_range(rect, pair, o.depth_margin_mm)
    return o, rect, ga, gb, max(0, math.floor(d_lo) - 1), math.ceil(d_hi) + 1


def dense_frame_disparity(pair: StereoPair, options: BlockOptions | None = None, *,
                          rect: Rectification | None = None,
                          grays: tuple[np.ndarray, np.ndarray] | None = None) -> FrameDisparity:
    """Block matching over the whole frame (the paper's way: one disparity map per pair)."""
    o, rect, ga, gb, d_min, d_max = _block_setup(pair, options, rect, grays)
    cam = pair.camera
    h, w = ga.shape
    x0, y0 = -d_max - o.block_px, -o.block_px  # room on the left for the largest disparity
    ww, hh = w - x0 + o.block_px, h - y0 + o.block_px
    la = _remap(ga, *rect.grid_maps(cam, x0, y0, ww, hh, view="a"))
    rb = _remap(gb, *rect.grid_maps(cam, x0, y0, ww, hh, view="b"))
    bm = block_match(la, rb, d_min=d_min, d_max=d_max, block_px=o.block_px, subpixel=o.subpixel)
    return FrameDisparity(bm, x0, y0, d_min, d_max)


def object_from_frame(pair: StereoPair, det: Detection, frame: FrameDisparity, options: BlockOptions | None = None, *,
                      rect: Rectification | None = None) -> DisparityResult:
    """Algorithm 1's disparity clustering on a frame's disparity map: the median of the valid
    disparities inside the object's (rectified) region."""
    import cv2

    o = options or BlockOptions()
    cam = pair.camera
    rect = rect or rectification(cam, pair.displacement_cam_mm, pair.rotation_ab)
    hh, ww = frame.result.d_lr.shape
    mx, my = rect.grid_maps(cam, frame.x0, frame.y0, ww, hh, view="a")
    region = _object_mask(det, (cam.height_px, cam.width_px)).astype(np.float32)
    mask = cv2.remap(region, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return _cluster(rect, pair, det, frame.result, mask, o)


def _cluster(rect: Rectification, pair: StereoPair, det: Detection, bm: BlockMatchResult, mask: np.ndarray,
             o: BlockOptions) -> DisparityResult:
    vals = bm.d_lr[mask & bm.valid]
    frac = float(vals.size) / max(1, int(mask.sum()))
    if vals.size < 5:
        return _finish(rect, pair, det, float("nan"), float("inf"), frac, 0.0, False,
                       "no consistent disparities", o.baseline_sigma_mm, {})
    d = float(np.median(vals))
    mad = float(np.median(np.abs(vals - d))) * 1.4826
    n_eff = max(1.0, vals.size / float(o.block_px**2))  # neighbouring windows overlap
    sigma = max(mad, 0.29 if not o.subpixel else 0.05) / math.sqrt(n_eff)  # 0.29 = whole-pixel quantisation
    ok = frac >= o.min_valid_fraction
    return _finish(rect, pair, det, d, sigma, frac, 0.0, ok, "" if ok else "few consistent disparities",
                   o.baseline_sigma_mm, {"n_valid": int(vals.size), "mme_median": float(np.median(bm.mme[mask & bm.valid]))})


def dense_object_disparity(pair: StereoPair, det: Detection, options: BlockOptions | None = None, *,
                           rect: Rectification | None = None,
                           grays: tuple[np.ndarray, np.ndarray] | None = None) -> DisparityResult:
    """Algorithm 1's "disparity clustering" for one object: dense block matching over its region,
    then the median of the valid, consistent disparities inside the object's mask."""
    o, rect, ga, gb, d_min, d_max = _block_setup(pair, options, rect, grays)
    cam = pair.camera
    bx0, by0, bx1, by1 = _rect_box(rect, cam, det)
    m = o.margin_px + o.block_px
    x0, y0 = math.floor(bx0) - m - d_max, math.floor(by0) - m
    x1, y1 = math.ceil(bx1) + m, math.ceil(by1) + m
    xs = np.arange(x0, x1 + 1, dtype=float)[None, :]
    ys = np.arange(y0, y1 + 1, dtype=float)[:, None]
    la = _remap(ga, *rect.grid_maps(cam, x0, y0, xs.shape[1], ys.shape[0], view="a"))
    rb = _remap(gb, *rect.grid_maps(cam, x0, y0, xs.shape[1], ys.shape[0], view="b"))
    bm = block_match(la, rb, d_min=d_min, d_max=d_max, block_px=o.block_px, subpixel=o.subpixel)
    mask = _remap(_object_mask(det, ga.shape).astype(np.float32), *rect.grid_maps(cam, x0, y0, xs.shape[1], ys.shape[0], view="a"),
                  nearest=True) > 0
    return _cluster(rect, pair, det, bm, mask, o)
