"""The paper's kNN (k = 1, Euclidean, eq. 9) against its XYZ table, with a spatial index.

The table is the paper's "62,525-point dataset" rebuilt from the calibration: a 5-pixel grid over
the image (129 x 97 points at 640 x 480) back-projected to the depth of the cover's top face on
each layer, 12,513 points per layer, 62,565 for five layers. A query is a target's pixel and
estimated depth, back-projected to a camera-frame point; its nearest table point gives the
layer and the snapped XYZ.

The index is a uniform 3-D grid (cell lists in CSR form: one argsort, no Python per point). A
query searches the cube of cells around it and widens until the best distance is inside the
searched cube, so the answer is exact, the same as a linear scan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.geometry import CameraModel


class GridIndex:
    """Exact nearest-neighbour search in 3-D over a uniform grid of cells."""

    def __init__(self, points: np.ndarray, cell_mm: float = 8.0) -> None:
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(self.points) == 0:
            raise ValueError("no points to index")
        self.cell = float(cell_mm)
        self.lo = self.points.min(axis=0)
        self.dims = np.floor((self.points.max(axis=0) - self.lo) / self.cell).astype(np.int64) + 1
        ijk = np.floor((self.points - self.lo) / self.cell).astype(np.int64)
        cid = self._cid(ijk)
        self.order = np.argsort(cid, kind="stable")
        counts = np.bincount(cid, minlength=int(np.prod(self.dims)))
        self.start = np.concatenate([[0], np.cumsum(counts)])
        self._cubes: dict[int, np.ndarray] = {}

    def _cid(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[..., 0] * self.dims[1] + ijk[..., 1]) * self.dims[2] + ijk[..., 2]

    def _cube(self, r: int) -> np.ndarray:
        """Offsets of the (2r + 1)^3 cells around a cell, in ascending cell-id order (cached)."""
        if r not in self._cubes:
            a = np.arange(-r, r + 1)
            gi, gj, gk = np.meshgrid(a, a, a, indexing="ij")
            self._cubes[r] = np.stack([gi.ravel(), gj.ravel(), gk.ravel()], axis=1)
        return self._cubes[r]

    def query(self, q: Sequence[float]) -> tuple[int, float]:
        """Index and distance of the nearest point to ``q``."""
        qv = np.asarray(q, dtype=np.float64).reshape(3)
        c = np.floor((qv - self.lo) / self.cell).astype(np.int64)
        # distance from q to the grid's bounding box: the search must reach at least that far
        r = 1
        max_r = int(self.dims.max()) + int(np.max(np.abs(c))) + 2
        while True:
            # the cube of cells around c, clipped to the grid (the cells inside, in id order)
            ijk = c + self._cube(r)
            ijk = ijk[((ijk >= 0) & (ijk < self.dims)).all(axis=1)]
            if len(ijk):
                cids = self._cid(ijk)
                s, e = self.start[cids], self.start[cids + 1]
                n = e - s
                total = int(n.sum())
                if total > 0:
                    idx = self.order[np.repeat(s - np.cumsum(n) + n, n) + np.arange(total)]
                    d2 = np.sum((self.points[idx] - qv) ** 2, axis=1)
                    j = int(np.argmin(d2))
                    best = math.sqrt(float(d2[j]))
                    # exact once the best lies within the cube's inscribed distance from q
                    inner = (np.minimum(qv - (self.lo + (c - r) * self.cell),
                                        (self.lo + (c + r + 1) * self.cell) - qv)).min()
                    if best <= inner or r >= max_r:
                        return int(idx[j]), best
            r *= 2

    def query_linear(self, q: Sequence[float]) -> tuple[int, float]:
        """The same by a linear scan (for tests)."""
        d2 = np.sum((self.points - np.asarray(q, float).reshape(3)) ** 2, axis=1)
        j = int(np.argmin(d2))
        return j, math.sqrt(float(d2[j]))


class KnnOptions(BaseModel):
    """Options of the XYZ table and its lookup."""

    model_config = ConfigDict(extra="forbid")

    grid_px: int = Field(5, ge=1, le=64, description="table spacing in pixels (the paper's 5)")
    height_mm: float = Field(18.0, ge=0.0, description="top face above the layer surface")
    cell_mm: float = Field(8.0, gt=0.0, description="index cell size")
    max_distance_mm: float = Field(5.0, gt=0.0, description="farther than this from the table: no match")


@dataclass
class KnnResult:
    """The nearest table point: its layer, its XYZ (camera frame), its pixel, the distance."""

    ok: bool
    layer: int
    xyz_cam_mm: tuple[float, float, float]
    pixel: tuple[float, float]
    distance_mm: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"ok": self.ok, "layer": self.layer, "xyz_cam_mm": [round(v, 3) for v in self.xyz_cam_mm],
                "pixel": list(self.pixel), "distance_mm": round(self.distance_mm, 3)}


class XyzTable:
    """The (pixel, layer) -> XYZ table of the paper, with a k = 1 lookup."""

    def __init__(self, camera: CameraModel, layer_depths_mm: Sequence[float], options: KnnOptions | None = None) -> None:
        self.opt = options or KnnOptions()
        self.camera = camera
        g = self.opt.grid_px
        us = np.arange(0, camera.width_px + 1, g, dtype=float)
        vs = np.arange(0, camera.height_px + 1, g, dtype=float)
        uu, vv = np.meshgrid(us, vs)
        px = np.column_stack([uu.ravel(), vv.ravel()])
        norm = camera.undistort_pixels(px)  # once: the same rays for every layer
        pts, layers, pix = [], [], []
        for k, d in enumerate(layer_depths_mm, start=1):
            z = float(d) - self.opt.height_mm
            pts.append(np.column_stack([norm * z, np.full(len(norm), z)]))
            layers.append(np.full(len(norm), k, np.int16))
            pix.append(px)
        self.points = np.vstack(pts)
        self.layers = np.concatenate(layers)
        self.pixels = np.vstack(pix)
        self.per_layer = len(norm)
        self.index = GridIndex(self.points, self.opt.cell_mm)

    def __len__(self) -> int:
        return len(self.points)

    def query_point(self, xyz_cam_mm: Sequence[float]) -> KnnResult:
        """Nearest table point to a camera-frame point."""
        i, d = self.index.query(xyz_cam_mm)
        p = self.points[i]
        return KnnResult(d <= self.opt.max_distance_mm, int(self.layers[i]), (float(p[0]), float(p[1]), float(p[2])),
                         (float(self.pixels[i, 0]), float(self.pixels[i, 1])), float(d))

    def query(self, x_px: float, y_px: float, depth_mm: float) -> KnnResult:
        """A target's pixel and depth -> nearest table point (layer + XYZ)."""
        p = self.camera.backproject(np.array([[x_px, y_px]]), depth_mm)[0]
        return self.query_point(p)
