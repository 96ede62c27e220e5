"""The fused backend (``model.backend = "fused"``, :mod:`cftool.agents.dreamer.accel`) computes what
the reference backend (autograd through :mod:`.rssm`, :mod:`.world_model`, :mod:`.behavior`) computes.

Every supported combination (Gaussian latents and dynamics gradients; float32 and bfloat16 products;
the tiny config, the tiny one without LayerNorm and a small default-like 6p2z config) runs both
backends from the same seed on the same batch (episode starts inside the sequences) and compares the
losses, the latent samples, every parameter's gradient and whole updates (the parameters after them).

Tolerances. float32 products run in float64, where the two backends differ only in the order of
floating-point operations (∼1e-16 relative each, grown by the L-step recurrence): losses and samples
to 1e-10, gradients to 1e-8. Whole updates run in float32 as training does: metrics to 1e-4, the
parameters as :func:`assert_updates_close` says. bfloat16 products round each product's result to 8
bits (relative 2⁻⁹) and the backends round at different places (the fused loops take a first layer's
action and embedding parts as separate products, add the bias in float32 and run the GRU's products
in bfloat16, where the reference's ``nn.GRUCell`` keeps float32), so they differ by
bfloat16 rounding, not by a systematic amount: losses to 0.5 %, every gradient and latent sample to
5 % in relative norm (measured: ≤ 2.4 % and ≤ 0.4 %), whole updates' metrics to 5 % and their steps as
:func:`assert_updates_close` says; each bfloat16 result differs from its float32 one, so the products
did run in bfloat16.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cftool.agents.dreamer import accel
from cftool.agents.dreamer.accel import fused
from cftool.agents.dreamer.agent import DreamerAgent
from cftool.agents.dreamer.config import default_config, tiny_config
from cftool.agents.dreamer.rssm import RSSM

OBS, ACT = 20, 3
BACKENDS = ("fused", "reference")
#: The supported configs: name -> (overrides of the tiny config, or None for the default-like one).
CONFIGS = {"tiny": {}, "tiny-no-layernorm": {"layer_norm": False}, "default-like": None}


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


def with_per_tensor_optimizers(agent):
    """A copy of ``agent`` with the former optimisers (per-tensor AdamW/Adam, fresh state)."""
    ref = copy.deepcopy(agent)
    m = agent.config.model
    ref.wm.opt = torch.optim.AdamW(ref.wm.parameters(), lr=m.model_lr, eps=m.model_eps, weight_decay=m.weight_decay)
    ref.ac.actor_opt = torch.optim.Adam(ref.ac.actor.parameters(), lr=m.actor_lr, eps=m.ac_eps)
    ref.ac.critic_opt = torch.optim.Adam(ref.ac.critic.parameters(), lr=m.critic_lr, eps=m.ac_eps)
    if ref.ac.log_alpha is not None:
        ref.ac.alpha_opt = torch.optim.Adam([ref.ac.log_alpha], lr=m.alpha_lr)
    return ref


# --- parity: the fused backend against the reference one --------------------------------------------
def default_like(dtype: str, backend: str):
    """The 6p2z defaults and preset (margins reward through the masks, success_terminates, three encoder
    and decoder layers, …) at smaller widths and batch; no free nats, as :func:`make_agent`."""
    config = default_config("6p2z")
    m = config.model
    m.units, m.deter, m.rssm_hidden, m.stoch, m.actor_units = 64, 32, 32, 8, 64
    m.horizon, m.imag_starts, m.kl_free, m.compute_dtype, m.backend = 5, 24, 0.0, dtype, backend
    config.batch_size, config.batch_length = 3, 10
    return make_agent(808, 13, config=config)


def supported_agent(name: str, dtype: str, backend: str) -> DreamerAgent:
    """An agent of one supported combination (:data:`CONFIGS`) on ``backend``, the same for both backends."""
    overrides = CONFIGS[name]
    agent = (
        default_like(dtype, backend)
        if overrides is None
        else make_agent(compute_dtype=dtype, backend=backend, **overrides)
    )
    assert agent.backend == backend and accel.supports(agent.config.model)
    return agent


def as_float64(agent: DreamerAgent) -> DreamerAgent:
    agent.wm.double()
    agent.ac.double()
    return agent


def rel_norm(new: torch.Tensor, ref: torch.Tensor) -> float:
    """‖new − ref‖ / ‖ref‖ (0 when both are zero)."""
    scale = float(ref.detach().norm())
    diff = float((new - ref).detach().norm())
    return diff / scale if scale > 0 else diff


def assert_bfloat16_close(new: dict, ref: dict, rtol: float, what: str) -> None:
    """Every tensor of ``new`` within ``rtol`` of ``ref``'s in relative norm (bfloat16 rounding)."""
    assert new.keys() == ref.keys()
    worst = {name: rel_norm(new[name], ref[name]) for name in ref}
    name = max(worst, key=worst.get)
    assert worst[name] < rtol, f"{what} {name}: {worst[name]:.2%} apart"


