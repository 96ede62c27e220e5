"""Training Dreamer on the batched environment, tracked in MLflow, with checkpoints and resume.

The loop (:class:`DreamerTrainer`): K filters (:class:`~cftool.envs.vector.CavityFilterVectorEnv`)
step together; each vector step counts K environment steps. The first ``prefill`` steps act
uniformly at random; after them ``pretrain`` updates run once, then one update (world model, actor,
critic) every ``train_every`` environment steps, so after ``s ≥ prefill`` steps the agent has done
``pretrain + (s − prefill) // train_every`` updates (kept across a resume). Every ``log_every`` steps
the means of the update metrics since the previous log go to MLflow (``train/*``: recon_nll,
reward_loss, kl, actor_loss, critic_loss, decoder_std_mean/min/max, imagined return, …), with the
episodes finished meanwhile (``rollout/*``) and the throughput (``time/updates_per_second``,
``time/steps_per_second``; evaluation and checkpoint time left out). Every ``eval_every`` steps the
shared evaluation (:func:`cftool.evaluation.evaluate_policy`, deterministic actions) logs
``eval/*`` on ``eval_n`` filters — on ``max(eval_n, milestone_n)`` at multiples of
``milestone_every`` and at the end. ``step`` of every metric = environment steps.

Checkpoints (artifacts of the run; local stores write straight into the artifact folder)::

    checkpoints/step-000004000/agent.pt     networks, optimisers, counters, random-generator states
    checkpoints/step-000004000/state.json   step, updates, replay stream sizes, the replay chunk list
    checkpoints/replay/chunk-000004000.npz  replay rows added since the previous checkpoint

The run's tag ``cftool.checkpoint`` names the newest complete checkpoint and is set last, so a
process killed mid-checkpoint leaves the previous one in charge (replay chunks are append-only and
the state's stream sizes cut a newer chunk back). ``--resume`` continues the same run with the same
step and update counters; the episodes in progress are not restored (new ones start, from training
seeds not used before in the run). Ctrl-C stops at the next step and checkpoints (a second Ctrl-C
aborts without one); the run is then marked KILLED.
"""

from __future__ import annotations

import io
import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.agents.dreamer.config import DreamerConfig
from cftool.spec import FilterSpec, load_spec

CHECKPOINT_TAG = "cftool.checkpoint"
CHECKPOINT_STEP_TAG = "cftool.checkpoint_step"


