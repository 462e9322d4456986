"""The fault harness: run the daemon on the simulated cell, inject one fault when the controller
enters a chosen state, and collect what the checks need (transitions, motion audit, structlog
events, the MCAP log, the cell's counters), then clear the fault, ``reset`` and prove the cell
works again (one more part placed), and stop.

A :class:`Scenario` names the fault, the state it is armed in, the driver stack (``sim``: the
in-process devices; ``sim-serial``: the real MELFA/Robotiq drivers on the emulators, through a
:class:`drivers.faults.FaultyPort`), what arms it, what clears it, and the expected outcome:
``fault`` (the safe state), or ``idle`` / ``tolerated`` (no fault: the cell gives up safely or
rides it out).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

import daemon.app as app
from daemon import logs
from daemon.config import parse_config
from daemon.recorder import read_messages
from drivers.faults import FaultyCamera, FaultyDetector, FaultyLayers, PortRegistry, faulty_ports
from tests.integration.conftest import ROOT

SMALL_TRAY = {"world": {"min_objects": 5, "max_objects": 6, "target_fraction": 0.7,
                        "attempts_per_object": 300}}
SIM_DEVICES = {"robot": {"driver": "sim"}, "gripper": {"driver": "sim"}, "camera": {"driver": "sim"}}


@dataclass
class Inject:
    """What an arm/clear function can reach."""

    controller: Any
    devices: Any
    ports: PortRegistry
    camera: FaultyCamera
    detector: FaultyDetector
    layers: FaultyLayers
    notes: list[dict[str, Any]]

    def note(self, kind: str, **detail: Any) -> None:
        """Record that a fault fired (for injectors that have no ``fired`` list of their own)."""
        self.notes.append({"kind": kind, **detail})

    @property
    def cell(self) -> Any:
        return self.devices.sim_cell

    def emulator(self, which: str) -> Any:
        """The MELFA ("robot") or Robotiq ("gripper") emulator of a sim-serial cell."""
        links = self.devices.extras[0]
        return links.robot_emulator if which == "robot" else links.gripper_emulator


@dataclass(frozen=True)
class Scenario:
    """One (fault, state) pair and its expected outcome."""

    fault: str
    state: str
    arm: Callable[[Inject], Any]
    expect: str = "fault"  # "fault" | "idle" | "tolerated"
    driver: str = "sim"
    clear: Callable[[Inject], Any] | None = None
    cause: str = ""  # a word the fault cause must contain (structlog and MCAP)
    drops: int = 0  # parts the fault itself drops (a slip); the safe state must add none
    event: str | None = None  # the outcome event expected into the resting state (idle cases)
    fault_state: str | None = None  # where the fault surfaces, when not in ``state`` itself
    held: bool = False  # a part must be in the fingers when the cell comes to rest (and end in the box)

    @property
    def id(self) -> str:
        return f"{self.fault}@{self.state}[{self.driver}]"


@dataclass
class Outcome:
    """What one scenario run produced."""

    scenario: Scenario
    result: Any
    transitions: list[dict[str, Any]]
    motions: list[tuple[str, str, int]]  # (what, state, visit)
    armed_visit: int | None
    rest_visit: int | None  # the first resting state after arming
    rest_state: str | None
    reset_visit: int | None
    placed_after_reset: bool
    events: list[dict[str, Any]]  # structlog events
    messages: list[tuple[str, str, dict[str, Any]]]
    fired: list[dict[str, Any]]
    thread_errors: list[str]
    error_logs: list[str]
    cell_stats: dict[str, int]
    held_at_rest: int | None = None  # the sim object in the fingers when the cell came to rest
    placed_ids: tuple[int, ...] = ()  # the sim objects in the box at the end


def config_for(sc: Scenario, **overrides: Any) -> Any:
    """The scenario's config: config/sim.yaml (the sim-serial cell) with a small tray; the
    in-process sim devices for ``driver="sim"``."""
    data = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    data["sim"] = {**(data.get("sim") or {}), **SMALL_TRAY}
    if sc.driver == "sim":
        data.update(SIM_DEVICES)
    else:
        for name in ("robot", "gripper"):
            assert data[name]["driver"] == "sim-serial", "config/sim.yaml no longer runs the serial drivers"
    data.update(overrides)
    return parse_config(data)


def run_scenario(sc: Scenario, log_dir: Path, *, seed: int = 11, recover: bool = True) -> Outcome:
    """Run the daemon with ``sc`` injected; see the module docstring."""
    st: dict[str, Any] = {"armed": None, "rest": None, "rest_state": None, "reset": None,
                          "placed_after": False, "devices": None, "inj": None, "held": None}
    motions: list[tuple[str, str, int]] = []
    events: list[dict[str, Any]] = []
    thread_errors: list[str] = []
    error_logs: list[str] = []
    build = app.build_devices
    cam_box: dict[str, FaultyCamera] = {}

    def capture_devices(*a: Any, **kw: Any) -> Any:
        devices = build(*a, **kw)
        devices.camera = cam_box.setdefault("cam", FaultyCamera(devices.camera))
        st["devices"] = devices
        return devices

    def hook(controller: Any) -> None:
        ctx = controller.ctx
        det, lay = FaultyDetector(ctx.detector), FaultyLayers(ctx.layers)
        ctx.detector, ctx.layers = det, lay
        st["inj"] = Inject(controller, st["devices"], ports, cam_box["cam"], det, lay, [])

        def on_motion(what: str, pose: Any) -> None:
            motions.append((what, controller.state.value, controller.visit))

        def on_transition(rec: dict[str, Any]) -> None:
            inj = st["inj"]
            if st["armed"] is None and rec["to"] == sc.state and rec["cycle"] >= 1:
                st["armed"] = rec["visit"]
                sc.arm(inj)
                return
            if st["armed"] is None:
                return
            resting = rec["to"] in ("fault", "idle", "stopped")
            if st["rest"] is None and (resting or (sc.expect == "tolerated" and rec["event"] == "placed")):
                st["rest"], st["rest_state"] = rec["visit"], rec["to"]
                st["held"] = inj.cell.held_id
                if not recover:
                    controller.post("stop", why="harness: no recovery")
                    controller.shutdown()
                    return
                _disarm(inj)
                if sc.clear is not None:
                    sc.clear(inj)
                if rec["to"] == "fault":
                    controller.post("reset", why="harness: fault cleared")
                elif rec["to"] == "idle":
                    controller.post("start", why="harness: again")
                return
            if st["rest"] is not None and rec["event"] == "reset" and st["reset"] is None:
                st["reset"] = rec["visit"]
                controller.post("start", why="harness: after reset")
            elif st["rest"] is not None and rec["event"] == "placed" and rec["visit"] > st["rest"]:
                st["placed_after"] = True
                controller.post("stop", why="harness: done")
                controller.shutdown()
            elif st["rest"] is not None and rec["to"] in ("fault", "idle") and rec["visit"] > (st["reset"] or st["rest"]):
                controller.post("stop", why="harness: recovery ended")  # proves nothing more
                controller.shutdown()

        ctx.on_motion = on_motion
        controller.on_transition = on_transition

    class _ErrorLogs(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.exc_info or "serve loop failed" in record.getMessage():
                error_logs.append(f"{record.name}: {record.getMessage()}")

    handler = _ErrorLogs(level=logging.ERROR)
    old_hook = threading.excepthook

    def excepthook(args: Any) -> None:
        thread_errors.append(f"{args.thread.name if args.thread else '?'}: {args.exc_type.__name__}: {args.exc_value}")

    cfg = config_for(sc)
    logging.getLogger().addHandler(handler)
    threading.excepthook = excepthook
    app.build_devices = capture_devices
    try:
        with faulty_ports() as ports:
            logs.add_sink(events.append)
            res = app.run_cell(cfg, seed=seed, log_dir=log_dir, controller_hook=hook, until_rest=False)
    finally:
        app.build_devices = build
        threading.excepthook = old_hook
        logging.getLogger().removeHandler(handler)
        logs.clear_sinks()
    inj = st["inj"]
    fired = inj.notes + ports.fired() + inj.camera.fired + inj.detector.fired + inj.layers.fired
    msgs = read_messages(res.log_path)
    cell = st["devices"].sim_cell
    return Outcome(sc, res, res.transitions, motions, st["armed"], st["rest"], st["rest_state"], st["reset"],
                   st["placed_after"], events, msgs, fired, thread_errors, error_logs, cell.stats.as_dict(),
                   st["held"], tuple(o.id for o in cell.placed_objects))


def _disarm(inj: Inject) -> None:
    for x in (inj.camera, inj.detector, inj.layers, *inj.ports.ports.values()):
        with contextlib.suppress(Exception):
            x.disarm()


# ---- the checks ------------------------------------------------------------------------------------
def _calls(o: Outcome, device: str) -> list[dict[str, Any]]:
    return [m for t, _, m in o.messages if t == "/monopick/calls" and m["device"] == device]


def check(o: Outcome) -> None:
    """Every assertion of the issue for one (fault, state) pair; raises AssertionError."""
    sc = o.scenario
    ctx_msg = f"{sc.id}: transitions {[(r['from'], r['to'], r['event']) for r in o.transitions]}"
    assert o.armed_visit is not None, f"{sc.id}: the state was never entered"
    assert not o.thread_errors, f"{sc.id}: a thread died: {o.thread_errors}"
    assert not o.error_logs, f"{sc.id}: unhandled errors logged: {o.error_logs}"
    if sc.expect == "fault":
        assert o.rest_state == "fault", f"expected fault; {ctx_msg}"
        fault = next(r for r in o.transitions if r["to"] == "fault" and r["visit"] == o.rest_visit)
        assert fault["from"] == (sc.fault_state or sc.state), f"fault came from {fault['from']}; {ctx_msg}"
        assert o.fired, f"{sc.id}: the fault was armed but never fired"
        cause = fault["cause"]
        assert sc.cause.lower() in cause.lower(), f"cause {cause!r} does not name {sc.cause!r}"
        # no motion commanded after the fault, until the operator's reset
        end = o.reset_visit if o.reset_visit is not None else 10**9
        late = [m for m in o.motions if o.rest_visit <= m[2] < end]
        assert not late, f"{sc.id}: motion after the fault: {late}"
        # the safe state told the robot to stop, after the fault
        t_fault = fault["t_clock_s"]
        stops = [c for c in _calls(o, "robot") if c["call"] == "stop" and c["t0_s"] >= t_fault]
        assert stops, f"{sc.id}: no robot stop after the fault"
        # the gripper was left alone: no open (drop) and no close (on nothing) in the safe state
        t_reset = next((r["t_clock_s"] for r in o.transitions if r["visit"] == o.reset_visit), 1e18)
        grip = [c["call"] for c in _calls(o, "gripper")
                if c["call"] in ("open", "pinch") and t_fault <= c["t0_s"] < t_reset and c["n"] > _last_n(o, t_fault)]
        assert not grip, f"{sc.id}: the gripper moved in the safe state: {grip}"
        # the cause: in structlog and in the MCAP log
        assert any(e.get("event") == "transition" and e.get("to") == "fault" and e.get("cause") == cause
                   for e in o.events), f"{sc.id}: the fault is not in structlog"
        logged = [m for t, _, m in o.messages if t == "/monopick/transitions" and m["to"] == "fault"]
        assert any(m["cause"] == cause for m in logged), f"{sc.id}: the cause is not in the MCAP log"
        assert o.reset_visit is not None, f"{sc.id}: reset did not reach idle; {ctx_msg}"
    elif sc.expect == "idle":
        assert o.rest_state == "idle", f"expected idle; {ctx_msg}"
        rest = next(r for r in o.transitions if r["visit"] == o.rest_visit)
        if sc.event:
            assert rest["event"] == sc.event, f"rested on {rest['event']}; {ctx_msg}"
        picks = [m for m in o.motions if m[0] == "descend" and o.armed_visit <= m[2] <= o.rest_visit]
        assert not picks, f"{sc.id}: picked on a spoiled view: {picks}"
        assert any(e.get("event") == "transition" and e.get("visit") == o.rest_visit for e in o.events)
    else:  # tolerated: the cycle went on and placed its part
        assert o.rest_state is None or o.rest_state not in ("fault",), f"expected no fault; {ctx_msg}"
        assert all(r["to"] != "fault" for r in o.transitions), ctx_msg
    # a part in the fingers when the cell came to rest ends in the box after the recovery (a
    # re-activation elsewhere would have opened the fingers over the table: counted as a drop)
    assert not sc.held or o.held_at_rest is not None, f"{sc.id}: no part was held at the fault; {ctx_msg}"
    if o.held_at_rest is not None:
        assert o.held_at_rest in o.placed_ids, f"{sc.id}: part {o.held_at_rest}, held at the fault, is not in the box"
    # nothing was dropped by the safe state, nothing hit
    assert o.cell_stats["drops"] == sc.drops, f"{sc.id}: drops {o.cell_stats['drops']} != {sc.drops}"
    assert o.cell_stats["collisions"] == 0, f"{sc.id}: collisions {o.cell_stats['collisions']}"
    # the log reads back to its end; the cell works again after the reset
    assert o.messages and o.messages[-1][0] == "/monopick/summary", f"{sc.id}: the log does not end in its summary"
    assert o.placed_after_reset, f"{sc.id}: no part placed after recovery; {ctx_msg}"


def _last_n(o: Outcome, t_fault: float) -> int:
    """The gripper call number in flight at the fault (an open/pinch under way then is the fault's own)."""
    before = [c["n"] for c in _calls(o, "gripper") if c["t0_s"] < t_fault]
    return max(before) if before else 0


__all__ = ["Inject", "Outcome", "Scenario", "check", "config_for", "run_scenario"]
