"""Dreamer throughput: updates/s and env steps/s of the default 6p2z and 8p4z configurations.

For each filter a :class:`~cftool.agents.dreamer.agent.DreamerAgent` with the filter's default
config (:func:`cftool.agents.dreamer.config.default_config`) gets a replay of random-policy
episodes from the batched environment, then runs ``--updates`` timed updates (after one warm-up)
and ``--steps`` timed acting steps (policy + environment, one filter, as the training loop does).
Reported: seconds per update (median), updates/s, acting steps/s, and the env steps/s of training
with one update every ``train_every`` steps,
``1 / (train_every⁻¹ · s_update + s_step)``, and the implied wall-clock to the default total.

Torch runs with flushed denormals and ``--threads`` threads (default: the cores other processes
leave free, as ``cftool train-dreamer`` does). The last line per filter is machine-readable::

    6p2z updates_per_s=<…> env_steps_per_s=<…> minutes_to_total=<…>

Run: ``python benchmarks/dreamer_update.py [--updates 5] [--steps 200] [--threads N] [--filters 6p2z 8p4z]``.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--filters", nargs="+", default=["6p2z", "8p4z"])
    args = parser.parse_args()

    import torch

    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.agents.dreamer.config import default_config
    from cftool.agents.dreamer.train import setup_torch
    from cftool.envs.vector import CavityFilterVectorEnv
    from cftool.spec import resolve_spec

    threads = setup_torch(args.threads)
    print(f"torch {torch.__version__}, {threads} thread(s), flush_denormal on, {platform.processor() or platform.machine()}")
    for name in args.filters:
        spec = resolve_spec(name)
        cfg = default_config(name)
        m = cfg.model
        agent = DreamerAgent(cfg, spec.obs_dim, spec.n_screws, num_envs=1, seed=0)
        env = CavityFilterVectorEnv(num_envs=8, spec=spec)
        replay_env = agent.replay.__class__(spec.obs_dim, spec.n_screws, 8)
        obs, _ = env.reset(seed=0)
        replay_env.add_first(obs)
        rng = np.random.default_rng(0)
        for _ in range(max(cfg.batch_length + 1, 40)):
            act = rng.uniform(-1, 1, (8, spec.n_screws)).astype(np.float32)
            obs, r, term, trunc, info = env.step(act)
            replay_env.add_step(obs, act, r, term, trunc, info.get("final_obs"))
        agent.replay = replay_env
        agent.update()  # warm-up
        times = []
        for _ in range(args.updates):
            t = time.perf_counter()
            agent.update()
            times.append(time.perf_counter() - t)
        s_update = float(np.median(times))
        env1 = CavityFilterVectorEnv(num_envs=1, spec=spec)
        obs, _ = env1.reset(seed=1)
        state, start = None, np.ones(1, bool)
        t = time.perf_counter()
        for _ in range(args.steps):
            act, state = agent.predict(obs, state, start, deterministic=False)
            obs, r, term, trunc, _ = env1.step(act)
            start = term | trunc
        s_step = (time.perf_counter() - t) / args.steps
        train_sps = 1.0 / (s_update / cfg.train_every + s_step)
        minutes = cfg.total_steps / train_sps / 60
        print(
            f"{name}: obs {spec.obs_dim}, {spec.n_screws} screws; deter {m.deter}, {m.stoch}x{m.discrete or 'gauss'} latents, "
            f"units {m.units}, batch {cfg.batch_size}x{cfg.batch_length}, horizon {m.horizon} from {m.imag_starts} starts"
        )
        print(f"  update {s_update:.3f} s (min {min(times):.3f}); acting step {1e3 * s_step:.2f} ms; "
              f"one update every {cfg.train_every} steps -> {train_sps:.2f} env steps/s, {cfg.total_steps:,d} steps in {minutes:.0f} min")  # fmt: skip
        print(f"{name} updates_per_s={1 / s_update:.3f} env_steps_per_s={train_sps:.2f} minutes_to_total={minutes:.1f}", flush=True)


if __name__ == "__main__":
    main()
