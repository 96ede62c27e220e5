"""What every compiled (numba) kernel of :mod:`cftool.sim` shares: the compile options, the lane width,
a disk cache keyed on all the kernel sources, and a notice before the first compile.

**Options.** :func:`kernel` is ``numba.njit`` with the kernels' fast-math flags and
``error_model="numpy"`` (divisions follow IEEE: inf/nan instead of an exception, which would keep the
loops from vectorising; the callers check the results), or with numba's defaults (``fast=False``)
where a kernel must repeat numpy's operations bit for bit.

**Cache.** numba's ``cache=True`` keys a function's cached machine code on its own source file only,
but a kernel is compiled together with the kernels it calls, which live in other files here
(:mod:`~cftool.sim.measurement` calls :mod:`~cftool.sim.eigensolver` and
:mod:`~cftool.sim.random_normals`): an edit to a callee would leave its callers' cached code stale.
So every kernel's cache entry is stamped with the SHA-256 of all the files in
:data:`KERNEL_SOURCES` (one edit anywhere recompiles every kernel, as when they were one file). This
uses numba's cache-locator classes (not a public API); where they differ (another numba), the kernels
fall back to numba's own ``cache=True``.

**Notice.** Compiling the kernels takes tens of seconds (measured on the 2-core development
machine: the first ``cftool simulate`` of an install 50 s of CPU time, the environment's measurement
kernels 26 s more at its first step; from the cache about 2 s). Before the first compile of a
cftool kernel in a process (numba's ``numba:compile`` event, which fires on a cache miss only) one
line goes to stderr: :data:`COMPILE_NOTICE`.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from numba import njit
from numba.core import event

#: Reassociation and fused multiply-adds, but IEEE inf/nan semantics kept (the caller checks them).
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}

#: Instances processed together: every loop of the eigendecomposition runs innermost over them (in
#: real arithmetic, so the loops compile to SIMD instructions and the latency of one instance's
#: dependent operations overlaps with the others'). A batch's instances go LANES at a time, the
#: remainder (and batches smaller than LANES, e.g. a single environment) through the one-instance
#: kernel; the two agree to rounding (~1e-13), not bit for bit (fused multiply-adds differ). A batch
#: is split over threads in whole groups of LANES (:func:`cftool.sim.threads.run_split`).
LANES = 8

#: The files (in this folder) whose compiled functions call each other; their joint hash stamps the cache.
KERNEL_SOURCES = ("jit.py", "eigensolver.py", "random_normals.py", "measurement.py", "assembly.py")

#: Printed once per process, on stderr, before a cftool kernel is compiled (not when it is loaded).
COMPILE_NOTICE = "cftool: compiling the simulator kernels (first use only, about a minute)…"


def sources_stamp(folder: Path, names=KERNEL_SOURCES) -> str:
    """SHA-256 over the names and contents of ``names`` in ``folder`` (a missing file counts as empty)."""
    digest = hashlib.sha256()
    for name in names:
        path = Path(folder) / name
        digest.update(name.encode() + b"\0")
        digest.update(path.read_bytes() if path.is_file() else b"")
        digest.update(b"\0")
    return digest.hexdigest()


SOURCES_STAMP = sources_stamp(Path(__file__).parent)


def _kernel_cache_class():
    """numba's ``FunctionCache`` with every locator's source stamp extended by :data:`SOURCES_STAMP`,
    or None where this numba's caching classes do not look as expected."""
    try:
        from numba.core import caching

        class _Stamped:
            def get_source_stamp(self):
                return (super().get_source_stamp(), SOURCES_STAMP)

        locators = [type(cls.__name__, (_Stamped, cls), {}) for cls in caching.CompileResultCacheImpl._locator_classes]
        impl = type("KernelCacheImpl", (caching.CompileResultCacheImpl,), {"_locator_classes": locators})
        return type("KernelCache", (caching.FunctionCache,), {"_impl_class": impl})
    except (ImportError, AttributeError, TypeError):
        return None


#: The cache class of every kernel (None: numba's own, per source file).
KernelCache = _kernel_cache_class()


def kernel(*, fast: bool = True, **options):
    """``numba.njit(**options)``, cached (:data:`KernelCache`); ``fast``: the kernels' fast-math flags
    and IEEE division (else numba's defaults: the exact operations numpy does)."""
    if fast:
        options = {"fastmath": FASTMATH, "error_model": "numpy", **options}

    def wrap(fn):
        dispatcher = njit(**options)(fn)
        if KernelCache is None:
            dispatcher.enable_caching()
        else:
            dispatcher._cache = KernelCache(dispatcher.py_func)
        return dispatcher

    return wrap


class _CompileNotice(event.Listener):
    """Writes :data:`COMPILE_NOTICE` to stderr at the first compile of a ``cftool`` function."""

    def __init__(self):
        self.shown = False

    def on_start(self, ev):
        if self.shown:
            return
        dispatcher = (ev.data or {}).get("dispatcher")
        module = getattr(getattr(dispatcher, "py_func", None), "__module__", None) or ""
        if module == "cftool" or module.startswith("cftool."):
            self.shown = True
            if sys.stderr is not None:  # (none under pythonw)
                print(COMPILE_NOTICE, file=sys.stderr, flush=True)

    def on_end(self, ev):
        pass


#: The listener (one per process); tests reset its ``shown``.
COMPILE_LISTENER = _CompileNotice()
event.register("numba:compile", COMPILE_LISTENER)
