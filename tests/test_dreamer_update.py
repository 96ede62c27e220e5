"""The faster Dreamer update computes what the former one computed.

``reference_*`` below is the former formulation (commit c25ab37), kept verbatim apart from taking
the modules as arguments: autograd through every step of the posterior loop and of the imagination,
``torch.log(σ)`` in the decoder's NLL, a second reward-head pass for the metrics, per-tensor
Adam/AdamW and norm clipping. The tests run it and the current code from the same seed on the same
batch (with resets inside the sequences) and compare losses, metrics, every parameter's gradient
(in float64, tightly) and the parameters after whole updates (in float32, the optimisers included).
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer.agent import DreamerAgent
from cftool.agents.dreamer.behavior import _FrozenParams, lambda_returns, mean_penalty
from cftool.agents.dreamer.config import default_config, tiny_config
from cftool.agents.dreamer.networks import LOG_2PI, symlog
from cftool.agents.dreamer.rssm import RSSM

OBS, ACT = 20, 3


# --- the former formulation ------------------------------------------------------------------------
def reference_img_step(rssm, prev, action, sample=True):
    x = rssm.img_in(torch.cat([prev["stoch"], action], -1))
    deter = rssm.gru(x, prev["deter"])
    stats = rssm._stats(rssm.img_out(deter))
    return {"deter": deter, "stoch": reference_sample(rssm, stats, sample), **stats}


def reference_sample(rssm, stats, sample=True):
    if rssm.discrete:
        logits = stats["logits"]
        probs = logits.softmax(-1)
        if sample:
            u = torch.rand(probs.shape[:-1] + (1,), dtype=probs.dtype, device=probs.device)
            idx = (probs.detach().cumsum(-1) < u).sum(-1).clamp(max=rssm.discrete - 1)
        else:
            idx = probs.argmax(-1)
        onehot = F.one_hot(idx, rssm.discrete).to(probs.dtype)
        onehot = onehot + probs - probs.detach()
        return onehot.reshape(*onehot.shape[:-2], rssm.stoch_dim)
    if sample:
        return stats["mean"] + stats["std"] * torch.randn_like(stats["std"])
    return stats["mean"]


def reference_obs_step(rssm, prev, action, embed, is_first=None, sample=True):
    if is_first is not None:
        keep = (~is_first).to(action.dtype).unsqueeze(-1)
        prev = {"deter": prev["deter"] * keep, "stoch": prev["stoch"] * keep}
        action = action * keep
    prior = reference_img_step(rssm, prev, action, sample)
    stats = rssm._stats(rssm.obs_out(torch.cat([prior["deter"], embed], -1)))
    post = {"deter": prior["deter"], "stoch": reference_sample(rssm, stats, sample), **stats}
    return post, prior


def reference_observe(rssm, embed, action, is_first):
    b, length = embed.shape[:2]
    state = {
        "deter": torch.zeros(b, rssm.deter_dim, dtype=embed.dtype),
        "stoch": torch.zeros(b, rssm.stoch_dim, dtype=embed.dtype),
    }
    posts, priors = [], []
    for t in range(length):
        state, prior = reference_obs_step(rssm, state, action[:, t], embed[:, t], is_first[:, t])
        posts.append(state)
        priors.append(prior)
    return tuple({k: torch.stack([s[k] for s in seq], 1) for k in seq[0]} for seq in (posts, priors))


def reference_decoder_loss(dec, feat, obs):
    mean, std = dec(feat)
    per_dim = 0.5 * ((obs - mean) / std) ** 2 + torch.log(std) + 0.5 * LOG_2PI
    nll = per_dim.sum(-1)
    if dec.beta > 0:
        return (std.detach() ** (2 * dec.beta) * per_dim).sum(-1), nll, mean, std
    return nll, nll, mean, std


def reference_wm_loss(wm, batch):
    cfg = wm.cfg
    obs = batch["obs"]
    embed = wm.encoder(obs)
    post, prior = reference_observe(wm.rssm, embed, batch["action"], batch["is_first"])
    feat = wm.rssm.feat(post)
    recon_loss, nll, mean, std = reference_decoder_loss(wm.decoder, feat, obs)
    recon = recon_loss.mean()
    mask = (~batch["is_first"]).to(obs.dtype)
    head = wm.reward_head
    pred = nn.Sequential.forward(head.net, feat).squeeze(-1)
    reward_err = 0.5 * (pred - (symlog(batch["reward"]) if head.use_symlog else batch["reward"])) ** 2
    reward_loss = (reward_err * mask).sum() / mask.sum().clamp(min=1)
    kl_loss, kl_value = wm.rssm.kl_loss(post, prior, cfg.kl_balance, cfg.kl_free)
    loss = recon + cfg.reward_loss_scale * reward_loss + cfg.kl_scale * kl_loss
    with torch.no_grad():
        pred_r = wm.reward_head(feat)
        mse_obs = ((mean - obs) ** 2).mean()
        reward_mae = ((pred_r - batch["reward"]).abs() * mask).sum() / mask.sum().clamp(min=1)
    metrics = {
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
    return loss, post, metrics


def reference_actor_sample(actor, feat):
    mean, std = actor.dist(feat)
    eps = torch.randn_like(std)
    u = mean + std * eps
    action = torch.tanh(u)
    log_prob = (-0.5 * eps.detach() ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    entropy = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(std)).sum(-1)
    return action, log_prob, entropy, mean


def reference_imagine(ac, wm, start, horizon):
    rssm = wm.rssm
    state = {"deter": start["deter"], "stoch": start["stoch"]}
    feats = [rssm.feat(state)]
    log_probs, entropies, actions, means = [], [], [], []
    for _ in range(horizon):
        feat = feats[-1]
        inp = feat if ac.cfg.actor_grad == "dynamics" else feat.detach()
        action, log_prob, entropy, mean = reference_actor_sample(ac.actor, inp)
        if ac.cfg.actor_grad != "dynamics":
            action = action.detach()
        state = reference_img_step(rssm, state, action)
        feats.append(rssm.feat(state))
        log_probs.append(log_prob)
        entropies.append(entropy)
        actions.append(action)
        means.append(mean)
    return tuple(torch.stack(x) for x in (feats, log_probs, entropies, actions, means))


def reference_actor_loss(ac, wm, start):
    """(actor loss, the rollout and returns) as the former ActorCritic.update computed them."""
    cfg = ac.cfg
    with _FrozenParams(wm, ac.critic):
        feats, log_probs, entropies, actions, means = reference_imagine(ac, wm, start, cfg.horizon)
        reward = wm.reward(feats[1:])
        if cfg.actor_action_cost:
            reward = reward - cfg.actor_action_cost * actions.square().sum(-1)
        discount = torch.full_like(reward, cfg.discount)
        if wm.termination is not None:
            discount = discount * torch.sigmoid(wm.termination(feats[1:]))
        value = ac.slow_critic.value(feats[1:])
        returns = lambda_returns(reward, value, discount, cfg.lambda_)
        weights = torch.cat([torch.ones_like(discount[:1]), torch.cumprod(discount[:-1], 0)], 0).detach()
        if cfg.actor_grad == "dynamics":
            objective = returns
        else:
            baseline = ac.critic.value(feats[:-1])
            objective = log_probs * (returns - baseline).detach()
        penalty = cfg.actor_mean_reg * mean_penalty(means, cfg.actor_mean_bound) if cfg.actor_mean_reg else 0.0
        if ac.log_alpha is None:
            bonus = cfg.actor_entropy * entropies
        else:
            bonus = ac.log_alpha.detach().exp() * -log_probs
        actor_loss = -(weights * (objective + bonus - penalty)).mean()
    return actor_loss, (feats, log_probs, entropies, actions, means, reward, value, returns, weights)


def reference_ac_update(ac, wm, start):
    cfg = ac.cfg
    actor_loss, (feats, log_probs, entropies, _, means, reward, value, returns, weights) = reference_actor_loss(
        ac, wm, start
    )
    ac.actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward()
    actor_norm = nn.utils.clip_grad_norm_(ac.actor.parameters(), cfg.ac_clip)
    ac.actor_opt.step()
    metrics = {}
    if ac.log_alpha is not None:
        target = cfg.actor_target_entropy * means.shape[-1]
        alpha_loss = -(ac.log_alpha * (log_probs.detach() + target)).mean()
        ac.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        ac.alpha_opt.step()
        metrics["train/actor_alpha"] = float(ac.log_alpha.detach().exp())
        metrics["train/actor_log_prob"] = float(log_probs.detach().mean())
    critic_loss = (weights * ac.critic.loss(feats[:-1].detach(), returns.detach())).mean()
    ac.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    nn.utils.clip_grad_norm_(ac.critic.parameters(), cfg.ac_clip)
    ac.critic_opt.step()
    ac.updates += 1
    if ac.updates % cfg.slow_target_every == 0:
        frac = cfg.slow_target_fraction
        with torch.no_grad():
            for s, p in zip(ac.slow_critic.parameters(), ac.critic.parameters()):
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


def reference_update(agent, batch):
    """The former DreamerAgent.update (world model, then actor and critic), on ``agent``'s modules."""
    wm = agent.wm
    loss, post, metrics = reference_wm_loss(wm, batch)
    wm.opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(wm.parameters(), wm.cfg.model_clip)
    wm.opt.step()
    out = {k: float(v.detach()) for k, v in metrics.items()}
    out["train/model_grad_norm"] = float(norm)
    post = {k: v.detach() for k, v in post.items()}
    start = {k: post[k].reshape(-1, post[k].shape[-1]) for k in ("deter", "stoch")}
    n, m = start["deter"].shape[0], agent.config.model.imag_starts
    if m is not None and m < n:
        idx = torch.as_tensor(agent.rng.choice(n, size=m, replace=False))
        start = {k: v[idx] for k, v in start.items()}
    out.update(reference_ac_update(agent.ac, wm, start))
    agent.updates += 1
    return out


