"""The monopick daemon: config, controller, recorder, CLI and service.

On two cores, BLAS and OpenMP thread pools that spin-wait against OpenCV and the controller's
threads made the perception chain 5-30 x slower (docs/perception.md), so one thread each is the
default for every entry point; this runs before numpy is first imported through ``daemon``.
An explicit setting in the environment wins.
"""

import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

# the same for the heap: image-sized buffers stay in the process (perception/malloc.py)
from perception.malloc import tune_malloc as _tune_malloc  # noqa: E402

_tune_malloc()
