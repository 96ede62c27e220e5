"""The environment's reward as a differentiable function of an observation (``model.reward_source = "masks"``).

The tuning reward is a known function of what the agent observes: ``−reward_scale · Σ violation_dB``
over the mask points of the measured response, ``success_bonus`` when every mask is met
(:mod:`cftool.envs.core`). A reward head has to learn that function from samples, and near the goal it
cannot resolve it: a filter just outside its masks earns about −0.04 a step while the head's error is
0.15–0.26 (6p2z, measured). :class:`MaskReward` computes the same reward from the decoder's mean
observation instead, so imagined rewards are as precise as the decoded response (σ down to the
measurement-noise floor, 1e-3) and their gradient points every violating point towards its level.

``reward_source = "margins"`` learns the per-point excesses instead (:meth:`MaskReward.excess_db`, a
head of the world model regressing them in units of 10 dB) and reads the reward from those: dense,
dB-scaled supervision of exactly the quantities the reward is made of, where an error in the decoded
real and imaginary parts is amplified at the small |S| of the return-loss and rejection masks.

It evaluates the spec's masks exactly as :func:`cftool.sim.measurement._mask_row` does (per point
``10·log10 |S|²`` against the mask level, summed over the violating points), in torch, elementwise:
no state, no parameters, so checkpoints are unchanged.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: |S|² floor of the differentiable dB (−100 dB): keeps ∂dB/∂|S|² = 4.34/|S|² finite. The
#: environment floors at 1e-30; measured responses stay above ~1e-7 (the noise, σ = 1e-3 per part).
POWER_FLOOR = 1e-10


class MaskReward(nn.Module):
    """``reward(obs)``: the environment's reward of observations ``[..., 8·F]`` (the observation's
    point-major layout, :mod:`cftool.envs.core`), shape ``[...]``.

    Built from a :class:`~cftool.spec.FilterSpec`: for every mask point the indices of its
    S-parameter's real and imaginary parts in the observation, its level (dB) and its bound."""

    def __init__(self, spec):
        super().__init__()
        from cftool.sim.masks import MaskEvaluator

        evaluator = MaskEvaluator(spec)
        param, upper, level, start, points = evaluator.tables
        counts = np.diff(start)
        real = 8 * points + 2 * np.repeat(param, counts)
        self.register_buffer("real_index", torch.as_tensor(real, dtype=torch.long), persistent=False)
        self.register_buffer("imag_index", torch.as_tensor(real + 1, dtype=torch.long), persistent=False)
        self.register_buffer(
            "level_db", torch.as_tensor(np.repeat(level, counts), dtype=torch.float32), persistent=False
        )
        # violation = relu(sign · (dB − level)): +1 for "≤ level" masks, −1 for "≥ level"
        sign = np.where(np.repeat(upper, counts), 1.0, -1.0)
        self.register_buffer("sign", torch.as_tensor(sign, dtype=torch.float32), persistent=False)
        self.obs_dim = int(spec.obs_dim)
        self.reward_scale = float(spec.episode.reward_scale or 1.0 / evaluator.n_points)
        self.success_bonus = float(spec.episode.success_bonus)

    @property
    def n_points(self) -> int:
        return int(self.level_db.shape[0])

    def excess_db(self, obs: torch.Tensor) -> torch.Tensor:
        """``[..., P]``: each mask point's signed distance (dB) past its level — positive where it
        violates the mask, negative where it meets it with that margin."""
        power = obs[..., self.real_index].square() + obs[..., self.imag_index].square()
        db = 10.0 * torch.log10(power.clamp(min=POWER_FLOOR))
        return self.sign * (db - self.level_db)

    def violation_db(self, obs: torch.Tensor) -> torch.Tensor:
        """``[..., P]``: each mask point's distance (dB) to the wrong side of its level, 0 where met."""
        return torch.relu(self.excess_db(obs))

    def reward_of_excess(self, excess_db: torch.Tensor) -> torch.Tensor:
        """The reward ``[...]`` of per-point excesses ``[..., P]`` (:meth:`excess_db`'s, or predicted ones)."""
        total = torch.relu(excess_db).sum(-1)
        return torch.where(total > 0, -self.reward_scale * total, torch.full_like(total, self.success_bonus))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.reward_of_excess(self.excess_db(obs))
