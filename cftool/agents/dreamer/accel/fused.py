"""The two recurrences of a Dreamer update as autograd Functions with hand-written backward passes.

Autograd through the posterior loop (:func:`observe`, ``L`` steps of ``B`` sequences) and the
imagination (:func:`imagine`, ``H`` steps from ``N`` starts) records every small operation of every
step and forms each weight's gradient one step at a time. Here each loop is one
:class:`torch.autograd.Function`: the forward records nothing and keeps what the backward needs; the
backward walks the steps in reverse with the derivative kernels autograd itself calls
(``native_layer_norm_backward``, ``silu_backward``, ``softplus_backward``, ``tanh_backward``,
``sigmoid_backward``) and forms each weight gradient once over all steps (``∂W = Gᵀ X``). The parts
of the first layers that read the action or the embedding are one product over all steps before
the loop (``W·[z; a] = W_z·z + W_a·a``), the prior's statistics one pass after it, and with two or
more torch threads the imagination's independent rows run as two blocks on two threads.

The maths and the random draws (same generator calls, same order) are the reference modules'
(:class:`~..rssm.RSSM`, the actor of :mod:`..behavior`) but for one rounding: with ``compute_dtype``
bfloat16 the GRU's products run in bfloat16 here, in float32 in the reference's ``nn.GRUCell``.
``tests/test_dreamer_update.py`` compares the two backends. Covered: Gaussian latents, dynamics
gradients, a frozen RSSM in the imagination (:func:`cftool.agents.dreamer.accel.supports`).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

aten = torch.ops.aten
Tensor = torch.Tensor


# --- layers --------------------------------------------------------------------------------------
class Layer(NamedTuple):
    """One ``mlp`` hidden layer's parameters: Linear weight ``[out, in]`` and bias (None with
    LayerNorm), LayerNorm weight and bias (None without) and ε."""

    weight: Tensor
    bias: Tensor | None
    ln_weight: Tensor | None
    ln_bias: Tensor | None
    eps: float


def mlp_layers(seq: nn.Sequential) -> tuple[list[Layer], nn.Linear | None]:
    """The hidden layers of a :func:`~cftool.agents.dreamer.networks.mlp` and its output Linear (or None)."""
    mods = list(seq)
    layers, i = [], 0
    while i + 1 < len(mods) and isinstance(mods[i], nn.Linear) and not isinstance(mods[i + 1], nn.Linear):
        lin = mods[i]
        ln = mods[i + 1] if isinstance(mods[i + 1], nn.LayerNorm) else None
        act = mods[i + 2] if ln is not None else mods[i + 1]
        if not isinstance(act, nn.SiLU):
            raise TypeError(f"unexpected layer {act!r} in {seq!r}")
        layers.append(
            Layer(
                lin.weight,
                lin.bias,
                None if ln is None else ln.weight,
                None if ln is None else ln.bias,
                1e-5 if ln is None else ln.eps,
            )
        )
        i += 3 if ln is not None else 2
    out = mods[i] if i < len(mods) else None
    if out is not None and (not isinstance(out, nn.Linear) or i + 1 != len(mods)):
        raise TypeError(f"unexpected structure {seq!r}")
    return layers, out


class _Saved(NamedTuple):
    pre: Tensor  # the Linear's output (LayerNorm input)
    mean: Tensor | None
    rstd: Tensor | None
    act_in: Tensor  # SiLU's input


def hidden_forward(layer: Layer, pre: Tensor) -> tuple[Tensor, _Saved]:
    """LayerNorm → SiLU on a Linear's output ``pre`` ``[N, out]`` (the product is the caller's, so it
    can fold in a precomputed part); returns the activation and what the backward needs."""
    if layer.ln_weight is not None:
        y, mean, rstd = aten.native_layer_norm(pre, [pre.shape[-1]], layer.ln_weight, layer.ln_bias, layer.eps)
    else:
        y, mean, rstd = pre, None, None
    return F.silu(y), _Saved(pre, mean, rstd, y)


def hidden_backward(layer: Layer, saved: _Saved, grad: Tensor, ln_grads: list | None) -> Tensor:
    """∂/∂pre from ∂/∂activation; appends (∂γ, ∂β) of the LayerNorm to ``ln_grads`` when given."""
    g = aten.silu_backward(grad, saved.act_in)
    if layer.ln_weight is None:
        return g
    need = ln_grads is not None
    g, g_w, g_b = aten.native_layer_norm_backward(
        g, saved.pre, [g.shape[-1]], saved.mean, saved.rstd, layer.ln_weight, layer.ln_bias, [True, need, need]
    )
    if need:
        ln_grads.append((g_w, g_b))
    return g


def _addmm(bias: Tensor | None, x: Tensor, w: Tensor) -> Tensor:
    """``bias + x @ w``. A ``w`` in a lower precision than ``x`` (a hidden layer's copy under
    ``model.compute_dtype``, :func:`_low_precision`) takes the product in its dtype; the result and
    the sum are in ``x``'s."""
    if w.dtype == x.dtype:
        return torch.mm(x, w) if bias is None else torch.addmm(bias, x, w)
    out = torch.mm(x.to(w.dtype), w).to(x.dtype)
    return out if bias is None else out.add_(bias)


