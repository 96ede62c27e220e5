"""The Dreamer's maths against numbers worked out by hand and closed forms: λ-returns, the KL of the
latent distributions (Gaussian and categorical) and KL balancing with free nats (which share of the
gradient reaches the prior and which the posterior)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cftool.agents.dreamer.behavior import lambda_returns
from cftool.agents.dreamer.rssm import RSSM

# --- λ-returns -------------------------------------------------------------------------------------


def test_lambda_returns_hand_case():
    """H = 3, λ = 0.5, rewards r = (1, 2, 3), values v = (10, 20, 30) of the states reached, discounts
    γ = (0.9, 0.9, 0.5); R_t = r_t + γ_t·((1 − λ)·v_t + λ·R_{t+1}) with R_3 = v_2 (the last value bootstraps):

        R_2 = 3 + 0.5·(0.5·30 + 0.5·30)  = 18
        R_1 = 2 + 0.9·(0.5·20 + 0.5·18)  = 19.1
        R_0 = 1 + 0.9·(0.5·10 + 0.5·19.1) = 14.095

    A second column (r = 0, v = 1, γ = 1) must give 1 everywhere, whatever λ: no mixing between columns."""
    reward = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]], dtype=torch.float64)
    value = torch.tensor([[10.0, 1.0], [20.0, 1.0], [30.0, 1.0]], dtype=torch.float64)
    discount = torch.tensor([[0.9, 1.0], [0.9, 1.0], [0.5, 1.0]], dtype=torch.float64)
    returns = lambda_returns(reward, value, discount, 0.5)
    assert returns.shape == (3, 2)
    np.testing.assert_allclose(returns[:, 0].numpy(), [14.095, 19.1, 18.0], rtol=1e-12)
    np.testing.assert_allclose(returns[:, 1].numpy(), 1.0, rtol=1e-12)
    # λ = 0: one-step TD targets r_t + γ_t·v_t; λ = 1: discounted rewards plus the discounted last value.
    one_step = lambda_returns(reward, value, discount, 0.0)[:, 0].numpy()
    np.testing.assert_allclose(one_step, [10.0, 20.0, 18.0], rtol=1e-12)
    np.testing.assert_allclose(
        lambda_returns(reward, value, discount, 1.0)[:, 0].numpy(),
        [1 + 0.9 * 2 + 0.81 * 3 + 0.81 * 0.5 * 30, 2 + 0.9 * 3 + 0.9 * 0.5 * 30, 3 + 0.5 * 30],
        rtol=1e-12,
    )


def n_step_average(reward: np.ndarray, value: np.ndarray, discount: np.ndarray, lam: float) -> np.ndarray:
    """The λ-return as the weighted average of n-step returns (Sutton & Barto eq. 12.2, truncated at the
    horizon): R_t = (1 − λ)·Σ_{n=1}^{H−t−1} λ^{n−1}·G_t^{(n)} + λ^{H−t−1}·G_t^{(H−t)}, where
    G_t^{(n)} = Σ_{k<n} (Π_{j<k} γ_{t+j}) r_{t+k} + (Π_{j<n} γ_{t+j}) v_{t+n−1}."""
    horizon, batch = reward.shape
    out = np.zeros((horizon, batch))
    for t in range(horizon):
        left = horizon - t

        def g(n: int) -> np.ndarray:
            total, scale = np.zeros(batch), np.ones(batch)
            for k in range(n):
                total += scale * reward[t + k]
                scale = scale * discount[t + k]
            return total + scale * value[t + n - 1]

        out[t] = sum((1 - lam) * lam ** (n - 1) * g(n) for n in range(1, left)) + lam ** (left - 1) * g(left)
    return out


@pytest.mark.parametrize("lam", [0.0, 0.3, 0.95, 1.0])
def test_lambda_returns_are_the_average_of_n_step_returns(lam):
    rng = np.random.default_rng(0)
    horizon, batch = 6, 5
    reward, value = rng.normal(size=(horizon, batch)), rng.normal(size=(horizon, batch)) * 5
    discount = rng.uniform(0.5, 1.0, (horizon, batch))
    got = lambda_returns(torch.tensor(reward), torch.tensor(value), torch.tensor(discount), lam)
    np.testing.assert_allclose(got.numpy(), n_step_average(reward, value, discount, lam), rtol=1e-10, atol=1e-12)


# --- KL of the latent distributions ------------------------------------------------------------------


def gaussian_rssm(stoch: int = 3) -> RSSM:
    return RSSM(embed_dim=4, action_dim=2, deter=8, hidden=8, stoch=stoch, discrete=0)


def test_gaussian_kl_is_the_closed_form():
    """KL(N(m1, s1²) ‖ N(m2, s2²)) = log(s2/s1) + (s1² + (m1 − m2)²)/(2·s2²) − ½ per dimension, summed:
    (0, 1) ‖ (1, 2) = log 2 + 2/8 − ½ = 0.44315, (0, 1) ‖ (0, 1) = 0, (2, 0.5) ‖ (0, 1) = log 2 + 4.25/2 − ½."""
    rssm = gaussian_rssm()
    post = {"mean": torch.tensor([[0.0, 0.0, 2.0]]), "std": torch.tensor([[1.0, 1.0, 0.5]])}
    prior = {"mean": torch.tensor([[1.0, 0.0, 0.0]]), "std": torch.tensor([[2.0, 1.0, 1.0]])}
    expected = (math.log(2) + 0.25 - 0.5) + 0.0 + (math.log(2) + (0.25 + 4.0) / 2 - 0.5)
    assert float(rssm.kl(post, prior)[0]) == pytest.approx(expected, rel=1e-6)
    assert math.log(2) + 0.25 - 0.5 == pytest.approx(0.44315, abs=1e-5)
    # Random batches: torch's own Normal–Normal KL, summed over the latent dimensions.
    gen = torch.Generator().manual_seed(0)
    post = {"mean": torch.randn(7, 3, generator=gen), "std": torch.rand(7, 3, generator=gen) + 0.1}
    prior = {"mean": torch.randn(7, 3, generator=gen), "std": torch.rand(7, 3, generator=gen) + 0.1}
    normal = torch.distributions.Normal
    kl_divergence = torch.distributions.kl_divergence
    ref = kl_divergence(normal(post["mean"], post["std"]), normal(prior["mean"], prior["std"])).sum(-1)
    np.testing.assert_allclose(rssm.kl(post, prior).numpy(), ref.numpy(), rtol=1e-5)
    assert (rssm.kl(prior, post) != rssm.kl(post, prior)).any()  # the direction matters


def test_categorical_kl_is_the_closed_form():
    """Σ_k p_k·log(p_k/q_k) per categorical variable, summed over the variables: p = (½, ½), q = (¼, ¾)
    gives ½·log 2 + ½·log(2/3) = 0.14384; unnormalised logits are normalised first."""
    rssm = RSSM(embed_dim=4, action_dim=2, deter=8, hidden=8, stoch=2, discrete=2, unimix=0.0)
    p = torch.tensor([[[0.5, 0.5], [0.9, 0.1]]])
    q = torch.tensor([[[0.25, 0.75], [0.9, 0.1]]])
    post, prior = {"logits": p.log() + 3.0}, {"logits": q.log() - 1.0}
    assert float(rssm.kl(post, prior)[0]) == pytest.approx(0.5 * math.log(2) + 0.5 * math.log(2 / 3), rel=1e-5)
    assert 0.5 * math.log(2) + 0.5 * math.log(2 / 3) == pytest.approx(0.14384, abs=1e-5)
    gen = torch.Generator().manual_seed(1)
    post, prior = {"logits": torch.randn(5, 4, 6, generator=gen)}, {"logits": torch.randn(5, 4, 6, generator=gen)}
    categorical = torch.distributions.Categorical
    kl_divergence = torch.distributions.kl_divergence
    ref = kl_divergence(categorical(logits=post["logits"]), categorical(logits=prior["logits"])).sum(-1)
    np.testing.assert_allclose(rssm.kl(post, prior).numpy(), ref.numpy(), rtol=1e-5)


# --- KL balancing -----------------------------------------------------------------------------------


def closed_form_gradients(m1, s1, m2, s2):
    """∂KL/∂(m1, s1, m2, s2) of KL(N(m1, s1²) ‖ N(m2, s2²)), elementwise."""
    d = m1 - m2
    return d / s2**2, -1 / s1 + s1 / s2**2, -d / s2**2, 1 / s2 - (s1**2 + d**2) / s2**3


@pytest.mark.parametrize("balance", [0.8, 0.5, 0.0, 1.0])
def test_kl_balancing_splits_the_gradient_between_prior_and_posterior(balance):
    """Value: the batch-mean KL (free nats below it). Gradient: ``balance`` of ∂KL reaches the prior's
    parameters and 1 − balance the posterior's — each the closed form's, divided by the batch size."""
    rssm = gaussian_rssm(stoch=2)
    m1 = torch.tensor([[0.0, 1.0], [2.0, -1.0]], requires_grad=True)
    s1 = torch.tensor([[1.0, 0.5], [0.3, 2.0]], requires_grad=True)
    m2 = torch.tensor([[1.0, 0.0], [0.0, 0.5]], requires_grad=True)
    s2 = torch.tensor([[2.0, 1.0], [1.0, 0.7]], requires_grad=True)
    loss, value = rssm.kl_loss({"mean": m1, "std": s1}, {"mean": m2, "std": s2}, balance=balance, free=0.1)
    with torch.no_grad():
        per_dim = torch.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5
    kl_mean = float(per_dim.sum(-1).mean())
    assert kl_mean > 0.1  # above the free nats: the loss is the KL itself
    assert float(value.detach()) == pytest.approx(kl_mean, rel=1e-6)
    assert float(loss.detach()) == pytest.approx(kl_mean, rel=1e-6)
    loss.backward()
    g_m1, g_s1, g_m2, g_s2 = (g.detach() / 2 for g in closed_form_gradients(m1, s1, m2, s2))  # batch of 2
    for grad, want, share in (
        (m1.grad, g_m1, 1 - balance),
        (s1.grad, g_s1, 1 - balance),
        (m2.grad, g_m2, balance),
        (s2.grad, g_s2, balance),
    ):
        np.testing.assert_allclose(grad.numpy(), (share * want).numpy(), rtol=1e-5, atol=1e-7)


def test_free_nats_stop_the_gradient_below_them():
    """A batch-mean KL below ``free``: the loss is ``free`` and no gradient flows; above it, the KL with
    the balanced gradient."""
    rssm = gaussian_rssm(stoch=1)
    m1 = torch.tensor([[0.1]], requires_grad=True)
    s1 = torch.tensor([[1.0]], requires_grad=True)
    m2 = torch.zeros(1, 1, requires_grad=True)
    s2 = torch.ones(1, 1, requires_grad=True)
    loss, value = rssm.kl_loss({"mean": m1, "std": s1}, {"mean": m2, "std": s2}, balance=0.8, free=1.0)
    assert float(value.detach()) == pytest.approx(0.005, rel=1e-5)  # (0.1)²/2
    assert float(loss.detach()) == pytest.approx(1.0)
    loss.backward()
    for p in (m1, s1, m2, s2):
        assert p.grad is None or float(p.grad.abs().max()) == 0.0
    # KL 0.005 against free nats 0.001: the KL counts, with the balanced gradient 0.8 / 0.2 of ∂KL/∂m = ±0.1.
    m1.grad = m2.grad = None
    loss, _ = rssm.kl_loss({"mean": m1, "std": s1}, {"mean": m2, "std": s2}, balance=0.8, free=0.001)
    assert float(loss.detach()) == pytest.approx(0.005, rel=1e-5)
    loss.backward()
    assert float(m1.grad) == pytest.approx(0.2 * 0.1, rel=1e-5)
    assert float(m2.grad) == pytest.approx(-0.8 * 0.1, rel=1e-5)


def test_world_model_uses_the_configured_balance_and_free_nats(monkeypatch):
    """The world model's loss passes ``kl_balance`` and ``kl_free`` of its config to the KL term, scaled by
    ``kl_scale``, and logs the KL value itself as ``train/kl``."""
    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.agents.dreamer.config import tiny_config

    torch.set_num_threads(1)
    cfg = tiny_config("6p2z", kl_balance=0.65, kl_free=0.25, kl_scale=2.0, reward_source="head")
    agent = DreamerAgent(cfg, 20, 3, num_envs=1, seed=0)
    rng = np.random.default_rng(0)
    agent.replay.add_episode(
        rng.uniform(-1, 1, (21, 20)),
        rng.uniform(-1, 1, (20, 3)),
        -rng.uniform(0, 1, 20),
        np.r_[np.zeros(19, bool), True],
        stream=0,
    )
    seen = []
    real = RSSM.kl_loss

    def spy(self, post, prior, balance=0.8, free=1.0):
        seen.append((balance, free))
        out = real(self, post, prior, balance, free)
        seen.append(out)
        return out

    monkeypatch.setattr(RSSM, "kl_loss", spy)
    loss, _, metrics = agent.wm.loss(agent.sample_batch())
    (balance, free), (kl_loss, kl_value) = seen
    assert (balance, free) == (0.65, 0.25)
    metrics = {k: float(v.detach()) for k, v in metrics.items()}
    kl_loss, kl_value = float(kl_loss.detach()), float(kl_value.detach())
    assert metrics["train/kl"] == pytest.approx(kl_value) and metrics["train/kl_loss"] == pytest.approx(kl_loss)
    others = metrics["train/recon_loss"] + cfg.model.reward_loss_scale * metrics["train/reward_loss"]
    assert float(loss.detach()) == pytest.approx(others + 2.0 * kl_loss, rel=1e-5)


def test_reward_log_scale_learns_and_returns_the_log_domain_reward():
    """With ``reward_log_scale`` k the head regresses symlog(k·r), behaviour learning gets that value,
    and ``decode`` gives r back; with k = 0 the head returns r itself (symlog only inside)."""
    from cftool.agents.dreamer.config import tiny_config
    from cftool.agents.dreamer.networks import RewardHead, symlog
    from cftool.agents.dreamer.world_model import WorldModel

    torch.manual_seed(0)
    rewards = torch.tensor([-3.0, -0.5, -0.04, -0.004, 0.0, 100.0])
    feat = torch.eye(6)
    heads = {k: RewardHead(6, 16, 1, layer_norm=False, log_scale=k) for k in (0.0, 100.0)}
    for head in heads.values():
        opt = torch.optim.Adam(head.parameters(), lr=1e-2)
        for _ in range(1500):
            opt.zero_grad()
            head.loss(feat, rewards).mean().backward()
            opt.step()
    with torch.no_grad():
        log_domain = heads[100.0](feat)
        torch.testing.assert_close(log_domain, symlog(100.0 * rewards), atol=2e-3, rtol=0)
        torch.testing.assert_close(heads[100.0].decode(log_domain), rewards, atol=2e-3, rtol=2e-3)
        torch.testing.assert_close(heads[0.0](feat), rewards, atol=2e-2, rtol=2e-3)
    # near-tuned violations are far apart in the log domain, tiny in the reward itself
    gap = symlog(torch.tensor(-4.0)) - symlog(torch.tensor(-0.4))
    assert float(gap) < -1.0

    cfg = tiny_config("6p2z", reward_log_scale=100.0, reward_source="head").model
    model = WorldModel(40, 3, cfg)
    assert model.reward_head.log_scale == 100.0
    x = torch.randn(5, model.rssm.feat_dim)
    torch.testing.assert_close(model.reward(x), model.reward_head.net(x).squeeze(-1))
    with pytest.raises(ValueError, match="reward_log_scale"):
        tiny_config("6p2z", reward_log_scale=-1.0).validate()
