"""What a long run keeps in memory stops at its bound: the controller's transitions and cycle
times, the sim cell's events, the R3 emulator's request lines (bounds made small here so that a
three-cycle run passes them)."""

from __future__ import annotations

import pytest

import daemon.app as app
import daemon.controller as controller_mod
import drivers.sim.cell as cell_mod
import drivers.sim.melfa_emulator as melfa_mod
from daemon.recorder import read_messages
from tests.integration.conftest import sim_config


@pytest.mark.slow  # a four-cycle run through the serial emulators (~5-20 s)
def test_a_run_keeps_only_the_latest_of_its_histories(tmp_path, monkeypatch):
    monkeypatch.setattr(controller_mod, "TRANSITIONS_KEPT", 7)
    monkeypatch.setattr(controller_mod, "CYCLE_TIMES_KEPT", 2)
    monkeypatch.setattr(cell_mod, "EVENTS_KEPT", 6)
    monkeypatch.setattr(melfa_mod, "RECEIVED_KEPT", 5)
    seen: dict[str, object] = {}
    cfg = sim_config(sim={"world": {"min_objects": 5, "max_objects": 6, "target_fraction": 0.7,
                                    "attempts_per_object": 300}})

    build = app.build_devices

    def capture(*a, **kw):
        seen["devices"] = devices = build(*a, **kw)
        return devices

    monkeypatch.setattr(app, "build_devices", capture)
    res = app.run_cell(cfg, seed=1, log_dir=tmp_path, max_cycles=4,
                       controller_hook=lambda c: seen.setdefault("controller", c))
    c, devices = seen["controller"], seen["devices"]
    assert res.summary["placed"] >= 3  # more cycle times than kept were appended
    assert len(c.ctx.counters.cycle_times_s) == 2
    logged = [m for t, _, m in read_messages(res.log_path) if t == "/monopick/transitions"]
    assert len(logged) > 7 and res.transitions == logged[-7:]  # the latest, and the log has all
    events = devices.sim_cell.events
    assert len(events) == 6 and events[-1].seq > 6
    received = devices.extras[0].robot_emulator.received
    assert 5 <= len(received) <= 10 and received[-1].startswith("1;")
