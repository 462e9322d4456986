"""Rotation keeps a long run's files (and the writer's in-memory index) bounded: every part is a
finished file that reads back alone, the parts hold every message once and in order, and
`monopick log info` names the series."""

from __future__ import annotations

import itertools
import json
import random
from pathlib import Path

from mcap.reader import make_reader

from daemon.cli import main
from daemon.config import RecorderSection
from daemon.recorder import Recorder, read_messages
from daemon.replay import expand_parts

ATTACH = {"config.yaml": b"version: 1\n"}
TOPIC = "/monopick/transitions"


def _pad(i: int, n: int) -> str:
    """``n`` characters that do not compress away (the files' size is what rotates)."""
    return random.Random(i).randbytes(n // 2).hex()


def _summary(p: Path):
    with open(p, "rb") as fh:
        r = make_reader(fh)
        return r.get_summary(), {m.name: m.metadata for m in r.iter_metadata()}, \
            {a.name for a in r.iter_attachments()}


def _check_parts(files: list[Path], n: int) -> list[list[int]]:
    """Every part finished and readable alone; together every message once, in order."""
    assert files == expand_parts(files[0])  # the series is found from its first file
    per_part, run_ids = [], set()
    for k, p in enumerate(files, start=1):
        summary, md, names = _summary(p)
        assert summary is not None, f"{p.name} has no summary: not finished"
        assert md["monopick"]["part"] == str(k) and names == set(ATTACH)
        run_ids.add(md["monopick"]["run_id"])
        per_part.append([m["i"] for t, _, m in read_messages(p) if t == TOPIC])
    assert len(run_ids) == 1
    assert list(itertools.chain(*per_part)) == list(range(n))
    return per_part


def test_size_rotation_bounds_each_file_and_loses_nothing(tmp_path):
    rec = Recorder(tmp_path / "r.mcap", rotate_mb=0.02, chunk_size_bytes=4096)
    rec.open(metadata={"run": {"seed": "0"}}, attachments=ATTACH)
    for i in range(400):  # ~0.4 KB compressed a message: ~50 messages per 20 KB part
        rec.message(TOPIC, {"i": i, "pad": _pad(i, 800)})
    stats = rec.close()
    files = rec.files
    assert len(files) >= 4 and [str(f) for f in files] == stats.files
    _check_parts(files, 400)
    for p in files[:-1]:
        # a part ends at most a chunk (plus its index and the part's own setup) past the size
        assert p.stat().st_size <= 20_000 + 4096 + 4096


def test_time_rotation_bounds_the_chunks_a_file_indexes(tmp_path):
    ticks = itertools.count()  # one second per look at the clock: rotate_s=10 is ~every 10 messages
    rec = Recorder(tmp_path / "r.mcap", rotate_s=10, chunk_size_bytes=4096,
                   clock=lambda: float(next(ticks)))
    rec.open(attachments=ATTACH)
    for i in range(45):  # ~1.6 KB a message: a 4 KB chunk closes every 3 messages
        rec.message(TOPIC, {"i": i, "pad": _pad(i, 1600)})
    rec.close()
    per_part = _check_parts(rec.files, 45)
    assert len(per_part) >= 4 and max(len(p) for p in per_part) <= 10
    for p in rec.files:
        summary, _, _ = _summary(p)
        # the chunk index the writer held for a file (and wrote at its end) is one file's worth,
        # not the run's (15 chunks)
        assert len(summary.chunk_indexes) <= 4


def test_log_info_names_the_series_and_totals_the_parts(tmp_path, capsys):
    rec = Recorder(tmp_path / "run.mcap", rotate_mb=0.01, chunk_size_bytes=4096)
    rec.open(attachments=ATTACH)
    for i in range(120):
        rec.message(TOPIC, {"i": i, "pad": _pad(i, 600)})
    rec.close()
    files = rec.files
    assert len(files) >= 3
    assert main(["log", "info", str(files[1])]) == 0
    out = capsys.readouterr().out
    assert f"part 2 of a rotated run ({rec.run_id})" in out
    assert ", ".join(f.name for f in files) in out
    assert main(["log", "info", *map(str, files)]) == 0
    out = capsys.readouterr().out
    total = sum(len(read_messages(f)) for f in files)
    assert f"run {rec.run_id}: {len(files)} files, {total} messages, all complete" in out
    assert main(["log", "info", "--json", *map(str, files)]) == 0
    infos = json.loads(capsys.readouterr().out)
    assert [i["run"]["part"] for i in infos] == list(range(1, len(files) + 1))
    assert all(i["complete"] and i["run"]["parts"] == [str(f) for f in files] for i in infos)


def test_log_info_of_a_single_file_run(tmp_path, capsys):
    rec = Recorder(tmp_path / "one.mcap")
    rec.open(attachments=ATTACH)
    rec.message(TOPIC, {"i": 0})
    rec.close()
    assert main(["log", "info", str(rec.files[0])]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "rotated" not in out


def test_a_service_config_rotates_unless_told_not_to(tmp_path):
    # the config's defaults bound a file by time and size (the index of one file per run grows
    # for as long as the daemon runs); null switches rotation off
    on = Recorder.from_config(tmp_path / "a.mcap", RecorderSection())
    off = Recorder.from_config(tmp_path / "b.mcap", RecorderSection(rotate_mb=None, rotate_s=None))
    assert on.rotate_s is not None and on.rotate_bytes is not None
    assert off.rotate_s is None and off.rotate_bytes is None
