"""Actor–critic trained on imagined latent rollouts (DreamerV2's behaviour learning).

From ``N`` start states (posterior states of a replay batch, detached) the actor imagines
``horizon`` steps with the RSSM prior. With features s_0 … s_H, predicted rewards r(s_1) … r(s_H)
(the reward of arriving in a state, the replay convention) and slow-critic values v(s_t):

    R_H = v(s_H),   R_t = r(s_{t+1}) + γ_{t+1} · ((1 − λ) · v(s_{t+1}) + λ · R_{t+1})

with γ_t = ``discount`` (times the predicted continue probability when the termination head is
on, and 0 after a state read as tuned with ``success_terminates``), and r(s_{t+1}) less the control
cost ``actor_action_cost · ‖a_t‖²`` when that is set: a screw
pushed against its end stop changes nothing, so the model's gradient for pushing on is zero and
nothing would pull the actor back from an end stop it reached; the cost makes a push that changes
nothing worse than none. The actor maximises
Σ_t w_t (R_t + η · H[π(·|s_t)] − c · Σ_i max(|μ_i| − b, 0)²), w_t = Π_{k<t} γ_k
(the last term keeps the pre-squash means μ out of tanh's flat tails, see :func:`mean_penalty`;
c = ``actor_mean_reg``, b = ``actor_mean_bound``), either by backpropagating
through the learned dynamics (``actor_grad = "dynamics"``, DreamerV1/V2 continuous control) or by
REINFORCE with the critic as baseline; the critic regresses R_t (in symlog space with
``critic_symlog``) and its slow copy, refreshed every ``slow_target_every`` updates, gives the targets.

With ``actor_target_entropy`` set, the fixed η·H is replaced by SAC's automatic coefficient: the
bonus is α·(−log π(a|s)) of the imagined (squashed) actions, and log α follows the gradient of
−log α·(log π + m·target), so α grows while the policy's entropy is below m·target (m action
dimensions) and shrinks above it. SAC starts at α = 1 and explores almost at random until its
critic knows better (measured on 6p2z: α 0.77 at 1k steps, 0.02 at 17k), while a fixed η = 3e-3
let the Dreamer actor commit within 3k steps.

The actor is a tanh-squashed Gaussian: ``a = tanh(μ + σ·ε)``; the deterministic action is
``tanh(μ)``; the fixed entropy bonus uses the pre-squash Gaussian's entropy, the automatic one
−log π of the squashed sample (as SAC).
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer.accel import backend_used
from cftool.agents.dreamer.networks import (
    ScalarHead,
    clip_grad_norm,
    fused_optimizer,
    mlp,
    symexp,
    symlog,
)


class Actor(nn.Module):
    def __init__(
        self,
        feat_dim: int,
        action_dim: int,
        units: int,
        layers: int,
        init_std: float = 1.0,
        min_std: float = 0.05,
        max_std: float = 2.0,
        layer_norm: bool = True,
    ):
        super().__init__()
        self.net = mlp(feat_dim, units, layers, 2 * action_dim, layer_norm)
        self.min_std, self.max_std = min_std, max_std
        frac = (init_std - min_std) / (max_std - min_std)
        self._std_bias = math.log(frac / (1 - frac))

    def dist(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh (mean, std)."""
        mean, raw = self.net(feat).chunk(2, -1)
        std = self.min_std + (self.max_std - self.min_std) * torch.sigmoid(raw + self._std_bias)
        return mean, std

    def forward(self, feat: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        mean, std = self.dist(feat)
        if deterministic:
            return torch.tanh(mean)
        return torch.tanh(mean + std * torch.randn_like(std))

    def sample(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, log π(a|s) with the tanh correction, pre-squash entropy, pre-squash mean)."""
        mean, std = self.dist(feat)
        eps = torch.randn_like(std)
        u = mean + std * eps
        action = torch.tanh(u)
        log_prob, entropy = self.log_prob_entropy(std, eps, u)
        return action, log_prob, entropy, mean

    @staticmethod
    def log_prob_entropy(std: torch.Tensor, eps: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log π(a|s) with the tanh correction, pre-squash entropy) of ``a = tanh(u)``, ``u = μ + σ·ε``;
        inputs ``[..., m]``, outputs ``[...]`` (elementwise, so a whole rollout goes in one call)."""
        log_std = torch.log(std)
        log_prob = (-0.5 * eps.detach() ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1)
        return log_prob, entropy

    def log_prob(self, feat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mean, std = self.dist(feat)
        a = action.clamp(-0.999999, 0.999999)
        u = torch.atanh(a)
        lp = (-0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
        return lp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)


class Critic(ScalarHead):
    """State value; with ``use_symlog`` it predicts symlog(v) (decoded by :meth:`value`)."""

    def __init__(self, feat_dim: int, units: int, layers: int, layer_norm: bool = True, use_symlog: bool = True):
        super().__init__(feat_dim, units, layers, layer_norm)
        self.use_symlog = use_symlog

    def value(self, feat: torch.Tensor) -> torch.Tensor:
        pred = self(feat)
        return symexp(pred) if self.use_symlog else pred

    def loss(self, feat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        pred = self(feat)
        return 0.5 * (pred - (symlog(target) if self.use_symlog else target)) ** 2


def mean_penalty(mean: torch.Tensor, bound: float) -> torch.Tensor:
    """``Σ_i max(|μ_i| − bound, 0)²`` over the action dimensions of pre-squash means ``[…, m]``.

    A mean deep in tanh's flat tail has no gradient, through the tanh or through the dynamics, so
    an actor that once pushed a screw hard keeps pushing it whatever it observes, and its samples
    (tanh of μ ± σ) stop exploring that screw. Measured on 6p2z: the default actor of 32k steps held
    five coupling screws at |μ| ≈ 5–6, turning them +1 every step from the first one on, into their
    end stops in every filter. The penalty is zero inside ``bound``.
    """
    return (mean.abs() - bound).clamp(min=0.0).square().sum(-1)


class Imagined(NamedTuple):
    """An imagined rollout: features ``[H+1, N, F]``; log-probs, entropies ``[H, N]``; actions and
    pre-squash means ``[H, N, m]``."""

    feats: torch.Tensor
    log_probs: torch.Tensor
    entropies: torch.Tensor
    actions: torch.Tensor
    means: torch.Tensor


class Returns(NamedTuple):
    """What the actor's loss read: the rollout, rewards r(s_{t+1}), slow-critic values v(s_{t+1}),
    λ-returns and the weights w_t, all ``[H, N]`` but the rollout."""

    rollout: Imagined
    reward: torch.Tensor
    value: torch.Tensor
    returns: torch.Tensor
    weights: torch.Tensor


def lambda_returns(reward: torch.Tensor, value: torch.Tensor, discount: torch.Tensor, lam: float) -> torch.Tensor:
    """λ-returns ``[H, N]`` from ``reward[t] = r(s_{t+1})``, ``value[t] = v(s_{t+1})``, ``discount[t] = γ_{t+1}``
    (all ``[H, N]``); the last value bootstraps."""
    horizon = reward.shape[0]
    out = [None] * horizon
    nxt = value[-1]
    for t in reversed(range(horizon)):
        nxt = reward[t] + discount[t] * ((1 - lam) * value[t] + lam * nxt)
        out[t] = nxt
    return torch.stack(out, 0)


class _FrozenParams:
    """Turn off ``requires_grad`` for some modules (gradients still flow through their activations)."""

    def __init__(self, *modules: nn.Module):
        self.params = [p for m in modules for p in m.parameters()]

    def __enter__(self):
        self.flags = [p.requires_grad for p in self.params]
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *exc):
        for p, f in zip(self.params, self.flags):
            p.requires_grad_(f)


class ActorCritic(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, cfg):
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(
            feat_dim,
            action_dim,
            cfg.actor_units,
            cfg.actor_layers,
            cfg.actor_init_std,
            cfg.actor_min_std,
            cfg.actor_max_std,
            cfg.layer_norm,
        )
        self.critic = Critic(feat_dim, cfg.actor_units, cfg.critic_layers, cfg.layer_norm, cfg.critic_symlog)
        self.slow_critic = copy.deepcopy(self.critic)
        for p in self.slow_critic.parameters():
            p.requires_grad_(False)
        self.actor_opt = fused_optimizer(torch.optim.Adam, self.actor.parameters(), lr=cfg.actor_lr, eps=cfg.ac_eps)
        self.critic_opt = fused_optimizer(torch.optim.Adam, self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.ac_eps)
        self.log_alpha: nn.Parameter | None = None
        self.alpha_opt: torch.optim.Optimizer | None = None
        if cfg.actor_target_entropy is not None:  # SAC's automatic entropy coefficient
            self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.actor_alpha_init)))
            self.alpha_opt = fused_optimizer(torch.optim.Adam, [self.log_alpha], lr=cfg.alpha_lr)
        #: "fused": the update's imagination as :func:`.accel.fused.imagine` (:func:`.accel.supports`)
        self.backend = backend_used(cfg)
        self.updates = 0

    def imagine(self, world_model, start: dict[str, torch.Tensor], horizon: int, noise=None) -> Imagined:
        """An imagined rollout of ``horizon`` steps from ``start`` (see :class:`Imagined`): the actor's
        tanh-Gaussian action, then the RSSM prior's step, ``horizon`` times; log-probabilities and
        entropies, elementwise in the stored ε and u, are one batched pass afterwards.

        The fused backend runs it as :func:`.accel.fused.imagine` where that covers the call (a frozen
        RSSM and detached starts: the update's); ``noise``: its draws made beforehand
        (:func:`.accel.fused.imagination_noise`, overlapped updates)."""
        rssm = world_model.rssm
        if self.backend == "fused":
            from cftool.agents.dreamer.accel import fused

            if fused.covers_imagination(rssm, start):
                feats, mean, std, u, action, eps = fused.imagine(self.actor, rssm, start, horizon, noise)
                log_probs, entropies = self.actor.log_prob_entropy(std, eps, u)
                return Imagined(feats, log_probs, entropies, action, mean)
        if noise is not None:
            raise ValueError("noise drawn beforehand needs the fused imagination (dynamics gradients, Gaussian latent)")
        dynamics = self.cfg.actor_grad == "dynamics"
        state = {"deter": start["deter"], "stoch": start["stoch"]}
        feats = [rssm.feat(state)]
        stds, epss, us, actions, means = [], [], [], [], []
        for _ in range(horizon):
            feat = feats[-1]
            mean, std = self.actor.dist(feat if dynamics else feat.detach())
            eps = torch.randn_like(std)
            u = mean + std * eps
            action = torch.tanh(u)
            if not dynamics:
                action = action.detach()
            state = rssm.img_step(state, action)
            feats.append(rssm.feat(state))
            for seq, x in ((stds, std), (epss, eps), (us, u), (actions, action), (means, mean)):
                seq.append(x)
        std, eps, u, action, mean = (torch.stack(x) for x in (stds, epss, us, actions, means))
        log_probs, entropies = self.actor.log_prob_entropy(std, eps, u)
        return Imagined(torch.stack(feats), log_probs, entropies, action, mean)

    @torch.no_grad()
    def plan(
        self,
        world_model,
        state: dict[str, torch.Tensor],
        candidates: int,
        noise: float,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The best of ``candidates`` actions ``[K, m]`` for K posterior states (``deter`` / ``stoch``
        ``[K, ...]``), chosen by one imagined step of the world model.

        Candidate 0 is the actor's mode tanh(μ); the others are tanh(μ + noise·σ·ε), ε ~ N(0, I) drawn
        from ``generator``. Each is scored as behaviour learning values it: the reward of the state it
        leads to, less the control cost, plus the discounted critic value there —
        r(s') − c·‖a‖² + γ(s')·v(s'), with γ(s') = 0 at a state read as tuned (``success_terminates``);
        s' is the prior's mode (no latent sampling). The actor lags the critic and the world model by
        many updates; this reads them directly where the actor's mode does not yet act on what they know.
        """
        rssm = world_model.rssm
        mean, std = self.actor.dist(rssm.feat(state))  # [K, m]
        k, m = mean.shape
        eps = torch.randn(candidates, k, m, generator=generator, dtype=mean.dtype)
        eps[0] = 0.0
        actions = torch.tanh(mean + noise * std * eps)  # [n, K, m]
        start = {
            key: state[key].unsqueeze(0).expand(candidates, *state[key].shape).flatten(0, 1)
            for key in ("deter", "stoch")
        }
        flat = actions.flatten(0, 1)
        feat = rssm.feat(rssm.img_step(start, flat, sample=False))
        reward, discount = self.step_values(world_model, feat, flat)
        score = (reward + discount * self.critic.value(feat)).reshape(candidates, k)
        return actions[score.argmax(0), torch.arange(k)]

    def step_values(self, world_model, feat: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(reward, discount) ``[...]`` of arriving in imagined states ``feat`` ``[..., feat]`` by actions
        ``[..., m]``: the world model's reward less the control cost c·‖a‖², and γ times the predicted
        continue probability (termination head), 0 at a state read as tuned (``success_terminates``)."""
        cfg = self.cfg
        reward, tuned = world_model.reward_and_tuned(feat)
        if cfg.actor_action_cost:  # a control cost c·‖a_t‖² on the step that earns r(s_{t+1})
            reward = reward - cfg.actor_action_cost * action.square().sum(-1)
        discount = torch.full_like(reward, cfg.discount)
        if world_model.termination is not None:
            discount = discount * torch.sigmoid(world_model.termination(feat))
        if cfg.success_terminates:  # as in the environment: the bonus once, then the episode ends
            discount = discount * (~tuned).to(discount.dtype)
        return reward, discount

    def actor_loss(self, world_model, start: dict[str, torch.Tensor], noise=None) -> tuple[torch.Tensor, Returns]:
        """The actor's loss on imagination from ``start`` (``noise``: see :meth:`imagine`), with the
        rollout and its returns; the world model and the critic take no gradient."""
        cfg = self.cfg
        with _FrozenParams(world_model, self.critic):
            rollout = self.imagine(world_model, start, cfg.horizon, noise)
            feats, log_probs, entropies, actions, means = rollout
            reward, discount = self.step_values(world_model, feats[1:], actions)  # [H, N]
            value = self.slow_critic.value(feats[1:])
            returns = lambda_returns(reward, value, discount, cfg.lambda_)  # [H, N]
            weights = torch.cat([torch.ones_like(discount[:1]), torch.cumprod(discount[:-1], 0)], 0).detach()
            if cfg.actor_grad == "dynamics":
                objective = returns
            else:
                baseline = self.critic.value(feats[:-1])
                objective = log_probs * (returns - baseline).detach()
            penalty = cfg.actor_mean_reg * mean_penalty(means, cfg.actor_mean_bound) if cfg.actor_mean_reg else 0.0
            if self.log_alpha is None:
                bonus = cfg.actor_entropy * entropies
            else:  # α·(−log π(a|s)), the squashed policy's entropy estimate, as in SAC
                bonus = self.log_alpha.detach().exp() * -log_probs
            loss = -(weights * (objective + bonus - penalty)).mean()
        return loss, Returns(rollout, reward, value, returns, weights)

    def update(self, world_model, start: dict[str, torch.Tensor], noise=None) -> dict[str, float]:
        """One actor step, one α step (automatic entropy) and one critic step on imagination from
        ``start`` (``noise``: see :meth:`imagine`); the slow critic follows every ``slow_target_every``."""
        cfg = self.cfg
        actor_loss, (rollout, reward, value, returns, weights) = self.actor_loss(world_model, start, noise)
        feats, log_probs, entropies, _, means = rollout
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_norm = clip_grad_norm(self.actor.parameters(), cfg.ac_clip)
        self.actor_opt.step()

        metrics = {}
        if self.log_alpha is not None:  # α rises while the entropy is below target, falls above it
            target = cfg.actor_target_entropy * means.shape[-1]  # per action dimension in the config
            alpha_loss = -(self.log_alpha * (log_probs.detach() + target)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            metrics["train/actor_alpha"] = float(self.log_alpha.detach().exp())
            metrics["train/actor_log_prob"] = float(log_probs.detach().mean())

        critic_loss = (weights * self.critic.loss(feats[:-1].detach(), returns.detach())).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        clip_grad_norm(self.critic.parameters(), cfg.ac_clip)
        self.critic_opt.step()

        self.updates += 1
        if self.updates % cfg.slow_target_every == 0:
            frac = cfg.slow_target_fraction
            with torch.no_grad():
                for s, p in zip(self.slow_critic.parameters(), self.critic.parameters()):
                    s.mul_(1 - frac).add_(frac * p)
        return metrics | {
            "train/actor_loss": float(actor_loss.detach()),
            "train/critic_loss": float(critic_loss.detach()),
            "train/actor_entropy": float(entropies.detach().mean()),
            "train/actor_grad_norm": float(actor_norm),
            "train/actor_mean_abs": float(means.detach().abs().mean()),
            "train/actor_saturated": float((means.detach().abs() > 3.0).float().mean()),
            "train/imag_return": float(returns.detach()[0].mean()),
            "train/imag_reward": float(reward.detach().mean()),
            "train/value_mean": float(value.detach().mean()),
        }
