"""One small action per state. Each receives the cell context, does its bounded work and returns
the name of an outcome event (or None to wait for an external event). Actions never trigger
transitions; the controller feeds the returned outcome through the queue."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from drivers.errors import Cancelled, DeviceError
from drivers.interfaces import Frame, GraspResult, GripperStatus
from drivers.robotiq import MAJOR_FAULT_MIN
from perception.geometry import Pose, camera_pose, invert
from perception.planning import GuardError, PlanParams, check_pose, layer_surfaces_z, plan_pinches
from perception.types import StereoPair
from states.context import Calib, CellContext, CycleData
from states.machine import State


def _move(ctx: CellContext, pose: Pose, *, linear: bool, what: str, floor_z_mm: float | None = None) -> Pose:
    """Every motion goes through here: the guards, the audit hook, the bounded driver call."""
    check_pose(pose, plan_params(ctx), floor_z_mm=floor_z_mm, what=what)
    if ctx.on_motion is not None:
        ctx.on_motion(what, pose)
    reached = ctx.robot.move_to(pose, linear=linear, timeout_s=ctx.remaining_s())
    ctx.last_motion_done_s = ctx.clock.now()
    return reached


def plan_params(ctx: CellContext) -> PlanParams:
    """The planner's parameters from the configuration."""
    c, t, w = ctx.config.cycle, ctx.config.target, ctx.config.workspace
    return PlanParams(
        layer_depths_mm=tuple(ctx.calib.layer_depths_mm), length_mm=t.length_mm, width_mm=t.width_mm,
        height_mm=t.height_mm, approach_above_mm=c.approach_above_mm,
        pinch_above_surface_mm=c.pinch_above_surface_mm, open_width_mm=c.open_width_mm,
        min_open_clearance_mm=c.min_open_clearance_mm, finger_width_mm=c.finger_width_mm,
        finger_thickness_mm=c.finger_thickness_mm, neighbour_clearance_mm=c.neighbour_clearance_mm,
        workspace_x_mm=w.x_mm, workspace_y_mm=w.y_mm, workspace_z_mm=w.z_mm,
        finger_length_mm=c.finger_length_mm, table_cells=tuple(ctx.config.calibration.table.cells()),
    )


def home_pose(ctx: CellContext) -> Pose:
    """The capture pose."""
    return Pose(*ctx.config.cycle.home_pose)


def home(ctx: CellContext) -> str:
    """Go to the capture pose and start a new cycle.

    After a reset the arm may be anywhere, low and with a part gripped: it first retreats
    straight up to the capture height, releases a part that is still held over the box (see
    :func:`_release_at_box`), and only then goes home.
    """
    ctx.counters.cycles += 1
    ctx.cycle = CycleData(cycle=ctx.counters.cycles, started_s=ctx.clock.now())
    target = home_pose(ctx)
    here = ctx.robot.pose(timeout_s=ctx.remaining_s(2.0))
    if here.z_mm < target.z_mm - 1.0 and here.distance_mm(target) > 1.0:
        _move(ctx, Pose(here.x_mm, here.y_mm, target.z_mm, here.a_deg, here.b_deg, here.c_deg),
              linear=True, what="retreat")
    if ctx.needs_place_after_reset:
        _release_at_box(ctx)
    _move(ctx, target, linear=False, what="home")
    return "homed"


def _release_at_box(ctx: CellContext) -> None:
    """Carry a part still gripped after a reset to the box and let it go there.

    A gripper whose fault was left uncleared by :func:`recover` is re-activated here, over the
    box: a Robotiq activation (rACT 0 -> 1) drives the fingers to their stops, which releases
    the part, so this is the one place where that is safe. The flags are cleared only once the
    part is out, so a fault on the way makes the next reset try again.
    """
    _move(ctx, Pose(*ctx.config.cycle.place_pose), linear=False, what="place")
    held = ctx.gripper.status(timeout_s=ctx.remaining_s(1.0)).object_held
    if ctx.activate_gripper_at_box:
        if ctx.log is not None:
            ctx.log.warning("gripper_reactivated_over_box", part_held=held)
        ctx.gripper.activate(timeout_s=ctx.remaining_s(10.0))
        ctx.activate_gripper_at_box = False
    ctx.gripper.open(ctx.config.cycle.open_width_mm, timeout_s=ctx.remaining_s())
    ctx.needs_place_after_reset = False
    if held:
        ctx.counters.placed += 1


