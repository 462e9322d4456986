"""Process, log-dir and config faults (issue 7), on the real ``monopick serve`` process.

- SIGTERM / SIGKILL in every cycle state and in idle: the launcher of process_harness.py sends
  the signal from inside the process at the chosen moment. SIGTERM: exit 0, STOPPING=1, the
  cycle finishes only as far as docs/service.md says, a held part is placed (never released
  elsewhere), the robot ends stopped, the MCAP is complete. SIGKILL: the MCAP left behind
  recovers with `monopick log recover` up to the entry into the state, and a fresh process on
  the same log folder (and the same, now stale, control socket) homes first and works.
- A second SIGTERM in a motion state: the motion is cancelled, the part stays gripped.
- The log folder unwritable at start (exit 2); the disk full mid-run (in-process, ``FullDisk``).
- An invalid config or calibration file at start (exit 2, one message, nothing moved) and at
  SIGHUP (the running config kept, the cause logged, the cell keeps working).
"""

from __future__ import annotations

import builtins
import hashlib
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog
import yaml
from mcap.reader import make_reader

import daemon.recorder
from daemon import logs
from daemon.app import run_cell
from daemon.cli import main
from daemon.config import parse_config
from daemon.recorder import read_messages, read_stream
from drivers.faults import FullDisk
from tests.faults.process_harness import (
    CYCLE_STATES,
    MOTION_STATES,
    ROOT,
    FlushCounter,
    ProcessRun,
    Session,
    config_data,
    log_of,
    serve,
    topic,
    without_dac_override,
    write_config,
)
from tests.notify_socket import NotifySocket

SIM = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
HOME = [float(v) for v in SIM["cycle"]["home_pose"]]
PLACE = [float(v) for v in SIM["cycle"]["place_pose"]]
ERROR_EVENTS = {"run_crashed", "action_exception", "transition_error", "safe_state_error",
                "startup_failed", "homing_failed"}


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A config, a log folder, a notify socket and a control-socket path (short: AF_UNIX)."""
    short = Path(tempfile.mkdtemp(prefix="mpf-"))
    notify = NotifySocket(short / "notify")
    yield {"config": write_config(tmp_path / "cell.yaml"), "log_dir": tmp_path / "logs",
           "sock": short / "ctl.sock", "notify": notify, "cwd": tmp_path}
    notify.close()
    shutil.rmtree(short, ignore_errors=True)


def _run(cell: dict[str, Any], **kw: Any) -> ProcessRun:
    return serve(config=kw.pop("config", cell["config"]), log_dir=cell["log_dir"], sock=cell["sock"],
                 notify=cell["notify"], cwd=cell["cwd"], **kw)


def _close(a: list[float], b: list[float], tol: float = 0.5) -> bool:
    return len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def _pose(result: Any) -> list[float]:
    return [float(v) for v in result["v"]] if isinstance(result, dict) and result.get("_t") == "pose" else []


def _clean_exit(run: ProcessRun) -> None:
    """No unhandled exception, nothing logged at error level."""
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
    bad = [e for e in run.events if e["event"] in ERROR_EVENTS or e.get("level") == "error"]
    assert not bad, bad


def _complete_log(path: Path) -> list[tuple[str, str, dict[str, Any]]]:
    """The MCAP is finished and indexed, reads back and ends with its summary."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count > 0
    msgs = read_messages(path)
    assert msgs and msgs[-1][0] == "/monopick/summary", msgs[-3:]
    return msgs


def _after_signal(msgs: list[tuple[str, str, dict[str, Any]]], event: str = "terminate") -> int:
    """Index (in log order) of the service's structlog event for the signal, in the MCAP."""
    idx = [i for i, (t, _, m) in enumerate(msgs) if t == "/monopick/log" and m.get("event") == event]
    assert len(idx) == 1, f"{event}: {len(idx)} in the MCAP log"
    return idx[0]


