"""One worker thread for perception's OpenCV-heavy side work, on the cell PC's second core.

Python holds the GIL in the per-target fits, so two threads on the same Python-heavy work are
slower than one (measured: docs/perception.md); what runs here is work that is mostly inside
OpenCV calls, which release the GIL: the layer stage's images-only filters while the detector
runs (:meth:`perception.fusion.FusedLayerEstimator.prepare`) and template matching while the
size fits run. Results never depend on which thread did the work. (Sharing the detector's
per-region proposals between the two threads was tried: no gain, the regions' work is mostly
Python between small OpenCV calls.)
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
