"""Leafbot: detect, localize and cut leaves at the stem."""

import os

# One BLAS thread per process, unless the environment says otherwise (set before numpy
# loads, so it must stay here, above any import of numpy). Every leafbot service is its own
# process and its linear algebra is small (3 x 3 blocks, batched); OpenBLAS's worker
# threads only contend with the process's other threads (Open3D's ray casting) and with
# the other services for the few cores. On this project's 2-core machine a (100k, 3) @
# (3, 3) float32 product took 24 ms with OpenBLAS's default threads beside Open3D's ray
# casting and 0.27 ms with one thread; `leafbot bench camera` moving 11.6 -> 18.6 fps.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
del _var

__version__ = "0.1.0"
