"""The MCAP recorder: one file per run (rotated by size or time), a writer thread behind a queue,
Foxglove well-known schemas derived in that thread (daemon/foxglove.py).

Drop policy (stated, and counted in ``RecorderStats.dropped``):

- never dropped: transitions, commands, device calls, decisions, calibration, summary and every
  other ``/monopick/*`` topic not listed below: they are small and replay needs them;
- images: dropped when ``max_pending_images`` already wait for the writer (the controller never
  waits for PNG/JPEG encoding);
- bulk topics (``/monopick/traffic``, ``/monopick/log``): dropped when ``queue_size`` bulk
  messages already wait (a chatty driver must not grow the queue without bound).

The controller's cost per call is a tuple build and a queue put (plus a lock for counted kinds).
Chunks are flushed every ``flush_interval_s``, so a crash loses at most that much: the file then
reads up to its last complete chunk (``read_messages`` falls back to a streaming read) and
``monopick log recover`` rewrites it complete and indexed.

Rotation: when the file reaches ``rotate_mb`` or has been open ``rotate_s``, it is finished
(summary and index written) and the next part ``<stem>-partNNN.mcap`` starts with the same
metadata, attachments and the latched setup messages (calibration, table), so every part is
self-contained. All parts of a run share ``metadata["monopick"]["run_id"]``. It is checked when
a message is written, so a file ends at most one chunk (``chunk_size_bytes``) past the size.

Why a service must rotate: the MCAP writer keeps the file's chunk index (one entry of ~1-2 KB
per chunk, and a chunk is closed at every flush, i.e. every ``flush_interval_s`` while messages
flow) in memory until the file is finished. One file per run grows that by ~5 MB an hour, for
as long as the daemon runs. With rotation the index holds at most ``rotate_s / flush_interval_s``
+ ``rotate_mb / chunk size`` entries (config defaults: an hour, 1 GB).
"""

from __future__ import annotations

import base64
import json
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daemon import foxglove as fx
from drivers.interfaces import Frame

# The version of what replay reads (the /monopick/* topics, the image side channel, metadata and
# attachments). The Foxglove topics are derived views, added without a version change; a log
# from before them (no /camera/calibration, /tf ...) replays the same.
FORMAT_VERSION = 1
READABLE_FORMAT_VERSIONS = (1,)
PROFILE = "monopick"
BULK_TOPICS = frozenset({"/monopick/traffic", "/monopick/log"})
CALIBRATION_TOPIC = "/monopick/calibration"

# kept for callers of the first version of this module
FOXGLOVE_COMPRESSED_IMAGE = fx.COMPRESSED_IMAGE
FOXGLOVE_RAW_IMAGE = fx.RAW_IMAGE


def _own_schema(topic: str) -> dict[str, Any]:
    name = "monopick." + topic.strip("/").replace("monopick/", "").replace("/", ".")
    return {"title": name, "type": "object", "additionalProperties": True}


def part_path(first: Path, part: int) -> Path:
    """The file of part ``part`` (1 = the path given) of a rotated run."""
    return first if part <= 1 else first.with_name(f"{first.stem}-part{part:03d}{first.suffix}")


def ensure_writable_dir(path: Path) -> None:
    """Create ``path`` if needed and prove a file can be written there (raises ``OSError``).

    An existing folder without write permission would otherwise fail only at the first log file,
    deep in a run (for the service: exit 3, a systemd restart, the arm homed again)."""
    path.mkdir(parents=True, exist_ok=True)
    probe = path / ".monopick-write-test"
    probe.write_bytes(b"")
    probe.unlink()


@dataclass
class RecorderStats:
    """What the recorder did."""

    messages: int = 0
    images: int = 0
    images_dropped: int = 0
    bytes_written: int = 0
    derived: int = 0  # Foxglove messages derived in the writer thread
    derive_errors: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)


_STOP = object()


