"""The daemon's configuration: YAML validated on load, unknown keys rejected.

Each section is a pydantic model with ``extra="forbid"`` and bounded fields, so an error names the
key path, the value given and what is allowed. The simulated cell's own section is validated by
``drivers.sim.config.SimCellConfig``; device option blocks by the driver's own model when it is
built (see ``daemon.registry``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from perception.camera_spec import CameraSpec

CONFIG_VERSION = 1


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the key, value and rule."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


PoseList = tuple[float, float, float, float, float, float]


class DeviceSection(_Model):
    """Which driver serves a device and its options (validated by the driver's model)."""

    driver: str = Field(description="registry key (sim, melfa, robotiq, c920, sim-serial) or 'module:Class'")
    options: dict[str, Any] = Field(default_factory=dict)


class CameraIntrinsics(CameraSpec):
    """The controller's camera model (what calibration measured, not the sim's truth)."""


class HandEye(_Model):
    """``T_tool_cam``: the camera's pose in the tool (TCP) frame."""

    translation_mm: tuple[float, float, float] = (0.0, 70.0, -140.0)
    rotation_abc_deg: tuple[float, float, float] = (0.3, -0.2, 0.5)


class TableLayout(_Model):
    """The stepped table as a fixture: a grid of cells in the base xy plane, each on one layer.

    Measured once at commissioning, like the layer depths. The planner uses it only to keep the
    fingers and the palm off the steps; each target's layer comes from perception.
    """

    x_edges_mm: tuple[float, ...] = ()
    y_edges_mm: tuple[float, ...] = ()
    layer_grid: tuple[tuple[int, ...], ...] = ()

    @model_validator(mode="after")
    def _shape(self) -> TableLayout:
        if not self.layer_grid:
            return self
        for name, edges in (("x_edges_mm", self.x_edges_mm), ("y_edges_mm", self.y_edges_mm)):
            if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
                raise ValueError(f"{name} must hold at least two strictly increasing values")
        rows, cols = len(self.y_edges_mm) - 1, len(self.x_edges_mm) - 1
        if len(self.layer_grid) != rows or any(len(r) != cols for r in self.layer_grid):
            raise ValueError(f"layer_grid must be {rows} rows x {cols} columns to match the edges")
        return self

    def cells(self) -> list[tuple[float, float, float, float, int]]:
        """(x0, x1, y0, y1, layer) of every cell."""
        out = []
        for r, row in enumerate(self.layer_grid):
            for c, layer in enumerate(row):
                out.append((self.x_edges_mm[c], self.x_edges_mm[c + 1], self.y_edges_mm[r],
                            self.y_edges_mm[r + 1], int(layer)))
        return out


class CalibrationSection(_Model):
    """Camera, hand-eye and layer depths the controller believes."""

    camera: CameraIntrinsics = CameraIntrinsics()
    hand_eye: HandEye = HandEye()
    layer_depths_mm: tuple[float, ...] = (291.0, 323.0, 333.0, 353.0, 373.0)
    table: TableLayout = TableLayout()
    file: str | None = Field(None, description="a calibration YAML that overrides the values above")

    @model_validator(mode="after")
    def _table_layers_exist(self) -> CalibrationSection:
        used = {v for row in self.table.layer_grid for v in row}
        if used and not used <= set(range(1, len(self.layer_depths_mm) + 1)):
            raise ValueError(f"table.layer_grid uses layers {sorted(used)} but only "
                             f"{len(self.layer_depths_mm)} layer depths are given")
        return self

    @field_validator("layer_depths_mm")
    @classmethod
    def _depths_increasing(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) < 2:
            raise ValueError("need at least two layers")
        if any(b <= a for a, b in zip(v, v[1:], strict=False)):
            raise ValueError(f"layer depths must increase (layer 1 nearest the camera), got {list(v)}")
        if v[0] <= 50 or v[-1] > 2000:
            raise ValueError("layer depths must lie in (50, 2000] mm")
        return v


class ObjectSpec(_Model):
    """The target's known size (the known-size depth cue and the planner use it)."""

    length_mm: float = Field(53.0, gt=5, lt=500)
    width_mm: float = Field(38.0, gt=5, lt=500)
    height_mm: float = Field(18.0, gt=1, lt=300)


class CycleSection(_Model):
    """What one pick cycle does."""

    home_pose: PoseList = (400.0, 70.0, 233.0, 180.0, 0.0, 0.0)
    baseline_mm: float = Field(40.0, ge=5.0, le=120.0, description="the Shift along camera +x")
    approach_above_mm: float = Field(60.0, ge=10.0, le=300.0, description="pre-pinch height above the top face")
    pinch_above_surface_mm: float = Field(3.0, ge=3.0, le=15.0, description="fingertips above the layer surface")
    lift_above_lowest_mm: float = Field(400.0, ge=50.0, le=600.0)
    place_pose: PoseList = (250.0, -300.0, 140.0, 180.0, 0.0, 0.0)
    open_width_mm: float = Field(75.0, ge=20.0, le=160.0, description="finger opening before the descent")
    min_open_clearance_mm: float = Field(4.0, ge=1.0, le=30.0, description="per side, around the short side")
    pinch_force_pct: float = Field(40.0, ge=0.0, le=100.0)
    finger_width_mm: float = Field(22.0, gt=0, le=80, description="finger pad size along tool x")
    finger_thickness_mm: float = Field(12.0, gt=0, le=60, description="finger pad size along tool y")
    finger_length_mm: float = Field(60.0, gt=0, le=300, description="fingertips to palm")
    neighbour_clearance_mm: float = Field(3.0, ge=0.0, le=30.0)
    max_recaptures: int = Field(3, ge=0, le=20, description="re-captures when only ambiguous targets remain")
    max_empty_pinches: int = Field(2, ge=1, le=20, description="consecutive pinches on nothing before a fault "
                                   "(the view or the calibration is wrong: looping on it helps nobody)")
    recapture_after_place: bool = True
    speed_pct: float = Field(100.0, gt=0, le=100)
    settle_s: float = Field(0.2, ge=0.0, le=5.0, description="camera settle time after motion")


class Workspace(_Model):
    """Bounds every commanded TCP position must lie in (base frame)."""

    x_mm: tuple[float, float] = (150.0, 650.0)
    y_mm: tuple[float, float] = (-450.0, 450.0)
    z_mm: tuple[float, float] = (-10.0, 520.0)

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        for name in ("x_mm", "y_mm", "z_mm"):
            lo, hi = getattr(self, name)
            if lo >= hi:
                raise ValueError(f"{name}: lower bound {lo} must be below upper bound {hi}")
        return self


class Deadlines(_Model):
    """Seconds of clock time each state may take before it is a timeout (-> fault)."""

    home: float = Field(30.0, gt=0, le=600)
    capture: float = Field(5.0, gt=0, le=600)
    shift: float = Field(15.0, gt=0, le=600)
    detect: float = Field(10.0, gt=0, le=600)
    layer: float = Field(10.0, gt=0, le=600)
    plan: float = Field(5.0, gt=0, le=600)
    pinch: float = Field(30.0, gt=0, le=600)
    lift: float = Field(20.0, gt=0, le=600)
    place: float = Field(30.0, gt=0, le=600)
    fault: float = Field(10.0, gt=0, le=600)
    stopped: float = Field(10.0, gt=0, le=600)


class PluginSection(_Model):
    """A perception plug-in: its kind and options (validated by the plug-in's model)."""

    kind: str
    options: dict[str, Any] = Field(default_factory=dict)


class PerceptionSection(_Model):
    """Detector and layer estimator."""

    detector: PluginSection = PluginSection(kind="classical")
    layers: PluginSection = PluginSection(kind="size_disparity")


class RecorderSection(_Model):
    """The MCAP log."""

    enabled: bool = True
    image_encoding: Literal["jpeg", "png", "raw"] = "jpeg"
    jpeg_quality: int = Field(92, ge=50, le=100)
    flush_interval_s: float = Field(1.0, gt=0, le=60)
    queue_size: int = Field(2048, ge=16, le=1_000_000)
    chunk_size_bytes: int = Field(1 << 20, ge=4096, le=1 << 28)
    # a service runs for weeks: the MCAP writer holds a file's chunk index in memory until the
    # file is finished, so files are rotated by default (null = never, one file per run)
    rotate_mb: float | None = Field(1024, gt=0, le=1_000_000, description="start a new file past this size")
    rotate_s: float | None = Field(3600, gt=0, le=30 * 86400, description="start a new file after this long")


class LoggingSection(_Model):
    """structlog output."""

    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "console", "json"] = "auto"


