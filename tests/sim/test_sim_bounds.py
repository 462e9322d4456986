"""The simulator's memory stays bounded over a long run: the renderer's texture LRU and the
cell's event history (a soak or a service runs the sim for days)."""

from __future__ import annotations

import numpy as np

import drivers.sim.cell as cell_mod
import drivers.sim.render as render_mod
from drivers.sim.render import Renderer
from drivers.sim.world import KIND_BLOCK, KIND_COVER, SimObject, empty_world
from perception.geometry import CameraModel, make_transform, rot_x
from perception.types import NON_TARGET, TARGET

# a small camera: the texture cache does not depend on the image size, the test's time does
SMALL = CameraModel(160, 120, 155.5, 155.5, 79.9, 60.3)
DOWN = make_transform(rot_x(180.0), (420.0, 50.0, 373.0))


def _tray(cfg, n: int, seed: int):
    """``n`` objects in a row over layer 1, textures seeded per tray (as a new tray is)."""
    w = empty_world(cfg)
    objs = []
    for i in range(n):
        x, y = 380.0 + 12.0 * (i % 7), 20.0 + 15.0 * (i // 7)
        kind, cls = (KIND_COVER, TARGET) if i % 2 == 0 else (KIND_BLOCK, NON_TARGET)
        objs.append(SimObject(i, cls, kind, 30.0, 20.0, 18.0, x, y, 0.0, w.surface_z_at(x, y) + 18.0,
                              w.layer_at(x, y), texture_seed=seed * 1000 + i))
    w.objects = objs
    return w


def test_texture_cache_keeps_at_most_its_size_and_never_changes_the_image(cfg):
    small, big = Renderer(SMALL, supersample=1, texture_cache=4), Renderer(SMALL, supersample=1,
                                                                          texture_cache=1000)
    for tray in range(5):
        w = _tray(cfg, 3, tray)
        a, b = small.render(w, DOWN), big.render(w, DOWN)
        assert np.array_equal(a.image, b.image)  # the cache only saves work
        assert len(small._tex) <= 4
    assert len(big._tex) == 15  # every tray's textures were new: an unbounded cache keeps them all


def test_a_world_larger_than_the_cache_keeps_its_own_textures(cfg, monkeypatch):
    r = Renderer(SMALL, supersample=1, texture_cache=2)
    built: list[int] = []
    real = render_mod.object_texture
    monkeypatch.setattr(render_mod, "object_texture", lambda o: built.append(o.id) or real(o))
    w = _tray(cfg, 6, 0)
    r.render(w, DOWN)
    first = len(built)
    r.render(w, DOWN)  # the next frame of the same tray: nothing rebuilt (no thrashing)
    assert first == 6 and len(built) == first
    r.render(_tray(cfg, 1, 1), DOWN)  # a smaller world: back to the configured size
    assert len(r._tex) == 2


def test_cell_events_keep_the_latest_and_count_on(cfg, monkeypatch):
    kept = 5
    monkeypatch.setattr(cell_mod, "EVENTS_KEPT", kept)
    cell = cell_mod.SimCell(cfg, 0)
    for i in range(3 * kept):
        cell.gripper_open(40.0 + i)
    assert len(cell.events) == kept
    seqs = [e.seq for e in cell.events]
    assert seqs == list(range(3 * kept - kept, 3 * kept))  # the latest, numbered from the run's start
