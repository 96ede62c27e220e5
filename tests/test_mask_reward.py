"""``model.reward_source = "masks"``: the environment's reward computed in torch from an observation
(:mod:`cftool.agents.dreamer.mask_reward`) — equal to the environment's own reward, differentiable
towards the masks, and used by the world model for imagined rewards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cftool.agents.dreamer.config import tiny_config
from cftool.agents.dreamer.mask_reward import MaskReward
from cftool.agents.dreamer.networks import symlog
from cftool.agents.dreamer.world_model import WorldModel
from cftool.envs.core import TuningCore
from cftool.spec import resolve_spec


def _rollout(spec, k: int = 16, seed: int = 100):
    """Two random steps, then two steps back towards θ* (some 6p2z instances end tuned): per step the
    measured response in the observation layout (float64, unclipped), the observation and the reward."""
    core = TuningCore(spec, num_envs=k)
    for i in range(k):
        core.seed(i, seed + i)
    core.reset()
    rng = np.random.default_rng(0)
    out = []
    for t in range(4):
        action = rng.uniform(-1, 1, (k, spec.n_screws)) if t < 2 else np.clip(-core.offsets, -1, 1)
        result = core.step(action)
        measured = np.ascontiguousarray(result.measured.stacked()).view(np.float64).reshape(k, -1)
        out.append((measured, result.obs, result.reward, result.terminated))
    return out


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_mask_reward_is_the_environments_reward(name):
    spec = resolve_spec(name)
    reward_of = MaskReward(spec)
    tuned = 0
    for measured, obs, reward, terminated in _rollout(spec):
        np.testing.assert_allclose(reward_of(torch.as_tensor(measured)).numpy(), reward, rtol=1e-9, atol=1e-9)
        # the float32, clipped observation the agent sees gives the same reward to float precision
        np.testing.assert_allclose(reward_of(torch.as_tensor(obs)).numpy(), reward, rtol=1e-4, atol=1e-5)
        tuned += int(terminated.sum())
        assert np.all(reward[terminated] == spec.episode.success_bonus)
    if name == "6p2z":
        assert tuned > 0  # the bonus branch was exercised


def test_mask_reward_gradient_moves_violating_points_towards_their_levels():
    spec = resolve_spec("6p2z")
    reward_of = MaskReward(spec)
    measured, *_ = _rollout(spec, k=4)[0]
    obs = torch.as_tensor(measured).requires_grad_(True)
    violation = reward_of.violation_db(obs)
    reward_of(obs).sum().backward()
    grad = obs.grad
    real, imag = reward_of.real_index, reward_of.imag_index
    # d reward / d|S|² through the real and imaginary parts: (g_re·re + g_im·im) / 2 = g_|S|²·|S|²
    d_power = (grad[:, real] * obs.detach()[:, real] + grad[:, imag] * obs.detach()[:, imag]) / 2
    violating = violation > 0
    assert violating.any() and (~violating).any()
    upper = reward_of.sign > 0
    # above an upper level the reward rises as |S| falls, below a lower level as it rises; met points: no pull
    assert torch.all(d_power[violating & upper] < 0) and torch.all(d_power[violating & ~upper] > 0)
    only_met = ~(violating.any(0))  # points that meet their level in every row, no other point at their index
    shared = torch.zeros(obs.shape[1], dtype=torch.bool)
    shared[real[~only_met]] = True
    free = only_met & ~shared[real]
    assert free.any() and torch.all(grad[:, real[free]] == 0)
    # one step along the gradient lowers the violation
    with torch.no_grad():
        stepped = obs + 1e-4 * grad / grad.norm(dim=1, keepdim=True)
    assert torch.all(reward_of.violation_db(stepped).sum(-1) < violation.sum(-1).detach())


def test_world_model_reads_imagined_rewards_through_the_masks():
    spec = resolve_spec("6p2z")
    cfg = tiny_config("6p2z", reward_source="masks")
    cfg.validate()
    with pytest.raises(ValueError, match="masks"):
        WorldModel(spec.obs_dim, spec.n_screws, cfg.model)
    with pytest.raises(ValueError, match="dim"):
        WorldModel(40, 3, cfg.model, MaskReward(spec))
    model = WorldModel(spec.obs_dim, spec.n_screws, cfg.model, MaskReward(spec))
    feat = torch.randn(5, model.rssm.feat_dim)
    with torch.no_grad():
        expected = MaskReward(spec)(model.decoder(feat)[0])
    torch.testing.assert_close(model.reward(feat), expected)
    assert not any("index" in k or "level" in k for k in model.state_dict())  # checkpoints are unchanged
    assert set(model.state_dict()) == set(
        WorldModel(spec.obs_dim, spec.n_screws, tiny_config("6p2z", reward_source="head").model).state_dict()
    )
    with pytest.raises(ValueError, match="reward_source"):
        tiny_config("6p2z", reward_source="decoder").validate()
    with pytest.raises(ValueError, match="reward_log_scale"):
        tiny_config("6p2z", reward_source="masks", reward_log_scale=10.0).validate()
    with pytest.raises(ValueError, match="excess_loss_scale"):
        tiny_config("6p2z", reward_source="margins", excess_loss_scale=-1.0).validate()
    with pytest.raises(ValueError, match="excess_floor_db"):
        tiny_config("6p2z", reward_source="margins", excess_floor_db=0.0).validate()


def _sequence_batch(spec, b: int = 2, length: int = 8) -> dict[str, torch.Tensor]:
    """A replay-shaped batch ``[b, length]`` of real transitions (random actions)."""
    core = TuningCore(spec, num_envs=b)
    for i in range(b):
        core.seed(i, 40 + i)
    obs0, _ = core.reset()
    rng = np.random.default_rng(1)
    obs, actions, rewards = [obs0], [np.zeros((b, spec.n_screws))], [np.zeros(b)]
    for _ in range(length - 1):
        a = rng.uniform(-0.3, 0.3, (b, spec.n_screws))
        result = core.step(a)
        obs.append(result.obs), actions.append(a), rewards.append(result.reward)
    first = np.zeros((b, length), bool)
    first[:, 0] = True
    as_t = lambda x: torch.as_tensor(np.stack(x, 1), dtype=torch.float32)  # noqa: E731
    return {
        "obs": as_t(obs),
        "action": as_t(actions),
        "reward": as_t(rewards),
        "is_first": torch.as_tensor(first),
        "is_terminal": torch.zeros(b, length, dtype=torch.bool),
    }


def test_margins_head_learns_the_excesses_and_gives_the_reward():
    """``reward_source = "margins"``: the world model's loss trains a head on each mask point's excess
    (10 dB units) and imagined rewards are the masks' reward of its prediction."""
    from cftool.agents.dreamer.world_model import EXCESS_UNIT_DB

    spec = resolve_spec("6p2z")
    reward_of = MaskReward(spec)
    torch.manual_seed(0)
    cfg = tiny_config("6p2z", reward_source="margins").model
    model = WorldModel(spec.obs_dim, spec.n_screws, cfg, reward_of)
    assert any(k.startswith("excess_head.") for k in model.state_dict())
    batch = _sequence_batch(spec)
    losses, maes = [], []
    for _ in range(150):
        _, metrics = model.update(batch)
        losses.append(metrics["train/excess_loss"])
        maes.append(metrics["train/mask_reward_mae"])
    assert losses[-1] < losses[0] / 5 and maes[-1] < maes[0] / 2
    feat = torch.randn(3, model.rssm.feat_dim)
    with torch.no_grad():
        expected = reward_of.reward_of_excess(EXCESS_UNIT_DB * model.excess_head(feat))
        torch.testing.assert_close(model.reward(feat), expected)
    # the loss is zero for the floored excesses (in 10 dB units), not for the raw ones
    excess = reward_of.excess_db(batch["obs"])
    assert float(excess.min()) < -cfg.excess_floor_db - 1  # some points lie far inside their masks

    class Fixed(torch.nn.Module):
        def __init__(self, value):
            super().__init__()
            self.value = value

        def forward(self, feat):
            return self.value

    for value, zero in ((excess.clamp(min=-cfg.excess_floor_db), True), (excess, False)):
        model.excess_head = Fixed(value / EXCESS_UNIT_DB)
        loss = float(model.loss(batch)[2]["train/excess_loss"])
        assert (loss < 1e-9) == zero, (loss, zero)
    # the tuned branch: predicted excesses all ≤ 0 give the success bonus
    assert float(reward_of.reward_of_excess(-torch.ones(reward_of.n_points))) == spec.episode.success_bonus


