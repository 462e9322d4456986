"""Blur check: the variance of the Laplacian over the object regions (or the whole image).

Vibration of the end effector blurs a capture (the paper's method 3 case); a blurred image
widens edges and inflates perimeters, so rather than guessing, perception asks for a
re-capture. The score is scale-dependent (texture, contrast, exposure), so the check compares
against an absolute threshold and, for a pair, the two captures against each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from perception.types import Detection


def laplacian_variance(image: np.ndarray, boxes: Sequence[tuple[float, float, float, float]] | None = None,
                       *, margin_px: int = 4, presmooth_sigma_px: float = 1.0) -> float:
    """Variance of the 3x3 Laplacian over the boxes (grown by ``margin_px``), or the whole image.

    A light Gaussian first (``presmooth_sigma_px``) keeps sensor noise, whose Laplacian variance
    is 20 sigma^2 and would otherwise dominate the score, from hiding the edges' sharpness.
    """
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    g: np.ndarray = gray.astype(np.float32)
    if presmooth_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), presmooth_sigma_px)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=1)
    mask = _box_mask(gray.shape, boxes, margin_px)
    if mask is None:
        return float(lap[1:-1, 1:-1].var())
    vals = lap[mask]
    return float(vals.var()) if vals.size > 1 else 0.0


def _box_mask(shape: tuple[int, int], boxes: Sequence[tuple[float, float, float, float]] | None,
              margin_px: int) -> np.ndarray | None:
    """The boxes (grown by ``margin_px``) as a mask; None = the whole image but its 1-px rim."""
    if not boxes:
        return None
    h, w = shape
    mask = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in boxes:
        mask[max(1, int(y0) - margin_px):min(h - 1, int(y1) + margin_px + 1),
             max(1, int(x0) - margin_px):min(w - 1, int(x1) + margin_px + 1)] = True
    return mask


def sharpness_maps(image: np.ndarray, *, presmooth_sigma_px: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Laplacian and the two gradients of the (pre-smoothed) grey image: what
    :func:`sharpness_ratio` averages; computed once per image when several regions are scored.

    The gradients are the plain 3x3 Sobel sums, 8 x the central-difference gradient:
    :func:`ratio_from_maps` divides their energy by 64 (a scale inside ``cv2.Sobel`` is an
    extra pass over the image)."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    g: np.ndarray = gray if gray.dtype == np.float32 else gray.astype(np.float32)
    if presmooth_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), presmooth_sigma_px)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=1)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return lap, gx, gy


#: :func:`sharpness_maps`' gradients are 8 x the central difference: energy x 64
_SOBEL_ENERGY = 64.0


def ratio_from_maps(lap: np.ndarray, gx: np.ndarray, gy: np.ndarray, mask: np.ndarray | None) -> float:
    """Variance of ``lap`` / mean of ``gx^2 + gy^2`` (central differences) over ``mask`` (None =
    all but the 1-px rim).

    From first and second moments (``cv2.meanStdDev``): no squared-gradient image and no
    boolean gathers, a few times cheaper than the numpy way. Over a mask, the moments of the
    maps multiplied by it (zeros outside) over the whole image, rescaled to the mask's pixel
    count: the same sums, and three times faster than ``meanStdDev``'s own masked path.
    """
    import cv2

    if mask is None:
        lap, gx, gy = lap[1:-1, 1:-1], gx[1:-1, 1:-1], gy[1:-1, 1:-1]
        m_l, s_l = cv2.meanStdDev(lap)
        m_x, s_x = cv2.meanStdDev(gx)
        m_y, s_y = cv2.meanStdDev(gy)
        e = float(s_x[0, 0] ** 2 + m_x[0, 0] ** 2 + s_y[0, 0] ** 2 + m_y[0, 0] ** 2) / _SOBEL_ENERGY
        return float(s_l[0, 0] ** 2) / e if e > 1e-9 else 0.0
    n = float(np.count_nonzero(mask))
    if n == 0:
        return 0.0
    mf = mask.astype(np.float32)
    sums = []  # (sum, sum of squares) over the mask
    for a in (lap, gx, gy):
        m, sd = cv2.meanStdDev(cv2.multiply(a, mf))
        sums.append((float(m[0, 0]) * a.size, (float(sd[0, 0]) ** 2 + float(m[0, 0]) ** 2) * a.size))
    mean_l = sums[0][0] / n
    var_l = max(0.0, sums[0][1] / n - mean_l * mean_l)
    e = (sums[1][1] + sums[2][1]) / n / _SOBEL_ENERGY
    return var_l / e if e > 1e-9 else 0.0


def sharpness_ratio(image: np.ndarray, boxes: Sequence[tuple[float, float, float, float]] | None = None,
                    *, margin_px: int = 4, presmooth_sigma_px: float = 1.0) -> float:
    """Variance of the Laplacian divided by the mean squared gradient, over the boxes (or all).

    A step edge blurred to width w has gradients ~ C / w and a Laplacian ~ C / w^2, so the ratio
    goes as 1 / w^2 whatever the contrast C: lighting and exposure cancel, which the plain
    variance of the Laplacian does not (measured on sim renders: sharp pairs 0.42-0.47 under all
    lighting, >= 2 px of motion blur 0.12-0.36; the plain variance overlaps, 37-100 vs 6-49).
    """
    maps = sharpness_maps(image, presmooth_sigma_px=presmooth_sigma_px)
    return ratio_from_maps(*maps, _box_mask(maps[0].shape, boxes, margin_px))


class BlurOptions(BaseModel):
    """Thresholds of the blur check."""

    model_config = ConfigDict(extra="forbid")

    metric: Literal["normalized", "variance"] = Field(
        "normalized", description="normalized: Laplacian variance / gradient energy; variance: the plain one")
    min_score: float = Field(0.38, ge=0.0, description="below this the first capture is blurred "
                             "(normalized; for 'variance' about 30 on the sim)")
    max_ratio: float = Field(1.25, ge=1.0, description="sharper/blurrier capture of a pair above this: blurred")
    margin_px: int = Field(4, ge=0, le=50)
    presmooth_sigma_px: float = Field(1.0, ge=0.0, le=5.0)


@dataclass
class BlurVerdict:
    """Whether to trust the capture(s), with the scores."""

    blurred: bool
    scores: tuple[float, ...]  # (first capture over its objects, then each capture whole)
    reason: str = ""


@dataclass
class PreparedImages:
    """:meth:`BlurCheck.prepare`: per image its (Laplacian, gx, gy) maps and its whole-image score."""

    maps: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    whole: tuple[float, ...]


class BlurCheck:
    """Asks for a re-capture when a capture, or one of the pair, is blurred."""

    Options = BlurOptions

    def __init__(self, options: BlurOptions | dict | None = None) -> None:
        self.opt = options if isinstance(options, BlurOptions) else BlurOptions.model_validate(options or {})

    def score(self, image: np.ndarray, boxes: Sequence[tuple[float, float, float, float]] | None = None) -> float:
        """The configured sharpness score."""
        fn = sharpness_ratio if self.opt.metric == "normalized" else laplacian_variance
        return fn(image, boxes, margin_px=self.opt.margin_px, presmooth_sigma_px=self.opt.presmooth_sigma_px)

    def prepare(self, images: Sequence[np.ndarray]) -> PreparedImages | None:
        """The part of :meth:`check` that needs no detections: each image's filter maps and its
        whole-image score (None for the ``variance`` metric, which has no such split). Pure
        OpenCV work: it can run on another thread while the detector runs."""
        if self.opt.metric != "normalized":
            return None
        maps = [sharpness_maps(im, presmooth_sigma_px=self.opt.presmooth_sigma_px) for im in images]
        return PreparedImages(maps, tuple(ratio_from_maps(*m, None) for m in maps))

    def check(self, images: Sequence[np.ndarray], detections: Sequence[Detection] | None = None, *,
              prepared: PreparedImages | None = None) -> BlurVerdict:
        """Score the first image over the detections' boxes, and every image whole
        (``prepared``: :meth:`prepare` of the same images, done earlier)."""
        boxes = [d.box_px for d in detections] if detections else None
        # absolute: the first capture over its objects (the boxes belong to it);
        # relative: the whole captures against each other (the objects moved between them)
        if prepared is None:
            prepared = self.prepare(images)
        if prepared is not None:  # each image filtered once, its regions scored from that
            m0 = prepared.maps[0]
            first = ratio_from_maps(*m0, _box_mask(m0[0].shape, boxes, self.opt.margin_px))
            whole = prepared.whole
        else:
            first = self.score(images[0], boxes)
            whole = tuple(self.score(im) for im in images)
        scores = (first, *whole)
        if first < self.opt.min_score:
            return BlurVerdict(True, scores, f"capture 1 blurred (sharpness {first:.3g} < "
                               f"{self.opt.min_score:.3g}): re-capture")
        if len(whole) > 1 and min(whole) > 0 and max(whole) / min(whole) > self.opt.max_ratio:
            i = int(np.argmin(whole))
            return BlurVerdict(True, scores, f"capture {i + 1} much blurrier than the other "
                               f"({max(whole) / min(whole):.2f}x): re-capture")
        return BlurVerdict(False, scores)
