"""The checkpoint store of one run: atomic artifact writes, step folders, replay chunks, the pointer.

Layout (artifacts of the run; a local store writes straight into the run's artifact folder, a
remote one under ``./checkpoints/<run id>/`` and uploads)::

    checkpoints/step-000004000/<model file>   the agent (SAC: model.zip; Dreamer: agent.pt)
    checkpoints/step-000004000/state.json     step, segment, wall time, the agent's counters and chunk list
    checkpoints/replay/<chunk>.npz            replay rows added since the previous checkpoint

The run's tag ``cftool.checkpoint`` names the newest complete checkpoint and is set last
(:meth:`CheckpointStore.publish`), so a process killed mid-checkpoint leaves the previous one usable.

Retention (:meth:`CheckpointStore.prune`, after each published checkpoint): the newest ``keep`` step
folders and those at multiples of the milestone interval stay, older ones go. Replay chunks are never
pruned (the newest checkpoint needs every one), nor the published checkpoint, nor folders beyond it.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping

CHECKPOINT_TAG = "cftool.checkpoint"
CHECKPOINT_STEP_TAG = "cftool.checkpoint_step"
STATE_FILE = "state.json"
_STEP_FOLDER = re.compile(r"^step-(\d+)$")


def kept_steps(steps: list[int], newest: int, keep: int, milestone_every: int | None) -> set[int]:
    """Which checkpoint steps the retention rule keeps: the ``keep`` highest at or below ``newest``
    (``keep`` 0: all), those at multiples of ``milestone_every``, and every step above ``newest``
    (left by an invocation that stopped mid-checkpoint: not this rule's to judge). ``newest`` is always kept."""
    below = sorted(s for s in steps if s <= newest)
    if keep <= 0:
        return set(steps)
    kept = set(below[-keep:]) | {s for s in steps if s > newest} | {newest}
    if milestone_every:
        kept |= {s for s in below if s % milestone_every == 0}
    return kept


def step_dir(step: int) -> str:
    """The artifact folder of the checkpoint at ``step`` env steps: ``checkpoints/step-000004000``."""
    return f"checkpoints/step-{int(step):09d}"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (no half-written file)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class CheckpointStore:
    """Reads and writes the checkpoint artifacts of ``run`` (a :class:`cftool.tracking.TrackedRun`, or
    anything with its ``path``/``commit``/``write_text``/``set_tags``/``fetch``/``tags``)."""

    def __init__(self, run):
        self.run = run

    # --- writing ---
    def write_bytes(self, artifact: str, data: bytes) -> None:
        atomic_write_bytes(self.run.path(artifact), data)
        self.run.commit(artifact)

    def write_json(self, artifact: str, value: Mapping[str, Any]) -> None:
        self.run.write_text(artifact, json.dumps(value, indent=1) + "\n")

    def write_npz(self, artifact: str, arrays: Mapping[str, Any]) -> None:
        """One replay chunk (``np.savez``, atomically)."""
        import numpy as np

        stream = io.BytesIO()
        np.savez(stream, **arrays)
        self.write_bytes(artifact, stream.getvalue())

    def publish(self, folder: str, step: int) -> None:
        """Point the run at the complete checkpoint ``folder`` (the last write of a checkpoint)."""
        self.run.set_tags({CHECKPOINT_TAG: folder, CHECKPOINT_STEP_TAG: str(int(step))})

    def step_folders(self) -> dict[int, str]:
        """``{step: folder}`` of the run's checkpoint folders (``checkpoints/step-…``), complete or not."""
        local = getattr(self.run, "local_artifact_dir", None)
        if local is not None:
            names = [p.name for p in (Path(local) / "checkpoints").glob("step-*") if p.is_dir()]
        else:
            listed = self.run.client.list_artifacts(self.run.run_id, "checkpoints")
            names = [Path(info.path).name for info in listed if info.is_dir]
        return {int(m.group(1)): f"checkpoints/{m.group(0)}" for m in map(_STEP_FOLDER.match, names) if m}

    def delete(self, folder: str) -> None:
        """Remove one checkpoint folder: from the run's artifacts (the local folder, or the artifact
        repository of a remote store) and from this process's upload copy."""
        local = getattr(self.run, "local_artifact_dir", None)
        if local is None:
            from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

            repository = get_artifact_repository(self.run.artifact_uri, tracking_uri=self.run.tracking_uri)
            repository.delete_artifacts(folder)
        target = Path(self.run.local_dir) / folder
        if target.is_dir():
            shutil.rmtree(target)

    def prune(self, newest: int, keep: int, milestone_every: int | None = None) -> list[int]:
        """Apply the retention rule (:func:`kept_steps`) after the checkpoint at ``newest`` was
        published; returns the steps removed. The published checkpoint is never among them."""
        if keep <= 0:
            return []
        folders = self.step_folders()
        published = self.latest()
        kept = kept_steps(list(folders), newest, keep, milestone_every)
        removed = []
        for step in sorted(set(folders) - kept):
            if folders[step] == published:
                continue
            self.delete(folders[step])
            removed.append(step)
        return removed

    # --- reading ---
    def latest(self) -> str | None:
        """The newest complete checkpoint's folder, or None."""
        return self.run.tags.get(CHECKPOINT_TAG)

    def fetch(self, artifact: str) -> Path:
        return Path(self.run.fetch(artifact))

    def read_json(self, artifact: str) -> dict[str, Any]:
        return json.loads(self.fetch(artifact).read_text())

    def read_npz(self, artifact: str) -> dict[str, Any]:
        import numpy as np

        with np.load(self.fetch(artifact)) as data:
            return {k: data[k] for k in data.files}
