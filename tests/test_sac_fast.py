"""FastSAC (:mod:`cftool.agents.sac.fast`): SB3's SAC, its defaults and its updates, only cheaper.

Every comparison is against plain ``stable_baselines3.SAC`` built the same way in the same process:
SB3's own signature defaults, the gradients of the first update (same weights, same batch, same
noise: they must agree to float rounding), the weights and optimiser state after 20 updates of a
seeded run, bit-identical actions, and checkpoints that plain ``SAC.load`` reads. The env is
cftool's 8p4z (``cftool.training.sac.make_env``), with small replay buffers (the buffer size does
not change the first updates: rows are drawn below the fill level).
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger

from cftool.agents.sac import SACHyperparams
from cftool.training.sac import make_env
from cftool.agents.sac.fast import FastSAC
from cftool.spec import resolve_spec

LR = inspect.signature(SAC.__init__).parameters["learning_rate"].default


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def spec():
    return resolve_spec("8p4z")


def _model(cls, spec, num_envs=1, seed=0, **kwargs):
    kwargs.setdefault("buffer_size", 1000)
    model = cls("MlpPolicy", make_env(spec, num_envs, 1000 + seed), seed=seed, device="cpu", **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _pair(spec, steps, **kwargs):
    """Plain SAC and FastSAC, same seed, each trained ``steps`` env steps."""
    plain = _model(SAC, spec, **kwargs)
    plain.learn(steps)
    fast = _model(FastSAC, spec, **kwargs)
    fast.learn(steps)
    return plain, fast


def _adam_state(optimizer, params):
    """(step, exp_avg, exp_avg_sq) per parameter, in ``params`` order."""
    return [
        (float(optimizer.state[p]["step"]), optimizer.state[p]["exp_avg"], optimizer.state[p]["exp_avg_sq"])
        for p in params
    ]


# --- SB3's defaults ------------------------------------------------------------------------------


def test_cftool_sac_keeps_sb3s_default_hyperparameters(spec):
    """The training code builds ``FastSAC(..., **SACHyperparams().sb3_kwargs())``: every value must
    be SB3's own default, and the built model must equal a plain ``SAC("MlpPolicy", env)``."""
    defaults = {
        k: p.default
        for k, p in inspect.signature(SAC.__init__).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    kwargs = SACHyperparams().sb3_kwargs()
    for name in (
        "learning_rate",
        "batch_size",
        "buffer_size",
        "tau",
        "gamma",
        "target_entropy",
        "ent_coef",
        "train_freq",
        "gradient_steps",
        "learning_starts",
        "target_update_interval",
    ):
        assert kwargs[name] == defaults[name], name
    assert "policy_kwargs" not in kwargs  # SB3's default network

    small = {**kwargs, "buffer_size": 1000}  # only to keep the test's memory small
    fast = FastSAC("MlpPolicy", make_env(spec, 1, 0), device="cpu", **small)
    plain = SAC("MlpPolicy", make_env(spec, 1, 0), device="cpu", buffer_size=1000)
    for name in (
        "learning_rate",
        "batch_size",
        "tau",
        "gamma",
        "target_entropy",
        "learning_starts",
        "gradient_steps",
        "target_update_interval",
        "train_freq",
        "ent_coef",
    ):
        assert getattr(fast, name) == getattr(plain, name), name
    assert fast.target_entropy == -float(spec.n_screws)  # SB3's "auto": -dim(action space)
    assert fast.train_freq.frequency == 1 and fast.train_freq.unit.value == "step" and fast.gradient_steps == 1
    for a, b in (
        (fast.actor.optimizer, plain.actor.optimizer),
        (fast.critic.optimizer, plain.critic.optimizer),
        (fast.ent_coef_optimizer, plain.ent_coef_optimizer),
    ):
        assert type(a) is type(b) is torch.optim.Adam
        assert a.defaults == b.defaults and a.param_groups[0]["lr"] == LR
    assert [p.shape for p in fast.policy.parameters()] == [p.shape for p in plain.policy.parameters()]


def test_one_gradient_step_per_env_step(spec):
    fast = _model(FastSAC, spec)
    fast.learn(fast.learning_starts + 7)
    assert fast.fast_path == "fast"
    assert fast._n_updates == 7
    assert fast.logger.name_to_value["train/n_updates"] == 7


# --- same updates as plain SB3 -------------------------------------------------------------------


def _capture_grads(plain, fast):
    """Record the gradients each optimiser steps with (plain: ``Adam.step``; fast: its flat Adam)."""
    seen = {"plain": {}, "fast": {}}

    def wrap(owner, attr, store, grads_of):
        original = getattr(owner, attr)

        def step(*args, **kwargs):
            store.update(grads_of())
            return original(*args, **kwargs)

        setattr(owner, attr, step)

    for name, opt in (
        ("actor", plain.actor.optimizer),
        ("critic", plain.critic.optimizer),
        ("ent", plain.ent_coef_optimizer),
    ):
        params = opt.param_groups[0]["params"]
        wrap(opt, "step", seen["plain"], lambda params=params: {id(p): p.grad.clone() for p in params})
    step = fast._fast_step()
    for packed in (step.pa, step.pc, step.pe):
        wrap(
            packed,
            "adam_step",
            seen["fast"],
            lambda packed=packed: {id(p): packed.view(packed.grad, i).clone() for i, p in enumerate(packed.params)},
        )
    return seen


def test_first_update_has_sb3s_gradients(spec):
    """Same weights, same replay rows, same noise: every gradient of the first update agrees with
    SB3's autograd to float rounding (this is the check that catches a wrong formula)."""
    plain, fast = _pair(spec, 100)  # the random warm-up only: identical weights and buffers
    for a, b in zip(plain.policy.parameters(), fast.policy.parameters()):
        assert torch.equal(a, b)
    seen = _capture_grads(plain, fast)
    rng = (np.random.get_state(), torch.get_rng_state())
    plain.train(1, plain.batch_size)
    np.random.set_state(rng[0])
    torch.set_rng_state(rng[1])
    fast.train(1, fast.batch_size)
    assert fast.fast_path == "fast"

    pairs = list(zip(plain.actor.parameters(), fast.actor.parameters()))
    pairs += list(zip(plain.critic.parameters(), fast.critic.parameters()))
    pairs += [(plain.log_ent_coef, fast.log_ent_coef)]
    assert len(seen["plain"]) == len(seen["fast"]) == len(pairs)
    for a, b in pairs:
        ga, gb = seen["plain"][id(a)], seen["fast"][id(b)]
        scale = ga.abs().max().item()
        assert scale > 0
        assert (ga - gb).abs().max().item() <= 1e-4 * scale, tuple(a.shape)
    # The losses SB3 logs agree too.
    for key in ("train/critic_loss", "train/actor_loss", "train/ent_coef", "train/ent_coef_loss"):
        assert fast.logger.name_to_value[key] == pytest.approx(plain.logger.name_to_value[key], rel=1e-5, abs=1e-7)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},  # SB3's defaults (buffer aside)
        {
            "num_envs": 2,
            "ent_coef": 0.1,
            "policy_kwargs": {"net_arch": [64, 32], "n_critics": 3},
            "train_freq": 2,
            "gradient_steps": 3,
            "target_update_interval": 2,
        },
    ],
    ids=["defaults", "2envs-fixed-alpha-3critics-3steps-every-2"],
)
def test_seeded_run_gives_sb3s_weights_after_20_updates(spec, kwargs):
    """A seeded run: after 20 or more updates, weights, target, Adam moments and entropy coefficient
    equal plain SB3's within float tolerance (a tenth of one Adam step for the weights, where Adam
    amplifies rounding differences in near-zero gradients), while they moved far more than that."""
    n = 20
    kwargs = dict(kwargs)
    num_envs = kwargs.pop("num_envs", 1)
    models = []
    for cls in (SAC, FastSAC):  # each built right before it learns: the seed resets the global generators
        model = _model(cls, spec, num_envs=num_envs, **kwargs)
        start = [p.detach().clone() for p in model.policy.parameters()]
        model.learn(model.learning_starts + n * num_envs)
        models.append(model)
    plain, fast = models
    assert fast.fast_path == "fast"
    n = plain._n_updates
    assert fast._n_updates == n >= 20

    moved = 0.0
    for a, b, s in zip(plain.policy.parameters(), fast.policy.parameters(), start):
        # Adam turns a rounding difference in a near-zero gradient into up to a whole step, so one
        # entry in many may differ by more than a tenth of a step; a wrong update moves them all.
        # Measured on 8p4z: 1 of the actor's 247 808 first-layer weights at 0.21 LR, the rest ≤ 0.02 LR.
        difference = (a - b).abs()
        assert difference.max().item() <= LR
        assert (difference > 0.1 * LR).float().mean().item() <= 1e-4
        moved = max(moved, (b - s).abs().max().item())
    assert moved > 10 * LR  # the comparison is not between two untrained networks
    for opt_a, opt_b, mods in (
        (plain.actor.optimizer, fast.actor.optimizer, (plain.actor, fast.actor)),
        (plain.critic.optimizer, fast.critic.optimizer, (plain.critic, fast.critic)),
    ):
        for (sa, ma, va), (sb, mb, vb) in zip(
            _adam_state(opt_a, list(mods[0].parameters())), _adam_state(opt_b, list(mods[1].parameters()))
        ):
            assert sa == sb == n
            assert (ma - mb).abs().max() <= 1e-4 * ma.abs().max()  # measured: 2e-6
            assert (va - vb).abs().max() <= 1e-4 * va.abs().max()
    if plain.ent_coef_optimizer is not None:
        assert fast.log_ent_coef.item() == pytest.approx(plain.log_ent_coef.item(), abs=1e-6)
    # Same transitions: the actions the two policies took agree to rounding.
    rows = plain.replay_buffer.pos
    assert fast.replay_buffer.pos == rows
    assert np.abs(plain.replay_buffer.actions[:rows] - fast.replay_buffer.actions[:rows]).max() < 1e-5


