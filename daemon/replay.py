"""Replay a recorded run: exactly (the controller re-runs on replay devices and its transitions and
decisions are diffed against the log), or perception-only (the current detector and layer
estimator re-run on every logged capture pair, and the changes are reported).
"""

from __future__ import annotations

import glob
import json
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from daemon.config import Config, ConfigError, parse_config
from daemon.controller import Controller, Event
from daemon.recorder import FORMAT_VERSION, PROFILE, READABLE_FORMAT_VERSIONS
from daemon.registry import DETECTORS, LAYER_ESTIMATORS, build_plugin
from drivers.replay import ReplayCamera, ReplayClock, ReplayGripper, ReplayLog, ReplayRobot
from states.context import CellContext
from states.machine import State

DECISION_TOPICS = ("/monopick/detections", "/monopick/targets", "/monopick/plan", "/monopick/grasp")
TRANSITION_KEYS = ("from", "to", "event", "source", "cycle", "visit", "cause")


class ReplayError(Exception):
    """A log that cannot be replayed; the message says why."""


@dataclass
class LoadedLog:
    """What a monopick MCAP holds, ready for replay."""

    path: Path
    config: Config
    config_text: str
    metadata: dict[str, dict[str, str]]
    messages: list[tuple[str, str, dict[str, Any]]]
    files: list[Path] = field(default_factory=list)

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [m for t, _, m in self.messages if t == name]


_MAGIC = b"\x89MCAP0\r\n"
_PART_RE = re.compile(r"^(?P<stem>.+)-part(?P<n>\d{3,})$")


def run_key(path: str | Path) -> tuple[Path, int]:
    """(the run's first file, part number) of a possibly rotated log file."""
    p = Path(path)
    m = _PART_RE.match(p.stem)
    if m:
        return p.with_name(m["stem"] + p.suffix), int(m["n"])
    return p, 1


def expand_parts(path: str | Path) -> list[Path]:
    """Every file of the run ``path`` belongs to, in order (one file unless the recorder rotated)."""
    first, _ = run_key(path)
    parts = [(n, q) for q in first.parent.glob(f"{glob.escape(first.stem)}-part*{first.suffix}")
             for k, n in [run_key(q)] if k == first]
    files = [first] if first.exists() else []
    return files + [q for _, q in sorted(parts)] if (files or parts) else [Path(path)]


def _read_one(p: Path) -> tuple[dict[str, dict[str, str]], dict[str, bytes], list[tuple[str, str, dict[str, Any]]]]:
    from mcap.reader import make_reader

    try:
        fh = open(p, "rb")  # noqa: SIM115 - closed below
    except OSError as e:
        raise ReplayError(f"{p}: cannot open ({e.strerror})") from e
    with fh:
        head = fh.read(len(_MAGIC))
        if head != _MAGIC:
            raise ReplayError(f"{p}: not an MCAP file (it does not start with the MCAP magic bytes)")
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - len(_MAGIC)))
        if size < 2 * len(_MAGIC) or fh.read(len(_MAGIC)) != _MAGIC:
            raise ReplayError(f"{p}: the file is unfinished (no summary or footer: the daemon was killed or "
                              f"the file was cut short); run `monopick log recover {p}` and replay the "
                              f"recovered file")
        fh.seek(0)
        try:
            reader = make_reader(fh, validate_crcs=True)  # a flipped byte in an image is corruption too
            header = reader.get_header()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = {a.name: a.data for a in reader.iter_attachments()}
            msgs = []
            topics: set[str] = set()
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                topics.add(channel.topic)
                if channel.message_encoding != "json":
                    continue  # not ours; the monopick check below says so if nothing is
                msgs.append((channel.topic, schema.name if schema else "", json.loads(message.data)))
        except Exception as e:  # noqa: BLE001 - any decoder failure is a bad file, not a crash
            raise ReplayError(f"{p}: the MCAP file is corrupt ({type(e).__name__}: {e}); "
                              f"`monopick log recover {p}` saves what is readable") from e
    ours = sorted(t for t in topics if t.startswith("/monopick/"))
    if header.profile != PROFILE or "monopick" not in metadata or not ours:
        shown = ", ".join(sorted(topics)[:6]) or "none"
        raise ReplayError(f"{p}: not a monopick log (profile {header.profile!r}, topics: {shown})")
    raw = metadata["monopick"].get("format_version", "?")
    try:
        version = int(raw)
    except ValueError:
        version = -1
    if version not in READABLE_FORMAT_VERSIONS:
        raise ReplayError(f"{p}: log format version {raw} cannot be replayed by this build, which reads "
                          f"versions {', '.join(map(str, READABLE_FORMAT_VERSIONS))} (written by "
                          f"monopick-recorder/{FORMAT_VERSION})")
    return metadata, attachments, msgs


