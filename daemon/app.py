"""Assembles one daemon run from a configuration: clock, devices, perception, recorder,
controller; connects, runs, disconnects, and summarises."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog
import yaml

from daemon import logs
from daemon.config import Config, ConfigError, config_to_dict
from daemon.controller import Controller
from daemon.recorder import CALIBRATION_TOPIC, Recorder, calibration_message
from daemon.registry import DETECTORS, LAYER_ESTIMATORS, build_plugin
from drivers.clock import Clock, FakeClock, RealClock, ScaledClock
from drivers.devices import Devices
from drivers.interfaces import DeviceEnv
from perception.geometry import hand_eye_matrix
from states.context import Calib, CellContext
from states.machine import State

log = structlog.get_logger("monopick.app")

VERSION = "0.1.0"


def make_clock(cfg: Config) -> Clock:
    """The clock the whole run uses."""
    if cfg.mode == "real":
        return RealClock()
    return FakeClock() if cfg.time_scale == 0 else ScaledClock(cfg.time_scale)


def make_calib(cfg: Config) -> Calib:
    """The controller's calibration: the config's values, overridden part by part by
    ``calibration.file`` (a versioned calibration YAML, validated against the configured
    resolution)."""
    c = cfg.calibration.camera
    if cfg.calibration.file:
        from perception.calibfile import load_calibration

        cal = load_calibration(calibration_path(cfg), expect_width_px=c.width_px, expect_height_px=c.height_px)
        base = make_calib(cfg.model_copy(update={"calibration": cfg.calibration.model_copy(update={"file": None})}))
        return Calib(
            cal.camera_model() if cal.camera is not None else base.camera,
            cal.T_tool_cam() if cal.hand_eye is not None else base.t_tool_cam,
            tuple(cal.layer_depths_mm()) if cal.layers is not None else base.layer_depths_mm,
        )
    cam = c.model()
    he = cfg.calibration.hand_eye
    return Calib(cam, hand_eye_matrix(he.translation_mm, he.rotation_abc_deg),
                 tuple(cfg.calibration.layer_depths_mm))


def calibration_path(cfg: Config) -> Path:
    """``calibration.file``, relative paths taken from the config file's folder."""
    p = Path(cfg.calibration.file or "")
    if not p.is_absolute() and cfg.source_dir:
        p = Path(cfg.source_dir) / p
    return p


def build_devices(cfg: Config, env: DeviceEnv, *, seed: int) -> Devices:
    """Devices per the config: ``sim`` = the in-process simulated cell; ``sim-serial`` = the real
    serial drivers talking to emulators of the simulated cell; anything else = the real cell.
    An invalid ``options`` block is a :class:`ConfigError` naming the key."""
    from drivers.wiring import DeviceConfigError

    drivers = {cfg.robot.driver, cfg.gripper.driver, cfg.camera.driver}
    try:
        if drivers == {"sim"}:
            from drivers.sim.devices import build_sim_cell

            cell, robot, gripper, camera = build_sim_cell(cfg.sim_config(), seed, env)
            return Devices(robot, gripper, camera, sim_cell=cell)
        if drivers <= {"sim-serial", "sim"} and "sim-serial" in drivers:
            from drivers.sim.wiring import build_sim_serial

            return build_sim_serial(cfg, env, seed=seed)
        from drivers.wiring import build_real

        return build_real(cfg, env)
    except DeviceConfigError as e:
        raise ConfigError(str(e)) from e


def start_devices(robot: Any, gripper: Any, camera: Any) -> None:
    """Connect every device, servo on, activate the gripper (the order replay repeats)."""
    for d in (robot, gripper, camera):
        d.connect()
    robot.servo(True, timeout_s=10.0)
    gripper.activate(timeout_s=15.0)


@dataclass
class RunResult:
    """What a run did."""

    final_state: State
    summary: dict[str, Any]
    log_path: Path | None
    transitions: list[dict[str, Any]]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def summarise(ctx: CellContext, devices: Devices, final: State, recorder: Recorder | None) -> dict[str, Any]:
    """The run's figures: from the controller's counters and, in sim, the cell's ground truth."""
    c = ctx.counters
    s: dict[str, Any] = {
        "final_state": final.value,
        "cycles": c.cycles,
        "picks_attempted": c.picks_attempted,
        "picks_held": c.picks_held,
        "failed_picks": c.picks_empty,
        "placed": c.placed,
        "recaptures": c.recaptures,
        "ambiguous_skipped": c.ambiguous_skipped,
        "faults": c.faults,
        "fault_cause": ctx.fault_cause if final is State.FAULT else "",
        "mean_cycle_time_s": round(float(np.mean(c.cycle_times_s)), 3) if c.cycle_times_s else None,
        "sim_clock_s": round(ctx.clock.now(), 3),
    }
    cell = devices.sim_cell
    if cell is not None:
        st = cell.stats
        s.update({
            "targets_present": devices.initial_targets,
            "non_targets_present": devices.initial_non_targets,
            "targets_picked": st.placed_targets,
            "non_targets_touched": st.non_target_touches,
            "collisions": st.collisions,
            "drops": st.drops,
            "targets_left": len(cell.world.targets),
            "layers_with_targets": devices.initial_layers,
        })
    if recorder is not None:
        s["log_messages"] = recorder.stats.messages
        s["log_images"] = recorder.stats.images
        s["log_images_dropped"] = recorder.stats.images_dropped
    return s


