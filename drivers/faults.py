"""Fault injectors for the simulated cell: the serial link, the camera, the perception plug-ins,
the log file. The harness (tests/faults/) arms them when the controller enters a chosen state.

- :class:`FaultyPort` sits between a driver and its port (the byte-level seam of DESIGN.md
  section 7, item 8): it drops, delays, corrupts or truncates the reply to a request, or cuts
  the link (reads and writes fail) and reopens it. :func:`faulty_ports` installs it under the
  real drivers (``drivers.melfa`` / ``drivers.robotiq`` open their ports through ``open_port``),
  so it works for the ``sim-serial`` daemon as it is wired, and for any test building drivers.
- :class:`FaultyCamera` wraps any :class:`~drivers.interfaces.Camera`: no frame, a frozen
  image, a stalled stream, a black frame, heavy blur.
- :class:`FaultyDetector` / :class:`FaultyLayers` wrap the perception plug-ins: an exception,
  zero detections, NaN depth, every target ambiguous.
- :class:`FullDisk` is a file object that raises ``OSError(ENOSPC)`` once armed (the recorder's
  file on a full disk).

Device faults (MELFA error replies and alarms, busy, the emergency stop; gripper fault codes,
corrupted replies, silence) are the emulators' own hooks (``inject_error``, ``busy_next``,
``set_estop``, ``mute``; ``inject_fault``, ``corrupt_next``, ``mute``, ``lose_object``); the part
lost in the sim cell is ``SimCell.drop_held()``.

An injector is inert until ``arm()``; each records what it did in ``fired`` (the harness checks
that a fault really happened before it judges the outcome).
"""

from __future__ import annotations

import contextlib
import errno
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from drivers.errors import DeviceTimeout
from drivers.interfaces import Frame

LinkFaultKind = Literal["drop", "delay", "corrupt", "truncate", "cut"]


@dataclass(frozen=True)
class LinkFault:
    """What happens to the reply of the next matching request(s).

    ``kind``: ``drop`` (the reply never arrives), ``delay`` (it arrives ``delay_s`` late),
    ``corrupt`` (bytes flipped), ``truncate`` (only the first ``keep_bytes`` arrive), ``cut``
    (from the request on, every read and write fails for ``down_s``, then the link works again
    and what the device sent meanwhile is lost: a pulled and re-plugged cable).
    ``match``: only a request containing these bytes triggers it (``b"EXEC2="``: a motion,
    so the fault lands mid-command); ``None``: the next request. ``count``: how many requests.
    """

    kind: LinkFaultKind
    match: bytes | None = None
    count: int = 1
    delay_s: float = 1.5
    keep_bytes: int = 2
    down_s: float = 0.5


