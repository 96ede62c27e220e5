"""Probes of the machine a run computes on, for every layer that needs them (training, tracking).

A neutral bottom module: it imports nothing of cftool, and torch only inside the probe.
"""

from __future__ import annotations


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (oneDNN's check: AVX-512 BF16 or AMX); imports torch."""
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False