def load_log(path: str | Path | Sequence[str | Path]) -> LoadedLog:
    """Read and check a log (all parts of a rotated run, or the files given, in order);
    ReplayError (never a traceback) for bad, foreign, unfinished or old files."""
    paths = expand_parts(path) if isinstance(path, (str, Path)) else [Path(p) for p in path]
    if not paths:
        raise ReplayError("no log files given")
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    msgs: list[tuple[str, str, dict[str, Any]]] = []
    run_id = None
    for p in paths:
        md, att, m = _read_one(p)
        rid = md["monopick"].get("run_id")
        if run_id is not None and rid != run_id:
            raise ReplayError(f"{p}: belongs to another run (run_id {rid}, expected {run_id})")
        run_id = rid
        if not metadata:
            metadata, attachments = md, att
        if msgs:
            m = [x for x in m if x[0] not in _SETUP_TOPICS]  # repeated at each part's start
        msgs.extend(m)
    p0 = paths[0]
    if "config.yaml" not in attachments:
        raise ReplayError(f"{p0}: the log holds no config.yaml attachment")
    text = attachments["config.yaml"].decode()
    try:
        cfg = parse_config(yaml.safe_load(text), source=f"{p0}:config.yaml")
    except (ConfigError, yaml.YAMLError) as e:
        raise ReplayError(f"{p0}: the recorded config no longer validates: {e}") from e
    return LoadedLog(p0, cfg, text, metadata, msgs, paths)


# latched messages the recorder repeats at the start of every rotated part
_SETUP_TOPICS = frozenset({"/camera/calibration", "/scene/table"})


