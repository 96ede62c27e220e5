"""The environment's measurement (compiled), and the one mask evaluation every caller uses.

:func:`measure_batch` continues the fast path (:mod:`cftool.sim.eigensolver`) per instance: complex
Gaussian noise on every S-parameter (:mod:`cftool.sim.random_normals`, stream
:data:`~cftool.sim.random_normals.NOISE_STREAM`), the float32 observation, and the masks of the
measured response. :func:`measure_rows` does the same from a clean response computed elsewhere (the
direct solve). The masks are evaluated by :func:`_mask_row`, which :func:`mask_batch` also runs over
any responses: :class:`cftool.sim.masks.MaskEvaluator` calls it, so the reward, the ``simulate`` table
and the evaluation's failures per mask are one computation, bit for bit.

``masks`` (:attr:`cftool.sim.masks.MaskEvaluator.tables`): per mask the S-parameter index (S11, S12,
S21, S22), is-upper-bound, level dB, and the offsets of its points into the array of grid indices.
"""

from __future__ import annotations

import numpy as np
from numba import uint32, uint64

from cftool.sim.eigensolver import (
    _eig_lanes,
    _forms_lane,
    _forms_one,
    _lanes_work,
    _residues_lanes,
    _work_one,
)
from cftool.sim.jit import LANES, kernel
from cftool.sim.random_normals import (
    _SPILL,
    NOISE_STREAM,
    _mix,
    _stream_start,
    _word_half,
    _words,
    _zig_first,
    _zig_slow,
)
from cftool.sim.threads import run_split


@kernel(inline="always")
def _mask_row(row, mrow, masks, worst, violation):
    """The mask report of one response ``mrow`` (point-major ``[8·F]``, the observation's order) into
    ``worst[row]`` and ``violation[row]``: per mask its worst point (dB, ``10·log10 max(|S|², 1e-30)``,
    nan for a mask without points) and the summed violation (dB) over the points that miss the level.
    """
    param, upper, level, start, points = masks
    for m in range(param.shape[0]):
        # Σ over violating points of |10·log10|S|² − level| as 10·log10 of their product (one
        # logarithm per 8 points: each factor lies in [1e-30, ~1], so 8 of them stay in range).
        p = param[m]
        threshold = 10.0 ** (0.1 * level[m])  # |S|² at the level
        logs = 0.0
        prod = 1.0
        count = 0
        if upper[m]:
            extreme = 0.0
            for i in range(start[m], start[m + 1]):
                f = points[i]
                a2 = mrow[8 * f + 2 * p] ** 2 + mrow[8 * f + 2 * p + 1] ** 2
                extreme = max(extreme, a2)
                if a2 > threshold:
                    prod *= a2
                    count += 1
                    if count % 8 == 0:
                        logs += np.log10(prod)
                        prod = 1.0
            total = 10.0 * (logs + np.log10(prod)) - count * level[m]
        else:
            extreme = np.inf
            for i in range(start[m], start[m + 1]):
                f = points[i]
                a2 = mrow[8 * f + 2 * p] ** 2 + mrow[8 * f + 2 * p + 1] ** 2
                extreme = min(extreme, a2)
                if a2 < threshold:
                    prod *= max(a2, 1e-30)
                    count += 1
                    if count % 8 == 0:
                        logs += np.log10(prod)
                        prod = 1.0
            total = count * level[m] - 10.0 * (logs + np.log10(prod))
        worst[row, m] = 10.0 * np.log10(max(extreme, 1e-30)) if start[m + 1] > start[m] else np.nan
        violation[row, m] = max(total, 0.0) if count else 0.0


