"""Write episodes into a Minari-layout HDF5 dataset, crash-safely.

Per episode ``i`` the group ``episode_{i}`` of ``data/main_data.hdf5`` holds

=================  =======================  =======================================================
``observations``   (T+1, obs_dim) float32   o_0 … o_T (o_0 from the reset)
``actions``        (T, m) float32           a_t taken at o_t
``rewards``        (T,) float64             r_t received for a_t
``terminations``   (T,) bool                the episode ended at o_{t+1} (the filter is tuned)
``truncations``    (T,) bool                the episode was cut at o_{t+1} (the horizon)
``infos/…``        (T, …)                   per step (after a_t): ``success`` (T,) bool and
                                            ``violation_db`` (T, n_masks) float64 for cftool data
=================  =======================  =======================================================

and the attributes ``id``, ``total_steps``, ``seed`` plus whatever the caller adds (cftool adds
``filter``, ``policy``, ``success`` and ``return``). Every array is chunked (≤ 1 MiB per chunk,
``maxshape=(None, …)`` as Minari writes them) and gzip-compressed with the shuffle filter. One
writer thread compresses (ISA-L's deflate, which releases the GIL), writes the finished chunks with
``write_direct_chunk`` and commits, episode by episode in append order, so the writing overlaps the
simulation; ``append`` only queues (with back-pressure at ``MAX_PENDING`` episodes or
``MAX_PENDING_BYTES``), and a write that fails there is raised by the next ``append``, ``flush`` or
``close``. Any HDF5 reader decompresses the chunks as ordinary shuffle + gzip chunks.

Crash safety: an episode becomes part of the dataset only when ``metadata.json`` lists it. A commit
flushes the HDF5 file, *then* replaces ``metadata.json`` atomically (temporary file + ``os.replace``)
with the new ``total_episodes``; readers use only the listed episodes ``0 … total_episodes-1``.
Episodes that arrive one by one are committed one by one; when they arrive faster than
``commit_interval`` (0.5 s; a batched collection finishes hundreds within one step) the written
ones are committed together at most that often, and always at ``flush``/``close``. HDF5 itself
rewrites its structures in place while it flushes, so the file is written through an undo journal
(:mod:`cftool.data.journal`): opening a dataset whose writer was killed (SIGKILL, a full disk) first
returns ``main_data.hdf5`` to its exact state at the last commit. Every listed episode stays
readable; episodes written after the last commit are gone and :meth:`DatasetWriter.resume`
continues from there.
"""

from __future__ import annotations

import collections
import os
import re
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from cftool.data.episode import read_episode
from cftool.data.journal import FileLockedError, JournaledFile, journal_path, recover
from cftool.data.minari_format import (
    FORMAT_VERSION,
    MAIN_DATA_FILE,
    METADATA_FILE,
    MINARI_VERSION,
    DatasetError,
    DatasetExistsError,
    _reason,
    deserialize_space,
    read_metadata,
    serialize_space,
    write_metadata,
)

#: Target size of one HDF5 chunk (uncompressed).
CHUNK_BYTES = 1 << 20
#: ISA-L deflate level (0-3; ``None``: uncompressed). The observations are noisy float32 that gain
#: ~15 % at any level; level 1 comes within 0.5 % of level 3's size in half its time (8p4z chunks).
DEFAULT_COMPRESSION_LEVEL = 1
COMPRESSION_LEVELS = (0, 1, 2, 3)
#: Episodes and bytes whose compression may be in flight before ``append`` waits for the oldest
#: (room for a whole batch of episodes that finish at the same step, so compressing them overlaps
#: the simulation of the next steps).
MAX_PENDING = 1024
MAX_PENDING_BYTES = 512 << 20
#: Seconds between commits while episodes arrive faster than that (each commit flushes HDF5 and
#: replaces ``metadata.json``; on ext4 a rename over a file forces a write-back, ~1-20 ms). An
#: episode that arrives after a quiet spell of this length is listed at once.
DEFAULT_COMMIT_INTERVAL = 0.5


@dataclass
class _Pending:
    seed: int | None
    attrs: dict[str, Any]
    steps: int
    arrays: dict[str, np.ndarray]  # "observations", …, "infos/success"
    chunks: dict[str, tuple[int, ...]]
    encoded: dict[str, list[bytes]] | None = field(default=None)  # the compressed chunks, once encoded

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())


