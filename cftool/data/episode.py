"""One stored episode of a Minari-layout HDF5 dataset, read from its group ``episode_{i}``.

Shared by the reader (:mod:`cftool.data.reader`) and by the writer, which reads every listed
episode back before it resumes a dataset (:meth:`cftool.data.writer.DatasetWriter.resume`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cftool.data.minari_format import DatasetError, _reason


@dataclass(frozen=True)
class Episode:
    """One stored episode of T steps (arrays as documented in :mod:`cftool.data.writer`)."""

    id: int
    observations: np.ndarray  # (T+1, obs_dim) float32
    actions: np.ndarray  # (T, m) float32
    rewards: np.ndarray  # (T,) float64
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def success(self) -> bool:
        """The episode ended by termination (for cftool: the filter met every mask)."""
        return bool(self.terminations[-1]) if len(self) else False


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
