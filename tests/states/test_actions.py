"""The state actions on fake devices: a frozen camera is a camera fault after one re-capture, a
major gripper fault is caught in Lift, and a reset never re-activates the gripper (which opens
its fingers) while it holds a part anywhere but over the box."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from daemon.app import make_calib
from daemon.config import parse_config
from drivers.clock import FakeClock
from drivers.errors import DeviceError
from drivers.interfaces import Frame, GraspResult, GripperStatus, RobotStatus
from perception.geometry import Pose
from states import actions
from states.actions import FROZEN_RETRY_WAIT_S, PartLost, RecoveryRefused, frame_repeats
from states.context import CellContext

ROOT = Path(__file__).resolve().parents[2]
CFG = parse_config(yaml.safe_load((ROOT / "config" / "sim.yaml").read_text()))
HOME = Pose(*CFG.cycle.home_pose)
PLACE = Pose(*CFG.cycle.place_pose)


@dataclass
class Robot:
    """An arm that reaches every pose; ``fail_rearm`` makes reset_alarm/servo raise."""

    pose_now: Pose = HOME
    fail_rearm: bool = False
    fail_move_to: Pose | None = None
    status_now: RobotStatus = field(default_factory=lambda: RobotStatus(servo_on=True, moving=False, estop=False))
    is_connected: bool = True

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def move_to(self, pose: Pose, *, linear: bool, timeout_s: float) -> Pose:
        if self.fail_move_to is not None and pose.distance_mm(self.fail_move_to) < 1e-6:
            raise DeviceError("robot", "injected: move failed")
        self.pose_now = pose
        return pose

    def pose(self, *, timeout_s: float = 1.0) -> Pose:
        return self.pose_now

    def stop(self) -> None: ...

    def servo(self, on: bool, *, timeout_s: float = 5.0) -> None:
        if self.fail_rearm:
            raise DeviceError("robot", "servo on refused (injected)")

    def status(self, *, timeout_s: float = 1.0) -> RobotStatus:
        return self.status_now

    def reset_alarm(self, *, timeout_s: float = 2.0) -> None:
        if self.fail_rearm:
            raise DeviceError("robot", "alarm 1234 cannot be reset (injected)")


@dataclass
class Gripper:
    """A Robotiq-like gripper: a major fault refuses every motion; activation drives the fingers
    to their stops, releasing a held part; each release records where the arm was."""

    robot: Robot
    held: bool = False
    fault_code: int = 0
    activated: bool = True
    calls: list[str] = field(default_factory=list)
    released_at: list[Pose] = field(default_factory=list)
    is_connected: bool = True

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def _release(self) -> None:
        if self.held:
            self.held = False
            self.released_at.append(self.robot.pose_now)

    def activate(self, *, timeout_s: float) -> None:
        self.calls.append("activate")
        self.fault_code, self.activated = 0, True
        self._release()

    def open(self, width_mm: float, *, timeout_s: float) -> None:
        self.calls.append("open")
        if self.fault_code >= 0x0D:
            raise DeviceError("gripper", f"open: fault 0x{self.fault_code:02X}")
        self._release()

    def pinch(self, *, force_pct: float, timeout_s: float) -> GraspResult:
        self.calls.append("pinch")
        return GraspResult.HELD if self.held else GraspResult.EMPTY

    def status(self, *, timeout_s: float = 1.0) -> GripperStatus:
        return GripperStatus(activated=self.activated, mode="pinch", moving=False, object_held=self.held,
                             fault_code=self.fault_code, fault_text="activation fault" if self.fault_code else "")


class Camera:
    """Hands out the frames it is given, in order."""

    is_connected = True

    def __init__(self, frames: list[Frame]) -> None:
        self.frames = list(frames)
        self.calls = 0

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def capture(self, *, timeout_s: float, not_before_s: float | None = None) -> Frame:
        self.calls += 1
        return self.frames.pop(0)


def _ctx(frames: list[Frame] | None = None) -> tuple[CellContext, Robot, Gripper, Camera]:
    robot = Robot()
    gripper = Gripper(robot)
    camera = Camera(frames or [])
    ctx = CellContext(config=CFG, robot=robot, gripper=gripper, camera=camera, detector=None, layers=None,
                      calib=make_calib(CFG), clock=FakeClock(100.0), cancel=threading.Event())
    motions: list[tuple[str, Pose]] = []
    ctx.on_motion = lambda what, pose: motions.append((what, pose))
    ctx.motions = motions  # type: ignore[attr-defined]
    return ctx, robot, gripper, camera


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8)


def _frame(seed: int, stamp_s: float, n: int, image: np.ndarray | None = None) -> Frame:
    return Frame(_image(seed) if image is None else image, stamp_s, HOME, {"frame": n})


# ---- the camera -------------------------------------------------------------------------------
def test_new_exposures_are_not_repeats():
    assert frame_repeats(_frame(2, 1.1, 2), _frame(1, 1.0, 1)) is None


def test_a_repeat_is_the_same_picture_a_stamp_or_a_frame_number_that_did_not_advance():
    old = _frame(1, 1.0, 5)
    assert "identical" in (frame_repeats(_frame(1, 1.1, 6), old) or "")
    assert "time stamp" in (frame_repeats(_frame(2, 1.0, 6), old) or "")
    assert "frame did not advance" in (frame_repeats(_frame(2, 1.1, 5), old) or "")


def test_two_blank_frames_are_alike_without_being_a_frozen_stream():
    black = np.zeros((48, 64, 3), np.uint8)
    assert frame_repeats(_frame(0, 1.1, 2, black.copy()), _frame(0, 1.0, 1, black)) is None


def test_capture_takes_a_repeated_frame_again_once_and_goes_on_when_the_stream_moves():
    first, repeat, fresh = _frame(1, 100.5, 1), _frame(1, 100.6, 2), _frame(2, 100.8, 3)
    ctx, _, _, camera = _ctx([first, repeat, fresh])
    assert actions.capture(ctx) == "captured"
    t0 = ctx.clock.now()
    assert actions.capture(ctx) == "captured"
    assert camera.calls == 3
    assert ctx.clock.now() - t0 == pytest.approx(FROZEN_RETRY_WAIT_S)
    assert [f.stamp_s for f in ctx.cycle.frames] == [100.5, 100.8]
    assert ctx.last_frame is fresh


@pytest.mark.parametrize("kind", ["same picture", "stalled buffer"])
def test_capture_faults_on_a_frozen_camera_after_one_retry(kind):
    first = _frame(1, 100.5, 1)
    # a stuck image behind a live time stamp, or the driver's last buffer again (stamp, number)
    later = [_frame(1, 100.6, 2), _frame(1, 100.7, 3)] if kind == "same picture" else [first, first]
    ctx, _, _, camera = _ctx([first, *later])
    actions.capture(ctx)
    with pytest.raises(DeviceError) as e:
        actions.capture(ctx)
    assert e.value.device == "camera" and "frozen stream" in str(e.value)
    assert camera.calls == 3  # one retry, no more
    assert len(ctx.cycle.frames) == 1  # nothing spoiled reaches the stereo pair


def test_the_first_view_of_a_cycle_must_differ_from_the_last_view_of_the_one_before():
    a, b = _frame(1, 100.5, 1), _frame(2, 100.9, 2)
    ctx, *_ = _ctx([a, b, b, b])
    actions.capture(ctx)
    actions.capture(ctx)
    ctx.cycle = type(ctx.cycle)(cycle=2)  # Home starts a new cycle; the camera stalled meanwhile
    with pytest.raises(DeviceError, match="frozen"):
        actions.capture(ctx)


# ---- Lift -------------------------------------------------------------------------------------
def _lifting(held: bool, fault_code: int = 0) -> tuple[CellContext, Gripper]:
    ctx, robot, gripper, _ = _ctx()
    pinch = Pose(HOME.x_mm, HOME.y_mm, 20.0, 180.0, 0.0, 0.0)
    robot.pose_now = pinch
    ctx.cycle.frames.append(_frame(1, 100.0, 1))
    ctx.cycle.current = SimpleNamespace(pinch=pinch)  # type: ignore[assignment]  # lift reads .pinch only
    ctx.cycle.holding = held
    gripper.held, gripper.fault_code = held, fault_code
    return ctx, gripper


@pytest.mark.parametrize("code", [0x0D, 0x0E, 0x0F])
def test_a_major_gripper_fault_during_lift_faults_in_lift_naming_the_gripper(code):
    ctx, gripper = _lifting(held=True, fault_code=code)
    with pytest.raises(DeviceError) as e:
        actions.lift(ctx)
    assert e.value.device == "gripper" and e.value.code == code
    assert f"0x{code:02X}" in str(e.value) and "Lift" in str(e.value)
    assert ctx.cycle.holding  # the recovery must know a part is in the fingers
    assert [w for w, _ in ctx.motions] == ["lift"]  # type: ignore[attr-defined]
    assert "open" not in gripper.calls


def test_a_minor_gripper_fault_during_lift_is_ridden_out():
    ctx, _ = _lifting(held=True, fault_code=0x05)
    assert actions.lift(ctx) == "lifted" and ctx.cycle.holding


def test_a_part_lost_during_lift_is_still_part_lost():
    ctx, gripper = _lifting(held=True)
    ctx.cycle.holding, gripper.held = True, False
    with pytest.raises(PartLost):
        actions.lift(ctx)
    assert not ctx.cycle.holding


# ---- recovery after a reset ---------------------------------------------------------------------
def _faulted_holding(code: int = 0x0D) -> tuple[CellContext, Robot, Gripper]:
    """The cell in fault with a part in the fingers, the arm low over the table."""
    ctx, gripper = _lifting(held=True, fault_code=code)
    robot = gripper.robot
    robot.pose_now = Pose(HOME.x_mm, HOME.y_mm, 120.0, 180.0, 0.0, 0.0)
    ctx.needs_recovery = True
    return ctx, robot, gripper


def test_reset_with_a_held_part_and_a_major_fault_reactivates_only_over_the_box():
    ctx, robot, gripper = _faulted_holding()
    actions.recover(ctx)
    assert gripper.calls == [] and gripper.held  # nothing moved the fingers over the table
    assert ctx.activate_gripper_at_box and ctx.needs_place_after_reset and not ctx.needs_recovery
    assert actions.home(ctx) == "homed"
    assert [w for w, _ in ctx.motions] == ["retreat", "place", "home"]  # type: ignore[attr-defined]
    assert ctx.motions[0][1].z_mm == pytest.approx(HOME.z_mm)  # type: ignore[attr-defined]  # straight up first
    assert gripper.calls == ["activate", "open"]
    assert gripper.released_at == [PLACE]  # the part fell into the box
    assert ctx.counters.placed == 1
    assert not ctx.activate_gripper_at_box and not ctx.needs_place_after_reset
    assert robot.pose_now == HOME


def test_reset_without_a_part_reactivates_at_once():
    ctx, _, gripper = _faulted_holding()
    gripper.held, ctx.cycle.holding = False, False
    actions.recover(ctx)
    assert gripper.calls == ["activate"]
    assert not ctx.activate_gripper_at_box and not ctx.needs_place_after_reset


def test_a_part_the_cycle_believed_held_is_treated_as_held():
    ctx, _, gripper = _faulted_holding()
    gripper.held = False  # the status no longer says so (a stale object status in a fault)
    actions.recover(ctx)
    assert gripper.calls == [] and ctx.activate_gripper_at_box


def test_reset_with_a_held_part_and_a_healthy_gripper_only_opens_over_the_box():
    ctx, _, gripper = _faulted_holding(code=0)
    actions.recover(ctx)
    assert not ctx.activate_gripper_at_box
    actions.home(ctx)
    assert gripper.calls == ["open"] and gripper.released_at == [PLACE]


@pytest.mark.parametrize("why", ["rearm fails", "estop pressed"])
def test_reset_is_refused_when_the_arm_cannot_carry_the_part_to_the_box(why):
    ctx, robot, gripper = _faulted_holding()
    if why == "rearm fails":
        robot.fail_rearm = True
    else:
        robot.status_now = RobotStatus(servo_on=True, moving=False, estop=True)
    with pytest.raises(RecoveryRefused) as e:
        actions.recover(ctx)
    msg = str(e.value)
    assert "reset refused" in msg and "box" in msg and "0x0D" in msg
    assert gripper.calls == [] and gripper.held  # never re-activated over the table
    assert ctx.needs_recovery  # the controller refuses start until a reset succeeds


def test_a_failed_trip_to_the_box_keeps_the_part_pending_for_the_next_reset():
    ctx, robot, gripper = _faulted_holding()
    actions.recover(ctx)
    robot.fail_move_to = PLACE
    with pytest.raises(DeviceError):
        actions.home(ctx)
    assert gripper.calls == [] and gripper.held
    ctx.needs_recovery = True  # the safe state after the fault
    robot.fail_move_to = None
    actions.recover(ctx)
    assert gripper.calls == [] and ctx.activate_gripper_at_box and ctx.needs_place_after_reset
    actions.home(ctx)
    assert gripper.released_at == [PLACE]


# ---- pinches that close on nothing ---------------------------------------------------------------
def test_pinches_on_nothing_in_a_row_fault_in_lift_with_the_arm_up_and_open():
    limit = CFG.cycle.max_empty_pinches
    for k in range(1, limit + 1):
        ctx, gripper = _lifting(held=False)
        ctx.counters.empty_in_a_row = k
        if k < limit:
            assert actions.lift(ctx) == "lifted"
            continue
        with pytest.raises(actions.EmptyPinches, match="in a row closed on nothing"):
            actions.lift(ctx)
        assert [w for w, _ in ctx.motions] == ["lift"]  # type: ignore[attr-defined]
        assert gripper.calls[-1].startswith("open")  # raised after the fingers are open and up
        assert ctx.counters.empty_in_a_row == 0  # a reset starts counting afresh


def test_a_held_part_resets_the_count_of_empty_pinches():
    ctx, gripper = _lifting(held=True)
    ctx.counters.empty_in_a_row = CFG.cycle.max_empty_pinches - 1
    p = ctx.cycle.current.pinch  # type: ignore[union-attr]
    ctx.cycle.current = SimpleNamespace(  # type: ignore[assignment]
        approach=Pose(p.x_mm, p.y_mm, 150.0, 180.0, 0.0, 0.0), pinch=p, open_width_mm=46.0,
        surface_z_mm=p.z_mm - 3.0, to_dict=lambda: {})
    gripper.pinch = lambda **kw: GraspResult.HELD  # type: ignore[method-assign]  # the fake opens empty
    assert actions.pinch(ctx) == "pinched" and ctx.cycle.holding
    assert ctx.counters.empty_in_a_row == 0


# ---- detect and layer -------------------------------------------------------------------------
def test_detect_starts_the_layer_stages_image_work_on_the_cycles_two_captures_first():
    seen: list[str] = []

    class Layers:
        def prepare(self, pair):
            seen.append("prepare")
            self.pair = pair

    class Detector:
        def detect(self, image):
            seen.append("detect")
            return []

    ctx, _, _, _ = _ctx()
    ctx.detector, ctx.layers = Detector(), Layers()
    a, b = _frame(1, 1.0, 1), _frame(2, 2.0, 2)
    ctx.cycle.frames = [a, b]
    assert actions.detect(ctx) == "tray_empty"
    assert seen == ["prepare", "detect"]
    assert ctx.layers.pair.image_a is a.image and ctx.layers.pair.image_b is b.image
    # the layer stage's pair is built anew from the same captures: an estimator matches it by them
    again = actions.stereo_pair(ctx)
    assert again.image_a is a.image and again.displacement_cam_mm == ctx.layers.pair.displacement_cam_mm


def test_detect_works_with_an_estimator_that_has_no_prepare():
    class Detector:
        def detect(self, image):
            return []

    ctx, _, _, _ = _ctx()
    ctx.detector, ctx.layers = Detector(), object()
    ctx.cycle.frames = [_frame(1, 1.0, 1), _frame(2, 2.0, 2)]
    assert actions.detect(ctx) == "tray_empty"