def _linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return _addmm(bias, x, weight.t())


def _linear_grads(
    grads: Tensor, inputs: Tensor, bias: bool, dtype: torch.dtype | None = None
) -> tuple[Tensor, Tensor | None]:
    """(∂W, ∂b) of a Linear applied at every step: ``grads [..., out]``, ``inputs [..., in]`` over the same
    rows; ``dtype``: the dtype of the layer's product (∂W's product in it, returned in the grads' dtype)."""
    g2 = grads.reshape(-1, grads.shape[-1])
    x2 = inputs.reshape(-1, inputs.shape[-1])
    if dtype is None or dtype == g2.dtype:
        return g2.t().mm(x2), g2.sum(0) if bias else None
    return g2.t().to(dtype).mm(x2.to(dtype)).to(g2.dtype), g2.sum(0) if bias else None


def _low_precision(layer: Layer, dtype: torch.dtype | None) -> Layer:
    """``layer`` with its weight in ``dtype`` (its product computed so); None: as it is."""
    return layer if dtype is None else layer._replace(weight=layer.weight.to(dtype))


def _low_precision_gru(gru: GRUParams, dtype: torch.dtype | None) -> GRUParams:
    return gru if dtype is None else gru._replace(w_ih=gru.w_ih.to(dtype), w_hh=gru.w_hh.to(dtype))


def _ln_sums(ln_grads: list) -> tuple[Tensor, Tensor]:
    return torch.stack([g for g, _ in ln_grads]).sum(0), torch.stack([b for _, b in ln_grads]).sum(0)


class _GRUSaved(NamedTuple):
    h: Tensor
    r: Tensor
    z: Tensor
    n: Tensor
    hn: Tensor  # W_hn h + b_hn


def gru_forward(x: Tensor, h: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor):
    """:class:`torch.nn.GRUCell`'s step (its CPU formulation, operation for operation): (h', saved)."""
    d = h.shape[-1]
    gi = _addmm(b_ih, x, w_ih.t())
    gh = _addmm(b_hh, h, w_hh.t())
    rz = torch.sigmoid(gh[:, : 2 * d] + gi[:, : 2 * d])
    r, z = rz[:, :d], rz[:, d:]
    hn = gh[:, 2 * d :]
    n = torch.tanh(torch.addcmul(gi[:, 2 * d :], hn, r))
    return torch.addcmul(n, h - n, z), _GRUSaved(h, r, z, n, hn)