def world_model_pass(agent: DreamerAgent, dtype: torch.dtype):
    """(metrics, posterior, gradients) of one world-model loss on the seeded batch."""
    batch = seeded_batch(agent, dtype=dtype)
    torch.manual_seed(3)
    loss, post, metrics = agent.wm.loss(batch)
    agent.wm.zero_grad(set_to_none=True)
    loss.backward()
    return {k: float(v.detach()) for k, v in metrics.items()}, post, grads(agent.wm)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_world_model_losses_samples_and_gradients_fused_match_reference(name, dtype):
    """The posterior loop with its hand-written backward against autograd through :meth:`RSSM.obs_step`:
    every loss and metric, the latent samples (the same draws in the same order) and every world-model
    parameter's gradient (see the module docstring for the tolerances)."""
    runs = {}
    for backend in BACKENDS:
        agent = supported_agent(name, dtype, backend)
        high = dtype == "float32"
        runs[backend] = world_model_pass(as_float64(agent) if high else agent, torch.float64 if high else torch.float32)
    (metrics, post, new), (ref_metrics, ref_post, ref) = runs["fused"], runs["reference"]
    assert metrics.keys() == ref_metrics.keys()
    rel = 1e-10 if dtype == "float32" else 5e-3
    for key in ref_metrics:
        assert metrics[key] == pytest.approx(ref_metrics[key], rel=rel, abs=rel * 1e-2), key
    if dtype == "float32":
        for key in ("deter", "stoch", "mean", "std"):
            torch.testing.assert_close(post[key], ref_post[key], rtol=1e-10, atol=1e-12)
        assert_grads_close(new, ref, rtol=1e-8, atol_frac=1e-10)
    else:
        assert_bfloat16_close(post, ref_post, 5e-2, "posterior")
        assert_bfloat16_close(new, ref, 5e-2, "gradient of")
    assert all(float(g.abs().max()) > 0 for n, g in ref.items() if n.startswith("rssm.")), "a loop weight got none"


def actor_pass(agent: DreamerAgent, dtype: torch.dtype):
    """(actor loss, rollout, the actor's gradients) of one actor loss from seeded start states."""
    wm, ac = agent.wm, agent.ac
    n = agent.config.model.imag_starts
    g = torch.Generator().manual_seed(1)
    start = {
        "deter": torch.randn(n, wm.rssm.deter_dim, generator=g, dtype=dtype),
        "stoch": torch.randn(n, wm.rssm.stoch_dim, generator=g, dtype=dtype),
    }
    torch.manual_seed(5)
    loss, returns = ac.actor_loss(wm, start)
    ac.zero_grad(set_to_none=True)
    loss.backward()
    assert all(p.grad is None for p in wm.parameters())  # the world model stays frozen
    return float(loss.detach()), returns, grads(ac.actor)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("name, threads", [("tiny", 1), ("tiny", 2), ("tiny-no-layernorm", 1), ("default-like", 1)])
