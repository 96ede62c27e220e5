"""The world model: encoder → RSSM → decoder / reward head (/ termination head), one optimiser.

Loss per update on a replay batch ``[B, L]`` (rows as in :mod:`cftool.agents.dreamer.replay`):

    recon      Σ_d Gaussian NLL of the observation under the decoder (``decoder_std``; logged as
               ``train/recon_nll``), β-NLL-weighted with ``decoder_beta > 0`` (``train/recon_loss``)
    reward     ½ (r̂ − symlog r)² (or raw r) — rows that start an episode carry no reward and are masked
               (with ``reward_source`` "masks" / "margins" behaviour learning reads the reward through
               the masks instead, :mod:`.mask_reward`; the head still trains and is logged)
    excess     ``reward_source = "margins"`` only: ½ Σ_points (ê − e)² of the mask points' excesses
               over their levels (e in units of 10 dB, floored at −``excess_floor_db``: a point far inside
               its mask, e.g. rejection at the noise floor, needs no precision), weighted by ``excess_loss_scale``
    kl         KL balancing with free nats (:meth:`RSSM.kl_loss`)
    term       Bernoulli NLL of ``is_terminal`` (termination head only)

    loss = recon + reward_loss_scale · reward + kl_scale · kl + term (+ excess_loss_scale · excess)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer.accel import backend_used
from cftool.agents.dreamer.networks import (
    Decoder,
    mlp,
    Encoder,
    RewardHead,
    ScalarHead,
    clip_grad_norm,
    fused_optimizer,
)
from cftool.agents.dreamer.rssm import RSSM


#: The excess head's unit (dB): it regresses ``excess_db / EXCESS_UNIT_DB``, values of order one.
EXCESS_UNIT_DB = 10.0


class WorldModel(nn.Module):
    """``mask_reward``: the filter's :class:`~.mask_reward.MaskReward`, needed for ``reward_source``
    ``"masks"`` (imagined rewards from the decoded observation) and ``"margins"`` (from a head that
    regresses each mask point's excess over its level, trained on the replay's observations)."""

    def __init__(self, obs_dim: int, action_dim: int, cfg, mask_reward: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(obs_dim, cfg.units, cfg.encoder_layers, cfg.layer_norm, cfg.symlog_obs)
        self.rssm = RSSM(
            self.encoder.out_dim,
            action_dim,
            cfg.deter,
            cfg.rssm_hidden,
            cfg.stoch,
            cfg.discrete,
            cfg.unimix,
            cfg.gaussian_min_std,
            cfg.layer_norm,
            backend_used(cfg),
        )
        feat = self.rssm.feat_dim
        self.decoder = Decoder(
            feat,
            obs_dim,
            cfg.units,
            cfg.decoder_layers,
            cfg.decoder_std,
            cfg.decoder_min_std,
            cfg.decoder_max_std,
            cfg.decoder_init_std,
            cfg.layer_norm,
            cfg.decoder_beta,
            cfg.decoder_std_detach,
        )
        self.reward_head = RewardHead(
            feat, cfg.units, cfg.head_layers, cfg.layer_norm, cfg.reward_symlog, cfg.reward_log_scale
        )
        self.termination = (
            ScalarHead(feat, cfg.units, cfg.head_layers, cfg.layer_norm, zero_init=False)
            if cfg.termination_head
            else None
        )
        if self.termination is not None:  # a continue logit, starting at "continue"
            nn.init.zeros_(self.termination.net[-1].weight)
            nn.init.constant_(self.termination.net[-1].bias, 5.0)
        if cfg.needs_masks:
            if mask_reward is None:
                raise ValueError(
                    f"reward_source {cfg.reward_source!r} / success_terminates needs the filter's masks (mask_reward)"
                )
            if mask_reward.obs_dim != obs_dim:
                raise ValueError(f"mask reward for {mask_reward.obs_dim}-dim observations, model has {obs_dim}")
        self.mask_reward = mask_reward if cfg.needs_masks else None
        self.excess_head = (
            mlp(feat, cfg.units, cfg.head_layers, mask_reward.n_points, cfg.layer_norm)
            if cfg.reward_source == "margins"
            else None
        )
        self.opt = fused_optimizer(
            torch.optim.AdamW, self.parameters(), lr=cfg.model_lr, eps=cfg.model_eps, weight_decay=cfg.weight_decay
        )

    def tuned(self, feat: torch.Tensor) -> torch.Tensor | None:
        """``[...]`` bool: the states read as tuned — every mask met by the excesses the masks read
        (``reward_source`` "masks" / "margins"), or a predicted reward above half the success bonus
        (the reward head: the environment's reward is positive only for a tuned filter) — None
        without the filter's masks."""
        return self.reward_and_tuned(feat)[1]

    def reward(self, feat: torch.Tensor) -> torch.Tensor:
        """The reward behaviour learning maximises for features ``[..., feat]``: the reward head's
        (``reward_source = "head"``), the masks' reward of the decoded mean observation (``"masks"``)
        or of the excess head's per-point excesses (``"margins"``)."""
        return self.reward_and_tuned(feat)[0]

    def reward_and_tuned(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``reward(feat)`` and ``tuned(feat)`` from one pass of the head they read (the imagination
        asks for both when ``success_terminates``)."""
        if self.cfg.reward_source == "head":
            reward = self.reward_head(feat)
            if self.mask_reward is None:
                return reward, None
            r = self.reward_head.decode(reward) if self.reward_head.log_scale > 0 else reward
            return reward, self._reads_tuned(r.detach())
        if self.excess_head is not None:
            excess = EXCESS_UNIT_DB * self.excess_head(feat)
        else:
            excess = self.mask_reward.excess_db(self.decoder.mean_of(feat))
        return self._read_excess(excess)

    def _reads_tuned(self, reward: torch.Tensor) -> torch.Tensor:
        """The reward head's tuned reading of predicted rewards (reward units): above half the success
        bonus — the environment's reward is positive only for a tuned filter."""
        return reward > 0.5 * self.mask_reward.success_bonus

    def _read_excess(self, excess_db: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(reward, tuned) of per-point excesses ``[..., P]`` (dB) through the masks, tightened by
        ``mask_margin_db``: a point counts as met only ``margin`` dB inside its level."""
        if self.cfg.mask_margin_db > 0:
            excess_db = excess_db + self.cfg.mask_margin_db
        return self.mask_reward.reward_of_excess(excess_db), ~(excess_db.detach() > 0).any(-1)

    def loss(self, batch: dict[str, torch.Tensor]):
        """(total loss, posterior states ``[B, L, ...]``, metrics)."""
        cfg = self.cfg
        obs = batch["obs"]
        embed = self.encoder(obs)
        post, prior = self.rssm.observe(embed, batch["action"], batch["is_first"])
        feat = self.rssm.feat(post)
        recon_loss, nll, mean, std = self.decoder.loss(feat, obs)
        recon = recon_loss.mean()
        mask = (~batch["is_first"]).to(obs.dtype)
        reward_err, pred_r = self.reward_head.loss_and_prediction(feat, batch["reward"])
        reward_loss = (reward_err * mask).sum() / mask.sum().clamp(min=1)
        kl_loss, kl_value = self.rssm.kl_loss(post, prior, cfg.kl_balance, cfg.kl_free)
        loss = recon + cfg.reward_loss_scale * reward_loss + cfg.kl_scale * kl_loss
        metrics = {}
        if self.excess_head is not None:  # ½ Σ_points (ê − e)², e = excess_db(obs) / 10 dB
            excess = self.excess_head(feat)
            target = self.mask_reward.excess_db(obs).clamp(min=-cfg.excess_floor_db) / EXCESS_UNIT_DB
            excess_loss = 0.5 * (excess - target).square().sum(-1).mean()
            loss = loss + cfg.excess_loss_scale * excess_loss
            metrics["train/excess_loss"] = excess_loss
        if self.termination is not None:
            cont_logit = self.termination(feat)
            term_loss = F.binary_cross_entropy_with_logits(cont_logit, (~batch["is_terminal"]).to(obs.dtype))
            loss = loss + term_loss
            metrics["train/termination_loss"] = term_loss
        with torch.no_grad():
            mse_obs = ((mean - obs) ** 2).mean()
            rows = mask.sum().clamp(min=1)
            reward_mae = ((pred_r - batch["reward"]).abs() * mask).sum() / rows
            # the reward behaviour learning reads, of the posterior, against the true one
            if cfg.reward_source != "head":
                excess_db = (
                    EXCESS_UNIT_DB * excess if self.excess_head is not None else self.mask_reward.excess_db(mean)
                )
                mask_r = self.mask_reward.reward_of_excess(excess_db)  # the spec's masks: the reading's accuracy
                metrics["train/mask_reward_mae"] = ((mask_r - batch["reward"]).abs() * mask).sum() / rows
                read_tuned = self._read_excess(excess_db)[1]
            elif self.mask_reward is not None:
                read_tuned = self._reads_tuned(pred_r)
            if self.mask_reward is not None:  # the tuned reading of the posterior against the env's success
                tuned = batch["reward"] > 0  # the env's reward is positive only for a tuned filter
                metrics["train/tuned_false_rate"] = ((read_tuned & ~tuned).to(obs.dtype) * mask).sum() / rows
                metrics["train/tuned_missed_rate"] = ((~read_tuned & tuned).to(obs.dtype) * mask).sum() / rows
        metrics.update(
            {
                "train/model_loss": loss,
                "train/recon_nll": nll.mean(),
                "train/recon_loss": recon,
                "train/recon_mse": mse_obs,
                "train/reward_loss": reward_loss,
                "train/reward_mae": reward_mae,
                "train/kl": kl_value,
                "train/kl_loss": kl_loss,
                "train/decoder_std_mean": std.mean(),
                "train/decoder_std_min": std.min(),
                "train/decoder_std_max": std.max(),
            }
        )
        return loss, post, metrics

    def update(self, batch: dict[str, torch.Tensor]):
        """One optimiser step; returns (detached posterior states, metrics as floats)."""
        loss, post, metrics = self.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = clip_grad_norm(self.parameters(), self.cfg.model_clip)
        self.opt.step()
        out = {k: float(v.detach()) for k, v in metrics.items()}
        out["train/model_grad_norm"] = float(norm)
        return {k: v.detach() for k, v in post.items()}, out