def gru_backward(s: _GRUSaved, g: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(∂ gates_i ``[N, 3d]``, ∂ gates_h ``[N, 3d]``, ∂h through the elementwise part) from ∂h'."""
    g_n = g - g * s.z  # ∂h'/∂n = 1 − z
    g_z = g * (s.h - s.n)
    g_h = g * s.z
    g_npre = aten.tanh_backward(g_n, s.n)
    g_rpre = aten.sigmoid_backward(g_npre * s.hn, s.r)
    g_zpre = aten.sigmoid_backward(g_z, s.z)
    g_i = torch.cat([g_rpre, g_zpre, g_npre], 1)
    g_hh = torch.cat([g_rpre, g_zpre, g_npre * s.r], 1)
    return g_i, g_hh, g_h


class GRUParams(NamedTuple):
    w_ih: Tensor
    w_hh: Tensor
    b_ih: Tensor
    b_hh: Tensor


def _needs(ctx, first: int, count: int) -> bool:
    return any(ctx.needs_input_grad[first : first + count])


# --- the posterior loop -----------------------------------------------------------------------------
class _Observe(torch.autograd.Function):
    """Inputs: ``act_part``, ``emb_part`` ``[B, L, hidden]`` (the action's and embedding's parts of the
    first layers of ``img_in`` and ``obs_out``, biases included), initial ``deter``, ``stoch``, the
    keep mask ``[B, L, 1]``, then the parameters (see :func:`observe`). Outputs ``[B, L, ·]``: deter,
    stoch, posterior mean and σ, and the prior's noise (drawn in order, not differentiable)."""

    @staticmethod
    def forward(ctx, spec, act_part, emb_part, deter, stoch, keep, *params):
        w_in_z, ln_in_w, ln_in_b, w_ih, w_hh, b_ih, b_hh, w_obs_h, ln_obs_w, ln_obs_b, w_out, b_out = params
        resets, eps_in, eps_obs, min_std, dtype = spec
        lay_in = _low_precision(Layer(w_in_z, None, ln_in_w, ln_in_b, eps_in), dtype)
        lay_obs = _low_precision(Layer(w_obs_h, None, ln_obs_w, ln_obs_b, eps_obs), dtype)
        gru = _low_precision_gru(GRUParams(w_ih, w_hh, b_ih, b_hh), dtype)
        w_in_z, w_obs_h = lay_in.weight, lay_obs.weight
        b, length = act_part.shape[:2]
        s_dim = w_out.shape[0] // 2
        w_in_t, w_obs_t, w_out_t = w_in_z.t(), w_obs_h.t(), w_out.t()
        steps, deters, stochs, means, stds, noise, stoch_in, deter_in, xs, ys = ([] for _ in range(10))
        for t in range(length):
            if resets[t]:
                k = keep[:, t]
                deter, stoch = deter * k, stoch * k
            stoch_in.append(stoch)
            deter_in.append(deter)
            x, sv_in = hidden_forward(lay_in, _addmm(act_part[:, t], stoch, w_in_t))
            deter, sv_gru = gru_forward(x, deter, *gru)
            noise.append(torch.randn(b, s_dim, dtype=deter.dtype, device=deter.device))  # the prior's sample's draw
            y, sv_obs = hidden_forward(lay_obs, _addmm(emb_part[:, t], deter, w_obs_t))
            raw = torch.addmm(b_out, y, w_out_t)
            mean, std_raw = raw[:, :s_dim], raw[:, s_dim:]
            std = F.softplus(std_raw) + min_std
            eps = torch.randn(b, s_dim, dtype=deter.dtype, device=deter.device)
            stoch = torch.addcmul(mean, std, eps)
            xs.append(x)
            ys.append(y)
            deters.append(deter)
            stochs.append(stoch)
            means.append(mean)
            stds.append(std)
            steps.append((sv_in, sv_gru, sv_obs, std_raw, eps))
        out = [torch.stack(v, 1) for v in (deters, stochs, means, stds, noise)]
        ctx.mark_non_differentiable(out[-1])
        ctx.spec, ctx.steps = spec, steps
        ctx.layers = (lay_in, lay_obs, gru)
        ctx.stacked = [torch.stack(v, 1) for v in (stoch_in, deter_in, xs, ys)] + [out[0]]
        ctx.save_for_backward(keep, w_in_z, w_obs_h, w_out)
        return tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_deter, g_stoch, g_mean, g_std, _g_noise):
        resets = ctx.spec[0]
        keep, w_in_z, w_obs_h, w_out = ctx.saved_tensors
        lay_in, lay_obs, gru = ctx.layers
        need_ln = ctx.needs_input_grad[7]
        length = g_deter.shape[1]
        gd = torch.zeros_like(g_deter[:, 0])  # ∂ w.r.t. the state entering step t + 1, from the steps after it
        gs = torch.zeros_like(g_stoch[:, 0])
        g_in, g_gi, g_gh, g_obs, g_out = ([None] * length for _ in range(5))
        ln_in, ln_obs = ([] if need_ln else None), ([] if need_ln else None)
        for t in reversed(range(length)):
            sv_in, sv_gru, sv_obs, std_raw, eps = ctx.steps[t]
            gs = gs + g_stoch[:, t]
            g_std_t = torch.addcmul(g_std[:, t], gs, eps)
            g_out[t] = go = torch.cat([g_mean[:, t] + gs, aten.softplus_backward(g_std_t, std_raw, 1.0, 20.0)], 1)
            g_obs[t] = gp = hidden_backward(lay_obs, sv_obs, go.mm(w_out), ln_obs)
            gd = _addmm(gd + g_deter[:, t], gp, w_obs_h)
            g_gi[t], g_gh[t], gd = gru_backward(sv_gru, gd)
            gd = _addmm(gd, g_gh[t], gru.w_hh)
            g_in[t] = gx = hidden_backward(lay_in, sv_in, _addmm(None, g_gi[t], gru.w_ih), ln_in)
            gs = _addmm(None, gx, w_in_z)
            if resets[t]:
                k = keep[:, t]
                gd, gs = gd * k, gs * k
        stoch_in, deter_in, xs, ys, deter_out = ctx.stacked
        g_in, g_gi, g_gh, g_obs, g_out = (torch.stack(v, 1) for v in (g_in, g_gi, g_gh, g_obs, g_out))
        dtype = ctx.spec[-1]
        gw_in, _ = _linear_grads(g_in, stoch_in, False, dtype)
        gw_ih, gb_ih = _linear_grads(g_gi, xs, True, dtype)
        gw_hh, gb_hh = _linear_grads(g_gh, deter_in, True, dtype)
        gw_obs, _ = _linear_grads(g_obs, deter_out, False, dtype)
        gw_out, gb_out = _linear_grads(g_out, ys, True)
        ln_in_w = ln_in_b = ln_obs_w = ln_obs_b = None
        if need_ln and lay_in.ln_weight is not None:
            (ln_in_w, ln_in_b), (ln_obs_w, ln_obs_b) = _ln_sums(ln_in), _ln_sums(ln_obs)
        ctx.steps = ctx.stacked = None
        return (
            None,
            g_in,
            g_obs,
            gd,
            gs,
            None,
            gw_in,
            ln_in_w,
            ln_in_b,
            gw_ih,
            gw_hh,
            gb_ih,
            gb_hh,
            gw_obs,
            ln_obs_w,
            ln_obs_b,
            gw_out,
            gb_out,
        )


