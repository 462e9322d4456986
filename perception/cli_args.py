"""Command-line options of the perception tools, in a module without heavy imports: the
tools' own ``main`` and ``monopick``'s sub-commands build their parsers from these."""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector.pt"


def train_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``train-detector`` options."""
    ap.add_argument("--samples", type=int, default=600, help="training renders")
    ap.add_argument("--epochs", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-samples", type=int, default=100, help="held-out renders for the metrics")
    ap.add_argument("--jitter-fraction", type=float, default=0.1, help="renders at a jittered pose (slow)")
    ap.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="no training: evaluate the weights at --out and update their metrics")
    return ap


def bench_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``bench`` options."""
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timing passes over the pairs (medians of all)")
    ap.add_argument("--source", choices=("sim", "synthetic"), default="sim")
    ap.add_argument("--blur-fraction", type=float, default=0.0, help="sim pairs with motion blur")
    ap.add_argument("--detections", choices=("detector", "truth"), default="detector",
                    help="layer on the detector's output, or on ground-truth masks (layering alone)")
    ap.add_argument("--reference", choices=("frame", "object", "both", "none"), default="both",
                    help="the paper's block matching over the whole frame (faithful), each object's box, both")
    ap.add_argument("--no-detail", action="store_true", help="skip the per-cue timings")
    ap.add_argument("--inline", action="store_true",
                    help="also time production with its helper process's work done inline (offload: inline)")
    ap.add_argument("--json", help="also write the report as JSON here")
    return ap
