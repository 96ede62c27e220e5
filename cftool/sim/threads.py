"""Splitting a compiled kernel's batch over the cores (Python threads over ``nogil`` kernels).

Not numba's ``prange``: numba's OpenMP layer shares libgomp with torch and resets torch's thread count
on every parallel call (measured: a pinned 1-thread Dreamer update went back to 2 threads and ran 25x
slower on a loaded machine), and its work-queue layer scaled poorly inside the environment's step loop
(an 8p4z step of 256 sub-envs: 11.1 µs an instance in the kernel with 2 work-queue threads against
7.0 µs with two Python threads, 11.5 µs serial; benchmarks/env_calibration.py measures the whole step).
"""

from __future__ import annotations

import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from itertools import count

from cftool.sim.jit import LANES

#: Below this batch size one thread does it all: handing chunks to another costs more than it saves.
PARALLEL_MIN_BATCH = 32
_SPLIT_THREADS: int | None = None
_SPLIT_POOL: ThreadPoolExecutor | None = None
_SPLIT_LOCK = threading.Lock()
_WARNED: set[str] = set()


def kernel_threads() -> int:
    """Threads a batched kernel call uses: :func:`set_kernel_threads`, else ``CFTOOL_SIM_THREADS``,
    else the cores this process may run on."""
    if _SPLIT_THREADS is not None:
        return _SPLIT_THREADS
    env = os.environ.get("CFTOOL_SIM_THREADS")
    if env:
        try:
            return _positive(int(env))
        except ValueError:
            if env not in _WARNED:
                _WARNED.add(env)
                warnings.warn(f"CFTOOL_SIM_THREADS={env!r} is not a positive integer; using every core", stacklevel=2)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _positive(n: int) -> int:
    if n < 1:
        raise ValueError(f"kernel threads must be >= 1, got {n}")
    return n


def set_kernel_threads(n: int | None) -> None:
    """Pin the kernels' thread count (``None``: back to the default of :func:`kernel_threads`)."""
    global _SPLIT_THREADS
    _SPLIT_THREADS = None if n is None else _positive(int(n))


def _split_pool(workers: int) -> ThreadPoolExecutor:
    global _SPLIT_POOL
    with _SPLIT_LOCK:
        if _SPLIT_POOL is None or _SPLIT_POOL._max_workers < workers:
            if _SPLIT_POOL is not None:
                _SPLIT_POOL.shutdown(wait=False)
            _SPLIT_POOL = ThreadPoolExecutor(workers, thread_name_prefix="cftool-kernel")
        return _SPLIT_POOL


def run_split(kernel, batch: int, args: tuple) -> None:
    """``kernel(lo, hi, *args)`` over ``[0, batch)`` in chunks of whole lane groups, on
    :func:`kernel_threads` threads (the caller's among them). The chunks (two a thread, so a thread
    that the OS delays does not hold the others up) go to whichever thread is free; each writes its
    own rows of the outputs, so the result does not depend on the split."""
    threads = kernel_threads()
    groups = -(-batch // LANES)
    if batch < PARALLEL_MIN_BATCH or threads == 1 or groups < 2:
        kernel(0, batch, *args)
        return
    threads = min(threads, groups)
    n_chunks = min(groups, 2 * threads)
    per = -(-groups // n_chunks) * LANES
    bounds = [(lo, min(batch, lo + per)) for lo in range(0, batch, per)]
    ticket = count()

    def worker() -> None:
        while (i := next(ticket)) < len(bounds):  # next() on a count is atomic under the GIL
            kernel(bounds[i][0], bounds[i][1], *args)

    pool = _split_pool(threads - 1)
    futures = [pool.submit(worker) for _ in range(threads - 1)]
    worker()
    for future in futures:
        future.result()
