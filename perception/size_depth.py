"""Known-size depth: Z = f L / l from the sub-pixel outline of the cover's top face.

The silhouette of a box seen off-axis includes a sliver of the wall that faces the optical
centre (its bottom edge is 18 mm deeper), up to 15 px wide at the edge of the view, so a
region's perimeter or bounding rectangle overestimates the top face. Two ways to get the top
face's own outline (``mode``):
- ``top_edge`` (default): the top face is segmented as the bright part of the region; along
  each side's normal the *first* falling step going outwards is its edge (a wall, when it shows,
  comes after it);
- ``silhouette``: the *last* step (onto the table) is the silhouette; on a side whose wall shows
  (the principal point lies outside that side) the silhouette is the bottom edge, i.e. the top
  edge scaled by s = Z / (Z + h) about the principal point in normalised coordinates, and is
  corrected so. Needs walls that contrast with the table; the sim's lower walls are shaded, so
  ``top_edge`` is the default.
Edges are located in two passes (per point, then along the fitted line with the profile averaged
along the side), to sub-pixel precision by the centroid of the step's gradient; the edge points
are undistorted (``CameraModel.undistort_pixels``) and a line is fitted to each side in
normalised coordinates. There a fronto-parallel rectangle at depth Z has exactly the size L / Z,
so the distance between opposite sides gives Z with no focal length and no dependence on the
position in the image. The two sizes (53 and 38 mm) give two estimates; their agreement checks
the fit, and their scatter and the line fits' residuals give the sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.geometry import CameraModel
from perception.types import Detection


class SizeOptions(BaseModel):
    """Options of the known-size depth cue."""

    model_config = ConfigDict(extra="forbid")

    length_mm: float = Field(53.0, gt=0.0)
    width_mm: float = Field(38.0, gt=0.0)
    height_mm: float = Field(18.0, ge=0.0, description="top face above the layer surface")
    mode: Literal["silhouette", "top_edge"] = Field(
        "top_edge", description="top_edge: the top face's own edges; silhouette: outer edges + wall correction")
    roi_margin_px: int = Field(8, ge=2, le=50)
    top_threshold: float = Field(0.7, gt=0.0, lt=1.0,
                                 description="top-face threshold, fraction from the table level to the top level")
    edge_search_px: float = Field(3.0, gt=0.5, le=10.0)
    edge_step_px: float = Field(0.25, gt=0.0, le=1.0)
    corner_skip: float = Field(0.15, ge=0.0, lt=0.45, description="fraction of each side left out at its ends")
    min_points_per_side: int = Field(8, ge=3)
    sigma_floor_px: float = Field(0.1, ge=0.0, description="edge model error added in quadrature")
    max_size_mismatch: float = Field(4.0, gt=0.0, description="|Z_L - Z_W| in sigmas before not ok")


@dataclass
class SizeDepthResult:
    """Depth of the top face from its known size, and the fitted outline."""

    ok: bool
    depth_mm: float
    sigma_mm: float
    center_px: tuple[float, float] = (math.nan, math.nan)  # top-face centre, distorted pixels
    corners_px: np.ndarray | None = None  # 4 x 2, distorted pixels
    length_px: float = math.nan  # long side, as a focal-length-scaled size (f * normalised)
    width_px: float = math.nan
    depth_long_mm: float = math.nan
    depth_short_mm: float = math.nan
    angle_deg: float = math.nan  # long side to image +x (y down), -90..90
    top_mask: np.ndarray | None = None  # uint8 ROI mask of the top face
    roi_xy: tuple[int, int] = (0, 0)  # top-left of top_mask in the image
    reason: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The top-face mask pasted into an image of ``shape`` (uint8, 255 inside)."""
        out = np.zeros(shape[:2], np.uint8)
        if self.top_mask is not None:
            x0, y0 = self.roi_xy
            h, w = self.top_mask.shape
            out[y0:y0 + h, x0:x0 + w] = self.top_mask
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"ok": self.ok, "depth_mm": round(self.depth_mm, 3), "sigma_mm": round(self.sigma_mm, 3),
                "depth_long_mm": round(self.depth_long_mm, 3), "depth_short_mm": round(self.depth_short_mm, 3),
                "center_px": [round(v, 3) for v in self.center_px], "reason": self.reason}


def _fail(reason: str, **kw: Any) -> SizeDepthResult:
    return SizeDepthResult(False, math.nan, math.inf, reason=reason, **kw)


