"""`python -m daemon.soak --cycles 1000`: the daemon on the simulated cell for many cycles.

One run (one controller, one recorder, one set of devices: what a service does for days), trays
refilled with ``SimCell.new_tray()`` when one is done, a fault answered by ``reset`` then
``start`` (and counted). Every ``--sample-every`` cycles the process's resident memory, open file
descriptors and thread count are sampled (``/proc/self``); the report shows them over time and
the growth after the warm-up. The goal: flat (RSS growth < 10 MB after warm-up, no fd or thread
growth, no fault). Exit status 0 when the goal is met, 1 otherwise.

Besides the end-to-end growth the report gives the least-squares RSS slope after the warm-up
(overall and per quarter: a cache that is still filling shows as a falling slope, a leak as a
constant one), the MCAP files the recorder wrote (rotation), and with ``--trace N`` the N code
sites whose live Python allocations grew most between the end of the warm-up and the end
(tracemalloc; it slows the run down, use it on a short one).

The figures go to docs/soak.md.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import shutil
import sys
import tempfile
import threading
import time
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config" / "sim.yaml"
RSS_GROWTH_LIMIT_MB = 10.0
#: Cycles before growth is measured: by then every bounded structure is full (the renderer's
#: texture LRU after ~3 trays, the controller's transitions after ~90 cycles, the cell's events
#: after ~140, the R3 emulator's request lines after ~100) and the allocator has seen the peak.
WARMUP_CYCLES = 150
#: The soak's file rotation: a service file spans an hour (the config's default); the soak runs
#: a cycle in ~1-2.5 s instead of a real cell's ~15 s, so it rotates after 5 minutes and a
#: thousand cycles exercise several rotations (fds, threads and the writer's index across them).
SOAK_ROTATE_S = 300.0
TRACE_FRAMES = 8  # deep enough to reach the project frame above mcap's and numpy's own


@dataclass
class Sample:
    """One reading of the process's resources."""

    cycle: int
    wall_s: float
    rss_mb: float
    fds: int
    threads: int  # OS threads of the process (Python threads + native pools)
    py_threads: int
    placed: int
    faults: int
    mcap_files: int = 0  # files the recorder has written so far (> 1 after a rotation)
    malloc_used_mb: float = 0.0  # glibc malloc: bytes in use (numpy arrays, C libraries ...)
    malloc_free_mb: float = 0.0  # glibc malloc: freed but still held by the process
    held: dict[str, int] = field(default_factory=dict)  # entries of the long-lived structures
    helper_rss_mb: float = 0.0  # the perception helper process (perception/helper.py), if running
    helper_pid: int = 0


