"""Every path into fault ends in the safe state: on an exception, a missed deadline and an
estop in each state of the cycle; and reset returns the cell to work."""

from __future__ import annotations

import pytest

from daemon.app import run_cell
from daemon.recorder import read_messages
from states import actions
from states.machine import ACTIVE, State

CYCLE_STATES = [s for s in ACTIVE]


class _Audit:
    """Motion commands (what, state) and the fault moment, seen from inside the controller."""

    def __init__(self) -> None:
        self.motions: list[tuple[str, str, int]] = []
        self.fault_visit: int | None = None
        self.controller = None

    def hook(self, controller) -> None:
        self.controller = controller

        def on_motion(what, pose):
            self.motions.append((what, controller.state.value, controller.visit))

        def on_transition(rec):
            if rec["to"] == "fault" and self.fault_visit is None:
                self.fault_visit = rec["visit"]

        controller.ctx.on_motion = on_motion
        controller.on_transition = on_transition


def _inject(monkeypatch, state: State, kind: str) -> None:
    orig = actions.ACTIONS[state]

    def wrapped(ctx):
        if kind == "exception":
            raise RuntimeError(f"injected failure in {state.value}")
        if kind == "deadline":
            ctx.clock.advance(getattr(ctx.config.deadlines_s, state.value) + 1.0)
        if kind == "estop":
            # the operator's estop arrives while this state's action runs
            _inject.controller.post("estop")  # type: ignore[attr-defined]
        return orig(ctx)

    monkeypatch.setitem(actions.ACTIONS, state, wrapped)


@pytest.mark.parametrize("kind", ["exception", "deadline", "estop"])
@pytest.mark.parametrize("state", CYCLE_STATES, ids=lambda s: s.value)
def test_fault_in_every_state_ends_safe(tmp_path, monkeypatch, small_tray, state, kind):
    audit = _Audit()

    def hook(controller):
        audit.hook(controller)
        _inject.controller = controller  # type: ignore[attr-defined]

    _inject(monkeypatch, state, kind)
    res = run_cell(small_tray, seed=11, log_dir=tmp_path, controller_hook=hook)
    assert res.final_state is State.FAULT
    fault = next(r for r in res.transitions if r["to"] == "fault")
    assert fault["from"] == state.value
    expected_event = {"exception": "fail", "deadline": "timeout", "estop": "estop"}[kind]
    assert fault["event"] == expected_event
    if kind == "exception":
        assert "injected failure" in fault["cause"]
    # no motion commanded after the fault
    assert all(v < audit.fault_visit for _, _, v in audit.motions)
    # the log reads back, holds the cause, and the robot was told to stop after the fault
    msgs = read_messages(res.log_path)
    logged = [m for t, _, m in msgs if t == "/monopick/transitions" and m["to"] == "fault"]
    assert logged and logged[0]["cause"] == fault["cause"]
    calls = [m for t, _, m in msgs if t == "/monopick/calls" and m["device"] == "robot"]
    assert any(c["call"] == "stop" for c in calls)
    assert any(t == "/monopick/log" and m.get("event") == "transition" and m.get("to") == "fault"
               for t, _, m in msgs)
    # a held part is never dropped by the safe state
    assert res.summary["drops"] == 0


def test_reset_returns_the_cell_to_work(tmp_path, monkeypatch, small_tray):
    fired = {"n": 0}
    orig = actions.ACTIONS[State.LIFT]

    def flaky_lift(ctx):
        if fired["n"] == 0:
            fired["n"] += 1
            raise RuntimeError("injected: lift failed once")
        return orig(ctx)

    monkeypatch.setitem(actions.ACTIONS, State.LIFT, flaky_lift)
    seen: list[str] = []

    def hook(controller):
        def on_transition(rec):
            seen.append(f"{rec['from']}>{rec['to']}")
            if rec["to"] == "fault":
                assert seen.count("lift>fault") + seen.count("home>fault") <= 1, "reset did not recover"
                controller.post("reset")
            elif rec["to"] == "idle" and rec["event"] == "reset":
                controller.post("start")
            elif rec["to"] == "idle":
                controller.shutdown()

        controller.on_transition = on_transition

    res = run_cell(small_tray, seed=11, log_dir=tmp_path, controller_hook=hook, until_rest=False)
    assert "pinch>fault" not in seen and "lift>fault" in seen and "fault>idle" in seen
    assert res.final_state is State.IDLE
    s = res.summary
    assert s["faults"] == 1
    # the part held when the fault came stayed gripped; after reset it was placed, like the rest
    assert s["targets_picked"] == s["targets_present"] and s["drops"] == 0


def test_the_perception_helper_killed_mid_run_costs_nothing_but_time(tmp_path, small_tray):
    """The layer stage's helper process dies between Detect and Layer: that cycle's work runs in
    the daemon, the run goes on without a fault, and the log says what happened."""
    import os
    import signal

    from perception.helper import helper

    assert small_tray.perception.layers.kind == "fused"
    killed: list[int] = []

    def hook(controller):
        def on_transition(rec):
            if rec["to"] == "layer" and not killed and helper().wait_ready(60.0):
                killed.append(helper().pid)
                os.kill(killed[0], signal.SIGKILL)

        controller.on_transition = on_transition

    res = run_cell(small_tray, seed=11, log_dir=tmp_path, controller_hook=hook)
    assert killed and res.final_state is State.IDLE
    s = res.summary
    assert s["faults"] == 0 and s["drops"] == 0 and s["targets_picked"] == s["targets_present"] > 0
    msgs = read_messages(res.log_path)
    failed = [m for t, _, m in msgs if t == "/monopick/log" and m.get("event") == "perception_helper_failed"]
    assert failed and failed[0]["pid"] == killed[0], [m.get("event") for t, _, m in msgs if t == "/monopick/log"]
