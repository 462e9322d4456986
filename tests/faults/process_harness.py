"""Process faults: the real ``monopick serve`` process, signalled from inside at a chosen state.

Run as a script this file is the *launcher*::

    python tests/faults/process_harness.py SIGNAL STATE AT [SIGNAL2] -- serve --config ...

It installs two hooks in ``daemon.app`` / ``daemon.service`` (test-only; the daemon is otherwise
unchanged) and then runs ``daemon.cli.main``. When the controller first enters ``STATE``
(``AT=entry``: the moment the transition is recorded, before the state's action starts) or
issues the state's first motion (``AT=motion``: just before the ``move_to`` call) the launcher
sends itself ``SIGNAL`` and, for SIGTERM, holds the controller thread until the service's main
thread has acted on it (``Controller.shutdown()`` called), so "the signal arrived in that state"
is exact rather than a race against STATUS datagrams. ``STATE=idle AT=ready`` fires once the
service is READY (no ``start`` is needed). For SIGKILL the launcher first waits until the MCAP writer has
flushed the state's entry: the kill lands after the last flush, so everything up to the entry
must be recoverable (the loss bound of one flush interval is tests/recording/test_crash.py's).
``SIGNAL2`` (only ``TERM``) is a second SIGTERM at the next motion after the first signal: the
"stop at once" path.

Imported, the module gives the tests their pieces (with tests/notify_socket.py): the config of a
process scenario, a runner that starts the launcher and waits for it, and log readers.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # a script too (the launcher): the tests' own imports only for annotations
    from tests.notify_socket import NotifySocket

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve()
SMALL_TRAY = {"world": {"min_objects": 5, "max_objects": 6, "target_fraction": 0.7,
                        "attempts_per_object": 300}}
CYCLE_STATES = ["home", "capture", "shift", "detect", "layer", "plan", "pinch", "lift", "place"]
MOTION_STATES = ["home", "shift", "pinch", "lift", "place"]  # states whose action moves the arm
FLUSH_S = 0.2  # the recorder's flush interval in these runs
WAIT_S = 20.0  # bound of every in-process wait of the launcher (a hang becomes a failure)


# ---------------------------------------------------------------------------- the launcher
class FlushCounter:
    """Counts the MCAP writer's completed flushes (``mcap.writer.Writer.flush`` wrapped), so a
    test can act right after what it needs is on disk. ``install`` patches the class; in-process
    tests undo it with ``uninstall``."""

    def __init__(self) -> None:
        self.flushes = 0
        self._cv = threading.Condition()
        self._orig: Any = None

    def install(self) -> FlushCounter:
        from mcap.writer import Writer

        orig = self._orig = Writer.flush
        counter = self

        def flush(w: Any) -> None:
            orig(w)
            with counter._cv:
                counter.flushes += 1
                counter._cv.notify_all()

        Writer.flush = flush  # type: ignore[method-assign]
        return self

    def uninstall(self) -> None:
        from mcap.writer import Writer

        if self._orig is not None:
            Writer.flush = self._orig  # type: ignore[method-assign]
            self._orig = None

    def wait_written(self, recorder: Any, topic: str, n: int, timeout_s: float = WAIT_S) -> bool:
        """Until ``n`` messages of ``topic`` are written and a flush has completed after that."""
        deadline = time.monotonic() + timeout_s
        while recorder.stats.counts.get(topic, 0) < n:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        with self._cv:
            f0 = self.flushes
            return self._cv.wait_for(lambda: self.flushes > f0, timeout=timeout_s)


class _Firing:
    """The launcher's hook: fires the signal(s) once, at the chosen moment."""

    def __init__(self, sig: str, state: str, at: str, second: str | None) -> None:
        self.sig = getattr(signal, f"SIG{sig}")
        self.state, self.at = state, at
        # "TERM@lift": a second SIGTERM at the first motion in lift after the first signal
        self.second_state = second.split("@", 1)[1] if second else None
        self.fired = False
        self.fired_second = False
        self.flushes = FlushCounter().install()

    def fire(self, controller: Any, topic: str, n: int) -> None:
        """Send the signal; return once the service has acted on it (SIGTERM)."""
        self.fired = True
        if self.sig == signal.SIGKILL:
            self.flushes.wait_written(controller.ctx.recorder, topic, n)
            sys.stderr.flush()
        os.kill(os.getpid(), self.sig)
        # the main thread calls finish_then_stop() (or stop) and then shutdown()
        controller._shutdown.wait(WAIT_S)

    def fire_second(self, controller: Any) -> None:
        """The second SIGTERM; return once it has posted the stop (cancel set)."""
        self.fired_second = True
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + WAIT_S
        while not controller.ctx.cancel.is_set() and time.monotonic() < deadline:
            time.sleep(0.005)

    def install(self, controller: Any) -> None:
        """Hook a new controller (on_transition, ctx.on_motion)."""
        prev_t = controller.on_transition
        prev_m = controller.ctx.on_motion

        def on_transition(rec: dict[str, Any]) -> None:
            if prev_t is not None:
                prev_t(rec)
            if not self.fired and self.at == "entry" and rec["to"] == self.state:
                self.fire(controller, "/monopick/transitions", len(controller.transitions))

        def on_motion(what: str, pose: Any) -> None:
            if prev_m is not None:
                prev_m(what, pose)
            state = controller.state.value
            if not self.fired and self.at == "motion" and state == self.state:
                self.fire(controller, "/monopick/transitions", len(controller.transitions))
            elif self.fired and not self.fired_second and state == self.second_state:
                self.fire_second(controller)

        controller.on_transition = on_transition
        controller.ctx.on_motion = on_motion

    def on_ready(self, controller: Any) -> None:
        """After READY: the idle moment."""
        if self.at == "ready" and not self.fired:
            self.fire(controller, "/monopick/startup", 2)  # homing, homed


