"""The controller loop: one thread owns the machine; every event goes through one queue.

Events are state outcomes (returned by the actions in states/actions.py) and external commands
(start, stop, pause, resume, reset, estop). They are applied in queue order, and that order is
what the log records. An outcome carries the visit number of the state that produced it, so an
outcome that arrives after an external event moved the machine on is dropped as stale.

stop and estop also set the cancel event, which the drivers' wait loops watch, so a motion in
progress is stopped within the robot's communication cycle rather than at its end.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import structlog

from drivers.errors import Cancelled, DeviceError, DeviceTimeout
from states.actions import ACTIONS
from states.context import CellContext
from states.machine import EXTERNAL_EVENTS, GATE_EVENTS, State, build_machine

log = structlog.get_logger("monopick.controller")

#: Cycle times the counters keep (the latest; ~2 days of a 15 s cycle): the run summary's mean
#: is over these. The log has every cycle; a service must not grow a list for weeks.
CYCLE_TIMES_KEPT = 10_000
#: Transitions ``Controller.transitions`` keeps (~11 a cycle, ~0.25 KB each): ~90 cycles, so
#: the history is full within a soak's warm-up instead of growing for its first 900 cycles.
TRANSITIONS_KEPT = 1_000


@dataclass(frozen=True)
class Event:
    """One entry of the controller queue."""

    name: str
    source: str  # "outcome" | "external"
    visit: int | None = None  # for outcomes: the state visit that produced it
    data: dict[str, Any] = field(default_factory=dict)


class _Model:
    """The machine's model: the state lives here; condition names resolve on the cell context."""

    def __init__(self, ctx: CellContext) -> None:
        self._ctx = ctx
        self.state: State = State.IDLE

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctx, name)


