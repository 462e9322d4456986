"""Pinch planning: which target next, where the fingers go, and the guards before any motion.

Pure geometry: targets in the first capture's camera frame -> base frame through the robot pose
at that capture and the hand-eye transform; the pinch closes across the object's short side
(the tool y axis along the short axis), fingertips ``pinch_above_surface_mm`` above the layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from perception.geometry import CameraModel, Pose, apply
from perception.types import Target


@dataclass(frozen=True)
class PlanParams:
    """What the planner needs from the configuration (mm, deg)."""

    layer_depths_mm: tuple[float, ...]
    length_mm: float = 53.0
    width_mm: float = 38.0
    height_mm: float = 18.0
    approach_above_mm: float = 60.0
    pinch_above_surface_mm: float = 3.0
    open_width_mm: float = 75.0
    min_open_clearance_mm: float = 4.0
    finger_width_mm: float = 22.0
    finger_thickness_mm: float = 12.0
    neighbour_clearance_mm: float = 3.0
    workspace_x_mm: tuple[float, float] = (150.0, 650.0)
    workspace_y_mm: tuple[float, float] = (-450.0, 450.0)
    workspace_z_mm: tuple[float, float] = (-10.0, 520.0)
    tool_a_deg: float = 180.0
    tool_b_deg: float = 0.0
    finger_length_mm: float = 60.0  # fingertips to palm: the palm must clear the steps too
    table_cells: tuple[tuple[float, float, float, float, int], ...] = ()  # (x0, x1, y0, y1, layer)


@dataclass
class PinchPlan:
    """One planned pick."""

    index: int  # index of the target in the cycle's target list
    centre_base_mm: tuple[float, float, float]  # top-face centre
    surface_z_mm: float
    yaw_deg: float  # tool c angle
    open_width_mm: float
    approach: Pose
    pinch: Pose
    distance_mm: float  # from the capture camera's axis, for the order
    layer: int
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "index": self.index, "layer": self.layer,
            "centre_base_mm": [round(v, 3) for v in self.centre_base_mm],
            "surface_z_mm": round(self.surface_z_mm, 3), "yaw_deg": round(self.yaw_deg, 3),
            "open_width_mm": round(self.open_width_mm, 2),
            "approach": [round(v, 3) for v in self.approach.as_list()],
            "pinch": [round(v, 3) for v in self.pinch.as_list()],
            "distance_mm": round(self.distance_mm, 2), "notes": self.notes,
        }


@dataclass
class Rejection:
    """A target the planner will not pick now, and why."""

    index: int
    reason: str


class GuardError(ValueError):
    """A commanded pose violates a geometry guard (workspace, Z floor)."""


def check_pose(pose: Pose, p: PlanParams, *, floor_z_mm: float | None = None, what: str = "pose") -> None:
    """Raise GuardError unless ``pose`` is inside the workspace and above the floor."""
    for name, v, (lo, hi) in (("x", pose.x_mm, p.workspace_x_mm), ("y", pose.y_mm, p.workspace_y_mm),
                              ("z", pose.z_mm, p.workspace_z_mm)):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise GuardError(f"{what}: {name} = {v:.2f} mm outside the workspace [{lo}, {hi}]")
    if floor_z_mm is not None and pose.z_mm < floor_z_mm - 1e-6:
        raise GuardError(f"{what}: fingertips at z = {pose.z_mm:.2f} mm below the floor {floor_z_mm:.2f} mm")


def _ray_plane(t_base_cam: np.ndarray, n: np.ndarray, z_plane: float) -> np.ndarray:
    """Intersect the camera ray through normalised point n with the horizontal plane z = z_plane."""
    o = t_base_cam[:3, 3]
    d = t_base_cam[:3, :3] @ np.array([n[0], n[1], 1.0])
    if abs(d[2]) < 1e-9:
        raise GuardError("camera ray parallel to the table")
    s = (z_plane - o[2]) / d[2]
    if s <= 0:
        raise GuardError("table plane behind the camera")
    return o + s * d


def layer_surfaces_z(t_base_cam_home: np.ndarray, layer_depths_mm: tuple[float, ...]) -> list[float]:
    """Base z of each layer surface: the point at that depth on the home camera's optical axis."""
    return [float(apply(t_base_cam_home, np.array([0.0, 0.0, d]))[2]) for d in layer_depths_mm]


