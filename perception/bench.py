"""Per-stage timings and layer decisions: the production path vs the paper's reference path.

Run: ``python -m perception.bench [--pairs N] [--seed S] [--source sim|synthetic]
[--detections detector|truth] [--blur-fraction F]`` (the lead wires ``monopick bench``).
Both paths run in the same process on the same image pairs, so their ratio is meaningful even on
a loaded machine. ``--source sim`` renders pairs of the simulated cell (``drivers.sim``, imported
lazily: this is a tool, not runtime perception); ``synthetic`` uses :func:`synthetic_pair`, a
small self-contained renderer (pinhole + distortion, supersampled polygons, walls, screw holes)
that also serves the perception tests. Layer decisions are scored against the ground truth:
decided / wrong / ambiguous / missed targets, and the raw (unsnapped) depth error.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from perception.geometry import CameraModel
from perception.types import NON_TARGET, TARGET, StereoPair

C920_640 = CameraModel(640, 480, 604.0, 604.0, 319.5, 239.5)
LAYERS_MM = (291.0, 323.0, 333.0, 353.0, 373.0)


@dataclass
class SynthObject:
    """A box on a layer, in camera A's frame: centre (x, y) mm, yaw deg, layer 1..N."""

    x_mm: float
    y_mm: float
    layer: int
    yaw_deg: float = 0.0
    length_mm: float = 53.0
    width_mm: float = 38.0
    height_mm: float = 18.0
    kind: str = TARGET
    top_gray: float = 190.0
    wall_gray: float = 120.0


@dataclass
class SynthView:
    """A rendered view with its ground truth (per-object top-face and full masks)."""

    image: np.ndarray
    top_masks: list[np.ndarray] = field(default_factory=list)
    masks: list[np.ndarray] = field(default_factory=list)


