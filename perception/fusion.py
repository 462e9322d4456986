"""The production layer decision (``kind: fused``): known size + disparity, checked, or ambiguous.

Per target:
1. the pair must be sharp (:mod:`perception.blur`), else every target is ambiguous (re-capture);
2. known-size depth of the top face (:mod:`perception.size_depth`) and sub-pixel disparity of
   the top face (:func:`perception.disparity.match_object`, weighted to the top face so the wall
   sliver, 18 mm deeper, does not pull it);
3. the two are fused by inverse variance after a consistency test (|Z_s - Z_d| within
   ``disagree_sigma`` combined sigmas, and at least ``disagree_min_mm``);
4. the layer is the nearest layer surface to Z + height, accepted only if the
   ``decision_sigma`` interval around it stays inside that layer's half-gaps (so a depth between
   two layers is rejected, not rounded) and the offset is within ``max_offset_mm``; when one cue
   failed (no consistent top-face fit, no trustworthy match) the other decides alone with
   ``single_cue_extra_sigma`` more margin (``require_all_cues`` makes it ambiguous instead);
5. checks: the kNN table (k = 1) must give the same layer; the FIS on the first four targets'
   perimeters is recorded and, with ``fis_check: veto``, can reject.
A wrong layer is worse than a skipped target: every failed check gives ``ambiguous`` (the
controller re-captures, then skips), never a guess.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.blur import BlurCheck, BlurOptions, BlurVerdict, PreparedImages
from perception.cv_threads import opencv_single_threaded, stop_opencv_pool
from perception.disparity import (
    CoarseMatch,
    DisparityResult,
    MatchOptions,
    Rectification,
    _gray,
    coarse_match,
    match_object,
    rectification,
)
from perception.fis import FisOptions, SugenoFis
from perception.helper import Slot, helper
from perception.knn import KnnOptions, XyzTable
from perception.size_depth import SizeDepthResult, SizeOptions, outline_centre, size_depths
from perception.types import Detection, StereoPair, Target

Cue = Literal["size", "disparity"]


class FusedOptions(BaseModel):
    """Options of the fused layer estimator."""

    model_config = ConfigDict(extra="forbid")

    cues: list[Cue] = Field(default_factory=lambda: ["size", "disparity"])  # type: ignore[arg-type]
    require_all_cues: bool = Field(False, description="a missing cue makes a target ambiguous")
    single_cue_extra_sigma: float = Field(1.0, ge=0.0, description="with one cue left, the decision needs this many sigmas more")
    height_mm: float = Field(18.0, ge=0.0)
    disagree_sigma: float = Field(4.0, gt=0.0)
    disagree_min_mm: float = Field(2.5, ge=0.0)
    decision_sigma: float = Field(3.0, ge=0.0)
    max_offset_mm: float = Field(3.5, gt=0.0, description="|depth - layer| beyond this: ambiguous")
    max_centre_shift_px: float = Field(6.0, gt=0.0, description="failed size fit whose outline is this far from "
                                       "the region's centroid: ambiguous (the region is not one cover)")
    max_centre_error_mm: float = Field(1.0, gt=0.0, description="a top-face centre placed from a failed size fit "
                                       "with more uncertainty than this: ambiguous")
    fis_check: Literal["off", "record", "veto"] = "record"
    knn_check: bool = True
    blur_check: bool = True
    size: SizeOptions = Field(default_factory=SizeOptions)
    match: MatchOptions = Field(default_factory=lambda: MatchOptions(mask_dilate_px=0))
    knn: KnnOptions = Field(default_factory=KnnOptions)
    fis: FisOptions = Field(default_factory=FisOptions)
    blur: BlurOptions = Field(default_factory=BlurOptions)
    offload: Literal["process", "inline"] = Field(
        "process", description="the images-only side work in a helper process (perception/helper.py) or inline; "
        "the results are the same")
    offload_timeout_s: float = Field(1.0, gt=0.0, le=60.0, description="a helper reply later than this: the "
                                     "work runs inline and the helper is restarted")


def top_face_weights(det_region: np.ndarray, top_mask: np.ndarray, *, grow_px: int = 2) -> np.ndarray:
    """Weights for the disparity fit: the top face grown by ``grow_px`` (its outline's gradients
    count), minus the wall sliver (region outside the top face) and a pixel around it."""
    import cv2

    k = 2 * grow_px + 1
    w = cv2.dilate(top_mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    wall = ((det_region > 0) & (top_mask == 0)).astype(np.uint8)
    wall = cv2.morphologyEx(wall, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))  # anti-aliasing crumbs
    w[cv2.dilate(wall, np.ones((2, 2), np.uint8)) > 0] = 0
    return w


def snap_to_layer(surface_mm: float, sigma_mm: float, layer_depths_mm: list[float] | tuple[float, ...], *,
                  decision_sigma: float, max_offset_mm: float) -> tuple[int | None, str, float]:
    """Nearest layer (1-based) if the decision is safe, else (None, reason). Also the offset."""
    d = np.asarray(layer_depths_mm, float)
    k = int(np.argmin(np.abs(d - surface_mm)))
    off = float(surface_mm - d[k])
    order = np.sort(d)
    pos = int(np.searchsorted(order, d[k]))
    lo = -math.inf if pos == 0 else 0.5 * (order[pos - 1] + order[pos])
    hi = math.inf if pos == len(order) - 1 else 0.5 * (order[pos] + order[pos + 1])
    if abs(off) > max_offset_mm:
        return None, f"depth {surface_mm:.1f} mm is {off:+.1f} mm from layer {k + 1} (band {max_offset_mm} mm)", off
    if surface_mm - decision_sigma * sigma_mm < lo or surface_mm + decision_sigma * sigma_mm > hi:
        return None, (f"depth {surface_mm:.1f} +- {decision_sigma:g} x {sigma_mm:.2f} mm reaches past the "
                      f"midpoint to a neighbouring layer of {k + 1}"), off
    return k + 1, "", off


@dataclass
class _Prepared:
    """What the layer stage needs of the two images alone (:func:`prepare_images`)."""

    grays: tuple[np.ndarray, np.ndarray]  # float32, for the blur check and the matcher
    blur: PreparedImages | None  # None also when the helper keeps it (:func:`_for_caller`)
    rect: Rectification | None  # of the pair's motion, for the matcher


def prepare_images(pair: StereoPair, opt: FusedOptions) -> _Prepared:
    """The layer stage's work that needs only the two images: their grey copies, the blur
    check's whole-image filters, the rectification (in the helper while the detector runs)."""
    rect = rectification(pair.camera, pair.displacement_cam_mm, pair.rotation_ab) if "disparity" in opt.cues else None
    with opencv_single_threaded():
        grays = (_gray(pair.image_a), _gray(pair.image_b))
        blur = BlurCheck(opt.blur).prepare(list(grays)) if opt.blur_check else None
    return _Prepared(grays, blur, rect)


