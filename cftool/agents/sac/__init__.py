"""The stable-baselines3 SAC baseline, with SB3's defaults, on the shared training layer.

* :mod:`.config`   :class:`SACConfig` (SB3's hyperparameters; values of new runs: cftool/configs/sac.yaml)
* :mod:`.trainer`  training and resume (:func:`train_sac`, :func:`resume_sac`), SAC's checkpoint files

Registers the ``sac`` agent kind (:mod:`cftool.agents.registry`). Importing this package imports
neither torch nor stable-baselines3.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from cftool.agents import registry
from cftool.agents.sac.config import (
    VARIANT,
    SACConfig,
    SACHyperparams,
    config_from_options,
    default_config,
    parse_net_arch,
)
from cftool.agents.sac.trainer import Checkpointer, SACTrainer, make_env, resume_sac, train_sac
from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG

MODEL_FILE = "model.zip"


def _is_model_file(path: Path) -> bool:
    """stable-baselines3's ``model.zip``: a zip archive with ``data`` and ``policy.pth``."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False
    return {"data", "policy.pth"} <= members


def _load(model_file: Path, config: dict | None = None):
    """A SAC checkpoint as FastSAC: plain SB3's actions, about half the ``predict`` cost."""
    from cftool.agents.sac.fast import FastSAC

    return FastSAC.load(model_file, device="cpu")


def _variant(config) -> str:
    """``sb3-default``; ``sb3-default-bf16`` for bfloat16 products; then ``-<suffix>`` for a run with
    ``variant_suffix`` (an ablation)."""
    get = config.get if isinstance(config, dict) else lambda name: getattr(config, name, None)
    variant = f"{VARIANT}-bf16" if get("compute_dtype") == "bfloat16" else VARIANT
    suffix = get("variant_suffix")
    return f"{variant}-{suffix}" if suffix else variant


KIND = registry.register(
    registry.AgentKind(
        name="sac",
        label="SAC",
        checkpoint_file=MODEL_FILE,
        load=_load,
        is_model_file=_is_model_file,
        variant_of=_variant,
        config_class=SACConfig,
        train_command="train-sac",
        train_module="cftool.agents.sac.trainer",
        default_variant=VARIANT,
    )
)


def load_sac_policy(
    ref: str | Path, step: int | None = None, tracking_uri: str | None = None, filter_name: str | None = None
):
    """A trained SAC model (it has SB3's ``predict``, so it *is* a :class:`cftool.agents.base.Policy`).

    ``ref``: a ``model.zip``, a checkpoint folder, or a run id / run name (its newest checkpoint,
    or the checkpoint at ``step``)."""
    from cftool.training.checkpoints import step_dir

    path = Path(ref)
    if path.is_file():
        return _load(path)
    if path.is_dir() and (path / MODEL_FILE).is_file():
        return _load(path / MODEL_FILE)
    from cftool import tracking

    run = tracking.find_run(str(ref), filter_name, tracking_uri)
    folder = step_dir(step) if step is not None else run.tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint")
    return _load(run.fetch(f"{folder}/{MODEL_FILE}"))


__all__ = [
    "CHECKPOINT_STEP_TAG",
    "CHECKPOINT_TAG",
    "Checkpointer",
    "SACTrainer",
    "make_env",
    "KIND",
    "VARIANT",
    "SACConfig",
    "SACHyperparams",
    "config_from_options",
    "default_config",
    "load_sac_policy",
    "parse_net_arch",
    "resume_sac",
    "train_sac",
]
