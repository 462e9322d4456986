"""The camera renderer: the stepped table and the objects, as the C920 would see them.

Method (why it is exact where the ground truth needs it):
- Every pixel has a precomputed ray: the undistorted normalised coordinates of its centre
  (OpenCV's model inverted once per camera). A planar face is then a 3x3 map from that ray to the
  face's own (u, v) coordinates and its depth, so membership, depth and texture coordinates are
  exact per pixel centre, with the distortion included and no polygon approximation.
- Visibility is a depth buffer (nearest surface wins), which handles step walls hiding objects and
  objects in front of walls without a fragile painter's order.
- The table (cell tops, step walls, floor) is supersampled (``background_supersample``) and
  cached per camera pose; objects are drawn per frame with analytic edge coverage (signed distance
  to the face's edge in pixels), i.e. anti-aliased, and their ``id_map`` is point-sampled at pixel
  centres, so a mask's centroid is unbiased (it matches ``CameraModel.project`` of the face).
- Then lighting (gain, gradient, colour temperature), optional motion blur, sensor noise, and the
  MJPG (JPEG) round trip, all drawn from the caller's ``rng``: the same seed gives the same image.

``python -m drivers.sim.render`` prints the median render time.
"""

from __future__ import annotations

import functools
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivers.sim.world import KIND_COVER, SimBoard, SimObject, Wall, World
from perception.geometry import CameraModel, apply, invert

if TYPE_CHECKING:
    from drivers.sim.config import LightingRanges, SimCellConfig
    from drivers.sim.world import ObjectTruth

# Base-frame normals of the background's face classes (shading is looked up per class).
_CLASS_NORMALS = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
_DEPTH_EPS_MM = 0.5
# corner indices (SimObject.corners_3d order) of the top and the +x, -x, +y, -y sides
_BOX_FACE_CORNERS = ((0, 1, 2, 3), (1, 2, 5, 6), (0, 3, 4, 7), (2, 3, 6, 7), (0, 1, 4, 5))  # coplanar faces (touching equal-height objects) blend at their edges
_TEXEL_MM = 0.25

# Albedos, BGR, 0..255. The table is matte dark blue-grey, one shade per layer, so that the
# light objects separate from it by plain thresholding.
_LAYER_BGR = [(74, 64, 56), (66, 58, 52), (78, 66, 54), (62, 56, 50), (70, 60, 50),
              (64, 62, 58), (72, 62, 52), (60, 54, 48), (76, 68, 60)]
_FLOOR_BGR = (34, 34, 36)
_COVER_BGR = (196, 198, 200)
_WOOD_BGR = (96, 152, 200)
_HOLE_BGR = (30, 30, 33)
_BOARD_EDGE_BGR = (150, 150, 150)  # the plate's cut edges


@dataclass(frozen=True)
class Lighting:
    """One frame's illumination and sensor settings."""

    gain: float = 1.0
    gradient_x: float = 0.0  # relative brightness change from the left to the right edge
    gradient_y: float = 0.0  # ... from the top to the bottom edge
    color_temp: float = 0.0  # > 0 warmer (R up, B down), fraction
    light_dir: tuple[float, float, float] = (0.25, -0.2, 0.947)  # base frame, towards the light
    ambient: float = 0.45
    noise_sigma_dn: float = 2.5
    jpeg_quality: int | None = 90  # None = no JPEG round trip

    def shade(self, normal: np.ndarray) -> float:
        """Lambertian shade factor of a surface with this base-frame normal."""
        ld = np.asarray(self.light_dir, dtype=float)
        ld = ld / max(float(np.linalg.norm(ld)), 1e-12)
        return self.ambient + (1.0 - self.ambient) * max(0.0, float(np.dot(normal, ld)))


@dataclass(frozen=True)
class MotionBlur:
    """A linear motion-blur kernel (vibration during exposure)."""

    length_px: float
    angle_deg: float


def random_lighting(rng: np.random.Generator, ranges: LightingRanges) -> Lighting:
    """Lighting drawn uniformly from ``ranges``."""
    tilt = math.radians(rng.uniform(0.0, ranges.light_tilt_max_deg))
    az = rng.uniform(0.0, 2.0 * math.pi)
    ld = (math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt))
    jpeg = None
    if rng.random() < ranges.jpeg_probability:
        jpeg = int(rng.integers(ranges.jpeg_quality_min, ranges.jpeg_quality_max + 1))
    return Lighting(
        gain=float(rng.uniform(ranges.gain_min, ranges.gain_max)),
        gradient_x=float(rng.uniform(-ranges.gradient_max, ranges.gradient_max)),
        gradient_y=float(rng.uniform(-ranges.gradient_max, ranges.gradient_max)),
        color_temp=float(rng.uniform(-ranges.color_temp_max, ranges.color_temp_max)),
        light_dir=ld,
        ambient=float(rng.uniform(ranges.ambient_min, ranges.ambient_max)),
        noise_sigma_dn=float(rng.uniform(ranges.noise_sigma_min_dn, ranges.noise_sigma_max_dn)),
        jpeg_quality=jpeg,
    )


def jitter_lighting(base: Lighting, rng: np.random.Generator, gain_jitter: float) -> Lighting:
    """The same scene lighting with a small frame-to-frame gain change."""
    g = base.gain * (1.0 + float(rng.uniform(-gain_jitter, gain_jitter)))
    return Lighting(g, base.gradient_x, base.gradient_y, base.color_temp, base.light_dir,
                    base.ambient, base.noise_sigma_dn, base.jpeg_quality)


def random_blur(rng: np.random.Generator, max_px: float = 15.0) -> MotionBlur:
    """Motion blur of random direction and length in ``[0, max_px]``."""
    return MotionBlur(float(rng.uniform(0.0, max_px)), float(rng.uniform(0.0, 180.0)))