@dataclass
class SoakReport:
    """What the soak measured."""

    cycles: int
    wall_s: float
    trays: int
    placed: int
    picks_attempted: int
    picks_held: int
    faults: list[dict[str, Any]]
    warmup_cycles: int
    samples: list[Sample] = field(default_factory=list)
    final_state: str = ""
    log_bytes: int = 0
    drivers: str = ""  # robot/gripper/camera drivers of the run
    perception: str = ""  # detector/layer estimator of the run
    log_files: list[dict[str, Any]] = field(default_factory=list)  # MCAP files: name, MB
    rotation: str = ""  # the recorder's rotation settings
    peak_rss_mb: float = 0.0  # VmHWM at the end
    trace_growth: list[dict[str, Any]] = field(default_factory=list)  # --trace: top growth sites

    def after_warmup(self) -> list[Sample]:
        """The samples the growth is measured on (from the end of the warm-up)."""
        return [s for s in self.samples if s.cycle >= self.warmup_cycles]

    def growth(self) -> dict[str, float]:
        """RSS / fd / thread change from the end of the warm-up to the last sample."""
        after = self.after_warmup()
        if len(after) < 2:
            return {"rss_mb": 0.0, "fds": 0.0, "threads": 0.0, "helper_rss_mb": 0.0}
        a, b = after[0], after[-1]
        # the helper's growth over the samples of its last process (a restart starts it afresh)
        h = [s for s in after if s.helper_pid and s.helper_pid == b.helper_pid]
        return {"rss_mb": round(b.rss_mb - a.rss_mb, 2), "fds": float(b.fds - a.fds),
                "threads": float(b.threads - a.threads),
                "helper_rss_mb": round(h[-1].helper_rss_mb - h[0].helper_rss_mb, 2) if len(h) >= 2 else 0.0}

    def slopes_kb_per_cycle(self, parts: int = 4) -> dict[str, Any]:
        """Least-squares RSS slope (KB per cycle) after the warm-up, overall and per interval.

        The end-to-end difference says whether the goal is met over this run; the slope says
        what a run of weeks would do: a bounded cache still filling shows a falling slope
        (towards 0), a leak a steady one."""
        after = self.after_warmup()
        out: dict[str, Any] = {"overall": _slope_kb(after), "intervals": []}
        if len(after) >= 2 * parts:
            n = len(after)
            for i in range(parts):
                seg = after[i * n // parts:(i + 1) * n // parts + (1 if i < parts - 1 else 0)]
                out["intervals"].append({"from": seg[0].cycle, "to": seg[-1].cycle, "kb_per_cycle": _slope_kb(seg)})
        return out

    def ok(self) -> bool:
        """The goal: flat resources, no fault."""
        g = self.growth()
        return (g["rss_mb"] < RSS_GROWTH_LIMIT_MB and g["helper_rss_mb"] < RSS_GROWTH_LIMIT_MB
                and g["fds"] <= 0 and g["threads"] <= 0 and not self.faults and self.cycles >= 1)


def _slope_kb(samples: list[Sample]) -> float:
    """Least-squares slope of RSS over cycles, in KB per cycle (0 for fewer than 2 samples)."""
    if len(samples) < 2:
        return 0.0
    xs = [float(s.cycle) for s in samples]
    ys = [s.rss_mb * 1024.0 for s in samples]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    var = sum((x - mx) ** 2 for x in xs)
    if var == 0:
        return 0.0
    return round(sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / var, 2)


def read_peak_rss_mb() -> float:
    """VmHWM (the high-water mark of the resident set) of this process, in MB."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def trace_growth(before: tracemalloc.Snapshot, after: tracemalloc.Snapshot, top: int) -> list[dict[str, Any]]:
    """The ``top`` project code sites (file:line) whose live allocations grew most.

    Each allocation is charged to the innermost frame of its traceback that is this project's
    code (not a library's): the MCAP writer's index is then charged to the recorder line that
    called it, not to mcap/records.py."""
    sites: dict[str, list[int]] = {}
    for st in after.compare_to(before, "traceback"):
        site = "?"
        for fr in reversed(st.traceback):  # most recent call first
            f = Path(fr.filename)
            if ROOT in f.parents and ".venv" not in f.parts:
                site = f"{f.relative_to(ROOT)}:{fr.lineno}"
                break
        acc = sites.setdefault(site, [0, 0])
        acc[0] += st.size_diff
        acc[1] += st.count_diff
    ranked = sorted(sites.items(), key=lambda kv: -kv[1][0])[:top]
    return [{"site": k, "kb": round(v[0] / 1024.0, 1), "blocks": v[1]} for k, v in ranked]


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                 "uordblks", "fordblks", "keepcost")]


def read_malloc_mb() -> tuple[float, float]:
    """(in use, free but held) by glibc's malloc over all arenas, in MB; (0, 0) elsewhere.

    RSS that grows while "in use" stays flat is the allocator holding freed memory
    (fragmentation), not a leak; Python's small objects (pymalloc arenas) are in neither."""
    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return 0.0, 0.0
    fn.restype = _MallInfo2
    m = fn()
    return (m.uordblks + m.hblkhd) / 1e6, m.fordblks / 1e6


def _proc_status(pid: int | str) -> tuple[float, int]:
    """(VmRSS in MB, Threads) of a process, from /proc/<pid>/status."""
    rss_kb, threads = 0, 0
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                rss_kb = int(line.split()[1])
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
    return rss_kb / 1024.0, threads


def read_helper_rss() -> tuple[int, float]:
    """(pid, RSS in MB) of the perception helper process; (0, 0) when it is not running."""
    from perception.helper import helper

    pid = helper().pid
    if pid is None:
        return 0, 0.0
    try:
        return pid, _proc_status(pid)[0]
    except OSError:  # it exited meanwhile
        return 0, 0.0


def read_proc_self() -> tuple[float, int, int]:
    """(RSS in MB, open fds, OS threads) of this process, from /proc/self."""
    rss, threads = _proc_status("self")
    fds = len(os.listdir("/proc/self/fd")) - 1  # the listing's own fd
    return rss, fds, threads


class _Soaker:
    """The controller hook: refills trays, recovers from faults, samples, stops after N cycles."""

    def __init__(self, cycles: int, sample_every: int, progress: bool, *, warmup: int = 0) -> None:
        self.target = cycles
        self.sample_every = max(1, sample_every)
        self.progress = progress
        self.warmup = warmup
        self.snapshots: list[tracemalloc.Snapshot] = []
        self.cell: Any = None
        self.extras: list[Any] = []  # the devices' extras (the emulators behind sim-serial)
        self.controller: Any = None
        self.samples: list[Sample] = []
        self.faults: list[dict[str, Any]] = []
        self.trays = 1
        self.t0 = time.monotonic()
        self._done = False
        self._last_sampled = -1

    def sample(self, cycle: int) -> None:
        rss, fds, threads = read_proc_self()
        c = self.controller.ctx.counters
        files = len(getattr(self.controller.ctx.recorder, "files", []))
        used, free = read_malloc_mb()
        hpid, hrss = read_helper_rss()
        s = Sample(cycle, round(time.monotonic() - self.t0, 1), round(rss, 2), fds, threads,
                   threading.active_count(), c.placed, c.faults, files, round(used, 2), round(free, 2),
                   self.census(), round(hrss, 2), hpid)
        self.samples.append(s)
        self._last_sampled = cycle
        if tracemalloc.is_tracing() and ((not self.snapshots and cycle >= self.warmup) or self._done):
            self.snapshots.append(tracemalloc.take_snapshot())  # the warm-up's end, then the end
        if self.progress:
            print(f"soak: cycle {cycle:5d}  rss {s.rss_mb:7.1f} MB (helper {hrss:5.1f})  malloc {used:6.1f} + {free:5.1f} free"
                  f"  fds {fds:3d}  threads {threads:3d}"
                  f"  placed {c.placed}  faults {c.faults}  files {files}  wall {s.wall_s:.0f} s",
                  file=sys.stderr, flush=True)

    def census(self) -> dict[str, int]:
        """How many entries the structures that live as long as the run hold now (the ones a
        run of weeks must keep bounded). Read from outside, for the report only."""
        c = self.controller
        out = {"transitions": len(c.transitions), "cycle_times": len(c.ctx.counters.cycle_times_s)}
        cell = self.cell
        if cell is not None:
            out["cell_events"] = len(cell.events)
            out["cell_placed"] = len(cell.placed_objects)
            r = getattr(cell, "_renderer", None)
            if r is not None:
                out["textures"], out["backgrounds"] = len(r._tex), len(r._bg)
        for extra in self.extras:
            emu = getattr(extra, "robot_emulator", None)
            if emu is not None:
                out["r3_received"] = len(emu.received)
        writer = getattr(c.ctx.recorder, "_writer", None)
        chunks = getattr(writer, "_Writer__chunk_indices", None)  # mcap's in-memory chunk index
        if chunks is not None:
            out["mcap_chunk_index"] = len(chunks)
        return out

    def hook(self, controller: Any) -> None:
        self.controller = controller
        controller.on_transition = self.on_transition

    def on_transition(self, rec: dict[str, Any]) -> None:
        c = self.controller
        cycles = c.ctx.counters.cycles
        if rec["to"] == "home" and cycles % self.sample_every == 0 and cycles != self._last_sampled:
            gc.collect()  # what is left is really held, not garbage waiting for a collection
            self.sample(cycles)
        if rec["to"] == "fault":
            self.faults.append({"cycle": rec["cycle"], "from": rec["from"], "cause": rec.get("cause", "")})
            c.post("reset", why="soak: recover and go on")
            return
        if rec["to"] != "idle" or self._done:
            return
        if cycles >= self.target:
            self._done = True
            gc.collect()
            self.sample(cycles)
            c.shutdown()
            return
        if rec["event"] != "reset" and self.cell is not None:
            # the tray is done (or only unpickable targets are left): a fresh one
            self.cell.new_tray()
            self.trays += 1
        c.post("start", why="soak: next tray")


def run_soak(*, cycles: int, seed: int = 0, config: Path = DEFAULT_CONFIG, log_dir: Path | None = None,
             sample_every: int = 10, warmup_cycles: int = WARMUP_CYCLES, progress: bool = True,
             log_file: Path | None = None, trace_top: int = 0,
             recorder: dict[str, Any] | None = None) -> SoakReport:
    """Run ``cycles`` simulated cycles in one run; returns the report.

    ``recorder`` overrides recorder settings of the config (e.g. ``{"rotate_s": 60}``);
    ``trace_top`` > 0 runs tracemalloc and reports that many growth sites."""
    import daemon.app as app
    from daemon import logs
    from daemon.config import load_config

    cfg = load_config(config)
    # jpeg keeps the log of a thousand cycles at a few hundred MB; the recorder still runs
    rec_update = {"image_encoding": "jpeg", **(recorder or {})}
    section = type(cfg.recorder).model_validate({**cfg.recorder.model_dump(), **rec_update})  # checked like the file
    cfg = cfg.model_copy(update={"recorder": section})
    soaker = _Soaker(cycles, sample_every, progress, warmup=warmup_cycles)
    if trace_top:
        # traced from the start (slow: ~10-30x): started later, every cache entry replaced
        # after the start would count as growth, its untraced predecessor's free unseen
        tracemalloc.start(TRACE_FRAMES)
    stream = open(log_file, "a", encoding="utf-8") if log_file else open(os.devnull, "w")  # noqa: SIM115
    logs.configure(cfg.logging.level, "json", stream=stream)
    build = app.build_devices

    def capture_devices(*a: Any, **kw: Any) -> Any:
        devices = build(*a, **kw)
        soaker.cell = devices.sim_cell
        soaker.extras = list(devices.extras)
        return devices

    app.build_devices = capture_devices  # the soak needs the cell to refill its trays
    try:
        res = app.run_cell(cfg, seed=seed, log_dir=log_dir, controller_hook=soaker.hook,
                           until_rest=False)
    finally:
        app.build_devices = build
        logs.configure(cfg.logging.level, cfg.logging.format)  # off the file before it closes
        stream.close()
        grown = (trace_growth(soaker.snapshots[0], soaker.snapshots[-1], trace_top)
                 if len(soaker.snapshots) >= 2 else [])
        if tracemalloc.is_tracing():
            tracemalloc.stop()
    c = soaker.controller.ctx.counters
    files = _run_files(Path(log_dir)) if log_dir else []
    r = cfg.recorder
    return SoakReport(cycles=c.cycles, wall_s=round(time.monotonic() - soaker.t0, 1), trays=soaker.trays,
                      placed=c.placed, picks_attempted=c.picks_attempted, picks_held=c.picks_held,
                      faults=soaker.faults, warmup_cycles=warmup_cycles, samples=soaker.samples,
                      final_state=res.final_state.value, log_bytes=sum(p.stat().st_size for p in files),
                      drivers=f"{cfg.robot.driver}/{cfg.gripper.driver}/{cfg.camera.driver}",
                      perception=f"{cfg.perception.detector.kind}/{cfg.perception.layers.kind}",
                      log_files=[{"name": p.name, "mb": round(p.stat().st_size / 1e6, 1)} for p in files],
                      rotation=f"rotate_mb={r.rotate_mb} rotate_s={r.rotate_s}",
                      peak_rss_mb=round(read_peak_rss_mb(), 1), trace_growth=grown)


def _run_files(log_dir: Path) -> list[Path]:
    """The MCAP files in ``log_dir``, a rotated run's parts in their order."""
    from daemon.replay import run_key

    return sorted(log_dir.glob("*.mcap"), key=lambda p: (str(run_key(p)[0]), run_key(p)[1]))


def format_report(r: SoakReport, *, rows: int = 12) -> str:
    """The report as text: the samples over time (thinned to ``rows``) and the verdict."""
    g = r.growth()
    lines = [f"soak: {r.cycles} cycles, {r.trays} trays, placed {r.placed}, picks held "
             f"{r.picks_held}/{r.picks_attempted}, faults {len(r.faults)}, wall {r.wall_s:.0f} s, "
             f"final state {r.final_state}, MCAP {r.log_bytes / 1e6:.1f} MB, drivers {r.drivers}, "
             f"perception {r.perception}",
             "", "| cycle | wall s | RSS MB | helper RSS MB | malloc in use / free MB | fds | threads (OS / Python) "
             "| MCAP files |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    step = max(1, len(r.samples) // rows)
    picked = r.samples[::step]
    if r.samples and picked[-1] is not r.samples[-1]:
        picked.append(r.samples[-1])
    for s in picked:
        lines.append(f"| {s.cycle} | {s.wall_s:.0f} | {s.rss_mb:.1f} | {s.helper_rss_mb:.1f} "
                     f"| {s.malloc_used_mb:.1f} / {s.malloc_free_mb:.1f} "
                     f"| {s.fds} | {s.threads} / {s.py_threads} | {s.mcap_files} |")
    sl = r.slopes_kb_per_cycle()
    lines += ["", f"after the warm-up ({r.warmup_cycles} cycles): RSS {g['rss_mb']:+.1f} MB "
                  f"(helper process {g['helper_rss_mb']:+.1f} MB), fds {g['fds']:+.0f}, threads {g['threads']:+.0f} "
                  f"(goal: RSS < {RSS_GROWTH_LIMIT_MB:.0f} MB each, fds and threads flat) -> "
                  f"{'OK' if r.ok() else 'NOT MET'}",
              f"RSS slope after the warm-up: {sl['overall']:+.1f} KB/cycle"
              + ("; per interval: " + ", ".join(f"{i['from']}-{i['to']} {i['kb_per_cycle']:+.1f}"
                                                 for i in sl["intervals"]) if sl["intervals"] else ""),
              f"peak RSS {r.peak_rss_mb:.1f} MB; MCAP files {len(r.log_files)} ({r.rotation}): "
              + ", ".join(f"{f['name']} {f['mb']:.0f} MB" for f in r.log_files[:4])
              + (f", ... {r.log_files[-1]['name']} {r.log_files[-1]['mb']:.0f} MB" if len(r.log_files) > 5
                 else "".join(f", {f['name']} {f['mb']:.0f} MB" for f in r.log_files[4:]))]
    if r.samples and r.samples[-1].held:
        lines.append("entries held at the end (max over the run): " + ", ".join(
            f"{k} {v} ({max(s.held.get(k, 0) for s in r.samples)})" for k, v in r.samples[-1].held.items()))
    if r.trace_growth:
        lines.append(f"tracemalloc, growth from cycle {r.warmup_cycles} to the end (project code sites):")
        lines += [f"  {t['kb']:+9.1f} KB  {t['blocks']:+7d} blocks  {t['site']}" for t in r.trace_growth]
    for f in r.faults:
        lines.append(f"fault in cycle {f['cycle']} ({f['from']}): {f['cause']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(prog="python -m daemon.soak", description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=1000, help="simulated cycles to run (>= 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--log-dir", help="keep the MCAP log here (default: a temporary folder, removed)")
    p.add_argument("--sample-every", type=int, default=10, help="sample resources every N cycles")
    p.add_argument("--warmup", type=int, default=WARMUP_CYCLES, help="cycles before growth is measured")
    p.add_argument("--trace", type=int, default=0, metavar="N",
                   help="tracemalloc: report the N code sites that grew most after the warm-up (slow)")
    p.add_argument("--rotate-mb", type=float, help="override recorder.rotate_mb of the config")
    p.add_argument("--rotate-s", type=float, default=SOAK_ROTATE_S,
                   help=f"override recorder.rotate_s of the config (default {SOAK_ROTATE_S:.0f}: "
                        "the soak runs its cycles ~10x faster than a real cell, so its files rotate ~10x as often; "
                        "0 = the config's)")
    p.add_argument("--json", help="also write the report (every sample) as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    if args.cycles < 1:
        p.error("--cycles must be >= 1")
    rec = {k: v for k, v in (("rotate_mb", args.rotate_mb), ("rotate_s", args.rotate_s)) if v}
    tmp = None
    log_dir = Path(args.log_dir) if args.log_dir else Path(tmp := tempfile.mkdtemp(prefix="monopick-soak-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    try:
        report = run_soak(cycles=args.cycles, seed=args.seed, config=Path(args.config), log_dir=log_dir,
                          sample_every=args.sample_every, warmup_cycles=args.warmup,
                          progress=not args.quiet, log_file=log_dir / "soak-structlog.jsonl",
                          trace_top=args.trace, recorder=rec)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(format_report(report))
    if args.json:
        data = {**asdict(report), "growth": report.growth(), "slopes_kb_per_cycle": report.slopes_kb_per_cycle(),
                "ok": report.ok()}
        Path(args.json).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return 0 if report.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