class ServiceSection(_Model):
    """`monopick serve`: the operator socket (command-line flags override these)."""

    socket_path: str | None = Field(None, description="default $RUNTIME_DIRECTORY/ctl.sock or /run/monopick/ctl.sock")
    group: str | None = Field(None, description="group that may use the socket (mode 0660)")


class SafetySection(_Model):
    """What the safe state does."""

    servo_off_on_fault: bool = False
    open_gripper_on_fault_if_empty: bool = True


class BoardPlacement(_Model):
    """Where a board lies (base frame, its pattern centre) for a layer-depth view. On the sim
    the run places it there itself; on a real cell the operator is asked to."""

    x_mm: float
    y_mm: float
    yaw_deg: float = Field(0.0, ge=-180.0, le=180.0)


def _default_layer_boards() -> tuple[BoardPlacement, ...]:
    # one spot per layer of the default table, fully in the home view, clear of step walls
    return (BoardPlacement(x_mm=420.0, y_mm=65.0), BoardPlacement(x_mm=420.0, y_mm=-65.0),
            BoardPlacement(x_mm=314.0, y_mm=65.0), BoardPlacement(x_mm=314.0, y_mm=-65.0),
            BoardPlacement(x_mm=540.0, y_mm=65.0, yaw_deg=90.0))