def compute_dtype(seq: nn.Sequential) -> torch.dtype | None:
    """The dtype the hidden layers of an :func:`~cftool.agents.dreamer.networks.mlp` compute in (None:
    their parameters'); the fused loops compute the RSSM's hidden layers and GRU in it."""
    return getattr(seq[0], "compute_dtype", None)


def _part(x: Tensor, weight: Tensor, bias: Tensor | None, dtype: torch.dtype | None) -> Tensor:
    """``F.linear(x, weight, bias)`` with the product in ``dtype`` (None: as it is), differentiable."""
    if dtype is None:
        return F.linear(x, weight, bias)
    out = F.linear(x.to(dtype), weight.to(dtype)).to(x.dtype)
    return out if bias is None else out + bias


def observe(rssm, embed: Tensor, action: Tensor, is_first: Tensor, state: dict[str, Tensor] | None = None):
    """:meth:`RSSM.observe` for Gaussian latents: the same (posterior, prior) dicts ``[B, L, ·]``."""
    b = embed.shape[0]
    state = state or rssm.initial(b, embed.device, embed.dtype)
    first = is_first.bool()
    resets = tuple(first.any(0).tolist())  # steps with a reset somewhere in the batch
    keep = (~first).to(embed.dtype).unsqueeze(-1)  # [B, L, 1]
    if any(resets):
        action = action * keep
    lin_in, lin_obs = rssm.img_in[0], rssm.obs_out[0]
    (lay_in, *_), _ = mlp_layers(rssm.img_in)
    (lay_obs, *_), out = mlp_layers(rssm.obs_out)
    w_in_z, w_in_a = lin_in.weight.split([rssm.stoch_dim, lin_in.in_features - rssm.stoch_dim], 1)
    w_obs_h, w_obs_e = lin_obs.weight.split([rssm.deter_dim, lin_obs.in_features - rssm.deter_dim], 1)
    dtype = compute_dtype(rssm.img_in)
    act_part = _part(action, w_in_a, lin_in.bias, dtype)  # W·[z; a] = W_z·z + W_a·a: the a part for all steps at once
    emb_part = _part(embed, w_obs_e, lin_obs.bias, dtype)  # W·[h; e] = W_h·h + W_e·e
    g = rssm.gru
    spec = (resets, lay_in.eps, lay_obs.eps, float(rssm.min_std), dtype)
    params = (
        w_in_z,
        lay_in.ln_weight,
        lay_in.ln_bias,
        g.weight_ih,
        g.weight_hh,
        g.bias_ih,
        g.bias_hh,
        w_obs_h,
        lay_obs.ln_weight,
        lay_obs.ln_bias,
        out.weight,
        out.bias,
    )
    inputs = (act_part, emb_part, state["deter"], state["stoch"], keep)
    deter, stoch, mean, std, noise = _Observe.apply(spec, *inputs, *params)
    post = {"deter": deter, "stoch": stoch, "mean": mean, "std": std}
    prior_stats = rssm._stats(rssm.img_out(deter))  # feeds only the KL: one batched pass after the loop
    prior = {"deter": deter, "stoch": rssm._sample(prior_stats, noise=noise), **prior_stats}
    return post, prior