def with_reference_optimizers(agent):
    """A copy of ``agent`` with the former optimisers (per-tensor AdamW/Adam, fresh state)."""
    ref = copy.deepcopy(agent)
    m = agent.config.model
    ref.wm.opt = torch.optim.AdamW(ref.wm.parameters(), lr=m.model_lr, eps=m.model_eps, weight_decay=m.weight_decay)
    ref.ac.actor_opt = torch.optim.Adam(ref.ac.actor.parameters(), lr=m.actor_lr, eps=m.ac_eps)
    ref.ac.critic_opt = torch.optim.Adam(ref.ac.critic.parameters(), lr=m.critic_lr, eps=m.ac_eps)
    if ref.ac.log_alpha is not None:
        ref.ac.alpha_opt = torch.optim.Adam([ref.ac.log_alpha], lr=m.alpha_lr)
    return ref


# --- fixtures ----------------------------------------------------------------------------------------
def make_agent(obs_dim=OBS, action_dim=ACT, config=None, **overrides):
    torch.set_num_threads(1)
    # Gaussian latents as the defaults; no free nats, which would cut the KL gradient of a tiny model (its KL is small)
    overrides = {
        "discrete": 0,
        "kl_free": 0.0,
        "batch_size": 3,
        "batch_length": 10,
        "horizon": 4,
        "imag_starts": 12,
        "reward_source": "head",  # synthetic observations: no filter masks to read rewards through
        **overrides,
    }
    cfg = config or tiny_config("6p2z", **overrides)
    agent = DreamerAgent(cfg, obs_dim, action_dim, num_envs=1, seed=0)
    with torch.no_grad():  # heads start at zero (DreamerV3); nudge them so every path carries a gradient
        for head in (agent.wm.reward_head, agent.ac.critic, agent.ac.slow_critic):
            head.net[-1].weight.normal_(0, 0.1)
    return agent