@pytest.mark.parametrize("source, terminates", [("masks", False), ("margins", False), ("head", True)])
def test_tiny_run_with_mask_rewards_trains_logs_and_resumes(source, terminates, tmp_path, monkeypatch):
    from cftool import tracking
    from cftool.training.dreamer import resume_dreamer, train_dreamer
    from cftool.spec import SPEC_DIR

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = tiny_config("6p2z", reward_source=source, success_terminates=terminates)
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    assert run.params["model.reward_source"] == source
    assert run.params["model.success_terminates"] == str(terminates).lower()
    from cftool.training.dreamer import ENTRY_POINTS

    description = ENTRY_POINTS.describe(cfg)[0]
    assert {"masks": "masks", "margins": "mask margins", "head": "Dreamer (decoder σ learned,"}[source] in description
    assert ("imagination ends at tuned states" in description) == terminates
    assert "mask" not in ENTRY_POINTS.describe(tiny_config("6p2z", reward_source="head"))[0]
    maes = [v for _, v in run.metric_history("train/mask_reward_mae")]
    if source == "head":  # the head's reward is logged as train/reward_mae; no second reading
        assert not maes
    else:
        assert maes and all(np.isfinite(maes)) and all(v > 0 for v in maes)
    assert all(np.isfinite([v for _, v in run.metric_history("train/imag_return")]))
    resumed = resume_dreamer(run.run_id, total_steps=80, tracking_uri=uri, progress=False)
    assert resumed.steps == 80 and resumed.updates == 2 + (80 - 20) // 5
    from cftool.training.dreamer import load_dreamer_policy

    policy = load_dreamer_policy(run.run_id, tracking_uri=uri)  # an evaluation load: the masks of the run's spec
    assert policy.wm.mask_reward is not None and policy.updates == resumed.updates
    from cftool.training.dreamer import CHECKPOINT_TAG, load_agent_file

    checkpoint = run.fetch(f"{run.tags[CHECKPOINT_TAG]}/agent.pt")  # a bare agent.pt: the spec beside its config
    from_file = load_agent_file(checkpoint)
    assert from_file.wm.mask_reward.n_points == policy.wm.mask_reward.n_points and from_file.updates == policy.updates


