"""The fault matrix: every (fault, state) pair the harness runs, with its expected outcome.

``DEFAULT`` is the representative subset of the default suite; ``ALL`` is `make faults`.
"""

from __future__ import annotations

import threading
import time

from drivers.faults import LinkFault
from drivers.sim.melfa_emulator import ERR_COLLISION
from tests.faults.harness import Inject, Scenario

ROBOT_STATES = ["home", "capture", "shift", "pinch", "lift", "place"]  # states that talk to the arm
GRIPPER_STATES = ["pinch", "lift", "place"]  # states that talk to the gripper
LINK_KINDS = ["drop", "delay", "corrupt", "truncate", "cut"]
# gripper fault classes (Robotiq 3F manual): the driver refuses to go on at a major fault
# (0x0D and up, automatic release done included); the informational ones (action delayed,
# comms chip, interference and release warnings) are ridden out. 0x07 (activation bit not set)
# is left out: the emulator's inject_fault(0x07) keeps gACT = 1, a state the device never
# reports, and activate() then (rightly) sees nothing to do.
GRIPPER_FAULTS = {0x05: "tolerated", 0x06: "tolerated", 0x09: "tolerated",
                  0x0A: "tolerated", 0x0B: "tolerated", 0x0D: "fault", 0x0E: "fault", 0x0F: "fault"}


def _link(device: str, kind: str, match: bytes | None = None, count: int = 3):
    def arm(inj: Inject) -> None:
        inj.ports[device].arm(LinkFault(kind, match=match, count=count, delay_s=1.5, down_s=0.4))  # type: ignore[arg-type]

    return arm


def _link_back(device: str):
    def clear(inj: Inject) -> None:
        port = inj.ports[device]
        while port.link_down:  # the adapter is re-plugged: wait for it (wall time)
            time.sleep(0.05)

    return clear


def link_scenarios() -> list[Scenario]:
    """The serial link, robot and gripper, each fault kind in each state that uses the link."""
    out = []
    for kind in LINK_KINDS:
        for state in ROBOT_STATES:
            # a cut lands mid-motion where the state moves (capture only reads the pose)
            match = b"EXEC2=" if kind == "cut" and state != "capture" else None
            out.append(Scenario(f"robot-link-{kind}", state, _link("robot", kind, match), driver="sim-serial",
                                cause="robot", clear=_link_back("robot")))
        for state in GRIPPER_STATES:
            out.append(Scenario(f"gripper-link-{kind}", state, _link("gripper", kind), driver="sim-serial",
                                cause="gripper", clear=_link_back("gripper")))
    return out


def _emu(which: str, method: str, *args: object):
    def arm(inj: Inject) -> None:
        inj.note(f"{which} {method}{args}")
        getattr(inj.emulator(which), method)(*args)

    return arm


def _servo_off(inj: Inject) -> None:
    inj.note("servo off")
    inj.emulator("robot").servo_on = False  # the door switch opened: servo power is cut


def _after_next_move(inj: Inject, fn) -> None:
    """Run ``fn`` once the cell's next motion (the Lift) has ended: the part slips out up there,
    where it falls clear of the fingers (at pinch height it would fall between them)."""
    cell = inj.cell
    orig = cell.move_tool

    def move_tool(*a, **kw):
        out = orig(*a, **kw)
        del cell.move_tool  # once
        inj.note("part lost", pose=out.pose.as_list())
        fn()
        return out

    cell.move_tool = move_tool


def _part_lost_sim(inj: Inject) -> None:
    _after_next_move(inj, inj.cell.drop_held)


def _part_lost_serial(inj: Inject) -> None:
    # the emulator calls move_tool under its own lock; lose_object takes it too: a moment later
    emu = inj.emulator("gripper")
    _after_next_move(inj, lambda: threading.Thread(target=emu.lose_object, daemon=True).start())


