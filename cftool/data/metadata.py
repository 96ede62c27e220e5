"""Dataset metadata that every writer of a cftool dataset fills the same way (collect, evaluate)."""

from __future__ import annotations

import getpass
import os
from pathlib import Path

from cftool.spec import FilterSpec


def env_spec_json(spec: FilterSpec, spec_file: Path | None) -> str | None:
    """The gymnasium EnvSpec Minari's ``recover_environment`` uses (``None`` when not reproducible)."""
    import gymnasium as gym
    from gymnasium.envs.registration import EnvSpec

    from cftool.envs import ENV_IDS

    if spec_file is not None:
        env_spec = EnvSpec(
            id=f"cftool/CavityFilter-{spec.name}-v0",
            entry_point="cftool.envs.single:CavityFilterEnv",
            kwargs={"spec_file": str(Path(spec_file).resolve())},
        )
    elif spec.name in ENV_IDS:
        env_spec = gym.spec(ENV_IDS[spec.name])
    else:
        return None
    try:
        return env_spec.to_json()
    except (TypeError, ValueError):
        return None


def author() -> str:
    """The dataset's author: ``$CFTOOL_AUTHOR``, else the user name."""
    try:
        return os.environ.get("CFTOOL_AUTHOR") or getpass.getuser()
    except Exception:  # noqa: BLE001 - no user name in some containers
        return "cftool"
