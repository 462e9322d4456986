"""A bound AF_UNIX datagram socket standing in for systemd's notify socket (sd_notify tests)."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable
from pathlib import Path


class NotifySocket:
    """Collects the sd_notify messages a daemon sends to ``path`` (one dict per datagram)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[dict[str, str]] = []

    def drain(self, timeout_s: float = 0.0) -> list[dict[str, str]]:
        """Read what arrived, waiting up to ``timeout_s`` for the first datagram; all messages so far."""
        self.sock.settimeout(max(timeout_s, 0.0001))
        while True:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, BlockingIOError):
                return self.messages
            self.messages.append(dict(ln.split("=", 1) for ln in data.decode().splitlines() if "=" in ln))
            self.sock.settimeout(0.0001)

    def wait_for(self, match: str | Callable[[dict[str, str]], bool], value: str = "1", *,
                 timeout_s: float = 60.0, alive: Callable[[], bool] = lambda: True) -> dict[str, str]:
        """The first new message with ``match`` = ``value`` (a key) or ``match(message)`` true
        (a predicate); fails the test after ``timeout_s`` or once ``alive()`` is false."""
        pred = match if callable(match) else (lambda m: m.get(match) == value)
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            self.drain(0.1)
            for m in self.messages[seen:]:
                if pred(m):
                    return m
            seen = len(self.messages)
            if not alive():
                self.drain()
                for m in self.messages[seen:]:
                    if pred(m):
                        return m
                raise AssertionError(f"the process ended first; notify messages {self.messages}")
        raise AssertionError(f"no {match}={value} within {timeout_s} s; notify messages {self.messages}"
                             if isinstance(match, str) else f"not within {timeout_s} s; notify messages {self.messages}")

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()
