"""Keep freed image-sized buffers in the process instead of giving them back to the kernel.

Every capture pair allocates and frees a few dozen buffers of 0.1-2 MB (grey and float copies
of the frames, filter outputs, remap grids, network crops). glibc serves blocks above its
mmap threshold (128 kB, adapting upwards) with a fresh ``mmap`` and trims the heap's free top
above its trim threshold, so the pages of those buffers went back to the kernel at each free
and were faulted in again, zeroed, at the next pair: about 1,800 minor page faults per pair,
some 15-25 % of the perception chain's time on this machine's virtual CPUs (docs/perception.md).

The real-time Linux recipe is to stop both: here a high mmap threshold (image buffers come from
the heap) and a high trim threshold (the heap keeps its free pages). The cost is that the
resident size stays at the heap's high-water mark (measured by ``make soak``). Set
``MONOPICK_MALLOC=default`` to leave glibc's defaults, or glibc's own ``MALLOC_*_`` /
``GLIBC_TUNABLES`` variables, which this never overrides. Not glibc (musl, macOS): nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: blocks up to this size come from the heap (a full-HD BGR frame is 6.2 MB)
MMAP_THRESHOLD_BYTES = 16 * 1024 * 1024
#: the heap keeps up to this much free memory at its top
TRIM_THRESHOLD_BYTES = 128 * 1024 * 1024


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name or "libc.so.6")
        lib.gnu_get_libc_version  # noqa: B018 (glibc only: mallopt's parameters are glibc's)
    except (OSError, AttributeError):
        return None
    return lib


def tune_malloc(environ: dict[str, str] | os._Environ[str] | None = None) -> dict[str, int]:
    """Apply the thresholds unless the environment says otherwise; returns what was set."""
    env = os.environ if environ is None else environ
    if env.get("MONOPICK_MALLOC", "").lower() == "default":
        return {}
    if "GLIBC_TUNABLES" in env and "glibc.malloc" in env["GLIBC_TUNABLES"]:
        return {}
    lib = _libc()
    if lib is None:
        return {}
    done: dict[str, int] = {}
    for var, param, value in (("MALLOC_MMAP_THRESHOLD_", M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
                              ("MALLOC_TRIM_THRESHOLD_", M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)):
        if var in env:
            continue
        if lib.mallopt(ctypes.c_int(param), ctypes.c_int(value)) == 1:
            done[var.strip("_").lower()] = value
    return done
