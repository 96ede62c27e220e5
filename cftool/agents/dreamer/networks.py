"""Fully connected networks of the world model: encoder, Gaussian decoder, reward/termination heads.

The decoder's σ (:class:`Decoder`): ``decoder_std = "learned"`` makes the last layer output a mean
and a per-dimension raw σ, bounded in log space,
``log σ = log σ_min + (log σ_max − log σ_min) · sigmoid(raw)``; a fixed float gives σ ≡ that value
(1.0 is the original Dreamer). The NLL is the Gaussian negative log-likelihood summed over the
observation dimensions, ``Σ_d [ (x_d − μ_d)² / (2σ_d²) + log σ_d + ½ log 2π ]``.

Pitfall, measured on 3000 random-policy 6p2z observations (plain autoencoder, 3 × 256, Adam 3e-4,
300 updates of 512): trained on the plain NLL, the learned σ fits each dimension's variance and
the mean never leaves the data mean (MSE 0.081 = the data variance), which is what the DESIGN
prototype saw; σ = 1 (MSE) reaches MSE 0.013. Weighting each dimension's NLL by
``stop_grad(σ^{2β})`` (β-NLL) with β = 0.5 reaches 0.039 (0.032 when the σ head reads detached
features, ``std_detach``; 0.027 at lr 1e-3) while σ keeps shrinking (mean 0.11 after 300 updates).
"""

from __future__ import annotations

import math

import torch
from torch import nn

LOG_2PI = math.log(2 * math.pi)


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


#: ``model.compute_dtype`` names → torch dtypes (None: the parameters' float32 throughout).
COMPUTE_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}


class HiddenLinear(nn.Linear):
    """An :func:`mlp` hidden layer: ``nn.Linear`` (same parameters, same state-dict names) whose product
    runs in :attr:`compute_dtype` when one is set (:func:`set_compute_dtype`), as DreamerV3 computes in
    bfloat16: input, weight and bias rounded to it, the result returned in the input's dtype, so the
    LayerNorm after it, every head's output layer, the losses and the parameters stay float32. On a CPU
    with AVX-512 BF16 a bfloat16 product of these sizes is about 4× a float32 one."""

    compute_dtype: torch.dtype | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = self.compute_dtype
        if dtype is None:
            return super().forward(x)
        bias = None if self.bias is None else self.bias.to(dtype)
        return nn.functional.linear(x.to(dtype), self.weight.to(dtype), bias).to(x.dtype)


def set_compute_dtype(module: nn.Module, name: str) -> None:
    """Every :class:`HiddenLinear` in ``module`` computes in ``name`` (a :data:`COMPUTE_DTYPES` key)."""
    dtype = COMPUTE_DTYPES[name]
    for sub in module.modules():
        if isinstance(sub, HiddenLinear):
            sub.compute_dtype = dtype


def mlp(inp: int, units: int, layers: int, out: int | None = None, layer_norm: bool = True) -> nn.Sequential:
    """``layers`` × (Linear → LayerNorm → SiLU), then an optional linear output layer. The hidden
    Linears are :class:`HiddenLinear` (float32 unless :func:`set_compute_dtype` says otherwise); the
    output layer is always float32."""
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods.append(HiddenLinear(d, units, bias=not layer_norm))
        if layer_norm:
            mods.append(nn.LayerNorm(units))
        mods.append(nn.SiLU())
        d = units
    if out is not None:
        mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class Encoder(nn.Module):
    """Observation ``[..., obs_dim]`` → embedding ``[..., units]``."""

    def __init__(self, obs_dim: int, units: int, layers: int, layer_norm: bool = True, use_symlog: bool = False):
        super().__init__()
        self.net = mlp(obs_dim, units, layers, None, layer_norm)
        self.out_dim = units
        self.use_symlog = use_symlog

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.use_symlog:
            obs = symlog(obs)
        return self.net(obs)