def _calls(msgs: list[tuple[str, str, dict[str, Any]]], start: int = 0) -> list[dict[str, Any]]:
    return [m for t, _, m in msgs[start:] if t == "/monopick/calls"]


def _index_of_last_transition(msgs: list[tuple[str, str, dict[str, Any]]]) -> int:
    """Log order, not clock stamps: a call is recorded when it returns, after the transition
    that made the state's action run."""
    return max(i for i, (t, _, _) in enumerate(msgs) if t == "/monopick/transitions")


def _check_gripper_never_opens_while_holding_off_the_place_pose(msgs: list[tuple[str, str, dict[str, Any]]]) -> None:
    """Walk every device call: an ``open`` while a part is held must follow a move to place."""
    holding, last_pose = False, []
    for c in _calls(msgs):
        if c["device"] == "robot" and c["call"] == "move_to" and "result" in c:
            last_pose = _pose(c["result"])
        elif c["device"] == "gripper" and c["call"] == "pinch":
            holding = isinstance(c.get("result"), dict) and c["result"].get("v") == "held"
        elif c["device"] == "gripper" and c["call"] == "open":
            assert not holding or _close(last_pose, PLACE), f"a held part released at {last_pose}"
            holding = False


# ---------------------------------------------------------------------------- SIGTERM
def _moves_expected(state: str, at: str, held: bool) -> int:
    """What docs/service.md says the first SIGTERM lets run: the motion under way, and a held
    (or about to be held) part's way to the box; nothing else."""
    if state == "pinch":
        return 4 if held else 2  # approach, descend (, lift, place); an empty pinch stops at lift
    if state == "lift":
        return 2 if held else 0  # lift, place; after an empty pinch: stop now
    if state == "place":
        return 1
    return 1 if at == "motion" else 0  # the move under way ends; at the entry none starts


def check_sigterm(run: ProcessRun, state: str, at: str) -> None:
    """Every assertion of a first SIGTERM in ``state``."""
    assert run.returncode == 0, run.stderr[-3000:]
    _clean_exit(run)
    assert any(m.get("READY") == "1" for m in run.notify)
    assert any(m.get("STOPPING") == "1" for m in run.notify), run.notify
    (term,) = run.event("terminate")
    assert term["signal"] == "SIGTERM" and term["state"] == state, term
    msgs = _complete_log(log_of(run))
    i = _after_signal(msgs)
    grasps = topic(msgs, "/monopick/grasp")
    held = bool(grasps) and grasps[0]["result"] == "held"
    moves = [c for c in _calls(msgs, i) if c["device"] == "robot" and c["call"] == "move_to"]
    assert len(moves) == _moves_expected(state, at, held), [(_pose(c.get("result")), c.get("error")) for c in moves]
    assert all("error" not in c for c in moves), moves  # finished, not cut off
    assert not any(_close(_pose(c["result"]), HOME) for c in moves if state not in ("home",)), \
        "a new cycle was started after SIGTERM"
    if held and state in ("pinch", "lift", "place"):
        assert _close(_pose(moves[-1]["result"]), PLACE), "the held part was not taken to the box"
    _check_gripper_never_opens_while_holding_off_the_place_pose(msgs)
    trans = topic(msgs, "/monopick/transitions")
    assert trans[-1]["to"] == "stopped" and trans[-1]["event"] == "stop", trans[-3:]
    stop_cmd = [m for m in topic(msgs, "/monopick/commands") if m["event"] == "stop"]
    assert stop_cmd and stop_cmd[-1]["data"].get("why") == "finish_then_stop", stop_cmd
    robot_after = [c for c in _calls(msgs, _index_of_last_transition(msgs)) if c["device"] == "robot"]
    assert any(c["call"] == "stop" for c in robot_after), "no robot stop in the safe state"
    assert not any(c["call"] == "move_to" for c in robot_after), robot_after
    (summary,) = topic(msgs, "/monopick/summary")
    assert summary["final_state"] == "stopped" and summary["drops"] == 0 and summary["collisions"] == 0
    if held and state in ("pinch", "lift", "place"):
        assert summary["placed"] == 1 and summary["targets_picked"] == 1, summary