@dataclass
class RenderResult:
    """A rendered frame and its per-pixel truth."""

    image: np.ndarray  # H x W x 3 uint8 BGR
    id_map: np.ndarray  # H x W int32: object id at each pixel centre, -1 = table/floor
    depth_mm: np.ndarray  # H x W float32: camera z of the visible surface at each pixel centre
    t_base_cam: np.ndarray
    lighting: Lighting | None = None
    blur: MotionBlur | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    def mask(self, object_id: int) -> np.ndarray:
        """Boolean pixel mask of one object."""
        return self.id_map == object_id

    def visible_ids(self) -> list[int]:
        """Ids with at least one pixel."""
        ids = np.unique(self.id_map)
        return [int(i) for i in ids if i >= 0]


# --- per-camera ray maps -----------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def ray_map(camera: CameraModel, scale: int = 1) -> np.ndarray:
    """(H*scale) x (W*scale) x 2 float32: undistorted normalised coordinates of each (sub)pixel
    centre. Subpixel k of a pixel row lies at ``(k + 0.5) / scale - 0.5`` in pixel coordinates."""
    import cv2

    w, h = camera.width_px * scale, camera.height_px * scale
    us = (np.arange(w) + 0.5) / scale - 0.5
    vs = (np.arange(h) + 0.5) / scale - 0.5
    gu, gv = np.meshgrid(us, vs)
    px = np.stack([gu.ravel(), gv.ravel()], axis=1)
    if any(camera.dist):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            out = cv2.undistortPointsIter(px.reshape(-1, 1, 2), camera.K, camera.D, None, None, crit)
        else:  # OpenCV 5 folded the iterative variant into undistortPoints(criteria=...)
            out = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.K, camera.D, criteria=crit)
        xy = np.asarray(out, dtype=np.float64).reshape(-1, 2)
        # one Newton polish in float64 so the rays re-project to the pixel centres exactly
        for _ in range(2):
            d = camera.distort_normalized(xy)
            err = np.stack([camera.fx * d[:, 0] + camera.cx - px[:, 0],
                            camera.fy * d[:, 1] + camera.cy - px[:, 1]], axis=1)
            xy = xy - err / np.array([camera.fx, camera.fy]) / _radial_scale(camera, xy)[:, None]
    else:
        xy = np.stack([(px[:, 0] - camera.cx) / camera.fx, (px[:, 1] - camera.cy) / camera.fy], 1)
    return np.ascontiguousarray(xy.reshape(h, w, 2).astype(np.float32))


def _radial_scale(camera: CameraModel, xy: np.ndarray) -> np.ndarray:
    k1, k2, _p1, _p2, k3 = (list(camera.dist) + [0.0] * 5)[:5]
    r2 = (xy ** 2).sum(axis=1)
    return 1.0 + 3 * k1 * r2 + 5 * k2 * r2 * r2 + 7 * k3 * r2 ** 3