def gaussian_nll(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of ``x`` under ``N(mean, std²)``, summed over the last axis."""
    return (0.5 * ((x - mean) / std) ** 2 + torch.log(std) + 0.5 * LOG_2PI).sum(-1)


class Decoder(nn.Module):
    """Latent features → Gaussian over the observation (mean, σ); see the module docstring."""

    def __init__(
        self,
        feat_dim: int,
        obs_dim: int,
        units: int,
        layers: int,
        std: str | float = "learned",
        min_std: float = 1e-3,
        max_std: float = 1.0,
        init_std: float = 0.3,
        layer_norm: bool = True,
        beta: float = 0.0,
        std_detach: bool = False,
    ):
        super().__init__()
        self.learned = std == "learned"
        self.beta = float(beta) if self.learned else 0.0
        self.std_detach = std_detach
        self.obs_dim = obs_dim
        self.trunk = mlp(feat_dim, units, layers, None, layer_norm)
        self.mean = nn.Linear(units, obs_dim)
        if self.learned:
            self.log_min, self.log_max = math.log(min_std), math.log(max_std)
            self.std_head = nn.Linear(units, obs_dim)
            frac = (math.log(init_std) - self.log_min) / (self.log_max - self.log_min)
            nn.init.zeros_(self.std_head.weight)  # start at init_std everywhere; the weights learn from there
            nn.init.constant_(self.std_head.bias, math.log(frac / (1 - frac)))
        else:
            self.fixed_std = float(std)

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std, _ = self.dist(feat)
        return mean, std

    def mean_of(self, feat: torch.Tensor) -> torch.Tensor:
        """The mean observation ``[..., obs_dim]`` alone (no σ head)."""
        return self.mean(self.trunk(feat))

    def dist(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | float]:
        """(mean, σ, log σ): log σ as computed (learned) or a float (fixed), so the NLL needs no log."""
        h = self.trunk(feat)
        mean = self.mean(h)
        if self.learned:
            hs = h.detach() if self.std_detach else h
            log_std = self.log_min + (self.log_max - self.log_min) * torch.sigmoid(self.std_head(hs))
            return mean, log_std.exp(), log_std
        return mean, torch.full_like(mean, self.fixed_std), math.log(self.fixed_std)

    def nll(self, feat: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(NLL ``[...]`` summed over dims, mean, σ)."""
        mean, std = self(feat)
        return gaussian_nll(obs, mean, std), mean, std

    def loss(
        self, feat: torch.Tensor, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(training loss ``[...]``, NLL ``[...]``, mean, σ). The loss is the NLL itself for
        ``beta = 0``; else β-NLL (Seitzer et al., ICLR 2022): each dimension's NLL weighted by
        ``stop_grad(σ_d^{2β})``, so the mean's gradient is ``(μ−x)/σ^{2−2β}`` instead of ``(μ−x)/σ²``."""
        if self.learned:  # the same, in fewer passes over the [..., obs_dim] tensors (a hand-written backward)
            h = self.trunk(feat)
            mean = self.mean(h)
            raw = self.std_head(h.detach() if self.std_detach else h)
            loss, nll, std = _BetaNLL.apply(mean, raw, obs, self.log_min, self.log_max, self.beta)
            return loss, nll, mean, std
        mean, std, log_std = self.dist(feat)
        z = (obs - mean) / std
        offset = log_std + 0.5 * LOG_2PI  # ½ z² + log σ + ½ log 2π, with log σ a tensor (learned) or a float
        per_dim = torch.addcmul(offset, z, z, value=0.5) if torch.is_tensor(offset) else 0.5 * z.square() + offset
        nll = per_dim.sum(-1)
        if self.beta > 0:
            weight = std.detach() if self.beta == 0.5 else std.detach() ** (2 * self.beta)
            return (weight * per_dim).sum(-1), nll, mean, std
        return nll, nll, mean, std


class _BetaNLL(torch.autograd.Function):
    """The learned-σ decoder's loss from its two heads' outputs: ``(Σ_d stop_grad(σ^{2β}) · nll_d, Σ_d nll_d, σ)``
    with ``log σ = log σ_min + (log σ_max − log σ_min) · sigmoid(raw)`` and
    ``nll_d = ½ z² + log σ + ½ log 2π``, ``z = (x − μ)/σ`` — :meth:`Decoder.loss`'s maths, with the
    derivatives written out: per element ``w = g_loss · σ^{2β} + g_nll``, ``∂μ = −w z/σ``,
    ``∂ log σ = w (1 − z²)``, then through the sigmoid. (σ is returned for the metrics; no gradient.)"""

    @staticmethod
    def forward(ctx, mean, raw, obs, log_min: float, log_max: float, beta: float):
        scale = log_max - log_min
        s = torch.sigmoid(raw)
        log_std = s.mul(scale).add_(log_min)
        inv_std = log_std.neg().exp_()
        z = (obs - mean).mul_(inv_std)
        per_dim = torch.addcmul(log_std.add(0.5 * LOG_2PI), z, z, value=0.5)
        nll = per_dim.sum(-1)
        std = inv_std.reciprocal()
        weight = None if beta == 0 else std if beta == 0.5 else log_std.mul(2 * beta).exp_()
        loss = nll if weight is None else torch.linalg.vecdot(weight, per_dim)
        ctx.save_for_backward(s, inv_std, z, weight)
        ctx.scale = scale
        ctx.mark_non_differentiable(std)
        return loss, nll, std

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_loss, g_nll, _g_std):
        s, inv_std, z, weight = ctx.saved_tensors
        g_nll = g_nll.unsqueeze(-1)
        if weight is None:
            w = (g_loss.unsqueeze(-1) + g_nll).expand_as(z)
        else:
            w = torch.addcmul(g_nll, weight, g_loss.unsqueeze(-1))
        wz = w * z
        g_mean = wz.mul(inv_std).neg_()
        g_log_std = torch.addcmul(w, wz, z, value=-1.0)
        g_raw = torch.ops.aten.sigmoid_backward(g_log_std.mul_(ctx.scale), s)
        return g_mean, g_raw, None, None, None, None


class ScalarHead(nn.Module):
    """Features → one number (reward, value or a termination logit)."""

    def __init__(self, feat_dim: int, units: int, layers: int, layer_norm: bool = True, zero_init: bool = True):
        super().__init__()
        self.net = mlp(feat_dim, units, layers, 1, layer_norm)
        if zero_init:  # DreamerV3: start predicting 0 (no large early value/reward guesses)
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat).squeeze(-1)