def _chunk_shape(shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    row = itemsize * int(np.prod(shape[1:], dtype=np.int64))
    rows = max(1, min(max(shape[0], 1), CHUNK_BYTES // max(row, 1)))
    return (rows, *shape[1:])


def _encode(arrays: dict[str, np.ndarray], chunks: dict[str, tuple[int, ...]], level: int) -> dict[str, list[bytes]]:
    """HDF5's filter pipeline (shuffle, then deflate) applied to every chunk, by hand.

    The deflate is ISA-L's (``isal_zlib``: hand-written SIMD, and it releases the GIL), whose output
    is an ordinary zlib stream that HDF5's deflate filter reads. On an 8p4z observation chunk
    (101 × 968 noisy float32, shuffled) it takes 0.57 ms at level 1 and gives 334 kB; zlib takes
    6.5 ms for 332 kB (``benchmarks/collect.py`` measures the effect on whole collections).
    """
    from isal import isal_zlib

    out: dict[str, list[bytes]] = {}
    for name, array in arrays.items():
        rows = chunks[name][0]
        itemsize = array.dtype.itemsize
        parts = []
        for start in range(0, array.shape[0], rows):
            block = array[start : start + rows]
            if block.shape[0] < rows:  # HDF5 stores edge chunks at full size
                block = np.concatenate([block, np.zeros((rows - block.shape[0], *block.shape[1:]), dtype=array.dtype)])
            raw = np.ascontiguousarray(block).view(np.uint8)
            if itemsize > 1:  # the shuffle: byte k of every element together (one transposing copy)
                raw = np.ascontiguousarray(raw.reshape(-1, itemsize).T)
            parts.append(isal_zlib.compress(raw, level))
        out[name] = parts
    return out


def _check_level(level: int | None) -> None:
    if level is not None and level not in COMPRESSION_LEVELS:
        raise ValueError(
            f"compression_level must be one of {COMPRESSION_LEVELS} (ISA-L's deflate levels) or None, got {level!r}"
        )


def _as_stored(array: Any, dtype: np.dtype, name: str) -> np.ndarray:
    array = np.asarray(array)
    if dtype == np.bool_ and array.dtype != np.bool_:
        if not np.isin(array, (0, 1)).all():
            raise ValueError(f"{name}: expected booleans")
    return np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<"))


class DatasetWriter:
    """Appends episodes to ``<data_path>`` (the dataset's ``data/`` folder); use as a context manager.

    Create a dataset with :meth:`create`, continue one with :meth:`resume`, then :meth:`append`
    episodes and :meth:`close`. Episodes get consecutive indices in the order they are appended.
    """

    def __init__(
        self,
        data_path: Path,
        metadata: dict[str, Any],
        opened,
        compression_level: int | None,
        threaded: bool,
        commit_interval: float = 0.5,
    ):
        self.data_path = Path(data_path)
        self.metadata = metadata
        self._file, self._journal = opened  # the h5py.File and the JournaledFile beneath it
        self._level = compression_level
        # One writer thread compresses (ISA-L releases the GIL), writes and commits the episodes in
        # order, so the caller's simulation (compiled, GIL-free) runs meanwhile. (A separate
        # compressing thread was slower on 2 cores: 17.7-20.7k steps/s against 21.2-21.6k.)
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="cftool-writer") if threaded else None
        self._queue: collections.deque[tuple[Future, int]] = collections.deque()  # (task, bytes) in order
        self._pending_bytes = 0
        self._types: dict = {}
        self._dcpls: dict = {}
        self._seeds: list[int | None] = []
        self._broken: BaseException | None = None
        self.discarded = 0  # groups of an interrupted write that resume() deleted
        self.commit_interval = commit_interval
        self._written: list[tuple[int | None, int]] = []  # written, not yet listed: (seed, steps)
        self._last_commit = self._last_append = time.monotonic() - commit_interval
        self.observation_space = deserialize_space(metadata["observation_space"])
        self.action_space = deserialize_space(metadata["action_space"])

    # --- opening ---------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        data_path: str | Path,
        *,
        dataset_id: str,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Box,
        algorithm_name: str | None = None,
        author: str | None = None,
        description: str | None = None,
        env_spec: str | None = None,
        extra: Mapping[str, Any] | None = None,
        compression_level: int | None = DEFAULT_COMPRESSION_LEVEL,
        threaded: bool = True,
        commit_interval: float = DEFAULT_COMMIT_INTERVAL,
    ) -> DatasetWriter:
        """A new, empty dataset in ``data_path``; :class:`DatasetExistsError` if one is there.

        ``extra`` goes into ``metadata.json`` as is (cftool puts its ``cftool`` block there).
        ``metadata.json`` is written first (0 episodes), then ``main_data.hdf5`` is created.
        """
        _check_level(compression_level)
        data_path = Path(data_path)
        for name in (METADATA_FILE, MAIN_DATA_FILE):
            if (data_path / name).exists():
                raise DatasetExistsError(f"{data_path}: a dataset already exists here ({name})")
        if data_path.exists() and not data_path.is_dir():
            raise DatasetError(f"{data_path}: exists and is not a folder")
        data_path.mkdir(parents=True, exist_ok=True)
        metadata: dict[str, Any] = {
            "dataset_id": dataset_id,
            "total_episodes": 0,
            "total_steps": 0,
            "data_format": "hdf5",
            "jpeg_encoding": False,
            "observation_space": serialize_space(observation_space),
            "action_space": serialize_space(action_space),
            "minari_version": MINARI_VERSION,
        }
        if env_spec is not None:
            metadata["env_spec"] = env_spec
        if algorithm_name is not None:
            metadata["algorithm_name"] = algorithm_name
        if author is not None:
            metadata["author"] = [author]
        if description is not None:
            metadata["description"] = description
        metadata["dataset_size"] = 0.0
        metadata.update(extra or {})
        write_metadata(data_path, metadata)
        return cls(
            data_path,
            metadata,
            _open_journaled(data_path / MAIN_DATA_FILE, 0, create=True),
            compression_level,
            threaded,
            commit_interval,
        )

    @classmethod
    def resume(
        cls,
        data_path: str | Path,
        *,
        compression_level: int | None = DEFAULT_COMPRESSION_LEVEL,
        threaded: bool = True,
        commit_interval: float = DEFAULT_COMMIT_INTERVAL,
    ) -> DatasetWriter:
        """Continue the dataset in ``data_path`` after its last listed episode.

        An interrupted write is undone first (the undo journal, :mod:`cftool.data.journal`). If
        groups beyond the listed episodes remain all the same (a file not written through the
        journal), the listed episodes are copied into a fresh ``main_data.hdf5`` (temporary file +
        ``os.replace``; HDF5 copies the compressed chunks as they are). Every listed episode is
        read back first. Raises :class:`DatasetError` if the metadata or the HDF5 file is
        unreadable or a listed episode is missing or damaged — the dataset is left as it was then.
        """
        _check_level(compression_level)
        data_path = Path(data_path)
        metadata = read_metadata(data_path)
        try:
            deserialize_space(metadata["observation_space"])
            deserialize_space(metadata["action_space"])
        except (ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"{data_path / METADATA_FILE}: unusable space ({_reason(exc)})") from None
        n = metadata["total_episodes"]
        path = data_path / MAIN_DATA_FILE
        for leftover in data_path.glob(f".{MAIN_DATA_FILE}.*.rebuild"):  # of a resume that was itself killed
            leftover.unlink(missing_ok=True)
        if n == 0:
            # nothing listed yet (killed before the first episode was listed): start the file afresh
            _recover(path, 0)
            path.unlink(missing_ok=True)
            journal_path(path).unlink(missing_ok=True)
            return cls(
                data_path, metadata, _open_journaled(path, 0, create=True), compression_level, threaded, commit_interval
            )
        if not path.exists():
            raise DatasetError(f"{path}: missing, but {METADATA_FILE} lists {n} episodes")
        _recover(path, n)
        file = _open_h5(path, "r")
        try:
            names = set(file.keys())
            missing = [i for i in range(n) if f"episode_{i}" not in names]
            if missing:
                raise DatasetError(
                    f"{path}: {METADATA_FILE} lists {n} episodes but episode_{missing[0]} is missing; "
                    "the file is corrupt"
                )
            seeds = _verified_seeds(file, path, n)
            stale = sorted(k for k in names if k.startswith("episode_") and (_index(k) is None or _index(k) >= n))
        except DatasetError:
            file.close()
            raise
        except Exception as exc:  # noqa: BLE001 - h5py raises KeyError/OSError/RuntimeError on damaged files
            file.close()
            raise DatasetError(f"{path}: unreadable HDF5 structure ({_reason(exc)}); the file is corrupt") from None
        if stale:
            try:
                _rebuild(file, path, n)
            except OSError:
                file.close()
                raise
            except Exception as exc:  # noqa: BLE001
                file.close()
                raise DatasetError(
                    f"{path}: cannot copy the listed episodes ({_reason(exc)}); the file is corrupt"
                ) from None
        file.close()
        writer = cls(data_path, metadata, _open_journaled(path, n), compression_level, threaded, commit_interval)
        writer._seeds = seeds
        writer.discarded = len(stale)
        return writer

    # --- state -----------------------------------------------------------------------------------
    @property
    def total_episodes(self) -> int:
        """Episodes listed in ``metadata.json`` (appended episodes still being compressed excluded)."""
        return int(self.metadata["total_episodes"])

    @property
    def total_steps(self) -> int:
        return int(self.metadata["total_steps"])

    @property
    def seeds(self) -> list[int | None]:
        """Seeds of the listed episodes, by index."""
        return list(self._seeds)

    @property
    def pending(self) -> int:
        """Episodes appended but not yet written (still queued for the writer thread)."""
        return sum(not future.done() for future, _ in self._queue)

    # --- writing ---------------------------------------------------------------------------------
    def append(
        self,
        observations,
        actions,
        rewards,
        terminations,
        truncations,
        infos: Mapping[str, Any] | None = None,
        seed: int | None = None,
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        """Queue one episode (T steps). It is listed at the first commit after it is written.

        ``observations`` has T+1 rows; ``actions``, ``rewards``, ``terminations``, ``truncations``
        and every ``infos`` array T rows. The arrays are read later, on the writer thread: do not
        modify them after the call. Raises :class:`ValueError` for inconsistent shapes and
        ``OSError`` if the disk refuses the data, here or at a later call (the dataset keeps the
        episodes listed so far).
        """
        if self._file is not None:
            self._reap(block=False)  # a failure on the writer thread surfaces here, as itself
        self._check_usable()
        obs = _as_stored(observations, self.observation_space.dtype, "observations")
        act = _as_stored(actions, self.action_space.dtype, "actions")
        steps = obs.shape[0] - 1
        if obs.ndim != 2 or obs.shape[1:] != self.observation_space.shape or steps < 1:
            raise ValueError(
                f"observations: expected (T+1, {self.observation_space.shape[0]}) with T ≥ 1, got {obs.shape}"
            )
        if act.shape != (steps, *self.action_space.shape):
            raise ValueError(f"actions: expected {(steps, *self.action_space.shape)}, got {act.shape}")
        arrays = {
            "observations": obs,
            "actions": act,
            "rewards": _as_stored(rewards, np.float64, "rewards"),
            "terminations": _as_stored(terminations, np.bool_, "terminations"),
            "truncations": _as_stored(truncations, np.bool_, "truncations"),
        }
        for key in ("rewards", "terminations", "truncations"):
            if arrays[key].shape != (steps,):
                raise ValueError(f"{key}: expected ({steps},), got {arrays[key].shape}")
        for key, value in (infos or {}).items():
            value = np.asarray(value)
            value = _as_stored(value, value.dtype, f"infos/{key}")
            if value.ndim == 0 or value.shape[0] != steps:
                raise ValueError(f"infos/{key}: expected {steps} rows, got shape {value.shape}")
            arrays[f"infos/{key}"] = value
        chunks = {name: _chunk_shape(a.shape, a.dtype.itemsize) for name, a in arrays.items()}
        item = _Pending(None if seed is None else int(seed), dict(attrs or {}), steps, arrays, chunks)
        now = time.monotonic()
        idle = now - self._last_append >= self.commit_interval  # episodes come slowly: list each at once
        self._last_append = now
        if self._executor is None:
            self._guarded(self._store, item, idle)
            return
        idle = idle and not self._queue  # the writer keeps up: this episode is listed before append returns
        while self._queue and (
            len(self._queue) >= MAX_PENDING or self._pending_bytes + item.nbytes > MAX_PENDING_BYTES
        ):
            self._reap_one()  # back-pressure: wait for the oldest
        self._queue.append((self._executor.submit(self._store, item, idle), item.nbytes))
        self._pending_bytes += item.nbytes
        if idle:
            self._reap(block=True)

    def append_episode(self, episode, attrs: Mapping[str, Any] | None = None) -> None:
        """:meth:`append` for an episode just played (a :class:`~cftool.data.Episode`): its arrays,
        infos and seed, with ``attrs`` and the per-episode summary cftool stores, ``success``
        (terminated) and ``return`` (the summed reward)."""
        summary = {"success": episode.success, "return": float(np.sum(episode.rewards))}
        self.append(
            episode.observations,
            episode.actions,
            episode.rewards,
            episode.terminations,
            episode.truncations,
            infos=episode.infos,
            seed=episode.seed,
            attrs={**(attrs or {}), **summary},
        )

    def flush(self) -> None:
        """Write and list every queued episode."""
        self._reap(block=True)
        if self._written:
            self._guarded(self._commit)

    def _store(self, item: _Pending, commit: bool) -> None:
        """Encode, write and (when due) commit one episode: on the writer thread, in append order."""
        if self._broken is not None:
            return
        try:
            if self._level is not None:
                item.encoded = _encode(item.arrays, item.chunks, self._level)
            self._write(item)
            if commit or time.monotonic() - self._last_commit >= self.commit_interval:
                self._commit()
        except BaseException as exc:
            self._broken = exc
            raise

    def _guarded(self, fn, *args) -> None:
        try:
            fn(*args)
        except BaseException as exc:
            self._broken = exc
            self._drop_queue()
            raise

    def _reap_one(self) -> None:
        future, nbytes = self._queue.popleft()
        self._pending_bytes -= nbytes
        try:
            future.result()
        except BaseException:
            self._drop_queue()
            raise

    def _reap(self, block: bool) -> None:
        """Collect finished writes in order (all of them with ``block``); re-raise the first failure."""
        while self._queue and (block or self._queue[0][0].done()):
            self._reap_one()

    def _drop_queue(self) -> None:
        for future, _ in self._queue:
            future.cancel()
        self._queue.clear()
        self._pending_bytes = 0

    def _set_attrs(self, obj, values: Mapping[str, Any]) -> None:
        """Scalar attributes by h5py's low-level API (a fifth of the cost of ``group.attrs[...]``,
        measured; episodes carry 5-7 of them), with the types ``attrs[...]`` would give them:
        int64, float64, bool (h5py's enum) and variable-length UTF-8 strings."""
        import h5py

        scalar = self._scalar_space
        for key, value in values.items():
            if isinstance(value, (bool, np.bool_)):
                data = np.array(value, dtype=np.bool_)
            elif isinstance(value, (int, np.integer)):
                data = np.array(value, dtype=np.int64)
            elif isinstance(value, (float, np.floating)):
                data = np.array(value, dtype=np.float64)
            elif isinstance(value, str):
                data = np.array(value, dtype=h5py.string_dtype())
            else:  # anything else (arrays, bytes): h5py's own conversion
                h5py.AttributeManager(h5py.Group(obj))[key] = value
                continue
            attr = h5py.h5a.create(obj, key.encode(), self._type(data.dtype), scalar)
            attr.write(data)

    @property
    def _scalar_space(self):
        if "_scalar" not in self._types:
            import h5py

            self._types["_scalar"] = h5py.h5s.create(h5py.h5s.SCALAR)
        return self._types["_scalar"]

    def _type(self, dtype: np.dtype):
        if dtype not in self._types:
            import h5py

            self._types[dtype] = h5py.h5t.py_create(dtype, logical=True)
        return self._types[dtype]

    def _dcpl(self, chunks: tuple[int, ...], dtype: np.dtype):
        """Chunked, shuffle + gzip (as ``create_dataset(..., compression="gzip", shuffle=True)``)."""
        key = (chunks, dtype.itemsize)
        if key not in self._dcpls:
            import h5py

            dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
            dcpl.set_chunk(chunks)
            if self._level is not None:
                if dtype.itemsize > 1:
                    dcpl.set_shuffle()
                dcpl.set_deflate(self._level)
            dcpl.set_obj_track_times(False)
            self._dcpls[key] = dcpl
        return self._dcpls[key]

    def _commit(self) -> None:
        """Flush the HDF5 file, then list the written episodes in ``metadata.json`` (atomically)."""
        self._file.flush()
        total = self.total_episodes + len(self._written)
        self.metadata["total_episodes"] = total
        self.metadata["total_steps"] = self.total_steps + sum(steps for _, steps in self._written)
        self.metadata["dataset_size"] = self._size_mb()
        write_metadata(self.data_path, self.metadata)  # the commit point
        self._journal.checkpoint(total)
        self._seeds.extend(seed for seed, _ in self._written)
        self._written = []
        self._last_commit = time.monotonic()

    def _write(self, item: _Pending) -> None:
        """Create ``episode_{i}`` and its datasets (h5py's low-level API: a third of the cost of
        ``create_dataset`` per dataset, which adds up at hundreds of episodes a second)."""
        import h5py

        encoded = item.encoded
        index = self.total_episodes + len(self._written)
        group = h5py.h5g.create(self._file.id, f"episode_{index}".encode())
        self._set_attrs(
            group,
            {
                "id": index,
                "total_steps": item.steps,
                **({} if item.seed is None else {"seed": item.seed}),
                **item.attrs,
            },
        )
        subgroups = {}
        for name, array in item.arrays.items():
            parent, _, leaf = name.rpartition("/")
            if parent and parent not in subgroups:
                subgroups[parent] = h5py.h5g.create(group, parent.encode())
            location = subgroups[parent] if parent else group
            space = h5py.h5s.create_simple(array.shape, (h5py.h5s.UNLIMITED, *array.shape[1:]))
            dset = h5py.h5d.create(
                location, leaf.encode(), self._type(array.dtype), space, dcpl=self._dcpl(item.chunks[name], array.dtype)
            )
            if self._level is None:
                dset.write(h5py.h5s.ALL, h5py.h5s.ALL, array)
                continue
            rows = item.chunks[name][0]
            zeros = (0,) * (array.ndim - 1)
            for k, data in enumerate(encoded[name]):
                dset.write_direct_chunk((k * rows, *zeros), data, 0)
        self._written.append((item.seed, item.steps))

    def update_metadata(self, values: Mapping[str, Any]) -> None:
        """Set extra ``metadata.json`` keys (written atomically now)."""
        self._check_usable()
        self.metadata.update(values)
        write_metadata(self.data_path, self.metadata)

    def _size_mb(self) -> float:
        size = 0
        for name in (METADATA_FILE, MAIN_DATA_FILE):
            try:
                size += os.stat(self.data_path / name).st_size
            except OSError:
                pass
        return round(size / 1e6, 1)

    def _check_usable(self) -> None:
        if self._file is None:
            raise DatasetError(f"{self.data_path}: the writer is closed")
        if self._broken is not None:
            raise DatasetError(
                f"{self.data_path}: an earlier write failed ({_reason(self._broken)}); reopen with resume"
            )

    # --- closing ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Write the queued episodes and close the file (idempotent)."""
        if self._file is None:
            return
        if self._broken is not None:  # the file may be half-written: keep the journal
            self.abort()
            return
        try:
            self.flush()
        except BaseException:
            self.abort()
            raise
        self._shutdown_executor()
        file, self._file = self._file, None
        try:
            file.close()
        except BaseException:
            self._journal.close()  # the journal stays: the next open undoes the failed close
            raise
        self._journal.finish()

    def abort(self) -> None:
        """Close without writing the queued episodes (after an error or an interrupt).

        The journal stays in place, so the next open returns the file to its last commit.
        """
        self._drop_queue()
        self._shutdown_executor()
        if self._file is not None:
            file, self._file = self._file, None
            try:
                file.close()
            except Exception:  # noqa: BLE001 - the listed episodes are safe either way
                pass
            self._journal.close()

    def _shutdown_executor(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _verified_seeds(file, path: Path, n: int) -> list[int | None]:
    """The seeds of episodes ``0 … n-1`` of the open file, each episode read in full first
    (:func:`cftool.data.episode.read_episode`: every chunk decompressed, the lengths checked), so
    that a dataset whose middle is damaged is refused before anything is appended after it, not
    found out by the next reader. Costs one full read of the dataset (130 MB of episode arrays took
    6.8 s on 2 cores shared with ~10 busy processes). Raises :class:`DatasetError` naming the first
    bad episode."""
    seeds = []
    for i in range(n):
        group = file[f"episode_{i}"]
        absent = [k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in group]
        if absent:
            raise DatasetError(f"{path}: episode_{i} has no {absent[0]!r}; the file is corrupt or foreign")
        try:
            seeds.append(read_episode(group, i, path).seed)
        except DatasetError as exc:
            raise DatasetError(
                f"{exc}; nothing was appended and the dataset is unchanged (resume continues a dataset whose "
                f"{n} listed episodes all read back)"
            ) from None
    return seeds


def _index(name: str) -> int | None:
    try:
        return int(name[len("episode_") :])
    except ValueError:
        return None


def _rebuild(source, path: Path, n: int) -> None:
    """Copy episodes ``0 … n-1`` of the open file ``source`` into a fresh file replacing ``path``."""
    tmp = path.with_name(f".{MAIN_DATA_FILE}.{os.getpid()}.rebuild")
    try:
        with _open_h5(tmp, "w") as target:
            for key, value in source.attrs.items():
                target.attrs[key] = value
            for i in range(n):
                source.copy(source[f"episode_{i}"], target, name=f"episode_{i}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _open_journaled(path: Path, episodes: int, create: bool = False):
    """``main_data.hdf5`` opened for writing through the undo journal (see :mod:`cftool.data.journal`)."""
    import h5py

    try:
        journal = JournaledFile(path, episodes, create=create)
    except FileExistsError:
        raise DatasetExistsError(f"{path}: a dataset already exists here") from None
    except FileLockedError:
        raise DatasetError(f"{path}: open for writing in another process (is a collection still running?)") from None
    try:
        return h5py.File(journal, "w" if create else "r+", libver="earliest"), journal
    except Exception as exc:
        journal.close()
        if isinstance(exc, OSError) and not create:
            raise DatasetError(
                f"{path}: not a readable HDF5 file ({' '.join(str(exc).split())}); the file is corrupt or foreign"
            ) from None
        raise


def _recover(path: Path, episodes: int) -> None:
    try:
        recover(path, episodes)
    except FileLockedError:
        raise DatasetError(f"{path}: open for writing in another process (is a collection still running?)") from None


def _open_h5(path: Path, mode: str):
    """Open ``main_data.hdf5`` for writing (superblock v0: no consistency flags to trip over after a kill)."""
    import h5py

    try:
        return h5py.File(path, mode, libver="earliest")
    except FileExistsError:
        raise DatasetExistsError(f"{path}: a dataset already exists here") from None
    except OSError as exc:
        text = str(exc)
        truncated = truncation_message(path, exc)
        if truncated is not None:
            raise DatasetError(truncated) from None
        if is_lock_error(exc):
            raise DatasetError(f"{path}: locked by another process (is a collection still writing it?)") from None
        if mode in ("a", "r") and path.exists():
            raise DatasetError(
                f"{path}: not a readable HDF5 file ({' '.join(text.split())}); the file is corrupt or foreign"
            ) from None
        raise


#: HDF5's words for a file shorter than its superblock says (``eof`` and ``stored_eof`` in bytes).
_TRUNCATED = re.compile(r"truncated file: eof = (\d+).*?stored_eof = (\d+)")
#: HDF5's words for a file another process holds locked ("unable to lock file, errno = 11, ...");
#: a word of its own, so "sblock->base_addr" of a truncated file's message is not one.
_LOCKED = re.compile(r"\b(unable to lock|lock(ed|ing)?)\b")


def truncation_message(path: Path, exc: BaseException) -> str | None:
    """One line for h5py's error on a file cut short (a copy or download that stopped, a full disk),
    or None when ``exc`` is not that."""
    text = " ".join(str(exc).split())
    if "truncated file" not in text.lower():
        return None
    match = _TRUNCATED.search(text)
    sizes = f" (it has {int(match.group(1)):,d} of its {int(match.group(2)):,d} bytes)" if match else ""
    advice = "the dataset is corrupt (a copy cut short, or a full disk); collect it again"
    return f"{path}: the file is truncated{sizes}: {advice}"


def is_lock_error(exc: BaseException) -> bool:
    """Whether h5py's error says another process holds the file locked."""
    return bool(_LOCKED.search(str(exc).lower()))


__all__ = ["DatasetWriter", "DEFAULT_COMPRESSION_LEVEL", "FORMAT_VERSION", "is_lock_error", "truncation_message"]