#: A frame repeating the previous one is taken again once, after this wait (a few frame
#: periods at 30 fps: a late buffer has been replaced by then, a frozen stream has not).
FROZEN_RETRY_WAIT_S = 0.1
#: Keys of ``Frame.exposure`` holding the camera's own frame number or buffer time stamp
#: (the sim's frame counter, the C920's V4L2 buffer time); they grow with every new exposure.
FRAME_COUNTER_KEYS = ("frame", "pos_msec")


def frame_repeats(new: Frame, old: Frame) -> str | None:
    """Why ``new`` is not a new exposure after ``old``; None when it is.

    A real sensor never delivers two bit-identical textured images (shot noise), and every
    capture is exposed after the motion that followed the previous one, so an identical image,
    a time stamp that did not advance or a camera frame counter that did not grow all mean
    the camera handed out an old buffer (a frozen stream). Blank images are exempt from the
    pixel test: two black frames are alike without being the same exposure, and
    :func:`detect` deals with a blank view.
    """
    if new.stamp_s <= old.stamp_s:
        return f"its time stamp {new.stamp_s:.3f} s is not after the previous frame's {old.stamp_s:.3f} s"
    for key in FRAME_COUNTER_KEYS:
        a, b = old.exposure.get(key), new.exposure.get(key)
        if isinstance(a, int | float) and isinstance(b, int | float) and a > 0 and b <= a:
            return f"the camera's {key} did not advance ({a} -> {b})"
    if (new.image.shape == old.image.shape and np.array_equal(new.image, old.image)
            and float(np.std(new.image)) >= BLANK_STD_DN):
        return "its image is identical, pixel for pixel, to the previous frame's"
    return None


def _grab(ctx: CellContext, not_before_s: float) -> Frame:
    frame = ctx.camera.capture(timeout_s=ctx.remaining_s(), not_before_s=not_before_s)
    if frame.tool_pose is None:
        frame = type(frame)(frame.image, frame.stamp_s, ctx.robot.pose(timeout_s=ctx.remaining_s(2.0)),
                            frame.exposure)
    return frame


def _fresh_frame(ctx: CellContext, not_before_s: float) -> Frame:
    """A frame that is a new exposure: one that repeats the last one is taken again once, and
    a second repeat is a camera fault (a frozen stream would otherwise feed the stereo step a
    zero-disparity pair, or a picture of parts already picked)."""
    frame = _grab(ctx, not_before_s)
    last = ctx.last_frame
    why = None if last is None else frame_repeats(frame, last)
    if why is None:
        return frame
    if ctx.log is not None:
        ctx.log.warning("camera_frame_repeated", reason=why, then="capture again once")
    if not ctx.clock.sleep(FROZEN_RETRY_WAIT_S, ctx.cancel):
        raise Cancelled("camera", "capture cancelled")
    again = _grab(ctx, not_before_s)
    assert last is not None
    again_why = frame_repeats(again, last) or frame_repeats(again, frame)
    if again_why is not None:
        first = "" if again_why == why else f" (first: {why})"
        raise DeviceError("camera", f"frozen stream: {again_why}, again after one re-capture{first}; "
                          "check the USB cable, replug the camera, then reset")
    return again


def capture(ctx: CellContext) -> str:
    """Take one image, exposed after the last motion finished and the camera settled."""
    not_before = ctx.last_motion_done_s + ctx.config.cycle.settle_s
    frame = _fresh_frame(ctx, not_before)
    ctx.last_frame = frame
    ctx.cycle.frames.append(frame)
    ctx.recorder.image("/camera/image", frame, cycle=ctx.cycle.cycle)
    return "captured"


def shift(ctx: CellContext) -> str:
    """Move the camera ``baseline_mm`` along its own +x axis (a straight line)."""
    first = ctx.cycle.frames[0].tool_pose
    assert first is not None
    t_base_cam = camera_pose(first, ctx.calib.t_tool_cam)
    d_base = t_base_cam[:3, :3] @ np.array([ctx.config.cycle.baseline_mm, 0.0, 0.0])
    target = first.translated(*d_base)
    _move(ctx, target, linear=True, what="shift")
    return "shifted"


#: Below this standard deviation (grey levels) an image is blank, not a view of the tray.
BLANK_STD_DN = 2.0