class RewardHead(ScalarHead):
    """Reward predictor; with ``use_symlog`` it regresses ``symlog(r)`` (MSE) and decodes by symexp.

    With ``log_scale`` k > 0 it regresses ``symlog(k·r)`` and *returns* that (the reward in log domain,
    which behaviour learning then maximises): a near-tuned filter's violations of 0.01–0.1 dB become
    distinct values (k = 100: −0.5, −2.4) instead of differences far below the head's error, and the
    success bonus stays the largest reward (symlog(100·100) = 9.2). ``decode`` maps back to r."""

    def __init__(
        self,
        feat_dim: int,
        units: int,
        layers: int,
        layer_norm: bool = True,
        use_symlog: bool = True,
        log_scale: float = 0.0,
    ):
        super().__init__(feat_dim, units, layers, layer_norm)
        self.use_symlog = use_symlog
        self.log_scale = float(log_scale)

    def target(self, reward: torch.Tensor) -> torch.Tensor:
        """What the head regresses (and, with ``log_scale``, what it returns)."""
        if self.log_scale > 0:
            return symlog(self.log_scale * reward)
        return symlog(reward) if self.use_symlog else reward

    def decode(self, pred: torch.Tensor) -> torch.Tensor:
        """The reward r of a raw head output."""
        if self.log_scale > 0:
            return symexp(pred) / self.log_scale
        return symexp(pred) if self.use_symlog else pred

    def loss(self, feat: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        return self.loss_and_prediction(feat, reward)[0]

    def loss_and_prediction(self, feat: torch.Tensor, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(½ (r̂ − target)² ``[...]``, the predicted reward r ``[...]``, detached) from one forward pass."""
        pred = super().forward(feat)
        return 0.5 * (pred - self.target(reward)) ** 2, self.decode(pred.detach())

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """The reward behaviour learning maximises: r, or symlog(k·r) with ``log_scale`` k."""
        pred = super().forward(feat)
        return pred if self.log_scale > 0 else self.decode(pred)


def fused_optimizer(cls: type[torch.optim.Optimizer], params, **kwargs) -> torch.optim.Optimizer:
    """``cls(params, fused=True, **kwargs)``: Adam/AdamW's single-kernel step over all parameters
    (torch ≥ 2.4 on CPU) instead of a Python loop of small ops per tensor — the same update rule."""
    return cls(params, fused=True, **kwargs)


def clip_grad_norm(params, max_norm: float) -> torch.Tensor:
    """:func:`torch.nn.utils.clip_grad_norm_` with the foreach kernels (one norm and one scale over all
    gradients); returns the total norm before clipping."""
    return nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
