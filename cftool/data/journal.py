"""An undo journal under HDF5, so that a killed writer never leaves a half-updated file.

HDF5 updates its own structures (superblock, the root group's B-tree and name heap) *in place* when
it flushes, in no crash-safe order: a writer killed during a flush can leave a file whose root group
is unreadable ("addr overflow"), losing every episode, not only the one being written. The writer
therefore opens ``main_data.hdf5`` through h5py's file-object driver with :class:`JournaledFile`,
which copies the old bytes of every region that is about to be overwritten (or truncated) into
``data/.main_data.hdf5.journal`` *before* letting the write through. New data is appended beyond the
committed end of the file and needs no copy.

The journal's header names the committed state it undoes to: the number of listed episodes and the
file size at the last commit (after the episode was flushed and ``metadata.json`` replaced).
:func:`recover`, run before a dataset is opened, restores that state when the journal belongs to the
episode count ``metadata.json`` lists (the writer died before committing the next episode); a
journal with a smaller count is stale (the commit went through) and is dropped. The result is the
exact byte image of the file at its last commit. A clean close removes the journal.
"""

from __future__ import annotations

import errno
import fcntl
import io
import os
import struct
from pathlib import Path

MAGIC = b"CFTJRNL1"
_HEADER = struct.Struct("<8sQQ")  # magic, committed episode count, committed file size
_RECORD = struct.Struct("<QQ")  # offset, length (then the old bytes)


def journal_path(data_file: Path) -> Path:
    return data_file.with_name(f".{data_file.name}.journal")


class FileLockedError(OSError):
    """Another process has the dataset open for writing."""


def _lock(fd: int, path: Path) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise FileLockedError(exc.errno, f"{path} is open for writing in another process") from None
        raise


def _write_all(fd: int, data: bytes, offset: int | None = None) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view) if offset is None else os.pwrite(fd, view, offset)
        view = view[n:]
        if offset is not None:
            offset += n


class JournaledFile(io.RawIOBase):
    """``main_data.hdf5`` as a file object for ``h5py.File(fileobj)``, with an undo journal."""

    def __init__(self, path: Path, episodes: int, create: bool = False):
        self.path = Path(path)
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        self._fd = os.open(self.path, flags, 0o644)
        try:
            _lock(self._fd, self.path)
            self._jfd = os.open(journal_path(self.path), os.O_RDWR | os.O_CREAT, 0o644)
        except BaseException:
            os.close(self._fd)
            raise
        self._pos = 0
        self.checkpoint(episodes)

    # --- the commit protocol -------------------------------------------------------------------
    def checkpoint(self, episodes: int) -> None:
        """The file as it is now is the committed state with ``episodes`` listed episodes."""
        self._committed = os.fstat(self._fd).st_size
        os.ftruncate(self._jfd, 0)
        _write_all(self._jfd, _HEADER.pack(MAGIC, episodes, self._committed), 0)
        self._jend = _HEADER.size

    def _save(self, start: int, end: int) -> None:
        """Copy the committed bytes ``[start, end)`` into the journal (before they change)."""
        end = min(end, self._committed)
        if start >= end:
            return
        old = os.pread(self._fd, end - start, start)
        _write_all(self._jfd, _RECORD.pack(start, len(old)) + old, self._jend)
        self._jend += _RECORD.size + len(old)

    def finish(self) -> None:
        """After a clean close of the HDF5 file: the journal is no longer needed."""
        self._close_fds()
        journal_path(self.path).unlink(missing_ok=True)

    # --- the file-object interface h5py's driver uses -----------------------------------------
    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        if whence == io.SEEK_SET:
            self._pos = offset
        elif whence == io.SEEK_CUR:
            self._pos += offset
        else:
            self._pos = os.fstat(self._fd).st_size + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        data = os.pread(self._fd, len(view), self._pos)
        view[: len(data)] = data
        self._pos += len(data)
        return len(data)

    def write(self, data) -> int:
        data = memoryview(data).cast("B")  # h5py passes a view of HDF5's buffer: no copy
        self._save(self._pos, self._pos + len(data))
        _write_all(self._fd, data, self._pos)
        self._pos += len(data)
        return len(data)

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else size
        self._save(size, self._committed)
        os.ftruncate(self._fd, size)
        return size

    def flush(self) -> None:
        pass

    def _close_fds(self) -> None:
        for name in ("_fd", "_jfd"):
            fd = getattr(self, name, None)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass

    def close(self) -> None:
        """Close without removing the journal (an aborted write is undone on the next open)."""
        self._close_fds()
        super().close()


def recover(data_file: Path, listed_episodes: int) -> bool:
    """Undo an interrupted write of ``data_file`` if its journal says so; ``True`` if it did.

    Raises :class:`FileLockedError` if a writer still has the file open.
    """
    data_file = Path(data_file)
    jpath = journal_path(data_file)
    try:
        journal = jpath.read_bytes()
    except FileNotFoundError:
        return False
    if len(journal) < _HEADER.size or journal[:8] != MAGIC:
        # killed while the journal was being reset right after a commit: nothing to undo
        _drop(jpath, data_file)
        return False
    _, episodes, committed = _HEADER.unpack_from(journal)
    if episodes != listed_episodes or not data_file.exists():
        _drop(jpath, data_file)  # the next commit went through: the journal is stale
        return False
    records = []
    pos = _HEADER.size
    while pos + _RECORD.size <= len(journal):
        offset, length = _RECORD.unpack_from(journal, pos)
        pos += _RECORD.size
        if pos + length > len(journal):
            break  # cut short by the kill: its write never happened
        records.append((offset, journal[pos : pos + length]))
        pos += length
    fd = os.open(data_file, os.O_RDWR)
    try:
        _lock(fd, data_file)
        for offset, old in reversed(records):
            _write_all(fd, old, offset)
        os.ftruncate(fd, committed)
    finally:
        os.close(fd)
    jpath.unlink(missing_ok=True)
    return True


def _drop(jpath: Path, data_file: Path) -> None:
    """Remove a journal that needs no undo — unless a live writer owns it."""
    if data_file.exists():
        fd = os.open(data_file, os.O_RDONLY)
        try:
            _lock(fd, data_file)
        finally:
            os.close(fd)
    jpath.unlink(missing_ok=True)
