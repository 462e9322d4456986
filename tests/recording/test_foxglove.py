"""The Foxglove view of a log: well-known schemas, messages that follow them, derived in the
writer thread from what the controller logged."""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader

from daemon import foxglove as fx
from tests.recording.schema_check import problems

# The published field sets (github.com/foxglove/schemas, schemas/jsonschema/*.json).
PUBLISHED_FIELDS = {
    "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
    "foxglove.CameraCalibration": {"timestamp", "frame_id", "width", "height", "distortion_model", "D", "K",
                                   "R", "P"},
    "foxglove.ImageAnnotations": {"circles", "points", "texts"},
    "foxglove.FrameTransforms": {"transforms"},
    "foxglove.SceneUpdate": {"deletions", "entities"},
    "foxglove.Log": {"timestamp", "level", "message", "name", "file", "line"},
}


def _read(path):
    with open(path, "rb") as fh:
        r = make_reader(fh)
        schemas = {}
        msgs = []
        for schema, channel, message in r.iter_messages(log_time_order=True):
            schemas[schema.name] = (schema.encoding, json.loads(schema.data))
            msgs.append((channel.topic, schema.name, json.loads(message.data), channel.message_encoding))
    return schemas, msgs


@pytest.fixture(scope="module")
def demo(demo_log):
    return _read(demo_log)


def test_each_foxglove_schema_has_the_published_fields(demo):
    schemas, _ = demo
    for name, fields in PUBLISHED_FIELDS.items():
        enc, sc = schemas[name]
        assert enc == "jsonschema" and sc["title"] == name
        assert set(sc["properties"]) == fields, name


def test_every_foxglove_message_follows_its_schema(demo):
    schemas, msgs = demo
    seen = Counter()
    for topic, name, body, enc in msgs:
        if not name.startswith("foxglove."):
            continue
        assert enc == "json"
        errs = problems(body, schemas[name][1])
        assert not errs, f"{topic}: {errs[:3]}"
        seen[name] += 1
    assert set(seen) == set(PUBLISHED_FIELDS)


def test_calibration_is_written_once_with_the_controllers_camera(demo):
    _, msgs = demo
    cals = [b for t, _, b, _ in msgs if t == fx.TOPIC_CALIBRATION]
    assert len(cals) == 1
    (cal,) = cals
    raw = next(b for t, _, b, _ in msgs if t == "/monopick/calibration")
    cam = raw["camera"]
    assert cal["K"] == [cam["fx"], 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0]
    assert cal["D"] == cam["dist"] and cal["frame_id"] == "camera"
    assert (cal["width"], cal["height"]) == (cam["width_px"], cam["height_px"])


def test_annotations_carry_the_first_image_timestamp_and_both_boxes(demo):
    _, msgs = demo
    first_image_ts = {}
    for (t, _, b, _), nxt in zip(msgs, msgs[1:], strict=False):
        if t == "/camera/image" and nxt[0] == "/camera/image/meta":
            first_image_ts.setdefault(nxt[2]["cycle"], b["timestamp"])
    targets = {b["cycle"]: b["targets"] for t, _, b, _ in msgs if t == "/monopick/targets"}
    anns = [b for t, _, b, _ in msgs if t == fx.TOPIC_ANNOTATIONS]
    with_depth = [a for a in anns if any(" mm" in x["text"] for x in a["texts"])]
    assert len(with_depth) == len(targets)
    for cycle, ann in zip(sorted(targets), with_depth, strict=True):
        n = len(targets[cycle])
        assert len(ann["points"]) == 2 * n  # the double box: outer (confidence) and inner (depth)
        assert {p["timestamp"]["sec"] * 10**9 + p["timestamp"]["nsec"] for p in ann["points"]} == {
            first_image_ts[cycle]["sec"] * 10**9 + first_image_ts[cycle]["nsec"]}
        depth_texts = [x["text"] for x in ann["texts"] if " mm" in x["text"]]
        assert any(f"L{t['layer']}" in s for t in targets[cycle] if t["layer"] for s in depth_texts)


