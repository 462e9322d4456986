"""A helper process for the layer stage's image-only side work, on the cell PC's second core.

What runs here (:mod:`perception.fusion`): the work that needs only the two images while the
detector runs (their grey copies, the blur check's whole-image filters), then, while the size
fits run, the blur verdict and every target's template matching. Results never depend on where
the work ran: the same functions run here or in the caller, on one OpenCV thread each, with the
same BLAS settings (the environment is inherited).

Why a process and not a thread: the size fits and the LK are Python-heavy and hold the GIL; a
worker thread beside them, however little Python it runs, costs the main thread a GIL hand-off
at every OpenCV call it returns from. On this project's virtual 2-core machine a worker thread
doing the template matching beside the size fits cost the main thread as much as it saved
(the layer stage took 14.7-17.0 ms with it, 10.5-11.9 ms with its results ready:
docs/perception.md). A process shares no GIL.

The wire: a private Unix socket pair (length-prefixed pickle frames, protocol 5) and one shared
memory file (``memfd``), half for the requests' arrays, half for the replies': numpy arrays go
through it out of band, one copy in and one out, each side copying what it receives (nothing
the caller keeps points into the shared memory). One request is outstanding at a time.

Failure: the helper is an accelerator, never a dependency. Not started yet, dead, hung past
the timeout, a reply that cannot be read: the call runs in the caller instead (same function,
same result), the helper is killed and restarted after a back-off (5 s, doubling to 5 min while
it keeps failing), and the event is kept for the log (:meth:`Helper.drain_events`). An
exception raised *by the work* (bad input) is re-raised in the caller, as if run there. The
helper touches no hardware; it ignores SIGINT (a terminal's Ctrl-C is for the daemon, which
finishes its cycle) and exits when the caller's end of the socket closes (the caller exited or
was killed).
"""

from __future__ import annotations

import atexit
import mmap
import os
import pickle
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: the shared memory's size (sparse: only the pages used are resident); each half holds one
#: message's arrays (a 640 x 480 pair: 1.8 MB in, ~5 MB out; full HD: 12 MB in, ~27 MB out).
#: Arrays that do not fit travel in the socket frame instead (slower, same result)
ARENA_BYTES = 64 * 1024 * 1024
_HEADER = struct.Struct("<Q")
_READY_TIMEOUT_S = 60.0  # a helper that has not said "ready" by then is broken
RESTART_MIN_S = 5.0
RESTART_MAX_S = 300.0


class HelperUnavailable(Exception):
    """The helper cannot serve this call (the caller runs it itself)."""


@dataclass(frozen=True)
class Slot:
    """An argument: the value the helper kept as ``name`` from request ``seq`` (``keep=``). If
    it holds another request's value by then, the call is not served (it runs in the caller)."""

    name: str
    seq: int


# --- framing (both sides) ----------------------------------------------------------------


class _Region:
    """One half of the shared memory: arrays of one message, packed from its start."""

    def __init__(self, view: memoryview) -> None:
        self.view = view
        self.used = 0

    def put(self, buf: pickle.PickleBuffer) -> tuple[int, int] | None:
        try:
            raw = buf.raw()
        except BufferError:  # not contiguous: in band
            return None
        n = raw.nbytes
        off = (self.used + 63) & ~63
        if off + n > len(self.view):
            return None
        self.view[off:off + n] = raw
        self.used = off + n
        return off, n


def _encode(obj: Any, region: _Region | None) -> bytes:
    """A frame: the pickle of ``obj`` with its large contiguous buffers placed in ``region``."""
    spans: list[tuple[int, int]] = []

    def out_of_band(buf: pickle.PickleBuffer) -> bool:
        if region is None or memoryview(buf).nbytes < 4096:
            return True  # small: in band
        span = region.put(buf)
        if span is None:
            return True
        spans.append(span)
        return False

    if region is not None:
        region.used = 0
    body = pickle.dumps(obj, protocol=5, buffer_callback=out_of_band)
    return pickle.dumps((body, spans), protocol=5)


def _decode(frame: bytes, view: memoryview | None) -> Any:
    """The object of a frame; its out-of-band buffers copied out of ``view`` (writable)."""
    body, spans = pickle.loads(frame)
    if not spans:
        return pickle.loads(body)
    if view is None:
        raise HelperUnavailable("a frame refers to shared memory that is not mapped")
    return pickle.loads(body, buffers=[bytearray(view[o:o + n]) for o, n in spans])


