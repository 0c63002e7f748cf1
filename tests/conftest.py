"""Test-session settings: single-threaded numerics (the machines are 2 shared cores; threaded BLAS on tiny
matrices only adds contention), also for the subprocesses some tests start."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

from threadpoolctl import threadpool_limits  # noqa: E402

_LIMITS = threadpool_limits(limits=1)
