"""Trajectory datasets in the Minari on-disk layout (HDF5), written and read with h5py.

* :class:`DatasetWriter`: create or resume a dataset and append episodes, crash-safely
  (:mod:`cftool.data.writer` documents the layout and the guarantees).
* :class:`Dataset` / :func:`open_dataset`: iterate the episodes (:class:`Episode`).
* :class:`SequenceReplay`: fixed-length sequence batches for Dreamer (the convention is in
  :mod:`cftool.data.replay`); :func:`fill_replay_buffer` / :func:`make_replay_buffer` for SB3.

``minari.load_dataset(id)`` reads the same datasets when ``MINARI_DATASETS_PATH`` points at the root.
"""

from cftool.data.minari_format import (
    FORMAT_VERSION,
    MINARI_VERSION,
    DatasetError,
    DatasetExistsError,
    DatasetIdError,
    DatasetNotFoundError,
    data_dir,
    dataset_dir,
    default_root,
    deserialize_space,
    parse_dataset_id,
    read_metadata,
    serialize_space,
)
from cftool.data.episode import Episode
from cftool.data.reader import Dataset, open_dataset
from cftool.data.replay import SequenceReplay, fill_replay_buffer, make_replay_buffer, sample_sequences
from cftool.data.writer import DatasetWriter

__all__ = [
    "FORMAT_VERSION",
    "MINARI_VERSION",
    "Dataset",
    "DatasetError",
    "DatasetExistsError",
    "DatasetIdError",
    "DatasetNotFoundError",
    "DatasetWriter",
    "Episode",
    "SequenceReplay",
    "data_dir",
    "dataset_dir",
    "default_root",
    "deserialize_space",
    "fill_replay_buffer",
    "make_replay_buffer",
    "open_dataset",
    "parse_dataset_id",
    "read_metadata",
    "sample_sequences",
    "serialize_space",
]
