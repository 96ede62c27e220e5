"""Mask requirements: how far a response is from meeting its spec.

For every mask the violation of a grid point is its distance in dB to the wrong side of the level
(0 where the point meets it). The environment's reward, the ``simulate`` table and the evaluation's
failures per mask all come from one computation: the compiled :func:`cftool.sim.measurement._mask_row`,
which the environment's measurement runs fused with the noise and :meth:`MaskEvaluator.evaluate` runs
on any response (so the two agree bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cftool.sim.network import PARAMETERS, SParameters
from cftool.spec import FilterSpec


@dataclass(frozen=True)
class MaskReport:
    """Per-instance, per-mask results; arrays are ``[batch, n_masks]`` unless noted."""

    worst_db: np.ndarray  # the mask's worst point (max for ≤ masks, min for ≥ masks)
    margin_db: np.ndarray  # distance of the worst point to the level, > 0 when met
    violation_db: np.ndarray  # summed point-to-level distances of the violating points
    passed: np.ndarray  # bool

    @property
    def tuned(self) -> np.ndarray:
        """``[batch]`` bool: every requirement met."""
        return self.passed.all(axis=1)

    @property
    def total_violation_db(self) -> np.ndarray:
        """``[batch]`` summed violation over all masks, dB."""
        return self.violation_db.sum(axis=1)


class MaskEvaluator:
    """Evaluates a spec's masks on responses of that spec's grid."""

    def __init__(self, spec: FilterSpec):
        self.spec = spec
        self.masks = spec.masks
        self.point_masks = spec.mask_point_masks()  # [n_masks, F]
        self.n_points = int(self.point_masks.sum())
        self.labels = [m.label for m in self.masks]
        self.n_masks = len(self.masks)
        self.sign = np.array([1.0 if m.bound == "<=" else -1.0 for m in self.masks])
        self.levels = np.array([m.level_db for m in self.masks], dtype=float)
        points = [np.flatnonzero(pm) for pm in self.point_masks]
        #: The masks as flat arrays for the compiled evaluation (:mod:`cftool.sim.measurement`):
        #: (S-parameter index in :data:`PARAMETERS` order, is an upper bound, level dB, offsets of each
        #: mask's points in the last array, the grid indices of the points).
        self.tables = (
            np.array([PARAMETERS.index(m.parameter.upper()) for m in self.masks], dtype=np.int64),
            np.array([m.bound == "<=" for m in self.masks], dtype=np.bool_),
            self.levels.copy(),
            np.concatenate([[0], np.cumsum([len(p) for p in points])]).astype(np.int64),
            np.concatenate(points).astype(np.int64) if points else np.zeros(0, dtype=np.int64),
        )

    def report(self, worst_db: np.ndarray, violation_db: np.ndarray) -> MaskReport:
        """The :class:`MaskReport` of per-mask worst points and summed violations ``[batch, n_masks]``."""
        margin = self.sign * (self.levels - worst_db)
        return MaskReport(worst_db, margin, violation_db, margin >= 0.0)

    def evaluate(self, s: SParameters) -> MaskReport:
        """The :class:`MaskReport` of responses ``s`` (``[batch, F]`` on the spec's grid): the same
        compiled evaluation as the environment's reward (:func:`cftool.sim.measurement.mask_batch`)."""
        from cftool.sim.measurement import mask_batch

        stacked = np.ascontiguousarray(s.stacked(), dtype=np.complex128)  # [batch, F, 4]
        if stacked.shape[1] != self.point_masks.shape[1]:
            raise ValueError(f"responses have {stacked.shape[1]} grid points, the spec {self.point_masks.shape[1]}")
        responses = stacked.view(np.float64).reshape(stacked.shape[0], -1)  # point-major, the observation's order
        worst = np.empty((s.batch_size, self.n_masks))
        violation = np.empty((s.batch_size, self.n_masks))
        mask_batch(responses, self.tables, worst, violation)
        return self.report(worst, violation)