def test_predict_is_bit_identical_to_sb3(spec):
    fast = _model(FastSAC, spec)
    fast.learn(fast.learning_starts + 3)
    env = make_env(spec, 4, 7)
    obs = env.reset()
    for deterministic in (True, False):
        for o in (obs, obs[0]):  # a batch and a single observation
            torch.manual_seed(5)
            ours, _ = fast.predict(o, deterministic=deterministic)
            torch.manual_seed(5)
            theirs, _ = SAC.predict(fast, o, deterministic=deterministic)
            assert ours.shape == theirs.shape
            assert np.array_equal(ours, theirs)


# --- checkpoints ---------------------------------------------------------------------------------


def test_checkpoint_loads_with_plain_sb3_and_back(spec, tmp_path):
    fast = _model(FastSAC, spec)
    fast.learn(fast.learning_starts + 5)
    path = tmp_path / "model.zip"
    fast.save(path)

    plain = SAC.load(path, device="cpu")
    assert type(plain) is SAC and not hasattr(plain, "_fast_step")
    for a, b in zip(fast.policy.state_dict().values(), plain.policy.state_dict().values()):
        assert torch.equal(a, b)
    assert plain.log_ent_coef.item() == fast.log_ent_coef.item()
    for opt_f, opt_p in (
        (fast.actor.optimizer, plain.actor.optimizer),
        (fast.critic.optimizer, plain.critic.optimizer),
    ):
        sf, sp = opt_f.state_dict()["state"], opt_p.state_dict()["state"]
        assert sf.keys() == sp.keys()
        for i in sf:
            assert float(sf[i]["step"]) == float(sp[i]["step"]) == 5
            assert torch.equal(sf[i]["exp_avg"], sp[i]["exp_avg"])
            assert torch.equal(sf[i]["exp_avg_sq"], sp[i]["exp_avg_sq"])
    obs = make_env(spec, 2, 3).reset()
    assert np.array_equal(plain.predict(obs, deterministic=True)[0], fast.predict(obs, deterministic=True)[0])

    # And the other way: a plain SB3 checkpoint loads into FastSAC, which trains on it.
    plain.save(tmp_path / "plain.zip")
    again = FastSAC.load(tmp_path / "plain.zip", env=make_env(spec, 1, 0), device="cpu", buffer_size=1000)
    for a, b in zip(plain.policy.parameters(), again.policy.parameters()):
        assert torch.equal(a, b)
    again.set_logger(Logger(folder=None, output_formats=[]))
    again.learn(again.learning_starts + 2, reset_num_timesteps=True)
    assert again.fast_path == "fast" and again._n_updates == 5 + 2


