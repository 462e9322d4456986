"""Fixtures of the service tests: a datagram socket standing in for systemd's notify socket,
and the stand-in cell (tests/service/service_standin.py)."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))  # the stand-in module (also imported by the subprocess test)

import service_standin  # noqa: E402

from tests.notify_socket import NotifySocket  # noqa: E402


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[NotifySocket]:
    """A notify socket in a short temp path (AF_UNIX paths are limited to 108 bytes)."""
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="mpn-"))
    ns = NotifySocket(d / "notify")
    yield ns
    ns.close()  # and unlinks the socket
    with contextlib.suppress(OSError):
        d.rmdir()


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short temp folder for sockets."""
    import shutil
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="mps-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def standin(monkeypatch: pytest.MonkeyPatch):
    """The stand-in cell, with fresh knobs, wired into daemon.app for this test."""
    import daemon.app

    knobs = service_standin.Knobs()
    monkeypatch.setattr(service_standin, "KNOBS", knobs)
    monkeypatch.setattr(daemon.app, "build_devices", service_standin.build_standin_devices)
    return knobs
