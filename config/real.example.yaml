# monopick: an EXAMPLE config for the real cell (docs/wiring.md). Copy it to config/real.yaml,
# fill in what commissioning measured, then check it and each device before the first run:
#   monopick check-config config/real.yaml
#   monopick probe --config config/real.yaml
# Device names are the udev symlinks of config/systemd/99-monopick.rules.
version: 1
mode: real                 # wall-clock time; no simulated cell

# MELFA RV-3SD on a CR1D/CR2D controller, R3 protocol over RS-232C (drivers/melfa.py,
# MelfaConfig: unknown keys are rejected). The controller's serial parameters must match.
robot:
  driver: melfa
  options:
    url: /dev/monopick-robot   # or socket://192.168.0.20:10001 (Ethernet, port 10001)
    baudrate: 9600             # 9600 8E2 is the usual R3 setting; check the controller's
    bytesize: 8
    parity: E
    stopbits: 2
    terminator: "\r"           # CR; "\r\n" if the controller's parameter says CR+LF
    reply_timeout_s: 1.0
    pacing_s: 0.1              # >= 100 ms between commands while a robot program runs
    override_pct: 10           # start slow; raise once the cell is proven
    servo_on_connect: true
    servo_off_on_disconnect: true
    completion: exec2          # or poll (EXECMOV, then DSTATE/PPOSF) if EXEC2= is refused
    position_variable: P1
    structure_flags: [7, 0]
    busy_retries: 3

# Robotiq 3-Finger over Modbus RTU on RS-485 (drivers/robotiq.py, RobotiqConfig).
gripper:
  driver: robotiq
  options:
    url: /dev/monopick-gripper
    baudrate: 115200           # the gripper's factory setting, 8N1, id 9
    parity: N
    stopbits: 1
    device_id: 9
    mode: pinch
    reply_timeout_s: 0.2
    speed_pct: 50
    open_force_pct: 20
    # fingertip span (mm) against the position byte in pinch mode: a PLACEHOLDER, measure it
    # (docs/wiring.md, "Calibrate the span table")
    calibration: [[0, 75.0], [255, 0.0]]
    empty_close_position: 255  # where the fingers stop closing on nothing (measure it)
    held_margin: 5
    min_contact_fingers: 2

# Logitech C920 on the end effector (drivers/c920.py, C920Config). Focus, exposure and white
# balance are fixed and belong to the intrinsics calibration: change them, recalibrate.
camera:
  driver: c920
  options:
    device: /dev/monopick-camera   # or /dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_<serial>-video-index0
    width_px: 640
    height_px: 480
    fourcc: MJPG
    fps: 30
    buffer_size: 1
    focus_absolute: 0
    exposure: 250
    white_balance_k: 4000
    settle_s: 0.3

# What commissioning measured. calibration.file (relative to this file's folder) overrides the
# camera, hand-eye and layer values below part by part; the example file holds the sim's values.
calibration:
  file: calibration.example.yaml
  camera: {width_px: 640, height_px: 480, fx: 622.0, fy: 622.0, cx: 319.8, cy: 241.3,
           dist: [0.1208, -0.2616, 0.0, 0.0, 0.1031]}
  hand_eye: {translation_mm: [0.0, 70.0, -140.0], rotation_abc_deg: [0.3, -0.2, 0.5]}
  layer_depths_mm: [291, 323, 333, 353, 373]
  # the stepped table as a fixture (measure the step edges in the robot base frame)
  table:
    x_edges_mm: [150, 264, 370, 470, 576, 700]
    y_edges_mm: [-220, -131, 0, 131, 220]
    layer_grid: [[5, 5, 5, 5, 5], [5, 4, 2, 4, 5], [5, 3, 1, 5, 5], [5, 5, 5, 5, 5]]

target: {length_mm: 53, width_mm: 38, height_mm: 18}

cycle:
  home_pose: [400, 70, 233, 180, 0, 0]     # TCP at the capture pose
  baseline_mm: 40
  approach_above_mm: 60
  pinch_above_surface_mm: 3
  lift_above_lowest_mm: 400
  place_pose: [250, -300, 140, 180, 0, 0]
  open_width_mm: 75
  min_open_clearance_mm: 4
  pinch_force_pct: 40
  max_recaptures: 3
  max_empty_pinches: 2                     # pinches on nothing in a row, then a fault
  recapture_after_place: true
  settle_s: 0.3

workspace: {x_mm: [150, 650], y_mm: [-450, 450], z_mm: [-10, 520]}

# Real motions at a 10 % override are slow: generous deadlines until the override is raised.
deadlines_s: {home: 120, capture: 10, shift: 60, detect: 10, layer: 10, plan: 5, pinch: 120,
              lift: 120, place: 120}

# The shipped detector weights were trained on renders of the simulated cell: before production,
# check them on real captures (`monopick perceive`, `monopick train-detector --evaluate-only` on
# labelled images) and retrain if needed; calibrate `layers.options.blur.min_score` on the lens.
perception:
  detector: {kind: rcnn}
  layers: {kind: fused}

recorder: {enabled: true, image_encoding: jpeg, flush_interval_s: 1.0}
logging: {level: info, format: auto}
safety: {servo_off_on_fault: false}
