"""Load a trained Dreamer agent from its checkpoint file (``agent.pt``), for evaluation and play.

The agent layer's half of Dreamer's checkpoints: :mod:`cftool.training.dreamer` writes them and finds
them in a tracked run; this reads one file (with the run's ``config.json`` and spec snapshot beside it)
without the tracking store, so that :mod:`cftool.agents.registry` can load it.
"""

from __future__ import annotations

from pathlib import Path

from cftool.agents.dreamer.config import DreamerConfig


def needs_masks(config: dict) -> bool:
    """Whether a run's ``config.json`` needs the filter's masks (``ModelConfig.needs_masks``: its agent
    is built with the spec)."""
    from cftool.config import config_from_dict

    return config_from_dict(DreamerConfig, config).model.needs_masks


def load_agent_file(path: Path, config: dict | None = None, spec_file: Path | None = None):
    """A :class:`DreamerAgent` from an ``agent.pt``; ``config``: the run's ``config.json`` as a dict
    (default: the one of the run whose artifact folder holds the checkpoint); ``spec_file``: the run's
    spec snapshot, which rewards read through the masks are built from (default: the one in that
    artifact folder, else the spec the config names)."""
    import json

    import torch

    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.config import config_from_dict
    from cftool.spec import load_spec

    artifacts = path.parent.parent.parent
    if config is None:
        cfg_file = artifacts / "config.json"
        if not cfg_file.is_file():
            raise ValueError(f"{path}: cannot find the run's config.json next to the checkpoint")
        config = json.loads(cfg_file.read_text())
    if spec_file is None and needs_masks(config):  # only mask rewards and success_terminates need the spec
        snapshots = sorted((artifacts / "spec").glob("*.yaml"))
        spec_file = snapshots[0] if len(snapshots) == 1 else None
    spec = load_spec(spec_file) if spec_file is not None else None
    saved = torch.load(path, map_location="cpu", weights_only=False)
    state = saved["agent"]
    agent = DreamerAgent(
        config_from_dict(DreamerConfig, config), state["obs_dim"], state["action_dim"], num_envs=1, spec=spec
    )
    agent.load_state_dict(state)
    return agent