# --- faces -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Face:
    """A planar rectangle ``origin + u*u_axis + v*v_axis``, u in [0, lu], v in [0, lv]; its
    outward normal is ``u_axis x v_axis``."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    lu: float
    lv: float
    normal: np.ndarray

    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u_axis * self.lu, self.v_axis * self.lv
        return np.array([o, o + u, o + u + v, o + v])


def _face(o: np.ndarray | tuple, u: np.ndarray, v: np.ndarray, lu: float, lv: float) -> _Face:
    a, b = u, v
    n = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    return _Face(np.asarray(o, float), np.asarray(u, float), np.asarray(v, float), lu, lv, n)


_EX, _EY, _EZ = np.eye(3)


def _wall_face(w: Wall) -> _Face:
    nx, ny = w.normal_xy
    h = w.z_top_mm - w.z_bottom_mm
    if ny == 0.0:  # along y at x = const
        o = (w.x0_mm, w.y0_mm, w.z_bottom_mm)
        ly = w.y1_mm - w.y0_mm
        return _face(o, _EY, _EZ, ly, h) if nx > 0 else _face(o, _EZ, _EY, h, ly)
    o = (w.x0_mm, w.y0_mm, w.z_bottom_mm)
    lx = w.x1_mm - w.x0_mm
    return _face(o, _EZ, _EX, h, lx) if ny > 0 else _face(o, _EX, _EZ, lx, h)


def object_faces(o: SimObject) -> tuple[_Face, list[_Face]]:
    """The top face (u along the long side) and the four sides of an object."""
    r = math.radians(o.yaw_deg)
    ex = np.array([math.cos(r), math.sin(r), 0.0])
    ey = np.array([-math.sin(r), math.cos(r), 0.0])
    c = o.top_center()
    hl, hw, h = o.length_mm / 2.0, o.width_mm / 2.0, o.height_mm
    top = _face(c - hl * ex - hw * ey, ex, ey, o.length_mm, o.width_mm)
    b = c - h * _EZ
    sides = [
        _face(b + hl * ex - hw * ey, ey, _EZ, o.width_mm, h),   # +x
        _face(b - hl * ex - hw * ey, _EZ, ey, h, o.width_mm),   # -x
        _face(b - hl * ex + hw * ey, _EZ, ex, h, o.length_mm),  # +y
        _face(b - hl * ex - hw * ey, ex, _EZ, o.length_mm, h),  # -y
    ]
    return top, sides


def _face_matrix(face: _Face, r_bc: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float]:
    """The map normalised ray (x, y, 1) -> (A, B, W), u = A/W, v = B/W, depth = kk/W; and kk
    (> 0 iff the face looks at the camera)."""
    n = face.normal
    q = face.origin - c
    kk = -float(n @ q)
    a, b, nc = r_bc.T @ face.u_axis, r_bc.T @ face.v_axis, r_bc.T @ n
    m = np.stack([kk * a + float(face.u_axis @ q) * nc, kk * b + float(face.v_axis @ q) * nc, -nc])
    return m, kk


# --- the renderer ------------------------------------------------------------------------------

#: Object textures a renderer keeps (LRU): two trays of the default world (up to 18 objects).
#: A world with more objects than this keeps all of its own (see ``Renderer._texture``).
TEXTURE_CACHE = 32

@dataclass
class _Background:
    albedo: np.ndarray  # H x W x 3 float32
    walls: np.ndarray  # H x W x 4 float32: coverage of the +x, -x, +y, -y wall classes
    depth: np.ndarray  # H x W float32


class Renderer:
    """Renders a :class:`World` through a :class:`CameraModel` at a camera pose."""

    def __init__(self, camera: CameraModel, *, supersample: int = 3, noise_seed: int = 0,
                 cache_size: int = 8, texture_cache: int = TEXTURE_CACHE) -> None:
        self.camera = camera
        self.supersample = int(supersample)
        self.noise_seed = int(noise_seed)
        self.cache_size = int(cache_size)
        self.texture_cache = max(1, int(texture_cache))
        self._bg: OrderedDict[bytes, _Background] = OrderedDict()
        self._tex: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._tex_floor = 0  # objects in the world being drawn: never evicted mid-frame
        self._noise: np.ndarray | None = None
        self._grad: tuple[np.ndarray, np.ndarray] | None = None
        self._table_tex: dict[tuple, tuple[np.ndarray, float, float]] = {}
        self._board_tex: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._f = 0.5 * (camera.fx + camera.fy)

    # public ------------------------------------------------------------------------------------
    def render(self, world: World, t_base_cam: np.ndarray, *, rng: np.random.Generator | None = None,
               lighting: Lighting | None = None, blur: MotionBlur | None = None,
               ids_only: bool = False) -> RenderResult:
        """One frame. ``rng=None`` gives a clean, noise-free image (geometry checks);
        ``lighting=None`` the nominal lighting; ``ids_only`` skips the colour work."""
        import cv2

        t0 = time.perf_counter()
        t_base_cam = np.asarray(t_base_cam, dtype=float)
        light = lighting or Lighting()
        cam = self.camera
        h, w = cam.height_px, cam.width_px
        bg = self._background(world, t_base_cam)
        t1 = time.perf_counter()
        r_bc, c = t_base_cam[:3, :3], t_base_cam[:3, 3]
        rays = ray_map(cam, 1)
        zbuf = bg.depth.copy()
        ids = np.full((h, w), -1, dtype=np.int32)
        img = None
        grad = None
        gains = (1.0 - light.color_temp, 1.0, 1.0 + light.color_temp)
        if not ids_only:
            import cv2

            shades = np.array([light.shade(n) for n in _CLASS_NORMALS], dtype=np.float32)
            gx, gy = self._gradients()
            # lighting gradient folded into the shading; per-channel gains applied once below
            grad = 1.0 + np.float32(light.gradient_x) * gx + np.float32(light.gradient_y) * gy
            # shade = top shade + sum over wall classes of coverage x (wall shade - top shade)
            dm = (shades[1:] - shades[0]).reshape(1, 4)
            sg = (cv2.transform(bg.walls, dm) + shades[0]) * grad
            img = cv2.multiply(bg.albedo, cv2.merge([sg, sg, sg]))
        t_cam_base = invert(t_base_cam)
        self._tex_floor = len(world.objects)
        order = sorted(world.objects, key=lambda o: -float(apply(t_cam_base, o.top_center())[2]))
        for o in order:
            self._draw_object(o, r_bc, c, rays, zbuf, ids, img, light, grad)
        t2 = time.perf_counter()
        if ids_only:
            return RenderResult(np.zeros((h, w, 3), np.uint8), ids, zbuf, t_base_cam, light, blur,
                                {"background": (t1 - t0) * 1e3, "objects": (t2 - t1) * 1e3})
        assert img is not None
        g = light.gain
        img = cv2.multiply(img, (g * gains[0], g * gains[1], g * gains[2], 0.0))
        if blur is not None and blur.length_px >= 1.0:
            img = cv2.filter2D(img, -1, _blur_kernel(blur), borderType=cv2.BORDER_REFLECT)
        if rng is not None and light.noise_sigma_dn > 0:
            pool = self._noise_pool()
            n = h * w * 3
            off = int(rng.integers(0, pool.size - n))
            noise = pool[off:off + n].reshape(h, w, 3)
            out = cv2.addWeighted(img, 1.0, noise, float(light.noise_sigma_dn), 0.0, dtype=cv2.CV_8U)
        else:
            out = cv2.addWeighted(img, 1.0, img, 0.0, 0.0, dtype=cv2.CV_8U)
        if light.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(light.jpeg_quality)])
            if ok:
                out = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # type: ignore[assignment]  # stubs allow None; our own JPEG buffer decodes
        t3 = time.perf_counter()
        return RenderResult(out, ids, zbuf, t_base_cam, light, blur,
                            {"background": (t1 - t0) * 1e3, "objects": (t2 - t1) * 1e3,
                             "post": (t3 - t2) * 1e3, "total": (t3 - t0) * 1e3})

    # objects -----------------------------------------------------------------------------------
    def _object_rois(self, o: SimObject, r_bc: np.ndarray, c: np.ndarray,
                     faces: list[_Face]) -> list[tuple[int, int, int, int] | None]:
        """ROIs of the top and the four sides from one projection of the box's corners."""
        cam = self.camera
        pc = (o.corners_3d() - c) @ r_bc
        lim = self._norm_limits()
        if np.all(pc[:, 2] > 1.0):
            xy = pc[:, :2] / pc[:, 2:3]
            if np.all((xy >= lim[0]) & (xy <= lim[1])):
                d = cam.distort_normalized(xy)
                px = np.stack([cam.fx * d[:, 0] + cam.cx, cam.fy * d[:, 1] + cam.cy], axis=1)
                out: list[tuple[int, int, int, int] | None] = []
                for idx in _BOX_FACE_CORNERS:
                    q = px[list(idx)]
                    # pad: straight edges bow by < 1 px under this distortion, plus the AA band
                    x0 = max(0, int(math.floor(q[:, 0].min())) - 2)
                    x1 = min(cam.width_px, int(math.ceil(q[:, 0].max())) + 3)
                    y0 = max(0, int(math.floor(q[:, 1].min())) - 2)
                    y1 = min(cam.height_px, int(math.ceil(q[:, 1].max())) + 3)
                    out.append((y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None)
                return out
        return [self._roi(f, r_bc, c, pad_px=2) for f in faces]

    def _draw_object(self, o: SimObject, r_bc: np.ndarray, c: np.ndarray, rays: np.ndarray,
                     zbuf: np.ndarray, ids: np.ndarray, img: np.ndarray | None,
                     light: Lighting, grad: np.ndarray | None) -> None:
        import cv2

        top, sides = object_faces(o)
        faces = [top, *sides]
        front_facing = [float(f.normal @ (c - f.origin)) > 1e-9 for f in faces]
        if not any(front_facing):
            return
        rois = self._object_rois(o, r_bc, c, faces)
        mean_albedo = np.array(_COVER_BGR if o.kind == KIND_COVER else _WOOD_BGR) * np.array(o.tint)
        side_albedo = (mean_albedo * (0.88 if o.kind == KIND_COVER else 0.8)).astype(np.float32)
        for f, ff, roi in zip(sides, front_facing[1:], rois[1:], strict=True):
            if not ff or roi is None:
                continue
            m, kk = _face_matrix(f, r_bc, c)
            y0, y1, x0, x1 = roi
            abw = cv2.transform(rays[y0:y1, x0:x1], m.astype(np.float32))
            a, b, wv = cv2.split(abw)
            inv = 1.0 / np.maximum(wv, np.float32(1e-12))
            u, v = a * inv, b * inv
            depth = np.float32(kk) * inv
            zr = zbuf[y0:y1, x0:x1]
            vis = (u >= 0) & (u <= f.lu) & (v >= 0) & (v <= f.lv) & (wv > 0) & (depth < zr)
            if not vis.any():
                continue
            zr[vis] = depth[vis]
            ids[y0:y1, x0:x1][vis] = o.id
            if img is not None and grad is not None:
                col = side_albedo * np.float32(light.shade(f.normal))
                img[y0:y1, x0:x1][vis] = grad[y0:y1, x0:x1][vis][:, None] * col
        roi = rois[0]
        if not front_facing[0] or roi is None:
            return
        m, kk = _face_matrix(top, r_bc, c)
        y0, y1, x0, x1 = roi
        rr = rays[y0:y1, x0:x1]
        m32 = m.astype(np.float32)
        abw = cv2.transform(rr, m32)
        a, b, wv = cv2.split(abw)
        wv = np.maximum(wv, np.float32(1e-12))
        inv = 1.0 / wv  # type: ignore[assignment]  # numpy stubs widen the dtype
        u, v = a * inv, b * inv
        depth = np.float32(kk) * inv
        # signed distance to the face's edge, in pixels (positive inside): analytic coverage
        sd = np.minimum(np.minimum(u, np.float32(top.lu) - u), np.minimum(v, np.float32(top.lv) - v))
        sd *= wv * np.float32(self._f / kk)
        zr = zbuf[y0:y1, x0:x1]
        front = depth < zr + np.float32(_DEPTH_EPS_MM)
        inside = (sd >= 0.0) & (depth < zr)
        zr[inside] = depth[inside]
        ids[y0:y1, x0:x1][inside] = o.id
        if img is None or grad is None:
            return
        alpha = np.clip(sd + np.float32(0.5), 0.0, 1.0)
        alpha *= front
        tex = self._texture(o)
        # texel coordinates straight from the rays: (u / texel - 0.5, v / texel - 0.5)
        mt = np.stack([m[0] / _TEXEL_MM - 0.5 * m[2], m[1] / _TEXEL_MM - 0.5 * m[2], m[2]])
        mapxy = cv2.perspectiveTransform(rr, mt.astype(np.float32))
        col = cv2.remap(tex, mapxy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        col *= (grad[y0:y1, x0:x1] * np.float32(light.shade(_EZ)))[..., None]  # type: ignore[arg-type]  # numpy stubs
        ir = img[y0:y1, x0:x1]
        img[y0:y1, x0:x1] = cv2.blendLinear(col, ir, alpha, 1.0 - alpha)

    def _roi(self, f: _Face, r_bc: np.ndarray, c: np.ndarray,
             pad_px: int = 1) -> tuple[int, int, int, int] | None:
        """Pixel rows/cols bounding the face's image (None when off-image)."""
        cam = self.camera
        pc = (f.corners() - c) @ r_bc
        if np.any(pc[:, 2] <= 1.0):
            return (0, cam.height_px, 0, cam.width_px)  # crosses the camera plane: test all
        xy = pc[:, :2] / pc[:, 2:3]
        lim = self._norm_limits()
        lo = np.maximum(xy.min(axis=0), lim[0])
        hi = np.minimum(xy.max(axis=0), lim[1])
        if np.any(lo > hi):
            return None
        s = np.linspace(0.0, 1.0, 9)
        bx = np.concatenate([lo[0] + (hi[0] - lo[0]) * s, np.full(9, hi[0]),
                             lo[0] + (hi[0] - lo[0]) * s, np.full(9, lo[0])])
        by = np.concatenate([np.full(9, lo[1]), lo[1] + (hi[1] - lo[1]) * s,
                             np.full(9, hi[1]), lo[1] + (hi[1] - lo[1]) * s])
        d = cam.distort_normalized(np.stack([bx, by], axis=1))
        u = cam.fx * d[:, 0] + cam.cx
        v = cam.fy * d[:, 1] + cam.cy
        x0 = max(0, int(math.floor(u.min())) - pad_px)
        x1 = min(cam.width_px, int(math.ceil(u.max())) + pad_px + 1)
        y0 = max(0, int(math.floor(v.min())) - pad_px)
        y1 = min(cam.height_px, int(math.ceil(v.max())) + pad_px + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        return (y0, y1, x0, x1)

    @functools.cached_property
    def _norm_limit_cache(self) -> np.ndarray:
        r = ray_map(self.camera, 1)
        m = 0.02
        return np.array([[r[..., 0].min() - m, r[..., 1].min() - m],
                         [r[..., 0].max() + m, r[..., 1].max() + m]])

    def _norm_limits(self) -> np.ndarray:
        return self._norm_limit_cache

    # textures ----------------------------------------------------------------------------------
    def _texture(self, o: SimObject) -> np.ndarray:
        """The object's top texture, from an LRU of ``texture_cache`` entries (~0.1-0.4 MB each).

        Every tray brings new objects (new texture seeds), so a larger cache only keeps textures
        of trays that are gone: it holds the current tray (never less than the objects being
        drawn, or every frame would rebuild them) plus a little slack for the previous one."""
        key = (o.kind, o.length_mm, o.width_mm, o.tint, o.texture_seed)
        tex = self._tex.get(key)
        if tex is not None:
            self._tex.move_to_end(key)
            return tex
        tex = object_texture(o)
        self._tex[key] = tex
        while len(self._tex) > max(self.texture_cache, self._tex_floor):
            self._tex.popitem(last=False)
        return tex

    def _noise_pool(self) -> np.ndarray:
        if self._noise is None:
            n = self.camera.height_px * self.camera.width_px * 3
            g = np.random.default_rng(np.random.SeedSequence([self.noise_seed, 0x6E6F697365]))
            self._noise = g.standard_normal(2 * n, dtype=np.float32)
        return self._noise

    def _gradients(self) -> tuple[np.ndarray, np.ndarray]:
        if self._grad is None:
            h, w = self.camera.height_px, self.camera.width_px
            gx = ((np.arange(w, dtype=np.float32) - w / 2) / w)[None, :].repeat(h, 0)
            gy = ((np.arange(h, dtype=np.float32) - h / 2) / h)[:, None].repeat(w, 1)
            self._grad = (gx, gy)
        return self._grad

    # the calibration board ---------------------------------------------------------------------
    def _board_faces(self, b: SimBoard) -> tuple[list[tuple[_Face, tuple, int, object]],
                                                 tuple[np.ndarray, np.ndarray]]:
        """The plate's printed top and its four cut edges, and the texture map of the print:
        (albedo texture, 2x3 affine from board mm to texel coordinates, with the plate's
        corner as the origin)."""
        from perception.calibration import BoardSpec, board_image

        key = ("board", b.pattern, b.px_per_mm, b.margin_mm, b.black_level, b.white_level)
        cached = self._board_tex.get(key)
        if cached is None:
            img, px_to_mm = board_image(BoardSpec.parse(b.pattern), px_per_mm=b.px_per_mm,
                                        margin_mm=b.margin_mm)
            albedo = (np.float32(b.black_level)
                      + np.float32((b.white_level - b.black_level) / 255.0) * img.astype(np.float32))
            cached = (np.ascontiguousarray(albedo), np.linalg.inv(px_to_mm))
            self._board_tex[key] = cached
        tex_b, mm_to_px = cached
        (x0, x1), (y0, y1) = b.plate_x_mm, b.plate_y_mm
        # face coordinates start at the plate corner (x0, y0): fold that offset into the map
        a = np.array([[mm_to_px[0, 0], 0.0, mm_to_px[0, 0] * x0 + mm_to_px[0, 2]],
                      [0.0, mm_to_px[1, 1], mm_to_px[1, 1] * y0 + mm_to_px[1, 2]]])
        t = b.t_base_board
        xb, yb = t[:3, 0], t[:3, 1]
        origin = t[:3, :3] @ np.array([x0, y0, 0.0]) + t[:3, 3]
        # u along board y, v along board x: u x v = -z_board = up, towards the camera
        top = _face(origin, yb, xb, y1 - y0, x1 - x0)
        out: list[tuple[_Face, tuple, int, object]] = [(top, (0, 0, 0), 0, "board")]
        if b.thickness_mm > 0:
            fp = apply(t, b.plate_corners_board())
            area = sum(fp[i, 0] * fp[(i + 1) % 4, 1] - fp[(i + 1) % 4, 0] * fp[i, 1] for i in range(4))
            if area < 0:  # counter-clockwise, so that edge x up points outwards
                fp = fp[::-1]
            for i in range(4):
                p0, p1 = fp[i], fp[(i + 1) % 4]
                e = p1 - p0
                length = float(np.linalg.norm(e))
                f = _face(p0 - b.thickness_mm * _EZ, e / length, _EZ, length, b.thickness_mm)
                k = 1 + int(np.argmax(_CLASS_NORMALS[1:] @ f.normal))
                out.append((f, _BOARD_EDGE_BGR, k, False))
        return out, (tex_b, a)

    # background --------------------------------------------------------------------------------
    def _background(self, world: World, t_base_cam: np.ndarray) -> _Background:
        key = (np.round(t_base_cam, 6).tobytes()
               + repr((tuple(world.cells), tuple(world.walls), world.floor_z_mm)).encode()
               + (b"" if world.board is None else repr(world.board.key()).encode()))
        bg = self._bg.get(key)
        if bg is not None:
            self._bg.move_to_end(key)
            return bg
        bg = self._render_background(world, t_base_cam)
        self._bg[key] = bg
        while len(self._bg) > self.cache_size:
            self._bg.popitem(last=False)
        return bg

    def _table_texture(self, world: World) -> tuple[np.ndarray, float, float]:
        """A world-fixed noise texture over the table (so stereo sees the same surface)."""
        import cv2

        key = (tuple(world.x_edges_mm), tuple(world.y_edges_mm), self.noise_seed)
        if key in self._table_tex:
            return self._table_tex[key]
        x0, x1, y0, y1 = world.bounds_mm
        x0, y0 = x0 - 100.0, y0 - 100.0
        nx, ny = int((x1 + 100.0 - x0) / 0.5), int((y1 + 100.0 - y0) / 0.5)
        g = np.random.default_rng(np.random.SeedSequence([self.noise_seed, 0x7461626C65]))
        fine = cv2.GaussianBlur(g.standard_normal((ny, nx), dtype=np.float32), (0, 0), 1.2)
        blot = cv2.GaussianBlur(g.standard_normal((ny, nx), dtype=np.float32), (0, 0), 25.0)
        tex = 0.05 * fine / max(float(fine.std()), 1e-6) + 0.04 * blot / max(float(blot.std()), 1e-6)
        self._table_tex[key] = (tex.astype(np.float32), x0, y0)
        return self._table_tex[key]

    def _render_background(self, world: World, t_base_cam: np.ndarray) -> _Background:
        import cv2

        cam, s = self.camera, self.supersample
        hs, ws = cam.height_px * s, cam.width_px * s
        rays = ray_map(cam, s)
        r_bc, c = t_base_cam[:3, :3], t_base_cam[:3, 3]
        zbuf = np.full((hs, ws), np.inf, dtype=np.float32)
        albedo = np.zeros((hs, ws, 3), dtype=np.float32)
        cls = np.full((hs, ws), -1, dtype=np.int8)
        tex, tx0, ty0 = self._table_texture(world)
        big = 20000.0
        faces: list[tuple[_Face, tuple, int, object]] = [
            (_face((-big / 2, -big / 2, world.floor_z_mm), _EX, _EY, big, big), _FLOOR_BGR, 0, False)]
        for cell in world.cells:
            f = _face((cell.x0_mm, cell.y0_mm, cell.surface_z_mm), _EX, _EY,
                      cell.x1_mm - cell.x0_mm, cell.y1_mm - cell.y0_mm)
            faces.append((f, _LAYER_BGR[(cell.layer - 1) % len(_LAYER_BGR)], 0, True))
        for wall in world.walls:
            f = _wall_face(wall)
            base = _LAYER_BGR[(wall.layer - 1) % len(_LAYER_BGR)] if wall.layer else _FLOOR_BGR
            k = {(1.0, 0.0): 1, (-1.0, 0.0): 2, (0.0, 1.0): 3, (0.0, -1.0): 4}[wall.normal_xy]
            faces.append((f, tuple(0.9 * v for v in base), k, True))
        board_map: tuple[np.ndarray, np.ndarray] | None = None
        if world.board is not None:
            board_faces, board_map = self._board_faces(world.board)
            faces.extend(board_faces)
        for f, bgr, k, textured in faces:
            m, kk = _face_matrix(f, r_bc, c)
            if kk <= 1e-9:
                continue
            roi = self._roi(f, r_bc, c, pad_px=2)
            if roi is None:
                continue
            y0, y1, x0, x1 = (v * s for v in roi)
            uv, depth = _uv_depth(rays[y0:y1, x0:x1], m, kk)
            hit = ((uv[..., 0] >= 0) & (uv[..., 0] <= f.lu) & (uv[..., 1] >= 0)
                   & (uv[..., 1] <= f.lv) & (depth > 0) & (depth < zbuf[y0:y1, x0:x1]))
            if not hit.any():
                continue
            zbuf[y0:y1, x0:x1][hit] = depth[hit]
            cls[y0:y1, x0:x1][hit] = k
            col = np.empty((int(hit.sum()), 3), dtype=np.float32)
            col[:] = np.asarray(bgr, dtype=np.float32)
            if textured == "board" and board_map is not None:
                # the printed pattern: face (u, v) -> board mm (x = x0 + v, y = y0 + u) -> texel
                tex_b, a = board_map
                mx = (a[0, 0] * uv[..., 1] + a[0, 2]).astype(np.float32)
                my = (a[1, 1] * uv[..., 0] + a[1, 2]).astype(np.float32)
                n = cv2.remap(tex_b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                col[:] = n[hit].reshape(-1, 1)
            elif textured is True:
                # world-fixed texture: base xy (tops) or (along-wall, z) coordinates
                p = (f.origin[None, None, :] + uv[..., :1] * f.u_axis[None, None, :]
                     + uv[..., 1:] * f.v_axis[None, None, :])
                if k == 0:
                    tu, tv = p[..., 0], p[..., 1]
                else:
                    tu, tv = p[..., 0] + p[..., 1], p[..., 2] + 300.0
                mx = ((tu - tx0) / 0.5).astype(np.float32)
                my = ((tv - ty0) / 0.5).astype(np.float32)
                n = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                col *= 1.0 + n[hit].reshape(-1, 1)
            albedo[y0:y1, x0:x1][hit] = col
        h, w = cam.height_px, cam.width_px
        onehot = np.zeros((hs, ws, 5), dtype=np.float32)
        for k in range(5):
            onehot[..., k] = cls == k
        if s > 1:
            albedo = cv2.resize(albedo, (w, h), interpolation=cv2.INTER_AREA)  # type: ignore[assignment]  # cv2 stubs widen the dtype
            cover = np.stack([cv2.resize(onehot[..., k], (w, h), interpolation=cv2.INTER_AREA)
                              for k in range(5)], axis=-1)
            if s % 2 == 1:
                depth1 = zbuf[s // 2::s, s // 2::s]
            else:
                depth1 = zbuf.reshape(h, s, w, s).min(axis=(1, 3))
        else:
            cover, depth1 = onehot, zbuf
        return _Background(np.ascontiguousarray(albedo, dtype=np.float32),
                           np.ascontiguousarray(cover[..., 1:], dtype=np.float32),
                           np.ascontiguousarray(depth1, dtype=np.float32))


def _uv_depth(rays: np.ndarray, m: np.ndarray, kk: float) -> tuple[np.ndarray, np.ndarray]:
    """Face coordinates (h x w x 2, mm) and camera depth (h x w) of each ray; rays that miss
    the plane (or hit it behind the camera) get a far depth and coordinates outside any face."""
    import cv2

    abw = cv2.transform(rays, m.astype(np.float32))
    wv = abw[..., 2]
    bad = wv <= 1e-12
    if bad.any():
        wv = np.where(bad, np.float32(1.0), wv)
        abw[bad] = np.float32(-1e9)
    uv = abw[..., :2] / wv[..., None]
    depth = np.float32(kk) / wv
    if bad.any():
        depth[bad] = np.inf
    return uv, depth


def _blur_kernel(b: MotionBlur) -> np.ndarray:
    import cv2

    n = int(math.ceil(b.length_px)) | 1
    k = np.zeros((n, n), dtype=np.float32)
    r = math.radians(b.angle_deg)
    dx, dy = 0.5 * b.length_px * math.cos(r), 0.5 * b.length_px * math.sin(r)
    cx = cy = (n - 1) / 2.0
    sh = 4
    p0 = (int(round((cx - dx) * 16)), int(round((cy - dy) * 16)))
    p1 = (int(round((cx + dx) * 16)), int(round((cy + dy) * 16)))
    cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, sh)
    total = float(k.sum())
    if total <= 0:
        k[n // 2, n // 2] = 1.0
        total = 1.0
    return k / total


def object_texture(o: SimObject) -> np.ndarray:
    """The top face's albedo in local coordinates (rows = short side v, cols = long side u),
    ``_TEXEL_MM`` per texel, float32 BGR 0..255: tint, moulding speckle, bevel, screw holes
    (covers) or wood grain (blocks). Deterministic from the object's ``texture_seed``."""
    import cv2

    g = np.random.default_rng(o.texture_seed)
    nu = max(2, int(math.ceil(o.length_mm / _TEXEL_MM)))
    nv = max(2, int(math.ceil(o.width_mm / _TEXEL_MM)))
    u = ((np.arange(nu) + 0.5) * _TEXEL_MM)[None, :]
    v = ((np.arange(nv) + 0.5) * _TEXEL_MM)[:, None]
    tint = np.asarray(o.tint, dtype=np.float32)
    if o.kind == KIND_COVER:
        base = np.asarray(_COVER_BGR, dtype=np.float32) * tint
        speck = cv2.GaussianBlur(g.standard_normal((nv, nu), dtype=np.float32), (0, 0), 1.5)
        lum = 1.0 + 0.012 * speck / max(float(speck.std()), 1e-6)
        # bevel: a 1.2 mm chamfer round the top, lit from one side (a moulded look)
        bevel = 1.2
        du0, du1 = u, o.length_mm - u
        dv0, dv1 = v, o.width_mm - v
        d = np.minimum(np.minimum(du0, du1), np.minimum(dv0, dv1))
        edge = np.clip((bevel - d) / bevel, 0.0, 1.0)
        side_f = np.where(du1 == d, 1.08, np.where(dv0 == d, 1.04, np.where(du0 == d, 0.82, 0.86)))
        lum = lum * (1.0 + edge * (side_f - 1.0))
        img = base[None, None, :] * lum[..., None]
        hole_r = 2.25
        inset = 5.5
        for hu in (inset, o.length_mm - inset):
            for hv in (inset, o.width_mm - inset):
                dist = np.sqrt((u - hu) ** 2 + (v - hv) ** 2)
                a = np.clip((hole_r - dist) / _TEXEL_MM + 0.5, 0.0, 1.0)
                ring = np.clip(1.0 - np.abs(dist - hole_r - 0.4) / 0.5, 0.0, 1.0) * 0.25
                img *= (1.0 - ring)[..., None]
                img += a[..., None] * (np.asarray(_HOLE_BGR, np.float32) - img)
    else:
        base = np.asarray(_WOOD_BGR, dtype=np.float32) * tint
        period = g.uniform(1.8, 3.5)
        phase = g.uniform(0, 2 * math.pi)
        wav = g.uniform(25.0, 60.0)
        amp = g.uniform(0.8, 2.5)
        low = cv2.GaussianBlur(g.standard_normal((nv, nu), dtype=np.float32), (0, 0), 12.0)
        low = low / max(float(low.std()), 1e-6)  # type: ignore[assignment]  # numpy stubs widen the dtype
        fine = cv2.GaussianBlur(g.standard_normal((nv, nu), dtype=np.float32), (0, 0), 1.0)
        fine = fine / max(float(fine.std()), 1e-6)  # type: ignore[assignment]  # numpy stubs widen the dtype
        arg = (v + amp * np.sin(2 * math.pi * u / wav + phase) + 0.6 * low) / period
        grain = 0.5 + 0.5 * np.sin(2 * math.pi * arg)
        lum = 0.86 + 0.16 * grain ** 3 + 0.03 * fine + 0.04 * low
        img = base[None, None, :] * lum[..., None]
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6)
    return np.ascontiguousarray(img, dtype=np.float32)


# --- training data -----------------------------------------------------------------------------

@functools.lru_cache(maxsize=4)
def _training_renderer(camera: CameraModel, supersample: int, noise_seed: int) -> Renderer:
    return Renderer(camera, supersample=supersample, noise_seed=noise_seed, cache_size=16)


def truths_in_view(world: World, result: RenderResult, camera: CameraModel,
                   *, with_masks: bool = True) -> list[ObjectTruth]:
    """Ground truth of the world's objects for one rendered view (masks from its id_map)."""
    t_cam_base = invert(result.t_base_cam)
    out = []
    for t in world.truth():
        pc = apply(t_cam_base, np.array([t.x_mm, t.y_mm, t.top_z_mm]))
        t.top_center_cam_mm = (float(pc[0]), float(pc[1]), float(pc[2]))
        if pc[2] > 1.0:
            p = camera.project(pc)[0]
            t.top_center_px = (float(p[0]), float(p[1]))
        mask = result.id_map == t.id
        area = int(mask.sum())
        t.mask_area_px = area
        if area:
            ys, xs = np.nonzero(mask)
            t.mask_centroid_px = (float(xs.mean()), float(ys.mean()))
            t.box_px = (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))
        if with_masks:
            t.mask = mask
        out.append(t)
    return out


def render_training_sample(seed: int, *, cfg: SimCellConfig | None = None,
                           pose_jitter: bool = True,
                           blur_probability: float = 0.3) -> tuple[np.ndarray, list[ObjectTruth]]:
    """A random tray under random lighting, for detector training: ``(image, ground truth)``.

    Deterministic for ``seed``. The view is the home or the shifted capture pose, jittered by up
    to +-15 mm / +-10 deg when ``pose_jitter`` (a new pose costs a table render, ~0.1-0.3 s).
    Ground truth lists the objects with at least one visible pixel, with masks and boxes.
    """
    from drivers.sim.config import SimCellConfig
    from drivers.sim.world import generate_world
    from perception.geometry import Pose, camera_pose

    cfg = cfg or SimCellConfig()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x747261696E]))
    arr = str(rng.choice(["far", "concise", "rotated", "mixed"]))
    n = int(rng.integers(cfg.world.min_objects, cfg.world.max_objects + 1))
    world = generate_world(cfg, int(rng.integers(0, 2**31 - 1)), n_objects=n, arrangement=arr,  # type: ignore[arg-type]
                           target_fraction=float(rng.uniform(0.4, 0.9)))
    pose = cfg.home_pose() if rng.random() < 0.5 else cfg.shift_pose()
    if pose_jitter:
        pose = Pose(pose.x_mm + rng.uniform(-15, 15), pose.y_mm + rng.uniform(-15, 15),
                    pose.z_mm + rng.uniform(-10, 10), pose.a_deg + rng.uniform(-2, 2),
                    pose.b_deg + rng.uniform(-2, 2), pose.c_deg + rng.uniform(-10, 10))
    renderer = _training_renderer(cfg.camera_model(), cfg.render.background_supersample,
                                  cfg.render.noise_seed)
    light = random_lighting(rng, cfg.render.scene_lighting)
    blur = random_blur(rng, cfg.render.blur_max_px) if rng.random() < blur_probability else None
    res = renderer.render(world, camera_pose(pose, cfg.t_tool_cam()), rng=rng, lighting=light,
                          blur=blur)
    gt = [t for t in truths_in_view(world, res, renderer.camera) if t.mask_area_px]
    return res.image, gt