class FaultyPort:
    """A serial port with faults on demand; delegates everything else to the wrapped port.

    A reply is what the port reads between the triggering write and the next write (R3 and
    Modbus RTU are both strict request/reply), so a fault hits exactly one request's answer.
    """

    def __init__(self, port: Any, device: str) -> None:
        self._port = port
        self._device = device
        self._lock = threading.RLock()
        self._armed: LinkFault | None = None
        self._left = 0
        self._active: LinkFault | None = None  # applies to the current reply
        self._held = bytearray()  # delayed reply bytes
        self._release_at = 0.0
        self._late: list[tuple[float, bytes]] = []  # delayed replies outliving their request
        self._truncate_left = 0
        self._down_until = 0.0
        self.fired: list[dict[str, Any]] = []

    # ---- control (the harness) ---------------------------------------------------------------
    def arm(self, fault: LinkFault) -> None:
        """Apply ``fault`` to the next matching request(s)."""
        with self._lock:
            self._armed, self._left = fault, fault.count

    def disarm(self) -> None:
        """No further faults (a cut in progress still ends after its ``down_s``)."""
        with self._lock:
            self._armed, self._left = None, 0

    @property
    def link_down(self) -> bool:
        """The link is cut right now."""
        return time.monotonic() < self._down_until

    # ---- the port ------------------------------------------------------------------------------
    def _check_link(self, what: str) -> None:
        import serial

        if self._down_until and time.monotonic() >= self._down_until:
            self._down_until = 0.0
            self._reopen()
        if self._down_until:
            raise serial.SerialException(f"{self._device}: {what} failed: link cut (injected)")

    def _reopen(self) -> None:
        # The link is back. The port's fd stayed valid (a pyserial pty port cannot be closed and
        # reopened in place: termios EINVAL), so "reopened" = bytes pass again; what the device
        # sent meanwhile was lost on the wire.
        lost = b""
        with contextlib.suppress(Exception):
            waiting = self._port.in_waiting
            if waiting:
                lost = self._port.read(waiting)
        self.fired.append({"kind": "reopen", "device": self._device, "t_wall_s": time.monotonic(),
                           "lost_bytes": len(lost)})

    def write(self, data: bytes) -> int | None:
        """Write; a matching request starts the armed fault."""
        with self._lock:
            self._check_link("write")
            if self._active is not None and self._active.kind == "delay" and self._held:
                self._late.append((self._release_at, bytes(self._held)))  # still arrives, late
            self._active, self._held, self._truncate_left = None, bytearray(), 0
            f = self._armed
            if f is not None and self._left > 0 and (f.match is None or f.match in bytes(data)):
                self._left -= 1
                if self._left == 0:
                    self._armed = None
                self.fired.append({"kind": f.kind, "device": self._device, "request": bytes(data),
                                   "t_wall_s": time.monotonic()})
                if f.kind == "cut":
                    # the request goes out, then the link dies before the answer
                    n = self._port.write(data)
                    self._down_until = time.monotonic() + f.down_s
                    return n
                self._active = f
                self._release_at = time.monotonic() + f.delay_s
                self._truncate_left = f.keep_bytes
            return self._port.write(data)

    def read(self, size: int = 1) -> bytes:
        """Read, through the active fault."""
        with self._lock:
            self._check_link("read")
            now = time.monotonic()
            if self._late and self._late[0][0] <= now:
                return self._late.pop(0)[1]
            data = self._port.read(size)
            f = self._active
            if f is None:
                return data
            if f.kind == "drop":
                return b""
            if f.kind == "corrupt":
                return bytes(b ^ 0x5A for b in data)
            if f.kind == "truncate":
                out, self._truncate_left = data[: self._truncate_left], max(0, self._truncate_left - len(data))
                return out
            # delay: hold everything until the release time, then hand it over
            self._held.extend(data)
            if time.monotonic() < self._release_at:
                return b""
            out, self._held = bytes(self._held), bytearray()
            self._active = None
            return out

    @property
    def in_waiting(self) -> int:
        """Bytes the driver may read now without blocking (0 while a fault hides them)."""
        with self._lock:
            self._check_link("in_waiting")
            n = int(self._port.in_waiting)
            return n if self._active is None else 0

    def flush(self) -> None:
        """Flush the wrapped port (fails while cut)."""
        self._check_link("flush")
        self._port.flush()

    def reset_input_buffer(self) -> None:
        """Discard input (fails while cut)."""
        self._check_link("reset_input_buffer")
        self._port.reset_input_buffer()

    def close(self) -> None:
        """Close the wrapped port (never fails)."""
        with contextlib.suppress(Exception):
            self._port.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._port, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name.startswith("_") or name == "fired":
            object.__setattr__(self, name, value)
        else:
            setattr(self._port, name, value)


@dataclass
class PortRegistry:
    """The faulty ports opened while :func:`faulty_ports` is active, by device name."""

    ports: dict[str, FaultyPort] = field(default_factory=dict)

    def __getitem__(self, device: str) -> FaultyPort:
        return self.ports[device]

    def fired(self) -> list[dict[str, Any]]:
        """Every fault that fired, on any port."""
        return [f for p in self.ports.values() for f in p.fired]


@contextlib.contextmanager
def faulty_ports() -> Iterator[PortRegistry]:
    """Open every MELFA and Robotiq port through a :class:`FaultyPort` while active.

    The seam is ``open_port`` as the drivers imported it; nothing else changes, so the daemon's
    ``sim-serial`` wiring runs through the proxy as it is. A port opened again (a reconnect)
    replaces the registry's entry.
    """
    import drivers.melfa as melfa
    import drivers.robotiq as robotiq

    reg = PortRegistry()
    originals = {melfa: melfa.open_port, robotiq: robotiq.open_port}

    def wrapping(orig: Callable[..., Any]) -> Callable[..., Any]:
        def open_port(device: str, url: str, **kw: Any) -> Any:
            fp = FaultyPort(orig(device, url, **kw), device)
            reg.ports[device] = fp
            return fp

        return open_port

    for mod, orig in originals.items():
        mod.open_port = wrapping(orig)  # type: ignore[attr-defined]
    try:
        yield reg
    finally:
        for mod, orig in originals.items():
            mod.open_port = orig  # type: ignore[attr-defined]


# ---- camera ---------------------------------------------------------------------------------------
CameraFaultKind = Literal["no_frame", "frozen", "stalled", "black", "blur"]