def detect(ctx: CellContext) -> str:
    """Run the detector on the first image."""
    frame = ctx.cycle.frames[0]
    if float(np.std(frame.image)) < BLANK_STD_DN:
        # a blank view (lens covered, light off, a dead sensor) says nothing about the tray:
        # look again (bounded by max_recaptures), never conclude "tray empty" from it
        ctx.counters.recaptures += 1
        ctx.recaptures_in_a_row += 1
        ctx.recorder.message("/monopick/detections", {"cycle": ctx.cycle.cycle, "detections": [],
                                                      "blank_image": True}, stamp_s=frame.stamp_s)
        return "blurred"
    prepare = getattr(ctx.layers, "prepare", None)
    if prepare is not None and len(ctx.cycle.frames) >= 2:
        prepare(stereo_pair(ctx))  # the layer stage's images-only work runs beside the detector
    dets = ctx.detector.detect(frame.image)
    ctx.cycle.detections = dets
    ctx.recorder.message("/monopick/detections", {
        "cycle": ctx.cycle.cycle, "detections": [d.to_dict() for d in dets],
    }, stamp_s=frame.stamp_s)
    if not any(d.is_target for d in dets):
        return "tray_empty"
    return "detected"


def make_stereo_pair(fa: Frame, fb: Frame, calib: Calib, *, object_height_mm: float) -> StereoPair:
    """Two captures with the motion between them measured from the robot's reported poses,
    expressed in the first camera's frame through the hand-eye rotation."""
    if fa.tool_pose is None or fb.tool_pose is None:
        raise ValueError("both captures need the robot pose they were taken at")
    ta = camera_pose(fa.tool_pose, calib.t_tool_cam)
    tb = camera_pose(fb.tool_pose, calib.t_tool_cam)
    t_ab = invert(ta) @ tb
    return StereoPair(
        image_a=fa.image, image_b=fb.image,
        displacement_cam_mm=(float(t_ab[0, 3]), float(t_ab[1, 3]), float(t_ab[2, 3])),
        camera=calib.camera, layer_depths_mm=tuple(calib.layer_depths_mm),
        object_height_mm=object_height_mm, rotation_ab=t_ab[:3, :3],
    )


def stereo_pair(ctx: CellContext) -> StereoPair:
    """The cycle's two captures as a stereo pair."""
    return make_stereo_pair(ctx.cycle.frames[0], ctx.cycle.frames[1], ctx.calib,
                            object_height_mm=ctx.config.target.height_mm)


def layer(ctx: CellContext) -> str:
    """Place every detection in 3-D and decide each target's layer."""
    pair = stereo_pair(ctx)
    targets = ctx.layers.estimate(pair, ctx.cycle.detections, ctx.calib)
    for ev in getattr(ctx.layers, "helper_events", list)():  # its helper process started / failed
        if ctx.log is not None:
            (ctx.log.warning if ev["event"] == "helper_failed" else ctx.log.info)(
                "perception_" + ev.pop("event"), cycle=ctx.cycle.cycle, **ev)
    for t in targets:
        if t.detection.is_target and not t.ambiguous and not math.isfinite(t.depth_mm):
            t.ambiguous, t.layer, t.reason = True, None, "depth is not a number"
    ctx.cycle.targets = targets
    ctx.recorder.message("/monopick/targets", {
        "cycle": ctx.cycle.cycle, "baseline_mm": pair.baseline_mm,
        "targets": [t.to_dict() for t in targets],
    })
    return "layered"


def plan(ctx: CellContext) -> str:
    """Choose the next target and its pinch; ``unpickable`` when none can be picked now."""
    if not ctx.cycle.plans:
        first = ctx.cycle.frames[0].tool_pose
        assert first is not None
        t_base_cam = camera_pose(first, ctx.calib.t_tool_cam)
        plans, rejected = plan_pinches(ctx.cycle.targets, camera=ctx.calib.camera,
                                       t_base_cam=t_base_cam, params=plan_params(ctx))
        ctx.cycle.plans = plans
        ctx.recorder.message("/monopick/plan", {
            "cycle": ctx.cycle.cycle, "plans": [p.to_dict() for p in plans],
            "rejected": [{"index": r.index, "reason": r.reason} for r in rejected],
        })
        if not plans:
            ctx.counters.recaptures += 1
            ctx.recaptures_in_a_row += 1
            if not ctx.may_recapture():
                ctx.counters.ambiguous_skipped += len(rejected)
            return "unpickable"
    ctx.cycle.current = ctx.cycle.plans.pop(0)
    return "planned"