def _for_caller(prep: _Prepared) -> _Prepared:
    """What the caller needs back of the helper's :func:`prepare_images` (the blur check's
    filters stay there, for :func:`side_work`)."""
    return _Prepared(prep.grays, None, prep.rect)


def blur_verdict(detections: list[Detection], prep: _Prepared, opt: FusedOptions) -> BlurVerdict | None:
    """The blur check of the pair (None when it is off)."""
    if not opt.blur_check:
        return None
    return BlurCheck(opt.blur).check(list(prep.grays), detections, prepared=prep.blur)


def side_work(pair: StereoPair, detections: list[Detection], targets: list[Detection], prep: _Prepared,
              opt: FusedOptions) -> tuple[BlurVerdict | None, list[CoarseMatch]]:
    """The blur verdict, then, if sharp, every target's :func:`perception.disparity.coarse_match`
    (in the helper while the size fits run). Uses the prepared grey images, not the pair's."""
    with opencv_single_threaded():
        verdict = blur_verdict(detections, prep, opt)
        if (verdict is not None and verdict.blurred) or "disparity" not in opt.cues:
            return verdict, []
        return verdict, [coarse_match(pair, d, opt.match, rect=prep.rect, grays=prep.grays) for d in targets]


def _pair_key(pair: StereoPair) -> tuple[Any, ...]:
    """What :meth:`FusedLayerEstimator.prepare`'s work depends on: the two images (by identity:
    the daemon builds the pair anew for each stage around the same frames) and the motion."""
    r = pair.rotation_ab
    return (pair.image_a, pair.image_b, pair.camera, tuple(float(v) for v in pair.displacement_cam_mm),
            None if r is None else np.asarray(r, float).tobytes())