def test_every_capture_has_base_tool_and_tool_camera_transforms(demo):
    _, msgs = demo
    captured_at = [b["tool_pose"] for t, _, b, _ in msgs if t == "/camera/image/meta"]
    tf_by_ts = defaultdict(set)
    base_tool = []
    for t, _, b, _ in msgs:
        if t == fx.TOPIC_TF:
            for tr in b["transforms"]:
                tf_by_ts[(tr["timestamp"]["sec"], tr["timestamp"]["nsec"])].add(
                    (tr["parent_frame_id"], tr["child_frame_id"]))
                if tr["child_frame_id"] == "tool":
                    base_tool.append(tr)
    assert sum(1 for v in tf_by_ts.values() if {("base", "tool"), ("tool", "camera")} <= v) >= len(captured_at)
    # translation in metres, the robot's pose in mm
    pose = captured_at[0]
    assert any(abs(tr["translation"]["x"] * 1000 - pose[0]) < 1e-6 and abs(tr["translation"]["z"] * 1000 - pose[2])
               < 1e-6 for tr in base_tool)


def test_targets_get_frames_and_scene_objects(demo):
    _, msgs = demo
    targets = [b for t, _, b, _ in msgs if t == "/monopick/targets"]
    frames = {tr["child_frame_id"] for t, _, b, _ in msgs if t == fx.TOPIC_TF for tr in b["transforms"]}
    placed = [i for i, t in enumerate(targets[0]["targets"]) if all(map(math.isfinite, t["xyz_cam_mm"]))]
    assert placed and any(not t["xyz_cam_mm"] or not all(map(math.isfinite, t["xyz_cam_mm"]))
                          for t in targets[0]["targets"])  # non-targets have no position: no frame
    assert {f"target/{targets[0]['cycle']}/{i}" for i in placed} <= frames
    objs = [b for t, _, b, _ in msgs if t == fx.TOPIC_SCENE_OBJECTS]
    assert len(objs) == len(targets)
    assert objs[0]["deletions"][0]["type"] == 1  # the previous cycle's objects go
    assert len(objs[0]["entities"][0]["cubes"]) == len(placed)  # a cube where a position is known
    table = [b for t, _, b, _ in msgs if t == fx.TOPIC_SCENE_TABLE]
    assert len(table) == 1 and len(table[0]["entities"][0]["cubes"]) == 20  # the 4 x 5 fixture cells
    plans = [b for t, _, b, _ in msgs if t == fx.TOPIC_SCENE_PLANS]
    assert plans and plans[0]["entities"][0]["arrows"]


def test_log_events_become_foxglove_log_with_mapped_levels(demo):
    _, msgs = demo
    logs = [b for t, _, b, _ in msgs if t == fx.TOPIC_LOG]
    assert logs and all(b["level"] in (1, 2, 3, 4, 5) for b in logs)
    assert any(b["message"].startswith("transition ") and b["level"] == 2 for b in logs)
    assert fx.log_event({"event": "x", "level": "error"}, 5)["level"] == 4
    assert fx.log_event({"event": "x", "level": "warning"}, 5)["level"] == 3
    raw = [b for t, _, b, _ in msgs if t == "/monopick/log"]
    assert len(raw) == len(logs)  # the structured event kept, its Foxglove view beside it


@pytest.mark.parametrize("angles", [(180, 0, 0), (180, 0, 90), (0, 0, 0), (30, -40, 170), (179, 1, -91)],
                         ids=lambda a: "abc=" + ",".join(map(str, a)))
def test_quaternion_matches_the_rotation_matrix(angles):
    from perception.geometry import abc_to_matrix

    r = abc_to_matrix(*angles)
    q = fx.quaternion(r)
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(back, r, atol=1e-9)


def test_the_layout_shows_only_topics_a_log_has(demo):
    from tests.recording.conftest import ROOT

    _, msgs = demo
    topics = {t for t, _, _, _ in msgs}
    layout = json.loads((ROOT / "config" / "foxglove" / "monopick-layout.json").read_text())
    used = set()
    for pid, cfg in layout["configById"].items():
        im = cfg.get("imageMode") or {}
        used |= {im[k] for k in ("imageTopic", "calibrationTopic") if im.get(k)}
        used |= set(im.get("annotations", {}))
        if pid.startswith("3D!"):
            used |= set(cfg["topics"])
        if cfg.get("topicPath"):
            used.add(cfg["topicPath"].split(".")[0])
        used |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        if cfg.get("topicToRender"):
            used.add(cfg["topicToRender"])
    assert used and used <= topics, used - topics

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])