# --- imagination -----------------------------------------------------------------------------------
class ActorSpec(NamedTuple):
    action_dim: int
    min_std: float
    max_std: float
    std_bias: float


class _ImagineParams(NamedTuple):
    actor_layers: list[Layer]
    a_out_w: Tensor
    a_out_b: Tensor
    lay_in: Layer
    lay_out: Layer
    out2_w: Tensor
    out2_b: Tensor
    gru: GRUParams
    actor: ActorSpec
    min_state_std: float


def _imagine_rows(p: _ImagineParams, deter: Tensor, stoch: Tensor, noise: list[tuple[Tensor, Tensor]]):
    """The rollout of some start rows with their noise (actor ε, prior ε per step): per-step lists of
    features, means, σ, u, actions, and what the backward needs."""
    m, s_dim = p.actor.action_dim, stoch.shape[-1]
    scale = p.actor.max_std - p.actor.min_std
    feats = [torch.cat([deter, stoch], -1)]
    steps, means, stds, us, actions, acts_in = [], [], [], [], [], [[] for _ in p.actor_layers]
    for eps, eps_p in noise:
        h, sv_actor = feats[-1], []
        for i, lay in enumerate(p.actor_layers):
            acts_in[i].append(h)
            h, sv = hidden_forward(lay, _linear(h, lay.weight, lay.bias))
            sv_actor.append(sv)
        raw = torch.addmm(p.a_out_b, h, p.a_out_w.t())
        mean = raw[:, :m]
        sig = torch.sigmoid(raw[:, m:] + p.actor.std_bias)
        std = sig * scale + p.actor.min_std
        u = torch.addcmul(mean, std, eps)
        action = torch.tanh(u)
        x, sv_in = hidden_forward(p.lay_in, _linear(torch.cat([stoch, action], -1), p.lay_in.weight, p.lay_in.bias))
        deter, sv_gru = gru_forward(x, deter, *p.gru)
        y, sv_out = hidden_forward(p.lay_out, _linear(deter, p.lay_out.weight, p.lay_out.bias))
        raw_p = torch.addmm(p.out2_b, y, p.out2_w.t())
        std_raw = raw_p[:, s_dim:]
        stoch = torch.addcmul(raw_p[:, :s_dim], F.softplus(std_raw) + p.min_state_std, eps_p)
        feats.append(torch.cat([deter, stoch], -1))
        steps.append((sv_actor, h, sig, action, sv_in, sv_gru, sv_out, std_raw, eps, eps_p))
        for seq, v in ((means, mean), (stds, std), (us, u), (actions, action)):
            seq.append(v)
    return feats, means, stds, us, actions, (steps, acts_in)


