"""The tuning MDP: spaces, checkers, reproducibility, batched == single, SB3 compatibility."""

import gymnasium as gym
import numpy as np
import pytest

import cftool  # noqa: F401  (registers the ids)
from cftool.envs import ENV_IDS, CavityFilterEnv, make_sb3_vec_env
from cftool.spec import resolve_spec

SHAPES = {"6p2z": ((808,), (13,)), "8p4z": ((968,), (19,))}


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_spaces_and_checkers(name):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make(ENV_IDS[name])
    assert env.observation_space.shape == SHAPES[name][0]
    assert env.action_space.shape == SHAPES[name][1]
    assert env.observation_space.dtype == np.float32
    gym_check(env.unwrapped, skip_render_check=True)
    sb3_check(env.unwrapped, warn=True)


def test_spec_file_kwarg_and_reset_reproducible(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text((cftool.spec.SPEC_DIR / "6p2z.yaml").read_text().replace("name: 6p2z", "name: mine"))
    env = gym.make(ENV_IDS["6p2z"], spec_file=str(path)).unwrapped
    assert env.filter_spec.name == "mine"
    o1, i1 = env.reset(seed=5)
    o2, i2 = env.reset(seed=5)
    o3, _ = env.reset(seed=6)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(i1["offsets"], i2["offsets"])
    assert not np.array_equal(o1, o3)


def test_same_seed_same_instance_as_filter_model():
    """env.reset(seed=s) draws exactly FilterModel.sample(default_rng(s), 1) (simulate --detuned uses it)."""
    from cftool.sim.filter import FilterModel

    spec = resolve_spec("8p4z")
    env = CavityFilterEnv(spec=spec)
    _, info = env.reset(seed=3)
    offsets, nt = FilterModel(spec).sample(np.random.default_rng(3), 1)
    np.testing.assert_array_equal(info["offsets"], offsets[0])
    np.testing.assert_array_equal(info["qu"], nt.qu[0])


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])  # fixed and tunable port couplings
def test_compiled_circuit_matrix_equals_assemble_then_prepare(name):
    """The step's compiled FilterModel.prepared gives the bits of prepare(assemble(...)), parasitics,
    drift, per-resonator Qu and port scales included."""
    from cftool.sim.circuit import prepare
    from cftool.sim.filter import FilterModel

    spec = resolve_spec(name)
    model = FilterModel(spec)
    offsets, nt = model.sample(np.random.default_rng(11), 37)
    assert np.abs(nt.parasitic).max() > 0 and np.abs(nt.drift_mhz).max() > 0
    params = model.parameters(offsets)
    expected = prepare(*model.assemble(params, nt), spec.f0_hz, spec.bw_hz)
    for got, want in zip(model.prepared(params, nt), expected):
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_reward_termination_and_truncation():
    spec = resolve_spec("6p2z")
    env = CavityFilterEnv(spec=spec)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and np.all(np.abs(obs) <= 1.0)
    assert not info["is_success"]
    total = 0
    for t in range(spec.episode.horizon):
        obs, reward, terminated, truncated, info = env.step(np.zeros(spec.n_screws, dtype=np.float32))
        # Untuned: reward is minus the scaled total violation of the measured response.
        assert reward == pytest.approx(-info["violation_db"].sum() * env.core.reward_scale)
        assert reward < 0 and not terminated
        total += 1
        if truncated:
            break
    assert truncated and total == spec.episode.horizon


def test_tuned_filter_gets_bonus_and_terminates():
    """Putting the screws back on θ* with nominal non-tunables meets the spec: +100, terminated."""
    spec = resolve_spec("6p2z")
    env = CavityFilterEnv(spec=spec)
    env.reset(seed=1)
    core = env.core
    core.non_tunables = core.model.nominal_non_tunables(1)
    core.offsets[:] = 0.0
    assert core.masks.evaluate(core.model.nominal_response()).tuned[0], "the nominal design must meet its spec"
    _, reward, terminated, truncated, info = env.step(np.zeros(spec.n_screws, dtype=np.float32))
    assert terminated and not truncated and info["is_success"] and reward == spec.episode.success_bonus


