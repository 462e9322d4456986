# monopick: the simulated cell (the default; what `make demo` and the tests run).
# Every key is validated on load; `monopick check-config config/sim.yaml` checks a file.
version: 1
mode: sim
# Simulated seconds per wall second; 0 = a fake clock that never waits (fastest, deterministic).
time_scale: 0

# The devices: the REAL serial drivers (drivers/melfa.py, drivers/robotiq.py) talking to
# emulators of the simulated cell started in this process (drivers/sim/wiring.py); options are
# the drivers' own (MelfaConfig, RobotiqConfig; url = the emulator's) plus `emulator:`.
# `driver: sim` instead = in-process sim devices, no serial code (perception evaluation).
robot:
  driver: sim-serial
  options:
    override_pct: 100          # the sim's speed model is at 100 %
    pacing_s: 0.0              # no robot program runs: direct commands need no 100 ms pacing
    reply_timeout_s: 1.0
    completion: exec2
    emulator: {transport: pty}   # tcp = R3 over socket://127.0.0.1:PORT
gripper:
  driver: sim-serial
  options:
    mode: pinch
    speed_pct: 100
    open_force_pct: 20
    calibration: [[0, 75.0], [255, 0.0]]   # shared by the driver and the emulator
    emulator: {activation_s: 1.0, full_stroke_fast_s: 1.0}
camera: {driver: sim}

# The simulated world (drivers/sim/config.py: SimCellConfig). Its defaults model the paper's
# cell: five layers at camera depths 291, 323, 333, 353, 373 mm from the capture pose.
sim:
  # the demo tray: as many objects as the visible table holds with every target pickable
  world: {min_objects: 12, max_objects: 14, target_fraction: 0.5, attempts_per_object: 800}

# What the controller believes (measured on commissioning day; here equal to the sim's truth).
calibration:
  camera: {width_px: 640, height_px: 480, fx: 622.0, fy: 622.0, cx: 319.8, cy: 241.3,
           dist: [0.1208, -0.2616, 0.0, 0.0, 0.1031]}
  hand_eye: {translation_mm: [0.0, 70.0, -140.0], rotation_abc_deg: [0.3, -0.2, 0.5]}
  layer_depths_mm: [291, 323, 333, 353, 373]
  # the stepped table as a fixture (keeps fingers and palm off the steps; not used for layers)
  table:
    x_edges_mm: [150, 264, 370, 470, 576, 700]
    y_edges_mm: [-220, -131, 0, 131, 220]
    layer_grid: [[5, 5, 5, 5, 5], [5, 4, 2, 4, 5], [5, 3, 1, 5, 5], [5, 5, 5, 5, 5]]

target: {length_mm: 53, width_mm: 38, height_mm: 18}

cycle:
  home_pose: [400, 70, 233, 180, 0, 0]     # TCP at the capture pose: camera ~373 mm above layer 5
  baseline_mm: 40                          # the Shift, along the camera's +x
  approach_above_mm: 60
  pinch_above_surface_mm: 3                # the paper's safe pinch height
  lift_above_lowest_mm: 400
  place_pose: [250, -300, 140, 180, 0, 0]  # above the box
  open_width_mm: 75
  min_open_clearance_mm: 4
  pinch_force_pct: 40
  max_recaptures: 3
  recapture_after_place: true
  settle_s: 0.2

workspace: {x_mm: [150, 650], y_mm: [-450, 450], z_mm: [-10, 520]}

deadlines_s: {home: 30, capture: 5, shift: 15, detect: 10, layer: 10, plan: 5, pinch: 30,
              lift: 20, place: 30}

# the paper's pipeline (docs/perception.md): R-CNN detector (weights in perception/weights/),
# known size + disparity fused, FIS and kNN checks. The first version: {kind: classical} and
# {kind: size_disparity}.
perception:
  detector: {kind: rcnn}
  layers: {kind: fused}

recorder: {enabled: true, image_encoding: png, flush_interval_s: 1.0}
logging: {level: info, format: auto}
safety: {servo_off_on_fault: false}
