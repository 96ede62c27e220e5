"""The compiled kernels' former home, kept so that ``from cftool.sim._kernels import X`` still works.

The kernels live by concern in:

- :mod:`cftool.sim.jit`: compile options, :data:`LANES`, the cache, the first-compile notice;
- :mod:`cftool.sim.eigensolver`: the fast path, :func:`pole_residue_batch`;
- :mod:`cftool.sim.threads`: the batch split over the cores (:func:`run_split`, :func:`kernel_threads`);
- :mod:`cftool.sim.random_normals`: the counter-based normals (:func:`normals_batch`);
- :mod:`cftool.sim.measurement`: the environment's measurement and the mask evaluation (:func:`measure_batch`);
- :mod:`cftool.sim.assembly`: the circuit matrices of a batch (:func:`prepared_batch`).

New code imports from those modules. The names below are the same objects (setting a module
attribute here, e.g. to patch ``measure_batch``, does not reach the callers: patch the owning module).
"""

from cftool.sim.assembly import prepared_batch
from cftool.sim.eigensolver import pole_residue_batch
from cftool.sim.jit import LANES
from cftool.sim.measurement import measure_batch, measure_rows
from cftool.sim.random_normals import JITTER_STREAM, NOISE_STREAM, normals_batch
from cftool.sim.threads import (
    PARALLEL_MIN_BATCH,
    kernel_threads,
    run_split,
    set_kernel_threads,
)

__all__ = [
    "JITTER_STREAM",
    "LANES",
    "NOISE_STREAM",
    "PARALLEL_MIN_BATCH",
    "kernel_threads",
    "measure_batch",
    "measure_rows",
    "normals_batch",
    "pole_residue_batch",
    "prepared_batch",
    "run_split",
    "set_kernel_threads",
]