def auto_threads() -> int:
    """Torch threads for this process: the cores it may use, less those other processes keep busy.

    Measured on the 2-core development machine while other jobs kept it at load 8: a tiny Dreamer
    update took 24 ms on one thread and 1.8 s on two (torch's threads wait on each other when a
    core is taken), the default-size update 3.8 s against 30 s. On an idle machine both cores help.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        busy = int(os.getloadavg()[0])
    except (AttributeError, OSError):
        busy = 0
    return max(1, min(cores, cores - busy))


def setup_torch(threads: int | None = None) -> int:
    """Flush denormals (measured 8× faster updates on CPU) and set the thread count
    (default: :func:`auto_threads`)."""
    import torch

    if threads is None:
        threads = auto_threads()
    torch.set_num_threads(max(1, threads))
    torch.set_flush_denormal(True)
    return torch.get_num_threads()


@dataclass
class TrainResult:
    run_id: str
    run_name: str
    experiment_id: str
    tracking_uri: str
    steps: int
    total_steps: int
    updates: int
    interrupted: bool
    wall_seconds: float  # this invocation
    evaluations: list[tuple[int, float]]  # (step, success rate) of this invocation
    last_eval: Any = None


class _StopFlag:
    """First Ctrl-C: stop at the next step and checkpoint; a second: KeyboardInterrupt as usual."""

    def __init__(self, on_request: Callable[[], None] | None = None):
        self.requested = False
        self._previous = None
        self._on_request = on_request

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if self._on_request is not None:
            self._on_request()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


def _step_dir(step: int) -> str:
    return f"checkpoints/step-{step:09d}"


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _env_seed(seed: int, num_envs: int, segment: int) -> int:
    """Segment g of a run (0 = first, +1 per resume) starts its filters from fresh training seeds."""
    from cftool.evaluation import training_seeds

    return int(training_seeds(seed, num_envs * (segment + 1))[num_envs * segment])


class DreamerTrainer:
    """One invocation of training on a run (new or resumed)."""

    def __init__(self, run, config: DreamerConfig, spec: FilterSpec, agent, step: int = 0, segment: int = 0,
                 wall_before: float = 0.0, chunks: list[str] | None = None, progress: bool = True, console=None,
                 last_success: float | None = None, rng_state: dict | None = None):  # fmt: skip
        from cftool.envs.vector import CavityFilterVectorEnv

        self.run, self.config, self.spec, self.agent = run, config, spec, agent
        self.step = step
        self.segment = segment
        self.wall_before = wall_before
        self.chunks = list(chunks or [])
        self.saved_sizes = agent.replay.sizes() if chunks else [0] * len(agent.replay.streams)
        self.console = console or _console(None)
        self.show_progress = progress
        self.stop = _StopFlag(self._stop_requested)
        self.rng = np.random.default_rng(config.seed + 7919 * (segment + 1))
        if rng_state is not None:
            self.rng.bit_generator.state = rng_state
        self.env = CavityFilterVectorEnv(num_envs=config.num_envs, spec=spec)
        self.env_seed = _env_seed(config.seed, config.num_envs, segment)
        self.evaluations: list[tuple[int, float]] = []
        self.last_eval = None
        self.last_success = last_success
        self.last_ckpt_step: int | None = step if chunks else None
        self._sums: dict[str, float] = {}
        self._count = 0
        self._episodes: list[tuple[float, bool, int]] = []
        self._progress = None
        self._task = None

    # --- bookkeeping -----------------------------------------------------------------------------
    def _stop_requested(self):
        self.console.print("[yellow]Stopping: saving a checkpoint (Ctrl-C again to abort without one)...[/yellow]")

    def target_updates(self, step: int) -> int:
        c = self.config
        if step < c.prefill:
            return 0
        return c.pretrain + (step - c.prefill) // c.train_every

    def wall_seconds(self) -> float:
        return self.wall_before + (time.perf_counter() - self.t0)

    def _success_text(self) -> str:
        return "–" if self.last_success is None else f"{100 * self.last_success:.1f} %"

    # --- the work --------------------------------------------------------------------------------
    def log_training(self) -> None:
        now = time.perf_counter()
        w_step, w_updates, w_time = self.window
        train_time = (now - w_time) - self.excluded
        metrics = {k: v / self._count for k, v in self._sums.items()} if self._count else {}
        if train_time > 0 and self.step > w_step:
            metrics["time/steps_per_second"] = (self.step - w_step) / train_time
            metrics["time/updates_per_second"] = (self.agent.updates - w_updates) / train_time
        metrics["time/wall_seconds"] = self.wall_seconds()
        metrics["train/updates"] = self.agent.updates
        metrics["train/replay_rows"] = self.agent.replay.rows
        if self._episodes:
            metrics["rollout/ep_return_mean"] = float(np.mean([e[0] for e in self._episodes]))
            metrics["rollout/success_rate"] = float(np.mean([e[1] for e in self._episodes]))
            metrics["rollout/ep_len_mean"] = float(np.mean([e[2] for e in self._episodes]))
            metrics["rollout/episodes"] = len(self._episodes)
        self.run.log_metrics(metrics, self.step)
        self._last_metrics = metrics
        if not self.show_progress:
            self.console.print(
                f"step {self.step:>9,d}  updates {self.agent.updates:>6,d}  "
                + "  ".join(f"{k.split('/')[-1]} {metrics[k]:.4g}" for k in (
                    "train/recon_nll", "train/reward_loss", "train/kl", "train/decoder_std_mean", "train/actor_loss",
                    "train/critic_loss", "rollout/ep_return_mean", "time/updates_per_second") if k in metrics),  # fmt: skip
                highlight=False,
            )
        self._sums, self._count, self._episodes = {}, 0, []
        self.window = (self.step, self.agent.updates, now)
        self.excluded = 0.0
        self._logged_step = self.step

    def evaluate(self, n: int | None = None):
        from cftool.evaluation import evaluate_policy

        c = self.config
        n = n or c.eval_n
        t = time.perf_counter()
        result = evaluate_policy(self.agent, self.spec, n=n, seed=c.eval_seed, num_envs=c.eval_num_envs)
        seconds = time.perf_counter() - t
        self.excluded += seconds
        metrics = result.metrics()
        metrics["eval/n"] = result.n
        metrics["time/eval_seconds"] = seconds
        self.run.log_metrics(metrics, self.step)
        self.evaluations.append((self.step, result.success_rate))
        self.last_eval, self.last_success = result, result.success_rate
        steps_text = "–" if not np.isfinite(result.mean_steps) else f"{result.mean_steps:.1f}"
        ups = getattr(self, "_last_metrics", {}).get("time/updates_per_second")
        self.console.print(
            f"step {self.step:>9,d}  success {100 * result.success_rate:5.1f} % "
            f"[{100 * result.ci_low:.1f}, {100 * result.ci_high:.1f}] on {result.n}  "
            f"return {result.mean_return:8.2f}  steps {steps_text}  "
            f"({'–' if ups is None else f'{ups:.2f}'} updates/s; eval {seconds:.1f} s)",
            highlight=False,
        )
        return result

    def checkpoint(self) -> str:
        import torch

        t = time.perf_counter()
        step, run = self.step, self.run
        replay = self.agent.replay
        sizes = replay.sizes()
        if any(s > p for s, p in zip(sizes, self.saved_sizes + [0] * len(sizes))):
            name = f"checkpoints/replay/chunk-{step:09d}.npz"
            path = run.path(name)
            tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
            with open(tmp, "wb") as fh:
                np.savez(fh, **replay.chunk_since(self.saved_sizes))
            os.replace(tmp, path)
            run.commit(name)
            self.chunks = [c for c in self.chunks if c != name] + [name]
            self.saved_sizes = sizes
        folder = _step_dir(step)
        stream = io.BytesIO()
        torch.save({"agent": self.agent.state_dict(), "trainer_rng": self.rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state()}, stream)  # fmt: skip
        _atomic_write_bytes(run.path(f"{folder}/agent.pt"), stream.getvalue())
        run.commit(f"{folder}/agent.pt")
        state = {
            "step": int(step),
            "updates": int(self.agent.updates),
            "replay_sizes": [int(s) for s in sizes],
            "chunks": self.chunks,
            "segment": self.segment,
            "wall_seconds": self.wall_seconds(),
            "last_success": self.last_success,
        }
        run.write_text(f"{folder}/state.json", json.dumps(state, indent=1) + "\n")
        run.set_tags({CHECKPOINT_TAG: folder, CHECKPOINT_STEP_TAG: str(step)})  # last: the pointer
        self.last_ckpt_step = step
        self.excluded += time.perf_counter() - t
        return folder

    def _update(self) -> None:
        metrics = self.agent.update()
        for k, v in metrics.items():
            self._sums[k] = self._sums.get(k, 0.0) + v
        self._count += 1

    def periodic(self) -> None:
        c = self.config
        if self.step >= self.next_log:
            self.log_training()
            self.next_log = _next_multiple(self.step, c.log_every)
        if self.step >= self.next_eval:
            milestone = c.milestone_every is not None and self.step >= self.next_milestone
            self.evaluate(max(c.eval_n, c.milestone_n) if milestone else c.eval_n)
            self.next_eval = _next_multiple(self.step, c.eval_every)
            if c.milestone_every is not None:
                self.next_milestone = _next_multiple(self.step, c.milestone_every)
        if self.step >= self.next_ckpt:
            self.checkpoint()
            self.next_ckpt = _next_multiple(self.step, c.checkpoint_interval)

    # --- the loop --------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        c, agent, env = self.config, self.agent, self.env
        k = c.num_envs
        self.t0 = time.perf_counter()
        start_step = self.step
        self.window = (self.step, agent.updates, self.t0)
        self.excluded = 0.0
        self.next_log = _next_multiple(self.step, c.log_every)
        self.next_eval = _next_multiple(self.step, c.eval_every)
        self.next_ckpt = _next_multiple(self.step, c.checkpoint_interval)
        self.next_milestone = _next_multiple(self.step, c.milestone_every) if c.milestone_every else None
        self._logged_step = None
        obs, _ = env.reset(seed=self.env_seed)
        agent.replay.add_first(obs)
        state = None
        episode_start = np.ones(k, dtype=bool)
        returns = np.zeros(k)
        lengths = np.zeros(k, dtype=int)
        interrupted = False
        self._start_progress(start_step)
        try:
            with self.stop:
                try:
                    while self.step < c.total_steps and not self.stop.requested:
                        if self.step < c.prefill:
                            actions = self.rng.uniform(-1.0, 1.0, (k, agent.action_dim)).astype(np.float32)
                        else:
                            actions, state = agent.predict(obs, state, episode_start, deterministic=False, noise=c.expl_noise)
                        obs, reward, term, trunc, infos = env.step(actions)
                        done = term | trunc
                        agent.replay.add_step(obs, actions, reward, term, trunc, infos.get("final_obs") if done.any() else None)
                        returns += reward
                        lengths += 1
                        for i in np.flatnonzero(done):
                            self._episodes.append((float(returns[i]), bool(term[i]), int(lengths[i])))
                        returns[done], lengths[done] = 0.0, 0
                        episode_start = done
                        self.step += k
                        target = self.target_updates(self.step)
                        while agent.updates < target and agent.replay.can_sample(c.batch_length):
                            self._update()
                            if self.stop.requested:
                                break
                        self._tick()
                        self.periodic()
                except KeyboardInterrupt:  # a second Ctrl-C
                    interrupted = True
            interrupted = interrupted or self.stop.requested
            if interrupted:
                self.log_training()
            else:
                if not self.evaluations or self.evaluations[-1][0] != self.step:
                    self.evaluate(max(c.eval_n, c.milestone_n) if c.milestone_every else c.eval_n)
                if self._logged_step != self.step:
                    self.log_training()
            if self.last_ckpt_step != self.step:
                self.checkpoint()
        finally:
            self._stop_progress()
        return TrainResult(self.run.run_id, self.run.name, self.run.experiment_id, self.run.tracking_uri, self.step,
                           c.total_steps, agent.updates, interrupted, time.perf_counter() - self.t0, self.evaluations,
                           self.last_eval)  # fmt: skip

    # --- progress bar ----------------------------------------------------------------------------
    def _start_progress(self, start_step: int) -> None:
        if not self.show_progress:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[sps]} steps/s · {task.fields[ups]} updates/s"), TextColumn("success {task.fields[success]}"),
            TimeElapsedColumn(), TimeRemainingColumn(), console=self.console, transient=False,
        )  # fmt: skip
        self._task = self._progress.add_task(self.run.name, total=self.config.total_steps, completed=start_step, sps="–",
                                             ups="–", success=self._success_text())  # fmt: skip
        self._progress.start()
        self._last_ui = 0.0

    def _tick(self) -> None:
        if self._progress is None:
            return
        now = time.perf_counter()
        if now - self._last_ui > 0.5:
            self._last_ui = now
            m = getattr(self, "_last_metrics", {})
            sps, ups = m.get("time/steps_per_second"), m.get("time/updates_per_second")
            self._progress.update(self._task, completed=self.step, sps="–" if sps is None else f"{sps:,.0f}",
                                  ups="–" if ups is None else f"{ups:.2f}", success=self._success_text())  # fmt: skip

    def _stop_progress(self) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=self.step, success=self._success_text())
            self._progress.stop()
            self._progress = None


# --- entry points --------------------------------------------------------------------------------


def _console(console):
    if console is not None:
        return console
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def _spec_snapshot(run, spec_path: Path) -> tuple[FilterSpec, str]:
    text = Path(spec_path).read_text()
    artifact = f"spec/{Path(spec_path).name}"
    snapshot = run.write_text(artifact, text)
    return load_spec(snapshot), artifact


def _finish_quietly(run, status: str) -> None:
    try:
        run.finish(status)
    except Exception:  # noqa: BLE001 - the original error matters more
        pass


def train_dreamer(config: DreamerConfig, spec_path: str | Path, tracking_uri: str | None = None, progress: bool = True,
                  console=None, on_run: Callable[[Any], None] | None = None, extra_tags: dict[str, Any] | None = None) -> TrainResult:  # fmt: skip
    """Train Dreamer from scratch into a new MLflow run (see the module docstring). ``extra_tags`` are
    added to the run's tags when it is created (e.g. ``mlflow.parentRunId`` for a seed of ``--seeds``)."""
    import torch

    from cftool import tracking
    from cftool.agents.dreamer.agent import DreamerAgent

    config.validate()
    console = _console(console)
    threads = setup_torch(config.threads)
    spec_path = Path(spec_path)
    text = spec_path.read_text()
    tags = tracking.standard_tags("dreamer", config.filter, config.seed, variant=config.variant, extra={
        tracking.SPEC_HASH_TAG: tracking.spec_hash(text), "total_steps": config.total_steps, "torch_threads": threads,
        "decoder_std": config.model.decoder_std, **(extra_tags or {})})  # fmt: skip
    run = tracking.start_run(config.filter, tracking.run_name("dreamer", config.seed, config.variant), tags=tags, config=config,
                             tracking_uri=tracking_uri)  # fmt: skip
    if on_run is not None:
        on_run(run)
    try:
        spec, artifact = _spec_snapshot(run, spec_path)
        run.set_tags({"spec_artifact": artifact, "env_seed": _env_seed(config.seed, config.num_envs, 0)})
        torch.manual_seed(config.seed)
        agent = DreamerAgent(config, spec.obs_dim, spec.n_screws, seed=config.seed)
        agent.threads = threads
        if config.dataset:
            episodes, steps = agent.replay.add_dataset(config.dataset, config.dataset_root)
            console.print(f"Warm start: {episodes} episodes ({steps:,d} steps) of dataset {config.dataset} in the replay")
            run.set_tags({"dataset_episodes": episodes, "dataset_steps": steps})
        console.print(
            f"Run [bold]{run.name}[/bold] (id {run.run_id}) in experiment {tracking.experiment_name(config.filter)}"
            f" at {run.tracking_uri}: Dreamer (decoder σ {config.model.decoder_std}) on {config.filter},"
            f" {config.total_steps:,d} steps, {config.num_envs} env(s), prefill {config.prefill:,d},"
            f" one update every {config.train_every} steps, evaluation every {config.eval_every:,d} steps on {config.eval_n} filters"
            f" ({threads} torch threads)",
            highlight=False,
        )
        trainer = DreamerTrainer(run, config, spec, agent, progress=progress, console=console)
        result = trainer.train()
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    run.finish("KILLED" if result.interrupted else "FINISHED")
    return result