@kernel()
def _measure_row(row, pm, mrow, ubuf, key, counter, sigma, masks, obs, measured, worst, violation):
    """Noise, observation and mask report of one instance whose clean response is ``pm`` (point-major
    ``[8·F]``, the observation's order); ``mrow`` receives the measured response.

    Noise: ``sigma·z_j`` on entry j, z the normals of (key, counter, NOISE_STREAM) as
    :func:`cftool.sim.random_normals._fill_normals` draws them. ``obs[row]``: float32, clipped to
    [−1, 1]. ``measured[row]`` (when ``measured`` has rows): the measured response, float64, same
    layout. ``worst[row]``, ``violation[row]``: :func:`_mask_row` of the measured response.
    """
    n = pm.shape[0]
    s0 = _stream_start(key, counter, NOISE_STREAM)
    _words(s0, ubuf, n // 2)  # n = 8·F is even
    rejected = 0
    for w in range(n // 2):  # both halves of each word (the loop vectorises)
        u = ubuf[w]
        for h in range(2):
            x, ok = _zig_first(uint32(u >> uint64(32 * h)))
            mrow[2 * w + h] = pm[2 * w + h] + sigma * x
            rejected += not ok
    if rejected:
        s = _mix(s0 ^ _SPILL)
        for j in range(n):
            r = _word_half(ubuf, j)
            if not _zig_first(r)[1]:
                x, s = _zig_slow(r, s)
                mrow[j] = pm[j] + sigma * x
    for j in range(n):
        obs[row, j] = np.float32(min(max(mrow[j], -1.0), 1.0))
    if measured.shape[0]:
        for j in range(n):
            measured[row, j] = mrow[j]
    _mask_row(row, mrow, masks, worst, violation)


@kernel()
def _measure_range(lo, hi, B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition):
    n, nf = B.shape[1], lam.shape[0]
    w = _lanes_work(n, nf) if hi - lo >= LANES else _lanes_work(1, 1)  # (what goes unused stays small)
    w1 = _work_one(n, nf) if (hi - lo) % LANES else _work_one(1, 1)
    mrow, pm, ubuf = w[16], w[17], w[18]
    b0 = lo
    while b0 + LANES <= hi:
        _eig_lanes(B, b0, w)
        _residues_lanes(m_s, m_l, b0, w)
        for l in range(LANES):
            b = b0 + l
            condition[b] = _forms_lane(l, lam, w)
            if condition[b] < np.inf:
                _measure_row(b, pm, mrow, ubuf, keys[b], counters[b], sigma, masks, obs, measured, worst, violation)
        b0 += LANES
    for b in range(b0, hi):
        condition[b] = _forms_one(b, B, m_s, m_l, lam, w1)
        if condition[b] < np.inf:
            _measure_row(b, w1[-2], w1[-3], w1[-1], keys[b], counters[b], sigma, masks, obs, measured, worst, violation)


@kernel(nogil=True)
def _measure_chunk(lo, hi, B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition):
    _measure_range(lo, hi, B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition)


def measure_batch(B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition) -> None:
    """The fast path fused with the measurement (:func:`_measure_row`) of every instance of ``B``.

    ``obs`` ``[batch, 8·F]`` float32, ``measured`` ``[batch, 8·F]`` float64 (or ``[0, 8·F]`` to skip
    it), ``worst``/``violation`` ``[batch, n_masks]``. Instances flagged in ``condition`` (see
    :func:`cftool.sim.eigensolver.pole_residue_batch`) are left for the caller, which redoes them with
    the direct solve and :func:`measure_rows` — as it does for any instance above its own condition limit.
    ``masks``: (parameter index, is-upper-bound, level dB, point offsets, point indices) arrays.
    """
    args = (B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition)
    run_split(_measure_chunk, B.shape[0], args)


@kernel()
def measure_rows(clean, rows, keys, counters, sigma, masks, obs, measured, worst, violation):
    """The measurement (:func:`_measure_row`) of the instances ``rows`` from their clean response
    ``clean`` ``[4, len(rows), F]`` (S11, S12, S21, S22)."""
    n_freq = clean.shape[2]
    pm = np.empty(8 * n_freq)
    mrow = np.empty(8 * n_freq)
    ubuf = np.empty(4 * n_freq, dtype=np.uint64)
    for i in range(rows.shape[0]):
        b = rows[i]
        for p in range(4):
            for f in range(n_freq):
                pm[8 * f + 2 * p] = clean[p, i, f].real
                pm[8 * f + 2 * p + 1] = clean[p, i, f].imag
        _measure_row(b, pm, mrow, ubuf, keys[b], counters[b], sigma, masks, obs, measured, worst, violation)


@kernel()
def mask_batch(responses, masks, worst, violation):
    """The mask report (:func:`_mask_row`) of every row of ``responses`` ``[batch, 8·F]`` (float64,
    point-major, the observation's order) into ``worst`` / ``violation`` ``[batch, n_masks]``."""
    for b in range(responses.shape[0]):
        _mask_row(b, responses[b], masks, worst, violation)
