"""The checkpoint store of one run: atomic artifact writes, step folders, replay chunks, the pointer.

Layout (artifacts of the run; a local store writes straight into the run's artifact folder, a
remote one under ``./checkpoints/<run id>/`` and uploads)::

    checkpoints/step-000004000/<model file>   the agent (SAC: model.zip; Dreamer: agent.pt)
    checkpoints/step-000004000/state.json     step, segment, wall time, the agent's counters and chunk list
    checkpoints/replay/<chunk>.npz            replay rows added since the previous checkpoint

The run's tag ``cftool.checkpoint`` names the newest complete checkpoint and is set last
(:meth:`CheckpointStore.publish`), so a process killed mid-checkpoint leaves the previous one usable.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any, Mapping

CHECKPOINT_TAG = "cftool.checkpoint"
CHECKPOINT_STEP_TAG = "cftool.checkpoint_step"
STATE_FILE = "state.json"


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
