"""The layer stage's helper process (perception/helper.py): the same results as inline, and every
way it can fail (killed, hung, stale, an error in the work, its caller gone) ends with the work
done in the caller and the helper restarted, never a wrong or missing result."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import perception.fusion as fusion
from perception.bench import sim_cases
from perception.fusion import FusedLayerEstimator, FusedOptions, prepare_images
from perception.helper import ARENA_BYTES, Helper, Slot

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def own_helper(monkeypatch):
    """A helper of the test's own (short restart back-off), used by the estimator too."""
    h = Helper(timeout_s=5.0, restart_s=0.2)
    monkeypatch.setattr(fusion, "helper", lambda: h)
    assert h.wait_ready(60.0), h.drain_events()
    yield h
    h.close()


@pytest.fixture(scope="module")
def cases():
    return sim_cases(3, 5)


@pytest.fixture(scope="module")
def detections(cases):
    from perception.rcnn import RcnnDetector

    det = RcnnDetector()
    return [det.detect(c.pair.image_a) for c in cases]


def _inline(cases, detections):
    est = FusedLayerEstimator(FusedOptions(offload="inline"))
    return [[t.to_dict() for t in est.estimate(c.pair, d)] for c, d in zip(cases, detections, strict=True)]


def _run(est, cases, detections, between=None):
    out = []
    for c, d in zip(cases, detections, strict=True):
        est.prepare(c.pair)
        if between is not None:
            between()
        out.append([t.to_dict() for t in est.estimate(c.pair, d)])
    return out


