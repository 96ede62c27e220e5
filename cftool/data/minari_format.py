"""The Minari on-disk layout: dataset ids, paths, space serialisation and ``metadata.json``.

A dataset ``namespace/name-vN`` lives in ``<root>/namespace/name-vN/data/`` with two files:

* ``main_data.hdf5``: one group ``episode_{i}`` per episode (see :mod:`cftool.data.writer`);
* ``metadata.json``: ``dataset_id``, ``total_episodes``, ``total_steps``, ``data_format``
  (``"hdf5"``), ``observation_space`` / ``action_space`` (JSON strings, serialised exactly as
  ``minari.serialization.serialize_space`` does), ``minari_version``, ``author``,
  ``algorithm_name``, ``env_spec`` and a ``cftool`` block (filter spec, policy, seeds).

``<root>`` defaults to Minari's own dataset directory: ``$MINARI_DATASETS_PATH`` or
``~/.minari/datasets``, so ``minari.load_dataset(id)`` finds what cftool writes. Minari itself is
not needed to write or read a dataset.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

#: Written as ``minari_version``: Minari refuses datasets whose version is not in its
#: ``supported_dataset_versions``; 0.5.x readers accept "0.5.4" (the layout written here).
MINARI_VERSION = "0.5.4"
#: Version of the cftool additions (episode attributes and the ``cftool`` metadata block).
FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
MAIN_DATA_FILE = "main_data.hdf5"

# The dataset id grammar of minari.dataset.minari_dataset (the version is required: Minari's own
# parser fails on an id without one).
_ID_RE = re.compile(r"^(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)/)?(?P<name>[-_\w]+?)-v(?P<version>\d+)$")


class DatasetError(Exception):
    """A dataset that cannot be used; the message is one line naming the path and the problem."""


class DatasetIdError(DatasetError, ValueError):
    """A malformed dataset id (a usage error)."""


class DatasetExistsError(DatasetError):
    """Creating a dataset where one already exists."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """No dataset at the given id or path."""


def parse_dataset_id(dataset_id: str) -> tuple[str | None, str, int]:
    """``(namespace, name, version)`` of ``[namespace/]name-vN``; raises :class:`DatasetIdError`."""
    match = _ID_RE.fullmatch(dataset_id or "")
    if not match or ".." in dataset_id.split("/") or "//" in dataset_id:
        raise DatasetIdError(
            f"malformed dataset id {dataset_id!r}: expected [namespace/]name-vN, e.g. cftool/6p2z-random-v0"
        )
    return match.group("namespace"), match.group("name"), int(match.group("version"))


def default_root() -> Path:
    """Minari's dataset directory: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def dataset_dir(dataset_id: str, root: str | Path | None = None) -> Path:
    """``<root>/<namespace>/<name>-v<N>`` (the folder holding ``data/``)."""
    parse_dataset_id(dataset_id)
    return (Path(root) if root is not None else default_root()) / dataset_id


def data_dir(dataset_id: str, root: str | Path | None = None) -> Path:
    """``<root>/<namespace>/<name>-v<N>/data`` (``main_data.hdf5`` and ``metadata.json``)."""
    return dataset_dir(dataset_id, root) / "data"


# --- spaces, as minari.serialization does them ---------------------------------------------------
def serialize_space(space: gym.Space) -> str:
    """The JSON string Minari stores for a ``Box`` space (``minari.serialization._serialize_box``)."""
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"only Box spaces are supported, not {type(space).__name__}")
    return json.dumps(
        {
            "type": "Box",
            "dtype": str(space.dtype),
            "shape": list(space.shape),
            "low": space.low.tolist(),
            "high": space.high.tolist(),
        }
    )


def deserialize_space(serialized: str | dict) -> gym.spaces.Box:
    """The inverse of :func:`serialize_space` (``minari.serialization._deserialize_box``)."""
    value = json.loads(serialized) if isinstance(serialized, str) else serialized
    if not isinstance(value, dict) or value.get("type") != "Box":
        kind = value.get("type") if isinstance(value, dict) else type(value).__name__
        raise ValueError(f"unsupported space {kind!r} (cftool reads Box spaces only)")
    dtype = value["dtype"]
    return gym.spaces.Box(
        low=np.array(value["low"], dtype=dtype),
        high=np.array(value["high"], dtype=dtype),
        shape=tuple(value["shape"]),
        dtype=dtype,
    )


# --- metadata.json ---------------------------------------------------------------------------------
def read_metadata(path: Path) -> dict[str, Any]:
    """``data/metadata.json`` as a dict; :class:`DatasetError` when it is missing or not Minari's."""
    file = Path(path) / METADATA_FILE
    try:
        text = file.read_text()
    except FileNotFoundError:
        raise DatasetNotFoundError(f"{file}: no such file (not a Minari dataset)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{file}: cannot read ({_reason(exc)})") from None
    try:
        metadata = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(
            f"{file}: not valid JSON ({exc.msg} at line {exc.lineno}); the metadata is corrupt"
        ) from None
    if not isinstance(metadata, dict):
        raise DatasetError(f"{file}: not a Minari metadata file (a JSON object is expected)")
    for key, kind in (("total_episodes", int), ("total_steps", int), ("observation_space", str), ("action_space", str)):
        if not isinstance(metadata.get(key), kind) or isinstance(metadata.get(key), bool):
            raise DatasetError(f"{file}: not a Minari metadata file ({key!r} missing or not {kind.__name__})")
    if metadata["total_episodes"] < 0 or metadata["total_steps"] < 0:
        raise DatasetError(f"{file}: negative episode or step count; the metadata is corrupt")
    if metadata.get("data_format", "hdf5") != "hdf5":
        raise DatasetError(
            f"{file}: the data is stored as {metadata['data_format']!r}; cftool reads only the 'hdf5' format"
        )
    return metadata


def write_metadata(path: Path, metadata: dict[str, Any]) -> None:
    """Replace ``data/metadata.json`` atomically: write a temporary file, then ``os.replace``.

    A writer killed at any moment leaves either the old or the new file, never a mix. On a write
    error (a full disk) the temporary file is removed and the old metadata stays in place.
    """
    path = Path(path)
    final = path / METADATA_FILE
    tmp = path / f".{METADATA_FILE}.{os.getpid()}.tmp"
    text = json.dumps(metadata, default=_json_default)
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, final)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def _json_default(value: Any):
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return " ".join(str(exc).split()) or type(exc).__name__
