"""A MELFA controller emulator speaking R3 on a pty (or a loopback TCP socket), backed by a cell.

It answers like the controller described in the R3 manual (BFP-A4288): ``QoK``/``QeR`` replies,
lower-case ``Qok``/``Qer`` while an error is held, the operation right (``CNTLON``) required
before ``SRVON``, ``EXEC...`` and ``OVRD=``, ``EXEC2=`` replying on completion, ``STOP`` during
motion, busy (5640). Motion takes the backend's ``motion_time_s`` on the given clock.

Error numbers other than 5640 are the emulator's own (the 7xxx series below); the controller's
numbers for the same conditions differ. Drivers must not depend on them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import tty
from dataclasses import dataclass
from typing import Any, Protocol

from drivers import r3
from drivers.clock import Clock
from perception.geometry import Pose

log = logging.getLogger(__name__)

ERR_BUSY = r3.BUSY_ERROR
ERR_SYNTAX = 7000
ERR_NO_OPERATION_RIGHT = 7010
ERR_SERVO_OFF = 7020
ERR_UNDEFINED_VARIABLE = 7030
ERR_OUT_OF_RANGE = 7040
ERR_ERROR_HELD = 7050
ERR_COLLISION = 7060
ERR_EMERGENCY_STOP = 7070
ERR_STOPPED = 7080
#: Request lines kept in ``received`` (tests read the latest; up to twice this many are held)
RECEIVED_KEPT = 1000

ERROR_TEXT = {
    ERR_BUSY: "Busy",
    ERR_SYNTAX: "Syntax error in command",
    ERR_NO_OPERATION_RIGHT: "No operation right (send CNTLON)",
    ERR_SERVO_OFF: "Servo is off",
    ERR_UNDEFINED_VARIABLE: "Undefined position variable",
    ERR_OUT_OF_RANGE: "Position out of range",
    ERR_ERROR_HELD: "An error is held (reset with RSTALRM)",
    ERR_COLLISION: "Collision detected",
    ERR_EMERGENCY_STOP: "Emergency stop",
    ERR_STOPPED: "Motion stopped",
}


class MoveOutcomeLike(Protocol):
    """What the backend's ``move_tool`` returns (only the collision flag is needed here)."""

    collision: bool


class MelfaBackend(Protocol):
    """The simulated arm the emulator drives (``drivers.sim.cell.SimCell`` satisfies it).

    ``move_tool`` commits a motion: to the target, to the first contact (``collision`` set), or
    to where the arm is after ``max_time_s`` (a STOP). If the backend also has
    ``plan_move(target, *, linear, speed_pct)`` with a ``contact_time_s``, a motion that hits
    something ends at that time instead of at the end of the full motion.
    """

    tool_pose: Pose

    def motion_time_s(self, target: Pose, *, linear: bool, speed_pct: float) -> float: ...

    def move_tool(self, target: Pose, *, linear: bool, speed_pct: float = 100.0,
                  max_time_s: float | None = None) -> Any: ...


