"""The simulated cell's physics: where the tool is, what the fingers touch, what is held.

Model (deliberately simple, geometric, deterministic):
- Motion is a straight line in Cartesian space (MOV and MVS alike; MOV is only faster) with a
  trapezoidal speed profile, rotation interpolated about one axis, then a settle time.
- The swept path is checked every ``collision_step_mm``: the finger pads (two boxes below the palm,
  their bottom at the TCP), the palm (``finger_length_mm`` above the TCP, spanning the opening)
  and a held object's bottom must stay above every surface under their footprints: table cells,
  object tops, the box rim. The first contact stops the motion there (bisected to 0.01 mm).
  The tool is assumed near vertical (A ~ 180, B ~ 0) for footprints; rotations about the tool z
  move the pads.
- A grasp is decided by geometry at close time (see :meth:`SimCell.gripper_close`); a failed
  grasp leaves the world unchanged (the object is not pushed).
- Releasing over the box opening places the object (removed from the table); elsewhere it drops
  onto the surface below (or off the table).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.sim.config import SimCellConfig
from drivers.sim.render import (
    Lighting,
    MotionBlur,
    Renderer,
    RenderResult,
    jitter_lighting,
    random_lighting,
    truths_in_view,
)
from drivers.sim.world import (
    ObjectTruth,
    SimObject,
    World,
    generate_world,
    polygons_overlap,
    rect_corners,
)
from perception.geometry import Pose, abc_to_matrix, camera_pose, matrix_to_abc
from perception.types import TARGET

_EPS_MM = 1e-6


@dataclass
class CellStats:
    """Counters of what happened in the cell."""

    picks_ok: int = 0
    picks_failed: int = 0
    collisions: int = 0
    non_target_touches: int = 0
    drops: int = 0
    placed: int = 0
    placed_targets: int = 0
    placed_non_targets: int = 0
    slips: int = 0  # held parts that slipped out of the fingers (drop_held: fault injection)

    def as_dict(self) -> dict[str, int]:
        """Plain data for logs."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class CellEvent:
    """One thing that happened (for logs and tests)."""

    seq: int
    t_s: float | None
    kind: str  # move, collision, grasp, release, place, drop, gripper_open, new_tray
    detail: dict[str, Any]


@dataclass(frozen=True)
class Contact:
    """What a motion hit."""

    kind: str  # "object" | "layer_surface" | "step" | "floor" | "box"
    part: str  # "pad" | "palm" | "held_object"
    object_id: int | None = None
    object_class: str | None = None
    layer: int | None = None
    z_mm: float = 0.0

    def describe(self) -> str:
        """Human-readable, for error messages."""
        if self.kind == "object":
            return f"{self.part} hit object {self.object_id} ({self.object_class}) at z={self.z_mm:.1f} mm"
        if self.kind in ("layer_surface", "step"):
            return f"{self.part} hit the {self.kind.replace('_', ' ')} of layer {self.layer} at z={self.z_mm:.1f} mm"
        return f"{self.part} hit the {self.kind} at z={self.z_mm:.1f} mm"


@dataclass(frozen=True)
class MovePlan:
    """A motion's timing and, if any, its first contact."""

    start: Pose
    target: Pose
    linear: bool
    speed_pct: float
    motion_s: float  # full motion (no settle)
    settle_s: float
    contact: Contact | None
    contact_fraction: float | None  # path fraction at contact
    contact_time_s: float | None

    @property
    def duration_s(self) -> float:
        """Time until the robot stops: at contact, or at the end plus settle."""
        if self.contact_time_s is not None:
            return self.contact_time_s
        return self.motion_s + (self.settle_s if self.motion_s > 0 else 0.0)


@dataclass(frozen=True)
class MoveOutcome:
    """What a committed motion did."""

    pose: Pose  # where the tool is now
    reached: bool
    collision: bool
    contact: Contact | None
    time_s: float
    stopped_early: bool = False  # cut by max_time_s (timeout/cancel)

    @property
    def hit(self) -> str | None:
        return None if self.contact is None else self.contact.describe()


@dataclass(frozen=True)
class GraspOutcome:
    """The result of closing the fingers."""

    held: bool
    width_mm: float
    object_id: int | None
    reason: str