def pinch(ctx: CellContext) -> str:
    """Algorithm 3: above the target, open, straight down to the safe pinch height, pinch."""
    pl = ctx.cycle.current
    assert pl is not None
    _move(ctx, pl.approach, linear=False, what="approach")
    ctx.gripper.open(pl.open_width_mm, timeout_s=ctx.remaining_s())
    _move(ctx, pl.pinch, linear=True, what="descend", floor_z_mm=pl.surface_z_mm + 3.0)
    ctx.counters.picks_attempted += 1
    result = ctx.gripper.pinch(force_pct=ctx.config.cycle.pinch_force_pct, timeout_s=ctx.remaining_s())
    ctx.cycle.holding = result is GraspResult.HELD
    if ctx.cycle.holding:
        ctx.counters.picks_held += 1
        ctx.counters.empty_in_a_row = 0
    else:
        ctx.counters.picks_empty += 1
        ctx.counters.empty_in_a_row += 1
    ctx.recorder.message("/monopick/grasp", {"cycle": ctx.cycle.cycle, "result": result.value,
                                             "plan": pl.to_dict()})
    return "pinched"


def lift(ctx: CellContext) -> str:
    """Straight up to the lift height; a part that was held must still be held."""
    pl = ctx.cycle.current
    assert pl is not None
    lowest = min(layer_surfaces_z(camera_pose(ctx.cycle.frames[0].tool_pose, ctx.calib.t_tool_cam),  # type: ignore[arg-type]
                                  tuple(ctx.calib.layer_depths_mm)))
    up = Pose(pl.pinch.x_mm, pl.pinch.y_mm, lowest + ctx.config.cycle.lift_above_lowest_mm,
              pl.pinch.a_deg, pl.pinch.b_deg, pl.pinch.c_deg)
    if not ctx.cycle.holding:
        # closed on nothing: open again on the way out so the fingers are ready and safe
        _move(ctx, up, linear=True, what="lift")
        ctx.gripper.open(ctx.config.cycle.open_width_mm, timeout_s=ctx.remaining_s())
        n, limit = ctx.counters.empty_in_a_row, ctx.config.cycle.max_empty_pinches
        if n >= limit:
            # up and open: a safe place to stop. Every pinch since the last part closed on
            # nothing: the cell sees parts that are not where it thinks (a stale or wrong view,
            # hand-eye or layer calibration); another cycle would only repeat it
            ctx.counters.empty_in_a_row = 0
            raise EmptyPinches(f"cell: {n} pinches in a row closed on nothing; check the camera view "
                               "and the hand-eye and layer calibration, then reset")
        return "lifted"
    _move(ctx, up, linear=True, what="lift")
    st = ctx.gripper.status(timeout_s=ctx.remaining_s(1.0))
    _check_gripper_after_lift(st)
    if not st.object_held:
        ctx.cycle.holding = False
        raise PartLost("gripper: the part was lost during Lift (object status no longer contact)")
    return "lifted"


def _check_gripper_after_lift(st: GripperStatus) -> None:
    """A major gripper fault (gFLT >= 0x0D: activation fault, scissor interference, automatic
    release done) ends the cycle here, in Lift, not at the box: the gripper takes no command
    until it is re-activated, and the cell must not carry on as if the part were secure.
    ``holding`` stays as it was, so the reset's recovery re-activates it over the box only."""
    if st.fault_code < MAJOR_FAULT_MIN:
        return
    text = st.fault_text or "major fault"
    part = "a part still between the fingers" if st.object_held else "the part no longer reported held: check where it is"
    raise DeviceError("gripper", f"fault 0x{st.fault_code:02X} ({text}) after the Lift, with {part}; "
                      "the reset re-activates the gripper over the box", code=st.fault_code)


class PartLost(RuntimeError):
    """The held part is gone: a fault, the operator must check where it fell."""


class EmptyPinches(RuntimeError):
    """Pinch after pinch found nothing where perception put a part: a fault, not a loop."""


class RecoveryRefused(DeviceError):
    """The reset cannot be completed safely as things stand; the message says what to do."""


def place(ctx: CellContext) -> str:
    """To the box, release, and count it."""
    _move(ctx, Pose(*ctx.config.cycle.place_pose), linear=False, what="place")
    ctx.gripper.open(ctx.config.cycle.open_width_mm, timeout_s=ctx.remaining_s())
    ctx.cycle.holding = False
    ctx.counters.placed += 1
    ctx.recaptures_in_a_row = 0
    ctx.counters.cycle_times_s.append(ctx.clock.now() - ctx.cycle.started_s)
    return "placed"


def safe_state(ctx: CellContext) -> None:
    """Fault and Stopped: no motion, robot stopped, gripper holding what it holds.

    A held part stays gripped (never dropped mid-air); an empty gripper is left as it is (never
    closed on nothing). Servo off only when the configuration asks for it.
    """
    ctx.robot.stop()
    if ctx.config.safety.servo_off_on_fault:
        try:
            ctx.robot.servo(False, timeout_s=ctx.remaining_s(5.0))
        except Exception as e:  # noqa: BLE001 - the safe state must complete; the cause is logged
            if ctx.log is not None:
                ctx.log.warning("servo_off_failed", error=str(e))
    ctx.needs_recovery = True
    return None


