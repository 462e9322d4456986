"""One worker thread for perception's OpenCV-heavy side work, on the cell PC's second core.

Python holds the GIL in the per-target fits, so two threads on the same Python-heavy work are
slower than one (measured: docs/perception.md); what runs here is work that is mostly inside
OpenCV calls, which release the GIL: the layer stage's images-only filters while the detector
runs (:meth:`perception.fusion.FusedLayerEstimator.prepare`), and the blur verdict and each
target's template matching (with the LK's start: the template's gradients, the first warp)
while the size fits run. Results never depend on which thread did the work.

What a worker thread costs is GIL hand-offs, not GIL time: on this project's virtual 2-core
machine a worker making back-to-back 0.5 ms OpenCV calls slowed a Python-heavy main thread by
~10 % in a quiet hour and ~80 % in a busy one, one making 5 ms calls by almost nothing (the probe
in docs/perception.md). So the worker gets work in few large calls where it can (the
whole-image filters) and no pure-Python work (the FIS check stays on the main thread);
splitting Python-heavy work (the size fits of half the targets) was slower. Sharing the
detector's per-region proposals between the two threads was tried too: no gain.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

_worker: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def worker() -> ThreadPoolExecutor:
    """The worker (one thread, started on first use, for the life of the process)."""
    global _worker
    with _lock:
        if _worker is None:
            _worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception-worker")
        return _worker
