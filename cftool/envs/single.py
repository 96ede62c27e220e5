"""``CavityFilterEnv``: one detuned filter as a :class:`gymnasium.Env` (see :mod:`cftool.envs.core`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from cftool.envs.core import TuningCore
from cftool.spec import FilterSpec, resolve_spec


def spec_from_kwargs(filter_name: str | None, spec_file: str | Path | None, spec: FilterSpec | None) -> FilterSpec:
    """One spec from the environment kwargs: a spec object, a spec file or a built-in name."""
    if spec is not None:
        return spec
    return resolve_spec(filter_name if spec_file is None else None, spec_file)


def make_spaces(spec: FilterSpec) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """(observation space ``Box(-1, 1, (8·F,))``, action space ``Box(-1, 1, (m,))``), float32."""
    obs = gym.spaces.Box(-1.0, 1.0, (spec.obs_dim,), dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (spec.n_screws,), dtype=np.float32)
    return obs, act


class CavityFilterEnv(gym.Env):
    """Tune one cavity filter: every step turns all screws at once (1 = 1080°).

    Args:
        filter_name: a built-in filter (``"6p2z"``, ``"8p4z"``), or
        spec_file: a spec YAML file, or
        spec: an already loaded :class:`~cftool.spec.FilterSpec`.
        render_mode: ``"rgb_array"`` returns the network-analyser plot as ``uint8 [H, W, 3]``.

    ``info`` holds ``is_success``, ``violation_db`` and ``margin_db`` per mask, and — for baselines
    and debugging only, never for agents — the true ``offsets`` (θ − θ*, unit actions), ``params``,
    ``qu``, ``port_scale``, ``parasitic`` and ``drift_mhz``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        filter_name: str | None = None,
        spec_file: str | Path | None = None,
        spec: FilterSpec | None = None,
        render_mode: str | None = None,
    ):
        self.filter_spec = spec_from_kwargs(filter_name, spec_file, spec)
        self.core = TuningCore(self.filter_spec, num_envs=1)
        self.observation_space, self.action_space = make_spaces(self.filter_spec)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, not {render_mode!r}")
        self.render_mode = render_mode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.core.rngs[0] = self.np_random  # the env's seeded generator drives the instance and the noise
        obs, report = self.core.reset()
        return obs[0], self.core.info(0, report)

    def step(self, action):
        result = self.core.step(np.asarray(action, dtype=np.float64)[None])
        info = self.core.info(0, result.report)
        return result.obs[0], float(result.reward[0]), bool(result.terminated[0]), bool(result.truncated[0]), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from cftool.plotting import render_rgb

        return render_rgb(self.filter_spec, self.core.clean_response(), 0)
