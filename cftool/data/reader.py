"""Read a Minari-layout HDF5 dataset (cftool's or any Box-space Minari HDF5 dataset).

>>> with open_dataset("cftool/6p2z-random-v0") as ds:   # under default_root()
...     for episode in ds:                              # Episode objects, in index order
...         episode.observations.shape                  # (T+1, obs_dim)

Only the episodes ``metadata.json`` lists are read (``0 … total_episodes-1``); groups a killed
writer left behind are ignored (see :mod:`cftool.data.writer`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from cftool.data.episode import Episode
from cftool.data.journal import FileLockedError, recover
from cftool.data.minari_format import (
    MAIN_DATA_FILE,
    METADATA_FILE,
    DatasetError,
    DatasetNotFoundError,
    _reason,
    data_dir,
    deserialize_space,
    read_metadata,
)


class Dataset:
    """A dataset opened for reading from its ``data/`` folder (or the folder above it)."""

    def __init__(self, path: str | Path):
        import h5py

        path = Path(path)
        if not (path / METADATA_FILE).exists() and (path / "data" / METADATA_FILE).exists():
            path = path / "data"
        if not path.is_dir():
            raise DatasetNotFoundError(f"{path}: no such dataset")
        self.path = path
        self.metadata = read_metadata(path)
        try:
            self.observation_space = deserialize_space(self.metadata["observation_space"])
            self.action_space = deserialize_space(self.metadata["action_space"])
        except (ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"{path / METADATA_FILE}: unusable space ({_reason(exc)})") from None
        self.total_episodes = int(self.metadata["total_episodes"])
        self.total_steps = int(self.metadata["total_steps"])
        file_path = path / MAIN_DATA_FILE
        self._file = None
        try:
            self.recovered = recover(file_path, self.total_episodes)  # undo a killed writer's unfinished episode
        except FileLockedError:
            raise DatasetError(
                f"{file_path}: open for writing in another process (is a collection still running?)"
            ) from None
        except OSError as exc:
            raise DatasetError(f"{file_path}: an interrupted write could not be undone ({_reason(exc)})") from None
        if not file_path.exists():
            if self.total_episodes:
                raise DatasetError(f"{file_path}: missing, but {METADATA_FILE} lists {self.total_episodes} episodes")
            return
        try:
            self._file = h5py.File(file_path, "r")
        except OSError as exc:
            from cftool.data.writer import is_lock_error, truncation_message

            text = " ".join(str(exc).split())
            truncated = truncation_message(file_path, exc)
            if truncated is not None:
                raise DatasetError(truncated) from None
            if is_lock_error(exc):
                raise DatasetError(f"{file_path}: locked by a writer (is a collection still running?)") from None
            if self.total_episodes == 0:  # a writer killed while creating the file: nothing listed
                return
            raise DatasetError(
                f"{file_path}: not a readable HDF5 file ({text}); the file is corrupt or foreign"
            ) from None
        try:
            names = set(self._file.keys())
        except Exception as exc:  # noqa: BLE001
            self.close()
            raise DatasetError(
                f"{file_path}: unreadable HDF5 structure ({_reason(exc)}); the file is corrupt"
            ) from None
        missing = next((i for i in range(self.total_episodes) if f"episode_{i}" not in names), None)
        if missing is not None:
            self.close()
            raise DatasetError(
                f"{file_path}: {METADATA_FILE} lists {self.total_episodes} episodes but episode_{missing} is missing; "
                "the file is corrupt or belongs to another dataset"
            )

    # --- metadata --------------------------------------------------------------------------------
    @property
    def dataset_id(self) -> str | None:
        return self.metadata.get("dataset_id")

    @property
    def cftool(self) -> dict[str, Any]:
        """The ``cftool`` block of the metadata (filter spec, policy, seeds); empty for foreign datasets."""
        value = self.metadata.get("cftool")
        return value if isinstance(value, dict) else {}

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.action_space.shape))

    def seeds(self) -> list[int | None]:
        """Episode seeds by index (``None`` where an episode has none)."""
        out = []
        for i in range(self.total_episodes):
            seed = self._group(i).attrs.get("seed")
            out.append(None if seed is None else int(seed))
        return out

    # --- episodes --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.total_episodes

    def __getitem__(self, index: int) -> Episode:
        if index < 0:
            index += self.total_episodes
        if not 0 <= index < self.total_episodes:
            raise IndexError(f"episode {index} out of range (0..{self.total_episodes - 1})")
        return self._read(index)

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def episodes(self, indices: Iterable[int] | None = None) -> Iterator[Episode]:
        """The listed episodes (all, in index order, by default)."""
        for i in range(self.total_episodes) if indices is None else indices:
            yield self[int(i)]

    def _group(self, index: int):
        try:
            return self._file[f"episode_{index}"]
        except Exception as exc:  # noqa: BLE001 - KeyError, OSError, RuntimeError from a damaged file
            raise DatasetError(
                f"{self.path / MAIN_DATA_FILE}: episode_{index} unreadable ({_reason(exc)}); the file is corrupt"
            ) from None

    def _read(self, index: int) -> Episode:
        import h5py

        group = self._group(index)
        try:
            arrays = {
                key: group[key][()] for key in ("observations", "actions", "rewards", "terminations", "truncations")
            }
            infos = {}
            if "infos" in group:
                for key, value in group["infos"].items():
                    if isinstance(value, h5py.Dataset):
                        infos[key] = value[()]
            attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in group.attrs.items()}
        except Exception as exc:  # noqa: BLE001
            raise DatasetError(
                f"{self.path / MAIN_DATA_FILE}: episode_{index} unreadable ({_reason(exc)}); the file is corrupt"
            ) from None
        steps = arrays["rewards"].shape[0]
        if arrays["observations"].shape[0] != steps + 1 or arrays["actions"].shape[0] != steps:
            raise DatasetError(f"{self.path / MAIN_DATA_FILE}: episode_{index} is incomplete (inconsistent lengths)")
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

    # --- closing ---------------------------------------------------------------------------------
    def close(self) -> None:
        if self._file is not None:
            file, self._file = self._file, None
            file.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Dataset({self.dataset_id!r}, episodes={self.total_episodes}, steps={self.total_steps}, "
            f"path={str(self.path)!r})"
        )


def open_dataset(dataset_id: str, root: str | Path | None = None) -> Dataset:
    """Open dataset ``[namespace/]name-vN`` under ``root`` (default: Minari's dataset directory)."""
    path = data_dir(dataset_id, root)
    if not (path / METADATA_FILE).exists():
        raise DatasetNotFoundError(f"dataset {dataset_id!r} not found (no {path / METADATA_FILE})")
    return Dataset(path)