def _imagine_rows_backward(p: _ImagineParams, saved, g_feats, g_means, g_stds, g_us, g_actions):
    """The reverse walk over :func:`_imagine_rows`' steps (gradients of its rows): per actor layer the
    ∂pre-activations ``[H, n, out]`` with the layer inputs, the output layer's, and the LayerNorm sums."""
    steps, acts_in = saved
    horizon, n_actor, m = len(steps), len(p.actor_layers), p.actor.action_dim
    d_dim = p.gru.w_hh.shape[1]
    scale = p.actor.max_std - p.actor.min_std
    g_feat = g_feats[horizon]
    g_hidden = [[None] * horizon for _ in p.actor_layers]
    g_outs = [None] * horizon
    ln_grads = [[] for _ in p.actor_layers]
    for t in reversed(range(horizon)):
        sv_actor, _, sig, action, sv_in, sv_gru, sv_out, std_raw, eps, eps_p = steps[t]
        # the state t+1 = (deter, stoch) this step made, with ∂ from everything after it in g_feat
        gd, gs = g_feat[:, :d_dim], g_feat[:, d_dim:]
        g_raw_p = torch.cat([gs, aten.softplus_backward(gs * eps_p, std_raw, 1.0, 20.0)], 1)
        gp = hidden_backward(p.lay_out, sv_out, g_raw_p.mm(p.out2_w), None)
        gd = _addmm(gd, gp, p.lay_out.weight)
        g_i, g_h, gd = gru_backward(sv_gru, gd)
        gd = _addmm(gd, g_h, p.gru.w_hh)
        gx = hidden_backward(p.lay_in, sv_in, _addmm(None, g_i, p.gru.w_ih), None)
        g_cat = _addmm(None, gx, p.lay_in.weight)  # ∂ w.r.t. [stoch_t, a_t]
        g_a = g_cat[:, -m:] + g_actions[t]
        g_u = g_us[t] + aten.tanh_backward(g_a, action)
        g_std = torch.addcmul(g_stds[t], g_u, eps)
        g_outs[t] = go = torch.cat([g_means[t] + g_u, aten.sigmoid_backward(g_std * scale, sig)], 1)
        gh = go.mm(p.a_out_w)
        for i in reversed(range(n_actor)):
            lay = p.actor_layers[i]
            g_hidden[i][t] = gpre = hidden_backward(lay, sv_actor[i], gh, ln_grads[i])
            if i > 0 or t > 0:  # the start states take no gradient
                gh = _addmm(None, gpre, lay.weight)
        if t > 0:
            g_feat = g_feats[t] + gh + torch.cat([gd, g_cat[:, :-m]], 1)
    out = []
    for i, lay in enumerate(p.actor_layers):
        gw, gb = _linear_grads(
            torch.stack(g_hidden[i]), torch.stack(acts_in[i]), lay.bias is not None, lay.weight.dtype
        )
        out.append([gw, gb, *(_ln_sums(ln_grads[i]) if lay.ln_weight is not None else (None, None))])
    out.append(list(_linear_grads(torch.stack(g_outs), torch.stack([s[1] for s in steps]), True)))
    return out