def run_cell(cfg: Config, *, seed: int, log_dir: Path | None, max_cycles: int = 0,
             config_text: str | None = None, on_ready: Any = None, until_rest: bool = True,
             controller_hook: Any = None, autostart: bool = True) -> RunResult:
    """One whole run: connect, start, cycle until the tray is done (or N cycles), disconnect.

    ``autostart=False`` leaves the cell idle after ``on_ready`` (the service waits for an
    operator's ``start``).
    """
    logs.ensure_configured(cfg.logging.level, cfg.logging.format)
    clock = make_clock(cfg)
    cancel = threading.Event()
    recorder: Recorder | None = None
    log_path: Path | None = None
    if log_dir is not None and cfg.recorder.enabled:
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        log_path = Path(log_dir) / f"monopick-{stamp}-seed{seed}.mcap"
        n = 1
        while log_path.exists():
            n += 1
            log_path = Path(log_dir) / f"monopick-{stamp}-seed{seed}-{n}.mcap"
        recorder = Recorder.from_config(log_path, cfg.recorder)
        cfg_yaml = (config_text if config_text is not None else yaml.safe_dump(config_to_dict(cfg))).encode()
        meta = {"run": {"seed": str(seed), "version": VERSION, "host": socket.gethostname(),
                        "mode": cfg.mode, "max_cycles": str(max_cycles),
                        "detector": cfg.perception.detector.kind, "layers": cfg.perception.layers.kind}}
        weights = Path(__file__).resolve().parent.parent / "perception" / "weights" / "detector.pt"
        if weights.exists():
            meta["run"]["detector_weights_sha256"] = _sha256(weights)
        attachments = {
            "config.yaml": cfg_yaml,
            "config.resolved.json": json.dumps(config_to_dict(cfg), indent=1).encode(),
        }
        if cfg.calibration.file:
            attachments["calibration.yaml"] = calibration_path(cfg).read_bytes()
        recorder.open(metadata=meta, attachments=attachments)
        logs.add_sink(lambda ev: recorder.message("/monopick/log", ev) if recorder else None)
    devices: Devices | None = None
    try:
        env = DeviceEnv(clock=clock, cancel=cancel, traffic=recorder.traffic if recorder else DeviceEnv().traffic)
        devices = build_devices(cfg, env, seed=seed)
        if recorder is not None:
            from drivers.recording import RecordingCamera, RecordingGripper, RecordingRobot

            devices.robot = RecordingRobot(devices.robot, recorder.message, clock, "robot")
            devices.gripper = RecordingGripper(devices.gripper, recorder.message, clock, "gripper")
            devices.camera = RecordingCamera(devices.camera, recorder.message, clock, "camera")
        detector = build_plugin(cfg.perception.detector.kind, cfg.perception.detector.options, DETECTORS)
        layer_est = build_plugin(cfg.perception.layers.kind, cfg.perception.layers.options, LAYER_ESTIMATORS)
        warm_up = getattr(layer_est, "warm_up", None)
        if warm_up is not None:  # its helper process boots while the devices connect and home
            warm_up()
        ctx = CellContext(config=cfg, robot=devices.robot, gripper=devices.gripper, camera=devices.camera,
                          detector=detector, layers=layer_est, calib=make_calib(cfg), clock=clock,
                          cancel=cancel, log=log, max_cycles=max_cycles)
        if recorder is not None:
            ctx.recorder = recorder
            recorder.message(CALIBRATION_TOPIC, calibration_message(cfg, ctx.calib))
        controller = Controller(ctx, deadlines=cfg.deadlines_s)
        if controller_hook is not None:
            controller_hook(controller)
    except BaseException:
        # nothing was connected yet: release what was built (emulator threads, ptys), close the
        # log so it stays readable, then report
        if devices is not None:
            devices.disconnect()
        if recorder is not None:
            recorder.close()
            logs.clear_sinks()
        raise
    final = State.FAULT
    try:
        try:
            start_devices(devices.robot, devices.gripper, devices.camera)
        except Exception as e:
            ctx.fault_cause = f"start-up: {e}"
            log.error("startup_failed", error=str(e))
            if recorder is not None:
                recorder.message("/monopick/transitions", {
                    "from": "idle", "to": "fault", "event": "fail", "source": "startup", "cycle": 0,
                    "visit": 0, "t_clock_s": clock.now(), "cause": ctx.fault_cause})
            ctx.counters.faults += 1
            with contextlib.suppress(Exception):
                devices.robot.stop()
            return RunResult(State.FAULT, summarise(ctx, devices, State.FAULT, recorder), log_path, [])
        if on_ready is not None:
            on_ready(controller)
        if autostart:
            controller.post("start")
        final = controller.run(until_rest=until_rest)
        return RunResult(final, summarise(ctx, devices, final, recorder), log_path, list(controller.transitions))
    finally:
        devices.disconnect()
        if recorder is not None:
            recorder.message("/monopick/summary", summarise(ctx, devices, final, recorder))
            recorder.close()
            logs.clear_sinks()