def resume_dreamer(run_ref: str, total_steps: int | None = None, filter_name: str | None = None, tracking_uri: str | None = None,
                   progress: bool = True, console=None) -> TrainResult:  # fmt: skip
    """Continue a run from its newest checkpoint up to ``total_steps`` (default: the run's own total),
    in the same MLflow run with the same step and update counters."""
    import torch

    from cftool import tracking
    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.config import config_from_dict

    console = _console(console)
    run = tracking.find_run(run_ref, filter_name, tracking_uri)
    tags = run.tags
    if tags.get("algorithm") != "dreamer":
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) is not a Dreamer run (algorithm={tags.get('algorithm')!r})")
    folder = tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint to resume from")
    config = config_from_dict(DreamerConfig, json.loads(run.fetch("config.json").read_text()))
    state = json.loads(run.fetch(f"{folder}/state.json").read_text())
    step = int(state["step"])
    if total_steps is not None:
        config.total_steps = total_steps
    if config.total_steps <= step:
        raise ValueError(f"run {run.name} ({run.run_id}) is already at step {step:,d}: pass --steps larger than that to continue it")
    config.validate()
    threads = setup_torch(config.threads)
    spec = load_spec(run.fetch(tags.get("spec_artifact") or f"spec/{config.filter}.yaml"))
    if run.get().info.status == "RUNNING":
        console.print(f"[yellow]Warning: run {run.name} is marked RUNNING (a crashed process, or one still training it).[/yellow]")
    agent = DreamerAgent(config, spec.obs_dim, spec.n_screws, seed=config.seed)
    agent.threads = threads
    saved = torch.load(run.fetch(f"{folder}/agent.pt"), map_location="cpu", weights_only=False)
    agent.load_state_dict(saved["agent"])
    torch.set_rng_state(saved["torch_rng"])
    chunks = []
    for name in state["chunks"]:
        with np.load(run.fetch(name)) as data:
            chunks.append({k: data[k] for k in data.files})
    agent.replay.load_chunks(chunks, state["replay_sizes"])
    segment = int(state.get("segment", 0)) + 1
    run.mark_running()
    try:
        run.write_config_files(config)
        run.set_tags({"total_steps": config.total_steps, "torch_threads": threads, f"env_seed.{segment}": _env_seed(config.seed, config.num_envs, segment)})
        console.print(f"Resuming run [bold]{run.name}[/bold] (id {run.run_id}) at step {step:,d} of {config.total_steps:,d}"
                      f" ({agent.updates:,d} updates) from {folder}", highlight=False)  # fmt: skip
        trainer = DreamerTrainer(run, config, spec, agent, step=step, segment=segment, wall_before=float(state.get("wall_seconds", 0.0)),
                                 chunks=state["chunks"], progress=progress, console=console, last_success=state.get("last_success"),
                                 rng_state=saved["trainer_rng"])  # fmt: skip
        result = trainer.train()
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    run.finish("KILLED" if result.interrupted else "FINISHED")
    return result


