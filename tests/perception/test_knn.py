"""The XYZ table and its k = 1 lookup."""

import numpy as np
import pytest

from perception.bench import C920_640
from perception.geometry import CameraModel
from perception.knn import GridIndex, KnnOptions, XyzTable

LAYERS = [291.0, 323.0, 333.0, 353.0, 373.0]


def test_table_is_129_by_97_per_layer_62565_in_all():
    table = XyzTable(C920_640, LAYERS)
    assert table.per_layer == 129 * 97
    assert len(table) == 62565


def test_grid_index_is_exact_against_a_linear_scan():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-100, 100, (5000, 3))
    idx = GridIndex(pts, cell_mm=7.0)
    for q in rng.uniform(-130, 130, (300, 3)):
        i, d = idx.query(q)
        j, e = idx.query_linear(q)
        assert d == pytest.approx(e)
        assert np.allclose(pts[i], pts[j]) or d == pytest.approx(e)


def test_table_index_is_exact_against_a_linear_scan():
    cam = CameraModel(640, 480, 622.0, 622.0, 319.8, 241.3, (0.1208, -0.2616, 0.0, 0.0, 0.1031))
    table = XyzTable(cam, LAYERS)
    rng = np.random.default_rng(1)
    for _ in range(100):
        p = cam.backproject(rng.uniform([0, 0], [640, 480])[None], rng.uniform(260, 380))[0]
        assert table.index.query(p)[1] == pytest.approx(table.index.query_linear(p)[1])


@pytest.mark.parametrize("layer", [1, 2, 3, 4, 5])
def test_a_point_on_a_layer_finds_that_layer(layer):
    table = XyzTable(C920_640, LAYERS)
    r = table.query(200.0, 300.0, LAYERS[layer - 1] - 18.0 + 1.0)
    assert r.ok and r.layer == layer
    assert r.distance_mm < 3.0
    assert abs(r.pixel[0] - 200.0) <= 2.5 and abs(r.pixel[1] - 300.0) <= 2.5


def test_a_point_far_from_the_table_is_not_a_match():
    table = XyzTable(C920_640, LAYERS, KnnOptions(max_distance_mm=5.0))
    assert not table.query(320.0, 240.0, 200.0).ok
