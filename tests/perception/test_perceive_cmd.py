"""`monopick perceive` / `bench` / `train-detector`: bad input gives a message and exit 2 (or an
empty, well-formed result), never a traceback."""

import json

import cv2
import numpy as np
import pytest

from daemon import perception_cmd
from daemon.cli import DEFAULT_CONFIG, main
from daemon.config import load_config
from perception.types import NON_TARGET, TARGET, Detection

W, H = 640, 480


def _write(path, img):
    cv2.imwrite(str(path), img)
    return str(path)


def _dark(tmp_path, name="dark.png"):
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(40, 2, (H, W, 3)), 0, 255).astype(np.uint8)  # an empty, dark table
    return _write(tmp_path / name, img)


def _config(tmp_path, detector="{kind: rcnn}", layers="{kind: fused}"):
    text = DEFAULT_CONFIG.read_text()
    assert "detector: {kind: rcnn}" in text and "layers: {kind: fused}" in text
    text = text.replace("detector: {kind: rcnn}", f"detector: {detector}")
    text = text.replace("layers: {kind: fused}", f"layers: {layers}")
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return str(p)


def test_an_unreadable_image_exits_2_with_a_message(tmp_path, capsys):
    bad = tmp_path / "x.png"
    bad.write_bytes(b"not an image")
    assert main(["perceive", str(bad), _dark(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not a readable image" in err and "Traceback" not in err


def test_a_missing_image_exits_2(tmp_path, capsys):
    assert main(["perceive", str(tmp_path / "nope.png"), _dark(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_a_wrong_size_image_exits_2(tmp_path, capsys):
    small = _write(tmp_path / "s.png", np.zeros((240, 320, 3), np.uint8))
    assert main(["perceive", small, _dark(tmp_path)]) == 2
    assert "320 x 240" in capsys.readouterr().err


def test_missing_weights_exit_2_with_the_fix(tmp_path, capsys):
    cfg = _config(tmp_path, detector=f"{{kind: rcnn, options: {{weights_path: {tmp_path / 'none.pt'}}}}}")
    assert main(["perceive", _dark(tmp_path), _dark(tmp_path, "b.png"), "--config", cfg]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "train-detector" in err


def test_corrupt_weights_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 100)
    cfg = _config(tmp_path, detector=f"{{kind: rcnn, options: {{weights_path: {bad}}}}}")
    assert main(["perceive", _dark(tmp_path), _dark(tmp_path, "b.png"), "--config", cfg]) == 2
    assert "corrupt" in capsys.readouterr().err


def test_a_bad_baseline_exits_2(tmp_path, capsys):
    assert main(["perceive", _dark(tmp_path), _dark(tmp_path, "b.png"), "--baseline-mm", "-3",
                 "--config", _config(tmp_path)]) == 2
    assert "baseline" in capsys.readouterr().err


def test_an_empty_table_gives_an_empty_well_formed_result(tmp_path, capsys):
    out_png = tmp_path / "ann.png"
    rc = main(["perceive", _dark(tmp_path), _dark(tmp_path, "b.png"), "--config", _config(tmp_path),
               "--json", "--annotate", str(out_png)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["objects"] == [] and res["summary"]["objects"] == 0
    assert "no objects found" in res["notes"]
    assert set(res["timing_ms"]) == {"detect", "layer", "total", "load_weights"}
    assert cv2.imread(str(out_png)) is not None


class _FixedDetector:
    """Returns the given detections whatever the image."""

    def __init__(self, dets):
        self.dets = dets

    def detect(self, image):
        return list(self.dets)


def _det(cls, x, y):
    c = np.array([[x, y], [x + 90, y], [x + 90, y + 65], [x, y + 65]], float)
    return Detection(cls, 0.97, (x, y, x + 90, y + 65), (x + 45, y + 32.5), 5850.0, 310.0, 0.0, 90.0, 65.0, c)


def test_only_non_targets_give_no_layers_and_say_so():
    cfg = load_config(DEFAULT_CONFIG)
    img = np.full((H, W, 3), 40, np.uint8)
    res = perception_cmd.perceive(img, img, cfg, baseline_mm=40.0,
                                  detector=_FixedDetector([_det(NON_TARGET, 100, 100), _det(NON_TARGET, 300, 200)]))
    assert [o["layer"] for o in res["objects"]] == [None, None]
    assert res["summary"]["targets"] == 0 and any("only non-targets" in n for n in res["notes"])


def test_fewer_than_four_targets_is_a_result_with_a_note():
    cfg = load_config(DEFAULT_CONFIG)
    img = np.full((H, W, 3), 40, np.uint8)
    res = perception_cmd.perceive(img, img, cfg, baseline_mm=40.0,
                                  detector=_FixedDetector([_det(TARGET, 100, 100), _det(TARGET, 300, 200)]))
    assert res["summary"]["targets"] == 2 and len(res["objects"]) == 2
    assert any("fewer than the four" in n for n in res["notes"])
    json.dumps(res)  # JSON-ready even when every target is ambiguous (NaN depths become None)


def test_the_table_output_names_every_column(tmp_path):
    cfg = load_config(DEFAULT_CONFIG)
    img = np.full((H, W, 3), 40, np.uint8)
    res = perception_cmd.perceive(img, img, cfg, baseline_mm=40.0, detector=_FixedDetector([_det(TARGET, 100, 100)]))
    text = perception_cmd.format_table(res)
    for word in ("class", "conf", "box px", "centroid px", "orient", "depth mm", "layer", "xyz cam mm", "time:"):
        assert word in text
    perception_cmd.annotate(img, res, str(tmp_path / "a.png"))
    with pytest.raises(perception_cmd.InputError):
        perception_cmd.annotate(img, res, str(tmp_path / "a.unknown-extension"))


def test_tool_options_are_the_modules_own():
    import argparse

    from perception.cli_args import bench_args, train_args

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="c")
    perception_cmd.register(sub)
    a = p.parse_args(["train-detector", "--samples", "7", "--epochs", "2"])
    assert (a.samples, a.epochs) == (7, 2)
    b = p.parse_args(["bench", "--pairs", "3", "--reference", "object"])
    assert (b.pairs, b.reference) == (3, "object")
    ref_t = {x.dest for x in train_args(argparse.ArgumentParser())._actions}
    assert ref_t <= {x.dest for x in sub.choices["train-detector"]._actions}
    ref_b = {x.dest for x in bench_args(argparse.ArgumentParser())._actions}
    assert ref_b <= {x.dest for x in sub.choices["bench"]._actions}