def seeded_batch(agent, dtype=torch.float32, seed=0):
    """A [B, L] batch with episode starts at t = 0 of row 0 and in the middle of rows 1 and 2."""
    b, length = agent.config.batch_size, agent.config.batch_length
    g = torch.Generator().manual_seed(seed)
    is_first = torch.zeros(b, length, dtype=torch.bool)
    is_first[0, 0] = is_first[1, length // 2] = is_first[2, 3] = True
    return {
        "obs": torch.rand(b, length, agent.obs_dim, generator=g, dtype=dtype) * 2 - 1,
        "action": torch.rand(b, length, agent.action_dim, generator=g, dtype=dtype) * 2 - 1,
        "reward": -torch.rand(b, length, generator=g, dtype=dtype) * 5,
        "is_first": is_first,
        "is_last": torch.zeros(b, length, dtype=torch.bool),
        "is_terminal": torch.zeros(b, length, dtype=torch.bool),
    }


def grads(module):
    return {
        name: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for name, p in module.named_parameters()
    }


def assert_grads_close(new, ref, rtol, atol_frac):
    assert new.keys() == ref.keys()
    for name in ref:
        scale = float(ref[name].abs().max())
        assert scale > 0 or float(new[name].abs().max()) == 0, f"{name}: gradient where the reference has none"
        torch.testing.assert_close(new[name], ref[name], rtol=rtol, atol=atol_frac * max(scale, 1e-30), msg=name)


@pytest.fixture
def torch_threads():
    """``torch.set_num_threads`` for a test; the count before it is restored afterwards."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


# --- tests ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"layer_norm": False},
        {"decoder_beta": 0.0, "decoder_std_detach": False},
        {"decoder_beta": 1.0},
        {"decoder_std": 1.0},
        {"fused_loops": False},
    ],
    ids=str,
)
def test_world_model_loss_and_gradients_match_the_former_formulation(overrides, monkeypatch):
    """float64: the posterior loop with its hand-written backward, the hoisted first-layer parts, the
    batched prior and the decoder's NLL with its hand-written backward give the former losses, latent
    samples and every parameter's gradient (defaults, no LayerNorm, plain NLL, β = 1, a fixed σ; and
    the loop through autograd, ``RSSM.fused_loops = False``)."""
    if overrides.pop("fused_loops", True) is False:
        monkeypatch.setattr(RSSM, "fused_loops", False)
    agent = make_agent(**overrides)
    wm = agent.wm.double()
    batch = {k: v.double() if v.is_floating_point() else v for k, v in seeded_batch(agent).items()}
    torch.manual_seed(3)
    ref_loss, ref_post, ref_metrics = reference_wm_loss(wm, batch)
    wm.zero_grad(set_to_none=True)
    ref_loss.backward()
    ref_grads = grads(wm)
    torch.manual_seed(3)
    loss, post, metrics = wm.loss(batch)
    wm.zero_grad(set_to_none=True)
    loss.backward()
    assert metrics.keys() == ref_metrics.keys()
    for key in ref_metrics:
        assert float(metrics[key].detach()) == pytest.approx(float(ref_metrics[key].detach()), rel=1e-10, abs=1e-12), (
            key
        )
    for key in ("deter", "stoch", "mean", "std"):  # the same latent samples: the same random draws in the same order
        torch.testing.assert_close(post[key], ref_post[key], rtol=1e-10, atol=1e-12)
    assert_grads_close(grads(wm), ref_grads, rtol=1e-8, atol_frac=1e-10)
    assert all(float(g.abs().max()) > 0 for name, g in ref_grads.items() if name.startswith("rssm.")), (
        "a loop weight got no gradient"
    )


@pytest.mark.parametrize(
    "layer_norm, threads, fused_loops", [(True, 1, True), (False, 1, True), (True, 2, True), (True, 1, False)]
)
def test_actor_loss_and_gradients_match_the_former_imagination(
    layer_norm, threads, fused_loops, monkeypatch, torch_threads
):
    """float64: the imagination with its hand-written backward gives the former actor loss and the
    actor's gradients (through the reward head, the slow critic, the dynamics and the policy terms);
    with two threads its rows run as two blocks, one on a worker thread; and through autograd."""
    from cftool.agents.dreamer import fused

    monkeypatch.setattr(RSSM, "fused_loops", fused_loops)
    agent = make_agent(layer_norm=layer_norm)
    monkeypatch.setattr(fused, "SPLIT_MIN_ROWS", 2)
    torch_threads(threads)
    assert len(fused._blocks(12)) == threads
    agent.wm.double()
    agent.ac.double()
    ac, wm = agent.ac, agent.wm
    g = torch.Generator().manual_seed(1)
    start = {
        "deter": torch.randn(12, wm.rssm.deter_dim, generator=g, dtype=torch.float64),
        "stoch": torch.randn(12, wm.rssm.stoch_dim, generator=g, dtype=torch.float64),
    }
    torch.manual_seed(5)
    ref_loss, ref_roll = reference_actor_loss(ac, wm, start)
    ac.zero_grad(set_to_none=True)
    ref_loss.backward()
    ref_grads = grads(ac.actor)
    torch.manual_seed(5)
    with _FrozenParams(wm, ac.critic):
        feats, log_probs, entropies, actions, means = ac.imagine(wm, start, ac.cfg.horizon)
        reward = wm.reward(feats[1:]) - ac.cfg.actor_action_cost * actions.square().sum(-1)
        value = ac.slow_critic.value(feats[1:])
        discount = torch.full_like(reward, ac.cfg.discount)
        returns = lambda_returns(reward, value, discount, ac.cfg.lambda_)
        weights = torch.cat([torch.ones_like(discount[:1]), torch.cumprod(discount[:-1], 0)], 0)
        penalty = ac.cfg.actor_mean_reg * mean_penalty(means, ac.cfg.actor_mean_bound)
        loss = -(weights * (returns + ac.log_alpha.detach().exp() * -log_probs - penalty)).mean()
    ac.zero_grad(set_to_none=True)
    loss.backward()
    for new, ref in zip((feats, log_probs, entropies, actions, means), ref_roll[:5]):
        torch.testing.assert_close(new, ref, rtol=1e-10, atol=1e-12)
    assert float(loss.detach()) == pytest.approx(float(ref_loss.detach()), rel=1e-10)
    assert_grads_close(grads(ac.actor), ref_grads, rtol=1e-8, atol_frac=1e-10)
    assert all(p.grad is None for p in wm.parameters())  # the world model stays frozen


def test_two_updates_match_the_former_update():
    """float32, whole updates (fused Adam/AdamW, foreach clipping, a slow-critic refresh at update 2):
    the metrics and every parameter afterwards agree with the former update within float tolerance."""
    agent = make_agent()
    ref = with_reference_optimizers(agent)
    for step in range(2):
        batch = seeded_batch(agent, seed=step)
        torch.manual_seed(10 + step)
        metrics = agent.update(batch)
        torch.manual_seed(10 + step)
        ref_metrics = reference_update(ref, batch)
        assert metrics.keys() == ref_metrics.keys()
        for key in ref_metrics:
            assert metrics[key] == pytest.approx(ref_metrics[key], rel=1e-4, abs=1e-6), (step, key)
    for (name, p), (_, q) in zip(agent.wm.named_parameters(), ref.wm.named_parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
    for part in ("actor", "critic", "slow_critic"):
        for (name, p), (_, q) in zip(
            getattr(agent.ac, part).named_parameters(), getattr(ref.ac, part).named_parameters()
        ):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=f"{part}.{name}")
    assert agent.ac.updates == ref.ac.updates == 2


@pytest.mark.slow
def test_default_6p2z_update_matches_the_former_update():
    """The default 6p2z sizes (808 observations, 13 screws, batch 16 × 32, horizon 12 from 128 starts)."""
    config = default_config("6p2z")  # the default sizes, with the reward head the reference update implements
    config.model.reward_source, config.model.mask_margin_db, config.model.success_terminates = "head", 0.0, False
    config.model.compute_dtype = "float32"  # the former update's
    agent = make_agent(808, 13, config=config)
    ref = with_reference_optimizers(agent)
    batch = seeded_batch(agent)
    torch.manual_seed(0)
    metrics = agent.update(batch)
    torch.manual_seed(0)
    ref_metrics = reference_update(ref, batch)
    for key in ref_metrics:
        assert metrics[key] == pytest.approx(ref_metrics[key], rel=1e-3, abs=1e-5), key
    for (name, p), (_, q) in zip(agent.wm.named_parameters(), ref.wm.named_parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=name)


def test_discrete_latents_and_reinforce_keep_the_autograd_path():
    """Discrete latents and REINFORCE gradients run through autograd (no fused loop) and still match."""
    for overrides in ({"discrete": 4}, {"actor_grad": "reinforce"}):
        agent = make_agent(**overrides)
        ref = with_reference_optimizers(agent)
        batch = seeded_batch(agent)
        torch.manual_seed(2)
        metrics = agent.update(batch)
        torch.manual_seed(2)
        ref_metrics = reference_update(ref, batch)
        for key in ref_metrics:
            assert metrics[key] == pytest.approx(ref_metrics[key], rel=1e-4, abs=1e-6), (overrides, key)


def test_checkpoints_of_the_former_optimisers_load_into_fused_ones(tmp_path):
    """A checkpoint written with the former per-tensor optimisers (``fused: None`` in its param groups;
    the parameter names are unchanged) loads: networks and optimiser moments as saved, the steps
    fused again, and training continues exactly as with the former optimisers."""
    old = with_reference_optimizers(make_agent())
    torch.manual_seed(0)
    reference_update(old, seeded_batch(old))
    state = old.state_dict()
    assert all(g["fused"] in (None, False) for g in state["model_opt"]["param_groups"])
    torch.save(state, tmp_path / "agent.pt")
    new = make_agent()
    new.load_state_dict(torch.load(tmp_path / "agent.pt", weights_only=False))
    for opt in (new.wm.opt, new.ac.actor_opt, new.ac.critic_opt, new.ac.alpha_opt):
        assert all(g["fused"] is True for g in opt.param_groups)
    assert new.wm.state_dict().keys() == old.wm.state_dict().keys()
    for (name, p), (_, q) in zip(new.wm.named_parameters(), old.wm.named_parameters()):
        assert torch.equal(p, q), name
    moments_new = new.wm.opt.state_dict()["state"]
    for i, s in old.wm.opt.state_dict()["state"].items():
        assert torch.equal(moments_new[i]["exp_avg_sq"], s["exp_avg_sq"]) and float(moments_new[i]["step"]) == float(
            s["step"]
        )
    batch = seeded_batch(new, seed=1)
    torch.manual_seed(1)
    metrics = new.update(batch)
    torch.manual_seed(1)
    ref_metrics = reference_update(old, batch)
    assert metrics["train/model_loss"] == pytest.approx(ref_metrics["train/model_loss"], rel=1e-5)
    for (name, p), (_, q) in zip(new.wm.named_parameters(), old.wm.named_parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)


# --- overlapped updates: the actor-critic half on a second thread --------------------------------------
def test_overlapped_updates_compute_the_sequential_updates():
    """``overlap_updates``: four updates and a flush leave every parameter, optimiser moment and random
    generator exactly where four sequential updates leave them; the world model's metrics are this
    update's, the actor-critic's the previous one's (the last one comes from :meth:`flush`)."""
    sequential, overlapped = make_agent(), make_agent()
    sequential.config.overlap_updates, overlapped.threads = False, 2  # overlapped: two threads, one torch thread each
    assert overlapped.overlaps and not sequential.overlaps
    batches = [seeded_batch(sequential, seed=step) for step in range(4)]
    runs = {}
    for name, agent in (("sequential", sequential), ("overlapped", overlapped)):
        torch.manual_seed(7)
        metrics = [agent.update(batch) for batch in batches]
        runs[name] = (metrics, agent.flush(), torch.get_rng_state())
    (seq, seq_flush, seq_rng), (ovl, ovl_flush, ovl_rng) = runs["sequential"], runs["overlapped"]
    assert seq_flush == {} and torch.equal(seq_rng, ovl_rng)
    assert sequential.rng.bit_generator.state == overlapped.rng.bit_generator.state
    ac_keys = {k for k in seq[0] if k not in ovl[0]}
    assert "train/actor_loss" in ac_keys and "train/critic_loss" in ac_keys and "train/recon_nll" not in ac_keys
    for k in range(4):
        for key in seq[k]:
            if key in ac_keys:  # the actor-critic half of update k reports with update k + 1 (or the flush)
                later = ovl[k + 1] if k < 3 else ovl_flush
                assert later[key] == seq[k][key], (k, key)
            else:
                assert ovl[k][key] == seq[k][key], (k, key)
    for module in ("wm", "ac"):
        for (name, p), (_, q) in zip(
            getattr(sequential, module).named_parameters(), getattr(overlapped, module).named_parameters()
        ):
            assert torch.equal(p, q), f"{module}.{name}"
    for opt in ("wm.opt", "ac.actor_opt", "ac.critic_opt"):
        owner, attr = opt.split(".")
        a, b = (getattr(getattr(agent, owner), attr).state_dict()["state"] for agent in (sequential, overlapped))
        for key in a:
            for field_name in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(a[key][field_name], b[key][field_name]), (opt, key, field_name)
    assert sequential.ac.updates == overlapped.ac.updates == 4 and overlapped.updates == 4