def _same_key(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
    return a[0] is b[0] and a[1] is b[1] and a[2:] == b[2:]


def _without_images(pair: StereoPair) -> StereoPair:
    """The pair for :func:`side_work` in the helper, which has the prepared grey images."""
    return dataclasses.replace(pair, image_a=None, image_b=None)  # type: ignore[arg-type] # a use fails loudly


class FusedLayerEstimator:
    """Known size + disparity, fused and checked (see the module docstring)."""

    Options = FusedOptions

    def __init__(self, options: FusedOptions | dict[str, Any] | None = None) -> None:
        self.opt = options if isinstance(options, FusedOptions) else FusedOptions.model_validate(options or {})
        self._tables: dict[Any, XyzTable] = {}
        self._pending: tuple[tuple[Any, ...], Any] | None = None

    def _table(self, pair: StereoPair) -> XyzTable:
        key = (pair.camera, tuple(pair.layer_depths_mm), self.opt.height_mm)
        if key not in self._tables:  # built once per calibration (about 60 ms)
            self._tables = {key: XyzTable(pair.camera, pair.layer_depths_mm,
                                          self.opt.knn.model_copy(update={"height_mm": self.opt.height_mm}))}
        return self._tables[key]

    def prepare(self, pair: StereoPair) -> None:
        """Start the work that needs only the two images (:func:`prepare_images`: about 2.5 ms
        of OpenCV per pair) in the helper process, so that it runs on the other core while the
        detector runs; :meth:`estimate` of the same images takes it over (and without a
        ``prepare``, or with the helper unavailable, does it itself: the results are the same).
        One pair is pending at a time; an error surfaces in :meth:`estimate`."""
        if self.opt.offload == "process":
            stop_opencv_pool()  # before the helper takes the other core (see the function)
            call = helper().call(prepare_images, pair, self.opt, keep="prep", reply=_for_caller,
                                 fallback=lambda: prepare_images(pair, self.opt), timeout_s=self.opt.offload_timeout_s)
        else:
            call = None
        self._pending = (_pair_key(pair), call)

    def _prepared(self, pair: StereoPair) -> tuple[_Prepared, Any]:
        """:meth:`prepare`'s result for this pair, or the same work done now; and the helper's
        call that keeps the rest of it (None when the caller has all of it)."""
        p, self._pending = self._pending, None
        if p is not None and p[1] is not None and _same_key(p[0], _pair_key(pair)):
            prep = p[1].result()
            return prep, (p[1] if p[1].served else None)
        return prepare_images(pair, self.opt), None

    def warm_up(self, *, wait: bool = False) -> bool:
        """Start the helper process now (the daemon at start-up: it is ready by the first pair);
        ``wait``: until it is ready. True if the helper is (or, not waiting, may soon be) up."""
        if self.opt.offload != "process":
            return False
        if wait:
            return helper().wait_ready()
        helper().start()
        return True

    def helper_events(self) -> list[dict[str, Any]]:
        """The helper process's lifecycle events since the last call (for the log)."""
        return helper().drain_events() if self.opt.offload == "process" else []

    def estimate(self, pair: StereoPair, detections: list[Detection], calib: Any = None) -> list[Target]:
        """One Target per detection; targets not safely placed are ``ambiguous``.

        OpenCV runs on one thread meanwhile (:mod:`perception.cv_threads`: small patches)."""
        prep, kept = self._prepared(pair)
        with opencv_single_threaded():
            return self._estimate(pair, detections, prep, kept)

    def _estimate(self, pair: StereoPair, detections: list[Detection], prep: _Prepared, kept: Any) -> list[Target]:
        import cv2

        o = self.opt
        cam = pair.camera
        grays = prep.grays
        rect = prep.rect
        targets = [d for d in detections if d.is_target]
        # in the helper: the blur verdict over the detections' boxes, then (sharp) the matcher's
        # first stage of every target, which needs no top face; the size fits of every target run
        # here meanwhile in one batched call (they also give the matcher its top faces); on a
        # blurred pair they are thrown away, as if never run
        if kept is not None:
            job = helper().call(side_work, _without_images(pair), detections, targets, Slot("prep", kept.seq), o,
                                fallback=lambda: side_work(pair, detections, targets, self._whole(pair, prep), o),
                                timeout_s=o.offload_timeout_s)
        fis_cues = self._fis(pair, targets, {}) if o.fis_check != "off" else {}
        fitted: list[SizeDepthResult] = []
        fit_error: Exception | None = None
        try:
            fitted = size_depths(pair.image_a, targets, cam, o.size) if targets else []
        except Exception as e:  # noqa: BLE001 - raised below only if the pair is sharp
            fit_error = e
        verdict, matches = job.result() if kept is not None else side_work(pair, detections, targets, prep, o)
        coarse = dict(zip(map(id, targets), matches, strict=False))
        sharp = verdict is None or not verdict.blurred
        if sharp and fit_error is not None:
            raise fit_error
        sizes = dict(zip(map(id, targets), fitted, strict=True)) if sharp else {}
        out: list[Target] = []
        for det in detections:
            cues: dict[str, Any] = {}
            if verdict is not None:
                cues["blur"] = {"scores": [round(s, 2) for s in verdict.scores]}
            if not det.is_target:
                out.append(Target(det, math.nan, None, (math.nan,) * 3, False, "non-target", cues))
                continue
            if verdict is not None and verdict.blurred:
                out.append(Target(det, math.nan, None, (math.nan,) * 3, True, verdict.reason, cues))
                continue
            est: list[tuple[str, float, float]] = []
            sz = sizes[id(det)]
            if "size" in o.cues:
                cues["size"] = sz.to_dict()
                if sz.ok:
                    est.append(("size", sz.depth_mm, sz.sigma_mm))
            if "disparity" in o.cues:
                # weights in the size cue's ROI (full-image masks per target cost more than the fit)
                w_roi = None
                if sz.ok and sz.top_mask is not None:
                    rx0, ry0 = sz.roi_xy
                    region = np.zeros(sz.top_mask.shape, np.uint8)
                    if det.contour_px is not None:
                        cv2.fillPoly(region, [np.round((np.asarray(det.contour_px) - [rx0, ry0]) * 16).astype(np.int32)],
                                     255, shift=4)
                    w_roi = (top_face_weights(region, sz.top_mask), rx0, ry0)
                dr: DisparityResult = match_object(pair, det, o.match, weight_roi=w_roi, rect=rect, grays=grays,
                                                   coarse=coarse.get(id(det)))
                cues["disparity"] = dr.to_dict()
                if dr.ok:
                    est.append(("disparity", dr.depth_mm, dr.depth_sigma_mm))
            bad_region = ("it overlaps another detection: the split of touching objects is uncertain"
                          if det.extras.get("conflict") else "")
            if not est or (o.require_all_cues and len(est) < len(o.cues)):
                missing = sorted(set(o.cues) - {e[0] for e in est})
                xyz0: tuple[float, ...]
                if est:
                    z0, xyz0 = est[0][1], (math.nan,) * 3
                else:  # no depth at all: keep it as the tallest possible obstacle for the planner
                    z0 = float(min(pair.layer_depths_mm)) - o.height_mm
                    xyz0 = tuple(float(v) for v in cam.backproject(np.array([det.centroid_px]), z0)[0])
                    cues["fused"] = {"depth_mm": math.nan, "fallback_depth_mm": round(z0, 3)}
                out.append(Target(det, z0, None, xyz0, True, bad_region or f"no {', '.join(missing)} depth", cues))  # type: ignore[arg-type]
                continue
            wts = np.array([1.0 / s**2 for _, _, s in est])
            z = float(np.sum(wts * [e[1] for e in est]) / wts.sum())
            sig = float(1.0 / math.sqrt(wts.sum()))
            cues["fused"] = {"depth_mm": round(z, 3), "sigma_mm": round(sig, 3)}
            centre, why = self._centre(det, sz, z, cam)
            bad_region = bad_region or why
            if why:
                cues["centre"] = {"reason": why}
            # the centre's ray once: the raw point, the kNN lookup and the pinch point lie on it
            ray = cam.undistort_pixels(np.array([centre]))[0]
            xyz_raw = (float(ray[0] * z), float(ray[1] * z), float(z))
            if bad_region:
                out.append(Target(det, z, None, xyz_raw, True, bad_region, cues))
                continue
            reason = ""
            if len(est) == 2:
                diff = abs(est[0][1] - est[1][1])
                tol = max(o.disagree_min_mm, o.disagree_sigma * math.hypot(est[0][2], est[1][2]))
                if diff > tol:
                    reason = (f"cues disagree: {est[0][0]} {est[0][1]:.1f} mm vs {est[1][0]} "
                              f"{est[1][1]:.1f} mm (tolerance {tol:.1f} mm)")
            layer = None
            if not reason:
                k_sig = o.decision_sigma + (o.single_cue_extra_sigma if len(est) < len(o.cues) else 0.0)
                layer, reason, off = snap_to_layer(z + o.height_mm, sig, pair.layer_depths_mm,
                                                   decision_sigma=k_sig, max_offset_mm=o.max_offset_mm)
                cues["fused"]["cues"] = [e[0] for e in est]
                cues["snap_offset_mm"] = round(off, 3)
            if layer is not None and o.knn_check:
                kr = self._table(pair).query_point(xyz_raw)
                cues["knn"] = kr.to_dict()
                if not kr.ok or kr.layer != layer:
                    reason = (f"kNN table disagrees: layer {kr.layer} at {kr.distance_mm:.1f} mm "
                              f"vs fused layer {layer}")
                    layer = None
            if id(det) in fis_cues:
                cues["fis"] = fis_cues[id(det)]
                if (layer is not None and o.fis_check == "veto" and fis_cues[id(det)]["layer"] is not None
                        and fis_cues[id(det)]["layer"] != layer):
                    reason = f"FIS says layer {fis_cues[id(det)]['layer']}, fused says {layer}"
                    layer = None
            if layer is None:
                out.append(Target(det, z, None, xyz_raw, True, reason, cues))
                continue
            top = float(pair.layer_depths_mm[layer - 1]) - o.height_mm
            xyz = (float(ray[0] * top), float(ray[1] * top), float(top))
            out.append(Target(det, top, layer, xyz, False, "", cues))  # type: ignore[arg-type]
        return out

    def _whole(self, pair: StereoPair, prep: _Prepared) -> _Prepared:
        """``prep`` with what the helper kept (when it failed after :meth:`prepare`: redone here)."""
        return prepare_images(pair, self.opt) if self.opt.blur_check and prep.blur is None else prep

    def _centre(self, det: Detection, sz: SizeDepthResult, z: float, cam: Any) -> tuple[tuple[float, float], str]:
        """Where the fingers go (distorted pixels), or the region's centroid and why not.

        A good size fit gives the top face's centre. Otherwise the sides it found place the top
        face at the fused depth (:func:`perception.size_depth.outline_centre`); the region's
        centroid (wall sliver, occlusion by a taller neighbour: millimetres off) is never used
        for a pinch. A centre far from the region's centroid means the region is not one cover
        (a wrong piece of touching covers).
        """
        o = self.opt
        if sz.ok:
            c = sz.center_px
        else:
            got, err, why = outline_centre(sz, z, cam, o.size)
            if got is None:
                return det.centroid_px, f"the pinch centre is uncertain: {why} ({sz.reason})"
            if err > o.max_centre_error_mm:
                return det.centroid_px, (f"the pinch centre is uncertain by {err:.1f} mm: the top face's outline "
                                         f"does not fit the known size ({sz.reason})")
            c = got
        shift = math.dist(c, det.centroid_px)
        if shift > o.max_centre_shift_px:
            return det.centroid_px, (f"the region's centroid is {shift:.0f} px from the top face found in it "
                                     f"({sz.reason or 'size fit ok'})")
        return c, ""

    def _fis(self, pair: StereoPair, targets: list[Detection], sizes: dict[int, SizeDepthResult]) -> dict[int, Any]:
        """FIS on the first four targets' region perimeters (the paper's inputs), per target."""
        if len(targets) < 4:
            return {}
        fis = SugenoFis(float(pair.camera.fx), pair.layer_depths_mm, self.opt.fis)
        first = targets[:4]
        res = fis.infer([d.perimeter_px for d in first])
        return {id(d): {**res.to_dict(), "own_layer": fis.nearest_layer(d.perimeter_px)} for d in first}


class SizeLayerEstimator(FusedLayerEstimator):
    """Known size alone (``kind: size``), with the same snapping and checks."""

    def __init__(self, options: FusedOptions | dict[str, Any] | None = None) -> None:
        opts = dict(options or {}) if not isinstance(options, FusedOptions) else options.model_dump()
        opts.setdefault("cues", ["size"])
        super().__init__(FusedOptions.model_validate(opts))


class DisparityLayerEstimator(FusedLayerEstimator):
    """Disparity alone (``kind: disparity``), with the same snapping and checks."""

    def __init__(self, options: FusedOptions | dict[str, Any] | None = None) -> None:
        opts = dict(options or {}) if not isinstance(options, FusedOptions) else options.model_dump()
        opts.setdefault("cues", ["disparity"])
        super().__init__(FusedOptions.model_validate(opts))
