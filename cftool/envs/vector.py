"""Natively batched environments: a gymnasium ``VectorEnv`` and a stable-baselines3 ``VecEnv``.

Both step all K sub-environments with one simulator call (:class:`cftool.envs.core.TuningCore`).
Sub-environment i seeded by ``reset(seed=s)`` uses seed ``s + i``, as gymnasium's ``SyncVectorEnv``
does, so its transitions equal those of a single :class:`CavityFilterEnv` reset with ``seed=s+i``.

Autoreset: **same-step** (``AutoresetMode.SAME_STEP``, declared in ``metadata["autoreset_mode"]``).
When a sub-environment terminates or truncates, the observation returned for it is already the first
observation of its next episode; the last observation and info of the finished episode are in
``infos["final_obs"]`` and ``infos["final_info"]`` (gymnasium) or ``info["terminal_observation"]``
(stable-baselines3, which also gets ``TimeLimit.truncated``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cftool.envs.core import TuningCore
from cftool.envs.single import make_spaces, spec_from_kwargs
from cftool.spec import FilterSpec


def _seed_list(seed: int | Sequence[int | None] | None, num_envs: int) -> list[int | None]:
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"got {len(seeds)} seeds for {num_envs} sub-environments")
    return seeds


class CavityFilterVectorEnv(VectorEnv):
    """K cavity filters stepped together (gymnasium ``VectorEnv``, same-step autoreset)."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        filter_name: str | None = None,
        spec_file: str | Path | None = None,
        spec: FilterSpec | None = None,
        render_mode: str | None = None,
    ):
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.filter_spec = spec_from_kwargs(filter_name, spec_file, spec)
        self.core = TuningCore(self.filter_spec, num_envs=num_envs)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = make_spaces(self.filter_spec)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._obs = np.zeros((num_envs, self.filter_spec.obs_dim), dtype=np.float32)

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        seeds = _seed_list(seed, self.num_envs)
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seeds[0])
        if seed is not None:
            for i, s in enumerate(seeds):
                self.core.seed(i, s)
        obs, report = self.core.reset()
        self._obs = obs
        return obs.copy(), self.core.batch_info(report)

    def step(self, actions):
        result = self.core.step(actions)
        infos = self.core.batch_info(result.report)
        done = result.terminated | result.truncated
        obs = result.obs
        if done.any():
            idx = np.flatnonzero(done)
            final_obs = np.empty(self.num_envs, dtype=object)  # gymnasium's layout: one entry per sub-env
            for i in idx:
                final_obs[i] = obs[i].copy()
            infos["final_obs"] = final_obs
            infos["_final_obs"] = done.copy()
            infos["final_info"] = {k: v.copy() for k, v in infos.items() if not k.startswith("_") and k != "final_obs"}
            infos["_final_info"] = done.copy()
            new_obs, report = self.core.reset(idx)
            obs = obs.copy()
            obs[idx] = new_obs
            fresh = self.core.batch_info(report, idx)
            for key, value in fresh.items():  # infos of the reset sub-envs describe their new episode
                infos[key][idx] = value
        self._obs = obs
        return obs.copy(), result.reward.copy(), result.terminated.copy(), result.truncated.copy(), infos

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from cftool.plotting import render_rgb

        clean = self.core.clean_response()
        return [render_rgb(self.filter_spec, clean, i) for i in range(self.num_envs)]


def make_sb3_vec_env(
    num_envs: int = 1,
    filter_name: str | None = None,
    spec_file: str | Path | None = None,
    spec: FilterSpec | None = None,
    seed: int | None = None,
):
    """A stable-baselines3 ``VecEnv`` over the batched core (imports stable-baselines3 lazily)."""
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class CavityFilterSB3VecEnv(VecEnv):
        """K cavity filters as a stable-baselines3 ``VecEnv`` (same batched core, same-step autoreset)."""

        def __init__(self):
            self.filter_spec = spec_from_kwargs(filter_name, spec_file, spec)
            self.core = TuningCore(self.filter_spec, num_envs=num_envs)
            obs_space, act_space = make_spaces(self.filter_spec)
            self.render_mode = None
            super().__init__(num_envs, obs_space, act_space)
            self._actions = np.zeros((num_envs, self.filter_spec.n_screws))
            if seed is not None:
                self.seed(seed)

        def reset(self):
            for i, s in enumerate(self._seeds):
                if s is not None:
                    self.core.seed(i, s)
            self._reset_seeds()
            obs, report = self.core.reset()
            self.reset_infos = [self.core.info(i, report) for i in range(self.num_envs)]
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = np.asarray(actions, dtype=np.float64)

        def step_wait(self):
            result = self.core.step(self._actions)
            done = result.terminated | result.truncated
            infos = [self.core.info(i, result.report) for i in range(self.num_envs)]
            obs = result.obs
            if done.any():
                idx = np.flatnonzero(done)
                obs = obs.copy()
                new_obs, report = self.core.reset(idx)
                for row, i in enumerate(idx):
                    infos[i]["terminal_observation"] = result.obs[i].copy()
                    infos[i]["TimeLimit.truncated"] = bool(result.truncated[i] and not result.terminated[i])
                    self.reset_infos[i] = self.core.info(i, report, row)
                obs[idx] = new_obs
            return obs, result.reward.astype(np.float32), done, infos

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices=None) -> list[Any]:
            return [getattr(self, attr_name) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
            setattr(self, attr_name, value)

        def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
            return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [False for _ in self._get_indices(indices)]

        def get_images(self):
            from cftool.plotting import render_rgb

            clean = self.core.clean_response()
            return [render_rgb(self.filter_spec, clean, i) for i in range(self.num_envs)]

    return CavityFilterSB3VecEnv()
