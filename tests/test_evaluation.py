"""The shared evaluation engine."""

import json

import numpy as np
import pytest

from cftool.agents.base import make_policy
from cftool.evaluation import evaluate_policy, evaluation_seeds, run_episodes, training_seeds, wilson_interval
from cftool.spec import resolve_spec


def test_wilson_interval_known_case():
    # 8 of 10: the Wilson 95 % interval is (0.4902, 0.9433) (Wilson 1927 / Newcombe 1998 table).
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.4902, abs=5e-4)
    assert high == pytest.approx(0.9433, abs=5e-4)
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and high == pytest.approx(0.1611, abs=5e-4)


def test_seed_ranges_are_disjoint():
    train = training_seeds(213, 10_000_000)
    ev = evaluation_seeds(0, 1000)
    assert train.max() < ev.min()
    assert len(np.intersect1d(evaluation_seeds(1, 100), evaluation_seeds(0, 100))) == 0
    with pytest.raises(ValueError):
        training_seeds(10_000, 5)


def test_same_seed_same_numbers_and_independent_of_num_envs():
    spec = resolve_spec("6p2z")
    a = evaluate_policy(make_policy("random", spec, seed=1), spec, n=24, seed=3, num_envs=8)
    b = evaluate_policy(make_policy("random", spec, seed=1), spec, n=24, seed=3, num_envs=8)
    assert json.dumps(a.to_dict(), sort_keys=True) == json.dumps(b.to_dict(), sort_keys=True)  # nan-safe
    np.testing.assert_array_equal(a.returns, b.returns)
    # A deterministic policy's results do not depend on how many filters run side by side.
    c = evaluate_policy(make_policy("zero", spec), spec, n=10, seed=3, num_envs=10)
    d = evaluate_policy(make_policy("zero", spec), spec, n=10, seed=3, num_envs=3)
    np.testing.assert_allclose(c.returns, d.returns, rtol=1e-9)
    assert c.n == 10 and c.success_rate == 0.0 and np.isnan(c.mean_steps)
    # Returns and the masks failed at the end, replayed on a single env per seed (the zero policy never
    # tunes: every episode runs to the horizon).
    from cftool.envs.single import CavityFilterEnv

    env = CavityFilterEnv(spec=spec)
    failures = {m.label: 0 for m in spec.masks}
    returns = []
    for seed in evaluation_seeds(3, 10):
        env.reset(seed=int(seed))
        total, truncated = 0.0, False
        while not truncated:
            _, reward, terminated, truncated, info = env.step(np.zeros(spec.n_screws, np.float32))
            assert not terminated
            total += reward
        returns.append(total)
        for label, violation in zip(failures, info["violation_db"]):
            failures[label] += int(violation > 0)
    np.testing.assert_allclose(c.returns, returns, rtol=1e-9)
    np.testing.assert_array_equal(c.lengths, spec.episode.horizon)
    assert c.failures_per_mask == failures and sum(failures.values()) >= 10
    e = evaluate_policy(make_policy("zero", spec), spec, n=10, seed=4, num_envs=10)
    assert not np.allclose(c.returns, e.returns)


def test_recorded_trajectories_are_complete():
    spec = resolve_spec("6p2z")
    records = []
    seeds = evaluation_seeds(0, 5)
    summaries = run_episodes(
        make_policy("random", spec), spec, seeds, num_envs=2, record=True, on_episode=records.append
    )
    assert sorted(r.seed for r in records) == sorted(int(s) for s in seeds)
    for r in records:
        t = len(r.actions)
        assert r.observations.shape == (t + 1, spec.obs_dim) and r.observations.dtype == np.float32
        assert r.rewards.shape == (t,) and r.violation_db.shape == (t, len(spec.masks))
        assert r.truncations[-1] or r.terminations[-1]
        assert not (r.truncations[:-1] | r.terminations[:-1]).any()
    by_seed = {s.seed: s for s in summaries}
    for r in records:
        assert by_seed[r.seed].episode_return == pytest.approx(r.rewards.sum())
        assert by_seed[r.seed].length == len(r.actions)


def test_recorded_trajectories_replay_on_a_single_env():
    """Slots reused mid-run (the oracle finishes episodes in 1-3 steps, unevenly) record exactly the
    transitions a single env gives for the same seed and actions."""
    from cftool.envs.single import CavityFilterEnv

    spec = resolve_spec("6p2z")
    records = []
    seeds = evaluation_seeds(3, 7)
    run_episodes(make_policy("oracle", spec), spec, seeds, num_envs=3, record=True, on_episode=records.append)
    assert len({len(r.actions) for r in records}) > 1  # uneven lengths: the buffers restart slots mid-run
    env = CavityFilterEnv(spec=spec)
    for r in records:
        obs, _ = env.reset(seed=r.seed)
        np.testing.assert_array_equal(obs, r.observations[0])
        for t, action in enumerate(r.actions):
            obs, reward, terminated, truncated, info = env.step(action)
            np.testing.assert_allclose(obs, r.observations[t + 1], atol=1e-6)
            assert (
                reward == pytest.approx(r.rewards[t])
                and terminated == r.terminations[t]
                and truncated == r.truncations[t]
            )
            assert info["is_success"] == r.infos["success"][t]


def test_metrics_keys():
    spec = resolve_spec("6p2z")
    res = evaluate_policy(make_policy("zero", spec), spec, n=4, seed=0, num_envs=4)
    assert set(res.metrics()) == {
        "eval/success_rate",
        "eval/success_ci_low",
        "eval/success_ci_high",
        "eval/mean_return",
        "eval/mean_steps",
    }