# ---- links ------------------------------------------------------------------------------------
class PtyLink:
    """The device end of a pseudo terminal; ``url`` is the path a driver opens."""

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        # Raw at once: no echo, no CR->LF translation before the driver's pyserial sets it.
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self.url = os.ttyname(self._slave)

    def read(self, timeout_s: float) -> bytes:
        """Bytes from the driver, waiting at most ``timeout_s`` for the first."""
        r, _, _ = select.select([self._master], [], [], max(0.0, timeout_s))
        if not r:
            return b""
        try:
            return os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        """Send to the driver; dropped if nobody reads (like a line with nothing attached)."""
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, data)

    def close(self) -> None:
        """Close both ends."""
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class TcpLink:
    """A loopback TCP server taking one client at a time (the controller's port-10001 mode)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(1)
        self._client: socket.socket | None = None
        h, p = self._srv.getsockname()
        self.url = f"socket://{h}:{p}"

    def read(self, timeout_s: float) -> bytes:
        """Bytes from the client (accepting one if none is connected)."""
        sock = self._client or self._srv
        r, _, _ = select.select([sock], [], [], max(0.0, timeout_s))
        if not r:
            return b""
        if self._client is None:
            self._client, _ = self._srv.accept()
            self._client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return b""
        try:
            data = self._client.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._client.close()
            self._client = None
        return data

    def write(self, data: bytes) -> None:
        """Send to the client, if any."""
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.sendall(data)

    def close(self) -> None:
        """Close the client and the listener."""
        for s in (self._client, self._srv):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()


class DeviceThread:
    """Runs an emulator's ``_serve_once`` in a daemon thread until closed."""

    name = "emulator"

    def _start_thread(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._serve_once()
            except Exception:  # an emulator bug must not kill the thread silently
                log.exception("%s: serve loop failed", self.name)
                self._stop.wait(0.05)

    def _serve_once(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _stop_thread(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


# ---- the emulator -------------------------------------------------------------------------------
@dataclass
class _Motion:
    start: Pose
    target: Pose
    linear: bool
    t0_s: float
    duration_s: float
    reply_on_done: bool  # EXEC2: the reply is sent on completion
    speed_pct: float = 100.0
    end_s: float = 0.0  # when it ends: the full duration, or the first contact

    def at(self, t_s: float) -> Pose:
        f = 1.0 if self.duration_s <= 0 else min(1.0, max(0.0, (t_s - self.t0_s) / self.duration_s))
        a, b = self.start.as_list(), self.target.as_list()
        vals = [x + f * (y - x) for x, y in zip(a[:3], b[:3], strict=True)]
        for x, y in zip(a[3:], b[3:], strict=True):
            d = (y - x + 180.0) % 360.0 - 180.0  # shortest way round for the angles
            vals.append(x + f * d)
        return Pose(*vals)


class MelfaEmulator(DeviceThread):
    """The emulated controller; ``url`` is what a :class:`drivers.melfa.MelfaConfig` opens."""

    name = "melfa-emulator"

    def __init__(
        self,
        backend: MelfaBackend,
        clock: Clock,
        *,
        transport: str = "pty",
        step_s: float = 0.01,
        servo_delay_s: float = 0.3,
        robot_model: str = "RV-3SD",
        controller_model: str = "CR1D-700",
    ) -> None:
        self.backend = backend
        self.clock = clock
        self.step_s = step_s
        self.servo_delay_s = servo_delay_s
        self.robot_model = robot_model
        self.controller_model = controller_model
        self._link: PtyLink | TcpLink = PtyLink() if transport == "pty" else TcpLink()
        self.url = self._link.url
        self._buf = bytearray()
        self._lock = threading.Lock()
        # Controller state.
        self.operation_right = False
        self.servo_on = False
        self._servo_on_at_s: float | None = None
        self.override_pct = 100
        self.estop = False
        self.stopped = False
        self.error: tuple[int, int] | None = None  # (number, level)
        self.variables: dict[str, tuple[Pose, tuple[int, int]]] = {}
        self.motion: _Motion | None = None
        # Test hooks and counters: the latest RECEIVED_KEPT..2x request lines
        self.received: list[str] = []
        self.muted = False
        self._busy_next = 0
        self._start_thread()

    # ---- fault injection (tests, the demo's fault scenarios) --------------------------------
    def inject_error(self, error_no: int, level: int = 2) -> None:
        """Hold an error, as the controller does after an alarm (level >= 2 drops the servo)."""
        with self._lock:
            self._raise_error(error_no, level)

    def busy_next(self, count: int) -> None:
        """Answer the next ``count`` commands (except STOP) with busy (5640)."""
        with self._lock:
            self._busy_next = count

    def set_estop(self, on: bool) -> None:
        """Press or release the emergency stop."""
        with self._lock:
            self.estop = on
            if on:
                self._abort_motion(ERR_EMERGENCY_STOP)
                self.servo_on = False
                self._raise_error(ERR_EMERGENCY_STOP, 3)

    def mute(self, on: bool) -> None:
        """Stop answering (a cut cable)."""
        self.muted = on

    def close(self) -> None:
        """Stop the thread and close the link."""
        self._stop_thread()
        self._link.close()

    # ---- serving ---------------------------------------------------------------------------
    def _serve_once(self) -> None:
        moving = self.motion is not None or self._servo_on_at_s is not None
        data = self._link.read(0.0 if moving else 0.02)
        if data and not self.muted:
            self._buf.extend(data)
            while True:
                idx = self._buf.find(b"\r")
                if idx < 0:
                    if len(self._buf) > 1024:
                        self._buf.clear()
                    break
                raw = bytes(self._buf[:idx])
                del self._buf[: idx + 1]
                with self._lock:
                    replies = self.handle(raw.lstrip(b"\n"))
                for reply in replies:
                    self._link.write(reply.encode("ascii") + b"\r")
        elif data:
            self._buf.clear()
        with self._lock:
            out = self._tick()
        for reply in out:
            self._link.write(reply.encode("ascii") + b"\r")
        if moving:
            # Advances a FakeClock; sleeps a real one. Time is the backend's, not the wall's.
            self.clock.sleep(self.step_s)

    def _tick(self) -> list[str]:
        now = self.clock.now()
        if self._servo_on_at_s is not None and now >= self._servo_on_at_s:
            self._servo_on_at_s = None
            self.servo_on = True
        m = self.motion
        if m is None or now < m.end_s:
            return []
        self.motion = None
        outcome = self.backend.move_tool(m.target, linear=m.linear, speed_pct=m.speed_pct)
        if getattr(outcome, "collision", False):
            self._raise_error(ERR_COLLISION, 2)
            return [self._err(ERR_COLLISION)] if m.reply_on_done else []
        return [self._ok()] if m.reply_on_done else []

    # ---- replies -----------------------------------------------------------------------------
    def _ok(self, payload: str = "") -> str:
        return ("Qok" if self.error else "QoK") + payload

    def _err(self, error_no: int) -> str:
        return ("Qer" if self.error else "QeR") + f"{error_no:04d}"

    def _raise_error(self, error_no: int, level: int) -> None:
        self.error = (error_no, level)
        if level >= 2:
            self.servo_on = False
            self._servo_on_at_s = None

    def _abort_motion(self, error_no: int) -> list[str]:
        m = self.motion
        if m is None:
            return []
        self.motion = None
        elapsed_s = max(0.0, self.clock.now() - m.t0_s)
        outcome = self.backend.move_tool(m.target, linear=m.linear, speed_pct=m.speed_pct,
                                         max_time_s=elapsed_s)
        if getattr(outcome, "collision", False):
            self._raise_error(ERR_COLLISION, 2)
        return [self._err(error_no)] if m.reply_on_done else []

    def current_pose(self) -> Pose:
        """Where the arm is now (interpolated during motion)."""
        m = self.motion
        return m.at(self.clock.now()) if m is not None else self.backend.tool_pose

    def handle(self, raw: bytes) -> list[str]:
        """The replies to one request line (terminator removed)."""
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            return [self._err(ERR_SYNTAX)]
        self.received.append(line)
        if len(self.received) > 2 * RECEIVED_KEPT:  # a soak or a sim service runs for days
            del self.received[:-RECEIVED_KEPT]
        parts = line.split(";", 2)
        if len(raw) > r3.MAX_REQUEST_BYTES or len(parts) != 3 or parts[0] != "1":
            return [self._err(ERR_SYNTAX)]
        try:
            int(parts[1])
        except ValueError:
            return [self._err(ERR_SYNTAX)]
        cmd = parts[2].strip()
        if cmd.upper() == "STOP":
            self.stopped = True
            return [*self._abort_motion(ERR_STOPPED), self._ok()]
        if self._busy_next > 0:
            self._busy_next -= 1
            return [self._err(ERR_BUSY)]
        reply = self._command(cmd)
        return [reply] if reply else []  # EXEC2= answers on completion

    def _command(self, cmd: str) -> str:
        up = cmd.upper()
        if up.startswith("OPEN="):
            return self._ok(
                f"3F;3F;7,0;0;{self.robot_model};{self.controller_model};MELFA;EMULATOR"
            )
        if up == "CLOSE":
            self.operation_right = False
            return self._ok()
        if up == "CNTLON":
            self.operation_right = True
            return self._ok()
        if up == "CNTLOFF":
            self.operation_right = False
            return self._ok()
        if up == "PPOSF":
            p = self.current_pose()
            return self._ok(
                f"X;{p.x_mm:.2f};Y;{p.y_mm:.2f};Z;{p.z_mm:.2f};A;{p.a_deg:.2f};B;{p.b_deg:.2f};"
                f"C;{p.c_deg:.2f};L1;0.00;;7,0;{self.override_pct};0.00;00000000"
            )
        if up == "JPOSF":
            joints = self._joints()
            body = ";".join(f"J{i + 1};{j:.2f}" for i, j in enumerate(joints))
            return self._ok(f"{body};;0,0;{self.override_pct};0.00;00000000")
        if up == "DSTATE":
            return self._ok(self._dstate())
        if up == "ERROR":
            return self._ok(f"{self.error[0]};{self.error[1]}" if self.error else "")
        if up.startswith("ERRORMES"):
            try:
                no = int(cmd[8:])
            except ValueError:
                return self._err(ERR_SYNTAX)
            return self._ok(ERROR_TEXT.get(no, f"Error {no}"))
        if up == "SRVOFF":
            self._abort_motion(ERR_STOPPED)
            self.servo_on = False
            self._servo_on_at_s = None
            return self._ok()
        if up == "OVRD":
            return self._ok(str(self.override_pct))
        # Everything below needs the operation right.
        if up in ("SRVON", "RSTALRM") or up.startswith(("OVRD=", "EXEC")):
            if not self.operation_right:
                return self._err(ERR_NO_OPERATION_RIGHT)
        else:
            return self._err(ERR_SYNTAX)
        if up == "RSTALRM":
            self.error = (ERR_EMERGENCY_STOP, 3) if self.estop else None
            self.stopped = False
            return self._ok()
        if up == "SRVON":
            if self.estop:
                return self._err(ERR_EMERGENCY_STOP)
            if self.error:
                return self._err(ERR_ERROR_HELD)
            if not self.servo_on and self._servo_on_at_s is None:
                self._servo_on_at_s = self.clock.now() + self.servo_delay_s
            return self._ok()
        if up.startswith("OVRD="):
            try:
                value = int(cmd[5:])
            except ValueError:
                return self._err(ERR_SYNTAX)
            if not 1 <= value <= 100:
                return self._err(ERR_OUT_OF_RANGE)
            self.override_pct = value
            return self._ok(str(value))
        if up.startswith("EXEC2="):
            return self._exec(cmd[6:], reply_on_done=True)
        return self._exec(cmd[4:], reply_on_done=False)

    def _dstate(self) -> str:
        run = 0x08  # automatic (external) mode
        if self.servo_on:
            run |= 0x20
        if self.motion is not None:
            run |= 0x40
        if self.operation_right:
            run |= 0x80
        stop = (0x01 if self.estop else 0) | (0x02 if self.stopped else 0)
        return r3.format_dstate(run, stop, self.error[0] if self.error else 0)

    def _joints(self) -> list[float]:
        """The arm's IK for the current pose (the RV-3SD model); zeros if it has none."""
        from perception.kinematics import RV3SD

        with contextlib.suppress(Exception):
            q = RV3SD().ik(self.current_pose())
            if q is not None:
                return [float(v) for v in q]
        return [0.0] * 6

    def _exec(self, stmt: str, *, reply_on_done: bool) -> str:
        stmt = stmt.strip()
        name, eq, value = stmt.partition("=")
        if eq and name.strip().upper().startswith("P") and not reply_on_done:
            try:
                self.variables[name.strip().upper()] = r3.parse_pose_literal(value)
            except ValueError:
                return self._err(ERR_SYNTAX)
            return self._ok()
        verb, _, var = stmt.partition(" ")
        verb = verb.upper()
        if verb not in ("MOV", "MVS") or not var.strip():
            return self._err(ERR_SYNTAX)
        target = self.variables.get(var.strip().upper())
        if target is None:
            return self._err(ERR_UNDEFINED_VARIABLE)
        if self.estop:
            return self._err(ERR_EMERGENCY_STOP)
        if self.error:
            return self._err(ERR_ERROR_HELD)
        if not self.servo_on:
            return self._err(ERR_SERVO_OFF)
        if self.motion is not None:
            return self._err(ERR_BUSY)
        linear = verb == "MVS"
        try:
            duration_s = float(
                self.backend.motion_time_s(target[0], linear=linear, speed_pct=self.override_pct)
            )
        except ValueError:  # the backend's way of saying "unreachable"
            return self._err(ERR_OUT_OF_RANGE)
        self.stopped = False
        now = self.clock.now()
        end_s = now + max(0.0, duration_s)
        plan_move = getattr(self.backend, "plan_move", None)
        if callable(plan_move):
            plan = plan_move(target[0], linear=linear, speed_pct=self.override_pct)
            contact_s = getattr(plan, "contact_time_s", None)
            if contact_s is not None:
                end_s = min(end_s, now + float(contact_s))
        self.motion = _Motion(
            start=self.backend.tool_pose, target=target[0], linear=linear, t0_s=now,
            duration_s=max(0.0, duration_s), reply_on_done=reply_on_done,
            speed_pct=float(self.override_pct), end_s=end_s,
        )
        return "" if reply_on_done else self._ok()


# ---- both emulators on one cell ----------------------------------------------------------------
@dataclass
class EmulatorHandles:
    """The running emulators; open the drivers on ``robot_url`` / ``gripper_url``."""

    robot: MelfaEmulator
    gripper: Any  # drivers.sim.robotiq_emulator.RobotiqEmulator

    @property
    def robot_url(self) -> str:
        """Where a MelfaConfig should point."""
        return self.robot.url

    @property
    def gripper_url(self) -> str:
        """Where a RobotiqConfig should point."""
        return str(self.gripper.url)

    def close(self) -> None:
        """Stop both emulators (idempotent)."""
        for emu in (self.gripper, self.robot):
            with contextlib.suppress(Exception):
                emu.close()

    def __enter__(self) -> EmulatorHandles:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_emulators(cell: Any, clock: Clock, *, robot_transport: str = "pty",
                    **gripper_options: Any) -> EmulatorHandles:
    """Serve ``cell`` as a MELFA controller and a Robotiq 3F gripper, each on its own pty."""
    from drivers.sim.robotiq_emulator import RobotiqEmulator

    robot = MelfaEmulator(cell, clock, transport=robot_transport)
    try:
        gripper = RobotiqEmulator(cell, clock, **gripper_options)
    except BaseException:
        robot.close()
        raise
    return EmulatorHandles(robot=robot, gripper=gripper)
