"""Compile mcalflow's numba kernels into ``$NUMBA_CACHE_DIR`` at image build time.

``mcalflow run`` warms the kernels in the driver before the workers start
(:func:`mcalflow.pipeline.warmup.warm_kernels`), but in a container every pod starts
from the image: without a warm cache baked in, every new driver compiles for ~10-60 s
and any worker that runs before it does compiles too. This script measures two objects
of a small MEDS file for every estimator, with and without a ``noise_cutouts`` field
(the optional arrays select different kernel signatures), so that a run loads the
machine code from the cache.

Run it as the image's user with ``NUMBA_CACHE_DIR`` and ``NUMBA_CPU_NAME`` set as they
will be at run time (numba keys its cache on the CPU name and features).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import numpy as np

from mcalflow.config import ESTIMATORS, MetacalConfig
from mcalflow.io import write_meds
from mcalflow.pipeline.warmup import warm_kernels
from mcalflow.stamps import StampBatch
from mcalflow.testing import exponential_batch


def _with_noise_and_mask(batch: StampBatch) -> StampBatch:
    """The batch with a fixnoise field and a bad-pixel mask, as simulations write."""
    rng = np.random.default_rng(0)
    bmask = np.zeros(batch.image.shape, np.int32)
    bmask[:, 20, 20] = 1
    return StampBatch.from_arrays(batch.image, batch.weight, batch.psf, bmask=bmask,
                                  noise=rng.normal(0.0, 0.05, batch.image.shape))


def main() -> int:
    """Warm every estimator on two MEDS layouts; print the seconds spent."""
    if not os.environ.get("NUMBA_CACHE_DIR"):
        print("warm_numba: NUMBA_CACHE_DIR is not set", file=sys.stderr)
        return 2
    plain = exponential_batch(4, (0.02, 0.0), noise=0.05, seed=1, ring=False)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, batch in (("plain", plain), ("noise+bmask", _with_noise_and_mask(plain))):
            path = os.path.join(tmp, f"{name}.fits")
            write_meds(path, batch)
            for estimator in sorted(ESTIMATORS):
                seconds = warm_kernels(path, MetacalConfig(estimator=estimator), quiet=True)
                print(f"warm_numba: {name:12s} {estimator:6s} {seconds:6.1f} s", flush=True)
    print(f"warm_numba: cache in {os.environ['NUMBA_CACHE_DIR']} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