def test_updates_overlap_only_with_two_threads_and_the_fused_imagination(torch_threads):
    agent = make_agent()
    assert agent.config.overlap_updates and not agent.overlaps  # the default, but no threads given
    agent.threads = 1
    assert not agent.overlaps
    agent.threads = 2
    assert agent.overlaps
    agent._pin_threads()
    assert torch.get_num_threads() == 1  # one torch thread on each of the two
    for overrides in ({"discrete": 4}, {"actor_grad": "reinforce"}, {"overlap_updates": False}):
        other = make_agent(**overrides)
        other.threads = 2
        assert not other.overlaps, overrides
        other.update(seeded_batch(other))  # sequential, nothing held
        assert other._pending is None and other.ac.updates == 1
    agent.update(seeded_batch(agent))
    assert agent._pending is not None and agent.ac.updates == 0  # held for the next update
    agent.threads = 1  # e.g. resumed with --threads 1: the held half runs first, then sequentially
    agent.update(seeded_batch(agent, seed=1))
    assert agent._pending is None and agent.ac.updates == 2 and agent.updates == 2


# --- model.compute_dtype = "bfloat16" ---------------------------------------------------------------
def test_bfloat16_hidden_layers_compute_in_bfloat16_and_keep_float32_parameters(tmp_path):
    """compute_dtype bfloat16: every mlp hidden layer's product is the bfloat16 one (returned in float32),
    the output layers stay float32 Linears, the parameters stay float32 under the same names, and a
    float32 agent's checkpoint loads into a bfloat16 one."""
    from cftool.agents.dreamer.networks import HiddenLinear

    full, half = make_agent(), make_agent(compute_dtype="bfloat16")
    hidden = [m for m in half.wm.modules() if isinstance(m, HiddenLinear)]
    hidden += [m for m in half.ac.modules() if isinstance(m, HiddenLinear)]
    assert hidden and all(m.compute_dtype is torch.bfloat16 for m in hidden)
    assert all(m.compute_dtype is None for m in full.wm.modules() if isinstance(m, HiddenLinear))
    for head in (half.wm.decoder.mean, half.wm.reward_head.net[-1], half.ac.critic.net[-1], half.ac.actor.net[-1]):
        assert type(head) is nn.Linear  # output layers: float32
    assert all(p.dtype == torch.float32 for p in (*half.wm.parameters(), *half.ac.parameters()))
    layer = hidden[0]
    x = torch.randn(5, layer.in_features)
    expected = F.linear(x.bfloat16(), layer.weight.bfloat16(), None if layer.bias is None else layer.bias.bfloat16())
    out = layer(x)
    assert out.dtype == torch.float32 and torch.equal(out, expected.float())
    assert not torch.equal(out, F.linear(x, layer.weight, layer.bias))  # not the float32 product
    assert full.state_dict().keys() == half.state_dict().keys()
    full.save(tmp_path / "agent.pt")
    state = torch.load(tmp_path / "agent.pt", weights_only=False)
    half.load_state_dict(state)
    for (name, p), (_, q) in zip(full.wm.named_parameters(), half.wm.named_parameters()):
        assert torch.equal(p, q), name