class Controller:
    """Applies events in order, runs each state's action, records every transition."""

    def __init__(self, ctx: CellContext, *, deadlines: Any) -> None:
        self.ctx = ctx
        self.deadlines = deadlines
        self.model = _Model(ctx)
        self.machine = build_machine(self.model)
        self._q: queue.Queue[Event] = queue.Queue()
        self.visit = 0
        self.paused = False
        self._pending_action = False
        # the recent transitions (bounded: a service runs for weeks; the log holds them all)
        self.transitions: deque[dict[str, Any]] = deque(maxlen=TRANSITIONS_KEPT)
        self.started = False
        self._shutdown = threading.Event()
        self.last_state_change_s = time.monotonic()
        self.heartbeat: Any = None  # called once per loop turn (the systemd watchdog)
        self.on_transition: Any = None  # called with each transition record (status, tests)
        self._finishing = False
        self._urgent: Event | None = None
        self._recorder_failed = False
        self.applied = 0  # events taken from the queue and applied (replay re-injects commands by it)
        # replay: external commands to apply as event number N (1-based), instead of the queue's next
        self.scripted_commands: dict[int, Event] = {}

    @property
    def state(self) -> State:
        """The current state."""
        return State(self.model.state)

    # ------------------------------------------------------------------ external side
    def post(self, name: str, **data: Any) -> None:
        """Queue an external event (thread-safe). stop/estop also cancel the motion under way."""
        if name not in EXTERNAL_EVENTS:
            raise ValueError(f"unknown external event {name!r}; allowed: {', '.join(EXTERNAL_EVENTS)}")
        self._q.put(Event(name, "external", None, data))
        if name in ("stop", "estop"):
            self.ctx.cancel.set()

    def finish_then_stop(self) -> None:
        """Graceful stop (first SIGTERM): a part in the gripper is placed first, then ``stop``.

        Before a part is held (home .. plan, or an empty pinch) nothing is lost by stopping now,
        so the stop is immediate; from pinch to place the cycle runs on to its end.
        """
        self._finishing = True  # seen before the next action starts, even with events queued
        self._q.put(Event("_finish", "internal"))

    def shutdown(self) -> None:
        """Ask the loop to return once it is in a resting state."""
        self._shutdown.set()
        self._q.put(Event("_wake", "internal"))

    # ------------------------------------------------------------------ the loop
    def run(self, *, until_rest: bool = True, idle_timeout_s: float = 0.5) -> State:
        """Run until a resting state (idle after a start, fault, stopped) with nothing queued.

        With ``until_rest=False`` run until ``shutdown()`` (the service).
        """
        while True:
            if self.heartbeat is not None:
                self.heartbeat()
            self._check_recorder()
            if self._pending_action and not self.paused and self._finishing:
                self._maybe_finish()  # may cancel the pending action and schedule the stop
            if self._pending_action and not self.paused:
                self._pending_action = False
                self._run_action()
            ev = self.scripted_commands.pop(self.applied + 1, None)
            if ev is None and self._urgent is not None:
                ev, self._urgent = self._urgent, None
            if ev is None:
                try:
                    ev = self._q.get(timeout=idle_timeout_s) if self._q.empty() else self._q.get_nowait()
                except queue.Empty:
                    ev = None
            if ev is not None:
                self._apply(ev)
            due = (self.applied + 1) in self.scripted_commands or self._urgent is not None
            if self._q.empty() and not due and not (self._pending_action and not self.paused):
                resting = self.state in (State.FAULT, State.STOPPED) or (
                    self.state is State.IDLE and self.started)
                if until_rest and resting:
                    return self.state
                if self._shutdown.is_set() and (resting or self.state is State.IDLE):
                    return self.state

    def _check_recorder(self) -> None:
        """A log that can no longer be written (disk full, folder gone) stops the cell safely:
        the black box is part of the safety case. Checked once per loop turn. The failure stays
        for the run: ``start`` is refused from then on, even after a reset."""
        err = getattr(self.ctx.recorder, "error", None)
        if err is None or self._recorder_failed:
            return
        self._recorder_failed = True
        log.error("recorder_failed", error=repr(err))
        if self.state is not State.FAULT:
            self._pending_action = False
            self._urgent = Event("fail", "outcome", self.visit, {"cause": f"log writer failed: {err}"})

    def _apply(self, ev: Event) -> None:
        if ev.source == "internal":
            if ev.name == "_finish":
                self._finishing = True
                self._maybe_finish()
            return
        self.applied += 1
        rec = {"event": ev.name, "source": ev.source, "state": self.state.value, "applied": self.applied,
               "visit": self.visit, "t_clock_s": round(self.ctx.clock.now(), 6), "cycle": self.ctx.cycle.cycle}
        if ev.source == "external":
            self.ctx.recorder.message("/monopick/commands", {**rec, "data": ev.data})
            log.info("command", **{k: v for k, v in rec.items() if k != "event"}, command=ev.name)

        if ev.name in GATE_EVENTS:
            self.paused = ev.name == "pause"
            return
        if ev.source == "outcome" and ev.visit != self.visit:
            log.info("stale_outcome", trigger=ev.name, visit=ev.visit, current=self.visit)
            self.ctx.recorder.message("/monopick/stale", rec)
            return
        if ev.name not in self.machine.get_triggers(self.state.value):
            log.warning("event_ignored", trigger=ev.name, state=self.state.value)
            self.ctx.recorder.message("/monopick/ignored", rec)
            return
        if ev.name == "start" and self.ctx.needs_recovery:
            # the recovery after a reset failed (its fail outcome is queued behind this start):
            # starting would drive devices that were not re-armed, and the failure would be lost
            log.warning("start_refused", state=self.state.value,
                        reason="the recovery after reset did not complete; reset again")
            self.ctx.recorder.message("/monopick/ignored", {**rec, "reason": "recovery incomplete"})
            return
        if ev.name == "start" and self._recorder_failed:
            # the black box failed in this run (disk full, folder gone): a reset must not let the
            # cell work on unrecorded; a new run (restart, or a reload) opens a new log file
            log.warning("start_refused", state=self.state.value,
                        reason="the log writer failed in this run; restart or reload the daemon")
            return
        src = self.state
        if ev.name in ("fail", "timeout", "estop"):
            self.ctx.fault_cause = str(ev.data.get("cause", ev.name))
        try:
            ok = self.model.trigger(ev.name)
        except Exception as e:  # noqa: BLE001 - a condition raised: that is a fault too
            log.error("transition_error", trigger=ev.name, error=repr(e))
            self.ctx.fault_cause = f"transition error on {ev.name}: {e!r}"
            self.model.state = State.FAULT
            ok = True
        if not ok:
            self.ctx.fault_cause = f"no destination for {ev.name} in {src.value}"
            self.model.state = State.FAULT
        self._entered(src, ev)

    def _entered(self, src: State, ev: Event) -> None:
        dst = self.state
        self.visit += 1
        self.last_state_change_s = time.monotonic()
        if ev.name == "start":
            self.started = True
        if dst in (State.FAULT, State.STOPPED):
            # the safe state's own commands (robot stop) must not be cancelled
            self.ctx.cancel.clear()
        if dst is State.FAULT:
            self.ctx.counters.faults += 1
        self._bound_counters()
        rec = {"from": src.value, "to": dst.value, "event": ev.name, "source": ev.source,
               "cycle": self.ctx.cycle.cycle, "visit": self.visit,
               "t_clock_s": round(self.ctx.clock.now(), 6), "t_unix_s": round(time.time(), 6)}
        if dst is State.FAULT:
            rec["cause"] = self.ctx.fault_cause
        self.transitions.append(rec)
        self.ctx.recorder.message("/monopick/transitions", rec)
        fields = {("trigger" if k == "event" else k): v for k, v in rec.items() if k != "t_unix_s"}
        (log.error if dst is State.FAULT else log.info)("transition", **fields)
        self._pending_action = dst in ACTIONS
        if self.on_transition is not None:
            self.on_transition(rec)
        if self._finishing:
            self._maybe_finish()

    def _bound_counters(self) -> None:
        """Keep only the latest ``CYCLE_TIMES_KEPT`` cycle times (the actions append one per
        placed part; the counters live in states/context.py, which must not know the service)."""
        times = self.ctx.counters.cycle_times_s
        if len(times) > CYCLE_TIMES_KEPT:
            del times[:len(times) - CYCLE_TIMES_KEPT]

    def _maybe_finish(self) -> None:
        """While finishing: stop as soon as no part is in the gripper."""
        st = self.state
        if st in (State.PINCH, State.PLACE) or (st is State.LIFT and self.ctx.cycle.holding):
            return  # a part is (or is about to be) in the gripper: let the cycle place it
        if st in (State.FAULT, State.STOPPED):
            self._finishing = False
            return
        self._finishing = False
        self._pending_action = False  # do not start another motion
        # applied before anything already queued (an outcome would start the next motion)
        self._urgent = Event("stop", "external", None, {"why": "finish_then_stop"})

    def _run_action(self) -> None:
        state, visit = self.state, self.visit
        fn = ACTIONS.get(state)
        if fn is None:
            return
        budget = getattr(self.deadlines, state.value, 60.0)
        self.ctx.deadline_s = self.ctx.clock.now() + budget
        outcome: str | None
        data: dict[str, Any] = {}
        try:
            outcome = fn(self.ctx)
        except Cancelled as e:
            outcome, data = "fail", {"cause": f"cancelled: {e}"}
        except DeviceTimeout as e:
            outcome, data = "timeout", {"cause": f"{state.value}: {e}"}
        except DeviceError as e:
            outcome, data = "fail", {"cause": f"{state.value}: {e}"}
        except Exception as e:  # noqa: BLE001 - every exception ends in the safe state
            outcome, data = "fail", {"cause": f"{state.value}: {type(e).__name__}: {e}"}
            log.error("action_exception", state=state.value, error=repr(e),
                      traceback=traceback.format_exc(limit=8))
        if outcome is not None and outcome not in ("fail", "timeout") and self.ctx.clock.now() > self.ctx.deadline_s:
            outcome, data = "timeout", {"cause": f"{state.value}: missed its {budget:.1f} s deadline"}
        if state in (State.FAULT, State.STOPPED) and outcome in ("fail", "timeout"):
            # the safe state cannot fault further: record and stay
            log.error("safe_state_error", state=state.value, cause=data.get("cause"))
            self.ctx.recorder.message("/monopick/errors", {"state": state.value, **data})
            return
        if outcome is not None:
            self._q.put(Event(outcome, "outcome", visit, data))
