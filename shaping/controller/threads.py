"""Thread counts of the controller process, set in one place.

The controller's numeric stages are small (a (1737 x 16) thin SVD, 12 x 12
solves, sparse LUs of a few thousand unknowns, Open3D KNN on a few
thousand points). A BLAS or OpenMP pool of several threads buys nothing
on them and, on a 2-core robot PC where the camera driver, LCM and a
browser also run, its spinning threads fight every other thread: the
servo stage's 1 ms SVD took 40-100 ms inside the loop with one busy
process beside it. So the controller runs single-threaded
numerics:

| pool | how | count |
|---|---|---|
| OpenBLAS / MKL (numpy's and scipy's own copies) | threadpoolctl, at run time | `numeric_threads` |
| OpenMP (gmsh's, where loaded) | threadpoolctl, at run time | `numeric_threads` |
| Open3D's TBB (its k-NN, ICP, voxel grid, ray casting) | `open3d.utility.set_max_threads` | `numeric_threads` |
| numba | not used: our kernels are serial (`_fem_kernels.py`, no `parallel=True`) | - |
| Drake | its systems run on the simulator's thread; Meshcat serves on its own | - |

`configure()` loads the libraries whose pools it limits (numpy, scipy,
Open3D) and applies the limit to every pool threadpoolctl finds and to
Open3D's (Open3D 0.20 runs its parallel loops on TBB, which threadpoolctl
does not see: this table named its libgomp until 2026-12, and Open3D ran
on every core whatever the setting; beside a busy process its k-NN took
the same time on one thread as on two); it is
called by `run_diagram.py` and the benchmarks before anything is built.
`SHAPING_NUMERIC_THREADS` overrides the count (0: leave the libraries'
defaults). `benchmarks/controller_rate.py` and the stage timings of a run
(`timing_ms`, `stages_s`) measure the effect.
"""

from __future__ import annotations

import os

_LIMITER = None  # the threadpoolctl limiter, kept alive for the process


def configure(numeric_threads: int | None = None) -> dict:
    """Limits every BLAS and OpenMP pool of the process; returns what was
    found and set ({library: threads})."""
    global _LIMITER
    if numeric_threads is None:
        numeric_threads = int(os.environ.get("SHAPING_NUMERIC_THREADS", "1"))
    import numpy  # noqa: F401  (load the pools before limiting them)
    import open3d
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info, threadpool_limits

    if numeric_threads > 0:
        _LIMITER = threadpool_limits(limits=numeric_threads)
        open3d.utility.set_max_threads(numeric_threads)
    found = {f"{p['internal_api']}:{os.path.basename(p['filepath'])}": p["num_threads"] for p in threadpool_info()}
    found["tbb:open3d"] = open3d.utility.get_max_threads()
    return found
