"""Dreamer update time: the former commit's against the working tree's, side by side from one run.

Two worker processes build the same agent (:func:`cftool.agents.dreamer.config.default_config` of
the filter, seed 0) on the same replay (random-policy episodes of the batched environment, made
once by this process and handed to both), one importing ``cftool`` from a git worktree of the
former commit (``--old``, default c25ab37, the last commit before the faster update; made in a
temporary directory and removed afterwards, or ``--old-tree`` to reuse one), the other from this
checkout. Rounds alternate between them (old–new, then new–old, …) and over the thread counts;
each round sets the threads, runs one untimed update and then ``--updates`` timed ones
(``agent.update()``: batch sampling, world model, actor, critic, optimiser steps). Reported per
thread count: the median and the fastest update of each side, the ratios of the medians and of the
fastest, and the median CPU time of an update (all threads; on a busy machine the wall time grows,
this less so).

Both workers flush denormals and let OpenMP threads sleep while they wait (``OMP_WAIT_POLICY=PASSIVE``),
as the trainer does. Then the new agent's acting step (policy + one environment, ``--steps``) gives
the env steps/s of training at the config's update rate, ``1 / (updates_per_env_step · s_update + s_step)``,
and the wall-clock to the default total. Machine-readable lines::

    6p2z threads=<n> old_s=<…> new_s=<…> speedup=<…>
    6p2z updates_per_s=<…> env_steps_per_s=<…> minutes_to_total=<…>

Each round also sets the agent's ``threads`` to the round's count, as the trainer does, so with
``overlap_updates`` (the default) the two-thread rows overlap the update's halves, one torch thread
each; ``--variant overlap_updates=false`` times the sequential update beside it.

``--variant K=V,K=V`` adds a third worker, the working tree with those config overrides (e.g.
``batch_size=32,train_every=4,model.imag_starts=256``: the same replay ratio in fewer, larger
updates; ``model.compute_dtype=float32``: the float32 products beside 6p2z's bfloat16 default), timed
in the same rounds; since its updates per env step may differ, it is compared per env step (seconds
of update per env step, its wall-clock to the default total)::

    6p2z variant threads=<n> new_ms_per_env_step=<…> variant_ms_per_env_step=<…> speedup=<…>

Run with nothing else running (other processes on the cores slow both sides, two threads most)::

    python benchmarks/dreamer_update.py [--threads 1 2] [--rounds 6] [--updates 3] [--steps 200]
        [--profile K] [--filters 6p2z] [--old c25ab37 | --old-tree PATH] [--variant K=V,...]

``--profile K`` adds a table of one update by section (encoder, posterior loop, decoder, KL, world
model backward and step, imagination, actor backward and step, critic backward and step, clipping,
the rest) for both sides, timed by wrapping the modules' methods.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OLD_COMMIT = "c25ab37"


# --- worker (runs in its own process, importing cftool from --root) ---------------------------------
def worker(root: str, data_file: str, filter_name: str, overrides: str = "") -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # import cftool from ``root``: drop the editable install's finder, which would take /work/main's
    sys.meta_path[:] = [f for f in sys.meta_path if not type(f).__module__.startswith("__editable__")]
    sys.path.insert(0, root)
    import torch

    import cftool
    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.agents.dreamer.config import default_config
    from cftool.agents.dreamer.replay import SequenceReplay

    if not Path(cftool.__file__).resolve().is_relative_to(Path(root).resolve()):
        raise SystemExit(f"worker imported cftool from {cftool.__file__}, not from {root}")
    torch.set_flush_denormal(True)
    with np.load(data_file) as f:
        data = {k: f[k] for k in f.files}
    obs_dim, action_dim = int(data.pop("obs_dim")), int(data.pop("action_dim"))
    cfg = default_config(filter_name)
    if overrides:
        from cftool.config import apply_overrides

        apply_overrides(cfg, overrides.split(","))
        cfg.validate()
    agent = DreamerAgent(cfg, obs_dim, action_dim, num_envs=1, seed=0)
    agent.replay = SequenceReplay(obs_dim, action_dim, int(data["num_streams"]))
    agent.replay.streams.clear()
    agent.replay.load_chunks([data])
    agent.update()  # first-call costs (allocator, lazy inits) out of the timings

    def reply(obj) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    reply({"ready": True, "cftool": str(Path(cftool.__file__).parent), "torch": torch.__version__})
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "run":  # run K THREADS
            k, threads = int(cmd[1]), int(cmd[2])
            torch.set_num_threads(threads)
            if hasattr(agent, "overlaps"):  # a tree with overlapped updates: it pins its threads as in training
                agent.threads = threads
            agent.update()
            times, cpu = [], []
            for _ in range(k):
                t, c = time.perf_counter(), time.process_time()
                agent.update()
                times.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            reply({"times": times, "cpu": cpu, "threads": torch.get_num_threads()})
        elif cmd[0] == "profile":  # profile K THREADS: per-section times of K updates
            torch.set_num_threads(int(cmd[2]))
            reply({"sections": profile_sections(agent, int(cmd[1]))})
        elif cmd[0] == "act":  # act STEPS THREADS: policy + environment steps, one filter
            from cftool.envs.vector import CavityFilterVectorEnv
            from cftool.spec import resolve_spec

            steps, threads = int(cmd[1]), int(cmd[2])
            torch.set_num_threads(threads)
            env = CavityFilterVectorEnv(num_envs=1, spec=resolve_spec(filter_name))
            obs, _ = env.reset(seed=1)
            state, start = None, np.ones(1, bool)
            for warm in (True, False):
                t = time.perf_counter()
                for _ in range(20 if warm else steps):
                    act, state = agent.predict(obs, state, start, deterministic=False)
                    obs, _, term, trunc, _ = env.step(act)
                    start = term | trunc
            ratio = getattr(cfg, "replay_ratio", None)  # replayed env steps per env step, where the config has it
            per_step = ratio / (cfg.batch_size * cfg.batch_length) if ratio else 1.0 / cfg.train_every
            reply(
                {
                    "s_step": (time.perf_counter() - t) / steps,
                    "updates_per_env_step": per_step,
                    "total_steps": cfg.total_steps,
                }
            )


SECTIONS = (
    "wm: encoder forward",
    "wm: posterior loop forward",
    "wm: decoder forward + loss",
    "wm: KL",
    "wm: backward",
    "wm: optimiser step",
    "ac: imagination forward",
    "ac: actor backward",
    "ac: actor optimiser step",
    "ac: critic backward",
    "ac: critic optimiser step",
    "clip gradient norms",
    "other (losses, heads' forward, returns, metrics)",
)


def profile_sections(agent, k: int) -> dict[str, float]:
    """Seconds per update in each section, medians over ``k`` updates, timed by wrapping the modules'
    methods (the same names in the old and the new code). The clock is the thread's CPU time with one
    torch thread (robust to other processes), else the wall clock."""
    import torch
    from torch import nn

    clock = time.thread_time if torch.get_num_threads() == 1 else time.perf_counter
    spent: dict[str, float] = {}
    saved = []

    def wrap(obj, name, label):
        fn = getattr(obj, name)

        def timed(*args, **kwargs):
            t = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[label] = spent.get(label, 0.0) + clock() - t

        saved.append((obj, name, obj.__dict__.get(name)))
        setattr(obj, name, timed)

    wm, ac = agent.wm, agent.ac
    wrap(wm.encoder, "forward", SECTIONS[0])
    wrap(wm.rssm, "observe", SECTIONS[1])
    wrap(wm.decoder, "loss", SECTIONS[2])
    wrap(wm.rssm, "kl_loss", SECTIONS[3])
    wrap(ac, "imagine", SECTIONS[6])
    for opt, label in ((wm.opt, SECTIONS[5]), (ac.actor_opt, SECTIONS[8]), (ac.critic_opt, SECTIONS[10])):
        wrap(opt, "step", label)
    backward, clip = torch.Tensor.backward, nn.utils.clip_grad_norm_
    order = iter(())

    def timed_backward(self, *args, **kwargs):  # world model, actor, (α,) critic, in this order
        label = next(order, None)
        t = clock()
        backward(self, *args, **kwargs)
        if label:
            spent[label] = spent.get(label, 0.0) + clock() - t

    def timed_clip(*args, **kwargs):
        t = clock()
        out = clip(*args, **kwargs)
        spent[SECTIONS[11]] = spent.get(SECTIONS[11], 0.0) + clock() - t
        return out

    torch.Tensor.backward, nn.utils.clip_grad_norm_ = timed_backward, timed_clip
    per_update: dict[str, list[float]] = {name: [] for name in SECTIONS}
    try:
        for _ in range(k):
            spent.clear()
            alpha = [None] if ac.log_alpha is not None else []
            order = iter([SECTIONS[4], SECTIONS[7], *alpha, SECTIONS[9]])
            t = clock()
            agent.update()
            total = clock() - t
            spent[SECTIONS[12]] = total - sum(spent.values())
            for name in SECTIONS:
                per_update[name].append(spent.get(name, 0.0))
            per_update.setdefault("total", []).append(total)
    finally:
        torch.Tensor.backward, nn.utils.clip_grad_norm_ = backward, clip
        for obj, name, before in saved:
            if before is None:
                delattr(obj, name)
            else:
                setattr(obj, name, before)
    return {name: float(np.median(v)) for name, v in per_update.items()}


# --- driver ----------------------------------------------------------------------------------------
def make_replay(filter_name: str, path: Path, envs: int = 8, steps: int = 40) -> None:
    """Random-policy episodes of ``envs`` sub-environments, ``steps`` steps, as a replay chunk file."""
    from cftool.agents.dreamer.replay import SequenceReplay
    from cftool.envs.vector import CavityFilterVectorEnv
    from cftool.spec import resolve_spec

    spec = resolve_spec(filter_name)
    env = CavityFilterVectorEnv(num_envs=envs, spec=spec)
    replay = SequenceReplay(spec.obs_dim, spec.n_screws, envs)
    obs, _ = env.reset(seed=0)
    replay.add_first(obs)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        act = rng.uniform(-1, 1, (envs, spec.n_screws)).astype(np.float32)
        obs, r, term, trunc, info = env.step(act)
        replay.add_step(obs, act, r, term, trunc, info.get("final_obs"))
    np.savez(path, obs_dim=spec.obs_dim, action_dim=spec.n_screws, **replay.chunk_since([0] * envs))


class Worker:
    def __init__(self, name: str, root: Path, data: Path, filter_name: str, threads: int, overrides: str = ""):
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            str(root),
            "--data",
            str(data),
            "--filters",
            filter_name,
        ]
        if overrides:
            cmd += ["--worker-set", overrides]
        self.name = name
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=str(root)
        )
        self.info = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"the {self.name} worker exited (code {self.proc.wait()})")
        return json.loads(line)

    def ask(self, command: str) -> dict:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--updates", type=int, default=3, help="timed updates per round")
    parser.add_argument("--steps", type=int, default=200, help="acting steps for the env-steps/s line (0: skip)")
    parser.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="K",
        help="also time each section of K updates per side, one thread (0: skip)",
    )
    parser.add_argument("--filters", nargs="+", default=["6p2z"])
    parser.add_argument("--old", default=OLD_COMMIT, help="the former commit (a temporary git worktree)")
    parser.add_argument("--old-tree", type=Path, default=None, help="an existing checkout of the former code instead")
    parser.add_argument(
        "--variant",
        default="",
        metavar="K=V,...",
        help="also time the working tree with these config overrides, per env step (e.g. batch_size=32,train_every=4)",
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--worker-set", help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args.worker, args.data, args.filters[0], args.worker_set or "")
    if min(args.threads) < 1 or args.rounds < 1 or args.updates < 1:
        parser.error("--threads, --rounds and --updates must be at least 1")
    if args.profile < 0 or args.steps < 0:
        parser.error("--profile and --steps must be >= 0")

    with tempfile.TemporaryDirectory(prefix="dreamer-update-") as tmp:
        old_tree = args.old_tree
        made_tree = old_tree is None
        if made_tree:
            old_tree = Path(tmp) / "old"
            done = subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old_tree), args.old],
                capture_output=True,
                text=True,
                check=False,
            )
            if done.returncode != 0:
                raise SystemExit(f"git worktree add {args.old}: {done.stderr.strip()}")
        try:
            run(args, Path(old_tree), Path(tmp))
        finally:
            if made_tree:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)],
                    capture_output=True,
                    check=False,
                )


def run(args, old_tree: Path, tmp: Path) -> None:
    import torch

    git = ["git", "-C", str(old_tree), "rev-parse", "--short", "HEAD"]
    old_rev = subprocess.run(git, capture_output=True, text=True, check=False).stdout.strip()
    print(
        f"torch {torch.__version__}, {os.cpu_count()} cores ({platform.processor() or platform.machine()}), "
        f"flush_denormal on, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'PASSIVE')}; "
        f"old: {old_rev} ({old_tree}), new: {ROOT}"
    )
    for name in args.filters:
        data = tmp / f"{name}.npz"
        make_replay(name, data)
        workers = {
            "old": Worker("old", old_tree, data, name, max(args.threads)),
            "new": Worker("new", ROOT, data, name, max(args.threads)),
        }
        if args.variant:
            workers["variant"] = Worker("variant", ROOT, data, name, max(args.threads), args.variant)
        try:
            times = {(side, t): [] for side in workers for t in args.threads}
            cpu = {(side, t): [] for side in workers for t in args.threads}
            for r in range(args.rounds):
                for t in args.threads:
                    for side in list(workers) if r % 2 == 0 else list(workers)[::-1]:
                        got = workers[side].ask(f"run {args.updates} {t}")
                        times[side, t] += got["times"]
                        cpu[side, t] += got["cpu"]
            from cftool.agents.dreamer.config import default_config

            c = default_config(name)
            m = c.model
            print(
                f"{name}: deter {m.deter}, {m.stoch}x{m.discrete or 'gauss'} latents, units {m.units}, "
                f"batch {c.batch_size}x{c.batch_length}, horizon {m.horizon} from {m.imag_starts} starts; "
                f"{args.rounds} rounds x {args.updates} updates a side and thread count"
            )
            print(
                f"  {'threads':>7}  {'old s/update (min)':>20}  {'new s/update (min)':>20}  {'speedup (min)':>14}  "
                f"{'CPU s/update old':>16}  {'new':>6}"
            )
            for t in args.threads:
                old, new = np.asarray(times["old", t]), np.asarray(times["new", t])
                c_old, c_new = np.median(cpu["old", t]), np.median(cpu["new", t])
                ratio = f"{np.median(old) / np.median(new):.2f}x ({old.min() / new.min():.2f}x)"
                cells = f"{np.median(old):>12.3f} ({old.min():.3f})  {np.median(new):>12.3f} ({new.min():.3f})"
                print(f"  {t:>7}  {cells}  {ratio:>14}  {c_old:>16.3f}  {c_new:>6.3f}")
            for t in args.threads:
                old, new = np.median(times["old", t]), np.median(times["new", t])
                print(f"{name} threads={t} old_s={old:.4f} new_s={new:.4f} speedup={old / new:.2f}")
            if args.variant:
                per_step = {
                    side: workers[side].ask(f"act 1 {max(args.threads)}")["updates_per_env_step"]
                    for side in ("new", "variant")
                }
                print(
                    f"  per env step, with {args.variant}: new {per_step['new']:.3g} updates/env step, "
                    f"variant {per_step['variant']:.3g}"
                )
                lines = []
                for t in args.threads:
                    ms = {side: 1e3 * np.median(times[side, t]) * per_step[side] for side in per_step}
                    cells = [
                        f"{side} {1e3 * np.median(times[side, t]):.0f} ms/update = {ms[side]:.1f} ms/env step"
                        for side in per_step
                    ]
                    print(f"  {t:>7} thread(s): " + "; ".join(cells))
                    lines.append(
                        f"{name} variant threads={t} new_ms_per_env_step={ms['new']:.2f} "
                        f"variant_ms_per_env_step={ms['variant']:.2f} speedup={ms['new'] / ms['variant']:.2f}"
                    )
                print("\n".join(lines))
            if args.profile > 0:
                prof = {side: workers[side].ask(f"profile {args.profile} 1")["sections"] for side in ("old", "new")}
                print(f"  one update by section, ms (one thread, thread CPU time, median of {args.profile}):")
                print(f"  {'section':<50} {'old':>7} {'new':>7}")
                for sec in (*SECTIONS, "total"):
                    print(f"  {sec:<50} {1e3 * prof['old'][sec]:>7.1f} {1e3 * prof['new'][sec]:>7.1f}")
            if args.steps > 0:
                t = max(args.threads)
                got = workers["new"].ask(f"act {args.steps} {t}")
                s_update = float(np.median(times["new", t]))
                sps = 1.0 / (got["updates_per_env_step"] * s_update + got["s_step"])
                minutes = got["total_steps"] / sps / 60
                print(
                    f"  new, {t} thread(s): acting step {1e3 * got['s_step']:.2f} ms; "
                    f"{got['updates_per_env_step']:.3g} updates per env step -> {sps:.2f} env steps/s, "
                    f"{got['total_steps']:,d} steps in {minutes:.0f} min"
                )
                line = f"updates_per_s={1 / s_update:.3f} env_steps_per_s={sps:.2f} minutes_to_total={minutes:.1f}"
                print(f"{name} {line}", flush=True)
        finally:
            for w in workers.values():
                w.close()


if __name__ == "__main__":
    main()
