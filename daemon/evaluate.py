"""`monopick evaluate`: perception and planning measured against the simulated cell's ground truth.

For each held-out seed: a tray, the two captures the cycle takes (home, then the Shift), the
configured detector and layer estimator, the planner; every detection matched to the true
object by mask IoU >= 0.5. Reports detection precision / recall / AP50 per class, layer
decisions (right / wrong / ambiguous), raw depth error, orientation error and the pinch
centre's error in the base frame. Seeds start at 10,000,000: never used in training.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import numpy as np

HELD_OUT_SEED0 = 10_000_000


def _ap50(scores: list[float], hits: list[bool], n_truth: int) -> float:
    """All-point interpolated AP (COCO-style, one IoU threshold)."""
    if n_truth == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores))
    tp = np.cumsum(np.asarray(hits, dtype=float)[order])
    fp = np.cumsum(1.0 - np.asarray(hits, dtype=float)[order])
    rec = tp / n_truth
    prec = tp / np.maximum(tp + fp, 1e-9)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def _mask_of(contour: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    m = np.zeros(shape, np.uint8)
    cv2.drawContours(m, [contour.astype(np.int32)], -1, 1, -1)
    return m.astype(bool)


def evaluate(cfg: Any, seeds: list[int], *, blur_probability: float = 0.0,
             arrangement: str | None = None) -> dict[str, Any]:
    """Run the perception + planning chain on each seed's tray; aggregate the figures."""
    from daemon.app import make_calib
    from daemon.registry import DETECTORS, LAYER_ESTIMATORS, build_plugin
    from drivers.clock import FakeClock
    from drivers.interfaces import DeviceEnv
    from drivers.sim.devices import build_sim_cell
    from perception.geometry import camera_pose
    from perception.planning import plan_pinches
    from perception.types import TARGET
    from states.actions import make_stereo_pair, plan_params

    det = build_plugin(cfg.perception.detector.kind, cfg.perception.detector.options, DETECTORS)
    est = build_plugin(cfg.perception.layers.kind, cfg.perception.layers.options, LAYER_ESTIMATORS)
    calib = make_calib(cfg)
    sim_cfg = cfg.sim_config()
    if arrangement or blur_probability:
        upd: dict[str, Any] = {}
        if arrangement:
            upd["world"] = sim_cfg.world.model_copy(update={"arrangement": arrangement})
        if blur_probability:
            upd["devices"] = sim_cfg.devices.model_copy(update={"camera_blur_probability": blur_probability})
        sim_cfg = sim_cfg.model_copy(update=upd)

    class _Ctx:  # plan_params reads only config and calib
        pass

    pctx = _Ctx()
    pctx.config, pctx.calib = cfg, calib  # type: ignore[attr-defined]
    params = plan_params(pctx)  # type: ignore[arg-type]
    per_class: dict[str, dict[str, Any]] = {c: {"scores": [], "hits": [], "n_truth": 0, "tp": 0, "fp": 0, "fn": 0}
                                            for c in ("junction_box_cover", "non_target")}
    layer_right = layer_wrong = layer_ambiguous = 0
    depth_err: list[float] = []
    cue_err: dict[str, list[float]] = {"size": [], "disparity": []}
    orient_err: list[float] = []
    centre_err: list[float] = []
    t_stage: dict[str, list[float]] = {"detect": [], "layer": [], "plan": []}
    wrong_examples: list[dict[str, Any]] = []
    for seed in seeds:
        env = DeviceEnv(clock=FakeClock())
        cell, robot, gripper, camera = build_sim_cell(sim_cfg, seed, env)
        robot.connect()
        camera.connect()
        robot.servo(True, timeout_s=5)
        home = sim_cfg.home_pose()
        robot.move_to(home, linear=False, timeout_s=60)
        fa = camera.capture(timeout_s=5)
        truth = cell.ground_truth(home)
        robot.move_to(sim_cfg.shift_pose(), linear=True, timeout_s=60)
        fb = camera.capture(timeout_s=5)
        t0 = time.perf_counter()
        dets = det.detect(fa.image)
        t1 = time.perf_counter()
        pair = make_stereo_pair(fa, fb, calib, object_height_mm=cfg.target.height_mm)
        targets = est.estimate(pair, dets, calib)
        t2 = time.perf_counter()
        t_base_cam = camera_pose(fa.tool_pose, calib.t_tool_cam)  # type: ignore[arg-type]
        plans, _ = plan_pinches(targets, camera=calib.camera, t_base_cam=t_base_cam, params=params)
        t3 = time.perf_counter()
        t_stage["detect"].append((t1 - t0) * 1e3)
        t_stage["layer"].append((t2 - t1) * 1e3)
        t_stage["plan"].append((t3 - t2) * 1e3)
        plan_of = {p.index: p for p in plans}
        shape = fa.image.shape[:2]
        gts = [g for g in truth if g.mask is not None and g.mask.any()]
        for g in gts:
            per_class[g.class_name]["n_truth"] += 1
        matched: set[int] = set()
        for i, t in enumerate(targets):
            d = t.detection
            m = _mask_of(d.contour_px, shape) if d.contour_px is not None else None
            best, best_iou = None, 0.5
            for g in gts:
                if g.id in matched or m is None:
                    continue
                gm = np.asarray(g.mask, dtype=bool)
                inter = np.logical_and(m, gm).sum()
                if inter == 0:
                    continue
                iou = inter / np.logical_or(m, gm).sum()
                if iou >= best_iou:
                    best, best_iou = g, iou
            pc = per_class[d.class_name]
            pc["scores"].append(d.confidence)
            hit = best is not None and best.class_name == d.class_name
            pc["hits"].append(hit)
            if hit:
                matched.add(best.id)  # type: ignore[union-attr]
                pc["tp"] += 1
            else:
                pc["fp"] += 1
            if not hit or d.class_name != TARGET:
                continue
            assert best is not None
            gz = best.top_center_cam_mm[2] if best.top_center_cam_mm else float("nan")
            raw = t.cues.get("fused", {}).get("depth_mm", t.depth_mm)  # before any snap to a layer
            if raw is not None and math.isfinite(raw):
                depth_err.append(raw - gz)
            for cue in cue_err:
                cd = t.cues.get(cue, {}).get("depth_mm")
                if cd is not None and math.isfinite(cd):  # a failed cue has no depth (NaN)
                    cue_err[cue].append(cd - gz)
            if t.ambiguous or t.layer is None:
                layer_ambiguous += 1
            elif t.layer == best.layer:
                layer_right += 1
            else:
                layer_wrong += 1
                wrong_examples.append({"seed": seed, "truth": best.layer, "decided": t.layer,
                                       "depth_mm": round(t.depth_mm, 2), "true_depth_mm": round(gz, 2)})
            p = plan_of.get(i)
            if p is not None:
                centre_err.append(math.hypot(p.centre_base_mm[0] - best.x_mm, p.centre_base_mm[1] - best.y_mm))
                dyaw = (p.yaw_deg - best.yaw_deg + 90.0) % 180.0 - 90.0
                orient_err.append(abs(dyaw))
        for g in gts:
            if g.id not in matched:
                per_class[g.class_name]["fn"] += 1

    def q(v: list[float], p: float) -> float | None:
        return round(float(np.percentile(np.abs(v), p)), 3) if v else None

    out: dict[str, Any] = {"images": len(seeds), "seeds": [seeds[0], seeds[-1]] if seeds else [],
                           "detector": cfg.perception.detector.kind, "layers": cfg.perception.layers.kind}
    for c, pc in per_class.items():
        tp, fp, fn = pc["tp"], pc["fp"], pc["fn"]
        out[c] = {"truth": pc["n_truth"], "tp": tp, "fp": fp, "fn": fn,
                  "precision": round(tp / max(tp + fp, 1), 4), "recall": round(tp / max(tp + fn, 1), 4),
                  "ap50": round(_ap50(pc["scores"], pc["hits"], pc["n_truth"]), 4)}
    n_dec = layer_right + layer_wrong + layer_ambiguous
    out["layers_decided"] = {"targets": n_dec, "right": layer_right, "wrong": layer_wrong,
                             "ambiguous": layer_ambiguous,
                             "wrong_pct_of_picked": round(100 * layer_wrong / max(layer_right + layer_wrong, 1), 3),
                             "ambiguous_pct": round(100 * layer_ambiguous / max(n_dec, 1), 3),
                             "wrong_examples": wrong_examples[:10]}
    out["depth_error_mm"] = {"n": len(depth_err), "median_abs": q(depth_err, 50), "p95_abs": q(depth_err, 95),
                             "mean": round(float(np.mean(depth_err)), 3) if depth_err else None}
    out["cue_error_mm"] = {c: {"n": len(v), "median_abs": q(v, 50), "p95_abs": q(v, 95),
                               "mean": round(float(np.mean(v)), 3) if v else None} for c, v in cue_err.items()}
    out["orientation_error_deg"] = {"n": len(orient_err), "median": q(orient_err, 50), "p95": q(orient_err, 95)}
    out["centre_error_base_mm"] = {"n": len(centre_err), "median": q(centre_err, 50), "p95": q(centre_err, 95),
                                   "max": round(max(centre_err), 3) if centre_err else None}
    out["time_ms"] = {k: {"median": round(float(np.median(v)), 2), "p95": round(float(np.percentile(v, 95)), 2)}
                      for k, v in t_stage.items() if v}
    return out


def cmd_evaluate(args: argparse.Namespace) -> int:
    from daemon import logs
    from daemon.cli import DEFAULT_CONFIG
    from daemon.config import ConfigError, load_config

    try:
        cfg = load_config(args.config or DEFAULT_CONFIG)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    logs.configure("warning", "json")
    seeds = list(range(args.first, args.first + args.seeds))
    res = evaluate(cfg, seeds, blur_probability=args.blur, arrangement=args.arrangement)
    print(json.dumps(res, indent=1))
    return 0


def register(sub: Any) -> None:
    """Add `evaluate`."""
    p = sub.add_parser("evaluate", help="perception + planning against the sim's ground truth")
    p.add_argument("--config")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--first", type=int, default=HELD_OUT_SEED0)
    p.add_argument("--blur", type=float, default=0.0, help="probability of a blurred capture")
    p.add_argument("--arrangement", choices=["far", "concise", "rotated", "mixed"])
    p.set_defaults(func=cmd_evaluate)
