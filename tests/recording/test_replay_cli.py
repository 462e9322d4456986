"""`monopick replay`: a demo log replays identically; a changed perception threshold shows up
in the perception-only report; bad input is refused by name (exit 2, no traceback)."""

from __future__ import annotations

import json
import shutil

import pytest
import yaml
from mcap.writer import Writer

from daemon.cli import main
from tests.recording.conftest import ROOT


def test_demo_log_replays_identically(demo_log, capsys):
    assert main(["replay", str(demo_log)]) == 0
    out = capsys.readouterr().out
    assert "IDENTICAL" in out and "transition" not in out.split("IDENTICAL")[0]  # the report only


def test_replay_json_report(demo_log, capsys):
    assert main(["replay", str(demo_log), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical"] and r["report"]["transitions_logged"] == r["report"]["transitions_replayed"] > 10
    assert r["sim_s"] > 0 and r["wall_s"] > 0


def test_perception_only_is_unchanged_with_the_recorded_build(demo_log, capsys):
    assert main(["replay", str(demo_log), "--perception-only"]) == 0
    assert "unchanged over 3 cycle(s)" in capsys.readouterr().out


def test_perception_only_reports_a_tightened_snap_band(demo_log, tmp_path, capsys):
    data = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    data["perception"]["layers"]["options"] = {"max_offset_mm": 0.3}
    cfg = tmp_path / "tight.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["replay", str(demo_log), "--perception-only", "--config", str(cfg), "--json"]) == 1
    r = json.loads(capsys.readouterr().out)["report"]
    assert r["changed"] and r["totals"]["layer_changed"] > 0 and r["totals"]["ambiguity_changed"] > 0
    change = next(c for c in r["cycles"] if c["ambiguity_changed"])["ambiguity_changed"][0]
    assert change["from"] is False and change["to"] is True and "band 0.3 mm" in change["reason"]


def _foreign(path):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="someone-else")
        sid = w.register_schema(name="std_msgs/String", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/chatter", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, data=b'{"data": "hi"}', publish_time=1)
        w.finish()


def _old_version(demo_log, path, version):
    """The demo log with another format version in its monopick metadata."""
    from daemon.recorder import read_stream

    s = read_stream(demo_log)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile=s.profile, library=s.library)
        ids = {i: w.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data) for i, sc in s.schemas.items()}
        ch = {i: w.register_channel(topic=c.topic, message_encoding=c.message_encoding, schema_id=ids[c.schema_id])
              for i, c in s.channels.items()}
        for m in s.metadata:
            md = dict(m.metadata)
            if m.name == "monopick":
                md["format_version"] = version
            w.add_metadata(m.name, md)
        for a in s.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name, media_type=a.media_type,
                             data=a.data)
        for m in s.messages:
            w.add_message(channel_id=ch[m.channel_id], log_time=m.log_time, data=m.data, publish_time=m.publish_time,
                          sequence=m.sequence)
        w.finish()


def _truncated(demo_log, path):
    data = demo_log.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _corrupt(demo_log, path):
    data = bytearray(demo_log.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 4096] = b"\xff" * 4096
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(("make", "message"), [
    (lambda d, p: _truncated(d, p), "unfinished"),
    (lambda d, p: _corrupt(d, p), "corrupt"),
    (lambda d, p: _foreign(p), "not a monopick log"),
    (lambda d, p: _old_version(d, p, "0"), "format version 0 cannot be replayed"),
    (lambda d, p: p.write_bytes(b"hello, not a log\n" * 10), "not an MCAP file"),
], ids=["truncated", "corrupt", "foreign", "older-version", "not-mcap"])
def test_bad_input_is_refused_by_name_with_exit_2(demo_log, tmp_path, capsys, make, message):
    bad = tmp_path / "bad.mcap"
    make(demo_log, bad)
    assert main(["replay", str(bad)]) == 2
    out = capsys.readouterr()
    assert message in out.out + out.err
    assert "Traceback" not in out.out + out.err


def test_missing_path_is_exit_2(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_a_folder_replays_in_parallel_with_a_summary_table(demo_log, tmp_path, capsys):
    shutil.copy(demo_log, tmp_path / "a.mcap")
    shutil.copy(demo_log, tmp_path / "b.mcap")
    (tmp_path / "c.mcap").write_bytes(b"junk")
    assert main(["replay", str(tmp_path), "--jobs", "2"]) == 2  # one unreadable log
    out = capsys.readouterr()
    table = out.out[out.out.index("log "):]
    assert "a.mcap" in table and "b.mcap" in table and "UNREADABLE" in table
    assert "3 run(s): 2 identical, 0 different, 1 unreadable" in table
    assert "replay" in out.err  # the progress bar


def test_ray_runs_the_jobs_on_a_local_instance(demo_log, tmp_path, capsys):
    pytest.importorskip("ray")
    shutil.copy(demo_log, tmp_path / "a.mcap")
    shutil.copy(demo_log, tmp_path / "b.mcap")
    assert main(["replay", str(tmp_path), "--ray-address", "local"]) == 0
    assert "2 run(s): 2 identical" in capsys.readouterr().out


def test_ray_address_without_ray_says_how_to_install(demo_log, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray":
            raise ImportError("no ray")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert main(["replay", str(demo_log), "--ray-address", "local"]) == 2
    assert "monopick[ray]" in capsys.readouterr().err