# --- benchmark ---------------------------------------------------------------------------------

def benchmark(n: int = 30, seed: int = 0) -> dict[str, float]:
    """Median render times (ms, wall and process CPU) at the home pose for an 18-object concise
    request (as many as fit), after the first render has built the table cache."""
    from drivers.sim.config import SimCellConfig
    from drivers.sim.world import generate_world

    cfg = SimCellConfig()
    world = generate_world(cfg, seed, n_objects=18, arrangement="concise")
    t_home, _ = cfg.capture_camera_poses()
    t0 = time.perf_counter()
    r = Renderer(cfg.camera_model(), supersample=cfg.render.background_supersample)
    rng = np.random.default_rng(seed)
    r.render(world, t_home, rng=rng)
    first = (time.perf_counter() - t0) * 1e3
    out: dict[str, float] = {"objects": float(len(world.objects)), "first_render_ms": first}
    for name, kw in (("full_jpeg", {}),
                     ("no_jpeg", {"lighting": Lighting(jpeg_quality=None)}),
                     ("blur10_jpeg", {"blur": MotionBlur(10.0, 30.0)}),
                     ("ids_only", {"ids_only": True})):
        ts, cs = [], []
        for _ in range(n):
            t, c = time.perf_counter(), time.process_time()
            r.render(world, t_home, rng=rng, **kw)  # type: ignore[arg-type]
            ts.append((time.perf_counter() - t) * 1e3)
            cs.append((time.process_time() - c) * 1e3)
        out[name + "_wall_ms"] = float(np.median(ts))
        out[name + "_cpu_ms"] = float(np.median(cs))
    return out


if __name__ == "__main__":
    for k, v in benchmark().items():
        print(f"{k:>22}: {v:8.2f}")