TERM_CASES = ([(s, "entry") for s in CYCLE_STATES] + [(s, "motion") for s in MOTION_STATES]
              + [("idle", "ready")])
TERM_DEFAULT = {("pinch", "entry")}


def _term_params(default: bool) -> list[Any]:
    return [pytest.param(s, at, id=f"{s}-{at}") for s, at in TERM_CASES if ((s, at) in TERM_DEFAULT) == default]


def _sigterm(cell: dict[str, Any], state: str, at: str) -> None:
    run = _run(cell, fire=("TERM", state, at), script=None if state == "idle" else _start)
    check_sigterm(run, state, at)


def _start(s: Session) -> None:
    assert s.ctl("start").get("ok") is True


@pytest.mark.parametrize(("state", "at"), _term_params(True))
def test_sigterm_finishes_safely_and_exits_0(cell, state, at):
    _sigterm(cell, state, at)


@pytest.mark.slow
@pytest.mark.parametrize(("state", "at"), _term_params(False))
def test_sigterm_finishes_safely_and_exits_0_every_state(cell, state, at):
    _sigterm(cell, state, at)


# ---------------------------------------------------------------------------- second SIGTERM
def _double_term(cell: dict[str, Any], second: str) -> None:
    run = _run(cell, fire=("TERM", "pinch", "entry", f"TERM@{second}"), script=_start)
    assert run.returncode == 0, run.stderr[-3000:]
    _clean_exit(run)
    assert run.event("terminate") and run.event("terminate_now")
    msgs = _complete_log(log_of(run))
    i = _after_signal(msgs, "terminate_now")
    grasps = topic(msgs, "/monopick/grasp")
    assert grasps and grasps[0]["result"] == "held", "seed 11's first pinch no longer holds"
    moves = [c for c in _calls(msgs, i) if c["device"] == "robot" and c["call"] == "move_to"]
    # the one motion under way is cancelled; no motion succeeds after the second signal
    assert len(moves) == 1 and moves[0]["error"]["type"] == "Cancelled", moves
    grip = [c["call"] for c in _calls(msgs, i) if c["device"] == "gripper"]
    assert "open" not in grip and "pinch" not in grip, grip  # the part stays gripped
    _check_gripper_never_opens_while_holding_off_the_place_pose(msgs)
    trans = topic(msgs, "/monopick/transitions")
    assert trans[-1]["to"] == "stopped" and trans[-1]["from"] == second, trans[-3:]
    assert any(c["device"] == "robot" and c["call"] == "stop" for c in _calls(msgs, _index_of_last_transition(msgs)))
    (summary,) = topic(msgs, "/monopick/summary")
    assert summary["placed"] == 0 and summary["drops"] == 0 and summary["collisions"] == 0, summary


@pytest.mark.slow
@pytest.mark.parametrize("second", ["pinch", "lift", "place"])
def test_second_sigterm_stops_at_once_in_a_motion_state(cell, second):
    # pinch: the first signal is in pinch too, so the second lands on its approach (nothing held)
    if second == "pinch":
        run = _run(cell, fire=("TERM", "pinch", "entry", "TERM@pinch"), script=_start)
        assert run.returncode == 0, run.stderr[-3000:]
        _clean_exit(run)
        msgs = _complete_log(log_of(run))
        i = _after_signal(msgs, "terminate_now")
        moves = [c for c in _calls(msgs, i) if c["device"] == "robot" and c["call"] == "move_to"]
        assert len(moves) == 1 and moves[0]["error"]["type"] == "Cancelled", moves
        assert not any(c["device"] == "gripper" and c["call"] == "pinch" for c in _calls(msgs, i))
        assert topic(msgs, "/monopick/transitions")[-1]["to"] == "stopped"
        return
    _double_term(cell, second)


