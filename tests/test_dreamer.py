"""Dreamer: shapes, the learned-σ Gaussian NLL, σ bounds, a tiny tracked run, checkpoints and resume."""

from __future__ import annotations

import json
import math
import signal

import numpy as np
import pytest
import torch

from cftool.agents.dreamer.agent import DreamerAgent
from cftool.agents.dreamer.config import default_config, parse_decoder_std, tiny_config
from cftool.agents.dreamer.networks import Decoder, gaussian_nll
from cftool.agents.dreamer.replay import SequenceReplay
from cftool.spec import SPEC_DIR, resolve_spec

OBS, ACT = 808, 13


def _agent(**overrides) -> DreamerAgent:
    torch.set_num_threads(1)
    cfg = tiny_config("6p2z", **overrides)
    agent = DreamerAgent(cfg, OBS, ACT, num_envs=1, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(2):
        t = 20
        agent.replay.add_episode(
            rng.uniform(-1, 1, (t + 1, OBS)),
            rng.uniform(-1, 1, (t, ACT)),
            -rng.uniform(0, 10, t),
            np.r_[np.zeros(t - 1, bool), True],
            stream=0,
        )
    return agent


@pytest.mark.parametrize("discrete", [4, 0])
def test_shapes_through_world_model_and_imagination(discrete):
    agent = _agent(discrete=discrete)
    cfg, m = agent.config, agent.config.model
    batch = agent.sample_batch()
    b, length = cfg.batch_size, cfg.batch_length
    assert batch["obs"].shape == (b, length, OBS) and batch["action"].shape == (b, length, ACT)
    loss, post, metrics = agent.wm.loss(batch)
    stoch_dim = m.stoch * m.discrete if m.discrete else m.stoch
    assert post["deter"].shape == (b, length, m.deter)
    assert post["stoch"].shape == (b, length, stoch_dim)
    feat = agent.wm.rssm.feat(post)
    assert feat.shape == (b, length, m.deter + stoch_dim)
    mean, std = agent.wm.decoder(feat)
    assert mean.shape == std.shape == (b, length, OBS)
    assert agent.wm.reward(feat).shape == (b, length)
    assert loss.ndim == 0 and torch.isfinite(loss)
    start = {k: post[k].reshape(-1, post[k].shape[-1]).detach() for k in ("deter", "stoch")}
    feats, log_probs, entropies, actions, means = agent.ac.imagine(agent.wm, start, m.horizon)
    n = b * length
    assert feats.shape == (m.horizon + 1, n, m.deter + stoch_dim)
    assert log_probs.shape == entropies.shape == (m.horizon, n)
    assert actions.shape == means.shape == (m.horizon, n, ACT) and actions.abs().max() <= 1
    # One update: its metrics are the losses of the batch before the step (the same latent samples), and
    # it moves the world model, the actor and the critic.
    modules = {"world model": agent.wm, "actor": agent.ac.actor, "critic": agent.ac.critic}
    before = {name: [p.detach().clone() for p in module.parameters()] for name, module in modules.items()}
    torch.manual_seed(7)
    with torch.no_grad():
        _, _, losses = agent.wm.loss(batch)
    torch.manual_seed(7)
    metrics = agent.update(batch)
    for key in ("train/recon_nll", "train/reward_loss", "train/kl", "train/model_loss"):
        assert metrics[key] == pytest.approx(float(losses[key]), rel=1e-6), key
    for name, module in modules.items():
        assert any(not torch.equal(a, b) for a, b in zip(before[name], module.parameters())), f"{name} unchanged"
    assert agent.updates == 1 and math.isfinite(metrics["train/actor_loss"] + metrics["train/critic_loss"])
    # the Policy protocol: K filters at once, recurrent state carried, reset at episode starts
    obs = np.random.default_rng(1).uniform(-1, 1, (5, OBS)).astype(np.float32)
    actions, state = agent.predict(obs, None, np.ones(5, bool), deterministic=True)
    assert actions.shape == (5, ACT) and actions.dtype == np.float32 and np.abs(actions).max() <= 1
    again, state2 = agent.predict(obs, state, np.zeros(5, bool))
    assert again.shape == (5, ACT) and state2[0]["deter"].shape == (5, m.deter)
    fresh, _ = agent.predict(obs, state2, np.ones(5, bool))
    np.testing.assert_allclose(fresh, actions, atol=1e-6)  # episode_start resets the recurrent state


def test_learned_sigma_loss_is_the_closed_form_gaussian_nll():
    x, mu, sigma = 0.5, 0.2, 0.1
    closed = 0.5 * ((x - mu) / sigma) ** 2 + math.log(sigma) + 0.5 * math.log(2 * math.pi)  # 4.5 - 2.3026 + 0.9189
    assert closed == pytest.approx(3.1163, abs=1e-4)
    dims = 7
    got = gaussian_nll(torch.full((dims,), x), torch.full((dims,), mu), torch.full((dims,), sigma))
    assert float(got) == pytest.approx(dims * closed, rel=1e-6)
    # The decoder itself: weights zero, biases set so that mean = μ and σ = 0.1 everywhere.
    dec = Decoder(feat_dim=3, obs_dim=dims, units=4, layers=1, std="learned", min_std=1e-3, max_std=1.0, init_std=sigma)
    torch.nn.init.zeros_(dec.mean.weight)
    torch.nn.init.constant_(dec.mean.bias, mu)
    nll, mean, std = dec.nll(torch.randn(2, 3), torch.full((2, dims), x))
    np.testing.assert_allclose(std.detach().numpy(), sigma, rtol=1e-5)
    np.testing.assert_allclose(nll.detach().numpy(), dims * closed, rtol=1e-5)
    ref = -torch.distributions.Normal(mean, std).log_prob(torch.full((2, dims), x)).sum(-1)
    np.testing.assert_allclose(nll.detach().numpy(), ref.detach().numpy(), rtol=1e-5)
    # The training loss: the NLL itself with beta = 0; β-NLL weights each dimension by σ^{2β}.
    loss0, nll0, _, _ = dec.loss(torch.randn(2, 3), torch.full((2, dims), x))
    np.testing.assert_allclose(loss0.detach().numpy(), dims * closed, rtol=1e-5)
    dec.beta = 0.5
    loss_b, nll_b, _, _ = dec.loss(torch.randn(2, 3), torch.full((2, dims), x))
    np.testing.assert_allclose(nll_b.detach().numpy(), dims * closed, rtol=1e-5)
    np.testing.assert_allclose(loss_b.detach().numpy(), dims * sigma * closed, rtol=1e-5)
    # A fixed σ = 1 is the original Dreamer's unit-variance decoder.
    fixed = Decoder(3, dims, 4, 1, std=1.0)
    nll1, mean1, std1 = fixed.nll(torch.randn(2, 3), torch.zeros(2, dims))
    assert torch.all(std1 == 1.0)
    np.testing.assert_allclose(
        nll1.detach().numpy(), (0.5 * mean1**2 + 0.5 * math.log(2 * math.pi)).sum(-1).detach().numpy(), rtol=1e-5
    )


def test_sigma_stays_inside_its_bounds():
    lo, hi = 1e-3, 1.0
    dec = Decoder(feat_dim=5, obs_dim=11, units=8, layers=1, std="learned", min_std=lo, max_std=hi, init_std=0.3)
    for scale in (1.0, 1e3, 1e6):
        with torch.no_grad():
            dec.std_head.weight.normal_(0, scale)
            dec.std_head.bias.normal_(0, scale)
        with torch.no_grad():
            _, std = dec(torch.randn(64, 5) * scale)
        assert float(std.min()) >= lo * (1 - 1e-5) and float(std.max()) <= hi * (1 + 1e-5)
    with torch.no_grad():
        dec.std_head.weight.zero_()
        dec.std_head.bias.fill_(-1e4)
    assert float(dec(torch.randn(3, 5))[1].max().detach()) == pytest.approx(lo, rel=1e-4)
    # Gradient descent on the NLL of perfectly reconstructed data drives σ to the floor, not below.
    dec = Decoder(5, 11, 8, 1, std="learned", min_std=lo, max_std=hi, init_std=0.3)
    opt = torch.optim.Adam(dec.parameters(), lr=0.05)
    feat = torch.randn(32, 5)
    target = torch.zeros(32, 11)
    for _ in range(300):
        nll, _, _ = dec.nll(feat, target)
        opt.zero_grad()
        nll.mean().backward()
        opt.step()
    with torch.no_grad():
        _, std = dec(feat)
    assert float(std.min()) >= lo * (1 - 1e-5) and float(std.mean()) < 0.05


def test_mean_penalty_frees_a_saturated_actor():
    from cftool.agents.dreamer.behavior import mean_penalty

    mean = torch.tensor([[0.5, -1.5, 2.5, -4.0]])
    assert float(mean_penalty(mean, 1.5)) == pytest.approx(1.0**2 + 2.5**2)
    assert float(mean_penalty(mean, 5.0)) == 0.0
    # One screw's pre-tanh mean pushed deep into the tail (the measured pinned-screw actor): without
    # the penalty its gradient is ~0 and it stays there; with it, updates bring it back.
    results = {}
    for reg in (0.0, 1.0):
        agent = _agent(actor_mean_reg=reg, actor_action_cost=0.0, actor_target_entropy=None)
        last = agent.ac.actor.net[-1]
        with torch.no_grad():
            last.bias[0] = 8.0  # action dimension 0's mean
        agent.ac.actor_opt = torch.optim.Adam(agent.ac.actor.parameters(), lr=0.2)
        for _ in range(40):
            metrics = agent.update()
        with torch.no_grad():
            _, post, _ = agent.wm.loss(agent.sample_batch())
            mean, _ = agent.ac.actor.dist(agent.wm.rssm.feat(post))
        results[reg] = float(mean[..., 0].mean())
        # The share of pre-tanh means beyond |μ| = 3 over (horizon, starts, screws): without the penalty at least
        # screw 0's (1 of 13) stays there, with it none does.
        saturated = metrics["train/actor_saturated"]
        assert "train/actor_mean_abs" in metrics
        assert saturated >= 1 / ACT if reg == 0.0 else saturated == 0.0, saturated
    assert results[1.0] < 4.0 < results[0.0]


def test_action_cost_shrinks_the_actors_pushes():
    # An actor that pushes screw 0 at +tanh(1) every step: the control cost alone brings it back,
    # without it the push stays (the tiny model's reward gives it no reason to change).
    pushes = {}
    for cost in (0.0, 1.0):
        agent = _agent(actor_action_cost=cost, actor_mean_reg=0.0, actor_target_entropy=None)
        last = agent.ac.actor.net[-1]
        with torch.no_grad():
            last.bias[0] = 1.0
        agent.ac.actor_opt = torch.optim.Adam(agent.ac.actor.parameters(), lr=0.05)
        for _ in range(40):
            agent.update()
        with torch.no_grad():
            _, post, _ = agent.wm.loss(agent.sample_batch())
            mean, _ = agent.ac.actor.dist(agent.wm.rssm.feat(post))
        pushes[cost] = float(torch.tanh(mean[..., 0]).abs().mean())
    assert pushes[1.0] < 0.2 < 0.5 < pushes[0.0]
    with pytest.raises(ValueError, match="actor_action_cost"):
        tiny_config(actor_action_cost=-1.0).validate()


def test_automatic_entropy_coefficient_tracks_its_target():
    # α (SAC's rule) grows while the policy is more certain than the target and shrinks while it is
    # less: a near-deterministic actor (pre-tanh σ 0.06) against a broad one (σ 1.9), target −1 a dimension.
    alphas = {}
    for std in (0.06, 1.9):
        agent = _agent(actor_target_entropy=-1.0, actor_init_std=std, alpha_lr=0.05)
        for _ in range(10):
            metrics = agent.update()
        alphas[std] = metrics["train/actor_alpha"]
        state = agent.state_dict()
        assert "alpha_opt" in state and "log_alpha" in str(list(state["actor_critic"]))
    assert alphas[0.06] > 1.3 and alphas[1.9] < 0.7
    fixed = _agent(actor_target_entropy=None).update()
    assert "train/actor_alpha" not in fixed


def test_parse_decoder_std_and_defaults():
    assert (
        parse_decoder_std("learned") == "learned"
        and parse_decoder_std("1.0") == 1.0
        and parse_decoder_std(0.01) == 0.01
    )
    with pytest.raises(ValueError):
        parse_decoder_std("wide")
    with pytest.raises(ValueError):
        parse_decoder_std("0")
    assert default_config("6p2z").total_steps == 32_000 and default_config("8p4z").total_steps == 100_000
    assert default_config("6p2z").model.decoder_std == "learned" and not default_config("6p2z").model.termination_head
    assert default_config("6p2z", model=None).variant == "learned"


def test_one_default_for_every_filter_and_explicit_settings_win():
    """Every filter gets the 6p2z recipe (margins with a 1 dB margin, imagination ending at tuned states,
    one update every step — ratio 512 —, evaluation planning with 16 candidates, bfloat16 products);
    only the schedule follows the screw count (cftool/configs/dreamer.yaml's spec_rules)."""
    from cftool.agents.dreamer.config import ModelConfig

    for name in ("6p2z", "8p4z", "examples/custom_filter.yaml"):
        config = default_config(name)
        assert (config.replay_ratio, config.train_every, config.train_ratio, config.plan_candidates) == (
            512.0,
            1,
            None,
            16,
        )
        m = config.model
        assert (m.reward_source, m.mask_margin_db, m.success_terminates, m.compute_dtype) == (
            "margins",
            1.0,
            True,
            "bfloat16",
        )
        config.validate()
    assert (
        default_config("8p4z").total_steps == 100_000
        and default_config("examples/custom_filter.yaml").total_steps == 32_000
    )
    assert default_config("6p2z", train_every=5).replay_ratio == 102.4  # an explicit value wins
    given = ModelConfig()
    assert default_config("6p2z", model=given).model is given and given.reward_source == "head"
    assert ModelConfig().reward_source == "head" and not ModelConfig().success_terminates  # old config.json's meaning


def test_replay_rows_windows_and_chunks():
    replay = SequenceReplay(3, 2, num_envs=2)
    obs = np.zeros((2, 3), np.float32)
    replay.add_first(obs)
    for t in range(1, 6):
        o = np.full((2, 3), t, np.float32)
        term = np.array([t == 3, False])
        final = np.array([o[0] + 100, None], dtype=object) if t == 3 else None
        if t == 3:
            o = o.copy()
            o[0] = -1  # env 0 was reset: the next episode's first observation
        replay.add_step(o, np.full((2, 2), t, np.float32), np.array([-t, -t], float), term, np.zeros(2, bool), final)
    assert replay.sizes() == [7, 6]
    s0 = replay.streams[0].view()
    np.testing.assert_array_equal(s0["is_first"], [1, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(s0["is_terminal"], [0, 0, 0, 1, 0, 0, 0])
    assert s0["obs"][3, 0] == 103 and s0["obs"][4, 0] == -1 and s0["action"][4].sum() == 0 and s0["reward"][3] == -3
    batch = replay.sample(8, 4, np.random.default_rng(0))
    assert batch["obs"].shape == (8, 4, 3) and batch["is_first"].shape == (8, 4)
    chunk1 = replay.chunk_since([0, 0])
    sizes1 = replay.sizes()
    replay.add_step(
        np.ones((2, 3), np.float32), np.ones((2, 2), np.float32), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool)
    )
    chunk2 = replay.chunk_since(sizes1)
    rebuilt = SequenceReplay(3, 2, num_envs=2)
    rebuilt.load_chunks([chunk1, chunk2])
    assert rebuilt.sizes() == replay.sizes()
    np.testing.assert_array_equal(rebuilt.streams[1].view()["obs"], replay.streams[1].view()["obs"])
    cut = SequenceReplay(3, 2, num_envs=2)
    cut.load_chunks([chunk1, chunk2], sizes1)
    assert cut.sizes() == sizes1


def _metric_steps(run, key):
    return [s for s, _ in run.metric_history(key)]


EVERY_METRIC = [
    "train/recon_nll",
    "train/reward_loss",
    "train/kl",
    "train/actor_loss",
    "train/critic_loss",
    "train/decoder_std_mean",
    "train/decoder_std_min",
    "train/decoder_std_max",
    "time/updates_per_second",
    "time/steps_per_second",
    "eval/success_rate",
    "eval/success_ci_low",
    "eval/success_ci_high",
    "eval/mean_return",
    "eval/mean_steps",
    "train/imag_return",
]


def test_tiny_run_logs_every_metric_and_resumes_with_the_same_step_counter(tmp_path, monkeypatch):
    from cftool import tracking
    from cftool.training.dreamer import CHECKPOINT_STEP_TAG, resume_dreamer, train_dreamer

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = tiny_config("6p2z")  # 2 envs, 60 steps, prefill 20, pretrain 2, an update every 5 steps
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    assert result.steps == 60 and not result.interrupted
    assert result.updates == 2 + (60 - 20) // 5
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    for key in EVERY_METRIC:
        assert run.metric_history(key), f"{key} was not logged"
    assert _metric_steps(run, "eval/success_rate") == [30, 60]  # step = env steps
    assert _metric_steps(run, "train/recon_nll")[-1] == 60
    # σ starts at decoder_init_std in every dimension (zero std-head weights) and spreads out as it learns:
    # each log's min and max bracket it, the mean stays near it, and the spread has grown by the last log.
    stds = {k: [v for _, v in run.metric_history(f"train/decoder_std_{k}")] for k in ("min", "mean", "max")}
    init = cfg.model.decoder_init_std
    assert all(lo < init < hi and lo < mean < hi for lo, mean, hi in zip(stds["min"], stds["mean"], stds["max"]))
    assert max(abs(mean - init) for mean in stds["mean"]) < 0.02
    assert stds["max"][-1] - stds["min"][-1] > stds["max"][0] - stds["min"][0] > 0
    params = run.params
    assert params["model.decoder_std"] == "learned" and params["total_steps"] == "60" and params["train_every"] == "5"
    tags = run.tags
    assert tags["algorithm"] == "dreamer" and tags["variant"] == "learned" and tags[CHECKPOINT_STEP_TAG] == "60"
    assert run.get().info.status == "FINISHED"

    resumed = resume_dreamer(run.name, total_steps=100, filter_name="6p2z", tracking_uri=uri, progress=False)
    assert resumed.run_id == result.run_id
    assert resumed.steps == 100 and resumed.updates == 2 + (100 - 20) // 5  # the counters carried on
    assert _metric_steps(run, "eval/success_rate") == [30, 60, 90, 100]
    steps = _metric_steps(run, "train/recon_nll")
    assert steps == sorted(steps) and steps[-1] == 100 and 70 in steps
    assert run.tags[CHECKPOINT_STEP_TAG] == "100"
    state = json.loads(run.fetch("checkpoints/step-000000100/state.json").read_text())
    assert (
        state["step"] == 100 and state["segment"] == 1 and len(state["chunks"]) == 4
    )  # a checkpoint at every evaluation
    with pytest.raises(ValueError, match="already at step"):
        resume_dreamer(run.run_id, tracking_uri=uri, progress=False)

    from cftool.training.dreamer import load_dreamer_policy
    from cftool.evaluation import evaluate_policy

    policy = load_dreamer_policy(run.run_id, tracking_uri=uri)
    assert policy.updates == resumed.updates
    # The checkpoint is the agent evaluated at step 100: the same evaluation gives the logged numbers.
    ev = evaluate_policy(policy, resolve_spec("6p2z"), n=cfg.eval_n, seed=cfg.eval_seed, num_envs=cfg.eval_num_envs)
    assert ev.n == cfg.eval_n == 4
    for key, value in ev.metrics().items():
        step, logged = run.metric_history(key)[-1]
        assert step == 100 and logged == pytest.approx(value, rel=1e-6, nan_ok=True), key


def test_ctrl_c_checkpoints_and_resume_continues(tmp_path, monkeypatch):
    from cftool import tracking
    from cftool.training import dreamer as dtrain

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    real_update = DreamerAgent.update

    def update_then_interrupt(self, batch=None):
        out = real_update(self, batch)
        if self.updates == 4:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C: the handler asks to stop
        return out

    monkeypatch.setattr(DreamerAgent, "update", update_then_interrupt)
    cfg = tiny_config("6p2z", total_steps=80)
    result = dtrain.train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    assert result.interrupted and result.steps < 80
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    assert run.get().info.status == "KILLED" and run.tags[dtrain.CHECKPOINT_STEP_TAG] == str(result.steps)
    monkeypatch.setattr(DreamerAgent, "update", real_update)
    resumed = dtrain.resume_dreamer(result.run_id, tracking_uri=uri, progress=False)
    assert resumed.steps == 80 and not resumed.interrupted and resumed.updates == 2 + (80 - 20) // 5


def test_dataset_warm_start(tmp_path):
    from cftool.collect import collect

    spec = resolve_spec("6p2z")
    collect(spec, "random", 3, "cftool/dreamer-test-v0", root=tmp_path, num_envs=3, seed=0)
    replay = SequenceReplay(spec.obs_dim, spec.n_screws, num_envs=1)
    episodes, steps = replay.add_dataset("cftool/dreamer-test-v0", tmp_path)
    assert episodes == 3 and steps == replay.rows - 3 and len(replay.streams) == 2
    rows = replay.streams[1].view()
    assert rows["is_first"].sum() == 3 and rows["is_last"].sum() == 3
    assert replay.sample(2, 8, np.random.default_rng(0))["obs"].shape == (2, 8, spec.obs_dim)


def test_cli_rejects_bad_options():
    from typer.testing import CliRunner

    from cftool.cli import app

    runner = CliRunner()
    out = runner.invoke(app, ["train-dreamer", "--filter", "6p2z", "--decoder-std", "wide"])
    assert out.exit_code == 2 and "decoder-std" in out.output
    out = runner.invoke(app, ["train-dreamer", "--resume", "x", "--spec", "examples/no-such-spec.yaml"])
    assert out.exit_code == 2 and "no such spec file" in out.output  # checked before the run is looked up
    out = runner.invoke(app, ["train-dreamer", "--filter", "6p2z", "--set", "model.compute_dtype=float16"])
    assert out.exit_code == 2 and "compute_dtype must be 'float32' or 'bfloat16'" in out.output


def test_a_bfloat16_run_says_so_and_warns_where_the_cpu_emulates_it(tmp_path, monkeypatch, capsys):
    from cftool import hardware, tracking
    from cftool.training import dreamer as dtrain

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setattr(hardware, "native_bfloat16", lambda: False)
    cfg = tiny_config("6p2z", compute_dtype="bfloat16", total_steps=30, eval_every=30)
    result = dtrain.train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    out = " ".join(capsys.readouterr().err.split())  # the run's console is stderr
    assert "bfloat16 products" in out and "no native bfloat16 products" in out
    assert "--set model.compute_dtype=float32" in out
    assert tracking.find_run(result.run_id, tracking_uri=uri).params["model.compute_dtype"] == "bfloat16"
    monkeypatch.setattr(hardware, "native_bfloat16", lambda: True)
    dtrain.train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    assert "no native bfloat16" not in capsys.readouterr().err


def test_agent_pins_torch_threads_that_numba_resets():
    agent = _agent()
    agent.threads = 1
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)  # what numba's parallel simulator kernel leaves behind
        agent.predict(np.zeros((2, OBS), np.float32))
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        agent.update()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_per_filter_mode_actions_for_collection():
    """``predict(deterministic=mask)``: the policy's mode where the mask is true, a sample elsewhere,
    from the same sampled latents as a plain stochastic call."""
    agent = DreamerAgent(tiny_config("6p2z"), 808, 13, seed=0)
    obs = np.random.default_rng(0).uniform(-1, 1, (3, 808)).astype(np.float32)
    torch.manual_seed(5)
    sampled, _ = agent.predict(obs, deterministic=False)
    torch.manual_seed(5)
    mixed, (post, _) = agent.predict(obs, deterministic=np.array([True, False, True]))
    with torch.no_grad():
        mode = agent.ac.actor(agent.wm.rssm.feat(post), deterministic=True).numpy()
    np.testing.assert_allclose(mixed[[0, 2]], mode[[0, 2]], rtol=1e-6)
    np.testing.assert_allclose(mixed[1], sampled[1], rtol=1e-6)
    assert not np.allclose(mixed[0], sampled[0])


def test_collect_mode_fraction_acts_with_the_mode_in_that_share_of_episodes(tmp_path, monkeypatch):
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    calls = []
    real = DreamerAgent.predict

    def spy(self, obs, state=None, episode_start=None, deterministic=True, noise=0.0):
        calls.append(deterministic)
        return real(self, obs, state, episode_start, deterministic, noise)

    monkeypatch.setattr(DreamerAgent, "predict", spy)
    cfg = tiny_config("6p2z", collect_mode_fraction=1.0, total_steps=220, eval_every=220)  # an episode each
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    collected = [d for d in calls if not isinstance(d, bool)]  # the evaluation passes a plain bool
    assert collected and all(np.all(d) for d in collected)
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    (_, modal), (_, episodes) = (
        run.metric_history("rollout/mode_episodes")[-1],
        run.metric_history("rollout/episodes")[-1],
    )
    assert modal == episodes > 0
    with pytest.raises(ValueError, match="collect_mode_fraction"):
        tiny_config("6p2z", collect_mode_fraction=1.5).validate()


def test_planning_acts_with_the_candidate_one_imagined_step_values_most():
    """``plan_candidates`` > 1: the deterministic action is, per filter, the candidate (the actor's mode,
    then tanh(μ + noise·σ·ε) draws from ``PLAN_SEED``) with the largest r(s') − c‖a‖² + γ·v(s') under the
    prior's mode; a new rollout repeats the draws; stochastic acting and ``plan_candidates=1`` are the
    actor's own."""
    from cftool.agents.dreamer.agent import PLAN_SEED

    obs = np.random.default_rng(0).uniform(-1, 1, (3, OBS)).astype(np.float32)
    plain = DreamerAgent(tiny_config("6p2z"), OBS, ACT, seed=0)
    planning = tiny_config("6p2z", plan_candidates=6, plan_noise=0.5)
    planning.model.actor_action_cost = (
        0.0  # the untrained critic's values, not the cost, decide (the mode's |a| is least)
    )
    planner = DreamerAgent(planning, OBS, ACT, seed=0)
    torch.manual_seed(1)
    with torch.no_grad():  # the heads start at zero output: give them values that differ between states
        for p in (*plain.ac.critic.parameters(), *plain.wm.reward_head.parameters()):
            p.normal_(0.0, 0.3)
    planner.wm.load_state_dict(plain.wm.state_dict())
    planner.ac.load_state_dict(plain.ac.state_dict())
    mode, (post, _) = plain.predict(obs, deterministic=True)
    chosen, _ = planner.predict(obs, deterministic=True)
    again, state = planner.predict(obs, deterministic=True)
    np.testing.assert_array_equal(chosen, again)  # a new rollout (state None): the same draws
    later, _ = planner.predict(obs, state, np.zeros(3, bool), deterministic=True)
    assert not np.array_equal(later, chosen)  # within a rollout the draws go on

    cfg, wm, ac = planner.config.model, planner.wm, planner.ac
    with torch.no_grad():
        mean, std = ac.actor.dist(wm.rssm.feat(post))
        eps = torch.randn(6, 3, ACT, generator=torch.Generator().manual_seed(PLAN_SEED))
        eps[0] = 0
        candidates = torch.tanh(mean + 0.5 * std * eps)
        scores = []
        for a in candidates:  # one candidate at a time, from the definition
            feat = wm.rssm.feat(wm.rssm.img_step({"deter": post["deter"], "stoch": post["stoch"]}, a, sample=False))
            r = wm.reward(feat) - cfg.actor_action_cost * a.square().sum(-1)
            scores.append(r + cfg.discount * ac.critic.value(feat))
        scores = torch.stack(scores)  # [6, 3]
    np.testing.assert_allclose(candidates[0].numpy(), mode, rtol=1e-6)
    best = scores.argmax(0)
    np.testing.assert_allclose(chosen, candidates[best, torch.arange(3)].numpy(), rtol=1e-5, atol=1e-6)
    assert (scores.max(0).values >= scores[0]).all() and (best > 0).any()  # some filter gains over the mode

    torch.manual_seed(3)
    sampled_plain, _ = plain.predict(obs, deterministic=False)
    torch.manual_seed(3)
    sampled_planner, _ = planner.predict(obs, deterministic=False)
    np.testing.assert_array_equal(sampled_plain, sampled_planner)  # training collection is unchanged
    for bad in ({"plan_candidates": 0}, {"plan_noise": 0.0}):
        with pytest.raises(ValueError, match="plan_candidates"):
            tiny_config("6p2z", **bad).validate()


def test_planning_evaluation_repeats_and_reads_tuned_states_as_ends(monkeypatch):
    """An evaluation with planning gives the same numbers twice; with ``success_terminates`` a
    candidate leading to a state read as tuned is worth its reward alone (no value after it)."""
    from cftool.evaluation import evaluate_policy

    spec = resolve_spec("6p2z")
    cfg = tiny_config("6p2z", plan_candidates=4)
    cfg.model.reward_source, cfg.model.success_terminates = "margins", True
    agent = DreamerAgent(cfg, spec.obs_dim, spec.n_screws, seed=0, spec=spec)
    first = evaluate_policy(agent, spec, n=6, num_envs=3)
    second = evaluate_policy(agent, spec, n=6, num_envs=3)
    assert first.success_rate == second.success_rate and np.array_equal(first.returns, second.returns)

    post = agent.wm.rssm.initial(2)
    big = torch.full((8,), 1e6)
    monkeypatch.setattr(agent.ac.critic, "value", lambda feat: big[: feat.shape[0]])
    calls = []

    def reward_and_tuned(feat):  # candidate 0 of each state leads to a tuned state, the rest do not
        n = feat.shape[0]
        tuned = torch.zeros(n, dtype=torch.bool)
        tuned[:2] = True
        calls.append(n)
        return torch.where(tuned, torch.tensor(100.0), torch.tensor(-1.0)), tuned

    monkeypatch.setattr(agent.wm, "reward_and_tuned", reward_and_tuned)
    mean, _ = agent.ac.actor.dist(agent.wm.rssm.feat(post))
    action = agent.ac.plan(agent.wm, post, 4, 0.3, torch.Generator().manual_seed(0))
    assert calls == [8]
    assert not torch.allclose(action, torch.tanh(mean))  # −1 + 0.9·1e6 beats 100 with nothing after it
    big.fill_(0.0)
    action = agent.ac.plan(agent.wm, post, 4, 0.3, torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, torch.tanh(mean))  # without value after it, the tuned state wins


def test_overlapped_training_repeats_itself_logs_both_halves_and_resumes(tmp_path, monkeypatch):
    """``overlap_updates``: the same seed gives the same run (nothing random is drawn on the second
    thread), the actor-critic metrics are logged, and a resume carries the counters on."""
    from cftool import tracking
    from cftool.training.dreamer import resume_dreamer, train_dreamer

    import threading

    from cftool.agents.dreamer.agent import DreamerAgent

    threads_seen = set()
    real = DreamerAgent._behaviour_update

    def record(self, *args):
        threads_seen.add(threading.current_thread().name.split("_")[0])
        return real(self, *args)

    monkeypatch.setattr(DreamerAgent, "_behaviour_update", record)
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    runs = []
    for _ in range(2):
        cfg = tiny_config("6p2z", discrete=0, seed=4, threads=2)  # two threads: the halves overlap
        result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
        assert result.steps == 60 and result.updates == 2 + (60 - 20) // 5
        runs.append(tracking.find_run(result.run_id, tracking_uri=uri))
    first, second = runs
    assert threads_seen == {"dreamer-behaviour", "MainThread"}  # beside the world model; flushed before evaluations
    assert first.params["overlap_updates"] == "true"
    for key in ("train/actor_loss", "train/critic_loss", "train/recon_nll", "eval/mean_return"):
        assert first.metric_history(key) == second.metric_history(key), key
    resumed = resume_dreamer(first.run_id, total_steps=100, tracking_uri=uri, progress=False)
    assert resumed.steps == 100 and resumed.updates == 2 + (100 - 20) // 5


def test_runs_saved_before_compute_dtype_existed_load_as_float32():
    """An older run's config.json has no ``compute_dtype``: it resumes and evaluates in float32, as it
    trained, although 6p2z's preset is now bfloat16."""
    from cftool.agents.dreamer.config import DreamerConfig
    from cftool.config import config_from_dict, config_to_dict

    saved = config_to_dict(default_config("6p2z"))
    assert saved["model"].pop("compute_dtype") == "bfloat16"
    assert config_from_dict(DreamerConfig, saved).model.compute_dtype == "float32"