class CalibrationRunSection(_Model):
    """`monopick run --mode calibrate`: the poses visited, the board, and what is accepted."""

    board: str = Field("chessboard:9x6:18", description="perception.calibration.BoardSpec text")
    center_pose: PoseList | None = Field(None, description="the pose that sees the board (default cycle.home_pose)")
    poses_n: int = Field(20, ge=3, le=500, description="hand-eye poses (plan_calibration_poses)")
    rot_deg: float = Field(25.0, gt=0.0, le=60.0, description="rotation about each tool axis")
    intrinsics_views: int = Field(12, ge=0, le=500, description="extra views with the board off-centre")
    intrinsics_tilt_deg: float = Field(25.0, ge=0.0, le=60.0)
    intrinsics_spread: float = Field(0.9, ge=0.0, le=1.0, description="of the half-image")
    intrinsics_flags: tuple[str, ...] = Field((), description="e.g. ZERO_TANGENT_DIST, FIX_K3")
    min_views: int = Field(8, ge=3, le=500, description="views with the board found, at least")
    max_rms_px: float = Field(1.0, gt=0.0, le=10.0, description="refuse intrinsics above this RMS")
    max_view_rms_px: float = Field(1.0, gt=0.0, le=10.0, description="drop hand-eye views above this")
    method: Literal["tsai", "park", "horaud", "andreff", "daniilidis"] = "park"
    tol_mm: float = Field(2.0, gt=0.0, le=100.0)
    tol_deg: float = Field(0.5, gt=0.0, le=20.0)
    min_agree: int = Field(3, ge=1, le=5)
    bootstrap: int = Field(50, ge=0, le=10000)
    seed: int = Field(0, ge=0)
    tool_offset_mm: tuple[float, float, float] = Field((0.0, 0.0, 150.0), description="flange -> TCP, for reachability")
    move_timeout_s: float = Field(60.0, gt=0.0, le=600.0)
    capture_timeout_s: float = Field(5.0, gt=0.0, le=120.0)
    settle_s: float = Field(0.3, ge=0.0, le=10.0, description="wait after each move before the capture")
    sim_board_xy_mm: tuple[float, float] = Field((415.0, 25.0), description="sim only: where the board lies when sim.board is unset")
    sim_board_yaw_deg: float = Field(0.0, ge=-180.0, le=180.0)
    board_thickness_mm: float = Field(3.0, ge=0.0, le=50.0, description="pattern height above the surface")
    layer_board: str | None = Field("chessboard:5x4:12", description="board for the layer views (None: skip them)")
    layer_boards: tuple[BoardPlacement, ...] = Field(default_factory=_default_layer_boards,
                                                     description="one placement per layer, nearest first")

    @field_validator("board", "layer_board")
    @classmethod
    def _board_spec(cls, v: str | None) -> str | None:
        if v is None:
            return v
        from perception.calibration import BoardSpec

        return str(BoardSpec.parse(v))

    @field_validator("intrinsics_flags")
    @classmethod
    def _flags(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        allowed = ("FIX_ASPECT_RATIO", "ZERO_TANGENT_DIST", "FIX_K3", "FIX_PRINCIPAL_POINT", "RATIONAL_MODEL")
        bad = [f for f in v if f not in allowed]
        if bad:
            raise ValueError(f"unknown flag(s) {bad}; allowed: {', '.join(allowed)}")
        return v


class Config(_Model):
    """The whole daemon configuration."""

    version: int = Field(CONFIG_VERSION, ge=1, le=CONFIG_VERSION)
    mode: Literal["sim", "real"] = "sim"
    time_scale: float = Field(
        0.0, ge=0.0, le=10000.0,
        description="sim clock speed: N = N x real time, 0 = a fake clock that never waits",
    )
    robot: DeviceSection = DeviceSection(driver="sim")
    gripper: DeviceSection = DeviceSection(driver="sim")
    camera: DeviceSection = DeviceSection(driver="sim")
    sim: dict[str, Any] = Field(default_factory=dict, description="drivers.sim.config.SimCellConfig")
    calibration: CalibrationSection = CalibrationSection()
    target: ObjectSpec = ObjectSpec()
    cycle: CycleSection = CycleSection()
    workspace: Workspace = Workspace()
    deadlines_s: Deadlines = Deadlines()
    perception: PerceptionSection = PerceptionSection()
    recorder: RecorderSection = RecorderSection()
    logging: LoggingSection = LoggingSection()
    safety: SafetySection = SafetySection()
    service: ServiceSection = ServiceSection()
    calibration_run: CalibrationRunSection = CalibrationRunSection()
    source_dir: str | None = Field(None, description="set by the loader: the config file's folder")

    @model_validator(mode="after")
    def _sim_section(self) -> Config:
        if self.mode == "sim":
            from drivers.sim.config import SimCellConfig

            SimCellConfig.model_validate(self.sim)
        return self

    def sim_config(self) -> Any:
        """The validated simulated-cell section."""
        from drivers.sim.config import SimCellConfig

        return SimCellConfig.model_validate(self.sim)


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid configuration ({err.error_count()} problem(s))"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        kind = e["type"]
        given = e.get("input")
        if kind == "extra_forbidden":
            lines.append(f"  {loc}: unknown key (value {given!r}); remove it or check the spelling")
        elif kind == "missing":
            lines.append(f"  {loc}: required key is missing")
        else:
            given_s = repr(given)
            if len(given_s) > 80:
                given_s = given_s[:77] + "..."
            lines.append(f"  {loc}: {e['msg']} (got {given_s})")
    return "\n".join(lines)


def parse_config(data: Any, *, source: str = "<config>") -> Config:
    """Validate a mapping; raise ConfigError with every problem named."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of keys, got {type(data).__name__}")
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_errors(e, source)) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config file ({e.strerror})") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {e}") from e
    if isinstance(data, dict) and "source_dir" in data:
        raise ConfigError(f"{p}: source_dir: unknown key (it is set by the loader)")
    cfg = parse_config(data, source=str(p))
    cfg = cfg.model_copy(update={"source_dir": str(p.resolve().parent)})
    if cfg.calibration.file:
        from perception.calibfile import CalibrationFileError, load_calibration

        cal_path = Path(cfg.calibration.file)
        if not cal_path.is_absolute():
            cal_path = p.resolve().parent / cal_path
        try:
            load_calibration(cal_path, expect_width_px=cfg.calibration.camera.width_px,
                             expect_height_px=cfg.calibration.camera.height_px)
        except CalibrationFileError as e:
            raise ConfigError(f"{p}: calibration.file: {e}") from e
    return cfg


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain data (for the MCAP attachment and `check-config --print`)."""
    return cfg.model_dump(mode="json")
