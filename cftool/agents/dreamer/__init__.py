"""Dreamer (after DreamerV2) with a learned-variance decoder: the paper's agent (its section 3).

Modules, composed by :class:`~cftool.agents.dreamer.agent.DreamerAgent`:

* :mod:`.config`   :class:`DreamerConfig` (the values of new runs: cftool/configs/dreamer.yaml; a tiny test config)
* :mod:`.networks` MLP encoder, Gaussian decoder (``decoder_std`` learned or fixed), reward and
  optional termination heads
* :mod:`.rssm`     the recurrent state-space model (GRU deterministic state; discrete or Gaussian
  stochastic latents), KL balancing and free nats
* :mod:`.behavior` actor–critic on imagined latent rollouts (tanh-Gaussian actor, critic with a
  slow target, λ-returns, entropy bonus)
* :mod:`.replay`   sequence replay on numpy (one stream per sub-environment), warm start from an
  HDF5 dataset
* :mod:`.accel`    how the update runs faster (``model.backend = "fused"``): hand-written backward
  passes, overlapped updates, allocator tuning; the same maths
* :mod:`.checkpoint` a trained agent from its ``agent.pt`` (the run's config and spec beside it)

Its training loop (tracking, evaluation, checkpoints) is :mod:`cftool.training.dreamer`, a layer above.

Torch is imported by the submodules, not here.
"""

from __future__ import annotations

from pathlib import Path

from cftool.agents import registry
from cftool.agents.dreamer.accel import backend_used
from cftool.agents.dreamer.config import DreamerConfig, default_config, tiny_config

AGENT_FILE = "agent.pt"
#: The run tag naming the backend that ran ("fused" or "reference"; ``model.backend`` is the one asked for).
BACKEND_TAG = "dreamer_backend_used"


def _is_model_file(path: Path) -> bool:
    """A Dreamer ``agent.pt``: torch.save's zip format (a ``data.pkl`` member), or an older ``.pt``."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            return any(m.endswith("/data.pkl") or m == "data.pkl" for m in archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return path.suffix == ".pt" and path.is_file()


def _load(model_file: Path, config: dict | None):
    from cftool.agents.dreamer.checkpoint import load_agent_file

    return load_agent_file(model_file, config)


def _variant(config) -> str:
    if config is None:
        return "default"
    if isinstance(config, dict):
        from cftool.config import config_from_dict

        config = config_from_dict(DreamerConfig, config)
    return config.variant


KIND = registry.register(
    registry.AgentKind(
        name="dreamer",
        label="Dreamer",
        checkpoint_file=AGENT_FILE,
        load=_load,
        is_model_file=_is_model_file,
        variant_of=_variant,
        config_class=DreamerConfig,
        train_command="train-dreamer",
        train_module="cftool.training.dreamer",
        run_tags=lambda config: {"decoder_std": config.model.decoder_std, BACKEND_TAG: backend_used(config.model)},
    )
)

__all__ = ["BACKEND_TAG", "KIND", "DreamerConfig", "default_config", "tiny_config"]