def test_success_terminates_ends_imagined_rollouts_at_states_read_as_tuned(monkeypatch):
    """With ``success_terminates`` the λ-returns get γ = 0 after every imagined state read as tuned
    (the environment ends the episode there), γ elsewhere; without it γ everywhere — for rewards read
    through the masks and for the reward head."""
    from cftool.agents.dreamer import behavior
    from cftool.agents.dreamer.agent import DreamerAgent

    spec = resolve_spec("6p2z")
    seen = {}
    real = behavior.lambda_returns

    def spy(reward, value, discount, lam):
        seen["discount"] = discount.detach().clone()
        return real(reward, value, discount, lam)

    monkeypatch.setattr(behavior, "lambda_returns", spy)
    for source, terminates in (("margins", True), ("margins", False), ("head", True)):
        cfg = tiny_config("6p2z", reward_source=source, success_terminates=terminates)
        cfg.validate()
        agent = DreamerAgent(cfg, spec.obs_dim, spec.n_screws, seed=0)
        pattern = {}

        real_reading = agent.wm.reward_and_tuned

        def reward_and_tuned(feat, pattern=pattern, real_reading=real_reading):
            pattern["mask"] = torch.rand(feat.shape[:-1]) < 0.3
            return real_reading(feat)[0], pattern["mask"]

        monkeypatch.setattr(agent.wm, "reward_and_tuned", reward_and_tuned)
        batch = _sequence_batch(spec, b=2, length=cfg.batch_length)
        agent.update(batch)
        gamma = cfg.model.discount
        expected = gamma * (~pattern["mask"]).float() if terminates else torch.full_like(seen["discount"], gamma)
        torch.testing.assert_close(seen["discount"], expected)
    # the real reading: all predicted excesses ≤ 0 is tuned, one point past its level is not
    model = WorldModel(
        spec.obs_dim, spec.n_screws, tiny_config("6p2z", reward_source="margins").model, MaskReward(spec)
    )
    feat = torch.randn(4, model.rssm.feat_dim)
    with torch.no_grad():
        model.excess_head[-1].weight.zero_()
        model.excess_head[-1].bias.fill_(-0.1)
        assert bool(model.tuned(feat).all())
        model.excess_head[-1].bias[5] = 0.1
        assert not bool(model.tuned(feat).any())
    # the reward head's reading: a predicted reward above half the success bonus (100) is tuned
    cfg = tiny_config("6p2z", success_terminates=True).model
    assert cfg.needs_masks and not tiny_config("6p2z").model.needs_masks
    model = WorldModel(spec.obs_dim, spec.n_screws, cfg, MaskReward(spec))
    assert model.excess_head is None and model.tuned(feat) is not None
    assert WorldModel(spec.obs_dim, spec.n_screws, tiny_config("6p2z").model).tuned(feat) is None
    with torch.no_grad():
        for reward, tuned in ((60.0, True), (40.0, False), (-0.01, False)):
            model.reward_head.net[-1].bias.fill_(float(symlog(torch.tensor(reward))))
            torch.testing.assert_close(model.reward(feat), torch.full((4,), reward))
            assert bool(model.tuned(feat).all()) is tuned and bool(model.tuned(feat).any()) is tuned


