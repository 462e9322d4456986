"""`monopick replay LOG|DIR ... [--perception-only] [--config FILE] [--json] [--jobs N]
[--ray-address ADDR]`.

Each run (one file, or the parts of a rotated run) is an independent job: run in this process,
in a local process pool (``--jobs N``, with a progress bar and a summary table), or on a Ray
cluster (``--ray-address ADDR``; ``local`` starts a local Ray instance; needs ``monopick[ray]``).

Exit codes: 0 every run identical (or unchanged), 1 some differ, 2 a log could not be read.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any


def replay_job(paths: list[str], perception_only: bool = False, config: str | None = None) -> dict[str, Any]:
    """One run replayed; plain data (picklable, JSON-ready) whatever happens to the log."""
    from daemon import logs

    logs.ensure_configured("warning", "json")  # worker processes: keep stdout for the report
    from daemon.replay import ReplayError, replay_exact, replay_perception

    name = paths[0] if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} parts)"
    t0 = time.perf_counter()
    try:
        if perception_only:
            cfg = None
            if config:
                from daemon.config import ConfigError, load_config

                try:
                    cfg = load_config(config)
                except ConfigError as e:
                    return {"log": name, "ok": False, "error": str(e)}
            r = replay_perception(paths, config=cfg)
            wall = time.perf_counter() - t0
            return {"log": name, "ok": True, "identical": not r["changed"], "report": r, "wall_s": wall,
                    "sim_s": None}
        rep = replay_exact(paths)
        wall = time.perf_counter() - t0
        sim = rep.clock_s or None
        return {"log": name, "ok": True, "identical": rep.identical, "report": rep.to_dict(),
                "text": rep.text(), "wall_s": wall, "sim_s": sim}
    except ReplayError as e:
        return {"log": name, "ok": False, "error": str(e)}
    except Exception as e:  # noqa: BLE001 - one bad log must not end a fleet replay with a traceback
        return {"log": name, "ok": False, "error": f"{name}: replay failed ({type(e).__name__}: {e})"}


def collect_runs(targets: list[str]) -> tuple[list[list[str]], list[str]]:
    """Files and folders -> runs (each the ordered parts of one recording); and missing paths."""
    from daemon.replay import expand_parts, run_key

    runs: dict[Path, list[Path]] = {}
    missing = []
    for t in targets:
        p = Path(t)
        if p.is_dir():
            files = sorted(p.glob("*.mcap"))
        elif p.exists():
            files = [p]
        else:
            missing.append(t)
            continue
        for f in files:
            first, _ = run_key(f)
            if first not in runs:
                runs[first] = expand_parts(f)
    return [[str(x) for x in v] for _, v in sorted(runs.items())], missing


def _perception_text(r: dict[str, Any]) -> str:
    t = r["totals"]
    lines = [f"perception replay of {r['log']}: {'CHANGED' if r['changed'] else 'unchanged'} over {t['cycles']} "
             f"cycle(s): {t['new']} new, {t['lost']} lost, {t['moved']} moved, {t['class_changed']} class "
             f"changes, {t['layer_changed']} layer changes, {t['ambiguity_changed']} ambiguity changes"]
    for c in r["cycles"]:
        parts = [f"{k} {len(c[k])}" for k in ("new", "lost", "moved", "class_changed", "layer_changed",
                                               "ambiguity_changed") if c[k]]
        if parts:
            lines.append(f"  cycle {c['cycle']}: " + ", ".join(parts))
            for k in ("layer_changed", "ambiguity_changed", "new", "lost"):
                for item in c[k][:5]:
                    lines.append(f"    {k}: {json.dumps(item)}")
    return "\n".join(lines)


def summary_table(results: list[dict[str, Any]], *, perception_only: bool) -> str:
    """One line per run: result, transitions or changes, wall time, clock time, speed-up."""
    rows = [("log", "result", "transitions" if not perception_only else "changes", "diffs", "wall s", "sim s",
             "x real time")]
    for r in results:
        name = Path(r["log"].split(" (+")[0]).name + (" (+parts)" if " (+" in r["log"] else "")
        if not r["ok"]:
            rows.append((name, "UNREADABLE", "-", "-", "-", "-", "-"))
            continue
        rep = r["report"]
        if perception_only:
            t = rep["totals"]
            changes = sum(v for k, v in t.items() if k != "cycles")
            rows.append((name, "unchanged" if r["identical"] else "CHANGED", f"{changes} / {t['cycles']} cyc",
                         "-", f"{r['wall_s']:.2f}", "-", "-"))
        else:
            sim = r.get("sim_s")
            speed = f"{sim / r['wall_s']:.1f}" if sim and r["wall_s"] > 0 else "-"
            rows.append((name, "identical" if r["identical"] else "DIFFERENT",
                         f"{rep['transitions_replayed']}/{rep['transitions_logged']}",
                         str(len(rep["differences"]) + len(rep["divergences"])), f"{r['wall_s']:.2f}",
                         f"{sim:.1f}" if sim else "-", speed))
    widths = [max(len(str(row[i])) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    ok = sum(1 for r in results if r["ok"] and r["identical"])
    bad = sum(1 for r in results if not r["ok"])
    lines.append(f"{len(results)} run(s): {ok} {'unchanged' if perception_only else 'identical'}, "
                 f"{len(results) - ok - bad} {'changed' if perception_only else 'different'}, {bad} unreadable")
    return "\n".join(lines)


def _progress(total: int) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="replay", unit="log", file=sys.stderr, disable=total <= 1)


def run_local(runs: list[list[str]], *, jobs: int, perception_only: bool, config: str | None) -> list[dict[str, Any]]:
    """Replay runs here (jobs <= 1) or in a process pool, with a progress bar."""
    results: list[dict[str, Any]] = []
    bar = _progress(len(runs))
    try:
        if jobs <= 1 or len(runs) == 1:
            for r in runs:
                results.append(replay_job(r, perception_only, config))
                bar.update(1)
        else:
            # fresh interpreters, not fork(): this process has threads (perception's worker, the
            # recorder's writer) whose locks a forked child would inherit held, and hang on
            import multiprocessing

            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
                futs = [ex.submit(replay_job, r, perception_only, config) for r in runs]
                for fut in as_completed(futs):
                    results.append(fut.result())
                    bar.update(1)
    finally:
        bar.close()
    return results


def run_ray(runs: list[list[str]], *, address: str, perception_only: bool, config: str | None) -> list[dict[str, Any]]:
    """Replay runs as Ray tasks on the cluster at ``address`` (``local``: a local instance).

    The logs must be readable at the same paths on the workers (a shared file system)."""
    import ray  # the optional extra monopick[ray]

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        task = ray.remote(replay_job)
        pending = [task.remote(r, perception_only, config) for r in runs]
        results: list[dict[str, Any]] = []
        bar = _progress(len(runs))
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                results.extend(ray.get(done))
                bar.update(len(done))
        finally:
            bar.close()
        return results
    finally:
        if started_here:
            ray.shutdown()


def cmd_replay(args: argparse.Namespace) -> int:
    from daemon import logs

    # the re-run controller logs like the daemon: warnings only, on stderr (stdout is the report);
    # a process that already configured logging (the service, tests) keeps its own set-up
    logs.ensure_configured("warning", "auto")
    runs, missing = collect_runs(args.log)
    for m in missing:
        print(f"{m}: no such file or directory", file=sys.stderr)
    if missing:
        return 2
    if not runs:
        print(f"{', '.join(args.log)}: no .mcap files", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("--jobs must be >= 1", file=sys.stderr)
        return 2
    if args.ray_address:
        try:
            import ray  # noqa: F401
        except ImportError:
            print("--ray-address needs Ray: pip install 'monopick[ray]'", file=sys.stderr)
            return 2
        results = run_ray(runs, address=args.ray_address, perception_only=args.perception_only, config=args.config)
    else:
        results = run_local(runs, jobs=args.jobs, perception_only=args.perception_only, config=args.config)
    results.sort(key=lambda r: r["log"])
    if args.json:
        print(json.dumps(results if len(results) > 1 else results[0], indent=1, default=str))
    else:
        for r in results:
            if not r["ok"]:
                print(r["error"])
            elif args.perception_only:
                print(_perception_text(r["report"]))
            else:
                print(r["text"])
        if len(results) > 1:
            print()
            print(summary_table(results, perception_only=args.perception_only))
    if any(not r["ok"] for r in results):
        return 2
    return 0 if all(r["identical"] for r in results) else 1


def register(sub: Any) -> None:
    """Add `replay`."""
    p = sub.add_parser("replay", help="re-run recorded logs (files, rotated parts or folders) and diff")
    p.add_argument("log", nargs="+", help="MCAP files or folders of them (rotated parts are grouped)")
    p.add_argument("--perception-only", action="store_true",
                   help="re-run detection and layering only, with the current build, and report changes")
    p.add_argument("--config", help="perception-only: take the perception section from this config")
    p.add_argument("--json", action="store_true")
    p.add_argument("--jobs", type=int, default=1, help="runs replayed in parallel (local processes)")
    p.add_argument("--ray-address", help="run the jobs on a Ray cluster (e.g. ray://head:10001, auto, local); "
                   "needs monopick[ray]")
    p.set_defaults(func=cmd_replay)