class _MemoryRecorder:
    """Collects what the re-run records, for the diff."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, dict[str, Any]]] = []
        self._lock = threading.Lock()

    def message(self, topic: str, payload: dict[str, Any], *, stamp_s: float | None = None) -> None:
        with self._lock:
            self.messages.append((topic, json.loads(json.dumps(payload, default=str))))

    def image(self, topic: str, frame: Any, *, cycle: int) -> None:
        return None

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [m for t, m in self.messages if t == name]


@dataclass
class Report:
    """The outcome of a replay."""

    identical: bool
    transitions_logged: int
    transitions_replayed: int
    differences: list[dict[str, Any]] = field(default_factory=list)
    divergences: list[dict[str, Any]] = field(default_factory=list)
    final_state: str = ""
    clock_s: float = 0.0  # the recorded run's clock time at its last transition

    def to_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()

    def text(self) -> str:
        head = (f"replay: {'IDENTICAL' if self.identical else 'DIFFERENT'} "
                f"({self.transitions_replayed}/{self.transitions_logged} transitions, final {self.final_state})")
        lines = [head]
        for d in self.differences[:30]:
            lines.append(f"  - {d['what']} #{d['index']}: logged {json.dumps(d['logged'])[:200]}")
            lines.append(f"    {'':{len(d['what'])}}   now    {json.dumps(d['now'])[:200]}")
        if len(self.differences) > 30:
            lines.append(f"  ... {len(self.differences) - 30} more")
        for d in self.divergences[:5]:
            lines.append(f"  device divergence: {json.dumps(d)[:300]}")
        return "\n".join(lines)


def _strip(t: dict[str, Any], with_time: bool) -> dict[str, Any]:
    out = {k: t.get(k) for k in TRANSITION_KEYS if k in t}
    if with_time:
        out["t_clock_s"] = t.get("t_clock_s")
    return out


def replay_exact(path: str | Path | Sequence[str | Path]) -> Report:
    """Re-run the controller on the logged device answers; diff transitions and decisions."""
    log = load_log(path)
    cfg = log.config
    fake_clock = cfg.mode == "sim" and cfg.time_scale == 0
    rlog = ReplayLog.from_messages(log.messages)
    clock = ReplayClock()
    robot, gripper = ReplayRobot(rlog, clock, "robot"), ReplayGripper(rlog, clock, "gripper")
    camera = ReplayCamera(rlog, clock, "camera")
    from daemon.app import make_calib

    cancel = threading.Event()
    rec = _MemoryRecorder()
    max_cycles = int(log.metadata.get("run", {}).get("max_cycles", "0"))
    ctx = CellContext(config=cfg, robot=robot, gripper=gripper, camera=camera,
                      detector=build_plugin(cfg.perception.detector.kind, cfg.perception.detector.options, DETECTORS),
                      layers=build_plugin(cfg.perception.layers.kind, cfg.perception.layers.options, LAYER_ESTIMATORS),
                      calib=make_calib(cfg), clock=clock, cancel=cancel, recorder=rec, max_cycles=max_cycles)
    ctl = Controller(ctx, deadlines=cfg.deadlines_s)
    commands = {int(c["applied"]): Event(c["event"], "external", None, dict(c.get("data") or {}))
                for c in log.topic("/monopick/commands") if "applied" in c}
    ctl.scripted_commands = commands
    from daemon.app import start_devices

    final = State.FAULT
    try:
        start_devices(robot, gripper, camera)
        final = ctl.run(until_rest=True)
    except Exception as e:  # noqa: BLE001 - a start-up that diverges is reported, not raised
        rlog.divergences.append({"why": f"start-up: {e}"})
    logged_t = [_strip(t, fake_clock) for t in log.topic("/monopick/transitions") if t.get("source") != "startup"]
    now_t = [_strip(t, fake_clock) for t in rec.topic("/monopick/transitions")]
    diffs: list[dict[str, Any]] = []
    for i in range(max(len(logged_t), len(now_t))):
        a = logged_t[i] if i < len(logged_t) else None
        b = now_t[i] if i < len(now_t) else None
        if a != b:
            diffs.append({"what": "transition", "index": i, "logged": a, "now": b})
    for topic in DECISION_TOPICS:
        la, lb = log.topic(topic), rec.topic(topic)
        for i in range(max(len(la), len(lb))):
            a = la[i] if i < len(la) else None
            b = lb[i] if i < len(lb) else None
            if a != b:
                diffs.append({"what": topic.rsplit("/", 1)[-1], "index": i, "logged": a, "now": b})
    return Report(identical=not diffs and not rlog.divergences, transitions_logged=len(logged_t),
                  transitions_replayed=len(now_t), differences=diffs, divergences=rlog.divergences,
                  final_state=final.value,
                  clock_s=max((float(t.get("t_clock_s", 0.0)) for t in log.topic("/monopick/transitions")),
                              default=0.0))


# ---------------------------------------------------------------------------- perception only
def capture_pairs(log: LoadedLog) -> list[dict[str, Any]]:
    """Each cycle's two captures: images and the tool poses they were taken at."""
    from drivers.interfaces import Frame
    from perception.geometry import Pose

    # each image is written together with its meta (cycle, stamp, pose), so dropped images
    # cannot shift the pairing
    rlog = ReplayLog.from_messages(log.messages)
    metas = log.topic("/camera/image/meta")
    frames = []
    for img, meta in zip(list(rlog.images), metas, strict=False):
        tp = meta.get("tool_pose")
        frames.append((int(meta.get("cycle", 0)),
                       Frame(img, float(meta.get("t_clock_s", 0.0)), Pose(*tp) if tp else None)))
    by_cycle: dict[int, list[Any]] = {}
    for cyc, fr in frames:
        by_cycle.setdefault(cyc, []).append(fr)
    return [{"cycle": cyc, "frames": frs[:2]} for cyc, frs in sorted(by_cycle.items()) if len(frs) >= 2]