@dataclass(frozen=True)
class ReleaseOutcome:
    """The result of opening the fingers."""

    released_id: int | None
    placed: bool
    dropped: bool
    width_mm: float
    collision: Contact | None = None


def _trapezoid_time(dist: float, v: float, accel_time_s: float) -> float:
    if dist <= 0:
        return 0.0
    if accel_time_s <= 0:
        return dist / v
    a = v / accel_time_s
    if dist >= v * accel_time_s:
        return dist / v + accel_time_s
    return 2.0 * math.sqrt(dist / a)


def _trapezoid_pos(t: float, dist: float, v: float, accel_time_s: float) -> float:
    """Distance covered after ``t`` seconds."""
    total = _trapezoid_time(dist, v, accel_time_s)
    if t >= total:
        return dist
    if t <= 0 or dist <= 0:
        return 0.0
    if accel_time_s <= 0:
        return v * t
    a = v / accel_time_s
    if dist >= v * accel_time_s:
        if t < accel_time_s:
            return 0.5 * a * t * t
        if t < total - accel_time_s:
            return 0.5 * a * accel_time_s ** 2 + v * (t - accel_time_s)
        return dist - 0.5 * a * (total - t) ** 2
    half = total / 2.0
    if t < half:
        return 0.5 * a * t * t
    return dist - 0.5 * a * (total - t) ** 2


def _trapezoid_time_at(pos: float, dist: float, v: float, accel_time_s: float) -> float:
    """Inverse of :func:`_trapezoid_pos` (bisection; it is monotonic)."""
    lo, hi = 0.0, _trapezoid_time(dist, v, accel_time_s)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _trapezoid_pos(mid, dist, v, accel_time_s) < pos:
            lo = mid
        else:
            hi = mid
    return hi