def device_scenarios() -> list[Scenario]:
    """MELFA alarms, error replies, busy, the emergency stop; gripper faults; the part lost."""
    out = []
    for state in ["home", "shift", "pinch", "lift", "place"]:
        out += [
            Scenario("melfa-alarm", state, _emu("robot", "inject_error", ERR_COLLISION, 2), driver="sim-serial",
                     cause="robot"),
            Scenario("melfa-servo-off", state, _servo_off, driver="sim-serial", cause="robot"),
            Scenario("melfa-estop", state, _emu("robot", "set_estop", True), driver="sim-serial", cause="robot",
                     clear=lambda inj: inj.emulator("robot").set_estop(False)),
            Scenario("melfa-busy", state, _emu("robot", "busy_next", 8), driver="sim-serial", cause="robot"),
        ]
    out.append(Scenario("melfa-busy-once", "shift", _emu("robot", "busy_next", 1), driver="sim-serial",
                        expect="tolerated"))
    for code, expect in GRIPPER_FAULTS.items():
        for state in GRIPPER_STATES:
            # a major fault in Lift is caught there (status after the motion), with the part in the
            # fingers; the reset re-activates the gripper only over the box, where the part falls
            out.append(Scenario(f"gripper-fault-0x{code:02X}", state, _emu("gripper", "inject_fault", code),
                                driver="sim-serial", expect=expect, cause="gripper",
                                held=expect == "fault" and state == "lift"))
    for state in GRIPPER_STATES:
        out += [
            Scenario("gripper-corrupt", state, _emu("gripper", "corrupt_next", 6), driver="sim-serial",
                     cause="gripper", clear=lambda inj: inj.emulator("gripper").corrupt_next(0)),
            Scenario("gripper-mute", state, _emu("gripper", "mute", True), driver="sim-serial", cause="gripper",
                     clear=lambda inj: inj.emulator("gripper").mute(False)),
        ]
    out.append(Scenario("gripper-corrupt-once", "pinch", _emu("gripper", "corrupt_next", 1), driver="sim-serial",
                        expect="tolerated"))
    out += [
        Scenario("part-lost", "lift", _part_lost_sim, cause="lost", drops=1),
        Scenario("part-lost", "lift", _part_lost_serial, driver="sim-serial", cause="lost", drops=1),
    ]
    return out


def _cam(kind: str):
    def arm(inj: Inject) -> None:
        inj.camera.arm(kind)  # type: ignore[arg-type]

    return arm


def _det(kind: str):
    return lambda inj: inj.detector.arm(kind)


def _lay(kind: str):
    return lambda inj: inj.layers.arm(kind)


def vision_scenarios() -> list[Scenario]:
    """The camera and the perception plug-ins."""
    return [
        Scenario("camera-no-frame", "capture", _cam("no_frame"), cause="camera"),
        # the view after the Shift repeats the one before it: one re-capture, then a camera fault
        Scenario("camera-frozen", "shift", _cam("frozen"), cause="camera: frozen", fault_state="capture"),
        Scenario("camera-stalled", "shift", _cam("stalled"), cause="camera: frozen", fault_state="capture"),
        Scenario("camera-black", "capture", _cam("black"), expect="idle", event="blurred"),
        # heavy blur: the detections are not trusted as pickable; it looks again, then gives up
        Scenario("camera-blur", "capture", _cam("blur"), expect="idle", event="unpickable"),
        Scenario("detector-exception", "detect", _det("exception"), cause="detector"),
        Scenario("detector-zero", "detect", _det("zero"), expect="idle", event="tray_empty"),
        Scenario("layers-exception", "layer", _lay("exception"), cause="layers"),
        Scenario("layers-nan", "layer", _lay("nan"), expect="idle", event="unpickable"),
        Scenario("layers-ambiguous", "layer", _lay("ambiguous"), expect="idle", event="unpickable"),
    ]


# Scenarios that cannot pass yet (none now; camera-frozen was one until frames were checked).
KNOWN_ISSUES: list[Scenario] = []

ALL = link_scenarios() + device_scenarios() + vision_scenarios()
_DEFAULT_IDS = {  # one of each family; the rest is `make faults`
    "robot-link-cut@shift[sim-serial]", "melfa-estop@pinch[sim-serial]",
    "gripper-fault-0x0D@pinch[sim-serial]", "part-lost@lift[sim]", "camera-black@capture[sim]",
    "layers-nan@layer[sim]", "robot-link-drop@home[sim-serial]", "gripper-link-truncate@pinch[sim-serial]",
    "detector-exception@detect[sim]", "melfa-busy@home[sim-serial]",
}
DEFAULT = [s for s in ALL if s.id in _DEFAULT_IDS]
SLOW = [s for s in ALL if s.id not in _DEFAULT_IDS]