class Recorder:
    """Writes one run's MCAP file(s) in a background thread."""

    def __init__(self, path: str | Path, *, image_encoding: str = "png", jpeg_quality: int = 92,
                 flush_interval_s: float = 1.0, chunk_size_bytes: int = 1 << 20,
                 max_pending_images: int = 32, queue_size: int = 2048,
                 rotate_mb: float | None = None, rotate_s: float | None = None,
                 foxglove: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.image_encoding = image_encoding
        self.jpeg_quality = jpeg_quality
        self.flush_interval_s = flush_interval_s
        self.chunk_size_bytes = chunk_size_bytes
        self.max_pending_images = max_pending_images
        self.queue_size = queue_size
        self.rotate_bytes = int(rotate_mb * 1e6) if rotate_mb else None
        self.rotate_s = rotate_s or None
        self._clock = clock  # the age of a file for rotate_s (a test drives it)
        self.stats = RecorderStats()
        self.run_id = uuid.uuid4().hex
        self._convert = fx.FoxgloveConverter() if foxglove else None
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._pending_images = 0
        self._pending_bulk = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False
        self._opened = False
        self._seq = 0
        self._part = 0
        self._metadata: dict[str, dict[str, str]] = {}
        self._attachments: dict[str, bytes] = {}

    @classmethod
    def from_config(cls, path: str | Path, section: Any) -> Recorder:
        """A recorder set up from ``daemon.config.RecorderSection``."""
        return cls(path, image_encoding=section.image_encoding, jpeg_quality=section.jpeg_quality,
                   flush_interval_s=section.flush_interval_s, chunk_size_bytes=section.chunk_size_bytes,
                   queue_size=section.queue_size, rotate_mb=getattr(section, "rotate_mb", None),
                   rotate_s=getattr(section, "rotate_s", None))

    # ------------------------------------------------------------------ life cycle
    def open(self, *, metadata: dict[str, dict[str, str]] | None = None,
             attachments: dict[str, bytes] | None = None) -> Recorder:
        """Create the first file and start the writer thread."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._metadata = {name: {k: str(v) for k, v in md.items()} for name, md in (metadata or {}).items()}
        self._attachments = dict(attachments or {})
        self._start_file()
        self._opened = True
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self

    def _start_file(self) -> None:
        from mcap.writer import CompressionType, Writer

        self._part += 1
        p = part_path(self.path, self._part)
        self._fh = open(p, "wb")  # noqa: SIM115 - closed by _finish_file()
        self._writer = Writer(self._fh, chunk_size=self.chunk_size_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"monopick-recorder/{FORMAT_VERSION}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._file_opened_s = self._clock()
        self.stats.files.append(str(p))
        meta = {"format_version": str(FORMAT_VERSION), "host": socket.gethostname(),
                "started_unix_s": f"{time.time():.3f}", "run_id": self.run_id, "part": str(self._part)}
        self._writer.add_metadata("monopick", meta)
        for name, md in self._metadata.items():
            self._writer.add_metadata(name, md)
        now = time.time_ns()
        for name, data in self._attachments.items():
            self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                        media_type="application/yaml" if name.endswith(".yaml")
                                        else "application/json" if name.endswith(".json")
                                        else "application/octet-stream", data=data)
        if self._convert is not None:
            for topic, schema, body in self._convert.latched():
                self._write(topic, schema, body, now)
        self._writer.flush()

    def _finish_file(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._fh.close()

    def _maybe_rotate(self) -> None:
        by_size = self.rotate_bytes is not None and self._fh.tell() >= self.rotate_bytes
        by_time = self.rotate_s is not None and self._clock() - self._file_opened_s >= self.rotate_s
        if by_size or by_time:
            self._finish_file()
            self._start_file()

    def close(self) -> RecorderStats:
        """Drain the queue, write the summary and close the file. Idempotent."""
        if self._closed:
            return self.stats
        self._closed = True
        if self._thread is not None:
            self._q.put(_STOP)
            self._thread.join(timeout=30.0)
        if self._opened:
            try:
                self._finish_file()
            except Exception:  # noqa: BLE001 - a failing disk must not hide the original error
                pass
        return self.stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def error(self) -> BaseException | None:
        """The writer thread's failure, if any (disk full, directory gone)."""
        return self._error

    @property
    def files(self) -> list[Path]:
        """Every file of this run so far (more than one after a rotation)."""
        return [Path(f) for f in self.stats.files]

    # ------------------------------------------------------------------ the controller's side
    def message(self, topic: str, payload: dict[str, Any], *, stamp_s: float | None = None) -> None:
        """Queue a JSON message (never dropped, except bulk topics past ``queue_size``)."""
        if self._closed:
            return
        if topic in BULK_TOPICS:
            with self._lock:
                if self._pending_bulk >= self.queue_size:
                    self.stats.dropped[topic] = self.stats.dropped.get(topic, 0) + 1
                    return
                self._pending_bulk += 1
            self._q.put(("bulk", topic, payload, time.time_ns()))
            return
        self._q.put(("msg", topic, payload, time.time_ns()))

    def image(self, topic: str, frame: Frame, *, cycle: int) -> None:
        """Queue an image; dropped (and counted) when the writer is too far behind."""
        if self._closed:
            return
        with self._lock:
            if self._pending_images >= self.max_pending_images:
                self.stats.images_dropped += 1
                self.stats.dropped[topic] = self.stats.dropped.get(topic, 0) + 1
                return
            self._pending_images += 1
        self._q.put(("img", topic, frame, time.time_ns(), cycle))

    def traffic(self, device: str, direction: str, payload: bytes, stamp_s: float) -> None:
        """The drivers' raw-traffic hook (drivers.interfaces.TrafficHook)."""
        self.message("/monopick/traffic", {
            "device": device, "dir": direction, "t_clock_s": stamp_s,
            "hex": payload.hex(), "text": payload.decode("latin-1"),
        })

    # ------------------------------------------------------------------ the writer thread
    def _channel(self, topic: str, schema: dict[str, Any]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = schema["title"]
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name=name, encoding="jsonschema",
                                                   data=json.dumps(schema).encode())
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, schema: dict[str, Any], body: dict[str, Any] | bytes, ns: int) -> None:
        data = body if isinstance(body, bytes) else json.dumps(body, separators=(",", ":"),
                                                               default=_json_default).encode()
        cid = self._channel(topic, schema)
        self._seq += 1
        self._writer.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=self._seq)
        self.stats.messages += 1
        self.stats.bytes_written += len(data)
        self.stats.counts[topic] = self.stats.counts.get(topic, 0) + 1

    def _derive(self, derived: list[tuple[str, dict[str, Any], dict[str, Any]]], ns: int) -> None:
        for topic, schema, body in derived:
            self._write(topic, schema, body, ns)
            self.stats.derived += 1

    def _convert_safely(self, fn: Any, *args: Any) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
        # a converter bug costs the Foxglove view of one message, never the raw log
        try:
            return list(fn(*args))
        except Exception:  # noqa: BLE001
            self.stats.derive_errors += 1
            return []

    def _encode_image(self, frame: Frame, ns: int) -> tuple[dict[str, Any], bytes]:
        """The image message as JSON bytes. Built by hand around the base64 text: json.dumps of a
        megabyte string costs more than the JPEG encoding, and base64 needs no escaping."""
        import cv2

        img = frame.image
        head: dict[str, Any] = {"timestamp": fx.stamp(ns), "frame_id": "camera"}
        if self.image_encoding == "raw":
            ch = img.shape[2] if img.ndim == 3 else 1
            head.update({"width": int(img.shape[1]), "height": int(img.shape[0]),
                         "encoding": "bgr8" if ch == 3 else "mono8", "step": int(img.shape[1] * ch)})
            schema, raw = fx.RAW_IMAGE, np.ascontiguousarray(img).tobytes()
        else:
            if self.image_encoding == "jpeg":
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                head["format"] = "jpeg"
            else:
                ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                head["format"] = "png"
            if not ok:
                raise RuntimeError("image encoding failed")
            schema, raw = fx.COMPRESSED_IMAGE, buf.tobytes()
        data = json.dumps(head, separators=(",", ":")).encode()[:-1] + b',"data":"' + base64.b64encode(raw) + b'"}'
        return schema, data

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind in ("msg", "bulk"):
            _, topic, payload, ns = item
            if kind == "bulk":
                with self._lock:
                    self._pending_bulk -= 1
            if topic not in fx.REPLACED_TOPICS or self._convert is None:
                self._write(topic, _own_schema(topic), payload, ns)
            if self._convert is not None:
                self._derive(self._convert_safely(self._convert.convert, topic, payload, ns), ns)
            return
        _, topic, frame, ns, cycle = item
        with self._lock:
            self._pending_images -= 1
        schema, body = self._encode_image(frame, ns)
        self._write(topic, schema, body, ns)
        self.stats.images += 1
        meta = {"cycle": cycle, "t_clock_s": frame.stamp_s,
                "tool_pose": frame.tool_pose.as_list() if frame.tool_pose else None,
                "exposure": frame.exposure, "sequence": self._seq}
        self._write(topic + "/meta", _own_schema(topic + "/meta"), meta, ns)
        if self._convert is not None:
            self._derive(self._convert_safely(self._convert.image, meta, ns), ns)

    def _run(self) -> None:
        last_flush = time.monotonic()
        dirty = False  # messages written since the last flush
        while True:
            # wait no longer than the flush deadline of what is already written, so nothing
            # stays unflushed for more than flush_interval_s (the crash-loss bound)
            wait_s = (max(last_flush + self.flush_interval_s - time.monotonic(), 0.0) if dirty
                      else self.flush_interval_s)
            try:
                item = self._q.get(timeout=wait_s) if wait_s > 0 else self._q.get_nowait()
            except queue.Empty:
                item = None
            try:
                if item is _STOP:
                    return
                if item is not None:
                    if self.rotate_bytes is not None or self.rotate_s is not None:
                        self._maybe_rotate()
                    self._handle(item)
                    dirty = True
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    if dirty:
                        self._writer.flush()
                    dirty = False
                    last_flush = time.monotonic()
            except Exception as e:  # noqa: BLE001 - recorded and surfaced via .error
                if self._error is None:
                    self._error = e


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    if hasattr(o, "value"):
        return o.value
    return str(o)


