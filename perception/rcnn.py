"""The detector, R-CNN style (``kind: rcnn``): region proposals, a small CNN per region, masks.

1. Proposals from the image, classical: the table is dark and matte, the objects light, so a
   brightness threshold (Otsu on V) gives the object regions; touching objects merge, so each
   region is also cut along its strong internal edges (the seams between touching objects) and
   re-grown by a watershed, and the classical detector's known-size grid split is added. Every
   candidate is a mask.
2. Each proposal is cropped around its centroid at a fixed scale (so the network sees absolute
   size: a merged pair of covers is twice as big as one), with the proposal's mask as a fourth
   channel (which region is meant), resized to ``crop_px``.
3. A small CNN as the paper's (three convolution + pooling stages, 5x5, 5x5 and 3x3 kernels)
   scores junction_box_cover / non_target / background; the softmax is the confidence.
4. Overlapping detections are suppressed by mask IoU (highest confidence first); each kept one
   carries regionprops of its mask (centroid, area, perimeter, orientation, contour).

Thresholds: 0.85 (the paper), 0.86 for a blurred capture (the paper's method 3), configurable.
No torchvision: it does not work with this CPU torch build; the CNN is plain ``torch.nn``.
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.cv_threads import opencv_single_threaded
from perception.orientation import region_props
from perception.types import NON_TARGET, TARGET, Detection

CLASSES = (TARGET, NON_TARGET, "background")
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector.pt"


class RcnnOptions(BaseModel):
    """Options of the R-CNN-style detector."""

    model_config = ConfigDict(extra="forbid")

    weights_path: str | None = Field(None, description="None = the packaged perception/weights/detector.pt")
    threshold: float = Field(0.85, ge=0.0, le=1.0, description="the paper's confidence threshold")
    blurred_threshold: float = Field(0.86, ge=0.0, le=1.0, description="method 3 (blurred capture)")
    crop_px: int = Field(32, ge=16, le=128)
    window_px: int = Field(128, ge=32, le=512, description="fixed-scale crop window around a proposal")
    nms_iou: float = Field(0.5, gt=0.0, le=1.0)
    conflict_overlap: float = Field(0.2, gt=0.0, le=1.0, description="kept detections overlapping by more "
                                    "(of the smaller) are flagged extras['conflict']: not one object each")
    min_area_px: float = Field(1200.0, ge=10.0)
    max_area_px: float = Field(80000.0, gt=100.0)
    value_threshold: int | None = Field(None, ge=1, le=254, description="fixed V threshold; None = Otsu")
    edge_low: int = Field(40, ge=1, le=500)
    edge_high: int = Field(110, ge=1, le=1000)
    classical_proposals: bool = Field(False, description="add the classical detector's split pieces")
    split_min_area_px: float = Field(9000.0, ge=0.0, description="regions this big are also cut into pieces")
    seam_valley_fraction: float = Field(0.06, gt=0.0, le=1.0, description="black-hat seam depth / region level")
    batch: int = Field(64, ge=1, le=1024)
    threads: int = Field(1, ge=1, le=64, description="torch threads; 1 avoids spin-wait fights with BLAS/OpenCV threads on 2 cores")


def build_net(crop_px: int = 32, n_classes: int = 3) -> Any:
    """The CNN: three conv + max-pool stages (5x5, 5x5, 3x3), then two fully connected layers."""
    import torch
    from torch import nn

    class SmallRcnn(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.features = nn.Sequential(
                nn.Conv2d(4, 16, 5, padding=2), nn.BatchNorm2d(16), nn.ReLU(inplace=True), nn.MaxPool2d(2),
                nn.Conv2d(16, 32, 5, padding=2), nn.BatchNorm2d(32), nn.ReLU(inplace=True), nn.MaxPool2d(2),
                nn.Conv2d(32, 64, 3, padding=1), nn.BatchNorm2d(64), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            )
            side = crop_px // 8
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * side * side, 128), nn.ReLU(inplace=True),
                                      nn.Dropout(0.3), nn.Linear(128, n_classes))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(self.features(x))

    return SmallRcnn()


@dataclass
class Proposal:
    """A candidate region: a tight ROI mask (bool) at ``(x0, y0)`` in the image, and its source.

    Masks stay ROI-sized: full-image masks made every IoU, crop and regionprop scan 300 k pixels.
    """

    roi: np.ndarray  # h x w bool, tight around the region
    x0: int
    y0: int
    source: str  # "region" | "seam" | "classical" | "truth"
    image_shape: tuple[int, int] = (0, 0)

    @classmethod
    def from_local(cls, local: np.ndarray, x0: int, y0: int, source: str,
                   image_shape: tuple[int, ...]) -> Proposal | None:
        """Tighten a local mask to its bounding box (None when empty)."""
        import cv2

        m = np.asarray(local, bool)
        bx, by, bw, bh = cv2.boundingRect(m.astype(np.uint8))
        if bw == 0 or bh == 0:
            return None
        return cls(m[by:by + bh, bx:bx + bw], x0 + bx, y0 + by, source, (int(image_shape[0]), int(image_shape[1])))

    @classmethod
    def from_mask(cls, mask: np.ndarray, source: str = "truth") -> Proposal | None:
        """From a full-image mask."""
        return cls.from_local(mask, 0, 0, source, mask.shape)

    def bbox(self) -> tuple[int, int, int, int]:
        """x0, y0, x1, y1 (exclusive)."""
        return self._box

    @functools.cached_property
    def _box(self) -> tuple[int, int, int, int]:  # once: every pairwise overlap test asks for it
        return (self.x0, self.y0, self.x0 + self.roi.shape[1], self.y0 + self.roi.shape[0])

    @functools.cached_property
    def area(self) -> int:
        """Pixels in the region (counted once: the ROI is not changed after construction)."""
        return int(np.count_nonzero(self.roi))

    @property
    def mask(self) -> np.ndarray:
        """The full-image mask (allocates; for training and tests)."""
        out = np.zeros(self.image_shape, bool)
        h, w = self.roi.shape
        out[self.y0:self.y0 + h, self.x0:self.x0 + w] = self.roi
        return out


def proposal_iou(a: Proposal, b: Proposal) -> float:
    """Mask IoU of two proposals (only their boxes' overlap is scanned)."""
    inter = _intersection(a, b)
    if inter == 0:
        return 0.0
    return inter / float(a.area + b.area - inter)


def propose(image: np.ndarray, options: RcnnOptions | None = None) -> list[Proposal]:
    """Candidate object regions (ROI masks) of a BGR image; see the module docstring."""
    import cv2

    o = options or RcnnOptions()
    shape = image.shape[:2]
    # HSV's value channel, max(B, G, R), without the hue and saturation (a third of the cost)
    b, g, r = cv2.split(image)
    v = cv2.GaussianBlur(cv2.max(cv2.max(b, g), r), (5, 5), 0)
    if o.value_threshold is None:
        thr, fg = cv2.threshold(v, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        if thr < 40:  # an almost uniform image: Otsu splits noise
            return []
    else:
        _, fg = cv2.threshold(v, o.value_threshold, 255, cv2.THRESH_BINARY)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    # Grana's block-based labelling: the same labels as the default (Spaghetti) one, but its
    # statistics pass is 2.5 x faster on a whole frame (0.8 vs 2 ms, one thread)
    n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(fg, 8, cv2.CV_32S, cv2.CCL_GRANA)
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    k3 = np.ones((3, 3), np.uint8)
    out: list[Proposal] = []
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if area < o.min_area_px or area > 3 * o.max_area_px:
            continue
        x, y, w, h = (int(stats[i, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        region = _fill_holes(labels[y:y + h, x:x + w] == i)
        if area <= o.max_area_px:
            p = Proposal.from_local(region, x, y, "region", shape)
            if p is not None:
                out.append(p)
        # seams: cut the region along its internal edges, keep the big cores, grow them back
        # (edges only inside this region's box, padded so the blur sees its context)
        px0, py0, px1, py1 = max(0, x - 2), max(0, y - 2), min(shape[1], x + w + 2), min(shape[0], y + h + 2)
        e_roi = cv2.Canny(cv2.GaussianBlur(gray[py0:py1, px0:px1], (3, 3), 0), o.edge_low, o.edge_high)
        edges = e_roi[y - py0:y - py0 + h, x - px0:x - px0 + w]
        cut_b = region & ~(cv2.dilate(edges, k3) > 0)
        cut = cv2.erode(cut_b.astype(np.uint8), k3)
        m, cl, cst, _ = cv2.connectedComponentsWithStats(cut, connectivity=4)
        cores = [j for j in range(1, m) if cst[j, cv2.CC_STAT_AREA] >= 0.25 * o.min_area_px]
        if len(cores) >= 2:
            markers = np.zeros(region.shape, np.int32)
            for k, j in enumerate(cores, start=1):
                markers[cl == j] = k
            markers[~region] = len(cores) + 1  # the table
            roi = np.ascontiguousarray(image[y:y + h, x:x + w])
            ws = cv2.watershed(roi, markers)
            for k in range(1, len(cores) + 1):
                piece = _fill_holes(ws == k)
                if o.min_area_px <= np.count_nonzero(piece) <= o.max_area_px:
                    p = Proposal.from_local(piece, x, y, "seam", shape)
                    if p is not None:
                        out.append(p)
        if area >= o.split_min_area_px:  # big enough to be two or three touching objects
            for piece in _seam_valley_pieces(gray[y:y + h, x:x + w], region, o) + _size_split_pieces(region):
                a = np.count_nonzero(piece)
                if o.min_area_px <= a <= o.max_area_px:
                    p = Proposal.from_local(piece, x, y, "split", shape)
                    if p is not None:
                        out.append(p)
    if o.classical_proposals:
        from perception.classical import ClassicalDetector

        for d in ClassicalDetector({"min_confidence": 0.0, "min_area_px": o.min_area_px}).detect(image):
            if d.contour_px is None or not d.extras.get("split"):
                continue
            c = np.round(d.contour_px).astype(np.int32)
            cx0, cy0 = max(0, int(c[:, 0].min())), max(0, int(c[:, 1].min()))
            cx1, cy1 = min(shape[1], int(c[:, 0].max()) + 1), min(shape[0], int(c[:, 1].max()) + 1)
            if cx1 <= cx0 or cy1 <= cy0:
                continue
            mk = np.zeros((cy1 - cy0, cx1 - cx0), np.uint8)
            cv2.fillPoly(mk, [c - [cx0, cy0]], 1)
            p = Proposal.from_local(mk > 0, cx0, cy0, "classical", shape)
            if p is not None:
                out.append(p)
    return _dedupe(out)


def _seam_valley_pieces(gray_roi: np.ndarray, region: np.ndarray, o: RcnnOptions) -> list[np.ndarray]:
    """Pieces of a region cut along its thin dark lines (black-hat): the faint seam between two
    touching objects of one colour, which the edge cut misses when the capture is soft."""
    import cv2

    bh = cv2.morphologyEx(gray_roi, cv2.MORPH_BLACKHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9)))
    inner = cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    vals = gray_roi[inner]
    if vals.size == 0:
        return []
    thr = max(6.0, o.seam_valley_fraction * float(np.median(vals)))
    cut: np.ndarray = (region & ~(bh > thr)).astype(np.uint8)
    cut = cv2.erode(cut, np.ones((5, 5), np.uint8))
    m, cl, cst, _ = cv2.connectedComponentsWithStats(cut, connectivity=4)
    cores = [j for j in range(1, m) if cst[j, cv2.CC_STAT_AREA] >= 0.25 * o.min_area_px]
    if len(cores) < 2:
        return []
    markers = np.zeros(region.shape, np.int32)
    for k, j in enumerate(cores, start=1):
        markers[cl == j] = k
    markers[~region] = len(cores) + 1
    ws = cv2.watershed(cv2.cvtColor(gray_roi, cv2.COLOR_GRAY2BGR), markers)
    return [_fill_holes(ws == k) for k in range(1, len(cores) + 1)]


def _size_split_pieces(region: np.ndarray) -> list[np.ndarray]:
    """Known-size cuts of a region that may hold touching objects in a row: across its long axis
    at the middle, at thirds, and one short side's length from either end (a square block next
    to another). The CNN decides which pieces are objects."""
    import cv2

    cs, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return []
    (cx, cy), (rw, rh), ang = cv2.minAreaRect(max(cs, key=cv2.contourArea))
    length, width = (rw, rh) if rw >= rh else (rh, rw)
    a = math.radians(ang if rw >= rh else ang + 90.0)
    u = np.array([math.cos(a), math.sin(a)])  # the long axis
    v = np.array([-u[1], u[0]])
    if length < 1.4 * width:  # one object, or a 2 x 2 block: nothing to cut in a row
        return []
    cuts = sorted({0.5, width / length, 1.0 - width / length} | ({1 / 3, 2 / 3} if length > 2.5 * width else set()))
    out = []
    c0 = np.array([cx, cy]) - u * length / 2.0
    for lo_f, hi_f in [(0.0, c) for c in cuts] + [(c, 1.0) for c in cuts] + (
            [(1 / 3, 2 / 3)] if length > 2.5 * width else []):
        if hi_f - lo_f < 0.2:
            continue
        p0, p1 = c0 + u * lo_f * length, c0 + u * hi_f * length
        quad = np.array([p0 - v * width, p1 - v * width, p1 + v * width, p0 + v * width])
        strip = np.zeros(region.shape, np.uint8)
        cv2.fillPoly(strip, [np.round(quad * 16).astype(np.int32)], 1, shift=4)
        out.append(region & (strip > 0))
    return out


def _intersection(a: Proposal, b: Proposal) -> int:
    ax0, ay0, ax1, ay1 = a.bbox()
    bx0, by0, bx1, by1 = b.bbox()
    x0, y0, x1, y1 = max(ax0, bx0), max(ay0, by0), min(ax1, bx1), min(ay1, by1)
    if x1 <= x0 or y1 <= y0:
        return 0
    return int(np.count_nonzero(a.roi[y0 - ay0:y1 - ay0, x0 - ax0:x1 - ax0] & b.roi[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0]))


def overlap_of_smaller(a: Proposal, b: Proposal) -> float:
    """Intersection over the smaller region's area (1 = one lies inside the other)."""
    inter = _intersection(a, b)
    return inter / float(max(1, min(a.area, b.area))) if inter else 0.0


def region_aspect(p: Proposal) -> float:
    """Long / short side of the region's minimum-area rectangle."""
    import cv2

    cs, _ = cv2.findContours(p.roi.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return math.inf
    (_, _), (w, h), _ = cv2.minAreaRect(max(cs, key=cv2.contourArea))
    return max(w, h) / max(1e-6, min(w, h))


def _cover_fraction(region: Proposal, pieces: list[Proposal]) -> float:
    """Fraction of ``region`` covered by the union of ``pieces``."""
    x0, y0, x1, y1 = region.bbox()
    cover = np.zeros(region.roi.shape, bool)
    for q in pieces:
        qx0, qy0, qx1, qy1 = q.bbox()
        sx0, sy0, sx1, sy1 = max(x0, qx0), max(y0, qy0), min(x1, qx1), min(y1, qy1)
        if sx1 > sx0 and sy1 > sy0:
            cover[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] |= q.roi[sy0 - qy0:sy1 - qy0, sx0 - qx0:sx1 - qx0]
    return np.count_nonzero(cover & region.roi) / float(max(1, region.area))


def _best_disjoint_pair(region: Proposal, props: list[Proposal], inside: list[int], ok: list[bool]) -> tuple[list[int], float]:
    """The two disjoint plausible pieces that cover ``region`` (at least 75 %) best, scored by
    coverage x equality of their areas (touching objects of one kind are of about one size);
    ([], 0) when no pair covers it."""
    best: list[int] = []
    best_score = 0.0
    cand = [j for j in inside if ok[j]]
    for a_i, a in enumerate(cand):
        for b in cand[a_i + 1:]:
            pa, pb = props[a], props[b]
            eq = min(pa.area, pb.area) / max(pa.area, pb.area)
            if eq <= best_score or overlap_of_smaller(pa, pb) >= 0.1:
                continue
            cov = _cover_fraction(region, [pa, pb])
            if cov >= 0.75 and cov * eq > best_score:
                best, best_score = [a, b], cov * eq
    return best, best_score


def _split_score(region: Proposal, props: list[Proposal], idx: list[int]) -> float:
    """Coverage x equality of areas of a set of pieces of ``region``."""
    areas = [props[j].area for j in idx]
    if len(areas) < 2:
        return 0.0
    return _cover_fraction(region, [props[j] for j in idx]) * min(areas) / max(areas)


def resolve_nesting(props: list[Proposal], items: list[Any], shape_ok: list[bool] | None = None,
                    pair_search: list[bool] | None = None) -> list[Any]:
    """Objects on the table do not overlap in the top view, so nested detections are resolved
    before NMS: a region holding two or more disjoint detected pieces of a plausible shape that
    together cover it is a merge of touching objects (the region goes, the pieces stay); a
    region of a plausible shape holding pieces that do not cover it is one object and the pieces
    are its fragments (they go); a region of an implausible shape (``shape_ok`` False: e.g. a
    cover and a half of its neighbour) holding a piece goes. Order is kept.

    The pieces are chosen greedily, largest first. That can take a piece reaching into the
    neighbour and so block the right split (two touching blocks stayed one detection); for
    regions with ``pair_search`` True the best covering disjoint pair is tried when the greedy
    choice fails. The detector sets it for non-targets only: a wrong split of a block costs
    nothing (it is never picked, and the pieces stay obstacles), a wrong split of a cover would
    be a pick at a wrong place."""
    n = len(props)
    areas = [p.area for p in props]
    ok = shape_ok if shape_ok is not None else [True] * n
    drop = [False] * n
    chosen = [False] * n  # pieces of a merge: separate objects, never another region's fragments
    # top-down: the largest region decides first; a region already dropped decides nothing
    for i in sorted(range(n), key=lambda i: -areas[i]):
        if drop[i]:
            continue
        inside = [j for j in range(n) if j != i and areas[j] < 0.8 * areas[i]
                  and _intersection(props[j], props[i]) > 0.8 * areas[j]]
        if not inside:
            continue
        # the pieces of a merge are separate objects: keep a mutually disjoint set of plausible
        # pieces, largest first (ordering by confidence picks the two halves of one cover)
        disjoint: list[int] = []
        for j in sorted(inside, key=lambda j: -areas[j]):
            if ok[j] and all(overlap_of_smaller(props[j], props[k]) < 0.2 for k in disjoint):
                disjoint.append(j)
        merged = len(disjoint) >= 2 and _cover_fraction(props[i], [props[j] for j in disjoint]) >= 0.75
        if pair_search is not None and pair_search[i]:
            # pieces of the same kind only (pair_search marks the non-targets)
            pair, score = _best_disjoint_pair(props[i], props, inside,
                                              [a and b for a, b in zip(ok, pair_search, strict=True)])
            if pair and (not merged or score > _split_score(props[i], props, disjoint)):
                disjoint, merged = pair, True
        if merged:
            drop[i] = True
            for j in inside:  # alternative cuts overlapping the chosen pieces are fragments
                if j in disjoint:
                    chosen[j] = True
                elif not chosen[j]:
                    drop[j] = True
            continue
        if not ok[i]:
            drop[i] = True
            continue
        for j in inside:
            if not chosen[j]:
                drop[j] = True
    return [it for it, d in zip(items, drop, strict=True) if not d]


def _union(a: Proposal, b: Proposal) -> Proposal:
    ax0, ay0, ax1, ay1 = a.bbox()
    bx0, by0, bx1, by1 = b.bbox()
    x0, y0, x1, y1 = min(ax0, bx0), min(ay0, by0), max(ax1, bx1), max(ay1, by1)
    m = np.zeros((y1 - y0, x1 - x0), bool)
    m[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] |= a.roi
    m[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0] |= b.roi
    return Proposal(m, x0, y0, "union", a.image_shape)


def _resplit_conflicts(kept: list[Any], cands: list[Any], overlap: float) -> list[Any]:
    """Two kept detections that overlap (objects cannot) are two objects split at the wrong place:
    replace them by the two disjoint candidates that together cover their union best, the most
    equal pair first (touching objects of one kind are of one size). Items: (conf, k, prop, i)."""
    out = list(kept)
    changed = True
    while changed:
        changed = False
        for ai in range(len(out)):
            for bi in range(ai + 1, len(out)):
                a, b = out[ai], out[bi]
                if overlap_of_smaller(a[2], b[2]) <= overlap:
                    continue
                u = _union(a[2], b[2])
                ua = u.area
                pieces = [c for c in cands if c is not a and c is not b and c[2].area < 0.8 * ua
                          and _intersection(c[2], u) > 0.85 * c[2].area]
                best, best_score = None, 0.0
                for i in range(len(pieces)):
                    for j in range(i + 1, len(pieces)):
                        p1, p2 = pieces[i][2], pieces[j][2]
                        if overlap_of_smaller(p1, p2) >= 0.1:
                            continue
                        if _intersection(p1, u) + _intersection(p2, u) < 0.85 * ua:
                            continue
                        score = min(p1.area, p2.area) / max(p1.area, p2.area)
                        if score > best_score:
                            best, best_score = (pieces[i], pieces[j]), score
                if best is not None:
                    rest = [o for k, o in enumerate(out) if k not in (ai, bi)]
                    if all(overlap_of_smaller(x[2], r[2]) <= overlap for x in best for r in rest):
                        out = rest + list(best)
                        changed = True
                        break
            if changed:
                break
    out.sort(key=lambda c: -c[0])
    return out


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    import cv2

    m = mask.astype(np.uint8)
    cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros_like(m)
    if cs:
        cv2.drawContours(out, [max(cs, key=cv2.contourArea)], -1, 1, thickness=-1)
    return out > 0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks."""
    inter = np.logical_and(a, b).sum()
    if inter == 0:
        return 0.0
    return float(inter / np.logical_or(a, b).sum())


def _dedupe(props: list[Proposal], iou: float = 0.9) -> list[Proposal]:
    keep: list[Proposal] = []
    for p in props:
        if all(proposal_iou(p, q) < iou for q in keep):
            keep.append(p)
    return keep


def crops(image: np.ndarray, props: list[Proposal] | list[np.ndarray], *, crop_px: int = 32,
          window_px: int = 128, layout: str = "nchw") -> np.ndarray:
    """N x 4 x crop x crop float32 (``layout="nhwc"``: N x crop x crop x 4): BGR (0..1) and the
    proposal's mask, a square window centred on the proposal's box, area-resampled.

    The window is at least ``window_px`` wide (fixed scale: the network sees absolute size) and
    1.15 x the box's longer side. Full-image masks are accepted too (converted to proposals).
    """
    import cv2

    h, w = image.shape[:2]
    bgr = image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    out = np.zeros((len(props), crop_px, crop_px, 4), np.float32)
    for i, p in enumerate(props):
        q = p if isinstance(p, Proposal) else Proposal.from_mask(np.asarray(p, bool))
        if q is None:
            continue
        bx0, by0, bx1, by1 = q.bbox()
        side = int(math.ceil(max(float(window_px), 1.15 * max(bx1 - bx0, by1 - by0))))
        wx0 = int(round((bx0 + bx1) / 2.0 - side / 2.0))
        wy0 = int(round((by0 + by1) / 2.0 - side / 2.0))
        win = np.zeros((side, side, 4), np.uint8)
        sx0, sy0, sx1, sy1 = max(0, wx0), max(0, wy0), min(w, wx0 + side), min(h, wy0 + side)
        rh, rw = q.roi.shape
        if bgr:  # whole 4-channel pixels: a numpy copy into 3 of 4 channels was most of a crop's time
            if sx1 > sx0 and sy1 > sy0:
                win[sy0 - wy0:sy1 - wy0, sx0 - wx0:sx1 - wx0] = cv2.cvtColor(image[sy0:sy1, sx0:sx1], cv2.COLOR_BGR2BGRA)
            alpha = np.zeros((side, side), np.uint8)
            alpha[by0 - wy0:by0 - wy0 + rh, bx0 - wx0:bx0 - wx0 + rw] = q.roi.view(np.uint8) * 255
            cv2.insertChannel(alpha, win, 3)
        else:
            if sx1 > sx0 and sy1 > sy0:
                win[sy0 - wy0:sy1 - wy0, sx0 - wx0:sx1 - wx0, :3] = image[sy0:sy1, sx0:sx1]
            win[by0 - wy0:by0 - wy0 + rh, bx0 - wx0:bx0 - wx0 + rw, 3] = q.roi.view(np.uint8) * 255
        out[i] = cv2.resize(win, (crop_px, crop_px), interpolation=cv2.INTER_AREA)
    out *= 1.0 / 255.0
    return out if layout == "nhwc" else np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def detection_from_mask(mask: np.ndarray, class_name: str, confidence: float, *,
                        offset_xy: tuple[int, int] = (0, 0), **extras: Any) -> Detection:
    """A Detection with the regionprops of a mask (an ROI mask at ``offset_xy``, or a full one)."""
    p = region_props(mask)
    ox, oy = offset_xy
    cx, cy = p["centroid_px"]
    bx0, by0, bx1, by1 = p["box_px"]
    return Detection(class_name=class_name, confidence=float(confidence), box_px=(bx0 + ox, by0 + oy, bx1 + ox, by1 + oy),
                     centroid_px=(cx + ox, cy + oy), area_px=p["area_px"], perimeter_px=p["perimeter_px"],
                     orientation_deg=p["orientation_deg"], major_px=p["major_px"], minor_px=p["minor_px"],
                     contour_px=p["contour_px"] + [ox, oy], extras=dict(extras))


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file (for logs: which model decided)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class WeightsError(RuntimeError):
    """The detector's weights file is missing, unreadable or does not fit the options."""


def inference_net(net: Any) -> Any:
    """An eval-mode copy of ``net`` for inference: batch norm folded into the convolutions,
    channels-last memory (the crops are built NHWC, so no transpose copy)."""
    import copy

    import torch
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    net = copy.deepcopy(net).eval()
    layers = list(net.features)
    fused: list[Any] = []
    i = 0
    while i < len(layers):
        if (isinstance(layers[i], torch.nn.Conv2d) and i + 1 < len(layers)
                and isinstance(layers[i + 1], torch.nn.BatchNorm2d)):
            fused.append(fuse_conv_bn_eval(layers[i], layers[i + 1]))
            i += 2
        else:
            fused.append(layers[i])
            i += 1
    net.features = torch.nn.Sequential(*fused)
    return net.to(memory_format=torch.channels_last)


class RcnnDetector:
    """Proposals + CNN + mask NMS (see the module docstring). Loads its weights lazily."""

    Options = RcnnOptions

    def __init__(self, options: RcnnOptions | dict[str, Any] | None = None) -> None:
        self.opt = options if isinstance(options, RcnnOptions) else RcnnOptions.model_validate(options or {})
        self._net: Any = None
        self.weights_sha256: str | None = None

    def _load(self) -> Any:
        if self._net is None:
            import torch

            path = Path(self.opt.weights_path) if self.opt.weights_path else DEFAULT_WEIGHTS
            if not path.is_file():
                raise WeightsError(f"detector weights not found at {path}: run `monopick train-detector`")
            try:
                blob = torch.load(path, map_location="cpu", weights_only=False)
                cfg = blob.get("config", {})
                crop = int(cfg.get("crop_px", self.opt.crop_px))
                if crop != self.opt.crop_px:
                    raise WeightsError(f"weights at {path} were trained at crop_px={crop}, options say {self.opt.crop_px}")
                net = build_net(self.opt.crop_px, len(CLASSES))
                net.load_state_dict(blob["state_dict"])
            except WeightsError:
                raise
            except Exception as e:  # a truncated / foreign file: say which, not a pickle traceback
                raise WeightsError(f"detector weights at {path} are unreadable or corrupt ({type(e).__name__}: {e})") from e
            torch.set_num_threads(self.opt.threads)
            self._net = inference_net(net)
            self.weights_sha256 = file_sha256(path)
        return self._net

    def set_net(self, net: Any) -> None:
        """Use an in-memory network (training, tests)."""
        import torch

        torch.set_num_threads(self.opt.threads)
        self._net = inference_net(net)

    def scores(self, image: np.ndarray, props: list[Proposal] | list[np.ndarray]) -> np.ndarray:
        """N x 3 class probabilities for proposals (or full-image masks)."""
        import torch

        net = self._load()
        if not len(props):
            return np.zeros((0, len(CLASSES)), np.float32)
        x = crops(image, props, crop_px=self.opt.crop_px, window_px=self.opt.window_px, layout="nhwc")
        xt = torch.from_numpy(x).permute(0, 3, 1, 2)  # NCHW view of NHWC memory = channels_last
        probs = []
        with torch.inference_mode():
            for i in range(0, len(x), self.opt.batch):
                probs.append(torch.softmax(net(xt[i:i + self.opt.batch]), dim=1).numpy())
        return np.concatenate(probs)

    def detect(self, image: np.ndarray, *, blurred: bool = False) -> list[Detection]:
        """Detections above the threshold (0.86 when ``blurred``: the paper's method 3).

        OpenCV runs on one thread meanwhile (:mod:`perception.cv_threads`: small images)."""
        with opencv_single_threaded():
            return self._detect(image, blurred=blurred)

    def _detect(self, image: np.ndarray, *, blurred: bool) -> list[Detection]:
        if image is None or not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 \
                or image.dtype != np.uint8:
            raise ValueError("expected an H x W x 3 uint8 BGR image")
        props = propose(image, self.opt)
        p = self.scores(image, props)
        thr = self.opt.blurred_threshold if blurred else self.opt.threshold
        cand = []
        for i, (q, pr) in enumerate(zip(props, p, strict=True)):
            k = int(np.argmax(pr))
            if CLASSES[k] == "background" or pr[k] < thr:
                continue
            cand.append((float(pr[k]), k, q, i))
        cand.sort(key=lambda c: -c[0])
        all_cand = list(cand)
        cand = resolve_nesting([c[2] for c in cand], cand,
                               pair_search=[CLASSES[c[1]] == NON_TARGET for c in cand])
        kept: list[tuple[float, int, Proposal, int]] = []
        for c in cand:
            if all(proposal_iou(c[2], k[2]) < self.opt.nms_iou and overlap_of_smaller(c[2], k[2]) < 0.6
                   for k in kept):
                kept.append(c)
        kept = _resplit_conflicts(kept, all_cand, self.opt.conflict_overlap)
        # objects do not overlap in the top view: two kept detections that do are two guesses at
        # one split of touching objects; flag both (the layer stage skips them, keeps them as obstacles)
        conflict = [any(j != i and overlap_of_smaller(a[2], b[2]) > self.opt.conflict_overlap
                        for j, b in enumerate(kept)) for i, a in enumerate(kept)]
        out = []
        for (conf, k, q, i), bad in zip(kept, conflict, strict=True):
            try:
                d = detection_from_mask(q.roi, CLASSES[k], conf, offset_xy=(q.x0, q.y0), source=q.source,
                                        probabilities=[round(float(v), 4) for v in p[i]])
            except ValueError:
                continue
            if bad:
                d.extras["conflict"] = True
            out.append(d)
        out.sort(key=lambda d: (d.centroid_px[1], d.centroid_px[0]))
        return out


def average_precision(scores: list[float], matched: list[bool], n_truth: int) -> float:
    """All-point interpolated AP (VOC 2010+/COCO style) of ranked detections."""
    if n_truth == 0:
        return math.nan
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    tp = np.asarray(matched, float)[order]
    fp = 1.0 - tp
    ctp, cfp = np.cumsum(tp), np.cumsum(fp)
    rec = ctp / n_truth
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[1.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))