def replay_perception(path: str | Path | Sequence[str | Path], *, config: Config | None = None,
                      moved_px: float = 1.0) -> dict[str, Any]:
    """Re-run detection and layering with the current build (and ``config``'s perception section
    if given) on every logged pair; per cycle: new, lost, moved detections and layer changes."""
    from daemon.app import make_calib
    from states.actions import make_stereo_pair

    log = load_log(path)
    # the recorded cell (calibration, target size) with the perception section under test
    cfg = log.config if config is None else log.config.model_copy(update={"perception": config.perception})
    det = build_plugin(cfg.perception.detector.kind, cfg.perception.detector.options, DETECTORS)
    est = build_plugin(cfg.perception.layers.kind, cfg.perception.layers.options, LAYER_ESTIMATORS)
    calib = make_calib(cfg)
    logged_targets = {int(m["cycle"]): m["targets"] for m in log.topic("/monopick/targets")}
    # a cycle whose detections held no target stopped at Detect (tray empty): compare detections
    logged_dets = {int(m["cycle"]): m["detections"] for m in log.topic("/monopick/detections")}
    cycles = []
    totals = {"cycles": 0, "new": 0, "lost": 0, "moved": 0, "class_changed": 0, "layer_changed": 0,
              "ambiguity_changed": 0}
    for pair in capture_pairs(log):
        fa, fb = pair["frames"]
        dets = det.detect(fa.image)
        if any(d.is_target for d in dets):
            sp = make_stereo_pair(fa, fb, calib, object_height_mm=cfg.target.height_mm)
            now = [t.to_dict() for t in est.estimate(sp, dets, calib)]
        else:
            now = [d.to_dict() for d in dets]  # the live run stops at Detect here
        old = logged_targets.get(pair["cycle"], logged_dets.get(pair["cycle"], []))
        changes = _diff_targets(old, now, moved_px=moved_px)
        totals["cycles"] += 1
        for k in ("new", "lost", "moved", "class_changed", "layer_changed", "ambiguity_changed"):
            totals[k] += len(changes[k])
        cycles.append({"cycle": pair["cycle"], "logged": len(old), "now": len(now), **changes})
    changed = any(totals[k] for k in totals if k != "cycles")
    return {"log": str(log.path), "changed": changed, "totals": totals, "cycles": cycles}


def _diff_targets(old: list[dict[str, Any]], now: list[dict[str, Any]], *, moved_px: float,
                  match_px: float = 12.0) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {"new": [], "lost": [], "moved": [], "class_changed": [],
                                 "layer_changed": [], "ambiguity_changed": []}
    used: set[int] = set()
    for o in old:
        best, best_d = None, match_px
        for j, n in enumerate(now):
            if j in used:
                continue
            d = ((o["centroid_px"][0] - n["centroid_px"][0]) ** 2 + (o["centroid_px"][1] - n["centroid_px"][1]) ** 2) ** 0.5
            if d < best_d:
                best, best_d = j, d
        if best is None:
            out["lost"].append({"centroid_px": o["centroid_px"], "class": o["class"], "layer": o.get("layer")})
            continue
        used.add(best)
        n = now[best]
        if best_d > moved_px:
            out["moved"].append({"from_px": o["centroid_px"], "to_px": n["centroid_px"], "by_px": round(best_d, 2)})
        if o["class"] != n["class"]:
            out["class_changed"].append({"centroid_px": n["centroid_px"], "from": o["class"], "to": n["class"]})
        if o.get("layer") != n.get("layer"):
            out["layer_changed"].append({"centroid_px": n["centroid_px"], "from": o.get("layer"), "to": n.get("layer")})
        if o.get("ambiguous") != n.get("ambiguous"):
            out["ambiguity_changed"].append({"centroid_px": n["centroid_px"], "from": o.get("ambiguous"),
                                             "to": n.get("ambiguous"), "reason": n.get("reason")})
    for j, n in enumerate(now):
        if j not in used:
            out["new"].append({"centroid_px": n["centroid_px"], "class": n["class"], "layer": n.get("layer")})
    return out
