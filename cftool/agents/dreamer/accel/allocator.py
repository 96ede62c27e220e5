"""glibc allocator tuning for the Dreamer update: freed memory is kept for the next update."""

from __future__ import annotations

_MALLOC_TUNED = False


def keep_freed_memory() -> None:
    """Let glibc keep freed memory for reuse instead of returning it to the OS (once per process).

    An update allocates and frees the same large temporaries every time (``[B·L, 808]`` decoder
    tensors, ``[H·N, 256]`` head activations). By default glibc serves blocks above its mmap
    threshold with ``mmap`` and trims the heap top on ``free``, so every update page-faults them back
    in. Measured on the default 6p2z update (one thread): 1.7–2.2k minor page faults and ~7 ms of
    system time per update by default, 0.1–0.4k and ≤ 1 ms with these settings; median update
    208, 207, 220 ms against 227, 233, 216 ms in three alternating pairs of runs. No effect off glibc.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
    mallopt(m_mmap_threshold, 32 << 20)  # glibc's maximum: blocks up to 32 MiB come from the heap
    mallopt(m_trim_threshold, 1 << 30)
    mallopt(m_top_pad, 256 << 20)
