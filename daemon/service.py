"""`monopick serve`: the long-running service (systemd ``Type=notify``), and `monopick ctl`.

Threads: the *run thread* builds the cell with ``daemon.app.run_cell`` and runs the controller
loop in it (``until_rest=False``); the *ctl server* thread answers the control socket
(daemon/ctl.py); the *main thread* only receives signals and supervises. Signal handlers do
nothing but append to a deque: the work (queue puts, locks) happens in the main loop, so a signal
arriving while some lock is held can never deadlock.

Life cycle and what systemd is told (daemon/sdnotify.py):
- start-up: connect (in run_cell), then home the arm (``home_arm``) -> ``READY=1`` + ``STATUS=``.
  The cell then waits in ``idle`` for an operator's ``start`` (or ``--autostart``).
- running: the controller loop calls ``Controller.heartbeat`` once per turn; it sends
  ``WATCHDOG=1`` (at most every half WatchdogSec) and ``STATUS=`` whenever state or counts change.
  So the watchdog proves the controller loop itself is alive, not just the process.
- SIGTERM (or SIGINT), first: ``STOPPING=1``; ``Controller.finish_then_stop()`` (a part in the
  gripper is placed first), then ``shutdown()``. A paused cell is not resumed: it stops where it
  is. Second: ``post("stop")`` now (robot stopped, a held part stays gripped). Exit 0 once the
  loop has returned, the devices are disconnected and the MCAP log is closed.
- SIGHUP: re-read and validate the config. Invalid: logged, the old config stays. Valid: applied
  when the cell is idle (deferred until then): ``RELOADING=1``, the run ends, a new run (new
  devices, new MCAP file) connects and homes, ``READY=1``.

Exit codes: 0 stopped on request; 2 bad config or arguments; 3 start-up failed (devices could
not be connected; the unit's Restart=on-failure tries again); 4 the start-up homing failed or an
operator stopped it, or a stop/estop came during a reload (needs an operator: the unit has
RestartPreventExitStatus=2 4, so the arm is never moved by an automatic restart after that).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from daemon.ctl import (
    COMMANDS,
    CtlServer,
    apply_command,
    controller_status,
    default_socket_path,
)
from daemon.ctl import register as register_ctl
from daemon.sdnotify import Notifier, WatchdogPinger, watchdog_interval_s

log = structlog.get_logger("monopick.service")

EXIT_OK, EXIT_USAGE, EXIT_FAULT, EXIT_NEEDS_OPERATOR = 0, 2, 3, 4

STARTING, RUNNING, RELOADING, STOPPING, CLOSED = "starting", "running", "reloading", "stopping", "closed"


class HomingFailed(RuntimeError):
    """The start-up homing did not complete (device error, guard, or an operator's stop/estop)."""


class _StopBeforeReady(Exception):
    """SIGTERM arrived before the cell was ready: leave without moving (further)."""


def status_line(controller: Any) -> str:
    """The one-line STATUS= text: state and the counters an operator watches."""
    s = controller_status(controller)
    c = s["counts"]
    text = (f"{s['state']}{' (paused)' if s['paused'] else ''}: cycles {c.get('cycles', 0)}, "
            f"placed {c.get('placed', 0)}, picks held {c.get('picks_held', 0)}/"
            f"{c.get('picks_attempted', 0)}, faults {c.get('faults', 0)}")
    if s.get("fault_cause"):
        text += f"; cause: {s['fault_cause']}"
    return " ".join(text.split())[:300]  # one line, bounded: systemctl status shows it whole


def home_arm(controller: Any, *, timeout_s: float) -> Any:
    """Move the arm to the capture (home) pose through the same guard the cycle uses.

    Runs before READY, outside the machine (the cell is idle); it is recorded on
    /monopick/startup. Raises HomingFailed (from the cause) when the move does not complete.
    """
    from perception.planning import check_pose
    from states.actions import home_pose, plan_params

    ctx = controller.ctx
    pose = home_pose(ctx)
    ctx.recorder.message("/monopick/startup", {"event": "homing", "pose": pose.as_list(),
                                               "t_clock_s": round(ctx.clock.now(), 6)})
    try:
        check_pose(pose, plan_params(ctx), what="start-up home")
        reached = ctx.robot.move_to(pose, linear=False, timeout_s=timeout_s)
    except Exception as e:
        # whatever went wrong, the arm must not keep moving: stop() never raises
        ctx.robot.stop()
        ctx.recorder.message("/monopick/startup", {"event": "homing_failed", "error": str(e)})
        raise HomingFailed(f"start-up homing: {type(e).__name__}: {e}") from e
    ctx.last_motion_done_s = ctx.clock.now()
    ctx.recorder.message("/monopick/startup", {"event": "homed", "pose": reached.as_list(),
                                               "t_clock_s": round(ctx.clock.now(), 6)})
    return reached


class Service:
    """The service around run_cell: ctl socket, sd_notify, signals, reloads."""

    def __init__(self, cfg: Any, cfg_text: str, *, config_path: Path, seed: int, log_dir: Path,
                 socket_path: Path, group: str | None = None, autostart: bool = False,
                 notifier: Notifier | None = None, run_fn: Callable[..., Any] | None = None,
                 load_fn: Callable[[Path], tuple[Any, str]] | None = None) -> None:
        self.cfg, self.cfg_text = cfg, cfg_text
        self.config_path = config_path
        self.seed = seed
        self.log_dir = log_dir
        self.socket_path = socket_path
        self.group = group
        self.autostart = autostart
        self.notifier = notifier if notifier is not None else Notifier()
        self.pinger = WatchdogPinger(self.notifier, watchdog_interval_s())
        self._run_fn = run_fn
        self._load_fn = load_fn or _load_config_file
        self._lock = threading.Lock()
        self.phase = STARTING
        self.controller: Any = None
        self._loop_live = False  # the controller loop runs (and so pings the watchdog itself)
        self._signals: collections.deque[int] = collections.deque()
        self._stop_requests = 0
        self._escalated = False
        self._pending_reload: tuple[Any, str] | None = None
        self._reload_started = False
        self._ready_this_run = False
        self._first_run = True
        self._last_status = ""
        self.exit_code = EXIT_OK
        self.log_paths: list[Path] = []
        self.ctl: CtlServer | None = None
        self.runs = 0

    # ------------------------------------------------------------------ main thread
    def run(self) -> int:
        """Serve until stopped; returns the exit code. Call from the main thread."""
        try:
            self.ctl = CtlServer(self.socket_path, self.handle_request, group=self.group)
            self.ctl.start()
        except OSError as e:
            log.error("ctl_socket_failed", path=str(self.socket_path), error=str(e))
            print(f"monopick serve: control socket {self.socket_path}: {e}", file=sys.stderr)
            return EXIT_USAGE
        self._install_signal_handlers()
        self._warn_watchdog_vs_deadlines()
        self.notifier.status("starting: connecting the devices")
        worker = threading.Thread(target=self._run_thread, name="cell-run", daemon=True)
        worker.start()
        try:
            while worker.is_alive():
                worker.join(timeout=0.2)
                self.dispatch_signals()
                self._supervise()
        finally:
            self.ctl.close()
            with self._lock:
                self.phase = CLOSED
        self.dispatch_signals()
        log.info("service_exit", exit_code=self.exit_code, logs=[str(p) for p in self.log_paths])
        self.notifier.status(f"exited ({self.exit_code})")
        self.notifier.close()
        return self.exit_code

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # tests drive dispatch_signals() themselves

        def on_signal(signum: int, _frame: Any) -> None:
            self._signals.append(signum)  # deque.append takes no lock: safe in a handler

        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(sig, on_signal)

    def _warn_watchdog_vs_deadlines(self) -> None:
        wd = self.pinger.interval_s
        if wd is None:
            return
        longest = max(float(v) for v in self.cfg.deadlines_s.model_dump().values())
        if wd <= longest:
            # a single state action can block the loop up to its deadline without a heartbeat
            log.warning("watchdog_shorter_than_deadline", watchdog_s=wd, longest_deadline_s=longest,
                        hint="raise WatchdogSec= above the longest deadlines_s value")

    def signal(self, signum: int) -> None:
        """Queue a signal as if it had been delivered (tests, and the handler's own path)."""
        self._signals.append(signum)

    def dispatch_signals(self) -> None:
        """Act on the signals received since the last call (main thread)."""
        while self._signals:
            signum = self._signals.popleft()
            if signum in (signal.SIGTERM, signal.SIGINT):
                self._on_terminate(signum)
            elif signum == signal.SIGHUP:
                self._on_hangup()

    def _on_terminate(self, signum: int) -> None:
        with self._lock:
            self._stop_requests += 1
            n, phase, controller = self._stop_requests, self.phase, self.controller
            if phase in (RUNNING, RELOADING, STARTING):
                self.phase = STOPPING
        name = signal.Signals(signum).name
        if n == 1:
            state = controller.state.value if controller is not None else None
            log.info("terminate", signal=name, phase=phase, state=state,
                     paused=bool(controller.paused) if controller is not None else None)
            self.notifier.stopping(f"stopping ({name} in {state or phase})")
            if controller is None:
                return
            if phase == STARTING or not self._loop_live:
                # before READY (connecting or homing): abort the homing move now
                controller.ctx.cancel.set()
                controller.shutdown()
                return
            if controller.paused:
                # an operator paused the cell (someone may be in it): never resume motion to finish
                controller.post("stop", why=f"{name} while paused")
            else:
                controller.finish_then_stop()
            controller.shutdown()
        elif n == 2:
            log.warning("terminate_now", signal=name, phase=phase)
            self.notifier.status("stopping now (second signal): robot stopped, a held part stays gripped")
            if controller is not None:
                controller.post("stop", why=f"second {name}")
                controller.shutdown()
        else:
            log.warning("terminate_repeated", signal=name, count=n)

    def _on_hangup(self) -> None:
        with self._lock:
            phase = self.phase
        if phase in (STOPPING, CLOSED):
            log.info("reload_ignored", why=f"service is {phase}")
            return
        try:
            cfg, text = self._load_fn(self.config_path)
        except Exception as e:  # noqa: BLE001 - a bad file must never take the service down
            log.error("reload_rejected", config=str(self.config_path), error=str(e),
                      kept="the running configuration")
            return
        controller = self.controller
        idle = controller is not None and controller.state.value == "idle" and not controller.paused
        with self._lock:
            self._pending_reload = (cfg, text)
        log.info("reload_accepted", config=str(self.config_path),
                 deferred_until_idle=not idle, state=controller.state.value if controller else phase)

    def _supervise(self) -> None:
        """Main-thread duties: watchdog while no controller loop runs; stop escalation."""
        if not self._loop_live:
            # connecting, homing, reloading or closing: bounded by the devices' own timeouts
            self.pinger()
        with self._lock:
            controller, stopping, escalated = self.controller, self.phase == STOPPING, self._escalated
        if stopping and not escalated and controller is not None and self._loop_live and controller.paused \
                and controller.state.value not in ("stopped", "fault"):
            # paused while finishing a cycle: waiting for a resume would hang the stop
            self._escalated = True
            log.info("stop_while_paused", state=controller.state.value)
            controller.post("stop", why="terminate while paused")

    # ------------------------------------------------------------------ run thread
    def _run_thread(self) -> None:
        from daemon import logs

        run_fn = self._run_fn
        if run_fn is None:
            from daemon.app import run_cell

            run_fn = run_cell
        while True:
            self._ready_this_run = False
            self._reload_started = False
            self.runs += 1
            try:
                res = run_fn(self.cfg, seed=self.seed, log_dir=self.log_dir, config_text=self.cfg_text,
                             on_ready=self._on_ready, controller_hook=self._on_controller,
                             until_rest=False, autostart=False)
            except _StopBeforeReady:
                self._end_run()
                self.exit_code = EXIT_OK
                return
            except HomingFailed as e:
                self._end_run()
                log.error("homing_failed", error=str(e))
                self.notifier.status(f"start-up homing failed: {e}"[:300])
                self.exit_code = EXIT_OK if self._stop_requests else EXIT_NEEDS_OPERATOR
                return
            except Exception as e:  # noqa: BLE001 - logged, then systemd decides (Restart=on-failure)
                self._end_run()
                log.error("run_crashed", error=repr(e))
                self.notifier.status(f"crashed: {type(e).__name__}: {e}"[:300])
                self.exit_code = EXIT_FAULT
                return
            self._end_run()
            if res.log_path is not None:
                self.log_paths.append(Path(res.log_path))
            final = getattr(res.final_state, "value", str(res.final_state))
            if self._stop_requests:
                self.exit_code = EXIT_OK
                return
            if not self._ready_this_run:
                cause = res.summary.get("fault_cause", "") if isinstance(res.summary, dict) else ""
                log.error("startup_failed", cause=cause)
                self.notifier.status(f"start-up failed: {cause}"[:300])
                self.exit_code = EXIT_FAULT
                return
            with self._lock:
                pending, self._pending_reload = self._pending_reload, None
            if pending is not None and final == "idle":
                old_logging = self.cfg.logging
                self.cfg, self.cfg_text = pending
                if self.cfg.logging != old_logging:
                    logs.configure(self.cfg.logging.level, _log_format(self.cfg.logging.format))
                log.info("reloading", config=str(self.config_path))
                with self._lock:
                    self.phase = RELOADING
                continue
            log.error("run_ended_unexpectedly", final_state=final, reload_pending=pending is not None)
            self.notifier.status(f"stopped in {final} during a reload; restart the service")
            self.exit_code = EXIT_NEEDS_OPERATOR
            return

    def _end_run(self) -> None:
        with self._lock:
            self._loop_live = False
            self.controller = None

    def _on_controller(self, controller: Any) -> None:
        """run_cell's controller_hook: before connect."""
        controller.heartbeat = self._heartbeat
        with self._lock:
            self.controller = controller
            if self._stop_requests:
                controller.ctx.cancel.set()

    def _on_ready(self, controller: Any) -> None:
        """run_cell's on_ready: devices connected; home, then tell systemd READY=1."""
        if self._stop_requests:
            raise _StopBeforeReady
        self.notifier.status("starting: homing the arm")
        try:
            home_arm(controller, timeout_s=float(self.cfg.deadlines_s.home))
        except HomingFailed:
            if self._stop_requests:
                raise _StopBeforeReady from None
            raise
        with self._lock:
            if self._stop_requests:
                raise _StopBeforeReady
            self.phase = RUNNING
            self._loop_live = True
            self._ready_this_run = True
        status = status_line(controller)
        self._last_status = status
        self.notifier.ready(status)
        log.info("ready", config=str(self.config_path), socket=str(self.socket_path), run=self.runs)
        if self.autostart and self._first_run:
            controller.post("start", why="--autostart")
        self._first_run = False

    def _heartbeat(self) -> None:
        """Controller.heartbeat: once per loop turn, in the controller thread."""
        self.pinger()
        controller = self.controller
        if controller is None:
            return
        status = status_line(controller)
        if status != self._last_status:
            self._last_status = status
            self.notifier.status(status)
        if (self._pending_reload is None or self._reload_started
                or controller.state.value != "idle" or controller.paused):
            return
        with self._lock:
            if self._stop_requests or self.phase != RUNNING:
                return
            self.phase = RELOADING  # ctl now refuses all but stop/estop
            self._reload_started = True
        self.notifier.reloading()
        self.notifier.status("reloading the configuration")
        controller.shutdown()

    # ------------------------------------------------------------------ ctl
    def handle_request(self, req: dict[str, Any], peer: dict[str, Any]) -> dict[str, Any]:
        """The ctl handler: commands reach the controller only while the service runs.

        stop and estop always pass while a controller exists (they also abort a start-up homing).
        """
        cmd = req["cmd"]
        with self._lock:
            phase, controller = self.phase, self.controller
        if cmd == "status":
            out: dict[str, Any] = {"ok": True, "service": phase}
            if controller is not None:
                out.update(controller_status(controller))
            else:
                out.update(state=None, paused=False, counts={})
            return out
        if controller is not None and (phase == RUNNING or cmd in ("stop", "estop")):
            return {**apply_command(controller, cmd, peer), "service": phase}
        log.info("ctl_refused", cmd=cmd, service=phase, **peer)
        return {"ok": False, "service": phase,
                "error": f"the service is {phase}; {cmd!r} is not accepted now (stop and estop are)"}


# ---------------------------------------------------------------------------- CLI glue
def _load_config_file(path: Path) -> tuple[Any, str]:
    from daemon.config import load_config

    cfg = load_config(path)
    return cfg, path.read_text(encoding="utf-8")


def _under_systemd(env: Any = None) -> bool:
    env = os.environ if env is None else env
    return bool(env.get("INVOCATION_ID") or env.get("JOURNAL_STREAM") or env.get("NOTIFY_SOCKET"))


def _log_format(fmt: str) -> str:
    """JSON lines under systemd (the journal), whatever a TTY check would say."""
    return "json" if fmt == "auto" and _under_systemd() else fmt


def default_log_dir(env: Any = None) -> Path:
    """$LOGS_DIRECTORY (systemd's LogsDirectory=) or ./logs."""
    env = os.environ if env is None else env
    ld = env.get("LOGS_DIRECTORY", "")
    return Path(ld.split(":")[0]) if ld else Path("logs")


def cmd_serve(args: argparse.Namespace) -> int:
    """`monopick serve`: run the cell as a service until SIGTERM."""
    from daemon import logs
    from daemon.cli import DEFAULT_CONFIG
    from daemon.config import ConfigError

    config_path = Path(args.config) if args.config else DEFAULT_CONFIG
    try:
        cfg, text = _load_config_file(config_path)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    logs.configure(cfg.logging.level, _log_format(cfg.logging.format))
    log_dir = Path(args.log_dir) if args.log_dir else default_log_dir()
    from daemon.recorder import ensure_writable_dir

    try:
        ensure_writable_dir(log_dir)  # probed like `monopick run` does (see there why)
    except OSError as e:
        print(f"monopick serve: log folder {log_dir}: cannot write there ({e.strerror or e})",
              file=sys.stderr)
        return EXIT_USAGE
    socket_path = Path(args.socket or cfg.service.socket_path or default_socket_path())
    svc = Service(cfg, text, config_path=config_path.resolve(), seed=args.seed, log_dir=log_dir,
                  socket_path=socket_path, group=args.group or cfg.service.group, autostart=args.autostart)
    # systemd's variables are ours alone; a child process must not notify on our behalf
    for var in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        os.environ.pop(var, None)
    with contextlib.suppress(KeyboardInterrupt):
        return svc.run()
    return svc.exit_code


def register(subparsers: Any) -> None:
    """Add the `serve` and `ctl` subcommands."""
    p = subparsers.add_parser("serve", help="run as a service (systemd Type=notify) until SIGTERM")
    p.add_argument("--config", help="YAML config (default config/sim.yaml)")
    p.add_argument("--log-dir", help="where MCAP logs go (default $LOGS_DIRECTORY or ./logs)")
    p.add_argument("--socket", help="control socket (default $RUNTIME_DIRECTORY/ctl.sock or "
                                    "/run/monopick/ctl.sock)")
    p.add_argument("--group", help="group that may use the control socket (mode 0660)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated cell")
    p.add_argument("--autostart", action="store_true",
                   help="post start once ready (to try the simulated service by hand)")
    p.set_defaults(func=cmd_serve)
    register_ctl(subparsers)


__all__ = ["COMMANDS", "EXIT_NEEDS_OPERATOR", "HomingFailed", "Service", "cmd_serve", "home_arm",
           "register", "status_line"]
