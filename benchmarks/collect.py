"""Collection throughput: ``cftool collect`` on the batched env against a single-env loop.

Both sides play the random policy on 8p4z and store every episode in a Minari-layout dataset with
the same :class:`~cftool.data.DatasetWriter` (gzip, undo journal, one commit per episode):

* **batched**: :func:`cftool.collect.collect` — ``run_episodes`` on ``--num-envs`` filters in one
  :class:`~cftool.envs.core.TuningCore`, ``--episodes`` episodes (default 1000);
* **single-env loop**: a :class:`~cftool.envs.single.CavityFilterEnv` stepped one action at a time
  (``reset(seed=...)`` per episode, the same training seeds), ``--single-episodes`` episodes; its
  rate is scaled to the batched episode count. It runs twice, with the writer's background thread
  (compressing and writing) and synchronously in the loop; the faster of the two is the baseline (in
  a Python-bound loop the background thread's GIL hand-offs can cost more than the writing).

Steps/s count environment steps (all episodes of the random policy run to the 100-step horizon).
The env-only rows repeat both without storing anything, to show what the dataset writing costs.
The "CPU s" column is the process's CPU time (every thread, user + system): spread over every core
it bounds the collection's time from below, and so the ratio from above (``cpu_bound_ratio``),
however well the simulation, compression and HDF5 writing overlap. The last line is
machine-readable::

    8p4z collect_steps_per_s=<batched> single_steps_per_s=<single> ratio=<batched / single> cpu_bound_ratio=<f>

Each configuration runs ``--repeats`` times, alternating, and the best rate is reported (the run
least disturbed by other jobs on a shared machine; the median is printed too).

Run: ``python benchmarks/collect.py [--episodes 1000] [--num-envs 256] [--single-episodes 40]
[--repeats 3]``. The datasets go to a temporary folder (``--root``) that is removed afterwards.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from cftool.agents.base import RandomPolicy
from cftool.collect import collect
from cftool.data import DatasetWriter
from cftool.envs.single import CavityFilterEnv, make_spaces
from cftool.evaluation import run_episodes, training_seeds
from cftool.spec import resolve_spec


def single_env_loop(spec, episodes: int, root: Path | None, threaded: bool = True) -> tuple[int, float]:
    """(steps, seconds) of a CavityFilterEnv loop; stores the episodes when ``root`` is given, with
    the writer compressing and writing in its background thread (``threaded``) or in the loop itself."""
    env = CavityFilterEnv(spec=spec)
    policy = RandomPolicy(spec, seed=0)
    writer = None
    if root is not None:
        obs_space, act_space = make_spaces(spec)
        writer = DatasetWriter.create(
            root / "single" / "data",
            dataset_id="bench/single-v0",
            observation_space=obs_space,
            action_space=act_space,
            threaded=threaded,
        )
    steps = 0
    start = time.perf_counter()
    for seed in training_seeds(1, episodes):
        obs, info = env.reset(seed=int(seed))
        observations, actions, rewards, terms, truncs, success, violation = [obs], [], [], [], [], [], []
        done = False
        while not done:
            action = policy.predict(obs[None])[0][0]
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if writer is not None:
                observations.append(obs)
                actions.append(action)
                rewards.append(reward)
                terms.append(terminated)
                truncs.append(truncated)
                success.append(info["is_success"])
                violation.append(info["violation_db"])
            steps += 1
        if writer is not None:
            writer.append(
                np.asarray(observations),
                np.asarray(actions),
                np.asarray(rewards),
                np.asarray(terms),
                np.asarray(truncs),
                infos={"success": np.asarray(success), "violation_db": np.asarray(violation)},
                seed=int(seed),
            )
    if writer is not None:
        writer.close()
    return steps, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filter", default="8p4z")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes of the batched collection")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--single-episodes", type=int, default=40, help="episodes of the single-env loop (scaled)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="rounds (the best is reported: least disturbed by other jobs)"
    )
    parser.add_argument(
        "--root", type=Path, default=None, help="where the temporary datasets go (default: a temp folder)"
    )
    parser.add_argument("--skip-env-only", action="store_true", help="leave out the rows without dataset writing")
    args = parser.parse_args()

    spec = resolve_spec(args.filter)
    root = Path(tempfile.mkdtemp(prefix="cftool-bench-", dir=args.root))
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
        f"{args.filter}, random policy, horizon {spec.episode.horizon}; best of {args.repeats}"
    )
    names = [
        "single-env loop + dataset",
        f"cftool collect, {args.num_envs} envs",
        "single-env loop + dataset, sync writer",
    ]
    if not args.skip_env_only:
        names += ["single-env loop, env only", f"run_episodes, {args.num_envs} envs, env only"]
    runs: dict[str, list[tuple[int, int, float, float]]] = {
        name: [] for name in names
    }  # (episodes, steps, seconds, CPU seconds)
    size_mb = 0.0
    try:
        single_env_loop(spec, 1, None)  # warm-up (imports, compiled kernels)
        run_episodes(RandomPolicy(spec), spec, list(range(8)), num_envs=8)
        for rep in range(args.repeats):
            cpu = time.process_time()
            steps, seconds = single_env_loop(spec, args.single_episodes, root / f"single{rep}")
            runs[names[0]].append((args.single_episodes, steps, seconds, time.process_time() - cpu))
            shutil.rmtree(root / f"single{rep}", ignore_errors=True)
            # The background writer thread competes with a Python-bound loop for the GIL
            # (measured: it can halve the loop's rate), so the baseline is the faster of both writers.
            cpu = time.process_time()
            steps, seconds = single_env_loop(spec, args.single_episodes, root / f"sync{rep}", threaded=False)
            runs[names[2]].append((args.single_episodes, steps, seconds, time.process_time() - cpu))
            shutil.rmtree(root / f"sync{rep}", ignore_errors=True)

            start, cpu = time.perf_counter(), time.process_time()
            result = collect(
                spec, "random", args.episodes, f"bench/batched{rep}-v0", root=root, num_envs=args.num_envs, seed=0
            )
            runs[names[1]].append(
                (result.new_episodes, result.new_steps, time.perf_counter() - start, time.process_time() - cpu)
            )
            folder = root / "bench" / f"batched{rep}-v0"
            size_mb = sum(p.stat().st_size for p in (folder / "data").iterdir()) / 1e6
            shutil.rmtree(folder, ignore_errors=True)

            if not args.skip_env_only:
                cpu = time.process_time()
                steps, seconds = single_env_loop(spec, args.single_episodes, None)
                runs[names[3]].append((args.single_episodes, steps, seconds, time.process_time() - cpu))
                start, cpu = time.perf_counter(), time.process_time()
                summaries = run_episodes(
                    RandomPolicy(spec), spec, training_seeds(2, args.episodes), num_envs=args.num_envs
                )
                runs[names[4]].append(
                    (
                        args.episodes,
                        sum(s.length for s in summaries),
                        time.perf_counter() - start,
                        time.process_time() - cpu,
                    )
                )
    finally:
        shutil.rmtree(root, ignore_errors=True)

    best = {name: max(r, key=lambda x: x[1] / x[2]) for name, r in runs.items()}
    rate = {name: b[1] / b[2] for name, b in best.items()}
    median = {name: float(np.median([x[1] / x[2] for x in r])) for name, r in runs.items()}
    per_episode = best[names[1]][1] / best[names[1]][0]
    print(
        f"{'':38s} {'episodes':>8s} {'steps':>8s} {'time s':>7s} {'CPU s':>6s} "
        f"{'steps/s':>9s} {'median':>9s} {'1000 episodes':>14s}"
    )
    for name in names:
        episodes, steps, seconds, cpu = best[name]
        print(
            f"{name:38s} {episodes:8d} {steps:8d} {seconds:7.1f} {cpu:6.1f} {rate[name]:9,.0f} "
            f"{median[name]:9,.0f} {1000 * per_episode / rate[name]:12.1f} s"
        )
    single = max(rate[names[0]], rate[names[2]])  # the faster baseline
    ratio = rate[names[1]] / single
    # The collection's CPU time (every thread, user + system) spread over every core bounds its time
    # from below, so the ratio from above, however well the work overlaps.
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    episodes, steps, _, cpu = best[names[1]]
    ceiling = single and (steps / (cpu / cores)) / single
    print(
        f"cftool collect used {cpu:.1f} CPU s: on {cores} cores at least {cpu / cores:.1f} s, "
        f"so at most {ceiling:.1f}x the single-env loop"
    )
    line = f"batched / faster single-env loop, both storing: {ratio:.1f}x"
    if not args.skip_env_only:
        line += f"; env only: {rate[names[4]] / rate[names[3]]:.1f}x"
    print(f"{line}; dataset {size_mb:.0f} MB for {args.episodes} episodes")
    print(
        f"{args.filter} collect_steps_per_s={rate[names[1]]:.0f} single_steps_per_s={single:.0f} "
        f"ratio={ratio:.2f} cpu_bound_ratio={ceiling:.2f}"
    )


if __name__ == "__main__":
    main()
