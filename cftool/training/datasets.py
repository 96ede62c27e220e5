"""Checks on a dataset a training run warm-starts from, made before the run exists."""

from __future__ import annotations

from pathlib import Path


def check_training_dataset(dataset_id: str, root: str | Path | None, obs_dim: int, action_dim: int) -> int:
    """Open dataset ``dataset_id`` and check that a run may train on it; returns its episode count.

    Raises ValueError (one line) for a dataset that is missing, unreadable, of other dimensions, or
    recorded on evaluation filters (``cftool evaluate --save-dataset``): training on those would
    train on the evaluation's own test set."""
    from cftool.data import DatasetError, open_dataset
    from cftool.evaluation import is_evaluation_seed

    try:
        with open_dataset(dataset_id, root) as ds:
            if ds.obs_dim != obs_dim or ds.action_dim != action_dim:
                raise ValueError(
                    f"dataset {dataset_id} has observations of {ds.obs_dim} and actions of {ds.action_dim} floats; "
                    f"this filter needs {obs_dim} and {action_dim}"
                )
            scheme = (ds.cftool or {}).get("seed_scheme")
            if scheme == "cftool.evaluation.evaluation_seeds" or any(
                s is not None and is_evaluation_seed(s) for s in ds.seeds()
            ):
                raise ValueError(
                    f"dataset {dataset_id} was recorded on evaluation filters (cftool evaluate --save-dataset): "
                    "a run must not train on its own test set; collect one with 'cftool collect'"
                )
            return ds.total_episodes
    except DatasetError as exc:
        raise ValueError(f"--dataset {dataset_id}: {' '.join(str(exc).split())}") from None
    except OSError as exc:
        raise ValueError(f"--dataset {dataset_id}: cannot read it ({' '.join(str(exc).split())})") from None