def _box_corners(o: SynthObject, layer_depths_mm: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Top and bottom corner loops (4 x 3, camera A frame; z = depth)."""
    c, s = math.cos(math.radians(o.yaw_deg)), math.sin(math.radians(o.yaw_deg))
    hl, hw = o.length_mm / 2.0, o.width_mm / 2.0
    local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    xy = local @ np.array([[c, s], [-s, c]]) + [o.x_mm, o.y_mm]
    z_bottom = float(layer_depths_mm[o.layer - 1])
    top = np.column_stack([xy, np.full(4, z_bottom - o.height_mm)])
    bottom = np.column_stack([xy, np.full(4, z_bottom)])
    return top, bottom


def _densify(loop: np.ndarray, n: int = 24) -> np.ndarray:
    """Points along a closed 3-D polygon (so that distortion bends the edges)."""
    out = []
    for i in range(len(loop)):
        a, b = loop[i], loop[(i + 1) % len(loop)]
        t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        out.append(a + (b - a) * t)
    return np.vstack(out)


def _shrink(poly: np.ndarray, d: float) -> np.ndarray:
    """Offset a convex polygon inwards by ``d`` (miter joins).

    cv2.fillPoly fills the boundary pixels too, which grows a polygon by about half a pixel per
    side; shrinking first makes the supersampled coverage match the true area.
    """
    p = np.asarray(poly, float)
    area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    sgn = 1.0 if area > 0 else -1.0
    e_in = p - np.roll(p, 1, axis=0)
    e_out = np.roll(p, -1, axis=0) - p
    n1 = sgn * np.column_stack([-e_in[:, 1], e_in[:, 0]]) / np.linalg.norm(e_in, axis=1)[:, None]
    n2 = sgn * np.column_stack([-e_out[:, 1], e_out[:, 0]]) / np.linalg.norm(e_out, axis=1)[:, None]
    return p + d * (n1 + n2) / (1.0 + np.sum(n1 * n2, axis=1))[:, None]


def render_view(
    camera: CameraModel,
    objects: Sequence[SynthObject],
    layer_depths_mm: Sequence[float] = LAYERS_MM,
    *,
    cam_pos_mm: Sequence[float] = (0.0, 0.0, 0.0),
    rot_ab: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    noise_sigma: float = 2.0,
    blur_sigma_px: float = 0.35,  # as sharp as the sim renders (blur.sharpness_ratio about 0.42)
    motion_blur_px: float = 0.0,
    table_gray: float = 35.0,
    supersample: int = 6,
) -> SynthView:
    """Render a top view of boxes on a dark stepped table from a camera at ``cam_pos_mm``.

    Coordinates are camera A's frame; this view's camera sits at ``cam_pos_mm`` with orientation
    ``rot_ab`` in that frame. Painter's algorithm (far first), supersampled then area-averaged.
    """
    import cv2

    rng = rng or np.random.default_rng(0)
    r = np.eye(3) if rot_ab is None else np.asarray(rot_ab, dtype=float)
    t = np.asarray(cam_pos_mm, dtype=float)
    s = supersample
    w, h = camera.width_px * s, camera.height_px * s
    canvas = np.full((h, w), table_gray, np.float32)
    order = sorted(range(len(objects)), key=lambda i: -objects[i].height_mm - 1e3 * objects[i].layer)
    top_masks: list[np.ndarray] = [np.zeros(0)] * len(objects)
    masks: list[np.ndarray] = [np.zeros(0)] * len(objects)

    def to_px(points_a: np.ndarray) -> np.ndarray:
        p_b = (points_a - t) @ r  # R^T (p - t) row-wise
        uv = camera.project(p_b)
        hi = _shrink((uv + 0.5) * s - 0.5, 0.5)
        return np.round(hi * 16.0).astype(np.int32)  # 4 fractional bits

    for i in order:
        o = objects[i]
        top, bottom = _box_corners(o, layer_depths_mm)
        full = np.zeros((h, w), np.uint8)
        for k in range(4):  # walls: draw all four, the top face covers the hidden parts
            quad = np.array([top[k], top[(k + 1) % 4], bottom[(k + 1) % 4], bottom[k]])
            poly = to_px(_densify(quad, 12))
            cv2.fillPoly(canvas, [poly], float(o.wall_gray), lineType=cv2.LINE_8, shift=4)
            cv2.fillPoly(full, [poly], 255, lineType=cv2.LINE_8, shift=4)
        poly = to_px(_densify(top))
        cv2.fillPoly(canvas, [poly], float(o.top_gray), lineType=cv2.LINE_8, shift=4)
        cv2.fillPoly(full, [poly], 255, lineType=cv2.LINE_8, shift=4)
        top_m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(top_m, [poly], 255, lineType=cv2.LINE_8, shift=4)
        if o.kind == TARGET:  # four screw holes near the corners of a cover
            ctr = top.mean(axis=0)
            for corner in top:
                hole = ctr + 0.72 * (corner - ctr)
                ring = np.array([hole + [2.2 * math.cos(a), 2.2 * math.sin(a), 0.0]
                                 for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)])
                cv2.fillPoly(canvas, [to_px(ring)], float(o.top_gray) * 0.45, shift=4)
        top_masks[i] = cv2.resize(top_m, (camera.width_px, camera.height_px), interpolation=cv2.INTER_AREA) > 127
        masks[i] = cv2.resize(full, (camera.width_px, camera.height_px), interpolation=cv2.INTER_AREA) > 127
        # objects drawn later (nearer) occlude: remove their pixels from earlier masks
        for j in order[: order.index(i)]:
            masks[j] &= ~masks[i]
            top_masks[j] &= ~masks[i]
    img: np.ndarray = cv2.resize(canvas, (camera.width_px, camera.height_px), interpolation=cv2.INTER_AREA)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if motion_blur_px > 1.0:
        n = int(round(motion_blur_px))
        kernel = np.zeros((n, n), np.float32)
        kernel[n // 2, :] = 1.0 / n
        img = cv2.filter2D(img, -1, kernel)
    img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    return SynthView(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), top_masks, masks)


def synthetic_pair(
    objects: Sequence[SynthObject],
    *,
    camera: CameraModel = C920_640,
    layer_depths_mm: Sequence[float] = LAYERS_MM,
    displacement_mm: Sequence[float] = (30.0, 0.0, 0.0),
    seed: int = 0,
    **render_kw: Any,
) -> tuple[StereoPair, SynthView, SynthView]:
    """A :class:`StereoPair` of the scene and both views' ground truth."""
    rng = np.random.default_rng(seed)
    va = render_view(camera, objects, layer_depths_mm, rng=rng, **render_kw)
    vb = render_view(camera, objects, layer_depths_mm, cam_pos_mm=displacement_mm, rng=rng, **render_kw)
    t = (float(displacement_mm[0]), float(displacement_mm[1]), float(displacement_mm[2]))
    pair = StereoPair(va.image, vb.image, t, camera, tuple(layer_depths_mm))
    return pair, va, vb


def random_objects(rng: np.random.Generator, n: int = 6, *, layer: int | None = None,
                   non_targets: int = 0) -> list[SynthObject]:
    """``n`` non-overlapping objects scattered over the view (rejection sampling)."""
    out: list[SynthObject] = []
    tries = 0
    while len(out) < n + non_targets and tries < 2000:
        tries += 1
        lay = layer or int(rng.integers(1, len(LAYERS_MM) + 1))
        z = LAYERS_MM[lay - 1]
        x = float(rng.uniform(-0.33, 0.33) * z)
        y = float(rng.uniform(-0.25, 0.25) * z)
        if any(math.hypot(x - o.x_mm, y - o.y_mm) < 75.0 for o in out):
            continue
        kind = TARGET if len(out) < n else NON_TARGET
        o = SynthObject(x, y, lay, float(rng.uniform(-90, 90)), kind=kind)
        if kind == NON_TARGET:  # a wooden block of about the same top area
            o.length_mm, o.width_mm, o.height_mm = 45.0, 45.0, 20.0
            o.top_gray, o.wall_gray = 150.0, 95.0
        out.append(o)
    return out


def _stats_ms(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def _timed(fn: Callable[[], Any], store: list[float]) -> Any:
    t0 = time.perf_counter()
    out = fn()
    store.append(time.perf_counter() - t0)
    return out


@dataclass
class BenchCase:
    """One stereo pair with ground truth: per object its class, layer, top depth and mask in A."""

    pair: StereoPair
    classes: list[str]
    layers: list[int]
    top_depths_mm: list[float]
    masks: list[np.ndarray]
    blur_px: float = 0.0  # motion-blur length of the captures (sim), 0 = sharp
    t_base_cam: np.ndarray | None = None  # camera A's pose in the base frame (for the planner)
    yaws_deg: list[float] = field(default_factory=list)  # true top-face yaw in the base frame


def sim_cases(n: int, seed: int, *, blur_fraction: float = 0.0) -> list[BenchCase]:
    """Pairs from the simulated cell (``drivers.sim``; a tool's import, not runtime perception)."""
    from drivers.sim.config import SimCellConfig
    from drivers.sim.render import Renderer, random_blur, random_lighting, truths_in_view
    from drivers.sim.world import generate_world
    from perception.geometry import invert

    cfg = SimCellConfig()
    cam = cfg.camera_model()
    r = Renderer(cam, supersample=cfg.render.background_supersample)
    ta, tb = cfg.capture_camera_poses()
    tab = invert(ta) @ tb
    out = []
    for k in range(n):
        rng = np.random.default_rng(seed * 10_000 + k)
        w = generate_world(cfg, seed * 10_000 + k, arrangement=("far", "concise", "rotated", "mixed")[k % 4])
        light = random_lighting(rng, cfg.render.scene_lighting)
        blur = random_blur(rng, cfg.render.blur_max_px) if rng.random() < blur_fraction else None
        ra = r.render(w, ta, rng=rng, lighting=light, blur=blur)
        rb = r.render(w, tb, rng=rng, lighting=light, blur=blur)
        gt: list[Any] = [t for t in truths_in_view(w, ra, cam) if (t.mask_area_px or 0) >= 1500]
        disp = (float(tab[0, 3]), float(tab[1, 3]), float(tab[2, 3]))
        pair = StereoPair(ra.image, rb.image, disp, cam, tuple(cfg.table.layer_depths_mm), 18.0, tab[:3, :3])
        out.append(BenchCase(pair, [t.class_name for t in gt], [int(t.layer) for t in gt],
                             [float(t.top_center_cam_mm[2]) for t in gt], [t.mask for t in gt],
                             blur.length_px if blur is not None else 0.0, ta, [float(t.yaw_deg) for t in gt]))
    return out


def synthetic_cases(n: int, seed: int, *, baseline_mm: float = 40.0) -> list[BenchCase]:
    """Pairs from :func:`synthetic_pair` (no simulator needed)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        objs = random_objects(rng, 6, non_targets=2)
        pair, va, _ = synthetic_pair(objs, displacement_mm=(baseline_mm, 0.0, 0.0), seed=seed + k)
        out.append(BenchCase(pair, [o.kind for o in objs], [o.layer for o in objs],
                             [LAYERS_MM[o.layer - 1] - o.height_mm for o in objs], va.masks))
    return out


@dataclass
class Chain:
    """One perception chain: a detector, a layer estimator, the planner's parameters."""

    name: str
    detector: Any
    estimator: Any
    plan_params: Any = None  # perception.planning.PlanParams; None = no planning stage


def run_bench(cases: Sequence[BenchCase], chains: Sequence[Chain], *, repeats: int = 1,
              stage_detail: bool = True) -> dict[str, Any]:
    """Time every chain on every pair (same process, interleaved, so a loaded machine slows all
    of them alike) and score the layer decisions against the ground truth.

    Per chain: ``detect``, ``layer``, ``plan`` and ``total`` (one capture pair through detect +
    layer + plan) in ms, median and p95 over pairs x ``repeats``; decided / wrong / ambiguous /
    missed targets and the raw depth error. ``stage_detail`` also times the production cues
    alone per target (size, sub-pixel disparity, the paper's block matching) and the blur check.
    """
    from perception.blur import BlurCheck
    from perception.cv_threads import opencv_single_threaded
    from perception.disparity import dense_object_disparity, match_object
    from perception.size_depth import size_depth

    times: dict[str, dict[str, list[float]]] = {
        c.name: {"detect": [], "layer": [], "plan": [], "total": [], "total_cpu": []} for c in chains}
    detail: dict[str, list[float]] = {"blur check / pair": [], "size depth / target": [],
                                      "sub-pixel disparity / target": [], "block matching (object) / target": []}
    tally: dict[str, dict[str, Any]] = {
        c.name: {"targets": 0, "decided": 0, "wrong": 0, "ambiguous": 0, "missed": 0, "err": []} for c in chains}
    cue_err: dict[str, list[float]] = {}
    # warm-up, one untimed pass over every pair: weights, tables, caches and the heap's first
    # growth to its working size are start-up costs, not a frame's (the service runs for days)
    from perception.helper import helper

    for c2 in chains:
        warm_up = getattr(c2.estimator, "warm_up", None)
        if warm_up is not None:  # the helper process: the daemon starts it before the first pair
            warm_up(wait=True)
        for warm in cases:
            prep0 = getattr(c2.estimator, "prepare", None)
            if prep0 is not None:
                prep0(warm.pair)
            d0 = (c2.detector.detect(warm.pair.image_a) if c2.detector is not None else
                  [_truth_detection(m, k) for m, k in zip(warm.masks, warm.classes, strict=True)])
            c2.estimator.estimate(warm.pair, d0, None)
    for rep in range(repeats):
        for case in cases:
            pair = case.pair
            for c in chains:
                c0 = time.process_time() + helper().cpu_s()  # the helper's CPU time counts too
                t0 = time.perf_counter()
                prepare = getattr(c.estimator, "prepare", None)
                if prepare is not None:  # the images-only work, beside the detector (as the daemon does)
                    prepare(pair)
                if c.detector is not None:
                    dets = c.detector.detect(pair.image_a)
                else:
                    dets = [_truth_detection(m, k) for m, k in zip(case.masks, case.classes, strict=True)]
                t1 = time.perf_counter()
                targets = c.estimator.estimate(pair, dets, None)
                t2 = time.perf_counter()
                if c.plan_params is not None and case.t_base_cam is not None:
                    from perception.planning import plan_pinches

                    plan_pinches(targets, camera=pair.camera, t_base_cam=case.t_base_cam, params=c.plan_params)
                t3 = time.perf_counter()
                c3 = time.process_time() + helper().cpu_s()
                for k, v in (("detect", t1 - t0), ("layer", t2 - t1), ("plan", t3 - t2), ("total", t3 - t0),
                             ("total_cpu", c3 - c0)):
                    times[c.name][k].append(v)
                if rep == 0:
                    _score(case, targets, tally[c.name], cue_err, c.name)
            if stage_detail and rep == 0:
                dets = chains[0].detector.detect(pair.image_a) if chains and chains[0].detector is not None else []
                with opencv_single_threaded():  # the production cues, as the production chain runs them
                    _timed(lambda p=pair, d=dets: BlurCheck().check([p.image_a, p.image_b], d),  # type: ignore[misc]
                           detail["blur check / pair"])
                    for d in (d for d in dets if d.is_target):
                        _timed(lambda d=d, p=pair: size_depth(p.image_a, d, p.camera), detail["size depth / target"])  # type: ignore[misc]
                        _timed(lambda d=d, p=pair: match_object(p, d), detail["sub-pixel disparity / target"])  # type: ignore[misc]
                for d in (d for d in dets if d.is_target):  # the reference with OpenCV's default threads
                    _timed(lambda d=d, p=pair: dense_object_disparity(p, d), detail["block matching (object) / target"])  # type: ignore[misc]
    import os

    out: dict[str, Any] = {"pairs": len(cases), "repeats": repeats, "chains": {},
                           "load_average": [round(v, 2) for v in os.getloadavg()]}
    for c in chains:
        st = tally[c.name]
        e = np.asarray(st["err"], float)
        e = e[np.isfinite(e)]
        out["chains"][c.name] = {
            "time_ms": {k: dict(zip(("median", "p95"), _stats_ms(v), strict=True)) for k, v in times[c.name].items() if v},
            "targets": st["targets"], "decided": st["decided"], "wrong": st["wrong"], "ambiguous": st["ambiguous"],
            "missed": st["missed"],
            "raw_depth_err_mm": ({"median_abs": float(np.median(np.abs(e))), "p95_abs": float(np.percentile(np.abs(e), 95)),
                                  "mean": float(np.mean(e))} if e.size else None),
        }
    out["detail_ms"] = {k: dict(zip(("median", "p95"), _stats_ms(v), strict=True)) for k, v in detail.items() if v}
    out["cue_err_mm"] = {k: {"n": len(v), "median": float(np.median(v)), "p95_abs": float(np.percentile(np.abs(v), 95))}
                         for k, v in cue_err.items() if v}
    return out


def _truth_detection(mask: np.ndarray, class_name: str) -> Any:
    from perception.rcnn import detection_from_mask

    return detection_from_mask(mask, class_name, 0.99)


def _score(case: BenchCase, targets: list[Any], st: dict[str, Any], cue_err: dict[str, list[float]], name: str) -> None:
    st["targets"] += sum(1 for c in case.classes if c == TARGET)
    seen = set()
    for t in targets:
        if not t.detection.is_target:
            continue
        gi = _truth_index(case, t.detection.centroid_px)
        if gi is None or case.classes[gi] != TARGET or gi in seen:
            continue
        seen.add(gi)
        for cue in ("size", "disparity", "fov"):
            cz = t.cues.get(cue, {}).get("depth_mm") if isinstance(t.cues.get(cue), dict) else None
            if cz is not None and math.isfinite(cz) and t.cues[cue].get("ok", True):
                cue_err.setdefault(f"{name}: {cue}", []).append(cz - case.top_depths_mm[gi])
        raw = t.cues.get("fused", {}).get("depth_mm", t.depth_mm)
        if math.isfinite(raw):
            st["err"].append(raw - case.top_depths_mm[gi])
        if t.ambiguous or t.layer is None:
            st["ambiguous"] += 1
        else:
            st["decided"] += 1
            st["wrong"] += int(t.layer != case.layers[gi])
    st["missed"] += sum(1 for i, c in enumerate(case.classes) if c == TARGET and i not in seen)


def default_chains(plan_params: Any = None, *, detections: str = "detector",
                   reference: Sequence[str] = ("frame", "object"), inline: bool = False) -> list[Chain]:
    """Production (R-CNN + fused) and the paper's reference chains (R-CNN + Algorithms 1-2 with
    the paper's block matching over the whole frame, and over each object's box); ``inline``
    adds production without its helper process (``offload: inline``), what the helper gains."""
    from perception.fusion import FusedLayerEstimator
    from perception.paper import PaperLayerEstimator
    from perception.rcnn import RcnnDetector

    det = RcnnDetector() if detections == "detector" else None
    chains = [Chain("production", det, FusedLayerEstimator(), plan_params)]
    if inline:
        chains.append(Chain("production-inline", det, FusedLayerEstimator({"offload": "inline"}), plan_params))
    for scope in reference:
        chains.append(Chain(f"reference-{scope}", det, PaperLayerEstimator({"block": {"scope": scope}}), plan_params))
    return chains


def format_report(rep: dict[str, Any]) -> str:
    """The bench report as text tables (median / p95 per stage, decisions, speed-up)."""
    lines = [f"{rep['pairs']} pairs x {rep['repeats']} repeats (median / p95 ms per capture pair; wall clock, "
             f"and the process CPU time of the whole chain; load average {rep.get('load_average', '?')})"]
    lines.append(f"{'chain':20s} {'detect':>15s} {'layer':>15s} {'plan':>13s} {'total':>15s} {'total CPU':>15s}")
    for name, c in rep["chains"].items():
        t = c["time_ms"]
        cell = [f"{t[k]['median']:6.1f} / {t[k]['p95']:6.1f}" if k in t else "-"
                for k in ("detect", "layer", "plan", "total", "total_cpu")]
        lines.append(f"{name:20s} {cell[0]:>15s} {cell[1]:>15s} {cell[2]:>13s} {cell[3]:>15s} {cell[4]:>15s}")
    prod = rep["chains"].get("production")
    if prod:
        for name, c in rep["chains"].items():
            if name != "production":
                lines.append(f"speed-up vs {name}: {c['time_ms']['total']['median'] / prod['time_ms']['total']['median']:.1f} x "
                             f"(median total, wall), {c['time_ms']['total_cpu']['median'] / prod['time_ms']['total_cpu']['median']:.1f} x (CPU)")
    lines.append(f"{'chain':20s} {'targets':>8s} {'decided':>8s} {'wrong':>6s} {'ambig.':>7s} {'missed':>7s} "
                 f"{'raw depth |err| median / p95 mm':>32s}")
    for name, c in rep["chains"].items():
        e = c["raw_depth_err_mm"]
        es = f"{e['median_abs']:.2f} / {e['p95_abs']:.2f}" if e else "-"
        lines.append(f"{name:20s} {c['targets']:8d} {c['decided']:8d} {c['wrong']:6d} {c['ambiguous']:7d} "
                     f"{c['missed']:7d} {es:>32s}")
    if rep.get("detail_ms"):
        lines.append(f"{'stage alone':36s} {'median ms':>10s} {'p95 ms':>10s}")
        for k, v in rep["detail_ms"].items():
            lines.append(f"{k:36s} {v['median']:10.2f} {v['p95']:10.2f}")
    if rep.get("cue_err_mm"):
        lines.append(f"{'cue error (top-face depth)':36s} {'n':>5s} {'median':>8s} {'p95 |e|':>8s}  mm")
        for k, v in rep["cue_err_mm"].items():
            lines.append(f"{k:36s} {v['n']:5d} {v['median']:+8.2f} {v['p95_abs']:8.2f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None, *, plan_params: Any = None) -> int:
    """``monopick bench``: median / p95 per stage, and the layer decisions, production vs reference."""
    args = bench_parser().parse_args(list(argv) if argv is not None else None)
    return run(args, plan_params=plan_params)


def bench_parser() -> argparse.ArgumentParser:
    """The parser of :func:`main`."""
    from perception.cli_args import bench_args

    return bench_args(argparse.ArgumentParser(prog="monopick bench", description=(__doc__ or "").splitlines()[0]))


def run(args: argparse.Namespace, *, plan_params: Any = None) -> int:
    """The bench for parsed options."""
    import json

    if args.pairs < 1 or args.repeats < 1:
        raise SystemExit("monopick bench: --pairs and --repeats must be >= 1")
    cases = (sim_cases(args.pairs, args.seed, blur_fraction=args.blur_fraction) if args.source == "sim"
             else synthetic_cases(args.pairs, args.seed))
    ref = {"both": ("frame", "object"), "none": ()}.get(args.reference, (args.reference,))
    chains = default_chains(plan_params, detections=args.detections, reference=ref, inline=args.inline)
    rep = run_bench(cases, chains, repeats=args.repeats, stage_detail=not args.no_detail)
    print(f"source: {args.source}, detections: {args.detections}")
    print(format_report(rep))
    if args.json:
        from pathlib import Path

        Path(args.json).write_text(json.dumps(rep, indent=1) + "\n")
    return 0


def _truth_index(case: BenchCase, centroid_px: tuple[float, float]) -> int | None:
    """The ground-truth object whose mask holds a detection's centroid."""
    u, v = int(round(centroid_px[0])), int(round(centroid_px[1]))
    for i, m in enumerate(case.masks):
        if 0 <= v < m.shape[0] and 0 <= u < m.shape[1] and m[v, u]:
            return i
    return None


if __name__ == "__main__":
    raise SystemExit(main())
