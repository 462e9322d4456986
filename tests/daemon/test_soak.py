"""The soak runner's report: growth after the warm-up, the RSS slope, the MCAP files, the
tracemalloc growth sites; and a short real soak on the simulated cell."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import pytest
import yaml

from daemon.replay import expand_parts
from daemon.soak import RSS_GROWTH_LIMIT_MB, Sample, SoakReport, format_report, main, trace_growth

ROOT = Path(__file__).resolve().parents[2]


def _report(rss: list[float], *, every: int = 10, warmup: int = 20) -> SoakReport:
    samples = [Sample(i * every, float(i), mb, 7, 5, 2, i, 0) for i, mb in enumerate(rss)]
    return SoakReport(cycles=samples[-1].cycle, wall_s=1.0, trays=1, placed=0, picks_attempted=0,
                      picks_held=0, faults=[], warmup_cycles=warmup, samples=samples)


def test_growth_and_slope_are_measured_after_the_warm_up():
    # 100 MB of warm-up (caches filling), then 20 KB per cycle for 400 cycles: 7.8 MB
    r = _report([100.0, 150.0, 200.0] + [200.0 + 10 * k * 20 / 1024 for k in range(1, 41)])
    assert r.growth()["rss_mb"] == pytest.approx(400 * 20 / 1024, abs=0.05)
    sl = r.slopes_kb_per_cycle()
    assert sl["overall"] == pytest.approx(20.0, rel=0.05)  # a leak: the same slope throughout
    assert [i["kb_per_cycle"] for i in sl["intervals"]] == pytest.approx([20.0] * 4, rel=0.05)
    # under the 10 MB goal over 400 cycles, though a service would grow 200 MB in 10,000:
    # the slope is what tells
    assert r.growth()["rss_mb"] < RSS_GROWTH_LIMIT_MB and r.ok()


def test_a_filling_cache_shows_a_falling_slope_and_a_flat_run_passes():
    filling = _report([200.0 + 10 * (1 - 0.9 ** k) for k in range(40)])
    s = [i["kb_per_cycle"] for i in filling.slopes_kb_per_cycle()["intervals"]]
    assert s == sorted(s, reverse=True) and s[-1] < s[0] / 3
    flat = _report([210.0] * 30)
    assert flat.growth()["rss_mb"] == 0 and flat.slopes_kb_per_cycle()["overall"] == 0 and flat.ok()
    leaky = _report([210.0 + k for k in range(30)])  # +1 MB per sample: 27 MB after the warm-up
    assert not leaky.ok() and "NOT MET" in format_report(leaky)


def test_the_helper_process_growth_counts_and_a_restart_starts_it_afresh():
    r = _report([210.0] * 30)
    for i, s in enumerate(r.samples):  # the daemon flat, its helper +0.5 MB a sample
        s.helper_pid, s.helper_rss_mb = 4242, 60.0 + 0.5 * i
    assert r.growth()["helper_rss_mb"] == pytest.approx(13.5) and not r.ok()
    assert "helper process +13.5 MB" in format_report(r)
    for s in r.samples[20:]:  # restarted at sample 20 (after a failure): its own growth only
        s.helper_pid, s.helper_rss_mb = 4343, 58.0
    assert r.growth()["helper_rss_mb"] == 0.0 and r.ok()


def _hold(n: int) -> list[bytes]:
    return [bytes(1000) for _ in range(n)]  # the growth site the trace must name


def test_trace_growth_names_the_project_line_that_holds_the_memory():
    tracemalloc.start(8)
    try:
        before = tracemalloc.take_snapshot()
        held = _hold(2000)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    top = trace_growth(before, after, 3)[0]
    assert top["site"].startswith("tests/daemon/test_soak.py:") and top["kb"] >= 2000 * 1000 / 1024
    assert len(held) == 2000


@pytest.mark.slow  # ~5-10 s: the serial emulators and the first renders
def test_a_short_soak_reports_samples_and_the_rotated_files(tmp_path, capsys):
    data = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    data["sim"]["world"].update({"min_objects": 4, "max_objects": 5, "attempts_per_object": 300})
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "soak.json"
    rc = main(["--cycles", "2", "--sample-every", "1", "--warmup", "1", "--config", str(cfg),
               "--log-dir", str(tmp_path / "logs"), "--rotate-mb", "0.05", "--json", str(out), "--quiet"])
    rep = json.loads(out.read_text())
    assert rep["cycles"] >= 2 and rep["faults"] == [] and rc == (0 if rep["ok"] else 1)
    assert [s["cycle"] for s in rep["samples"]] == list(range(rep["cycles"] + 1))  # every cycle
    assert all(s["fds"] > 0 and s["threads"] >= 1 and s["rss_mb"] > 0 for s in rep["samples"])
    assert rep["samples"][-1]["helper_pid"] > 0 and rep["samples"][-1]["helper_rss_mb"] > 20
    files = expand_parts(next((tmp_path / "logs").glob("*-part002.mcap")))
    assert len(files) >= 2 and [f["name"] for f in rep["log_files"]] == [f.name for f in files]
    seen = [s["mcap_files"] for s in rep["samples"]]  # rotated while it ran (and maybe at close)
    assert seen == sorted(seen) and 2 <= seen[-1] <= len(files)
    held = rep["samples"][-1]["held"]
    assert held["transitions"] > 0 and held["textures"] > 0 and held["r3_received"] > 0
    assert rep["drivers"] == "sim-serial/sim-serial/sim" and "rotate_mb=0.05" in rep["rotation"]
    text = capsys.readouterr().out
    assert f"MCAP files {len(files)}" in text and "RSS slope" in text