def test_actor_loss_and_gradients_fused_match_reference(name, threads, dtype, monkeypatch, torch_threads):
    """The imagination with its hand-written backward against autograd through :meth:`RSSM.img_step`:
    the actor loss, the rollout (features, log-probabilities, entropies, actions, means, returns) and
    the actor's gradients (through the reward, the slow critic, the dynamics and the policy terms);
    with two threads the fused rows run as two blocks, one on a worker thread."""
    monkeypatch.setattr(fused, "SPLIT_MIN_ROWS", 2)
    runs = {}
    for backend in BACKENDS:
        agent = supported_agent(name, dtype, backend)
        torch_threads(threads)
        high = dtype == "float32"
        runs[backend] = actor_pass(as_float64(agent) if high else agent, torch.float64 if high else torch.float32)
    assert len(fused._blocks(agent.config.model.imag_starts)) == threads
    (loss, returns, new), (ref_loss, ref_returns, ref) = runs["fused"], runs["reference"]
    tensors = (*returns.rollout, returns.returns)
    ref_tensors = (*ref_returns.rollout, ref_returns.returns)
    if dtype == "float32":
        assert loss == pytest.approx(ref_loss, rel=1e-10)
        for got, want in zip(tensors, ref_tensors):
            torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
        assert_grads_close(new, ref, rtol=1e-8, atol_frac=1e-10)
    else:
        assert loss == pytest.approx(ref_loss, rel=5e-3)
        assert_bfloat16_close(dict(enumerate(tensors)), dict(enumerate(ref_tensors)), 5e-2, "rollout tensor")
        assert_bfloat16_close(new, ref, 5e-2, "gradient of")


def parameters(agent: DreamerAgent) -> dict[str, torch.Tensor]:
    return {
        f"{part}.{name}": p.detach().clone()
        for part in ("wm", "ac")
        for name, p in getattr(agent, part).named_parameters()
    } | {f"slow_critic.{name}": p.detach().clone() for name, p in agent.ac.slow_critic.named_parameters()}


def assert_updates_close(before: dict, after: dict, ref_after: dict, dtype: str) -> None:
    """The parameters after updates on both backends (module docstring). float32: to 1e-5 relative and
    2e-5 absolute — Adam's step lr·g/(|g| + ε) changes by up to lr·δg/ε for a gradient rounding δg, and
    float32 rounds a gradient entry near zero by ∼1e-7 of the largest (lr 6e-4, ε 1e-5: ∼6e-6; measured
    ≤ 7.5e-6). bfloat16: the steps θ' − θ within 50 % in relative norm per tensor — Adam gives every
    entry a step of about lr whatever its size, so entries whose gradient is below bfloat16's rounding
    may flip sign (measured ≤ 28 %); steps of unrelated gradients would be √2 = 141 % apart."""
    if dtype == "float32":
        for key in ref_after:
            torch.testing.assert_close(after[key], ref_after[key], rtol=1e-5, atol=2e-5, msg=key)
    else:
        steps = {k: after[k] - before[k] for k in before}
        assert_bfloat16_close(steps, {k: ref_after[k] - before[k] for k in before}, 0.5, "step of")


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_whole_updates_fused_match_reference(name, dtype):
    """float32 parameters as training has them, two whole updates (world model, actor, α, critic, fused
    Adam/AdamW, clipping; the tiny configs refresh the slow critic at update 2): the metrics and every
    parameter afterwards (:func:`assert_updates_close`); the second update's losses are those of the
    parameters after the first."""
    agents = {backend: supported_agent(name, dtype, backend) for backend in BACKENDS}
    before = parameters(agents["reference"])
    assert all(torch.equal(before[k], v) for k, v in parameters(agents["fused"]).items())
    metrics = {backend: [] for backend in BACKENDS}
    for step in range(2):
        batch = seeded_batch(agents["fused"], seed=step)
        for backend, agent in agents.items():
            torch.manual_seed(10 + step)
            metrics[backend].append(agent.update(batch))
    rel = 1e-4 if dtype == "float32" else 5e-2
    for new, ref in zip(metrics["fused"], metrics["reference"]):
        assert new.keys() == ref.keys()
        for key in ref:
            assert new[key] == pytest.approx(ref[key], rel=rel, abs=rel * 1e-2), key
    after, ref_after = parameters(agents["fused"]), parameters(agents["reference"])
    assert_updates_close(before, after, ref_after, dtype)
    assert agents["fused"].ac.updates == agents["reference"].ac.updates == 2