def _same(a, b):
    """Field by field, NaN equal to NaN (to_dict rounds nothing away that differs)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def test_the_helper_gives_the_same_targets_as_inline(own_helper, cases, detections):
    est = FusedLayerEstimator()
    got = _run(est, cases, detections)
    assert own_helper.calls_remote == 2 * len(cases) and own_helper.calls_inline == 0
    assert sum(len(t) for t in got) >= 6 and any(t["layer"] for ts in got for t in ts)
    assert _same(got, _inline(cases, detections))


def test_prepare_in_the_helper_equals_prepare_here(own_helper, cases):
    c = cases[0]
    opt = FusedOptions()
    call = own_helper.call(prepare_images, c.pair, opt, keep="prep", reply=fusion._for_caller, fallback=lambda: None)
    remote = call.result()
    assert call.served
    here = prepare_images(c.pair, opt)
    assert remote.blur is None  # the blur check's filters stay in the helper
    for a, b in zip(remote.grays, here.grays, strict=True):
        assert a.dtype == b.dtype and a.flags.writeable and np.array_equal(a, b)
    assert np.array_equal(remote.rect.r_a, here.rect.r_a) and remote.rect.baseline_mm == here.rect.baseline_mm


def test_a_killed_helper_means_inline_work_then_a_restart(own_helper, cases, detections):
    est = FusedLayerEstimator()
    killed = []

    def kill_once():
        if not killed:
            killed.append(own_helper.pid)
            os.kill(own_helper.pid, signal.SIGKILL)

    got = _run(est, cases, detections, between=kill_once)
    assert _same(got, _inline(cases, detections))
    events = own_helper.drain_events()
    assert any(e["event"] == "helper_failed" and e["pid"] == killed[0] for e in events), events
    assert own_helper.wait_ready(60.0)
    assert own_helper.pid != killed[0]
    assert _same(_run(est, cases[:1], detections[:1]), _inline(cases[:1], detections[:1]))


def test_a_hung_helper_times_out_is_killed_and_the_work_runs_here(own_helper, cases, detections):
    est = FusedLayerEstimator(FusedOptions(offload_timeout_s=0.3))
    stopped = []

    def stop_once():
        if not stopped:
            stopped.append(own_helper.pid)
            os.kill(own_helper.pid, signal.SIGSTOP)

    t0 = time.monotonic()
    got = _run(est, cases[:1], detections[:1], between=stop_once)
    assert time.monotonic() - t0 < 5.0
    assert _same(got, _inline(cases[:1], detections[:1]))
    events = own_helper.drain_events()
    assert any(e["event"] == "helper_failed" and "no reply within 0.3 s" in e["reason"] for e in events), events
    with pytest.raises(ProcessLookupError):  # killed, not left stopped
        for _ in range(100):
            os.kill(stopped[0], 0)
            time.sleep(0.05)


def test_an_error_in_the_work_is_raised_here_and_the_helper_stays(own_helper):
    pid = own_helper.pid
    with pytest.raises(ValueError, match="math domain error"):
        own_helper.call(math.sqrt, -1.0, fallback=lambda: 0.0).result()
    assert own_helper.call(math.sqrt, 4.0, fallback=lambda: -1.0).result() == 2.0
    assert own_helper.pid == pid and not any(e["event"] == "helper_failed" for e in own_helper.drain_events())


def test_a_stale_slot_runs_the_work_here(own_helper):
    first = own_helper.call(abs, -3, keep="x", fallback=lambda: None)
    assert first.result() == 3 and first.served
    assert own_helper.call(abs, Slot("x", first.seq), fallback=lambda: None).result() == 3
    own_helper.call(abs, -5, keep="x", fallback=lambda: None).result()  # replaces it
    late = own_helper.call(abs, Slot("x", first.seq), fallback=lambda: "here")
    assert late.result() == "here" and not late.served


def test_arrays_larger_than_the_shared_memory_travel_in_the_frame(own_helper):
    n = ARENA_BYTES // 8  # float64: twice the reply half
    call = own_helper.call(np.ones, n, fallback=lambda: None)
    out = call.result()
    assert call.served and out.shape == (n,) and out.dtype == np.float64 and out.sum() == n


def test_a_request_left_unanswered_is_taken_before_the_next(own_helper):
    a = own_helper.call(abs, -7, fallback=lambda: None)
    b = own_helper.call(abs, -8, fallback=lambda: None)  # a's reply is read first
    assert b.result() == 8 and a.result() == 7


def test_before_the_helper_is_ready_the_work_runs_here(cases, detections):
    h = Helper(restart_s=0.2)
    try:
        call = h.call(math.sqrt, 9.0, fallback=lambda: "here")  # starts it, does not wait
        assert call.result() == "here" and not call.served
        assert h.calls_inline == 1 and h.pid is not None
    finally:
        h.close()
    assert h.pid is None


def test_the_helper_exits_when_its_caller_is_killed():
    code = textwrap.dedent("""
        import os, signal, sys
        from perception.helper import Helper
        h = Helper()
        assert h.wait_ready(60.0)
        print(h.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    pid = int(p.stdout.split()[0])
    for _ in range(100):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the helper outlived its caller")


def test_inline_offload_starts_no_helper(monkeypatch, cases, detections):
    def no_helper():
        raise AssertionError("offload: inline must not use the helper")

    monkeypatch.setattr(fusion, "helper", no_helper)
    est = FusedLayerEstimator(FusedOptions(offload="inline"))
    assert not est.warm_up() and est.helper_events() == []
    assert _same(_run(est, cases[:1], detections[:1]), _inline(cases[:1], detections[:1]))


def test_the_bench_times_production_with_and_without_its_helper():
    from perception.bench import default_chains, format_report, run_bench, synthetic_cases

    chains = default_chains(detections="truth", reference=(), inline=True)
    assert [c.name for c in chains] == ["production", "production-inline"]
    rep = run_bench(synthetic_cases(2, 3), chains, repeats=1, stage_detail=False)
    a, b = rep["chains"]["production"], rep["chains"]["production-inline"]
    assert a["targets"] == b["targets"] > 0
    assert (a["decided"], a["wrong"], a["ambiguous"]) == (b["decided"], b["wrong"], b["ambiguous"])
    assert a["raw_depth_err_mm"] == b["raw_depth_err_mm"]
    assert a["time_ms"]["total_cpu"]["median"] > 0
    assert "speed-up vs production-inline" in format_report(rep)


def test_a_caller_killed_before_the_helper_is_ready_leaves_no_traceback():
    code = textwrap.dedent("""
        import os, signal
        from perception.helper import Helper
        h = Helper()
        h.start()  # no waiting: killed while the helper imports
        print(h.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    # the helper keeps the inherited stderr open: run() returns once the helper has exited too
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == -signal.SIGKILL
    assert int(p.stdout.split()[0]) > 0
    assert "Traceback" not in p.stderr, p.stderr