def test_loaded_model_continues_like_plain_sb3(spec, tmp_path):
    """``FastSAC.load`` (what a resumed run does) repacks the loaded weights and Adam state: its next
    update is SB3's, from the same buffer and random state."""
    trained = _model(FastSAC, spec)
    trained.learn(trained.learning_starts + 5)
    trained.save(tmp_path / "model.zip")
    models = []
    for cls in (SAC, FastSAC):
        model = cls.load(tmp_path / "model.zip", env=make_env(spec, 1, 0), device="cpu", buffer_size=1000)
        model.set_logger(Logger(folder=None, output_formats=[]))
        model.replay_buffer = trained.replay_buffer
        models.append(model)
    plain, fast = models
    rng = (np.random.get_state(), torch.get_rng_state())
    for model in (plain, fast):
        np.random.set_state(rng[0])
        torch.set_rng_state(rng[1])
        model.train(3, model.batch_size)
    assert fast.fast_path == "fast"
    for a, b in zip(plain.policy.parameters(), fast.policy.parameters()):
        assert (a - b).abs().max().item() <= 0.1 * LR
    for (sa, _, va), (sb, _, vb) in zip(
        _adam_state(plain.critic.optimizer, list(plain.critic.parameters())),
        _adam_state(fast.critic.optimizer, list(fast.critic.parameters())),
    ):
        assert sa == sb == 8
        assert (va - vb).abs().max() <= 1e-4 * va.abs().max()