# ---------------------------------------------------------------------------- SIGKILL
def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _until_placed(s: Session) -> None:
    assert s.ctl("start").get("ok") is True
    s.wait_notify(lambda m: "placed 1" in m.get("STATUS", ""))
    s.signal(signal.SIGTERM)


def check_sigkill(run: ProcessRun, state: str, tmp_path: Path) -> Path:
    """The killed run's log recovers up to the entry into ``state``; returns the killed log."""
    assert run.returncode == -signal.SIGKILL, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    killed = log_of(run)
    assert not read_stream(killed).complete  # no footer: the process never closed it
    out = tmp_path / "recovered.mcap"
    assert main(["log", "recover", str(killed), "-o", str(out)]) == 0
    with open(out, "rb") as fh:
        assert make_reader(fh).get_summary() is not None  # indexed: Foxglove and replay read it
    got = read_messages(out)
    emitted = [(e["from"], e["to"], e["visit"]) for e in run.event("transition")]
    trans = [(m["from"], m["to"], m["visit"]) for m in topic(got, "/monopick/transitions")]
    # the kill came after the writer flushed the entry: nothing up to it is lost
    assert trans == emitted, (trans, emitted)
    if state == "idle":
        assert trans == [] and [m["event"] for m in topic(got, "/monopick/startup")] == ["homing", "homed"]
    else:
        assert trans and trans[-1][1] == state, trans
    return killed


def check_restart(run: ProcessRun, killed_sha: tuple[Path, str]) -> None:
    """A fresh process on the same log folder: exits 0, homed first, placed a part."""
    assert run.returncode == 0, run.stderr[-3000:]
    _clean_exit(run)
    killed, sha = killed_sha
    assert _sha(killed) == sha, "the new run touched the killed run's log"
    msgs = _complete_log(log_of(run))
    order = [(t, m) for t, _, m in msgs if t in ("/monopick/startup", "/monopick/transitions")
             or (t == "/monopick/calls" and m["call"] == "move_to")]
    assert order[0][0] == "/monopick/startup" and order[0][1]["event"] == "homing", order[:3]
    first_move = next(m for t, m in order if t == "/monopick/calls")
    assert _close(_pose(first_move["result"]), HOME), first_move  # the first motion is the homing
    i_homed = next(i for i, (t, m) in enumerate(order) if t == "/monopick/startup" and m["event"] == "homed")
    i_trans = next(i for i, (t, _) in enumerate(order) if t == "/monopick/transitions")
    assert i_homed < i_trans  # no cycle before the arm is home
    (summary,) = topic(msgs, "/monopick/summary")
    assert summary["placed"] >= 1 and summary["drops"] == 0 and summary["collisions"] == 0, summary


def _sigkill(cell: dict[str, Any], state: str, tmp_path: Path) -> None:
    at = "ready" if state == "idle" else "entry"
    run = _run(cell, fire=("KILL", state, at), script=None if state == "idle" else _start)
    killed = check_sigkill(run, state, tmp_path)
    assert cell["sock"].exists()  # the dead process's socket file is left behind
    check_restart(_run(cell, script=_until_placed), (killed, _sha(killed)))


KILL_DEFAULT = {"shift"}


