"""`monopick log recover FILE [-o OUT]` and `monopick log info FILE...`.

A daemon killed mid-run (SIGKILL, power loss) leaves an MCAP file without its summary and
index: it still reads up to its last complete chunk with a streaming reader, but indexed readers
(Foxglove, `mcap` tools) want a finished file. ``recover`` reads what is there and rewrites a
complete, indexed copy; nothing past the last complete chunk can be saved (at most the
recorder's flush interval).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class RecoverError(Exception):
    """The file cannot be recovered (not an MCAP file at all); the message says why."""


@dataclass
class RecoverReport:
    """What ``recover_file`` did."""

    source: str
    output: str
    messages: int
    channels: int
    attachments: int
    metadata: int
    was_complete: bool
    stopped_because: str
    last_log_time_ns: int

    def text(self) -> str:
        state = "was already complete" if self.was_complete else f"was cut short ({self.stopped_because})"
        return (f"{self.source}: {state}; wrote {self.output}: {self.messages} messages on {self.channels} "
                f"channels, {self.attachments} attachments, {self.metadata} metadata records")


def default_output(src: Path) -> Path:
    """``run.mcap`` -> ``run.recovered.mcap``."""
    return src.with_name(f"{src.stem}.recovered{src.suffix}")


def recover_file(src: str | Path, out: str | Path | None = None) -> RecoverReport:
    """Rewrite everything readable in ``src`` as a complete, indexed MCAP file at ``out``."""
    from mcap.writer import CompressionType, Writer

    from daemon.recorder import read_stream

    src = Path(src)
    dst = Path(out) if out else default_output(src)
    if dst.resolve() == src.resolve():
        raise RecoverError(f"{src}: the output must be another file")
    try:
        s = read_stream(src)
    except OSError as e:
        raise RecoverError(f"{src}: cannot open ({e.strerror})") from e
    if not s.profile and not s.schemas and not s.messages:
        raise RecoverError(f"{src}: not an MCAP file, or nothing readable in it ({s.error or 'empty'})")
    with open(dst, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile=s.profile, library=s.library or "monopick-recover")
        schema_ids: dict[int, int] = {}
        for sid, sc in sorted(s.schemas.items()):
            schema_ids[sid] = w.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
        chan_ids: dict[int, int] = {}
        for cid, ch in sorted(s.channels.items()):
            chan_ids[cid] = w.register_channel(topic=ch.topic, message_encoding=ch.message_encoding,
                                               schema_id=schema_ids.get(ch.schema_id, 0),
                                               metadata=dict(ch.metadata))
        for md in s.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("recovery", {"source": src.name, "was_complete": str(s.complete),
                                    "stopped_because": s.error or ""})
        for a in s.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                             media_type=a.media_type, data=a.data)
        n = 0
        last = 0
        for m in sorted(s.messages, key=lambda m: (m.log_time, m.sequence)):
            if m.channel_id not in chan_ids:
                continue  # its channel record was in the lost tail
            w.add_message(channel_id=chan_ids[m.channel_id], log_time=m.log_time, data=m.data,
                          publish_time=m.publish_time, sequence=m.sequence)
            n += 1
            last = max(last, m.log_time)
        w.finish()
    return RecoverReport(str(src), str(dst), n, len(chan_ids), len(s.attachments), len(s.metadata),
                         s.complete, s.error, last)


def log_info(path: str | Path) -> dict[str, Any]:
    """Topics (with schema names and message counts), metadata and attachments of a file."""
    from daemon.recorder import read_stream

    s = read_stream(path)
    counts: Counter[int] = Counter(m.channel_id for m in s.messages)
    topics = {}
    for cid, ch in s.channels.items():
        sc = s.schemas.get(ch.schema_id)
        topics[ch.topic] = {"schema": sc.name if sc else "", "messages": counts.get(cid, 0)}
    metadata = {m.name: dict(m.metadata) for m in s.metadata}
    return {"file": str(path), "profile": s.profile, "complete": s.complete, "stopped_because": s.error,
            "messages": len(s.messages), "topics": topics, "metadata": metadata,
            "attachments": [a.name for a in s.attachments], "run": _run_of(Path(path), metadata)}


def _run_of(path: Path, metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """Which run a file belongs to and its part: a rotated run is a series of files, each
    readable alone, found next to each other (``<stem>.mcap``, ``<stem>-part002.mcap`` ...)."""
    from daemon.replay import expand_parts

    md = metadata.get("monopick", {})
    parts = [str(p) for p in expand_parts(path)] if path.exists() else [str(path)]
    return {"run_id": md.get("run_id", ""), "part": int(md.get("part", "1") or 1), "parts": parts}


def cmd_recover(args: argparse.Namespace) -> int:
    src = Path(args.file)
    if not src.is_file():
        print(f"{src}: no such file", file=sys.stderr)
        return 2
    try:
        rep = recover_file(src, args.output)
    except RecoverError as e:
        print(str(e), file=sys.stderr)
        return 2
    print(rep.text())
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import json

    srcs = [Path(f) for f in args.file]
    missing = [s for s in srcs if not s.is_file()]
    for src in missing:
        print(f"{src}: no such file", file=sys.stderr)
    if missing:
        return 2
    infos = [log_info(src) for src in srcs]
    if args.json:
        print(json.dumps(infos[0] if len(infos) == 1 else infos, indent=1))
        return 0
    for src, info in zip(srcs, infos, strict=True):
        _print_info(src, info)
    runs: dict[str, list[dict[str, Any]]] = {}
    for info in infos:
        runs.setdefault(info["run"]["run_id"], []).append(info)
    for run_id, group in runs.items():
        if len(group) > 1:  # the parts of one rotated run given together: its totals
            state = "all complete" if all(i["complete"] for i in group) else "NOT all finished"
            print(f"run {run_id}: {len(group)} files, {sum(i['messages'] for i in group)} messages, {state}")
    return 0


def _print_info(src: Path, info: dict[str, Any]) -> None:
    state = "complete" if info["complete"] else f"NOT finished ({info['stopped_because'] or 'no footer'})"
    print(f"{src}: profile {info['profile']!r}, {info['messages']} messages, {state}")
    run = info["run"]
    if len(run["parts"]) > 1:
        print(f"  part {run['part']} of a rotated run ({run['run_id']}): "
              + ", ".join(Path(p).name for p in run["parts"]))
    for t, v in sorted(info["topics"].items()):
        print(f"  {t:<28} {v['schema']:<30} {v['messages']:>7}")
    if info["attachments"]:
        print("  attachments: " + ", ".join(info["attachments"]))


def register(sub: Any) -> None:
    """Add `log recover` and `log info`."""
    p = sub.add_parser("log", help="inspect or repair MCAP logs")
    lsub = p.add_subparsers(dest="log_command", required=True)
    r = lsub.add_parser("recover", help="rewrite a crashed (unfinished) log as a complete, indexed file")
    r.add_argument("file")
    r.add_argument("-o", "--output", help="where to write (default FILE.recovered.mcap)")
    r.set_defaults(func=cmd_recover)
    i = lsub.add_parser("info", help="topics, schemas and message counts of a log (or of the parts of a rotated run)")
    i.add_argument("file", nargs="+", help="MCAP file(s); a part of a rotated run also names the run's other parts")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)
