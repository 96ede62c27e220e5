"""Counter-based standard normals (compiled): the random numbers of the environment's noise and jitter.

Every sub-environment's stream is reproducible from its own seed however many sub-environments are
stepped together, and can be drawn inside the parallel loop: the normals of (key, counter, stream)
come from the SplitMix64 sequence (Steele, Lea & Flood 2014) started at a hash of the three (``key``
drawn per episode from the sub-environment's numpy Generator, ``counter`` its step count), each
32-bit half of a word giving the first try of one normal of the 256-layer ziggurat (Marsaglia &
Tsang 2000; numpy's ``standard_normal`` with ``dtype=float32`` uses the same method and table
layout). A normal whose first try fails the fast test (~1 %) continues on a second SplitMix64
sequence of the same (key, counter, stream).
"""

from __future__ import annotations

import numpy as np
from numba import uint32, uint64

from cftool.sim.jit import kernel

_ZIG_R = 3.6541528853610088  # start of the tail of the 256-layer ziggurat (Marsaglia & Tsang 2000)
_ZIG_V = 0.00492867323399  # area of each layer


def _ziggurat_tables():
    """(ki, wi, fi) of the 32-bit ziggurat in numpy's layout (``random_standard_normal_f``): layer i
    spans [0, x_i] × [f(x_i), f(x_{i−1})] with x_255 = r; layer 0 is the base strip with the tail."""
    r, v = _ZIG_R, _ZIG_V

    def f(x):
        return np.exp(-0.5 * x * x)

    x = np.empty(256)
    x[255] = r
    for i in range(254, 0, -1):
        x[i] = np.sqrt(-2.0 * np.log(f(x[i + 1]) + v / x[i + 1]))
    scale = 2.0**23
    wi = np.empty(256)
    wi[0] = v / f(r) / scale
    wi[1:] = x[1:] / scale
    ki = np.empty(256, dtype=np.uint32)
    ki[0] = np.uint32(np.floor(scale * r * f(r) / v))
    ki[1] = 0
    ki[2:] = np.floor(scale * x[1:255] / x[2:]).astype(np.uint32)
    fi = np.empty(256)
    fi[0] = 1.0
    fi[1:] = f(x[1:])
    return ki, wi, fi


_ZIG_KI, _ZIG_WI, _ZIG_FI = _ziggurat_tables()
_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_SPILL = np.uint64(0x5851F42D4C957F2D)
_LOW32 = np.uint64(0xFFFFFFFF)
_M23 = np.uint32(0x007FFFFF)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2⁻⁵³

#: Streams of one (key, counter): the measurement noise and the non-tunables' jitter.
NOISE_STREAM = 0
JITTER_STREAM = 1


@kernel(inline="always")
def _mix(z):
    """SplitMix64's output function (Steele, Lea & Flood 2014; Stafford's mix13)."""
    z = (z ^ (z >> uint64(30))) * _MIX1
    z = (z ^ (z >> uint64(27))) * _MIX2
    return z ^ (z >> uint64(31))


@kernel(inline="always")
def _stream_start(key, counter, stream):
    return _mix(_mix(_mix(uint64(key)) ^ uint64(counter)) ^ uint64(stream))


@kernel(inline="always")
def _words(s0, ubuf, m):
    """The first ``m`` words of the SplitMix64 sequence started at ``s0`` (the loop vectorises)."""
    for j in range(m):
        ubuf[j] = _mix(s0 + uint64(j + 1) * _GAMMA)


@kernel(inline="always")
def _word_half(ubuf, j):
    """32-bit word ``j`` of the stream: the low half of 64-bit word j//2 first."""
    u = ubuf[j >> 1]
    return uint32((u >> uint64(32)) if j & 1 else (u & _LOW32))


@kernel(inline="always")
def _zig_first(r):
    """The ziggurat's first try from the 32-bit word ``r``: (value, accepted)."""
    idx = r & uint32(0xFF)
    rabs = (r >> uint32(9)) & _M23
    x = np.float64(rabs) * _ZIG_WI[idx]
    if (r >> uint32(8)) & uint32(1):
        x = -x
    return x, rabs < _ZIG_KI[idx]


@kernel()
def _zig_slow(r, s):
    """The ziggurat after the first try from word ``r`` failed its fast test: the wedge or tail test,
    and any retries, with fresh uniforms from the SplitMix64 state ``s``. Returns (value, state)."""
    while True:
        idx = r & uint32(0xFF)
        rabs = (r >> uint32(9)) & _M23
        x = np.float64(rabs) * _ZIG_WI[idx]
        if (r >> uint32(8)) & uint32(1):
            x = -x
        if rabs < _ZIG_KI[idx]:
            return x, s
        if idx == 0:  # the tail beyond r (Marsaglia's method)
            while True:
                s += _GAMMA
                u1 = np.float64(_mix(s) >> uint64(11)) * _TO_UNIT
                s += _GAMMA
                u2 = np.float64(_mix(s) >> uint64(11)) * _TO_UNIT
                xx = -(1.0 / _ZIG_R) * np.log1p(-u1)
                yy = -np.log1p(-u2)
                if yy + yy > xx * xx:
                    return (-(_ZIG_R + xx) if (rabs >> uint32(8)) & uint32(1) else _ZIG_R + xx), s
        s += _GAMMA
        u = np.float64(_mix(s) >> uint64(11)) * _TO_UNIT
        if (_ZIG_FI[idx - 1] - _ZIG_FI[idx]) * u + _ZIG_FI[idx] < np.exp(-0.5 * x * x):
            return x, s
        s += _GAMMA
        r = uint32(_mix(s) >> uint64(32))


@kernel()
def _fill_normals(s0, out, ubuf):
    """``out`` ← standard normals of the stream starting at ``s0``: normal j takes 32-bit word j for
    its first try (99 % accept there); the rare rest continue on a spill stream, in order."""
    n = out.shape[0]
    _words(s0, ubuf, (n + 1) // 2)
    rejected = 0
    for j in range(n):
        x, ok = _zig_first(_word_half(ubuf, j))
        out[j] = x
        rejected += not ok
    if rejected:
        s = _mix(s0 ^ _SPILL)
        for j in range(n):
            r = _word_half(ubuf, j)
            if not _zig_first(r)[1]:
                out[j], s = _zig_slow(r, s)


@kernel()
def normals_batch(keys, counters, stream, out):
    """``out[i, :]`` ← the first ``out.shape[1]`` standard normals of (keys[i], counters[i], stream)."""
    ubuf = np.empty((out.shape[1] + 1) // 2, dtype=np.uint64)
    for b in range(out.shape[0]):
        _fill_normals(_stream_start(keys[b], counters[b], stream), out[b], ubuf)