def _normal_of(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit normal of a point set's total-least-squares line (closed form)."""
    c = p.sum(axis=0) / len(p)
    d = p - c
    x, y = d[:, 0], d[:, 1]
    sxx, syy, sxy = float(np.dot(x, x)), float(np.dot(y, y)), float(np.dot(x, y))
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # the line's direction (major axis)
    return c, np.array([-math.sin(theta), math.cos(theta)])


def _median(a: np.ndarray) -> float:
    """Median by partition (np.median's checks cost more than the work on a hundred points)."""
    n = len(a)
    k = n // 2
    p = np.partition(a, (k - 1, k) if n % 2 == 0 and n > 1 else k)
    return float(p[k]) if n % 2 else float(0.5 * (p[k - 1] + p[k]))


def _order_stat_u8(v: np.ndarray, q: float, *, median: bool = False) -> float:
    """Of uint8 values: the ``int(q (n - 1))``-th smallest, or (``median``) the median as
    :func:`_median` gives it; by a histogram (a partition of thousands of values costs more)."""
    n = len(v)
    cum = np.cumsum(np.bincount(v, minlength=256))
    def kth(k: int) -> float:
        return float(np.searchsorted(cum, k, side="right"))
    if not median:
        return kth(int(q * (n - 1)))
    k = n // 2
    return kth(k) if n % 2 else 0.5 * (kth(k - 1) + kth(k))


def _fit_line(pts: np.ndarray, *, robust: bool = True) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Total-least-squares line (point, unit normal, residual std, n), one 3-MAD rejection pass
    (``robust=False``: none; enough to place the second pass's profiles)."""
    keep = np.ones(len(pts), bool)
    for _ in range(2 if robust else 0):
        c, n = _normal_of(pts[keep])
        r = (pts - c) @ n
        rk = r[keep]
        med = _median(rk)
        mad = _median(np.abs(rk - med)) * 1.4826
        new = np.abs(r - med) <= max(3.0 * mad, 1e-9)
        if new.sum() < max(3, len(pts) // 2):
            break
        keep = new
    p = pts[keep]
    c, n = _normal_of(p)
    r = (p - c) @ n
    return c, n, float(np.std(r, ddof=2) if len(p) > 2 else 0.0), int(len(p))


def _group_median(vals: np.ndarray, group: np.ndarray, k: int) -> np.ndarray:
    """Median of ``vals`` per group 0..k-1 (NaN for an empty group), one sort for all groups."""
    n = len(vals)
    # sorted by (group, value): the values' ranks under the group index make one integer key
    # (an integer sort and one argsort cost half of np.lexsort's two stable passes; ties do
    # not change the values picked)
    by_value = np.argsort(vals)
    rank = np.empty(n, np.int64)
    rank[by_value] = np.arange(n)
    v = vals[by_value][np.sort(group.astype(np.int64) * n + rank) % max(n, 1)]
    counts = np.bincount(group, minlength=k)
    starts = np.cumsum(counts) - counts
    lo = np.minimum(starts + np.maximum(counts - 1, 0) // 2, max(len(v) - 1, 0))
    hi = np.minimum(starts + counts // 2, max(len(v) - 1, 0))
    med = 0.5 * (v[lo] + v[hi]) if len(v) else np.full(k, np.nan)
    return np.where(counts > 0, med, np.nan)


def _moment_lines(pts: np.ndarray, group: np.ndarray, w: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group: centroid (k x 2) and unit normal (k x 2) of the weighted total-least-squares
    line, and the weight sum (closed form from second moments, all groups at once)."""
    cnt = np.bincount(group, weights=w, minlength=k)
    safe = np.where(cnt > 0, cnt, 1.0)
    cx = np.bincount(group, weights=w * pts[:, 0], minlength=k) / safe
    cy = np.bincount(group, weights=w * pts[:, 1], minlength=k) / safe
    dx, dy = pts[:, 0] - cx[group], pts[:, 1] - cy[group]
    sxx = np.bincount(group, weights=w * dx * dx, minlength=k)
    syy = np.bincount(group, weights=w * dy * dy, minlength=k)
    sxy = np.bincount(group, weights=w * dx * dy, minlength=k)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # each line's direction (major axis)
    c, n = np.empty((k, 2)), np.empty((k, 2))
    c[:, 0], c[:, 1] = cx, cy
    n[:, 0], n[:, 1] = -np.sin(theta), np.cos(theta)
    return c, n, cnt


def _fit_lines(pts: np.ndarray, group: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_fit_line` for k groups of points in one go (the per-call overhead of a dozen
    small numpy operations was most of the fit's time): per group the point on the line, the
    unit normal, the residual std and the number of points kept (two 3-MAD rejection passes;
    a pass that would keep fewer than half the points, or 3, is not applied to that group)."""
    n_all = np.bincount(group, minlength=k)
    keep = np.ones(len(pts), bool)
    for _ in range(2):
        c, n, _ = _moment_lines(pts, group, keep.astype(float), k)
        r = np.einsum("ij,ij->i", pts - c[group], n[group])
        kg = group[keep]
        med = _group_median(r[keep], kg, k)
        mad = _group_median(np.abs(r[keep] - med[kg]), kg, k) * 1.4826
        new = np.abs(r - med[group]) <= np.maximum(3.0 * mad, 1e-9)[group]
        ok_group = np.bincount(group[new], minlength=k) >= np.maximum(3, n_all // 2)
        keep = np.where(ok_group[group], new, keep)
    w = keep.astype(float)
    c, n, cnt = _moment_lines(pts, group, w, k)
    r = np.einsum("ij,ij->i", pts - c[group], n[group])
    ss = np.bincount(group, weights=w * r * r, minlength=k)
    sd = np.sqrt(np.where(cnt > 2, ss / np.maximum(cnt - 2, 1), 0.0))
    return c, n, sd, cnt.astype(int)


@dataclass
class _Outline:
    """One target between the batched steps of :func:`size_depths`: its ROI (grey, at
    ``(rx0, ry0)``), contrast, the minimum-area rectangle's centre (ROI coordinates), the pass-1
    base points of all four sides (in side order), each point's side, and each side's outward
    normal."""

    rx0: int
    ry0: int
    roi: np.ndarray
    contrast: float
    centre: np.ndarray
    bases: np.ndarray  # N x 2
    side: np.ndarray  # N, 0..3
    normals: np.ndarray  # 4 x 2


def size_depth(image: np.ndarray, det: Detection, camera: CameraModel,
               options: SizeOptions | None = None) -> SizeDepthResult:
    """Depth of a cover's top face from its known size (see the module docstring)."""
    return size_depths(image, [det], camera, options)[0]


def size_depths(image: np.ndarray, dets: list[Detection], camera: CameraModel,
                options: SizeOptions | None = None) -> list[SizeDepthResult]:
    """:func:`size_depth` for several detections of one image, the same results.

    The edge search and the line fits of every side of every target run as one vectorised
    call each (per target only the ROI's resampling): the per-call overhead of some forty small
    numpy operations per step, not the work on a few hundred points, was most of the cost.
    """
    o = options or SizeOptions()
    out: list[SizeDepthResult | None] = [None] * len(dets)
    todo: list[tuple[int, _Outline]] = []
    for i, det in enumerate(dets):
        r = _outline(image, det, o)
        if isinstance(r, SizeDepthResult):
            out[i] = r
        else:
            todo.append((i, r))
    if todo:
        for (i, _), res in zip(todo, _fit_outlines([t for _, t in todo], camera, o), strict=True):
            out[i] = res
    return [r for r in out if r is not None]


def _outline(image: np.ndarray, det: Detection, o: SizeOptions) -> _Outline | SizeDepthResult:
    """The top face's rough outline (a minimum-area rectangle) and the pass-1 search lines,
    or the failed result."""
    import cv2

    hh, ww = image.shape[:2]
    x0, y0, x1, y1 = det.box_px
    m = o.roi_margin_px
    rx0, ry0 = max(0, int(math.floor(x0)) - m), max(0, int(math.floor(y0)) - m)
    rx1, ry1 = min(ww, int(math.ceil(x1)) + m + 1), min(hh, int(math.ceil(y1)) + m + 1)
    if rx1 - rx0 < 10 or ry1 - ry0 < 10:
        return _fail("region too small")
    if rx0 == 0 or ry0 == 0 or rx1 == ww or ry1 == hh:
        return _fail("region touches the image border")
    # grey of the ROI only (a whole-image conversion per target was a third of this function)
    sub = image[ry0:ry1, rx0:rx1]
    g = cv2.cvtColor(sub, cv2.COLOR_BGR2GRAY) if sub.ndim == 3 else sub
    roi = g.astype(np.float32)
    region = np.zeros(roi.shape, np.uint8)
    if det.contour_px is not None and len(det.contour_px) >= 3:
        cnt = np.round((np.asarray(det.contour_px, float) - [rx0, ry0]) * 16).astype(np.int32)
        cv2.fillPoly(region, [cnt], 255, shift=4)
    else:
        region[int(y0) - ry0:int(y1) - ry0 + 1, int(x0) - rx0:int(x1) - rx0 + 1] = 255
    ring = cv2.dilate(region, np.ones((5, 5), np.uint8)) == 0
    if region.sum() == 0 or ring.sum() < 10:
        return _fail("empty region")
    if g.dtype == np.uint8:  # the 90th percentile and the median from histograms (the same values)
        top_level = _order_stat_u8(g[region > 0], 0.9)
        table_level = _order_stat_u8(g[ring], 0.5, median=True)
    else:
        inside = roi[region > 0]
        k90 = int(0.9 * (len(inside) - 1))
        top_level = float(np.partition(inside, k90)[k90])
        table_level = _median(roi[ring])
    contrast = top_level - table_level
    if contrast < 15.0:
        return _fail(f"too little contrast ({contrast:.0f} grey levels)")
    seg: np.ndarray
    if o.mode == "top_edge":
        thr = table_level + o.top_threshold * contrast
        seg = ((roi > thr) & (cv2.dilate(region, np.ones((3, 3), np.uint8)) > 0)).astype(np.uint8) * 255
        seg = cv2.morphologyEx(seg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    else:
        seg = region
    contours, _ = cv2.findContours(seg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return _fail("no outline found")
    c = max(contours, key=cv2.contourArea)
    box = cv2.boxPoints(cv2.minAreaRect(c)).astype(np.float64)  # 4 x 2 ROI coords, round the box
    centre = box.mean(axis=0)
    # pass 1 searches along the rectangle's sides (the silhouette of a box with a visible wall
    # is a hexagon, so the rectangle's sides can be a little off), each point on its side's normal
    bases, normals, side = [], [], []
    for k in range(4):
        a, b = box[k], box[(k + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 4:
            return _fail("degenerate outline")
        tvec = (b - a) / length
        nvec = np.array([tvec[1], -tvec[0]])
        if (a + b) / 2 @ nvec - centre @ nvec < 0:
            nvec = -nvec
        ts = np.arange(o.corner_skip * length, (1 - o.corner_skip) * length, 1.0)
        bases.append(a + ts[:, None] * tvec)
        normals.append(nvec)
        side.append(np.full(len(ts), k))
    return _Outline(rx0, ry0, roi, contrast, centre, np.vstack(bases), np.concatenate(side), np.array(normals))


def _fit_outlines(outs: list[_Outline], camera: CameraModel, o: SizeOptions) -> list[SizeDepthResult]:
    """Sub-pixel edge points of every side in two passes, then the lines in normalised
    coordinates and the depth, for all targets at once. Side k of target t is group 4 t + k.

    Pass 1 finds each point's own step along its side's normal; pass 2 searches along the line
    fitted to pass 1, with the profile averaged along the side (low noise)."""
    nt = len(outs)
    res: list[SizeDepthResult | None] = [None] * nt
    # pass 1
    off1 = _offsets(o.edge_search_px + 1.0, o)
    prof, base, nrm, grp = [], [], [], []
    for t, ol in enumerate(outs):
        n = ol.normals[ol.side]
        prof.append(_profiles(ol.roi, ol.bases, n, off1))
        base.append(ol.bases)
        nrm.append(n)
        grp.append(4 * t + ol.side)
    g_all = np.concatenate(grp)
    con = np.array([ol.contrast for ol in outs])[g_all // 4]
    pts1, rows1 = _edge_steps(np.vstack(prof), np.vstack(base), np.vstack(nrm), off1, o, con, aggregate=False)
    g1 = g_all[rows1]
    n1 = np.bincount(g1, minlength=4 * nt)
    for t in range(nt):
        if n1[4 * t:4 * t + 4].sum() == 0:
            res[t] = _fail("no edge on side 0")
    enough = n1 >= o.min_points_per_side
    c1, nl1, _, _ = _fit_lines(pts1, g1, 4 * nt)
    # pass 2 along each side's fitted line
    off2 = _offsets(o.edge_search_px, o)
    prof, base, nrm, grp = [], [], [], []
    for t, ol in enumerate(outs):
        if res[t] is not None:
            continue
        use_row = enough[4 * t + ol.side]
        if not use_row.any():
            continue
        g4 = 4 * t + np.arange(4)
        n_line = np.where((np.einsum("ij,ij->i", nl1[g4], ol.normals) >= 0)[:, None], nl1[g4], -nl1[g4])
        t_line = np.column_stack([-n_line[:, 1], n_line[:, 0]])
        k = ol.side[use_row]
        c, tl = c1[g4][k], t_line[k]
        # the same span, on the line: one matrix-vector product per side (BLAS's rounding)
        along = np.empty(len(k))
        bk = ol.bases[use_row] - c
        for sd_k in np.flatnonzero(enough[g4]):
            sel_k = k == sd_k
            along[sel_k] = bk[sel_k] @ t_line[sd_k]
        b = c + along[:, None] * tl
        n = n_line[k]
        prof.append(_profiles(ol.roi, b, n, off2))
        base.append(b)
        nrm.append(n)
        grp.append(4 * t + k)
    pts2, g2 = np.zeros((0, 2)), np.zeros(0, np.intp)
    if prof:
        g_all = np.concatenate(grp)
        con = np.array([ol.contrast for ol in outs])[g_all // 4]
        pts2, rows2 = _edge_steps(np.vstack(prof), np.vstack(base), np.vstack(nrm), off2, o, con,
                                  aggregate=True, groups=g_all)
        g2 = g_all[rows2]
    n2 = np.bincount(g2, minlength=4 * nt)
    # lines in normalised (undistorted) coordinates: n . x = a with n pointing out of the face;
    # one undistortion call for every target's centre and sides (it is iterative; calls cost)
    missing: list[dict[int, str]] = []
    found: list[list[int]] = []
    use = np.zeros(4 * nt, bool)  # groups whose points go into the final fit
    alive = [t for t in range(nt) if res[t] is None]
    for t in range(nt):
        miss = {k: f"no edge on side {k}" for k in range(4) if not enough[4 * t + k]}
        for k in range(4):
            if k not in miss and n2[4 * t + k] < o.min_points_per_side:
                miss[k] = f"too few edge points on side {k}"
        missing.append(miss)
        found.append([k for k in range(4) if k not in miss])
        if res[t] is None:
            use[[4 * t + k for k in found[t]]] = True
    if not alive:
        return [r for r in res if r is not None]
    sel = use[g2]
    g_f = g2[sel]
    roi_xy = np.array([[ol.rx0, ol.ry0] for ol in outs], float)
    centres = np.array([outs[t].centre + roi_xy[t] for t in alive])
    und = camera.undistort_pixels(np.vstack([centres, pts2[sel] + roi_xy[g_f // 4]]))
    cu, nu, sdu, cntu = _fit_lines(und[len(alive):], g_f, 4 * nt)
    solved: list[tuple[int, list[tuple[np.ndarray, float, float, int]], _SideDepth]] = []
    for ci, t in enumerate(alive):
        centre_img = und[ci]
        fits: list[tuple[np.ndarray, float, float, int] | None] = [None] * 4
        for k in found[t]:
            g = 4 * t + k
            n = nu[g] if (cu[g] - centre_img) @ nu[g] >= 0 else -nu[g]
            fits[k] = (n, float(n @ cu[g]), float(sdu[g]), int(cntu[g]))
        lines = [None if f is None else (f[0], f[1]) for f in fits]
        if missing[t]:
            # the depth needs both pairs of sides; the sides found still place the top face once
            # the depth is known from another cue (see :func:`outline_centre`)
            res[t] = _fail(missing[t][min(missing[t])], roi_xy=(outs[t].rx0, outs[t].ry0), extras={"lines": lines})
            continue
        four = [f for f in fits if f is not None]
        sd = _side_depth(four, camera, o)
        if isinstance(sd, SizeDepthResult):
            res[t] = sd
        else:
            solved.append((t, four, sd))
    if solved:  # corners, outlines and centres of every target: one solve, one projection
        nrm4 = np.array([[f[0] for f in four] for _, four, _ in solved])  # T x 4 x 2
        off4 = np.array([sd.offsets for _, _, sd in solved])  # T x 4
        corners_n = np.linalg.solve(np.stack([nrm4, np.roll(nrm4, -1, axis=1)], axis=2),
                                    np.stack([off4, np.roll(off4, -1, axis=1)], axis=2)[..., None])[..., 0]
        centres_n = corners_n.mean(axis=1)
        t8 = np.arange(8) / 8.0
        edge_pts = (corners_n[:, :, None, :]
                    + t8[None, None, :, None] * (np.roll(corners_n, -1, axis=1) - corners_n)[:, :, None, :])
        proj = _project_n(camera, np.concatenate([corners_n, edge_pts.reshape(len(solved), 32, 2),
                                                  centres_n[:, None]], axis=1).reshape(-1, 2)).reshape(len(solved), 37, 2)
        for j, (t, four, sd) in enumerate(solved):
            res[t] = _size_result(outs[t], four, sd, [int(n2[4 * t + k]) for k in found[t]], corners_n[j],
                                  centres_n[j], proj[j], camera, o)
    return [r for r in res if r is not None]


@dataclass
class _SideDepth:
    """:func:`_side_depth`: the depth from the four side lines, before the corners."""

    ok: bool
    z: float
    sigma: float
    mismatch: float
    z_l: float
    z_w: float
    d_long: float
    d_short: float
    long_i: int
    offsets: list[float]  # the lines' offsets (silhouette mode: moved to the top edge)
    offsets_sil: list[float]


def _side_depth(fits: list[tuple[np.ndarray, float, float, int]], camera: CameraModel,
                o: SizeOptions) -> _SideDepth | SizeDepthResult:
    """One target's depth and sigma from its four side lines (normal, offset, residual std,
    points), or the failed result."""
    f_scale = float(camera.fx)
    floor = o.sigma_floor_px / f_scale
    sigs = [math.sqrt(fits[i][2] ** 2 / fits[i][3] + fits[j][2] ** 2 / fits[j][3] + 2 * floor**2)
            for i, j in ((0, 2), (1, 3))]
    offsets_sil = [f[1] for f in fits]
    offsets = list(offsets_sil)
    z = math.nan
    for _ in range(1 if o.mode == "top_edge" else 6):
        dists = [offsets[0] + offsets[2], offsets[1] + offsets[3]]
        if min(dists) <= 0:
            return _fail("degenerate fit")
        long_i = 0 if dists[0] > dists[1] else 1  # the larger gap is the length (between the short sides)
        z_l, z_w = o.length_mm / dists[long_i], o.width_mm / dists[1 - long_i]
        z = 0.5 * (z_l + z_w)
        if o.mode == "silhouette":
            # a side whose line has the principal point on its outer side (a < 0) shows its wall:
            # the silhouette there is the bottom edge, the top edge scaled by s = Z / (Z + h)
            s = z / (z + o.height_mm)
            offsets = [a / s if a < 0 else a for a in offsets_sil]
    d_long, d_short = dists[long_i], dists[1 - long_i]
    s_long, s_short = sigs[long_i], sigs[1 - long_i]
    sz_l, sz_w = z_l * s_long / d_long, z_w * s_short / d_short
    w_l, w_w = 1 / sz_l**2, 1 / sz_w**2
    z = (w_l * z_l + w_w * z_w) / (w_l + w_w)
    sz = math.sqrt(1 / (w_l + w_w))
    mismatch = abs(z_l - z_w) / math.hypot(sz_l, sz_w)
    sz = max(sz, abs(z_l - z_w) / 2.0)  # the two sizes must agree; if not, say so in sigma
    return _SideDepth(mismatch <= o.max_size_mismatch, z, sz, mismatch, z_l, z_w, d_long, d_short, long_i,
                      offsets, offsets_sil)


def _size_result(ol: _Outline, fits: list[tuple[np.ndarray, float, float, int]], sd: _SideDepth,
                 n_points: list[int], corners_n: np.ndarray, centre_n: np.ndarray, proj: np.ndarray,
                 camera: CameraModel, o: SizeOptions) -> SizeDepthResult:
    """The result of a target whose four sides gave a depth: ``corners_n`` / ``centre_n`` in
    normalised coordinates, ``proj`` the corners, the outline (8 points a side: distortion bends
    it) and the centre projected to distorted pixels (``n_points``: the final pass's points on
    each side)."""
    import cv2

    rx0, ry0 = ol.rx0, ol.ry0
    # the long side's direction: along the sides of the pair that is d_short apart
    nl = fits[1 - sd.long_i][0]
    angle = (math.degrees(math.atan2(-nl[0], nl[1])) + 90.0) % 180.0 - 90.0
    corners_px, outline, ctr_px = proj[:4], proj[4:-1], proj[-1]
    top = np.zeros(ol.roi.shape, np.uint8)
    cv2.fillPoly(top, [np.round((outline - [rx0, ry0]) * 16).astype(np.int32)], 255, shift=4)
    f_scale = float(camera.fx)
    return SizeDepthResult(
        sd.ok, float(sd.z), float(sd.sigma), (float(ctr_px[0]), float(ctr_px[1])), corners_px,
        sd.d_long * f_scale, sd.d_short * f_scale, float(sd.z_l), float(sd.z_w), float(angle), top, (rx0, ry0),
        "" if sd.ok else f"the two sizes disagree ({sd.z_l:.1f} vs {sd.z_w:.1f} mm)",
        {"mismatch_sigma": float(sd.mismatch), "points": n_points,
         "centre_norm": (float(centre_n[0]), float(centre_n[1])), "mode": o.mode,
         "offsets_silhouette": [round(v, 6) for v in sd.offsets_sil], "offsets": [round(v, 6) for v in sd.offsets],
         "normals": [[round(float(v), 5) for v in f[0]] for f in fits],
         "lines": [(f[0], f[1]) for f in fits]},
    )


def outline_centre(result: SizeDepthResult, depth_mm: float, camera: CameraModel,
                   options: SizeOptions | None = None) -> tuple[tuple[float, float] | None, float, str]:
    """The top face's centre from the sides the fit found, given its depth from another cue.

    For a fit that gave no depth of its own (a side not found, e.g. hidden by a taller
    neighbour, or the two sizes disagreeing) the region's centroid is no substitute: it includes
    the wall sliver and any occlusion, millimetres off. Per axis: with both sides, the midpoint,
    and the gap's difference from the known size at ``depth_mm`` bounds the error (half of it);
    with one side, that side moved inwards by half the known size. Returns (centre in distorted
    pixels or None, the bound in mm, reason when None).
    """
    o = options or SizeOptions()
    lines = result.extras.get("lines")
    if not lines or not math.isfinite(depth_mm) or depth_mm <= 0:
        return None, math.inf, "no sides of the top face found"
    axes = [(lines[0], lines[2]), (lines[1], lines[3])]
    if any(a is None and b is None for a, b in axes):
        return None, math.inf, "two opposite sides of the top face not found"
    gaps = [a[1] + b[1] if a is not None and b is not None else None for a, b in axes]
    dims = sorted((o.length_mm, o.width_mm), reverse=True)
    if gaps[0] is not None and gaps[1] is not None:
        long_i = 0 if gaps[0] > gaps[1] else 1
    else:  # one complete pair: its gap says which size it is
        k = 0 if gaps[0] is not None else 1
        g_mm = float(gaps[k]) * depth_mm  # type: ignore[arg-type]
        long_i = k if abs(g_mm - dims[0]) < abs(g_mm - dims[1]) else 1 - k
    rows, rhs = [], []
    err = 0.0
    for i, (a, b) in enumerate(axes):
        half = 0.5 * (dims[0] if i == long_i else dims[1]) / depth_mm
        if a is not None and b is not None:
            # n_a . x = a_a, n_b . x = a_b with n_b ~ -n_a: the mid-line n . x = (a_a - a_b) / 2
            rows.append(0.5 * (a[0] - b[0]))
            rhs.append(0.5 * (a[1] - b[1]))
            err = max(err, 0.5 * abs((a[1] + b[1]) * depth_mm - 2 * half * depth_mm))
        else:
            n, off = (a if a is not None else b)  # type: ignore[misc]
            rows.append(n)
            rhs.append(off - half)
    m = np.vstack(rows)
    if abs(np.linalg.det(m)) < 0.5:  # the sides must be roughly perpendicular
        return None, math.inf, "top-face sides not perpendicular"
    c_n = np.linalg.solve(m, np.asarray(rhs))
    c_px = _project_n(camera, c_n[None])[0]
    return (float(c_px[0]), float(c_px[1])), float(err), ""


def _offsets(search_px: float, o: SizeOptions) -> np.ndarray:
    """Sample offsets along a normal, -search_px..search_px in ``edge_step_px`` steps."""
    return np.arange(-search_px, search_px + 1e-9, o.edge_step_px)


def _profiles(roi: np.ndarray, base: np.ndarray, nvec: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """Grey profiles (one row per point) of ``roi`` sampled at ``base + offs * nvec`` (N x 2 each)."""
    import cv2

    # x and y apart (one N x M x 2 array and its strided slices cost twice as much)
    sx = (base[:, 0, None] + offs[None, :] * nvec[:, 0, None]).astype(np.float32)
    sy = (base[:, 1, None] + offs[None, :] * nvec[:, 1, None]).astype(np.float32)
    return cv2.remap(roi, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def _edge_steps(prof: np.ndarray, base: np.ndarray, nv: np.ndarray, offs: np.ndarray, o: SizeOptions,
                contrast: np.ndarray, *, aggregate: bool,
                groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel falling-edge points on the profiles ``prof`` (rows of :func:`_profiles`, taken at
    ``base`` along ``nv``; ``contrast`` per row). Returns the points and their rows.

    Which step: ``top_edge`` mode the first strong one going outwards (the top face's own edge),
    ``silhouette`` the last (onto the table). ``aggregate``: locate the step on the profile
    averaged along the side, then take each point's step nearest to it (within a pixel); with
    ``groups`` (one side index per row, sides contiguous) every side is averaged on its own,
    all in one call. Sub-pixel position: the centroid of the step's gradient over +-1 px (a
    parabola through the peak is quantised on axis-aligned edges: bilinear profiles have a
    piecewise-constant derivative). Rows are independent, so the sides of several targets
    (each with its own contrast) go through one call.
    """
    import cv2

    der = np.diff(prof, axis=1) / o.edge_step_px  # falling edge: object (bright) -> outside (dark)
    strength = (0.12 if o.mode == "top_edge" else 0.2) * contrast
    win = int(round(1.0 / o.edge_step_px))
    ncol = der.shape[1]
    none = (np.zeros((0, 2)), np.zeros(0, np.intp))
    if aggregate:
        grp = np.zeros(len(der), np.intp) if groups is None else groups
        starts = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])
        means = np.add.reduceat(der, starts, axis=0) / np.diff(np.r_[starts, len(der)])[:, None]
        # each side's mean smoothed by [1/4, 1/2, 1/4] (np.convolve's "same", the same sums in
        # the same order), then its strong local minima: the first (or last) sets the window
        pad = np.zeros((len(means), ncol + 2))
        pad[:, 1:-1] = means
        smooth = pad[:, :-2] * 0.25 + pad[:, 1:-1] * 0.5 + pad[:, 2:] * 0.25
        mid = smooth[:, 1:-1]
        strong = (mid < -strength[starts][:, None]) & (mid <= smooth[:, :-2]) & (mid < smooth[:, 2:])
        at = 1 + (np.argmax(strong, axis=1) if o.mode == "top_edge"
                  else ncol - 3 - np.argmax(strong[:, ::-1], axis=1))
        lo_g = np.where(strong.any(axis=1), np.maximum(1, at - win), -1)
        if (lo_g < 0).all():
            return none
        seg_of = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(der)]))
        lo_r = lo_g[seg_of]
        span = np.arange(2 * win + 1)
        cols_w = np.clip(np.maximum(lo_r, 0)[:, None] + span[None, :], 0, ncol - 2)
        i = cols_w[np.arange(len(der)), np.argmin(der[np.arange(len(der))[:, None], cols_w], axis=1)]
        i = np.where(lo_r < 0, 0, i)  # a side with no step on its mean profile: no points
    else:
        sm = cv2.GaussianBlur(der, (5, 1), 0)  # along the profile only
        is_min = np.zeros_like(sm, dtype=bool)
        is_min[:, 1:-1] = ((sm[:, 1:-1] <= sm[:, :-2]) & (sm[:, 1:-1] < sm[:, 2:])
                           & (sm[:, 1:-1] < -strength[:, None]))
        has = is_min.any(axis=1)
        first = np.argmax(is_min, axis=1)
        last = ncol - 1 - np.argmax(is_min[:, ::-1], axis=1)
        i = np.where(has, first if o.mode == "top_edge" else last, 0)
    good = (-der[np.arange(len(i)), i] > 0.1 * contrast) & (i > 0) & (i < ncol - 1)
    if not good.any():
        return none
    ii = i[good]
    rows = np.nonzero(good)[0]
    j = np.arange(-win, win + 1)
    cols = np.clip(ii[:, None] + j[None, :], 0, ncol - 1)
    g = np.maximum(0.0, -der[rows[:, None], cols] - 0.1 * contrast[rows, None])
    gsum = g.sum(axis=1)
    ok_g = gsum > 0
    pos = offs[cols[:, win]] + 0.5 * o.edge_step_px  # the derivative sits between samples
    pos[ok_g] = (np.sum(g * (offs[cols] + 0.5 * o.edge_step_px), axis=1) / np.where(ok_g, gsum, 1.0))[ok_g]
    return base[rows] + pos[:, None] * nv[rows], rows


def _project_n(camera: CameraModel, pts_n: np.ndarray) -> np.ndarray:
    """Normalised coordinates (N x 2) to distorted pixels."""
    return camera.project(np.column_stack([pts_n, np.ones(len(pts_n))]))