def calibration_message(cfg: Any, calib: Any) -> dict[str, Any]:
    """What ``/monopick/calibration`` carries: the controller's calibration (camera model,
    hand-eye, layer depths), the table fixture and the sizes the 3-D scene draws."""
    c = cfg.cycle
    return {
        "camera": calib.camera.to_dict(),
        "t_tool_cam": np.asarray(calib.t_tool_cam, dtype=float).round(6).tolist(),
        "layer_depths_mm": [float(v) for v in calib.layer_depths_mm],
        "table_cells": [list(cell) for cell in cfg.calibration.table.cells()],
        "home_pose": list(c.home_pose),
        "target": {"length_mm": cfg.target.length_mm, "width_mm": cfg.target.width_mm,
                   "height_mm": cfg.target.height_mm},
        "fingers": {"width_mm": c.finger_width_mm, "thickness_mm": c.finger_thickness_mm,
                    "length_mm": c.finger_length_mm},
    }


# ---------------------------------------------------------------------------- reading
@dataclass
class StreamContents:
    """Everything a streaming read got out of a (possibly truncated) MCAP file."""

    profile: str = ""
    library: str = ""
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    messages: list[Any] = field(default_factory=list)
    attachments: list[Any] = field(default_factory=list)
    metadata: list[Any] = field(default_factory=list)
    complete: bool = False  # the footer was reached
    error: str = ""  # why the read stopped early
    valid_bytes: int = 0