def test_bfloat16_runs_in_bfloat16():
    """The bfloat16 losses and gradients differ from the float32 ones on both backends."""
    results = {}
    for dtype in ("float32", "bfloat16"):
        for backend in BACKENDS:
            results[dtype, backend] = world_model_pass(supported_agent("tiny", dtype, backend), torch.float32)
    for backend in BACKENDS:
        (half, _, half_g), (full, _, full_g) = results["bfloat16", backend], results["float32", backend]
        assert half["train/model_loss"] != full["train/model_loss"], backend
        assert not torch.equal(half_g["rssm.gru.weight_hh"], full_g["rssm.gru.weight_hh"]), backend


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_default_6p2z_update_fused_matches_reference(dtype):
    """The default 6p2z sizes and preset (808 observations, 13 screws, batch 16 × 32, horizon 12 from
    128 starts, rewards through the masks): one update, the metrics and the parameters after it."""
    agents = {}
    for backend in BACKENDS:
        config = default_config("6p2z")
        config.model.compute_dtype, config.model.backend = dtype, backend
        agents[backend] = make_agent(808, 13, config=config)
    before = parameters(agents["reference"])
    batch = seeded_batch(agents["fused"])
    metrics = {}
    for backend, agent in agents.items():
        torch.manual_seed(0)
        metrics[backend] = agent.update(batch)
    rel = 1e-3 if dtype == "float32" else 5e-2
    for key in metrics["reference"]:
        assert metrics["fused"][key] == pytest.approx(metrics["reference"][key], rel=rel, abs=rel * 1e-2), key
    assert_updates_close(before, parameters(agents["fused"]), parameters(agents["reference"]), dtype)


# --- where the fused backend does not reach ------------------------------------------------------------
def test_supports_covers_gaussian_latents_with_dynamics_gradients_only():
    model = tiny_config("6p2z", discrete=0).model
    assert accel.supports(model) and accel.backend_used(model) == "fused"
    model.backend = "reference"
    assert accel.supports(model) and accel.backend_used(model) == "reference"
    for overrides in ({"discrete": 4}, {"discrete": 0, "actor_grad": "reinforce"}):
        model = tiny_config("6p2z", **overrides).model
        assert model.backend == "fused" and not accel.supports(model) and accel.backend_used(model) == "reference"
    with pytest.raises(ValueError, match="Gaussian"):
        RSSM(4, 2, deter=8, hidden=8, stoch=2, discrete=2, backend="fused")


def test_unsupported_configs_fall_back_to_reference(monkeypatch):
    """Discrete latents and REINFORCE gradients asking for the fused backend run the reference one: no
    fused loop is called, the agent says so, and updates never overlap."""

    def refuse(*args, **kwargs):
        raise AssertionError("the fused backend ran")

    monkeypatch.setattr(fused, "observe", refuse)
    monkeypatch.setattr(fused, "imagine", refuse)
    for overrides in ({"discrete": 4}, {"actor_grad": "reinforce"}):
        agent = make_agent(**overrides)
        agent.threads = 2
        assert agent.config.model.backend == "fused" and agent.backend == "reference" and not agent.overlaps
        assert agent.wm.rssm.backend == agent.ac.backend == "reference"
        metrics = agent.update(seeded_batch(agent))
        assert agent.ac.updates == 1 and "train/actor_loss" in metrics
    gaussian = make_agent()
    with pytest.raises(AssertionError, match="fused backend ran"):
        gaussian.update(seeded_batch(gaussian))