def launch(argv: list[str]) -> int:
    """The launcher's main: hook daemon.app / daemon.service, then run the CLI."""
    sep = argv.index("--")
    head, rest = argv[:sep], argv[sep + 1:]
    sig, state, at = head[:3]
    firing = _Firing(sig, state, at, head[3] if len(head) > 3 else None)

    import daemon.app as app
    import daemon.service as service

    real_controller = app.Controller

    def controller(*a: Any, **kw: Any) -> Any:
        c = real_controller(*a, **kw)
        firing.install(c)
        return c

    app.Controller = controller  # type: ignore[misc,assignment]
    real_ready = service.Service._on_ready

    def on_ready(svc: Any, c: Any) -> None:
        real_ready(svc, c)
        firing.on_ready(c)

    service.Service._on_ready = on_ready  # type: ignore[method-assign]
    from daemon.cli import main

    return main(rest)


# ---------------------------------------------------------------------------- the tests' side
def config_data(**overrides: Any) -> dict[str, Any]:
    """config/sim.yaml (the real serial drivers on the emulators) with a small tray, JSON logs
    and a short flush interval; ``overrides`` replace top-level sections."""
    import yaml

    data = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    data["sim"] = {**(data.get("sim") or {}), **SMALL_TRAY}
    data["recorder"] = {"enabled": True, "image_encoding": "jpeg", "flush_interval_s": FLUSH_S}
    data["logging"] = {"level": "info", "format": "json"}
    data.update(overrides)
    return dict(data)


def write_config(path: Path, **overrides: Any) -> Path:
    """:func:`config_data` as a file."""
    import yaml

    path.write_text(yaml.safe_dump(config_data(**overrides), sort_keys=False))
    return path


def parse_events(text: str) -> list[dict[str, Any]]:
    """The JSON structlog lines of a stderr text (other lines are skipped)."""
    out = []
    for line in text.splitlines():
        with contextlib.suppress(ValueError):
            ev = json.loads(line)
            if isinstance(ev, dict) and "event" in ev:
                out.append(ev)
    return out


@dataclass
class ProcessRun:
    """What one serve process did."""

    returncode: int
    events: list[dict[str, Any]]  # the JSON structlog lines of stderr
    stderr: str
    notify: list[dict[str, str]]
    log_dir: Path
    new_logs: list[Path] = field(default_factory=list)  # MCAP files this process created

    def event(self, name: str) -> list[dict[str, Any]]:
        """Every structlog event named ``name``."""
        return [e for e in self.events if e.get("event") == name]


