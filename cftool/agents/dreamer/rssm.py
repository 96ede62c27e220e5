"""The recurrent state-space model (DreamerV2): deterministic GRU state h, stochastic latent z.

* ``img_step``  prior:     h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}]),  z_t ~ p(z_t | h_t)
* ``obs_step``  posterior: the same h_t, then z_t ~ q(z_t | h_t, e_t) with e_t the observation's
  embedding
* latents: ``discrete > 0`` gives ``stoch`` categorical variables of ``discrete`` classes
  (straight-through one-hot samples, ``unimix`` uniform mixing); ``discrete = 0`` gives a diagonal
  Gaussian of size ``stoch``.
* :meth:`RSSM.kl_loss`: KL balancing (``balance`` of the gradient trains the prior, the rest the
  posterior) with free nats on the batch mean of each term.

States are dicts ``{"deter": [..., deter], "stoch": [..., stoch·classes]}`` (plus the distribution
parameters ``"logits"`` or ``"mean"``/``"std"`` from the step that made them).

:meth:`RSSM.observe` is :meth:`obs_step` over a sequence; with ``backend = "fused"`` it runs as
:func:`.accel.fused.observe` (the same maths and random draws, a hand-written backward).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer.networks import mlp

State = dict[str, torch.Tensor]


class RSSM(nn.Module):
    """``backend``: "reference" (autograd) or "fused" (:meth:`observe` as :func:`.accel.fused.observe`;
    Gaussian latents only, the caller checks :func:`.accel.supports`)."""

    def __init__(
        self,
        embed_dim: int,
        action_dim: int,
        deter: int = 200,
        hidden: int = 200,
        stoch: int = 32,
        discrete: int = 32,
        unimix: float = 0.01,
        min_std: float = 0.1,
        layer_norm: bool = True,
        backend: str = "reference",
    ):
        super().__init__()
        if backend == "fused" and discrete:
            raise ValueError("the fused backend covers Gaussian latents (discrete = 0) only")
        self.backend = backend
        self.deter_dim, self.stoch, self.discrete = deter, stoch, discrete
        self.unimix, self.min_std = unimix, min_std
        self.stoch_dim = stoch * discrete if discrete else stoch
        stat_dim = stoch * discrete if discrete else 2 * stoch
        self.img_in = mlp(self.stoch_dim + action_dim, hidden, 1, None, layer_norm)
        self.gru = nn.GRUCell(hidden, deter)
        self.img_out = mlp(deter, hidden, 1, stat_dim, layer_norm)
        self.obs_out = mlp(deter + embed_dim, hidden, 1, stat_dim, layer_norm)

    @property
    def feat_dim(self) -> int:
        return self.deter_dim + self.stoch_dim

    def initial(self, batch: int, device=None, dtype=None) -> State:
        return {
            "deter": torch.zeros(batch, self.deter_dim, device=device, dtype=dtype),
            "stoch": torch.zeros(batch, self.stoch_dim, device=device, dtype=dtype),
        }

    @staticmethod
    def feat(state: State) -> torch.Tensor:
        return torch.cat([state["deter"], state["stoch"]], -1)

    # --- distributions ---------------------------------------------------------------------------
    def _stats(self, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.discrete:
            logits = raw.reshape(*raw.shape[:-1], self.stoch, self.discrete)
            if self.unimix > 0:
                probs = (1 - self.unimix) * logits.softmax(-1) + self.unimix / self.discrete
                logits = probs.log()
            return {"logits": logits}
        mean, std = raw.chunk(2, -1)
        return {"mean": mean, "std": F.softplus(std) + self.min_std}

    def _noise(self, batch_shape: torch.Size | tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """The random numbers one sample of ``batch_shape`` states draws: uniforms ``[..., stoch, 1]``
        (discrete) or standard normals ``[..., stoch]``."""
        if self.discrete:
            return torch.rand((*batch_shape, self.stoch, 1), dtype=like.dtype, device=like.device)
        return torch.randn((*batch_shape, self.stoch), dtype=like.dtype, device=like.device)

    def _sample(self, stats: dict[str, torch.Tensor], sample: bool = True, noise: torch.Tensor | None = None):
        """A latent from ``stats``: drawn with ``noise`` (from :meth:`_noise`; drawn here if None) or
        the mode when ``sample`` is false."""
        if self.discrete:
            logits = stats["logits"]
            probs = logits.softmax(-1)
            if sample:  # inverse-CDF sampling (cheaper than torch.distributions.Categorical on CPU)
                u = self._noise(probs.shape[:-2], probs) if noise is None else noise
                idx = (probs.detach().cumsum(-1) < u).sum(-1).clamp(max=self.discrete - 1)
            else:
                idx = probs.argmax(-1)
            onehot = F.one_hot(idx, self.discrete).to(probs.dtype)
            onehot = onehot + probs - probs.detach()  # straight-through gradients
            return onehot.reshape(*onehot.shape[:-2], self.stoch_dim)
        if sample:
            eps = self._noise(stats["std"].shape[:-1], stats["std"]) if noise is None else noise
            return stats["mean"] + stats["std"] * eps
        return stats["mean"]

    # --- steps -----------------------------------------------------------------------------------
    def img_step(self, prev: State, action: torch.Tensor, sample: bool = True) -> State:
        x = self.img_in(torch.cat([prev["stoch"], action], -1))
        deter = self.gru(x, prev["deter"])
        stats = self._stats(self.img_out(deter))
        return {"deter": deter, "stoch": self._sample(stats, sample), **stats}

    def obs_step(
        self,
        prev: State,
        action: torch.Tensor,
        embed: torch.Tensor,
        is_first: torch.Tensor | None = None,
        sample: bool = True,
    ) -> tuple[State, State]:
        """(posterior, prior) at one step; ``is_first`` [B] resets state and action to zeros first."""
        if is_first is not None:
            keep = (~is_first).to(action.dtype).unsqueeze(-1)
            prev = {"deter": prev["deter"] * keep, "stoch": prev["stoch"] * keep}
            action = action * keep
        prior = self.img_step(prev, action, sample)
        stats = self._stats(self.obs_out(torch.cat([prior["deter"], embed], -1)))
        post = {"deter": prior["deter"], "stoch": self._sample(stats, sample), **stats}
        return post, prior

    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor, state: State | None = None):
        """Posterior and prior states over a sequence: inputs ``[B, L, ...]`` (``action[:, t]`` is the
        action before ``embed[:, t]``), outputs dicts of ``[B, L, ...]``, one :meth:`obs_step` a step."""
        if self.backend == "fused":
            from cftool.agents.dreamer.accel.fused import observe

            return observe(self, embed, action, is_first, state)
        state = state or self.initial(embed.shape[0], embed.device, embed.dtype)
        first, posts, priors = is_first.bool(), [], []
        for t in range(embed.shape[1]):
            state, prior = self.obs_step(state, action[:, t], embed[:, t], first[:, t])
            posts.append(state)
            priors.append(prior)
        return tuple({k: torch.stack([s[k] for s in seq], 1) for k in seq[0]} for seq in (posts, priors))

    # --- KL --------------------------------------------------------------------------------------
    def kl(self, post: dict[str, torch.Tensor], prior: dict[str, torch.Tensor]) -> torch.Tensor:
        """KL(post ‖ prior) per state (summed over the latent variables)."""
        if self.discrete:
            lp, lq = post["logits"].log_softmax(-1), prior["logits"].log_softmax(-1)
            return (lp.exp() * (lp - lq)).sum((-1, -2))
        m1, s1, m2, s2 = post["mean"], post["std"], prior["mean"], prior["std"]
        return (torch.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)

    def kl_loss(self, post, prior, balance: float = 0.8, free: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(balanced loss with free nats, the KL value itself, mean over the batch)."""
        keys = ("logits",) if self.discrete else ("mean", "std")
        post_s = {k: post[k] for k in keys}
        prior_s = {k: prior[k] for k in keys}
        post_sg, prior_sg = ({k: v.detach() for k, v in d.items()} for d in (post_s, prior_s))
        value = self.kl(post_s, prior_s)
        lhs = self.kl(post_sg, prior_s).mean()  # trains the prior
        rhs = self.kl(post_s, prior_sg).mean()  # trains the posterior
        free_t = torch.tensor(free, dtype=lhs.dtype, device=lhs.device)
        loss = balance * torch.maximum(lhs, free_t) + (1 - balance) * torch.maximum(rhs, free_t)
        return loss, value.mean()