def recover(ctx: CellContext) -> None:
    """After an operator reset: clear alarms, re-arm the devices (raises when it cannot).

    Re-activating the gripper (what clears a major fault: rACT 0 -> 1) drives the fingers to
    their stops and so releases whatever they hold. With a part held (the gripper says so, or
    the cycle believed so when it stopped) that is left to :func:`home`, which first carries the
    part over the box; if the arm cannot be re-armed to get there, the reset is refused.
    """
    if not ctx.needs_recovery:
        return None
    try:
        ctx.robot.reset_alarm(timeout_s=ctx.remaining_s(5.0))
        ctx.robot.servo(True, timeout_s=ctx.remaining_s(5.0))
    except DeviceError as e:
        st_or_none = _gripper_status_quiet(ctx)
        if st_or_none is not None and _must_defer(ctx, st_or_none):
            raise _refused(st_or_none, e) from e
        raise
    st = ctx.gripper.status(timeout_s=ctx.remaining_s(2.0))
    defer = _must_defer(ctx, st)
    if defer:
        try:
            _require_arm_ready(ctx)
        except DeviceError as e:
            raise _refused(st, e) from e
        if ctx.log is not None:
            ctx.log.warning("gripper_activation_deferred", gripper=_gripper_state(st),
                            reason="a part is held: re-activation opens the fingers; done over the box")
    elif _gripper_needs_activation(st):
        ctx.gripper.activate(timeout_s=ctx.remaining_s(10.0))
    ctx.activate_gripper_at_box = defer
    ctx.needs_recovery = False
    ctx.needs_place_after_reset = _part_held(ctx, st)
    ctx.cycle = CycleData(cycle=ctx.counters.cycles)
    return None


def _gripper_needs_activation(st: GripperStatus) -> bool:
    return bool(st.fault_code) or not st.activated


def _part_held(ctx: CellContext, st: GripperStatus) -> bool:
    """The gripper reports a part, or the cycle held one when it stopped, or one is still
    waiting to be put in the box from an earlier reset: when in doubt, go to the box."""
    return st.object_held or ctx.cycle.holding or ctx.needs_place_after_reset


def _must_defer(ctx: CellContext, st: GripperStatus) -> bool:
    """The gripper needs re-activation while a part is in its fingers."""
    return _gripper_needs_activation(st) and _part_held(ctx, st)


def _gripper_status_quiet(ctx: CellContext) -> GripperStatus | None:
    try:
        return ctx.gripper.status(timeout_s=ctx.remaining_s(2.0))
    except DeviceError:
        return None


def _refused(st: GripperStatus, cause: DeviceError) -> RecoveryRefused:
    return RecoveryRefused("robot", f"reset refused: the gripper holds a part and needs re-activation "
                           f"({_gripper_state(st)}), which opens its fingers, so the arm must carry the "
                           f"part to the box first, but it cannot move ({cause}); make the arm ready "
                           "(alarm, servo, emergency stop) and reset again")


def _require_arm_ready(ctx: CellContext) -> None:
    """The arm can move now: servo on, no emergency stop, no error held."""
    rs = ctx.robot.status(timeout_s=ctx.remaining_s(2.0))
    if rs.estop or not rs.servo_on or rs.error_code:
        raise DeviceError("robot", f"not ready: servo {'on' if rs.servo_on else 'off'}, emergency stop "
                          f"{'pressed' if rs.estop else 'released'}, error {rs.error_code} {rs.error_text}".rstrip())


def _gripper_state(st: GripperStatus) -> str:
    if st.fault_code:
        return f"fault 0x{st.fault_code:02X}" + (f": {st.fault_text}" if st.fault_text else "")
    return "not activated"


ACTIONS: dict[State, Callable[[CellContext], str | None]] = {
    State.HOME: home,
    State.CAPTURE: capture,
    State.SHIFT: shift,
    State.DETECT: detect,
    State.LAYER: layer,
    State.PLAN: plan,
    State.PINCH: pinch,
    State.LIFT: lift,
    State.PLACE: place,
    State.FAULT: safe_state,
    State.STOPPED: safe_state,
    State.IDLE: recover,
}

__all__ = ["ACTIONS", "GuardError", "PartLost", "RecoveryRefused", "frame_repeats", "plan_params", "safe_state"]