def _footprint(target: Target, camera: CameraModel, t_base_cam: np.ndarray, z: float) -> np.ndarray | None:
    """The region outline of a detection back-projected onto z (base xy polygon)."""
    c = target.detection.contour_px
    if c is None or len(c) < 3:
        return None
    hull = cv2.convexHull(c.astype(np.float32)).reshape(-1, 2)
    n = camera.undistort_pixels(hull)
    # :func:`_ray_plane` for all hull points at once
    o = t_base_cam[:3, 3]
    d = np.column_stack([n, np.ones(len(n))]) @ t_base_cam[:3, :3].T
    if np.any(np.abs(d[:, 2]) < 1e-9):
        return None
    s = (z - o[2]) / d[:, 2]
    if np.any(s <= 0):
        return None
    return (o + s[:, None] * d)[:, :2]


_RECT_SIGNS_U = np.array([-1.0, 1.0, 1.0, -1.0])[:, None]
_RECT_SIGNS_V = np.array([-1.0, -1.0, 1.0, 1.0])[:, None]


def _rect(centre: np.ndarray, u: np.ndarray, v: np.ndarray, half_u: float, half_v: float) -> np.ndarray:
    """The rectangle's four corners, ``centre +- half_u u +- half_v v``, in order round it."""
    return centre + (_RECT_SIGNS_U * half_u) * u + (_RECT_SIGNS_V * half_v) * v


@dataclass(frozen=True)
class _Convex:
    """A convex polygon ready for :func:`_overlap`: float32 hull and its bounding box (plain
    floats: the box test runs for every pad against every neighbour and table cell)."""

    hull: np.ndarray
    x0: float
    y0: float
    x1: float
    y1: float

    @classmethod
    def of(cls, poly: np.ndarray, *, hull: bool = True) -> _Convex:
        """From a polygon's vertices (``hull=False``: already convex and in order, e.g. a pad)."""
        p32 = poly.astype(np.float32)
        h = cv2.convexHull(p32).reshape(-1, 2) if hull else p32
        (x0, y0), (x1, y1) = h.min(axis=0).tolist(), h.max(axis=0).tolist()
        return cls(h, x0, y0, x1, y1)


def _overlap(a: _Convex, b: _Convex) -> bool:
    """Whether two convex polygons share some area. Boxes apart by more than a micrometre
    cannot (the exact test is the costly part of planning)."""
    tol = 1e-3
    if a.x0 > b.x1 + tol or a.y0 > b.y1 + tol or a.x1 < b.x0 - tol or a.y1 < b.y0 - tol:
        return False
    area, _ = cv2.intersectConvexConvex(a.hull, b.hull)
    return area > 0.0


def _dilate(poly: np.ndarray, by_mm: float) -> np.ndarray:
    """Every vertex moved ``by_mm`` away from the vertices' mean (a convex polygon grows)."""
    r = poly - poly.mean(axis=0)
    n = np.sqrt(np.sum(r * r, axis=1))
    far = n > 1e-9
    return np.where(far[:, None], poly + r / np.where(far, n, 1.0)[:, None] * by_mm, poly)


@lru_cache(maxsize=8)
def _cells(table_cells: tuple[tuple[float, float, float, float, int], ...]) -> tuple[tuple[_Convex, int], ...]:
    """The table's cells as :class:`_Convex` rectangles with their layer (once per table)."""
    return tuple((_Convex.of(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)), layer)
                 for x0, x1, y0, y1, layer in table_cells)


def _step_in_the_way(centre: np.ndarray, u: np.ndarray, v: np.ndarray, open_w: float, tip_z: float,
                     surfaces: list[float], p: PlanParams) -> str:
    """A table step higher than the fingertips under a pad, or higher than the palm under it."""
    if not p.table_cells:
        return ""
    half_u = p.finger_width_mm / 2.0
    zones = [(centre + side * v * (open_w / 2.0 + p.finger_thickness_mm / 2.0),
              p.finger_thickness_mm / 2.0, tip_z, "finger pad") for side in (-1.0, 1.0)]
    zones.append((centre, open_w / 2.0 + p.finger_thickness_mm, tip_z + p.finger_length_mm, "palm"))
    cells = _cells(p.table_cells)
    for c, half_v, z_part, what in zones:
        poly = _Convex.of(_dilate(_rect(c, u, v, half_u, half_v), p.neighbour_clearance_mm), hull=False)
        for cell, layer in cells:
            if surfaces[layer - 1] <= z_part:
                continue
            if _overlap(poly, cell):
                return f"{what} would hit the step of layer {layer}"
    return ""