class Session:
    """A running serve process, as a test script drives it (after READY)."""

    def __init__(self, proc: subprocess.Popen[str], notify: NotifySocket, sock: Path, stderr: Path) -> None:
        self.proc, self.notify, self.sock, self.stderr = proc, notify, sock, stderr

    def alive(self) -> bool:
        return self.proc.poll() is None

    def ctl(self, cmd: str) -> dict[str, Any]:
        """``monopick ctl CMD`` (the client's code, in this process: no new interpreter)."""
        from daemon.ctl import request

        return request(self.sock, cmd, timeout_s=30.0)

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def wait_notify(self, pred: Callable[[dict[str, str]], bool], timeout_s: float = 120.0) -> dict[str, str]:
        return self.notify.wait_for(pred, timeout_s=timeout_s, alive=self.alive)

    def wait_event(self, name: str, timeout_s: float = 60.0) -> dict[str, Any]:
        """The first structlog event ``name`` on stderr (polled; the notify queue kept read)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ev in parse_events(self.stderr.read_text(encoding="utf-8")):
                if ev["event"] == name:
                    return ev
            if not self.alive():
                break
            self.notify.drain(0.05)
        raise AssertionError(f"no {name!r} event; stderr tail {self.stderr.read_text()[-2000:]}")


def _start_then_wait(s: Session) -> None:
    """The default script: start a cycle (the launcher's hook fires in it)."""
    reply = s.ctl("start")
    assert reply.get("ok") is True, reply


def serve(*, config: Path, log_dir: Path, sock: Path, notify: NotifySocket, cwd: Path,
          fire: tuple[str, ...] | None = None, script: Callable[[Session], Any] | None = _start_then_wait,
          seed: int = 11, timeout_s: float = 120.0, preexec_fn: Callable[[], Any] | None = None,
          ready: bool = True) -> ProcessRun:
    """Run ``monopick serve`` (through the launcher when ``fire`` = (SIGNAL, STATE, AT[, SECOND])),
    wait for READY (``ready``), run ``script`` on the session, then wait for the process to end."""
    before = set(log_dir.glob("*.mcap")) if log_dir.is_dir() else set()
    args = ["serve", "--config", str(config), "--log-dir", str(log_dir), "--socket", str(sock),
            "--seed", str(seed)]
    cmd = ([sys.executable, str(HERE), *fire, "--", *args] if fire
           else [sys.executable, "-m", "daemon.cli", *args])
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path)}
    for var in ("RUNTIME_DIRECTORY", "LOGS_DIRECTORY", "WATCHDOG_USEC", "WATCHDOG_PID", "INVOCATION_ID",
                "MONOPICK_CTL_SOCKET"):
        env.pop(var, None)
    notify.messages.clear()
    err_path = cwd / f"serve-stderr-{time.time_ns()}.txt"
    with open(err_path, "w", encoding="utf-8") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err, text=True,
                                preexec_fn=preexec_fn)  # noqa: PLW1509 - only drops a capability
        session = Session(proc, notify, sock, err_path)
        try:
            if ready:
                session.wait_notify(lambda m: m.get("READY") == "1", timeout_s)
                if script is not None:
                    script(session)
            deadline = time.monotonic() + timeout_s
            while proc.poll() is None and time.monotonic() < deadline:
                notify.drain(0.1)  # keep reading: a full datagram queue would stall the daemon
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    notify.drain(0.05)
    text = err_path.read_text(encoding="utf-8")
    new = sorted(set(log_dir.glob("*.mcap")) - before) if log_dir.is_dir() else []
    return ProcessRun(proc.returncode, parse_events(text), text, list(notify.messages), log_dir, new)


def log_of(run: ProcessRun) -> Path:
    """The one MCAP file the run wrote."""
    assert len(run.new_logs) == 1, f"expected one new MCAP file, got {run.new_logs}"
    return run.new_logs[0]


def topic(messages: list[tuple[str, str, dict[str, Any]]], name: str) -> list[dict[str, Any]]:
    """The payloads of one topic, in log order."""
    return [m for t, _, m in messages if t == name]


def without_dac_override() -> None:
    """preexec_fn: drop CAP_DAC_OVERRIDE from the child's capabilities, so even root obeys a
    folder's mode bits (these tests often run as root in containers). No-op for other users."""
    if os.geteuid() != 0:
        return
    import ctypes

    pr_capbset_drop, cap_dac_override = 24, 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_capbset_drop, cap_dac_override, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP, CAP_DAC_OVERRIDE)")


if __name__ == "__main__":
    sys.exit(launch(sys.argv[1:]))