def _rotvec(r: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis and angle (rad) of a rotation matrix."""
    ang = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    if ang < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if abs(math.pi - ang) < 1e-6:
        # axis from the symmetric part
        m = (r + np.eye(3)) / 2.0
        axis = m[:, int(np.argmax(np.diag(m)))]
        return axis / np.linalg.norm(axis), ang
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(ang))
    return axis, ang


def _axis_angle(axis: np.ndarray, ang: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * (k @ k)


#: How many of the latest cell events (moves, grasps, releases ...) and placed objects the cell
#: keeps: about 100 cycles' worth of events, a few trays of parts in the box.
EVENTS_KEPT = 1000
PLACED_KEPT = 100


class SimCell:
    """World + robot + gripper physics of the simulated cell; deterministic for a seed."""

    def __init__(self, config: SimCellConfig, seed: int, *,
                 now: Callable[[], float] | None = None) -> None:
        self.config = config
        self.seed = int(seed)
        self._now = now
        self._lock = threading.RLock()
        ss = np.random.SeedSequence([self.seed, 0x63656C6C])
        self._tray_seq, frame_seq = ss.spawn(2)
        self.rng = np.random.default_rng(frame_seq)  # frames: lighting jitter, noise, blur
        self.tray_index = 0
        self.world: World = generate_world(config, self.seed)
        self.scene_lighting: Lighting = random_lighting(self._tray_rng(), config.render.scene_lighting)
        self.camera_model = config.camera_model()
        self.t_tool_cam = config.t_tool_cam()
        self.tool_pose: Pose = config.home_pose()
        self.width_mm: float = float(config.gripper.initial_width_mm)
        self.held_id: int | None = None
        self._held_offset: np.ndarray | None = None  # T_tool_object (4x4) while held
        # the recent history only: a soak or a service runs the sim for days, and nothing reads
        # further back than the last trays (the counts are in ``stats``, the moves in the log)
        self.placed_objects: deque[SimObject] = deque(maxlen=PLACED_KEPT)
        self.stats = CellStats()
        self.events: deque[CellEvent] = deque(maxlen=EVENTS_KEPT)
        self._events_seen = 0  # CellEvent.seq keeps counting past the bound
        self._renderer: Renderer | None = None

    # --- bookkeeping ---------------------------------------------------------------------------
    def _tray_rng(self) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, 0x6C69, self.tray_index]))

    def _event(self, kind: str, **detail: Any) -> None:
        t = self._now() if self._now is not None else None
        self.events.append(CellEvent(self._events_seen, t, kind, detail))
        self._events_seen += 1

    def new_tray(self, seed: int | None = None) -> World:
        """Replace the objects on the table with a fresh tray (stats are kept)."""
        with self._lock:
            self.tray_index += 1
            s = int(seed) if seed is not None else int(self._tray_rng().integers(0, 2**31 - 1))
            self.world = generate_world(self.config, s)
            self.scene_lighting = random_lighting(self._tray_rng(), self.config.render.scene_lighting)
            self.held_id, self._held_offset = None, None
            self._event("new_tray", seed=s, objects=len(self.world.objects))
            return self.world

    @property
    def renderer(self) -> Renderer:
        """The cell's renderer (built on first use: it precomputes the camera's ray maps)."""
        if self._renderer is None:
            rc = self.config.render
            self._renderer = Renderer(self.camera_model, supersample=rc.background_supersample,
                                      noise_seed=rc.noise_seed)
        return self._renderer

    def held_object(self) -> SimObject | None:
        """The object in the gripper, if any."""
        return None if self.held_id is None else self.world.object(self.held_id)

    def camera_pose(self, tool_pose: Pose | None = None) -> np.ndarray:
        """True ``T_base_cam`` with the tool at ``tool_pose`` (default: now)."""
        return camera_pose(tool_pose or self.tool_pose, self.t_tool_cam)

    # --- motion --------------------------------------------------------------------------------
    def motion_time_s(self, target: Pose, *, linear: bool, speed_pct: float = 100.0) -> float:
        """Seconds from now's pose to ``target`` including settle (contacts ignored)."""
        t, _dom = self._motion_profile(self.tool_pose, target, linear, speed_pct)
        return t + (self.config.motion.settle_s if t > 0 else 0.0)

    def _motion_profile(self, start: Pose, target: Pose, linear: bool,
                        speed_pct: float) -> tuple[float, tuple[float, float, float]]:
        mc = self.config.motion
        k = max(1e-3, min(100.0, speed_pct)) / 100.0
        v = (mc.mvs_speed_mm_s if linear else mc.mov_speed_mm_s) * k
        w = mc.rot_speed_deg_s * k
        d = start.distance_mm(target)
        ang = start.angle_to_deg(target)
        t_lin = _trapezoid_time(d, v, mc.accel_time_s)
        t_rot = _trapezoid_time(ang, w, mc.accel_time_s)
        if d < 1e-6 and ang < 1e-6:
            return 0.0, (0.0, v, mc.accel_time_s)
        dom = (d, v, mc.accel_time_s) if t_lin >= t_rot else (ang, w, mc.accel_time_s)
        return max(t_lin, t_rot), dom

    def _interp(self, start: Pose, target: Pose, s: float) -> Pose:
        p = start.position + (target.position - start.position) * s
        r0 = start.matrix()[:3, :3]
        axis, ang = _rotvec(r0.T @ target.matrix()[:3, :3])
        r = r0 @ _axis_angle(axis, ang * s)
        a, b, c = matrix_to_abc(r)
        return Pose(float(p[0]), float(p[1]), float(p[2]), a, b, c)

    def plan_move(self, target: Pose, *, linear: bool, speed_pct: float = 100.0) -> MovePlan:
        """Timing and first contact of a motion from now's pose (nothing is committed)."""
        with self._lock:
            start = self.tool_pose
            t, dom = self._motion_profile(start, target, linear, speed_pct)
            frac, contact = self._first_contact(start, target)
            ct = None
            if frac is not None:
                ct = _trapezoid_time_at(frac * dom[0], *dom) if t > 0 else 0.0
            return MovePlan(start, target, linear, speed_pct, t, self.config.motion.settle_s,
                            contact, frac, ct)

    def move_tool(self, target: Pose, *, linear: bool, speed_pct: float = 100.0,
                  max_time_s: float | None = None) -> MoveOutcome:
        """Commit a motion: to the target, to the first contact (a collision, counted), or to
        where the robot is after ``max_time_s`` (a timeout or a stop)."""
        with self._lock:
            plan = self.plan_move(target, linear=linear, speed_pct=speed_pct)
            t_total, dom = self._motion_profile(plan.start, target, linear, speed_pct)
            limit = plan.duration_s if max_time_s is None else min(plan.duration_s, max_time_s)
            if plan.contact is not None and (max_time_s is None or limit >= plan.duration_s):
                pose = self._interp(plan.start, target, plan.contact_fraction or 0.0)
                self._set_tool(pose)
                c = plan.contact
                self.stats.collisions += 1
                if c.kind == "object" and c.object_class is not None and c.object_class != TARGET:
                    self.stats.non_target_touches += 1
                self._event("collision", pose=pose.as_list(), contact=c.describe(),
                            object_id=c.object_id)
                return MoveOutcome(pose, False, True, c, limit)
            if max_time_s is not None and max_time_s < plan.duration_s and max_time_s < t_total:
                dist = _trapezoid_pos(max_time_s, *dom) if t_total > 0 else 0.0
                s = dist / dom[0] if dom[0] > 0 else 1.0
                pose = self._interp(plan.start, target, min(1.0, s))
                self._set_tool(pose)
                self._event("move", pose=pose.as_list(), reached=False, stopped_early=True)
                return MoveOutcome(pose, False, False, None, max_time_s, stopped_early=True)
            self._set_tool(target)
            self._event("move", pose=target.as_list(), reached=True, linear=linear)
            return MoveOutcome(target, True, False, None, limit)

    def _set_tool(self, pose: Pose) -> None:
        self.tool_pose = pose
        o = self.held_object()
        if o is not None and self._held_offset is not None:
            t = pose.matrix() @ self._held_offset
            o.x_mm, o.y_mm, o.top_z_mm = float(t[0, 3]), float(t[1, 3]), float(t[2, 3])
            o.yaw_deg = math.degrees(math.atan2(t[1, 0], t[0, 0]))

    # --- collision geometry --------------------------------------------------------------------
    def _tool_axes_xy(self, pose: Pose) -> tuple[np.ndarray, np.ndarray, float]:
        r = abc_to_matrix(pose.a_deg, pose.b_deg, pose.c_deg)
        tx, ty = r[:2, 0], r[:2, 1]
        yaw = math.degrees(math.atan2(tx[1], tx[0]))
        return tx / max(float(np.linalg.norm(tx)), 1e-9), ty / max(float(np.linalg.norm(ty)), 1e-9), yaw

    def pad_footprints(self, pose: Pose | None = None, width_mm: float | None = None) -> list[np.ndarray]:
        """The two finger pads' base-xy rectangles (4 x 2 each) at a pose and opening."""
        pose = pose or self.tool_pose
        w = self.width_mm if width_mm is None else width_mm
        g = self.config.gripper
        _tx, ty, yaw = self._tool_axes_xy(pose)
        off = w / 2.0 + g.pad_thickness_mm / 2.0
        out = []
        for sgn in (1.0, -1.0):
            cx, cy = pose.x_mm + sgn * off * ty[0], pose.y_mm + sgn * off * ty[1]
            out.append(rect_corners(cx, cy, yaw, g.pad_width_mm, g.pad_thickness_mm))
        return out

    def _palm_footprint(self, pose: Pose) -> np.ndarray:
        g = self.config.gripper
        _tx, _ty, yaw = self._tool_axes_xy(pose)
        return rect_corners(pose.x_mm, pose.y_mm, yaw, g.pad_width_mm,
                            self.width_mm + 2.0 * g.pad_thickness_mm)

    def _surfaces_under(self, poly: np.ndarray, *, exclude_id: int | None,
                        ref_xy: tuple[float, float]) -> tuple[float, Contact | None, str]:
        """Highest surface under a footprint, and what it is."""
        best_z = -math.inf
        best: tuple[str, int | None, str | None, int | None] = ("floor", None, None, None)
        ref_cell = self.world.cell_at(*ref_xy)
        x0, x1, y0, y1 = self.world.bounds_mm
        pmin, pmax = poly.min(axis=0), poly.max(axis=0)
        for c in self.world.cells:
            if pmax[0] <= c.x0_mm or pmin[0] >= c.x1_mm or pmax[1] <= c.y0_mm or pmin[1] >= c.y1_mm:
                continue
            if polygons_overlap(poly, c.corners(), tol_mm=0.0) and c.surface_z_mm > best_z:
                best_z = c.surface_z_mm
                kind = "step" if (ref_cell is not None and c.surface_z_mm > ref_cell.surface_z_mm) else "layer_surface"
                best = (kind, None, None, c.layer)
        off_table = pmin[0] < x0 or pmax[0] > x1 or pmin[1] < y0 or pmax[1] > y1
        if off_table and self.world.floor_z_mm > best_z:
            best_z, best = self.world.floor_z_mm, ("floor", None, None, None)
        for o in self.world.objects:
            if o.id == exclude_id or o.id == self.held_id:
                continue
            if o.top_z_mm <= best_z:
                continue
            if abs(o.x_mm - ref_xy[0]) > 200 or abs(o.y_mm - ref_xy[1]) > 200:
                continue
            if polygons_overlap(poly, o.footprint(), tol_mm=0.0):
                best_z, best = o.top_z_mm, ("object", o.id, o.class_name, o.layer)
        bz, bkind = self._box_under(poly)
        if bz is not None and bz > best_z:
            best_z, best = bz, (bkind, None, None, None)
        kind, oid, ocls, layer = best
        return best_z, Contact(kind, "", oid, ocls, layer, best_z), kind

    def _box_under(self, poly: np.ndarray) -> tuple[float | None, str]:
        b = self.config.box
        hx, hy = b.opening_x_mm / 2.0, b.opening_y_mm / 2.0
        outer = rect_corners(b.center_x_mm, b.center_y_mm, 0.0, 2 * (hx + b.wall_mm), 2 * (hy + b.wall_mm))
        if not polygons_overlap(poly, outer, tol_mm=0.0):
            return None, "box"
        inner = np.array([[b.center_x_mm - hx, b.center_y_mm - hy], [b.center_x_mm + hx, b.center_y_mm + hy]])
        inside = np.all((poly >= inner[0]) & (poly <= inner[1]))
        return (b.top_z_mm - b.depth_mm if inside else b.top_z_mm), "box"

    def _contact_at(self, pose: Pose) -> Contact | None:
        """The first thing the gripper (or what it holds) penetrates at this pose, if any."""
        ref = (pose.x_mm, pose.y_mm)
        for pad in self.pad_footprints(pose):
            z, c, _k = self._surfaces_under(pad, exclude_id=None, ref_xy=ref)
            if z > pose.z_mm + _EPS_MM and c is not None:
                return Contact(c.kind, "pad", c.object_id, c.object_class, c.layer, z)
        palm_z = pose.z_mm + self.config.gripper.finger_length_mm
        z, c, _k = self._surfaces_under(self._palm_footprint(pose), exclude_id=None, ref_xy=ref)
        if z > palm_z + _EPS_MM and c is not None:
            return Contact(c.kind, "palm", c.object_id, c.object_class, c.layer, z)
        o = self.held_object()
        if o is not None and self._held_offset is not None:
            t = pose.matrix() @ self._held_offset
            yaw = math.degrees(math.atan2(t[1, 0], t[0, 0]))
            fp = rect_corners(float(t[0, 3]), float(t[1, 3]), yaw, o.length_mm, o.width_mm)
            bottom = float(t[2, 3]) - o.height_mm
            z, c, _k = self._surfaces_under(fp, exclude_id=o.id, ref_xy=(float(t[0, 3]), float(t[1, 3])))
            if z > bottom + _EPS_MM and c is not None:
                return Contact(c.kind, "held_object", c.object_id, c.object_class, c.layer, z)
        return None

    def _scene_top_mm(self) -> float:
        tops = [c.surface_z_mm for c in self.world.cells] + [self.config.box.top_z_mm]
        tops += [o.top_z_mm for o in self.world.objects if o.id != self.held_id]
        return max(tops)

    def _first_contact(self, start: Pose, target: Pose) -> tuple[float | None, Contact | None]:
        step = self.config.motion.collision_step_mm
        d = start.distance_mm(target)
        ang = start.angle_to_deg(target)
        n = max(1, int(math.ceil(max(d / step, ang / 1.0))))
        top = self._scene_top_mm()
        held = self.held_object()
        low = held.height_mm if held is not None else 0.0
        prev_s = 0.0
        for i in range(1, n + 1):
            s = i / n
            p_s = start.position + (target.position - start.position) * s
            pose = self._interp(start, target, s) if ang > 1e-9 else Pose(
                float(p_s[0]), float(p_s[1]), float(p_s[2]), target.a_deg, target.b_deg, target.c_deg)
            if pose.z_mm - low > top + _EPS_MM:
                prev_s = s
                continue  # above everything: nothing to touch
            c = self._contact_at(pose)
            if c is not None:
                lo, hi = prev_s, s
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    if self._contact_at(self._interp(start, target, mid)) is None:
                        lo = mid
                    else:
                        hi = mid
                final = self._contact_at(self._interp(start, target, hi)) or c
                return lo, final
            prev_s = s
        return None, None

    # --- gripper -------------------------------------------------------------------------------
    def gripper_open(self, width_mm: float) -> ReleaseOutcome:
        """Open to ``width_mm``: a held object is released (placed over the box, else dropped)."""
        with self._lock:
            g = self.config.gripper
            w = max(0.0, min(g.max_width_mm, float(width_mm)))
            released, placed, dropped = None, False, False
            o = self.held_object()
            if o is not None:
                released = o.id
                self.held_id, self._held_offset = None, None
                b = self.config.box
                in_box = (abs(o.x_mm - b.center_x_mm) <= b.opening_x_mm / 2.0
                          and abs(o.y_mm - b.center_y_mm) <= b.opening_y_mm / 2.0)
                if in_box:
                    placed = True
                    self.world.objects.remove(o)
                    self.placed_objects.append(o)
                    self.stats.placed += 1
                    if o.is_target:
                        self.stats.placed_targets += 1
                    else:
                        self.stats.placed_non_targets += 1
                    self._event("place", object_id=o.id, object_class=o.class_name)
                else:
                    dropped = True
                    self.stats.drops += 1
                    cell = self.world.cell_at(o.x_mm, o.y_mm)
                    if cell is None:
                        self.world.objects.remove(o)
                    else:  # it falls flat onto the surface below (may overlap a neighbour)
                        o.top_z_mm = cell.surface_z_mm + o.height_mm
                        o.layer = cell.layer
                    self._event("drop", object_id=o.id, x_mm=o.x_mm, y_mm=o.y_mm,
                                on_table=cell is not None)
            self.width_mm = w
            # opening wider can push the pads into a neighbour
            contact = None
            ref = (self.tool_pose.x_mm, self.tool_pose.y_mm)
            for pad in self.pad_footprints():
                z, c, _k = self._surfaces_under(pad, exclude_id=None, ref_xy=ref)
                if z > self.tool_pose.z_mm + _EPS_MM and c is not None and c.kind == "object":
                    contact = Contact("object", "pad", c.object_id, c.object_class, c.layer, z)
                    self.stats.collisions += 1
                    if c.object_class != TARGET:
                        self.stats.non_target_touches += 1
                    self._event("collision", contact=contact.describe(), object_id=c.object_id,
                                during="gripper_open")
                    break
            self._event("gripper_open", width_mm=w, released=released)
            return ReleaseOutcome(released, placed, dropped, w, contact)

    def drop_held(self) -> int | None:
        """The held object slips out of the closed fingers (a fault injection): it falls onto
        the surface below (or off the table), like a release away from the box. Counted in
        ``stats.drops`` and ``stats.slips``; returns its id (None when nothing was held)."""
        with self._lock:
            o = self.held_object()
            if o is None:
                return None
            self.held_id, self._held_offset = None, None
            self.stats.drops += 1
            self.stats.slips += 1
            cell = self.world.cell_at(o.x_mm, o.y_mm)
            if cell is None:
                self.world.objects.remove(o)
            else:
                o.top_z_mm = cell.surface_z_mm + o.height_mm
                o.layer = cell.layer
            self._event("drop", object_id=o.id, x_mm=o.x_mm, y_mm=o.y_mm, on_table=cell is not None,
                        slipped=True)
            return o.id

    def gripper_close(self, force_pct: float = 50.0) -> GraspOutcome:
        """Close the pads at the current tool pose; HELD iff the geometry is right.

        Held iff an object lies between the pads with its centre within ``center_tol_mm`` of the
        TCP (xy), the pinch axis (tool y) within ``angle_tol_deg`` of its short axis, the
        fingertips at or above its layer surface and at least ``min_grip_depth_mm`` below its
        top, and the opening wider than its short side + ``open_clearance_mm``.
        """
        with self._lock:
            g = self.config.gripper
            pose = self.tool_pose
            if self.held_id is not None:
                o = self.held_object()
                assert o is not None
                return GraspOutcome(True, self.width_mm, o.id, "already_held")
            tx, ty, yaw = self._tool_axes_xy(pose)
            between = rect_corners(pose.x_mm, pose.y_mm, yaw, g.pad_width_mm, max(self.width_mm, 0.01))
            cands = []
            for o in self.world.objects:
                if o.bottom_z_mm >= pose.z_mm + g.finger_length_mm or o.top_z_mm <= pose.z_mm:
                    continue  # not at the fingers' height
                if polygons_overlap(between, o.footprint(), tol_mm=0.0):
                    d = math.hypot(o.x_mm - pose.x_mm, o.y_mm - pose.y_mm)
                    cands.append((d, o))
            if not cands:
                self.width_mm = 0.0
                self.stats.picks_failed += 1
                self._event("grasp", held=False, reason="nothing_between_fingers")
                return GraspOutcome(False, 0.0, None, "nothing_between_fingers")
            d, o = min(cands, key=lambda t: t[0])
            along, across = o.axes_xy()
            # angle between the pinch axis and the object's short axis (undirected)
            cosang = abs(float(ty @ across))
            ang = math.degrees(math.acos(min(1.0, cosang)))
            surface = o.top_z_mm - o.height_mm
            extent = abs(float(ty @ across)) * o.width_mm + abs(float(ty @ along)) * o.length_mm
            reason = "ok"
            if d > g.center_tol_mm:
                reason = "off_centre"
            elif ang > g.angle_tol_deg:
                reason = "wrong_axis"
            elif pose.z_mm < surface - _EPS_MM:
                reason = "below_surface"
            elif pose.z_mm > o.top_z_mm - g.min_grip_depth_mm + _EPS_MM:
                reason = "too_shallow"
            elif self.width_mm <= o.width_mm + g.open_clearance_mm:
                reason = "opening_too_narrow"
            if not o.is_target:
                self.stats.non_target_touches += 1
            if reason != "ok":
                self.width_mm = 0.0
                self.stats.picks_failed += 1
                self._event("grasp", held=False, reason=reason, object_id=o.id,
                            offset_mm=round(d, 3), angle_deg=round(ang, 3))
                return GraspOutcome(False, 0.0, o.id, reason)
            self.width_mm = float(min(extent, o.width_mm / max(cosang, 1e-6)))
            self.held_id = o.id
            obj_t = np.eye(4)
            obj_t[:3, :3] = abc_to_matrix(0.0, 0.0, o.yaw_deg)
            obj_t[:3, 3] = o.top_center()
            self._held_offset = np.linalg.inv(pose.matrix()) @ obj_t
            o.layer = None
            self.stats.picks_ok += 1
            self._event("grasp", held=True, object_id=o.id, object_class=o.class_name,
                        offset_mm=round(d, 3), angle_deg=round(ang, 3), force_pct=force_pct)
            return GraspOutcome(True, self.width_mm, o.id, "held")

    # --- seeing --------------------------------------------------------------------------------
    def render(self, *, tool_pose: Pose | None = None, rng: np.random.Generator | None = None,
               lighting: Lighting | None = None, blur: MotionBlur | None = None) -> RenderResult:
        """The camera's view with the TRUE hand-eye; per-frame lighting jitter and noise from
        ``rng`` (default: the cell's own frame generator)."""
        with self._lock:
            g = rng if rng is not None else self.rng
            light = lighting or jitter_lighting(self.scene_lighting, g,
                                                self.config.render.frame_gain_jitter)
            return self.renderer.render(self.world, self.camera_pose(tool_pose), rng=g,
                                        lighting=light, blur=blur)

    def ground_truth(self, tool_pose: Pose | None = None, *,
                     with_masks: bool = True) -> list[ObjectTruth]:
        """Every object's truth in the view from ``tool_pose`` (default: now): class, layer,
        base pose, top-face centre in that camera frame, mask and centroid in that image."""
        with self._lock:
            res = self.renderer.render(self.world, self.camera_pose(tool_pose), ids_only=True)
            return truths_in_view(self.world, res, self.camera_model, with_masks=with_masks)

    def summary(self) -> dict[str, Any]:
        """Counters and tray state for logs."""
        return {"stats": self.stats.as_dict(), "objects_left": len(self.world.objects),
                "targets_left": len(self.world.targets), "tray": self.tray_index,
                "held": self.held_id}