def _send(sock: socket.socket, frame: bytes) -> None:
    sock.sendall(_HEADER.pack(len(frame)) + frame)


def _recv_exact(sock: socket.socket, n: int, deadline: float | None) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([sock], [], [], left)[0]:
                raise TimeoutError("no reply in time")
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise EOFError("the other end closed the socket")
        got += k
    return bytes(buf)


def _recv(sock: socket.socket, deadline: float | None) -> bytes:
    (n,) = _HEADER.unpack(_recv_exact(sock, _HEADER.size, deadline))
    return _recv_exact(sock, n, deadline)


# --- the caller's side ---------------------------------------------------------------------


class _Inline:
    """A call run in the caller, when its result is asked for."""

    def __init__(self, fallback: Callable[[], Any]) -> None:
        self._fallback = fallback
        self.served = False  # the value came from the helper

    def result(self) -> Any:
        return self._fallback()


class _Remote:
    """A call sent to the helper; its result, or the fallback's if the helper fails."""

    def __init__(self, helper: Helper, seq: int, fallback: Callable[[], Any]) -> None:
        self._helper, self.seq, self._fallback = helper, seq, fallback
        self.served = False

    def result(self) -> Any:
        try:
            status, value = self._helper._reply(self.seq)
        except HelperUnavailable:
            return self._fallback()
        if status == "error":
            raise value
        if status != "ok":  # "stale": the kept value it needed was replaced
            self._helper._count_inline()
            return self._fallback()
        self.served = True
        return value


