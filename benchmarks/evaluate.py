"""Evaluation speed: ``cftool evaluate --policy random --filter 8p4z --n 10000`` against a single-env loop.

* **cftool evaluate**: the command as a user runs it — a subprocess ``python -m cftool evaluate
  --policy random --filter F --n N --seed S --json`` in a temporary folder with its own MLflow store
  (``sqlite:///<tmp>/mlflow.db``), so the time includes starting Python, the imports, the batched
  evaluation on ``--num-envs`` filters at a time (the shared engine,
  :func:`cftool.evaluation.evaluate_policy`) and logging the evaluation run. It runs twice; the
  second run must print the same numbers (everything but ``wall_seconds`` and the run id).
  The ``engine`` row is the evaluation alone, as the command reports it (``wall_seconds``).
* **single-env loop**: a :class:`~cftool.envs.CavityFilterEnv` stepped one action at a time with the
  same random policy, one episode after another on the same evaluation seeds, ``--single-episodes``
  episodes; its time is extrapolated to N episodes by its env steps/s (random episodes all run to the
  100-step horizon, so episodes and steps scale alike).

The issue's target is ≤ 60 s for the command on 10 000 filters of 8p4z on the 2-core development
machine. Other jobs on the machine slow both sides; the load average is printed first. The last line
is machine-readable (one line, wrapped here)::

    8p4z evaluate_seconds=<command> engine_seconds=<engine> single_seconds=<extrapolated>
        ratio=<single / command> reproducible=<true|false>

Run: ``python benchmarks/evaluate.py [--filter 8p4z] [--n 10000] [--num-envs 256] [--single-episodes 100] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cftool.agents.base import RandomPolicy
from cftool.envs import CavityFilterEnv
from cftool.evaluation import evaluation_seeds
from cftool.spec import resolve_spec

#: JSON fields that may differ between two runs with the same seed.
VARYING = ("wall_seconds", "evaluation_run_id")


def run_command(filter_name: str, n: int, seed: int, num_envs: int, folder: Path) -> tuple[dict, float]:
    """(the ``--json`` object, wall seconds) of one ``cftool evaluate`` subprocess in ``folder``."""
    command = [
        sys.executable,
        "-m",
        "cftool",
        "evaluate",
        "--policy",
        "random",
        "--filter",
        filter_name,
        "--n",
        str(n),
        "--seed",
        str(seed),
        "--num-envs",
        str(num_envs),
        "--json",
        "--no-progress",
        "--tracking-uri",
        f"sqlite:///{folder / 'mlflow.db'}",
    ]
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    start = time.perf_counter()
    done = subprocess.run(command, cwd=folder, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"cftool evaluate failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout), seconds


def single_env_loop(filter_name: str, episodes: int, seed: int) -> tuple[int, float]:
    """(env steps, seconds) of ``episodes`` random-policy episodes on one CavityFilterEnv."""
    spec = resolve_spec(filter_name)
    env = CavityFilterEnv(spec=spec)
    policy = RandomPolicy(spec, seed=seed)
    env.reset(seed=0)
    env.step(env.action_space.sample())  # warm-up: compiled kernels
    steps = 0
    start = time.perf_counter()
    for episode_seed in evaluation_seeds(seed, episodes):
        obs, _ = env.reset(seed=int(episode_seed))
        done = False
        while not done:
            action = policy.predict(obs[None])[0][0]
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            steps += 1
    return steps, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filter", default="8p4z")
    parser.add_argument("--n", type=int, default=10_000, help="evaluation filters of the command")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument(
        "--single-episodes", type=int, default=100, help="episodes of the single-env loop (extrapolated to --n)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    load = os.getloadavg()[0]
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at the start; "
        f"{args.filter}, random policy, n = {args.n:,d}, seed {args.seed}"
    )
    folder = Path(tempfile.mkdtemp(prefix="cftool-bench-evaluate-"))
    try:
        first, first_s = run_command(args.filter, args.n, args.seed, args.num_envs, folder)
        second, second_s = run_command(args.filter, args.n, args.seed, args.num_envs, folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    steps, single_s = single_env_loop(args.filter, args.single_episodes, args.seed)

    same = {k: v for k, v in first.items() if k not in VARYING} == {k: v for k, v in second.items() if k not in VARYING}
    command_s = min(first_s, second_s)
    engine_s = min(first["wall_seconds"], second["wall_seconds"])
    env_steps = int(first["env_steps"])
    single_rate = steps / single_s
    single_total = env_steps / single_rate  # the single loop's time for the command's env steps
    rows = [
        (f"cftool evaluate ({args.num_envs} filters at a time)", args.n, command_s, env_steps),
        ("  of which the evaluation (engine)", args.n, engine_s, env_steps),
        (f"single-env loop ({args.single_episodes} episodes, scaled)", args.n, single_total, env_steps),
    ]
    print(f"{'':46s} {'episodes':>8s} {'seconds':>8s} {'episodes/s':>10s} {'env steps/s':>11s} {'vs single':>9s}")
    for name, episodes, seconds, n_steps in rows:
        print(
            f"{name:46s} {episodes:8,d} {seconds:8.1f} {episodes / seconds:10,.0f} "
            f"{n_steps / seconds:11,.0f} {single_total / seconds:8.1f}x"
        )
    print(
        f"the two command runs took {first_s:.1f} s and {second_s:.1f} s; "
        f"load average {os.getloadavg()[0]:.1f} at the end"
    )
    print(f"target ≤ 60 s for {args.n:,d} filters: {'met' if command_s <= 60 else 'NOT met'} ({command_s:.1f} s)")
    print(
        f"same seed, same numbers: {'yes' if same else 'NO'} (success {100 * first['success_rate']:.2f} %, "
        f"mean return {first['mean_return']:.3f}, {first['successes']} of {first['n']} tuned)"
    )
    print(
        f"{args.filter} evaluate_seconds={command_s:.1f} engine_seconds={engine_s:.1f} "
        f"single_seconds={single_total:.1f} "
        f"ratio={single_total / command_s:.2f} reproducible={'true' if same else 'false'}"
    )
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