#: Run the imagination's rows as two blocks on two threads when torch has two or more (False: never).
SPLIT_ROWS = True
SPLIT_MIN_ROWS = 32  # rows per block at least
_POOL = None


def _forget_pool() -> None:  # a forked child has no worker thread: it starts its own when it needs one
    global _POOL
    _POOL = None


os.register_at_fork(after_in_child=_forget_pool)


def _blocks(n: int) -> list[slice]:
    """Row blocks: two halves with :data:`SPLIT_ROWS` and two or more torch threads, else one."""
    if not SPLIT_ROWS or torch.get_num_threads() < 2 or n < 2 * SPLIT_MIN_ROWS:
        return [slice(0, n)]
    return [slice(0, n // 2), slice(n // 2, n)]


def _run_blocks(fn, blocks: list):
    """``[fn(b) for b in blocks]`` with the first block on this thread and the second on a worker
    thread, torch at one thread meanwhile (restored afterwards), nothing recorded by autograd. The
    worker starts at the first split and inherits this thread's floating-point mode (flushed denormals)."""
    if len(blocks) == 1:
        return [fn(blocks[0])]
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dreamer-imagine")

    def worker(block):
        with torch.no_grad():
            return fn(block)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        second = _POOL.submit(worker, blocks[1])
        return [fn(blocks[0]), second.result()]
    finally:
        torch.set_num_threads(threads)


class _Imagine(torch.autograd.Function):
    """Inputs: start deter/stoch ``[N, ·]`` (no gradient), then the actor's parameters (per hidden
    layer weight, bias, LayerNorm weight, bias; then the output weight and bias), then the RSSM's
    (``img_in``, GRU, ``img_out``; no gradient). Outputs: features ``[H+1, N, F]``, pre-squash means,
    σ, u and actions ``[H, N, m]``, and ε (not differentiable).

    The N rollouts are independent, so with two torch threads the rows run as two blocks on two
    threads (the noise drawn beforehand in the one-thread order; weight gradients summed)."""

    @staticmethod
    def forward(ctx, spec, deter, stoch, *params):
        horizon, n_actor, actor, rssm_spec, noise, dtype = spec
        n_act = 4 * n_actor + 2
        actor_layers = [
            _low_precision(Layer(*params[4 * i : 4 * i + 4], eps), dtype) for i, eps in enumerate(rssm_spec[3])
        ]
        in_w, in_b, in_lw, in_lb, out1_w, out1_b, out1_lw, out1_lb, out2_w, out2_b, *gru = params[n_act:]
        lay_in = _low_precision(Layer(in_w, in_b, in_lw, in_lb, rssm_spec[0]), dtype)
        lay_out = _low_precision(Layer(out1_w, out1_b, out1_lw, out1_lb, rssm_spec[1]), dtype)
        p = _ImagineParams(
            actor_layers,
            params[4 * n_actor],
            params[4 * n_actor + 1],
            lay_in,
            lay_out,
            out2_w,
            out2_b,
            _low_precision_gru(GRUParams(*gru), dtype),
            actor,
            rssm_spec[2],
        )
        if noise is None:
            noise = imagination_noise(stoch, actor.action_dim, horizon)
        blocks = _blocks(stoch.shape[0])
        parts = _run_blocks(lambda b: _imagine_rows(p, deter[b], stoch[b], [(e[b], ep[b]) for e, ep in noise]), blocks)
        if len(parts) == 1:
            seqs = parts[0][:5]
        else:
            seqs = [[torch.cat(xs) for xs in zip(*(part[k] for part in parts))] for k in range(5)]
        out = [torch.stack(v) for v in seqs] + [torch.stack([e for e, _ in noise])]
        ctx.mark_non_differentiable(out[-1])
        ctx.spec, ctx.params, ctx.blocks, ctx.saved = spec, p, blocks, [part[5] for part in parts]
        return tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_feats, g_means, g_stds, g_us, g_actions, _g_eps):
        n_actor = ctx.spec[1]
        need = ctx.needs_input_grad
        if any(need[1:3]) or _needs(ctx, 3 + 4 * n_actor + 2, len(need) - 3 - 4 * n_actor - 2):
            raise RuntimeError("the fused imagination differentiates the actor only (detached starts, frozen RSSM)")
        p, saved = ctx.params, ctx.saved
        parts = _run_blocks(
            lambda i: _imagine_rows_backward(
                p, saved[i], *(g[:, ctx.blocks[i]] for g in (g_feats, g_means, g_stds, g_us, g_actions))
            ),
            list(range(len(saved))),
        )
        grads: list[Tensor | None] = [None, None, None]  # spec, deter, stoch
        for layer_parts in zip(*parts):  # sum the blocks' weight gradients
            grads += [xs[0] if xs[0] is None or len(xs) == 1 else torch.stack(xs).sum(0) for xs in zip(*layer_parts)]
        grads += [None] * (len(need) - len(grads))
        ctx.saved = ctx.params = None
        return tuple(grads)


def imagination_noise(stoch: Tensor, action_dim: int, horizon: int) -> list[tuple[Tensor, Tensor]]:
    """The normal draws of an imagined rollout from start latents ``stoch`` ``[N, S]``: per step the
    actor's ε ``[N, m]``, then the prior's ``[N, S]``, from torch's default generator in the order of
    the one-step formulation (so drawing them ahead of the rollout changes no number)."""
    n, s_dim = stoch.shape
    return [
        (
            torch.randn(n, action_dim, dtype=stoch.dtype, device=stoch.device),
            torch.randn(n, s_dim, dtype=stoch.dtype, device=stoch.device),
        )
        for _ in range(horizon)
    ]


def covers_imagination(rssm, start: dict[str, Tensor]) -> bool:
    """Whether :func:`imagine` computes a rollout's gradients: the RSSM's parameters and the start
    states take none (the update's rollout, under ``_FrozenParams``); else autograd runs it."""
    return not any(t.requires_grad for t in (*rssm.parameters(), start["deter"], start["stoch"]))


def imagine(
    actor, rssm, start: dict[str, Tensor], horizon: int, noise: list[tuple[Tensor, Tensor]] | None = None
) -> tuple[Tensor, ...]:
    """The actor's imagined rollout with dynamics gradients: (features ``[H+1, N, F]``, pre-squash
    means, σ, u, actions, ε ``[H, N, m]``), differentiable in the actor's parameters only. ``noise``:
    :func:`imagination_noise` drawn beforehand (a rollout on another thread draws nothing from the
    shared generator), else drawn here."""
    layers, out = mlp_layers(actor.net)
    (lay_in, *_), _ = mlp_layers(rssm.img_in)
    (lay_out, *_), out2 = mlp_layers(rssm.img_out)
    g = rssm.gru
    params: list[Tensor | None] = []
    for lay in layers:
        params += [lay.weight, lay.bias, lay.ln_weight, lay.ln_bias]
    params += [out.weight, out.bias]
    for lay in (lay_in, lay_out):
        params += [lay.weight, lay.bias, lay.ln_weight, lay.ln_bias]
    params += [out2.weight, out2.bias, g.weight_ih, g.weight_hh, g.bias_ih, g.bias_hh]
    spec = (
        horizon,
        len(layers),
        ActorSpec(out.out_features // 2, actor.min_std, actor.max_std, actor._std_bias),
        (lay_in.eps, lay_out.eps, float(rssm.min_std), tuple(lay.eps for lay in layers)),
        noise,
        compute_dtype(rssm.img_in),
    )
    return _Imagine.apply(spec, start["deter"], start["stoch"], *params)
