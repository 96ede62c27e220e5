"""SAC training step on 8p4z: cftool's :class:`~cftool.agents.sac.fast.FastSAC` against plain SB3.

Both train on cftool's 8p4z environment built as ``cftool train-sac`` builds it
(:func:`cftool.training.sac.make_env`: SB3's ``VecMonitor`` over the batched core, one filter):

* **cftool**: ``FastSAC("MlpPolicy", env, seed=..., device="cpu", **SACHyperparams().sb3_kwargs())``
  — SB3's defaults, as :mod:`cftool.agents.sac` passes them;
* **plain SB3**: ``SAC("MlpPolicy", env, seed=...)`` with every other argument at its default.

``--compute-dtype bfloat16`` times cftool's step with bfloat16 products (``cftool train-sac --set
compute_dtype=bfloat16``) and, as a third model in the same rounds, cftool's default float32 step.

A training step is what ``model.learn`` does per environment step at SB3's defaults: one action
from the policy, one environment step, storing the transition, one gradient step (batch 256).
After the random warm-up (``learning_starts`` = 100 steps) and ``--warmup`` training steps each,
the two models run ``--rounds`` rounds of ``--steps`` steps each, alternating (which one goes
first alternates too), so both see the same machine load. Reported per model: the median and best
steps/s over the rounds and the CPU seconds per step (every thread); ``speedup`` is the ratio of
the medians. Torch runs with ``--threads`` threads (default: every core this process may use) and
flushed denormals, ``OMP_WAIT_POLICY=PASSIVE`` (as ``cftool train-sac`` sets them), for both.

``--profile`` first times the parts of each model's step (ms per step, wall clock): SB3's
``SAC.train`` re-run part by part on SB3's own objects (the same calls in the same order), and
FastSAC's step through its ``mark`` hook, in chunks that alternate with chunks of ``model.learn``;
"rest of learn()" is the whole step's time minus the parts (SB3's rollout loop: storing the
transition, callbacks, bookkeeping; noise can make it negative).

The last line is machine-readable::

    8p4z sac_steps_per_s=<cftool> sb3_steps_per_s=<plain SB3> speedup=<ratio>

(with ``--compute-dtype bfloat16``, ``<cftool>`` is the bfloat16 step, and the line before it gives
the float32 step's figures the same way).

Run (with nothing else training): ``/work/runs/quiet.sh .venv/bin/python benchmarks/sac_step.py
[--rounds 5] [--steps 60] [--threads N] [--profile]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time


def _make_env(spec, seed: int):
    """The training env of ``cftool train-sac`` (one filter)."""
    from cftool.training.sac import make_env

    return make_env(spec, 1, seed)


def _quiet_logger(model) -> None:
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))  # no /tmp/SB3-<time> folder per learn()


def _learn(model, steps: int) -> tuple[float, float]:
    """Wall and CPU seconds of ``steps`` more training steps."""
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps, reset_num_timesteps=False, log_interval=None)
    return time.perf_counter() - wall, time.process_time() - cpu


# --- profile -------------------------------------------------------------------------------------


class _Timer:
    def __init__(self):
        self.totals: dict[str, float] = {}
        self.last = time.perf_counter()

    def start(self) -> None:
        self.last = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + now - self.last
        self.last = now


def _sb3_train_parts(model, mark) -> None:
    """``stable_baselines3.SAC.train(gradient_steps=1, batch_size)``, the same calls in the same
    order (SB3 2.x), with ``mark`` after each part."""
    import torch as th
    from stable_baselines3.common.utils import polyak_update
    from torch.nn import functional as F

    self = model
    self.policy.set_training_mode(True)
    optimizers = [self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer]
    self._update_learning_rate(optimizers)
    replay_data = self.replay_buffer.sample(self.batch_size, env=self._vec_normalize_env)
    discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
    mark("replay sample")
    actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
    log_prob = log_prob.reshape(-1, 1)
    mark("actor forward (obs)")
    ent_coef = th.exp(self.log_ent_coef.detach())
    ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
    ent_coef_loss.item()
    ent_coef.item()
    self.ent_coef_optimizer.zero_grad()
    ent_coef_loss.backward()
    self.ent_coef_optimizer.step()
    mark("entropy coefficient (loss, Adam)")
    with th.no_grad():
        next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
        mark("actor forward (next_obs)")
        next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
        next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
        next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
        target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
    mark("target critics forward")
    current_q_values = self.critic(replay_data.observations, replay_data.actions)
    critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
    critic_loss.item()
    mark("critics forward (critic loss)")
    self.critic.optimizer.zero_grad()
    critic_loss.backward()
    mark("critics backward")
    self.critic.optimizer.step()
    mark("critic Adam")
    q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
    min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
    actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
    actor_loss.item()
    mark("critics forward (actor loss)")
    self.actor.optimizer.zero_grad()
    actor_loss.backward()
    mark("actor loss backward (critics and actor)")
    self.actor.optimizer.step()
    mark("actor Adam")
    polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
    polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
    mark("target Polyak update")
    self._n_updates += 1


def _profile(model, env, steps: int, fast: bool, chunk: int = 10) -> dict[str, float]:
    """ms per step of each part of ``steps`` steps (acting, env step, training step), in chunks of
    ``chunk`` steps that alternate with as many steps of ``model.learn`` (the whole step), so both
    see the same machine load."""
    timer = _Timer()
    obs = env.reset()
    whole = 0.0
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        for _ in range(n):
            timer.start()
            action, _ = model.predict(obs, deterministic=False)
            timer("policy forward (acting)")
            obs, _, _, _ = env.step(action)
            timer("env step")
            if fast:
                step = model._fast_step()
                if step is None:
                    raise SystemExit(f"FastSAC does not run its fast step here: {model.fast_path}")
                model._update_learning_rate([model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer])
                losses = step.step(
                    model.batch_size, model.gamma, model.tau, float(model.target_entropy), True, None, mark=timer
                )
                for value in losses:
                    value.item()
                timer("losses to the logger")
            else:
                _sb3_train_parts(model, timer)
        whole += _learn(model, n)[0]
        done += n
    parts = {k: 1000 * v / steps for k, v in timer.totals.items()}
    parts["rest of learn() (whole step - parts)"] = 1000 * whole / steps - sum(parts.values())
    parts["whole step (learn())"] = 1000 * whole / steps
    return parts


def _print_profile(profiles: dict[str, dict[str, float]]) -> None:
    print("\nProfile, ms per training step (wall clock):")
    for label, parts in profiles.items():
        print(f"  {label}")
        body = [(k, v) for k, v in parts.items() if k != "whole step (learn())"]
        for name, ms in body:
            print(f"    {name:42s} {ms:8.2f}")
        print(f"    {'whole step (learn())':42s} {parts['whole step (learn())']:8.2f}")


# --- main ----------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=60, help="training steps per round and model")
    parser.add_argument("--warmup", type=int, default=20, help="training steps per model before timing")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: every usable core)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="time each part of the step first")
    parser.add_argument("--profile-steps", type=int, default=60)
    parser.add_argument(
        "--compute-dtype", choices=("float32", "bfloat16"), default="float32", help="cftool's product dtype"
    )
    args = parser.parse_args()
    for name in ("rounds", "steps", "profile_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.warmup < 0:
        parser.error("--warmup must be at least 0")

    from cftool.agents.sac import SACHyperparams
    from cftool.training import setup_torch

    if args.threads is None:
        args.threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = setup_torch(args.threads)  # OMP_WAIT_POLICY=PASSIVE, threads, flushed denormals
    import stable_baselines3
    import torch
    from stable_baselines3 import SAC

    from cftool.agents.sac.fast import FastSAC
    from cftool.spec import resolve_spec

    spec = resolve_spec("8p4z")
    print(
        f"torch {torch.__version__}, stable-baselines3 {stable_baselines3.__version__}, {threads} thread(s),"
        f" OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {platform.processor() or platform.machine()},"
        f" {os.cpu_count()} CPUs; 8p4z obs {spec.obs_dim}, actions {spec.n_screws}"
    )
    hyper = SACHyperparams()

    def fast_sac(compute_dtype: str):
        model = FastSAC(
            "MlpPolicy", _make_env(spec, args.seed), seed=args.seed, device="cpu", verbose=0, **hyper.sb3_kwargs()
        )
        model.compute_dtype = compute_dtype
        return model

    models = {
        "cftool": fast_sac(args.compute_dtype),
        "sb3": SAC("MlpPolicy", _make_env(spec, args.seed), seed=args.seed),
    }
    if args.compute_dtype != "float32":
        models["cftool-float32"] = fast_sac("float32")
    for model in models.values():
        _quiet_logger(model)
        _learn(model, model.learning_starts + args.warmup)
    for name, model in models.items():
        if name != "sb3" and model.fast_path != "fast":
            raise SystemExit(f"FastSAC fell back to SB3's step: {model.fast_path}")

    if args.profile:
        profiles = {
            "plain SB3 SAC": _profile(models["sb3"], _make_env(spec, args.seed + 1), args.profile_steps, fast=False),
            f"cftool FastSAC ({args.compute_dtype})": _profile(
                models["cftool"], _make_env(spec, args.seed + 1), args.profile_steps, fast=True
            ),
        }
        _print_profile(profiles)
        print()

    rates: dict[str, list[float]] = {k: [] for k in models}
    cpu: dict[str, list[float]] = {k: [] for k in models}
    for r in range(args.rounds):
        order = list(models) if r % 2 == 0 else list(models)[::-1]  # who goes first alternates
        row = []
        for name in order:
            wall, cpu_s = _learn(models[name], args.steps)
            rates[name].append(args.steps / wall)
            cpu[name].append(cpu_s / args.steps)
            row.append(f"{name} {args.steps / wall:6.2f} steps/s ({1000 * cpu_s / args.steps:6.1f} CPU ms/step)")
        print(f"round {r + 1}: " + ",  ".join(row), flush=True)

    med = {k: statistics.median(v) for k, v in rates.items()}
    labels = {"cftool": f"cftool FastSAC ({args.compute_dtype})", "sb3": "plain SB3 SAC"}
    labels.update({"cftool-float32": "cftool FastSAC (float32)"} if "cftool-float32" in models else {})
    for name, label in labels.items():
        print(
            f"{label:26s} median {med[name]:6.2f} steps/s, best {max(rates[name]):6.2f},"
            f" {1000 * statistics.median(cpu[name]):6.1f} CPU ms/step"
        )
    if "cftool-float32" in med:
        print(
            f"8p4z float32 sac_steps_per_s={med['cftool-float32']:.2f} sb3_steps_per_s={med['sb3']:.2f}"
            f" speedup={med['cftool-float32'] / med['sb3']:.2f}"
            f" (bfloat16 against float32: {med['cftool'] / med['cftool-float32']:.2f}x)"
        )
    speedup = med["cftool"] / med["sb3"]
    print(f"8p4z sac_steps_per_s={med['cftool']:.2f} sb3_steps_per_s={med['sb3']:.2f} speedup={speedup:.2f}")


if __name__ == "__main__":
    main()