# --- what the fast step does not implement -------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, reason",
    [
        ({"use_sde": True}, "gSDE"),
        ({"policy_kwargs": {"net_arch": [16], "activation_fn": torch.nn.Tanh}}, "Linear/ReLU"),
    ],
)
def test_unsupported_features_fall_back_to_sb3(spec, kwargs, reason):
    model = _model(FastSAC, spec, learning_starts=10, batch_size=8, **kwargs)
    model.learn(13)
    assert model.fast_path.startswith("SB3") and reason in model.fast_path
    assert model._n_updates == 3


# --- bfloat16 products -----------------------------------------------------------------------------


def _fast_grads(model):
    """Record the flat gradient each of the fast step's optimisers steps with (by parameter index)."""
    seen = {}
    step = model._fast_step()
    for name, packed in (("actor", step.pa), ("critic", step.pc), ("ent", step.pe)):
        if packed is None:  # a fixed entropy coefficient
            continue
        original = packed.adam_step

        def adam_step(name=name, packed=packed, original=original):
            seen[name] = [packed.view(packed.grad, i).clone() for i in range(len(packed.params))]
            return original()

        packed.adam_step = adam_step
    return seen


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"ent_coef": 0.1, "policy_kwargs": {"net_arch": [64], "n_critics": 3}}],
    ids=["defaults", "fixed-alpha-one-layer-3critics"],
)
def test_bfloat16_products_give_the_float32_update_within_bfloat16_rounding(spec, kwargs):
    """Same weights, rows and noise: the bfloat16 step's gradients are the float32 step's within a
    few per cent (bfloat16 keeps 8 bits of mantissa), its losses within 1 %, and they do differ (the
    products did run in bfloat16). Parameters, gradients and optimiser state stay float32."""
    models = []
    for dtype in ("float32", "bfloat16"):
        model = _model(FastSAC, spec, **kwargs)
        model.compute_dtype = dtype
        model.learn(100)  # the random warm-up: no update yet, identical weights and buffers
        models.append(model)
    full, low = models
    for a, b in zip(full.policy.parameters(), low.policy.parameters()):
        assert torch.equal(a, b)
    seen = [_fast_grads(m) for m in models]
    assert low._fast_step().low is torch.bfloat16 and full._fast_step().low is None
    rng = (np.random.get_state(), torch.get_rng_state())
    full.train(1, full.batch_size)
    np.random.set_state(rng[0])
    torch.set_rng_state(rng[1])
    low.train(1, low.batch_size)
    assert low.fast_path == "fast"
    worst = 0.0
    for name in ("actor", "critic"):
        for ga, gb in zip(seen[0][name], seen[1][name]):
            assert gb.dtype == torch.float32
            rel = ((ga - gb).norm() / ga.norm()).item()
            worst = max(worst, rel)
            assert rel < 0.08, (name, tuple(ga.shape), rel)  # measured: at most 0.036 (actor, first layer)
    assert worst > 1e-4  # not the float32 arithmetic
    for key in ("train/critic_loss", "train/actor_loss"):
        assert low.logger.name_to_value[key] == pytest.approx(full.logger.name_to_value[key], rel=1e-2)
    assert all(p.dtype == torch.float32 for p in low.policy.parameters())
    assert all(v.dtype == torch.float32 for s in low.critic.optimizer.state.values() for v in s.values())


def test_changing_compute_dtype_rebuilds_the_fast_step_and_is_not_saved(spec, tmp_path):
    model = _model(FastSAC, spec)
    model.learn(110)
    assert model._fast_step().low is None
    model.compute_dtype = "bfloat16"
    assert model._fast_step().low is torch.bfloat16
    model.learn(10, reset_num_timesteps=False)
    assert model.fast_path == "fast"
    model.save(tmp_path / "model.zip")
    assert FastSAC.load(tmp_path / "model.zip", device="cpu").compute_dtype == "float32"
    plain = SAC.load(tmp_path / "model.zip", device="cpu")  # still an SB3 checkpoint
    for a, b in zip(plain.policy.parameters(), model.policy.parameters()):
        assert torch.equal(a, b)
    model.compute_dtype = "float16"
    with pytest.raises(ValueError, match="compute_dtype"):
        model.learn(1, reset_num_timesteps=False)
