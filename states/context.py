"""What a state action receives: the cell context (devices, perception, config, recorder, clock)
and the current cycle's data. The machine's condition predicates live here too."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivers.clock import Clock
from drivers.interfaces import Camera, Frame, Gripper, Robot
from perception.geometry import CameraModel, Pose
from perception.planning import PinchPlan
from perception.types import Detection, Target


class Recorder(Protocol):
    """What the states log through (daemon.recorder.Recorder implements it)."""

    def image(self, topic: str, frame: Frame, *, cycle: int) -> None: ...

    def message(self, topic: str, payload: dict[str, Any], *, stamp_s: float | None = None) -> None: ...


class NullRecorder:
    """Records nothing (tests of single actions)."""

    def image(self, topic: str, frame: Frame, *, cycle: int) -> None:
        return None

    def message(self, topic: str, payload: dict[str, Any], *, stamp_s: float | None = None) -> None:
        return None


@dataclass
class CycleData:
    """Everything one cycle gathered; reset at every Home."""

    cycle: int = 0
    frames: list[Frame] = field(default_factory=list)
    detections: list[Detection] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    plans: list[PinchPlan] = field(default_factory=list)
    current: PinchPlan | None = None
    holding: bool = False
    started_s: float = 0.0


@dataclass
class Counters:
    """What the controller itself counts (the sim's ground truth is counted by the sim)."""

    cycles: int = 0
    picks_attempted: int = 0
    picks_held: int = 0
    picks_empty: int = 0
    empty_in_a_row: int = 0  # consecutive pinches that closed on nothing (see lift)
    placed: int = 0
    recaptures: int = 0
    ambiguous_skipped: int = 0
    faults: int = 0
    cycle_times_s: list[float] = field(default_factory=list)


@dataclass
class Calib:
    """The controller's calibration: camera model, hand-eye, layer depths at the capture pose."""

    camera: CameraModel
    t_tool_cam: Any  # 4x4 ndarray
    layer_depths_mm: tuple[float, ...]


@dataclass
class CellContext:
    """The cell as the states see it. One instance per daemon run."""

    config: Any  # daemon.config.Config (kept untyped: states must not import daemon)
    robot: Robot
    gripper: Gripper
    camera: Camera
    detector: Any  # perception Detector plug-in
    layers: Any  # perception LayerEstimator plug-in
    calib: Calib
    clock: Clock
    cancel: threading.Event
    recorder: Recorder = field(default_factory=NullRecorder)
    log: Any = None
    cycle: CycleData = field(default_factory=CycleData)
    counters: Counters = field(default_factory=Counters)
    deadline_s: float = float("inf")
    max_cycles: int = 0
    recaptures_in_a_row: int = 0
    last_motion_done_s: float = 0.0
    fault_cause: str = ""
    needs_recovery: bool = False
    needs_place_after_reset: bool = False  # a part was still gripped when the operator reset
    # the gripper needs re-activation, which moves its fingers: done over the box (home after reset)
    activate_gripper_at_box: bool = False
    last_frame: Frame | None = None  # the last accepted capture (a frozen camera repeats it)
    on_motion: Callable[[str, Pose], None] | None = None  # hook for tests (motion command audit)

    # ------------------------------------------------------------- time budget
    def remaining_s(self, cap_s: float | None = None) -> float:
        """Seconds left before this state's deadline (at least a small positive bound)."""
        left = self.deadline_s - self.clock.now()
        if cap_s is not None:
            left = min(left, cap_s)
        return max(left, 0.001)

    # ------------------------------------------------------------- predicates (table conditions)
    def needs_second_view(self) -> bool:
        """Capture -> Shift after the first image, -> Detect after the second."""
        return len(self.cycle.frames) < 2

    def may_recapture(self) -> bool:
        """Another look is allowed (ambiguous or unpickable targets, blurred images)."""
        return self.recaptures_in_a_row < self.config.cycle.max_recaptures

    def holding_part(self) -> bool:
        """The gripper holds the part after Lift."""
        return self.cycle.holding

    def cycle_limit_reached(self) -> bool:
        """``--max-cycles`` reached."""
        return self.max_cycles > 0 and self.counters.cycles >= self.max_cycles

    def reuse_plan(self) -> bool:
        """Static scene: go on with the next planned target without re-capturing."""
        return (not self.config.cycle.recapture_after_place) and bool(self.cycle.plans)
