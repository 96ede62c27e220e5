"""Simulator: coupling matrix → S-parameters, batched (see :mod:`cftool.sim.circuit`)."""

from cftool.sim.circuit import (
    lowpass_frequency,
    s_parameters,
    s_parameters_direct,
    s_parameters_loop,
    s_parameters_numpy,
)
from cftool.sim.network import PARAMETERS, SParameters

__all__ = [
    "PARAMETERS",
    "SParameters",
    "lowpass_frequency",
    "s_parameters",
    "s_parameters_direct",
    "s_parameters_loop",
    "s_parameters_numpy",
]