class FaultyCamera:
    """A camera whose frames go wrong once armed (``count`` captures, 0 = until disarmed).

    ``no_frame``: the capture times out (a C920 that stopped streaming); ``frozen``: the image
    of the last good frame again, with a new time stamp and the new pose (a stuck image
    buffer behind a live time stamp); ``stalled``: the last good frame itself again, its image,
    time stamp, frame number and pose, at once (a driver handing out its last buffer);
    ``black``: all zeros (lens covered, light off); ``blur``: a heavy box blur (vibration, out
    of focus).
    """

    def __init__(self, inner: Any, *, blur_px: int = 31) -> None:
        self._inner = inner
        self.blur_px = blur_px
        self.kind: CameraFaultKind | None = None
        self._left = 0
        self._last: Frame | None = None
        self.fired: list[dict[str, Any]] = []

    def arm(self, kind: CameraFaultKind, *, count: int = 0) -> None:
        """Spoil the next ``count`` captures (0: every capture until :meth:`disarm`)."""
        self.kind, self._left = kind, count

    def disarm(self) -> None:
        """Good frames again."""
        self.kind, self._left = None, 0

    @property
    def is_connected(self) -> bool:
        return bool(self._inner.is_connected)

    def connect(self) -> None:
        self._inner.connect()

    def disconnect(self) -> None:
        self._inner.disconnect()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def capture(self, *, timeout_s: float, not_before_s: float | None = None) -> Frame:
        """A frame, spoiled while armed."""
        kind = self.kind
        if kind == "no_frame":
            self._spent(kind)
            raise DeviceTimeout("camera", f"no frame within {timeout_s:.3g} s (injected); check the "
                                "USB cable and that no other program holds the camera")
        if kind == "stalled" and self._last is not None:
            self._spent(kind)
            return self._last
        frame = self._inner.capture(timeout_s=timeout_s, not_before_s=not_before_s)
        if kind is None or kind == "stalled":  # stalled before any good frame: this one is it
            self._last = frame
            return frame
        self._spent(kind)
        if kind == "frozen":
            img = (self._last or frame).image.copy()
        elif kind == "black":
            img = np.zeros_like(frame.image)
        else:
            import cv2

            img = cv2.blur(frame.image, (self.blur_px, self.blur_px))
        return replace(frame, image=img, exposure={**frame.exposure, "injected": kind})

    def _spent(self, kind: str) -> None:
        self.fired.append({"kind": kind, "device": "camera", "t_wall_s": time.monotonic()})
        if self._left > 0:
            self._left -= 1
            if self._left == 0:
                self.kind = None


# ---- perception -------------------------------------------------------------------------------------
class PerceptionFault(RuntimeError):
    """An injected perception failure."""


class FaultyDetector:
    """A detector plug-in that fails on demand: ``exception`` or ``zero`` detections."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.kind: str | None = None
        self.fired: list[dict[str, Any]] = []

    def arm(self, kind: Literal["exception", "zero"]) -> None:
        """Fail every call from now on."""
        self.kind = kind

    def disarm(self) -> None:
        """Work again."""
        self.kind = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def detect(self, image: np.ndarray) -> Any:
        """The wrapped detector's answer, or the fault."""
        if self.kind is not None:
            self.fired.append({"kind": self.kind, "device": "detector", "t_wall_s": time.monotonic()})
        if self.kind == "exception":
            raise PerceptionFault("detector: injected failure (model crashed)")
        if self.kind == "zero":
            return []
        return self._inner.detect(image)


class FaultyLayers:
    """A layer estimator that fails on demand: ``exception``, ``nan`` depth, ``ambiguous``."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.kind: str | None = None
        self.fired: list[dict[str, Any]] = []

    def arm(self, kind: Literal["exception", "nan", "ambiguous"]) -> None:
        """Fail every call from now on."""
        self.kind = kind

    def disarm(self) -> None:
        """Work again."""
        self.kind = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def estimate(self, pair: Any, detections: Any, calib: Any) -> Any:
        """The wrapped estimator's targets, or the fault."""
        if self.kind is not None:
            self.fired.append({"kind": self.kind, "device": "layers", "t_wall_s": time.monotonic()})
        if self.kind == "exception":
            raise PerceptionFault("layers: injected failure")
        targets = self._inner.estimate(pair, detections, calib)
        for t in targets:
            if self.kind == "nan":
                t.depth_mm = float("nan")
            elif self.kind == "ambiguous":
                t.ambiguous, t.layer, t.reason = True, None, "injected: every cue disagrees"
        return targets


# ---- the log file --------------------------------------------------------------------------------------
class FullDisk:
    """A binary file object that raises ``OSError(ENOSPC)`` on every write once armed."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.full = False
        self.refused = 0

    def arm(self) -> None:
        """The disk is full from now on."""
        self.full = True

    def write(self, data: Any) -> int:
        """Write, or fail like a full disk."""
        if self.full:
            self.refused += 1
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
        return int(self._inner.write(data))

    def flush(self) -> None:
        """Flush, or fail like a full disk."""
        if self.full:
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
        self._inner.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


__all__ = [
    "FaultyCamera", "FaultyDetector", "FaultyLayers", "FaultyPort", "FullDisk", "LinkFault",
    "PerceptionFault", "PortRegistry", "faulty_ports",
]