def read_stream(path: str | Path) -> StreamContents:
    """Read a file record by record up to the first incomplete or corrupt one (never raises for a
    bad file; ``error`` says where it stopped). A chunk counts only when it is complete."""
    from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    out = StreamContents()
    with open(path, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    out.profile, out.library = rec.profile, rec.library
                elif isinstance(rec, Schema):
                    out.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    out.channels[rec.id] = rec
                elif isinstance(rec, Message):
                    out.messages.append(rec)
                elif isinstance(rec, Attachment):
                    out.attachments.append(rec)
                elif isinstance(rec, Metadata):
                    out.metadata.append(rec)
                elif isinstance(rec, Footer):
                    out.complete = True
        except Exception as e:  # noqa: BLE001 - a truncated or corrupt tail ends the read
            out.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    return out


def read_messages(path: str | Path) -> list[tuple[str, str, dict[str, Any]]]:
    """(topic, schema name, decoded JSON) of every message in a monopick MCAP, in log order.

    An unfinished file (a crash) is read up to its last complete chunk."""
    from mcap.reader import make_reader

    try:
        out = []
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                out.append((channel.topic, schema.name if schema else "", json.loads(message.data)))
        return out
    except OSError:
        raise
    except Exception:  # noqa: BLE001 - no index (crash): fall back to the streaming read
        s = read_stream(path)
        res = []
        for m in sorted(s.messages, key=lambda m: (m.log_time, m.sequence)):
            ch = s.channels.get(m.channel_id)
            if ch is None:
                continue
            sc = s.schemas.get(ch.schema_id)
            res.append((ch.topic, sc.name if sc else "", json.loads(m.data)))
        return res
