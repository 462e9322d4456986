"""`monopick`: the command line. Exit codes: 0 done, 2 bad config or arguments, 3 ended in fault.

Imports stay light here (no torch, no cv2) so `--help` and `check-config` start fast; each
subcommand imports what it needs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Any, NoReturn

EXIT_OK, EXIT_USAGE, EXIT_FAULT = 0, 2, 3
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "sim.yaml"

# Sub-command modules that register themselves (register(subparsers)); optional ones may be absent.
_EXTENSIONS = ("daemon.sweep", "daemon.evaluate", "daemon.service", "daemon.replay_cmd", "daemon.calibrate", "daemon.devices_cmd", "daemon.perception_cmd", "daemon.logcmd")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse exits 2 too; keep the message short
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _load(path: str | None) -> tuple[Any, str]:
    from daemon.config import load_config

    p = Path(path) if path else DEFAULT_CONFIG
    cfg = load_config(p)
    return cfg, p.read_text(encoding="utf-8")


def cmd_run(args: argparse.Namespace) -> int:
    from daemon import logs
    from daemon.config import ConfigError

    try:
        cfg, text = _load(args.config)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    logs.configure(cfg.logging.level, cfg.logging.format)
    from daemon.app import run_cell
    from states.machine import State

    if args.max_cycles < 0:
        print("--max-cycles must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    log_dir = Path(args.log_dir) if args.log_dir else Path("logs")
    from daemon.recorder import ensure_writable_dir

    try:
        ensure_writable_dir(log_dir)
    except OSError as e:
        print(f"--log-dir {log_dir}: cannot write there ({e.strerror}); choose another folder", file=sys.stderr)
        return EXIT_USAGE
    if args.mode == "calibrate":
        from daemon.calibrate_run import run_calibration_from_args

        return int(run_calibration_from_args(cfg, args, log_dir=log_dir))
    hook, restore = _run_signal_handlers()
    try:
        res = run_cell(cfg, seed=args.seed, log_dir=log_dir, max_cycles=args.max_cycles, config_text=text,
                       controller_hook=hook)
    except ConfigError as e:  # a device or plug-in section that only its driver can validate
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    finally:
        restore()
    s = res.summary
    s["log_file"] = str(res.log_path) if res.log_path else None
    _print_summary(s)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(s, indent=2) + "\n", encoding="utf-8")
    return EXIT_FAULT if res.final_state is State.FAULT else EXIT_OK


def _run_signal_handlers() -> tuple[Any, Any]:
    """SIGTERM / SIGINT during `monopick run` as in the service: the first finishes the cycle
    (a held part is placed) and stops, the second stops at once; either way the log is closed.

    The handler only starts a thread that posts to the controller: the main thread may hold the
    controller queue's lock when the signal arrives. Returns (controller hook, restore)."""
    import signal
    import threading

    import structlog

    log = structlog.get_logger("monopick.run")
    box: dict[str, Any] = {"controller": None, "n": 0}

    def act(n: int = 0, name: str = "") -> None:
        if name:  # logged here, not in the handler (the main thread may be inside a log write)
            log.warning("terminate", signal=name, count=n,
                        action="finish the cycle, then stop" if n == 1 else "stop now")
        c = box["controller"]
        if c is None:
            return
        if box["n"] == 1:
            c.finish_then_stop()
        else:
            c.post("stop", why="second signal")

    def on_signal(signum: int, _frame: Any) -> None:
        box["n"] += 1
        threading.Thread(target=act, args=(box["n"], signal.Signals(signum).name),
                         name="monopick-signal", daemon=True).start()

    def hook(controller: Any) -> None:
        box["controller"] = controller
        if box["n"]:  # a signal before the controller existed
            act()

    if threading.current_thread() is not threading.main_thread():
        return hook, lambda: None
    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}

    def restore() -> None:
        for sig, h in old.items():
            signal.signal(sig, h)

    return hook, restore


def _print_summary(s: dict[str, Any]) -> None:
    rows = [
        ("tray", f"{s.get('targets_present', 0) + s.get('non_targets_present', 0)} objects, "
                 f"{s.get('targets_present', '?')} targets on {s.get('layers_with_targets', '?')} layers"
         if "targets_present" in s else "(not simulated)"),
        ("targets present / picked", f"{s.get('targets_present', '?')} / {s.get('targets_picked', s.get('placed'))}"),
        ("failed picks", s.get("failed_picks")),
        ("non-targets touched", s.get("non_targets_touched", "?")),
        ("collisions", s.get("collisions", "?")),
        ("faults", s.get("faults")),
        ("ambiguous skipped", s.get("ambiguous_skipped")),
        ("mean cycle time (sim s)", s.get("mean_cycle_time_s")),
        ("final state", s.get("final_state")),
        ("log", s.get("log_file")),
    ]
    if s.get("fault_cause"):
        rows.append(("fault cause", s["fault_cause"]))
    print("monopick run summary")
    for k, v in rows:
        print(f"  {k:<26} {v}")


def cmd_check_config(args: argparse.Namespace) -> int:
    from daemon.config import ConfigError, config_to_dict

    try:
        cfg, _ = _load(args.file)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    if args.print:
        import yaml

        print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    else:
        print(f"{args.file}: ok (mode {cfg.mode}, detector {cfg.perception.detector.kind}, "
              f"layers {cfg.perception.layers.kind})")
    return EXIT_OK


def cmd_diagram(args: argparse.Namespace) -> int:
    from states.machine import mermaid_diagram

    print(mermaid_diagram(), end="")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    """The whole argument parser."""
    p = _Parser(prog="monopick", description="Vision-guided pick-and-place cell controller.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="run the cell until the tray is done (or N cycles)")
    r.add_argument("--config", help=f"YAML config (default {DEFAULT_CONFIG.name})")
    r.add_argument("--log-dir", help="where the MCAP log goes (default ./logs)")
    r.add_argument("--max-cycles", type=int, default=0, help="stop after N pick cycles (0 = no limit)")
    r.add_argument("--seed", type=int, default=0, help="seed of the simulated cell")
    r.add_argument("--summary-json", help="also write the summary as JSON here")
    r.add_argument("--mode", choices=["cycle", "calibrate"], default="cycle",
                   help="cycle: pick and place; calibrate: visit the calibration poses, solve, write a calibration")
    from daemon.calibrate_run import add_run_mode_args

    add_run_mode_args(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check-config", help="validate a config file")
    c.add_argument("file")
    c.add_argument("--print", action="store_true", help="print the resolved config")
    c.set_defaults(func=cmd_check_config)

    d = sub.add_parser("diagram", help="print the state machine as a mermaid diagram")
    d.set_defaults(func=cmd_diagram)

    for mod_name in _EXTENSIONS:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            continue
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