class Helper:
    """The caller's end of the helper process (see the module docstring). Thread-safe; one per
    process (:func:`helper`)."""

    def __init__(self, *, timeout_s: float = 1.0, restart_s: float = RESTART_MIN_S) -> None:
        self.timeout_s = timeout_s
        self._restart_s = restart_s
        self._lock = threading.RLock()
        self._proc: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._arena: mmap.mmap | None = None
        self._ready = False
        self._started_at = 0.0
        self._next_start = 0.0
        self._backoff = restart_s
        self._seq = 0
        self._outstanding: int | None = None
        self._wait_s = timeout_s
        self._replies: dict[int, tuple[str, Any]] = {}
        self._events: list[dict[str, Any]] = []
        self.calls_remote = 0
        self.calls_inline = 0

    # lifecycle ------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> None:
        """Start the helper if it is not running and its back-off has passed (no waiting)."""
        with self._lock:
            if self._proc is not None or time.monotonic() < self._next_start:
                return
            parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
            fd = -1
            try:
                fd = os.memfd_create("monopick-perception-helper", os.MFD_CLOEXEC)
                os.ftruncate(fd, ARENA_BYTES)
                arena = mmap.mmap(fd, ARENA_BYTES)
                root = str(Path(__file__).resolve().parent.parent)  # the same code as the caller's
                env = dict(os.environ)
                env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
                proc = subprocess.Popen([sys.executable, "-m", "perception.helper",
                                         str(child.fileno()), str(fd), str(ARENA_BYTES)],
                                        pass_fds=(child.fileno(), fd), env=env, stdin=subprocess.DEVNULL,
                                        start_new_session=True, close_fds=True)
            except (OSError, AttributeError) as e:  # AttributeError: no memfd (not Linux)
                parent.close()
                self._failed(f"cannot start: {e!r}")
                return
            finally:
                child.close()
                if fd >= 0:
                    os.close(fd)
            self._proc, self._sock, self._arena = proc, parent, arena
            self._ready, self._started_at = False, time.monotonic()
            self._outstanding, self._replies = None, {}
            self._event("helper_started", pid=proc.pid)

    def wait_ready(self, timeout_s: float = _READY_TIMEOUT_S) -> bool:
        """Block until the helper is ready to serve (tests, warm-up), starting it (again) when
        its back-off allows; False if it is not ready by ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.start()
            if self._check_ready(wait_s=0.05 if self._proc is not None else 0.0):
                return True
            now = time.monotonic()
            if now >= deadline or (self._proc is None and self._next_start > deadline):
                return False
            if self._proc is None:
                time.sleep(min(0.05, max(0.0, self._next_start - now)))

    def _check_ready(self, wait_s: float = 0.0) -> bool:
        with self._lock:
            if self._ready:
                return True
            if self._sock is None:
                return False
            try:
                if not select.select([self._sock], [], [], wait_s)[0]:
                    if time.monotonic() - self._started_at > _READY_TIMEOUT_S:
                        self._failed(f"not ready after {_READY_TIMEOUT_S:.0f} s")
                    return False
                msg = _decode(_recv(self._sock, time.monotonic() + self.timeout_s), None)
            except (OSError, EOFError, TimeoutError, pickle.UnpicklingError, HelperUnavailable) as e:
                self._failed(f"failed while starting: {e!r}")
                return False
            if msg != ("ready", self._proc.pid if self._proc else None):
                self._failed(f"unexpected first message {msg!r}")
                return False
            self._ready = True
            self._backoff = self._restart_s
            self._event("helper_ready", pid=self.pid, start_s=round(time.monotonic() - self._started_at, 3))
            return True

    def close(self) -> None:
        """Stop the helper (it exits when its socket closes; killed if it does not)."""
        with self._lock:
            self._teardown(kill_after_s=1.0)
            self._next_start = float("inf")

    def _teardown(self, kill_after_s: float = 0.0) -> None:
        proc, sock, arena = self._proc, self._sock, self._arena
        self._proc = self._sock = self._arena = None
        self._ready, self._outstanding, self._replies = False, None, {}
        if sock is not None:
            sock.close()
        if proc is not None:
            if kill_after_s > 0:  # a chance to exit on its own (it sees the socket close)
                try:
                    proc.wait(timeout=kill_after_s)
                except subprocess.TimeoutExpired:
                    pass
            if proc.poll() is None:
                proc.kill()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - an unkillable child
                pass
        if arena is not None:
            arena.close()

    def _failed(self, reason: str) -> None:
        """The helper is unusable: kill it, restart after the back-off."""
        pid = self.pid
        self._teardown()
        self._next_start = time.monotonic() + self._backoff
        self._event("helper_failed", pid=pid, reason=reason, restart_in_s=self._backoff)
        self._backoff = min(RESTART_MAX_S, 2.0 * self._backoff)

    def _event(self, name: str, **fields: Any) -> None:
        self._events.append({"event": name, **fields})
        del self._events[:-100]  # nobody drained them: keep the latest

    def cpu_s(self) -> float:
        """The helper's CPU time so far, in seconds (0 when it is not running): from the
        scheduler's nanosecond count, so that benchmarks count both processes' time."""
        pid = self.pid
        if pid is None:
            return 0.0
        try:
            with open(f"/proc/{pid}/schedstat") as f:
                return int(f.read().split()[0]) * 1e-9
        except (OSError, ValueError, IndexError):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            except (OSError, ValueError, IndexError):
                return 0.0

    def drain_events(self) -> list[dict[str, Any]]:
        """The helper's lifecycle events since the last call (started, ready, failed + why)."""
        with self._lock:
            out, self._events = self._events, []
            return out

    # calls ----------------------------------------------------------------------------------

    def _count_inline(self) -> None:
        with self._lock:
            self.calls_remote -= 1
            self.calls_inline += 1

    def call(self, fn: Callable[..., Any], *args: Any, fallback: Callable[[], Any], keep: str | None = None,
             reply: Callable[[Any], Any] | None = None, timeout_s: float | None = None) -> _Inline | _Remote:
        """``fn(*args)`` in the helper (``Slot`` arguments replaced by kept values; the value kept
        as ``keep``; ``reply(value)`` sent back instead of the value), or ``fallback()`` in the
        caller when the helper cannot serve it. ``fn`` and ``reply`` must be module-level. The
        reply is waited for at most ``timeout_s`` (default :attr:`timeout_s`) from when it is
        asked for."""
        with self._lock:
            self.start()
            if not self._check_ready():
                self.calls_inline += 1
                return _Inline(fallback)
            try:
                if self._outstanding is not None:  # one at a time: take the last one's reply first
                    seq = self._outstanding
                    self._replies = {seq: self._reply(seq)}
                assert self._sock is not None and self._arena is not None
                self._seq += 1
                frame = _encode((self._seq, fn, args, keep, reply),
                                _Region(memoryview(self._arena)[:ARENA_BYTES // 2]))
                _send(self._sock, frame)
            except HelperUnavailable:
                self.calls_inline += 1
                return _Inline(fallback)
            except (OSError, pickle.PicklingError, AttributeError, TypeError) as e:
                self._failed(f"cannot send a request: {e!r}")
                self.calls_inline += 1
                return _Inline(fallback)
            self._outstanding = self._seq
            self._wait_s = self.timeout_s if timeout_s is None else timeout_s
            self.calls_remote += 1
            return _Remote(self, self._seq, fallback)

    def _reply(self, seq: int) -> tuple[str, Any]:
        """The reply to request ``seq`` (HelperUnavailable if the helper failed on the way)."""
        with self._lock:
            if seq in self._replies:
                return self._replies.pop(seq)
            if self._outstanding != seq or self._sock is None or self._arena is None:
                raise HelperUnavailable("the request is lost (the helper was restarted)")
            try:
                frame = _recv(self._sock, time.monotonic() + self._wait_s)
                got, status, value = _decode(frame, memoryview(self._arena)[ARENA_BYTES // 2:])
            except TimeoutError:
                self._failed(f"no reply within {self._wait_s:g} s")
                raise HelperUnavailable("timeout") from None
            except (OSError, EOFError, HelperUnavailable) as e:
                self._failed(f"lost: {e!r}")
                raise HelperUnavailable(str(e)) from e
            except Exception as e:  # noqa: BLE001 - an unreadable reply
                self._failed(f"unreadable reply: {e!r}")
                raise HelperUnavailable(str(e)) from e
            self._outstanding = None
            if got != seq:
                self._failed(f"reply {got} to request {seq}")
                raise HelperUnavailable("out of order")
            return status, value


_helper: Helper | None = None
_helper_lock = threading.Lock()


def helper() -> Helper:
    """The process's helper (started on first use, stopped at exit)."""
    global _helper
    with _helper_lock:
        if _helper is None:
            _helper = Helper()
            atexit.register(_helper.close)
        return _helper


def _forget_in_child() -> None:  # a forked child must not use (or kill) its parent's helper
    global _helper
    _helper = None


os.register_at_fork(after_in_child=_forget_in_child)


# --- the helper's side ---------------------------------------------------------------------


def serve(sock_fd: int, arena_fd: int, arena_bytes: int) -> None:
    """The helper's loop: requests in, replies out, until the caller's socket closes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from perception.malloc import tune_malloc

    tune_malloc()
    import numpy  # noqa: F401 - the heavy imports before "ready" (the caller runs inline meanwhile)

    import perception.fusion  # noqa: F401

    sock = socket.socket(fileno=sock_fd)
    arena = mmap.mmap(arena_fd, arena_bytes)
    os.close(arena_fd)
    view = memoryview(arena)
    req_view, rep_region = view[:arena_bytes // 2], _Region(view[arena_bytes // 2:])
    kept: dict[str, Any] = {}
    try:
        _send(sock, _encode(("ready", os.getpid()), None))
    except OSError:  # the caller is gone already (killed while this started): quietly
        return
    while True:
        try:
            frame = _recv(sock, None)
        except (EOFError, OSError):
            return
        seq, fn, args, keep, reply = _decode(frame, req_view)
        out: tuple[str, Any]
        if any(isinstance(a, Slot) and kept.get(a.name, (None,))[0] != a.seq for a in args):
            out = ("stale", None)
        else:
            try:
                value = fn(*(kept[a.name][1] if isinstance(a, Slot) else a for a in args))
                if keep:
                    kept[keep] = (seq, value)
                out = ("ok", reply(value) if reply is not None else value)
            except Exception as e:  # noqa: BLE001 - the work's own error: the caller re-raises it
                out = ("error", e)
        try:
            payload = _encode((seq, *out), rep_region)
        except Exception as e:  # noqa: BLE001 - an error that does not pickle
            payload = _encode((seq, "error", RuntimeError(f"{type(e).__name__}: {e}")), rep_region)
        try:
            _send(sock, payload)
        except OSError:
            return


if __name__ == "__main__":  # run as perception.helper, not __main__: its Slot is the one requests carry
    from perception.helper import serve as _serve

    _serve(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
