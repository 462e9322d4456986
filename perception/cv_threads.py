"""OpenCV on one thread while a capture pair is perceived.

Perception calls OpenCV a few hundred times per pair on small patches (object windows, edge
profiles, template strips). With its default thread pool (one worker per core) each call is
split across both cores of the cell's PC and the split costs more than it saves: measured on
the bench's sim pairs, one thread took a third less CPU time for detect + layer (72 -> 48 ms per
pair, on two shared cores) and no more wall-clock time. Large whole-frame work elsewhere (the
simulator's renderer, the paper's dense reference) keeps the pool, so the setting is scoped to
the perception calls and restored afterwards; nested and concurrent scopes share one
restore (the last to leave restores the count found by the first).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

_lock = threading.Lock()
_depth = 0
_saved = 1


def stop_opencv_pool() -> None:
    """Stop OpenCV's worker threads now, if whole-frame work started them (the simulator's
    renderer, the bench's reference chain); they start again at the next parallel call that
    may use them. The first single-threaded scope would stop them anyway, by joining them; the
    layer stage does it before its helper process takes the other core (:mod:`perception.helper`),
    because a join then had to wait for a pool thread to get a core: the detector took ~3 ms
    longer per pair on this 2-core machine (docs/perception.md)."""
    import cv2

    with _lock:
        if _depth == 0:
            n = cv2.getNumThreads()
            if n != 1:
                cv2.setNumThreads(1)
                cv2.setNumThreads(n)


@contextmanager
def opencv_single_threaded() -> Iterator[None]:
    """Run the block with ``cv2.setNumThreads(1)``; the previous count is restored on exit."""
    import cv2

    global _depth, _saved
    with _lock:
        if _depth == 0:
            _saved = cv2.getNumThreads()
            if _saved != 1:
                cv2.setNumThreads(1)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved != 1:
                cv2.setNumThreads(_saved)