def load_dreamer_policy(ref: str | Path, step: int | None = None, tracking_uri: str | None = None, filter_name: str | None = None):
    """A trained :class:`DreamerAgent` (a :class:`cftool.agents.base.Policy`) from a checkpoint's
    ``agent.pt``, a checkpoint folder, or a run id / name (its newest checkpoint, or the one at ``step``)."""
    import torch

    from cftool import tracking
    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.config import config_from_dict

    path = Path(ref)
    config = None
    if path.is_dir():
        path = path / "agent.pt"
    if not path.is_file():
        run = tracking.find_run(str(ref), filter_name, tracking_uri)
        folder = _step_dir(step) if step is not None else run.tags.get(CHECKPOINT_TAG)
        if not folder:
            raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint")
        config = config_from_dict(DreamerConfig, json.loads(run.fetch("config.json").read_text()))
        path = run.fetch(f"{folder}/agent.pt")
    else:
        cfg_file = path.parent.parent.parent / "config.json"
        if cfg_file.is_file():
            config = config_from_dict(DreamerConfig, json.loads(cfg_file.read_text()))
    if config is None:
        raise ValueError(f"{path}: cannot find the run's config.json next to the checkpoint")
    saved = torch.load(path, map_location="cpu", weights_only=False)
    state = saved["agent"]
    agent = DreamerAgent(config, state["obs_dim"], state["action_dim"], num_envs=1)
    agent.load_state_dict(state)
    return agent
