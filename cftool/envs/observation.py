"""Decoding an observation back into the S-parameters it holds (the layout of :mod:`cftool.envs.core`).

An observation ``[8·F]`` is point-major: for each of the F grid points ``[Re S11, Im S11, Re S12,
Im S12, Re S21, Im S21, Re S22, Im S22]``, i.e. the float64 view of a complex ``[F, 4]`` array.
The environment packs the measured response this way; the extraction tuner fits its circuit model
to it and the evaluation figure draws it.
"""

from __future__ import annotations

import numpy as np

from cftool.sim.network import SParameters
from cftool.spec import FilterSpec


def observation_to_s(observation: np.ndarray, n_freq: int) -> np.ndarray:
    """Complex S-parameters ``[K, 4, F]`` (S11, S12, S21, S22) from observations ``[K, 8·F]`` (one
    observation ``[8·F]`` gives K = 1); a view of ``observation`` when it is float64 and contiguous."""
    o = np.ascontiguousarray(observation, dtype=np.float64)
    return o.view(np.complex128).reshape(-1, n_freq, 4).transpose(0, 2, 1)


def observation_sparams(spec: FilterSpec, observation: np.ndarray, freq_hz: np.ndarray | None = None) -> SParameters:
    """The response observations hold, as :class:`SParameters` of batch K (``[K, 8·F]``, or batch 1
    for one ``[8·F]``), on the spec's grid (``freq_hz``, in Hz, when the caller has it already)."""
    s = observation_to_s(observation, spec.grid.points)
    return SParameters(spec.freq_hz() if freq_hz is None else freq_hz, s[:, 0], s[:, 1], s[:, 2], s[:, 3])
