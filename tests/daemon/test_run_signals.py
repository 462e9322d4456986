"""`monopick run` under SIGTERM: the cycle under way finishes (a held part is placed), the cell
stops, the log is closed, exit 0; a second signal stops at once. A real process and a real
signal, sent by the process to itself when the controller enters Lift; the loop then waits
until the signal has been acted on, so the moment is exact (no race with a fake clock)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

LAUNCHER = r"""
import os, signal, sys, time
import daemon.app as app
N = int(sys.argv[1])
orig = app.run_cell

def run_cell(*a, controller_hook=None, **kw):
    def hook(c):
        if controller_hook is not None:
            controller_hook(c)
        prev = c.on_transition
        fired = []

        def on_transition(rec):
            if prev is not None:
                prev(rec)
            if rec.get("to") == "lift" and not fired:
                fired.append(1)
                for _ in range(N):
                    os.kill(os.getpid(), signal.SIGTERM)
                t0 = time.monotonic()  # until the handler's thread has reached the controller
                while time.monotonic() - t0 < 20 and not (c._finishing if N == 1 else c.ctx.cancel.is_set()):
                    time.sleep(0.005)
        c.on_transition = on_transition
    return orig(*a, controller_hook=hook, **kw)

app.run_cell = run_cell
from daemon.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _run(tmp_path: Path, signals: int) -> tuple[int, str, list[tuple[str, str]], dict]:
    cmd = [sys.executable, "-c", LAUNCHER, str(signals), "run", "--config", str(ROOT / "config" / "sim.yaml"),
           "--seed", "3", "--log-dir", str(tmp_path), "--summary-json", str(tmp_path / "s.json")]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    events = [json.loads(x) for x in (p.stdout + p.stderr).splitlines() if x.startswith("{")]
    moves = [(e["from"], e["to"]) for e in events if e.get("event") == "transition"]
    assert any(e.get("event") == "terminate" for e in events), p.stdout[-3000:] + p.stderr[-2000:]
    i = moves.index(("pinch", "lift"))
    return p.returncode, p.stdout + p.stderr, moves[i + 1:], json.loads((tmp_path / "s.json").read_text())


def _mcap_summary(tmp_path: Path) -> dict:
    from mcap.reader import make_reader

    (mcap,) = tmp_path.glob("*.mcap")
    with open(mcap, "rb") as fh:
        msgs = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/monopick/summary"])]
    assert msgs, "the log was not closed (no summary)"
    return msgs[-1]


def test_sigterm_during_lift_places_the_part_then_stops_and_exits_0(tmp_path):
    rc, out, after, s = _run(tmp_path, 1)
    assert rc == 0, out[-3000:]
    assert after[:2] == [("lift", "place"), ("place", "home")], after  # the held part was placed
    assert after[-1] == ("home", "stopped") and ("home", "capture") not in after  # and no new cycle
    assert s["final_state"] == "stopped" and s["placed"] == 1 and s.get("drops", 0) == 0
    assert _mcap_summary(tmp_path)["final_state"] == "stopped"


def test_a_second_sigterm_stops_at_once_with_the_log_closed(tmp_path):
    rc, out, after, s = _run(tmp_path, 2)
    assert rc == 0, out[-3000:]
    assert after == [("lift", "stopped")], after  # the lift is stopped where it is
    assert s["final_state"] == "stopped" and s.get("drops", 0) == 0  # the part stays gripped
    assert _mcap_summary(tmp_path)["final_state"] == "stopped"
