"""One torch set-up for every command that trains or acts: thread count and flushed denormals."""

from __future__ import annotations

import os


def auto_threads() -> int:
    """Torch threads for this process: the cores it may use, less those other processes keep busy.

    Measured on the 2-core development machine while other jobs kept it at load 8: a tiny Dreamer
    update took 24 ms on one thread and 1.8 s on two (torch's threads wait on each other when a
    core is taken), the default-size update 3.8 s against 30 s. On an idle machine both cores help.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        busy = int(os.getloadavg()[0])
    except (AttributeError, OSError):
        busy = 0
    return max(1, min(cores, cores - busy))


def setup_torch(threads: int | None = None) -> int:
    """Set torch's thread count (default: :func:`auto_threads`) and flush denormals; returns the count.

    Flushing denormals made a Dreamer update 8× faster on CPU. OpenMP threads sleep instead of spin
    while they wait (``OMP_WAIT_POLICY=PASSIVE`` unless set otherwise; effective only before torch is
    first imported): with other jobs on the 2-core machine a SAC gradient step took 590 ms with 2
    spinning threads, 33 ms with 2 passive ones and 32 ms with one thread.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    if threads is None:
        threads = auto_threads()
    torch.set_num_threads(max(1, int(threads)))
    torch.set_flush_denormal(True)
    return torch.get_num_threads()


def bfloat16_note(compute_dtype: str, setting: str) -> str | None:
    """The one-line note for a run whose products are bfloat16 on a CPU that only emulates them
    (slower than float32 there), naming the ``--set`` that turns it off; None otherwise. Imports torch."""
    if compute_dtype != "bfloat16":
        return None
    from cftool import hardware

    if hardware.native_bfloat16():
        return None
    return (
        "Note: this CPU has no native bfloat16 products (AVX-512 BF16 or AMX), so "
        f"{setting}=bfloat16 is emulated and slower than float32: --set {setting}=float32"
    )