def test_end_stops_limit_screw_travel():
    spec = resolve_spec("6p2z")
    env = CavityFilterEnv(spec=spec)
    env.reset(seed=0)
    for _ in range(int(spec.screws.end_stop) + 3):
        _, _, _, _, info = env.step(np.ones(spec.n_screws, dtype=np.float32))
    np.testing.assert_allclose(info["offsets"], spec.screws.end_stop)


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_batched_sb3_and_single_envs_agree(name):
    """The gymnasium VectorEnv, the SB3 VecEnv and K single envs: the same transitions, resets included."""
    k, seed, steps = 3, 11, 230  # > 2 horizons: truncation autoresets happen
    singles = [gym.make(ENV_IDS[name]).unwrapped for _ in range(k)]
    s_obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    venv = gym.make_vec(ENV_IDS[name], num_envs=k, vectorization_mode="vector_entry_point")
    assert type(venv.unwrapped).__name__ == "CavityFilterVectorEnv"
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    v_obs, _ = venv.reset(seed=seed)
    sb3 = make_sb3_vec_env(k, filter_name=name)
    sb3.seed(seed)
    b_obs = sb3.reset()
    np.testing.assert_allclose(v_obs, s_obs, atol=1e-6)
    np.testing.assert_allclose(b_obs, s_obs, atol=1e-6)
    rng = np.random.default_rng(0)
    dones = 0
    for t in range(steps):
        a = rng.uniform(-0.2, 0.2, (k, singles[0].action_space.shape[0])).astype(np.float32)
        expect_obs, expect_rew, expect_done, final = [], [], [], []
        for e, ai in zip(singles, a):
            o, r, term, trunc, _ = e.step(ai)
            final.append(o)
            if term or trunc:
                o, _ = e.reset()
            expect_obs.append(o)
            expect_rew.append(r)
            expect_done.append(term or trunc)
        v_obs, v_rew, v_term, v_trunc, v_info = venv.step(a)
        b_obs, b_rew, b_done, b_info = sb3.step(a)
        np.testing.assert_allclose(v_obs, np.stack(expect_obs), atol=1e-6)
        np.testing.assert_allclose(b_obs, np.stack(expect_obs), atol=1e-6)
        np.testing.assert_allclose(v_rew, expect_rew, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(b_rew, expect_rew, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(v_term | v_trunc, expect_done)
        np.testing.assert_array_equal(b_done, expect_done)
        for i in np.flatnonzero(expect_done):
            dones += 1
            np.testing.assert_allclose(b_info[i]["terminal_observation"], final[i], atol=1e-6)
            np.testing.assert_allclose(v_info["final_obs"][i], final[i], atol=1e-6)
            assert b_info[i]["TimeLimit.truncated"] == bool(v_trunc[i] and not v_term[i])
    assert dones >= k  # every sub-env went through at least one autoreset


def test_render_rgb_array():
    env = gym.make(ENV_IDS["6p2z"], render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_sac_learns_on_the_sb3_vec_env():
    """SAC on the adapter: 150 steps of 2 envs fill 150 buffer rows; each env is truncated at the horizon
    (step 100), where SB3 stores the adapter's terminal observation (not the reset one) as the next state
    and marks the timeout, and the actor is trained after ``learning_starts``."""
    import torch
    from stable_baselines3 import SAC

    spec = resolve_spec("6p2z")
    env = make_sb3_vec_env(2, filter_name="6p2z", seed=0)
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=50,
        batch_size=32,
        buffer_size=1000,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
    )
    actor = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(total_timesteps=300)
    assert model.num_timesteps == 300
    buf, rows, end = model.replay_buffer, 150, spec.episode.horizon - 1
    assert buf.pos == rows and not buf.full
    assert (buf.rewards[:rows] < 0).all()  # untuned filters: minus the scaled mask violation
    for i in range(2):
        np.testing.assert_array_equal(np.flatnonzero(buf.dones[:rows, i]), [end])
        np.testing.assert_array_equal(np.flatnonzero(buf.timeouts[:rows, i]), [end])
        np.testing.assert_array_equal(buf.next_observations[:end, i], buf.observations[1 : end + 1, i])
        assert not np.allclose(buf.next_observations[end, i], buf.observations[end + 1, i])  # a new filter starts
    assert any(not torch.equal(a, b) for a, b in zip(actor, model.actor.parameters()))
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 13) and np.abs(actions).max() <= 1


def _cores(name, k, seed):
    from cftool.envs.core import TuningCore

    spec = resolve_spec(name)
    batched = TuningCore(spec, num_envs=k)
    singles = [TuningCore(spec, num_envs=1) for _ in range(k)]
    for i in range(k):
        batched.seed(i, seed + i)
        singles[i].seed(0, seed + i)
    return spec, batched, singles


def test_batched_core_equals_single_cores():
    """The counter-based randoms: a batched core and K single cores draw the same instances, jitter
    and noise (resets included), so they agree to the simulator's rounding."""
    spec, batched, singles = _cores("8p4z", 5, 21)
    obs, _ = batched.reset()
    np.testing.assert_allclose(obs, np.concatenate([c.reset()[0] for c in singles]), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(batched.offsets, np.concatenate([c.offsets for c in singles]))
    rng = np.random.default_rng(1)
    for t in range(110):  # past the horizon: every sub-env resets once
        a = rng.uniform(-0.3, 0.3, (5, spec.n_screws))
        result = batched.step(a)
        parts = [c.step(a[i : i + 1]) for i, c in enumerate(singles)]
        np.testing.assert_allclose(result.obs, np.concatenate([p.obs for p in parts]), rtol=0, atol=1e-6)
        np.testing.assert_allclose(result.reward, np.concatenate([p.reward for p in parts]), rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(batched.non_tunables.qu, np.concatenate([c.non_tunables.qu for c in singles]))
        done = np.flatnonzero(result.terminated | result.truncated)
        np.testing.assert_array_equal(done, [i for i, p in enumerate(parts) if p.terminated[0] or p.truncated[0]])
        if done.size:
            new_obs, _ = batched.reset(done)
            np.testing.assert_allclose(
                new_obs, np.concatenate([singles[i].reset()[0] for i in done]), rtol=0, atol=1e-6
            )


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_measured_response_is_what_the_agent_sees(name):
    """``StepResult.measured`` (computed on access) gives the observation and the mask report."""
    from cftool.sim.masks import MaskEvaluator

    spec, core, _ = _cores(name, 40, 3)
    core.reset()
    result = core.step(np.random.default_rng(0).uniform(-1, 1, (40, spec.n_screws)))
    m = result.measured
    parts = [m.s11.real, m.s11.imag, m.s12.real, m.s12.imag, m.s21.real, m.s21.imag, m.s22.real, m.s22.imag]
    expected_obs = np.clip(np.stack(parts, axis=-1).reshape(40, -1), -1.0, 1.0).astype(np.float32)
    np.testing.assert_array_equal(result.obs, expected_obs)
    report = MaskEvaluator(spec).evaluate(m)
    np.testing.assert_allclose(result.report.worst_db, report.worst_db, rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.report.violation_db, report.violation_db, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(result.report.passed, report.passed)
    assert core.last_measured is not None and np.array_equal(core.last_measured.s11, m.s11)


def test_observation_decoder_inverts_the_packing():
    """``cftool.envs.observation`` is the one decoder: ``[K, 8·F]`` (or one ``[8·F]``) back to the
    S-parameters, without a copy for the float64 buffer the core decodes its measured response from."""
    from cftool.envs.observation import observation_sparams, observation_to_s

    spec = resolve_spec("6p2z")
    f = spec.grid.points
    s = np.random.default_rng(0).uniform(-1, 1, (3, 4, f, 2)) @ np.array([1.0, 1j])  # [K, 4, F] complex
    packed = np.stack([s.real, s.imag], axis=-1).transpose(0, 2, 1, 3).reshape(3, 8 * f)  # point-major
    decoded = observation_to_s(packed, f)
    np.testing.assert_array_equal(decoded, s)
    assert np.shares_memory(decoded, packed)
    np.testing.assert_array_equal(observation_to_s(packed[1].astype(np.float32), f)[0], s[1].astype(np.complex64))
    one = observation_sparams(spec, packed[2])
    assert one.batch_size == 1 and np.array_equal(one.freq_hz, spec.freq_hz())
    np.testing.assert_array_equal(np.stack([one.s11[0], one.s12[0], one.s21[0], one.s22[0]]), s[2])


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_measurement_is_the_simulated_response_plus_unbiased_noise(name):
    """Without noise the measured response is the simulator's (the direct solve of the assembled
    circuit, to 1e-12); with it, the difference is zero-mean complex Gaussian noise of the spec's σ in
    each of the 8 real parts, independent between parts."""
    from cftool.envs.core import TuningCore
    from cftool.sim import s_parameters_direct

    spec = resolve_spec(name)
    quiet = spec.model_copy(update={"noise": spec.noise.model_copy(update={"measurement": 0.0})})
    k, sigma = 40, spec.noise.measurement
    actions = np.random.default_rng(0).uniform(-1, 1, (k, spec.n_screws))
    results = {}
    for label, s in (("noisy", spec), ("quiet", quiet)):
        core = TuningCore(s, num_envs=k)
        for i in range(k):
            core.seed(i, 3 + i)
        core.reset()
        results[label] = (core.step(actions).measured, core)
    measured, core = results["quiet"]
    model = core.model
    M, m_s, m_l, qu = model.assemble(model.parameters(core.offsets), core.non_tunables)
    simulated = s_parameters_direct(M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, model.freq_hz)
    np.testing.assert_allclose(measured.stacked(), simulated.stacked(), rtol=0, atol=1e-12)
    noisy, noisy_core = results["noisy"]
    np.testing.assert_array_equal(noisy_core.offsets, core.offsets)  # same instances: only the noise differs
    noise = noisy.stacked() - measured.stacked()  # [K, F, 4] complex
    parts = np.concatenate([noise.real, noise.imag], axis=-1).reshape(-1, 8)  # [K·F, 8] real parts
    n = parts.shape[0]
    assert np.abs(parts.mean(axis=0)).max() < 4 * sigma / np.sqrt(n)  # unbiased (a bias of σ/10 fails)
    np.testing.assert_allclose(parts.std(axis=0), sigma, rtol=0.05)
    correlation = np.corrcoef(parts.T)
    assert np.abs(correlation - np.eye(8)).max() < 4 / np.sqrt(n)


def test_direct_solve_fallback_draws_the_same_noise(monkeypatch):
    """Instances redone by the direct solve get the same noise, observation and masks (to rounding)."""
    import cftool.envs.core as core_module

    spec, core, _ = _cores("6p2z", 9, 5)
    fast_obs, fast_report = core.reset()
    monkeypatch.setattr(core_module, "EIG_CONDITION_LIMIT", 0.5)  # every instance takes the fallback
    core2 = _cores("6p2z", 9, 5)[1]
    slow_obs, slow_report = core2.reset()
    np.testing.assert_allclose(slow_obs, fast_obs, rtol=0, atol=1e-6)
    np.testing.assert_allclose(slow_report.violation_db, fast_report.violation_db, rtol=0, atol=1e-8)
