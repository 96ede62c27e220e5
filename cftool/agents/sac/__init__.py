"""The stable-baselines3 SAC baseline, with SB3's defaults, on the shared training layer.

* :mod:`.config`   :class:`SACConfig` (SB3's hyperparameters; values of new runs: cftool/configs/sac.yaml)
* :mod:`.fast`     :class:`FastSAC`, SB3's SAC with a cheaper CPU step

Its training and resume (``train_sac``, ``resume_sac``, SAC's checkpoint files, ``load_sac_policy``) are
:mod:`cftool.training.sac`, a layer above.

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
        train_module="cftool.training.sac",
        default_variant=VARIANT,
    )
)


__all__ = [
    "KIND",
    "VARIANT",
    "SACConfig",
    "SACHyperparams",
    "config_from_options",
    "default_config",
    "parse_net_arch",
]
