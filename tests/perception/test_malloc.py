"""The heap keeps image-sized buffers (perception/malloc.py): no page faults per frame after the first."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from perception.malloc import MMAP_THRESHOLD_BYTES, TRIM_THRESHOLD_BYTES, tune_malloc

ROOT = Path(__file__).resolve().parents[2]

# a "frame": six 1.2 MB buffers (a float32 640 x 480 image each) allocated, written and freed,
# through libc's malloc as numpy, OpenCV and torch do; the minor page faults per frame once warm
# (a page given back to the kernel faults in again when the next frame writes it)
PROBE = """
import ctypes, json, resource
import daemon  # applies the tuning (or not), as every entry point does
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
N = 640 * 480 * 4
def frames(n):
    for _ in range(n):
        bufs = [libc.malloc(N) for _ in range(6)]
        for b in bufs:
            ctypes.memset(b, 1, N)
        for b in bufs:
            libc.free(b)
frames(3)
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
frames(20)
print(json.dumps({"faults_per_frame": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 20}))
"""


def _probe(env_extra: dict[str, str]) -> float:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "MONOPICK_MALLOC"}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["faults_per_frame"])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_heap_reuses_image_buffers_without_page_faults() -> None:
    tuned = _probe({})
    default = _probe({"MONOPICK_MALLOC": "default"})
    # glibc's defaults trim the heap's free top at the end of each frame: all 1,800 pages fault
    # in again every frame (the count seen per capture pair in the perception chain)
    assert default > 1000, default
    assert tuned < 5, tuned


def test_opt_out_and_explicit_settings_win() -> None:
    assert tune_malloc({"MONOPICK_MALLOC": "default"}) == {}
    assert tune_malloc({"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"}) == {}
    got = tune_malloc({"MALLOC_TRIM_THRESHOLD_": "0"})
    assert "malloc_trim_threshold" not in got
    if sys.platform.startswith("linux"):
        assert got == {"malloc_mmap_threshold": MMAP_THRESHOLD_BYTES}
        assert tune_malloc({}) == {"malloc_mmap_threshold": MMAP_THRESHOLD_BYTES,
                                   "malloc_trim_threshold": TRIM_THRESHOLD_BYTES}
