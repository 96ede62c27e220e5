"""The one trajectory type: an episode as played (:func:`cftool.evaluation.run_episodes` with
``record=True``) and as stored and read back (:class:`cftool.data.Dataset`).

Arrays follow the dataset layout (:mod:`cftool.data.writer`): T+1 observations, T of the rest.
cftool's episodes carry ``infos["success"]`` ``(T,)`` bool (the masks met after step t) and
``infos["violation_db"]`` ``(T, n_masks)`` (summed dB by which each mask is missed after step t).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Episode:
    """One episode of T steps; ``id`` is its index in a dataset (None for one just played)."""

    observations: np.ndarray  # (T+1, obs_dim) float32
    actions: np.ndarray  # (T, m) float32
    rewards: np.ndarray  # (T,) float64
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    id: int | None = None

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def success(self) -> bool:
        """The episode ended by termination (for cftool: the filter met every mask)."""
        return bool(self.terminations[-1]) if len(self) else False

    @property
    def violation_db(self) -> np.ndarray:
        """``infos["violation_db"]``: ``(T, n_masks)`` dB by which each mask is missed after each step."""
        return self.infos["violation_db"]
