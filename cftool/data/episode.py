"""The one trajectory type: an episode as played (:func:`cftool.evaluation.run_episodes` with
``record=True``) and as stored and read back (:class:`cftool.data.Dataset`).

:func:`read_episode` reads one stored episode in full; the reader and the writer (which reads every
listed episode back before it resumes a dataset) share it.

Arrays follow the dataset layout (:mod:`cftool.data.writer`): T+1 observations, T of the rest.
cftool's episodes carry ``infos["success"]`` ``(T,)`` bool (the masks met after step t) and
``infos["violation_db"]`` ``(T, n_masks)`` (summed dB by which each mask is missed after step t).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cftool.data.minari_format import DatasetError, _reason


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


def read_episode(group, index: int, file_path: Path) -> Episode:
    """Episode ``index`` from its HDF5 group ``episode_{index}`` of ``file_path``: every array read
    (and so decompressed) in full. Raises :class:`DatasetError` naming the episode if an array is
    missing or unreadable (a damaged chunk) or the lengths disagree."""
    import h5py

    try:
        arrays = {key: group[key][()] for key in ("observations", "actions", "rewards", "terminations", "truncations")}
        infos = {}
        if "infos" in group:
            for key, value in group["infos"].items():
                if isinstance(value, h5py.Dataset):
                    infos[key] = value[()]
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in group.attrs.items()}
    except Exception as exc:  # noqa: BLE001
        raise DatasetError(f"{file_path}: episode_{index} unreadable ({_reason(exc)}); the file is corrupt") from None
    steps = arrays["rewards"].shape[0]
    rows = [arrays[k].shape[:1] for k in ("actions", "terminations", "truncations")] + [
        a.shape[:1] for a in infos.values()
    ]
    if arrays["observations"].shape[0] != steps + 1 or any(r != (steps,) for r in rows):
        raise DatasetError(f"{file_path}: episode_{index} is incomplete (inconsistent lengths)")
    seed = attrs.get("seed")
    return Episode(
        id=index,
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminations=arrays["terminations"].astype(bool),
        truncations=arrays["truncations"].astype(bool),
        infos=infos,
        seed=None if seed is None else int(seed),
        attrs=attrs,
    )