def plan_pinches(
    targets: list[Target], *, camera: CameraModel, t_base_cam: np.ndarray, params: PlanParams,
) -> tuple[list[PinchPlan], list[Rejection]]:
    """Plans for every pickable target, nearest the capture camera's axis first."""
    p = params
    surfaces = layer_surfaces_z(t_base_cam, p.layer_depths_mm)
    cam_xy = t_base_cam[:3, 3][:2]
    plans: list[PinchPlan] = []
    rejected: list[Rejection] = []
    # every object's footprint and top height, for the neighbour check
    obstacles: list[tuple[int, _Convex, float]] = []
    for i, t in enumerate(targets):
        if not math.isfinite(t.depth_mm):
            continue
        if t.layer is not None:
            z_top = surfaces[t.layer - 1] + p.height_mm
        else:
            z_top = float(apply(t_base_cam, np.array(t.xyz_cam_mm, dtype=float))[2])
        fp = _footprint(t, camera, t_base_cam, z_top)
        if fp is not None:  # grown by the clearance once, not once per pad that meets it
            obstacles.append((i, _Convex.of(_dilate(fp, p.neighbour_clearance_mm)), z_top))
    for i, t in enumerate(targets):
        if not t.detection.is_target:
            continue
        if t.ambiguous or t.layer is None:
            rejected.append(Rejection(i, f"ambiguous: {t.reason or 'no layer'}"))
            continue
        surface = surfaces[t.layer - 1]
        z_top = surface + p.height_mm
        n_c = np.asarray(t.cues.get("top_centre_norm", [t.xyz_cam_mm[0] / t.xyz_cam_mm[2],
                                                        t.xyz_cam_mm[1] / t.xyz_cam_mm[2]]))
        centre = _ray_plane(t_base_cam, n_c, z_top)
        axis_n = t.cues.get("major_axis_norm")
        if axis_n is None:
            a = math.radians(t.detection.orientation_deg)
            axis_n = [math.cos(a), math.sin(a)]
        tip = _ray_plane(t_base_cam, n_c + 0.01 * np.asarray(axis_n), z_top)
        u = tip[:2] - centre[:2]
        u = u / np.linalg.norm(u)  # major axis in base xy
        v = np.array([-u[1], u[0]])  # short axis: the pinch axis
        yaw = math.degrees(math.atan2(v[0], -v[1]))  # tool y = (sin c, -cos c) along v
        if yaw > 90.0:
            yaw -= 180.0
        elif yaw <= -90.0:
            yaw += 180.0
        tip_z = surface + p.pinch_above_surface_mm
        open_w = min(p.open_width_mm, p.width_mm + 2.0 * p.min_open_clearance_mm)
        notes: list[str] = []
        half_u = p.finger_width_mm / 2.0
        blocked = ""
        for side in (-1.0, 1.0):
            pad_c = centre[:2] + side * v * (open_w / 2.0 + p.finger_thickness_mm / 2.0)
            pad = _Convex.of(_rect(pad_c, u, v, half_u, p.finger_thickness_mm / 2.0), hull=False)
            for j, grown, ztop_j in obstacles:
                if j == i or ztop_j <= tip_z:
                    continue
                if _overlap(pad, grown):
                    blocked = f"finger pad would hit object {j} ({targets[j].detection.class_name})"
                    break
            if blocked:
                break
        if not blocked:
            blocked = _step_in_the_way(centre[:2], u, v, open_w, tip_z, surfaces, p)
        if blocked:
            rejected.append(Rejection(i, blocked))
            continue
        pinch = Pose(float(centre[0]), float(centre[1]), float(tip_z), p.tool_a_deg, p.tool_b_deg, yaw)
        # travel above the highest layer's objects, then straight down (Algorithm 3)
        travel_z = max(surfaces) + p.height_mm + p.approach_above_mm
        approach = Pose(pinch.x_mm, pinch.y_mm, max(z_top + p.approach_above_mm, travel_z),
                        p.tool_a_deg, p.tool_b_deg, yaw)
        try:
            check_pose(pinch, p, floor_z_mm=surface + 3.0 - 1e-9, what="pinch")
            check_pose(approach, p, what="approach")
        except GuardError as e:
            rejected.append(Rejection(i, str(e)))
            continue
        plans.append(PinchPlan(
            index=i, centre_base_mm=(float(centre[0]), float(centre[1]), float(z_top)),
            surface_z_mm=surface, yaw_deg=yaw, open_width_mm=open_w, approach=approach, pinch=pinch,
            distance_mm=float(np.linalg.norm(centre[:2] - cam_xy)), layer=t.layer, notes=notes,
        ))
    plans.sort(key=lambda pl: pl.distance_mm)
    return plans, rejected