@pytest.mark.parametrize("state", sorted(KILL_DEFAULT))
def test_sigkill_log_recovers_and_a_fresh_process_works(cell, state, tmp_path):
    _sigkill(cell, state, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("state", [s for s in [*CYCLE_STATES, "idle"] if s not in KILL_DEFAULT])
def test_sigkill_log_recovers_and_a_fresh_process_works_every_state(cell, state, tmp_path):
    _sigkill(cell, state, tmp_path)


# ---------------------------------------------------------------------------- the log folder
def _unwritable(kind: str, tmp_path: Path) -> Path:
    if kind == "read-only":
        d = tmp_path / "ro-logs"
        d.mkdir()
        d.chmod(0o555)  # the child runs without CAP_DAC_OVERRIDE, so root obeys it too
        return d
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    return blocker / "logs"


@pytest.mark.parametrize("kind", ["read-only", "not-a-folder"])
def test_serve_exits_2_when_the_log_folder_cannot_be_written(cell, tmp_path, kind):
    cell["log_dir"] = _unwritable(kind, tmp_path)
    run = _run(cell, ready=False, preexec_fn=without_dac_override, timeout_s=60)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "log folder" in lines[0] and "cannot write there" in lines[0], lines
    assert not any(m.get("READY") for m in run.notify) and not run.new_logs
    assert not cell["sock"].exists()  # it stopped before anything was set up, nothing moved


@pytest.mark.slow
def test_run_exits_2_when_the_log_folder_is_read_only(tmp_path):
    import subprocess
    import sys

    d = _unwritable("read-only", tmp_path)
    p = subprocess.run([sys.executable, "-m", "daemon.cli", "run", "--config", str(write_config(tmp_path / "c.yaml")),
                        "--log-dir", str(d)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       preexec_fn=without_dac_override)  # noqa: PLW1509
    assert p.returncode == 2, p.stderr[-3000:]
    assert "cannot write there" in p.stderr and "Traceback" not in p.stderr
    assert list(d.iterdir()) == []


# ---------------------------------------------------------------------------- the disk full mid-run
log = structlog.get_logger("tests.faults.process")


def disk_full_run(state: str, log_dir: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """One in-process run on the serial drivers; the disk fills at the entry into ``state``
    (after the entry was flushed) and stays full. At the fault the operator resets and starts."""
    disks: list[FullDisk] = []
    st: dict[str, Any] = {"armed": None, "fault": None, "reset": None, "motions": [], "stops": [],
                          "grip": [], "events": [], "thread_errors": []}
    flushes = FlushCounter()

    def hook(controller: Any) -> None:
        ctx = controller.ctx
        ctx.on_motion = lambda what, pose: st["motions"].append((what, controller.visit))
        stop, open_, pinch = ctx.robot.stop, ctx.gripper.open, ctx.gripper.pinch
        ctx.robot.stop = lambda: (st["stops"].append(controller.visit), stop())[1]
        ctx.gripper.open = lambda *a, **kw: (st["grip"].append(("open", controller.visit)), open_(*a, **kw))[1]
        ctx.gripper.pinch = lambda *a, **kw: (st["grip"].append(("pinch", controller.visit)), pinch(*a, **kw))[1]

        def on_transition(rec: dict[str, Any]) -> None:
            if st["armed"] is None and rec["to"] == state:
                st["armed"] = rec["visit"]
                assert flushes.wait_written(ctx.recorder, "/monopick/transitions", len(controller.transitions))
                for d in disks:
                    d.arm()
                log.warning("fault_injected", fault="disk full", state=state)  # a write to fail on
                deadline = time.monotonic() + 20.0
                while ctx.recorder.error is None and time.monotonic() < deadline:
                    time.sleep(0.005)
            elif st["armed"] is not None and rec["to"] == "fault" and st["fault"] is None:
                st["fault"] = rec
                controller.post("reset", why="test: the operator resets")
            elif st["fault"] is not None and rec["event"] == "reset" and st["reset"] is None:
                st["reset"] = rec["visit"]
                controller.post("start", why="test: and starts again, the disk still full")
                controller.shutdown()

        controller.on_transition = on_transition

    old_hook = threading.excepthook
    threading.excepthook = lambda args: st["thread_errors"].append(repr(args.exc_value))
    cfg = parse_config(config_data())
    try:
        with monkeypatch.context() as mp:
            mp.setattr(daemon.recorder, "open", _full_disk_opener(disks), raising=False)
            flushes.install()
            logs.add_sink(st["events"].append)
            st["result"] = run_cell(cfg, seed=11, log_dir=log_dir, controller_hook=hook, until_rest=False)
    finally:
        flushes.uninstall()
        logs.clear_sinks()
        threading.excepthook = old_hook
    st["refused"] = sum(d.refused for d in disks)
    return st


def check_disk_full(st: dict[str, Any], state: str, tmp_path: Path) -> None:
    res, fault = st["result"], st["fault"]
    assert not st["thread_errors"], st["thread_errors"]
    assert st["armed"] is not None and st["refused"] > 0, "the disk never refused a write"
    assert fault is not None and fault["from"] == state, [(r["from"], r["to"]) for r in res.transitions]
    cause = fault["cause"]
    assert "log writer failed" in cause and "No space left on device" in cause, cause
    # the safe state: no motion, no gripper action after the fault (also not after the reset:
    # `start` is refused while the log cannot be written); the robot told to stop
    assert not [m for m in st["motions"] if m[1] >= fault["visit"]], st["motions"]
    assert not [g for g in st["grip"] if g[1] >= fault["visit"]], st["grip"]
    assert any(v >= fault["visit"] for v in st["stops"]), st["stops"]
    assert st["reset"] is not None and res.final_state.value == "idle"
    ev = st["events"]
    assert any(e["event"] == "recorder_failed" for e in ev)
    assert any(e["event"] == "transition" and e.get("to") == "fault" and e.get("cause") == cause for e in ev)
    assert any(e["event"] == "start_refused" for e in ev), "a reset let the cell work without a log"
    assert res.summary["drops"] == 0 and res.summary["collisions"] == 0, res.summary
    # the log written so far: unfinished, reads back up to the entry, recovers
    assert not read_stream(res.log_path).complete
    emitted = [(e["from"], e["to"], e["visit"]) for e in ev if e["event"] == "transition"
               and e["visit"] <= st["armed"]]
    on_disk = [(m["from"], m["to"], m["visit"]) for m in topic(read_messages(res.log_path), "/monopick/transitions")]
    assert on_disk == emitted, (on_disk, emitted)
    out = tmp_path / "recovered.mcap"
    assert main(["log", "recover", str(res.log_path), "-o", str(out)]) == 0
    assert [(m["from"], m["to"], m["visit"]) for m in topic(read_messages(out), "/monopick/transitions")] == emitted


def _full_disk_opener(disks: list[FullDisk]) -> Any:
    """``daemon.recorder.open`` that hands the recorder a FullDisk (inert until armed)."""

    def opener(path: Any, mode: str = "r", *a: Any, **kw: Any) -> Any:
        f = builtins.open(path, mode, *a, **kw)  # noqa: SIM115 - the recorder closes it
        if "w" not in mode:
            return f
        disks.append(FullDisk(f))
        return disks[-1]

    return opener


def _wait(pred: Any, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


@pytest.mark.slow
def test_disk_full_in_the_service_then_reset_and_reload_return_the_cell_to_work(tmp_path, monkeypatch):
    """The way back docs/service.md gives: free space, `ctl reset` (start is still refused: this
    run's log is broken), then SIGHUP: a new run with a new log file, which works."""
    from daemon.sdnotify import Notifier
    from daemon.service import EXIT_OK, Service, _load_config_file

    cfg_path = write_config(tmp_path / "cell.yaml")
    cfg, text = _load_config_file(cfg_path)
    (tmp_path / "logs").mkdir()
    short = Path(tempfile.mkdtemp(prefix="mpf-"))
    disks: list[FullDisk] = []
    monkeypatch.setattr(daemon.recorder, "open", _full_disk_opener(disks), raising=False)
    svc = Service(cfg, text, config_path=cfg_path, seed=11, log_dir=tmp_path / "logs",
                  socket_path=short / "ctl.sock", notifier=Notifier(""))
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(svc.run()), daemon=True)
    thread.start()
    try:
        _wait(lambda: svc.phase == "running", "not ready")
        first = svc.controller
        for d in disks:
            d.arm()
        log.warning("fault_injected", fault="disk full")  # something for the writer to fail on
        _wait(lambda: first.state.value == "fault", "no fault on the full disk")
        assert "log writer failed" in first.ctx.fault_cause
        for d in disks:
            d.full = False  # the operator freed space
        assert svc.handle_request({"cmd": "reset"}, {})["ok"] is True
        _wait(lambda: first.state.value == "idle", "reset did not reach idle")
        applied = first.applied
        assert svc.handle_request({"cmd": "start"}, {})["ok"] is True  # posted...
        _wait(lambda: first.applied == applied + 1, "start not applied")
        assert first.state.value == "idle" and first.ctx.counters.cycles == 0  # ...and refused
        svc.signal(signal.SIGHUP)
        _wait(lambda: svc.runs == 2 and svc.phase == "running", "no new run after the reload")
        second = svc.controller
        assert svc.handle_request({"cmd": "start"}, {})["ok"] is True
        _wait(lambda: second.ctx.counters.placed >= 1, "the new run placed nothing", 120.0)
        svc.signal(signal.SIGTERM)
        thread.join(60)
    finally:
        if thread.is_alive():
            svc.signal(signal.SIGTERM)
            svc.signal(signal.SIGTERM)
            thread.join(30)
        shutil.rmtree(short, ignore_errors=True)
    assert rc == [EXIT_OK]
    assert len(svc.log_paths) == 2 and svc.log_paths[0] != svc.log_paths[1]
    msgs = _complete_log(svc.log_paths[1])  # the new run's own, complete log
    (summary,) = topic(msgs, "/monopick/summary")
    assert summary["placed"] >= 1 and summary["drops"] == 0


DISK_STATES = ["capture", "home", "detect", "pinch", "lift", "place"]


@pytest.mark.parametrize("state", DISK_STATES[:1])
def test_disk_full_mid_run_ends_safe_and_the_log_so_far_recovers(tmp_path, monkeypatch, state):
    check_disk_full(disk_full_run(state, tmp_path / "logs", monkeypatch), state, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("state", DISK_STATES[1:])
def test_disk_full_mid_run_every_state(tmp_path, monkeypatch, state):
    check_disk_full(disk_full_run(state, tmp_path / "logs", monkeypatch), state, tmp_path)


# ---------------------------------------------------------------------------- config and calibration
def _with_calibration(tmp_path: Path) -> Path:
    """A config that takes its calibration from a file (config/calibration.example.yaml)."""
    shutil.copy(ROOT / "config" / "calibration.example.yaml", tmp_path / "cal.yaml")
    data = config_data()
    data["calibration"] = {**data["calibration"], "file": "cal.yaml"}
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _break(kind: str, cfg: Path) -> str:
    """Make the file of ``kind`` invalid; returns the text the message must name."""
    if kind == "config":
        cfg.write_text(cfg.read_text().replace("baseline_mm: 40", "baseline_mm: -5"))
        return "cycle.baseline_mm"
    cal = cfg.parent / "cal.yaml"
    cal.write_text(cal.read_text().replace("[0.999956, -0.008745, -0.003445, 0.0]",
                                           "[0.9, -0.008745, -0.003445, 0.0]"))
    return "hand_eye.T_tool_cam"


@pytest.mark.parametrize("kind", ["config", "calibration"])
def test_serve_exits_2_on_an_invalid_file_at_start_moving_nothing(cell, tmp_path, kind):
    cfg = _with_calibration(tmp_path)
    key = _break(kind, cfg)
    run = _run(cell, config=cfg, ready=False, timeout_s=60)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    first, *rest = [ln for ln in run.stderr.splitlines() if ln.strip()]
    # one message: the file, then the problems (indented), the key named
    assert first.startswith(str(cfg)) and all(ln.startswith("  ") for ln in rest), run.stderr
    assert key in run.stderr
    assert not run.notify and not run.new_logs and not cell["sock"].exists()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["config", "calibration"])
def test_run_exits_2_on_an_invalid_file_at_start(tmp_path, capsys, kind):
    cfg = _with_calibration(tmp_path)
    key = _break(kind, cfg)
    assert main(["run", "--config", str(cfg), "--log-dir", str(tmp_path / "logs")]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())


def test_sighup_with_an_invalid_calibration_keeps_the_running_config(tmp_path):
    """In-process (no cell needed): the reload path validates the calibration file too.
    The invalid-config case is tests/service/test_service.py's."""
    from daemon.sdnotify import Notifier
    from daemon.service import Service, _load_config_file

    cfg_path = _with_calibration(tmp_path)
    cfg, text = _load_config_file(cfg_path)
    svc = Service(cfg, text, config_path=cfg_path, seed=0, log_dir=tmp_path, socket_path=tmp_path / "s",
                  notifier=Notifier(""))
    key = _break("calibration", cfg_path)
    with structlog.testing.capture_logs() as captured:
        svc._on_hangup()
    assert svc._pending_reload is None and svc.cfg is cfg
    (rej,) = [e for e in captured if e["event"] == "reload_rejected"]
    assert "calibration.file" in rej["error"] and key in rej["error"] and rej["kept"] == "the running configuration"


@pytest.mark.slow
def test_sighup_with_invalid_files_keeps_the_running_config_and_the_cell_works(cell, tmp_path):
    """The real process: a bad calibration, then a bad config, each by SIGHUP; both rejected
    and logged (structlog and the MCAP), no reload; then a cycle places a part."""
    cfg = _with_calibration(tmp_path)
    cal_before = yaml.safe_load((tmp_path / "cal.yaml").read_text())["hand_eye"]["T_tool_cam"]
    keys: list[str] = []

    def script(s: Session) -> None:
        for kind in ("calibration", "config"):
            keys.append(_break(kind, cfg))
            s.signal(signal.SIGHUP)
            deadline = time.monotonic() + 60
            while sum(1 for e in _events(s) if e["event"] == "reload_rejected") < len(keys):
                assert time.monotonic() < deadline and s.alive(), "no reload_rejected"
                s.notify.drain(0.05)
        _until_placed(s)

    run = _run(cell, config=cfg, script=script)
    assert run.returncode == 0, run.stderr[-3000:]
    _clean_exit_but_rejections(run)
    rejected = run.event("reload_rejected")
    assert [k in e["error"] for e, k in zip(rejected, keys, strict=True)] == [True, True]
    assert not any(m.get("RELOADING") for m in run.notify)
    msgs = _complete_log(log_of(run))  # one run, one file: nothing was reloaded
    assert len([m for m in topic(msgs, "/monopick/log") if m.get("event") == "reload_rejected"]) == 2
    (calib,) = topic(msgs, "/monopick/calibration")
    assert _close([v for row in calib["t_tool_cam"] for v in row], [v for row in cal_before for v in row], 1e-6)
    (summary,) = topic(msgs, "/monopick/summary")
    assert summary["placed"] >= 1 and summary["drops"] == 0


def _events(s: Session) -> list[dict[str, Any]]:
    from tests.faults.process_harness import parse_events

    return parse_events(s.stderr.read_text(encoding="utf-8"))


def _clean_exit_but_rejections(run: ProcessRun) -> None:
    assert "Traceback" not in run.stderr
    bad = [e for e in run.events if e["event"] in ERROR_EVENTS
           or (e.get("level") == "error" and e["event"] != "reload_rejected")]
    assert not bad, bad