@pytest.mark.parametrize("threads", [1, 2])
def test_bfloat16_fused_loops_agree_with_autograd_through_the_bfloat16_layers(threads, monkeypatch, torch_threads):
    """The hand-written posterior loop and imagination in bfloat16 give the losses and the gradients of
    autograd through the same layers in bfloat16 (``fused_loops = False``; only the GRU's products
    differ, float32 there) to bfloat16's precision: every gradient within 3 % (relative norm of the
    difference; measured ≤ 0.8 %) and the losses within 0.2 %. Each differs from its float32 value, so
    the products did run in bfloat16."""
    from cftool.agents.dreamer import fused

    monkeypatch.setattr(fused, "SPLIT_MIN_ROWS", 2)
    results = {}
    for dtype in ("bfloat16", "float32"):
        for fused_loops in (True, False):
            monkeypatch.setattr(RSSM, "fused_loops", fused_loops)
            torch_threads(threads)
            agent = make_agent(compute_dtype=dtype)
            batch = seeded_batch(agent)
            torch.manual_seed(3)
            loss, post, _ = agent.wm.loss(batch)
            agent.wm.zero_grad(set_to_none=True)
            loss.backward()
            wm_grads = grads(agent.wm)
            start = {k: post[k].detach().reshape(-1, post[k].shape[-1])[:12] for k in ("deter", "stoch")}
            torch.manual_seed(5)
            with _FrozenParams(agent.wm, agent.ac.critic):
                feats, log_probs, *_ = agent.ac.imagine(agent.wm, start, agent.ac.cfg.horizon)
                objective = (agent.wm.reward(feats[1:]) + agent.ac.slow_critic.value(feats[1:]) - log_probs).mean()
            agent.ac.zero_grad(set_to_none=True)
            objective.backward()
            actor_grads = grads(agent.ac.actor)
            results[dtype, fused_loops] = (float(loss.detach()), wm_grads, float(objective.detach()), actor_grads)
    for dtype in ("bfloat16", "float32"):
        (loss, wm_g, obj, actor_g), (ref_loss, ref_wm_g, ref_obj, ref_actor_g) = (
            results[dtype, True],
            results[dtype, False],
        )
        assert loss == pytest.approx(ref_loss, rel=2e-3) and obj == pytest.approx(ref_obj, rel=2e-3), dtype
        for new, ref in ((wm_g, ref_wm_g), (actor_g, ref_actor_g)):
            for name in ref:
                if float(ref[name].abs().max()) > 0:  # measured: at most 0.8 % in bfloat16
                    assert float((new[name] - ref[name]).norm() / ref[name].norm()) < 0.03, (dtype, name)
    assert results["bfloat16", True][0] != results["float32", True][0]
    assert results["bfloat16", True][2] != results["float32", True][2]
    half, full = results["bfloat16", True][1], results["float32", True][1]
    assert any(not torch.equal(half[name], full[name]) for name in full if name.startswith("rssm.gru"))


def test_compute_dtype_is_validated():
    with pytest.raises(ValueError, match="compute_dtype"):
        tiny_config("6p2z", compute_dtype="float16").validate()
