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

:meth:`RSSM.observe` (the world model's training loop over ``L`` steps) computes what ``L`` calls
of :meth:`obs_step` compute, with less work inside the recurrence: the parts of the first layers of
``img_in`` and ``obs_out`` that read the action and the embedding are one matmul over all steps
before the loop (``W·[z; a] = W_z·z + W_a·a``), the prior's statistics (which feed only the KL, not
the recurrence) one pass of ``img_out`` after it, and the ``is_first`` reset multiplies only at the
steps that have one. The random draws keep the step-by-step order (the prior's noise, then the
posterior's, at every step), so a seed gives the same samples. Gaussian latents run the loop as
:func:`.fused.observe` (a hand-written backward); discrete ones through autograd.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer.networks import mlp

State = dict[str, torch.Tensor]


def _tail(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``seq`` without its first module (the LayerNorm → SiLU after a split first Linear)."""
    for module in list(seq)[1:]:
        x = module(x)
    return x


class RSSM(nn.Module):
    #: Run the observe and imagination loops of Gaussian latents as :mod:`.fused`'s autograd Functions
    #: (False: autograd through every step; the same results, slower).
    fused_loops: bool = True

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
    ):
        super().__init__()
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

    def initial(self, batch: int, device=None) -> State:
        return {
            "deter": torch.zeros(batch, self.deter_dim, device=device),
            "stoch": torch.zeros(batch, self.stoch_dim, device=device),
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
        """Posterior and prior states over a sequence: inputs ``[B, L, ...]``, outputs dicts of ``[B, L, ...]``
        (what ``L`` calls of :meth:`obs_step` give; the module docstring says what is batched)."""
        if self.fused_loops and not self.discrete:
            from cftool.agents.dreamer.fused import observe

            return observe(self, embed, action, is_first, state)
        b, length = embed.shape[:2]
        state = state or self.initial(b, embed.device)
        first = is_first.bool()
        resets = first.any(0).tolist()  # steps with a reset somewhere in the batch
        keep = (~first).to(embed.dtype).unsqueeze(-1)  # [B, L, 1]
        if any(resets):
            action = action * keep
        # first layers split by input, W·[z; a] = W_z·z + W_a·a and W·[h; e] = W_h·h + W_e·e (a, e: all steps)
        lin_in, lin_obs = self.img_in[0], self.obs_out[0]
        w_in_z, w_in_a = lin_in.weight.split([self.stoch_dim, lin_in.in_features - self.stoch_dim], 1)
        w_obs_h, w_obs_e = lin_obs.weight.split([self.deter_dim, lin_obs.in_features - self.deter_dim], 1)
        act_part = F.linear(action, w_in_a, lin_in.bias)  # [B, L, hidden]
        embed_part = F.linear(embed, w_obs_e, lin_obs.bias)
        w_in_z_t, w_obs_h_t = w_in_z.t(), w_obs_h.t()
        deter, stoch = state["deter"], state["stoch"]
        deters, stochs, post_stats, prior_noise = [], [], [], []
        for t in range(length):
            if resets[t]:
                k = keep[:, t]
                deter, stoch = deter * k, stoch * k
            x = _tail(self.img_in, torch.addmm(act_part[:, t], stoch, w_in_z_t))
            deter = self.gru(x, deter)
            prior_noise.append(self._noise((b,), deter))  # drawn where img_step drew the prior's sample
            stats = self._stats(_tail(self.obs_out, torch.addmm(embed_part[:, t], deter, w_obs_h_t)))
            stoch = self._sample(stats)
            deters.append(deter)
            stochs.append(stoch)
            post_stats.append(stats)
        deter_all = torch.stack(deters, 1)
        post = {"deter": deter_all, "stoch": torch.stack(stochs, 1)}
        post.update({k: torch.stack([s[k] for s in post_stats], 1) for k in post_stats[0]})
        prior_stats = self._stats(self.img_out(deter_all))
        prior_stoch = self._sample(prior_stats, noise=torch.stack(prior_noise, 1))
        prior = {"deter": deter_all, "stoch": prior_stoch, **prior_stats}
        return post, prior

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