def test_mask_margin_tightens_the_imagined_masks():
    """``mask_margin_db = m``: a state reads as tuned, and earns the bonus, only with every predicted
    excess ≤ −m dB; a point inside its level by less than m is charged as a violation of the difference."""
    spec = resolve_spec("6p2z")
    mask_reward = MaskReward(spec)
    for margin, tuned in ((0.0, True), (0.5, True), (1.5, False)):
        cfg = tiny_config("6p2z", reward_source="margins", mask_margin_db=margin).model
        model = WorldModel(spec.obs_dim, spec.n_screws, cfg, mask_reward)
        feat = torch.randn(4, model.rssm.feat_dim)
        with torch.no_grad():
            model.excess_head[-1].weight.zero_()
            model.excess_head[-1].bias.fill_(-0.1)  # every point 1 dB inside its level
            reward, read = model.reward_and_tuned(feat)
        assert bool(read.all()) is tuned and bool(read.any()) is tuned
        expected = mask_reward.success_bonus if tuned else -mask_reward.reward_scale * mask_reward.n_points * 0.5
        torch.testing.assert_close(reward, torch.full((4,), expected))
    with pytest.raises(ValueError, match="mask_margin_db must be >= 0"):
        tiny_config("6p2z", reward_source="margins", mask_margin_db=-1.0).validate()
    with pytest.raises(ValueError, match="reward_source 'margins'"):
        tiny_config("6p2z", mask_margin_db=1.0).validate()
    with pytest.raises(ValueError, match="below excess_floor_db"):
        tiny_config("6p2z", reward_source="margins", mask_margin_db=3.0).validate()
    tiny_config("6p2z", reward_source="masks", mask_margin_db=3.0).validate()  # no floor on the decoded reading
    from cftool.training.dreamer import ENTRY_POINTS

    described = ENTRY_POINTS.describe(tiny_config("6p2z", reward_source="margins", mask_margin_db=1.5))[0]
    assert "rewards from learned mask margins 1.5 dB inside their levels" in described


@pytest.mark.parametrize("source, terminates", [("margins", False), ("head", True)])
def test_world_model_logs_its_tuned_reading_against_the_envs_success(source, terminates):
    """``train/tuned_false_rate`` / ``train/tuned_missed_rate``: the share of replay rows the model
    reads as tuned that the environment did not reward as tuned, and the reverse."""
    spec = resolve_spec("6p2z")
    cfg = tiny_config("6p2z", reward_source=source, success_terminates=terminates).model
    model = WorldModel(spec.obs_dim, spec.n_screws, cfg, MaskReward(spec))
    batch = _sequence_batch(spec, b=2, length=8)
    batch["reward"][0, 3:] = spec.episode.success_bonus  # rows 3… of sequence 0: tuned, 5 of the 14 scored rows
    with torch.no_grad():
        if source == "margins":  # everything read as tuned
            model.excess_head[-1].weight.zero_()
            model.excess_head[-1].bias.fill_(-0.1)
        else:  # nothing read as tuned
            model.reward_head.net[-1].weight.zero_()
            model.reward_head.net[-1].bias.fill_(float(symlog(torch.tensor(-1.0))))
        metrics = model.loss(batch)[2]
    false, missed = float(metrics["train/tuned_false_rate"]), float(metrics["train/tuned_missed_rate"])
    if source == "margins":
        assert (false, missed) == pytest.approx((9 / 14, 0.0))
    else:
        assert (false, missed) == pytest.approx((0.0, 5 / 14))
    plain = WorldModel(spec.obs_dim, spec.n_screws, tiny_config("6p2z").model)
    assert "train/tuned_false_rate" not in plain.loss(batch)[2]