def test_the_fused_imagination_leaves_rollouts_that_train_the_rssm_to_autograd():
    """A rollout whose RSSM or starts take gradients (not the update's) runs through autograd."""
    agent = make_agent()
    start = {k: torch.randn(4, d) for k, d in (("deter", agent.wm.rssm.deter_dim), ("stoch", agent.wm.rssm.stoch_dim))}
    assert not fused.covers_imagination(agent.wm.rssm, start)
    feats = agent.ac.imagine(agent.wm, start, 2).feats
    feats.sum().backward()
    assert agent.wm.rssm.gru.weight_hh.grad is not None
    with pytest.raises(ValueError, match="noise drawn beforehand"):
        agent.ac.imagine(agent.wm, start, 2, fused.imagination_noise(start["stoch"], ACT, 2))


def test_backend_is_validated():
    with pytest.raises(ValueError, match="backend"):
        tiny_config("6p2z", backend="cuda").validate()


def test_run_tags_name_the_backend_that_runs():
    """The run's ``dreamer_backend_used`` tag (the registry's run tags): "fused" where the fused backend
    covers the model, "reference" where it is asked for or where fused falls back."""
    from cftool.agents.dreamer import BACKEND_TAG, KIND

    assert KIND.run_tags(tiny_config("6p2z", discrete=0))[BACKEND_TAG] == "fused"
    assert KIND.run_tags(tiny_config("6p2z", discrete=0, backend="reference"))[BACKEND_TAG] == "reference"
    assert KIND.run_tags(tiny_config("6p2z"))[BACKEND_TAG] == "reference"  # discrete latents


@pytest.mark.slow
def test_runs_log_the_backend_that_ran(tmp_path, monkeypatch):
    """``model.backend`` (asked for) is a param with the config; the ``dreamer_backend_used`` tag says
    which one ran: the tiny config's discrete latents fall back to the reference backend."""
    from cftool import tracking
    from cftool.agents.dreamer import BACKEND_TAG
    from cftool.training.dreamer import train_dreamer
    from cftool.spec import SPEC_DIR

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    config = tiny_config("6p2z", total_steps=20, eval_every=20, eval_n=2, eval_num_envs=2)
    result = train_dreamer(config, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    assert run.params["model.backend"] == "fused" and run.tags[BACKEND_TAG] == "reference"


def test_checkpoints_of_the_former_optimisers_load_into_fused_ones(tmp_path):
    """A checkpoint written with the former per-tensor optimisers (``fused: None`` in its param groups;
    the parameter names are unchanged) loads: networks and optimiser moments as saved, the steps
    fused again, and training continues exactly as with the former optimisers."""
    old = with_per_tensor_optimizers(make_agent())
    torch.manual_seed(0)
    old.update(seeded_batch(old))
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
    ref_metrics = old.update(batch)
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


def test_updates_overlap_only_with_two_threads_and_the_fused_backend(torch_threads):
    agent = make_agent()
    assert agent.config.overlap_updates and not agent.overlaps  # the default, but no threads given
    agent.threads = 1
    assert not agent.overlaps
    agent.threads = 2
    assert agent.overlaps
    agent._pin_threads()
    assert torch.get_num_threads() == 1  # one torch thread on each of the two
    for overrides in (
        {"discrete": 4},
        {"actor_grad": "reinforce"},
        {"overlap_updates": False},
        {"backend": "reference"},
    ):
        other = make_agent(**overrides)
        other.threads = 2
        assert not other.overlaps, overrides
        other.update(seeded_batch(other))  # sequential, nothing held
        assert other._overlap.pending is None and other.ac.updates == 1
    agent.update(seeded_batch(agent))
    assert agent._overlap.pending is not None and agent.ac.updates == 0  # held for the next update
    agent.threads = 1  # e.g. resumed with --threads 1: the held half runs first, then sequentially
    agent.update(seeded_batch(agent, seed=1))
    assert agent._overlap.pending is None and agent.ac.updates == 2 and agent.updates == 2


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


def test_compute_dtype_is_validated():
    with pytest.raises(ValueError, match="compute_dtype"):
        tiny_config("6p2z", compute_dtype="float16").validate()
