"""The stable-baselines3 SAC baseline: configuration, training loop, checkpoints, resume.

SAC runs with SB3's own defaults (``MlpPolicy``; :class:`SACHyperparams` mirrors them) on the SB3
``VecEnv`` over the batched core (:func:`cftool.envs.vector.make_sb3_vec_env`, wrapped in SB3's
``VecMonitor`` for episode statistics). Everything around it is an SB3 ``BaseCallback``
(:class:`TrackingCallback`): the shared evaluation (:func:`cftool.evaluation.evaluate_policy`) every
``eval_every`` environment steps, SB3's training losses and the throughput every ``log_every``
steps, checkpoints every ``checkpoint_every`` steps, the progress bar, and a clean stop on Ctrl-C.
Every number goes to MLflow (:mod:`cftool.tracking`) with ``step`` = environment steps (with K
sub-environments SB3 counts K steps per vector step, and so do we).

Checkpoints (artifacts of the run, written straight into the run's artifact folder when the store
is local, else written under ``./checkpoints/<run id>/`` and uploaded)::

    checkpoints/step-000005000/model.zip    SB3 model (policy, optimisers, entropy coefficient, counters)
    checkpoints/step-000005000/state.json   step, replay-buffer layout, which chunks make up the buffer
    checkpoints/step-000005000/rng.pkl      python / numpy / torch / action-space generator states
    checkpoints/replay/rows-000000000-000005000.npz   replay-buffer rows added since the previous checkpoint

The replay buffer is saved incrementally (each checkpoint writes only the rows added since the
previous one), so a 100k-step run writes its buffer once instead of twenty times. The run's tag
``cftool.checkpoint`` names the newest complete checkpoint; it is set last, so a process killed
mid-checkpoint leaves the previous one usable. ``--resume`` loads that checkpoint — model, replay
buffer and random-generator states — and continues the same MLflow run with the same step counter
(``reset_num_timesteps=False``). What is not restored: the episodes in progress (the environment
starts new ones, from training seeds not used before in the run, so a resumed run is not bit-for-bit
the uninterrupted one).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pickle
import random
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.spec import FilterSpec, load_spec

#: Per-filter defaults that fit the paper (SAC: 99.93 % on 6p2z at 100k steps, 98.95 % on 8p4z at 1M).
DEFAULT_STEPS = {"6p2z": 100_000, "8p4z": 1_000_000}
DEFAULT_EVAL_EVERY = {"6p2z": 5_000, "8p4z": 25_000}
DEFAULT_EVAL_N = 500
#: For filters without a per-filter default (user spec files).
FALLBACK_STEPS = 100_000

CHECKPOINT_TAG = "cftool.checkpoint"
CHECKPOINT_STEP_TAG = "cftool.checkpoint_step"
#: The ``variant`` tag of every SAC run (SB3's defaults).
VARIANT = "sb3-default"
_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


# --- configuration -------------------------------------------------------------------------------


@dataclass
class SACHyperparams:
    """stable-baselines3 SAC's constructor arguments, at SB3's defaults (a test checks they match
    the installed SB3). ``net_arch=None`` is SB3's default network (two layers of 256 units)."""

    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    learning_starts: int = 100
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1
    gradient_steps: int = 1
    ent_coef: str | float = "auto"
    target_update_interval: int = 1
    target_entropy: str | float = "auto"
    use_sde: bool = False
    sde_sample_freq: int = -1
    use_sde_at_warmup: bool = False
    net_arch: tuple[int, ...] | None = None

    def sb3_kwargs(self) -> dict[str, Any]:
        kwargs = dataclasses.asdict(self)
        net_arch = kwargs.pop("net_arch")
        if net_arch is not None:
            kwargs["policy_kwargs"] = {"net_arch": list(net_arch)}
        return kwargs


@dataclass
class SACConfig:
    """One SAC training run (logged as the run's params; ``config.json`` rebuilds it on resume)."""

    filter: str
    total_steps: int
    eval_every: int
    spec_file: str | None = None
    seed: int = 0
    num_envs: int = 1
    eval_n: int = DEFAULT_EVAL_N
    eval_seed: int = 0  # the same evaluation filters for every run and agent
    eval_num_envs: int = 256
    checkpoint_every: int | None = None  # None: at every evaluation
    log_every: int = 1000  # training losses, episode statistics and steps/s
    sac: SACHyperparams = field(default_factory=SACHyperparams)

    @property
    def checkpoint_interval(self) -> int:
        return self.checkpoint_every or self.eval_every

    def validate(self) -> None:
        from cftool.evaluation import training_seeds

        for name in ("total_steps", "eval_every", "eval_n", "num_envs", "eval_num_envs", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError("checkpoint_every must be at least 1")
        training_seeds(self.seed, self.num_envs)  # raises for seeds outside the training range


def default_config(filter_name: str, **overrides: Any) -> SACConfig:
    """The paper-sized defaults for a filter (6p2z: 100k steps, eval every 5k; 8p4z: 1M, 25k)."""
    steps = overrides.pop("total_steps", None) or DEFAULT_STEPS.get(filter_name, FALLBACK_STEPS)
    eval_every = overrides.pop("eval_every", None) or DEFAULT_EVAL_EVERY.get(filter_name, max(1, steps // 20))
    sac = overrides.pop("sac", None) or SACHyperparams()
    return SACConfig(filter=filter_name, total_steps=steps, eval_every=eval_every, sac=sac, **overrides)


def parse_net_arch(text: str | None) -> tuple[int, ...] | None:
    """``"64,64"`` → ``(64, 64)``; None stays None (SB3's default network)."""
    if text is None:
        return None
    try:
        sizes = tuple(int(part) for part in text.replace(" ", "").split(",") if part)
    except ValueError:
        sizes = ()
    if not sizes or any(n < 1 for n in sizes):
        raise ValueError(f"--net-arch {text!r}: give positive layer sizes separated by commas, e.g. 64,64")
    return sizes


def config_from_options(
    filter_name: str,
    steps: int | None = None,
    spec_file: str | None = None,
    seed: int | None = None,
    num_envs: int | None = None,
    eval_every: int | None = None,
    eval_n: int | None = None,
    net_arch: str | None = None,
    learning_starts: int | None = None,
    buffer_size: int | None = None,
) -> SACConfig:
    """The config of ``cftool train-sac``: options left out (None) take the defaults."""
    hyper = SACHyperparams(net_arch=parse_net_arch(net_arch))
    if learning_starts is not None:
        hyper.learning_starts = learning_starts
    if buffer_size is not None:
        hyper.buffer_size = buffer_size
    overrides: dict[str, Any] = {"spec_file": spec_file, "sac": hyper}
    for name, value in (("seed", seed), ("num_envs", num_envs), ("eval_n", eval_n)):
        if value is not None:
            overrides[name] = value
    config = default_config(filter_name, total_steps=steps, eval_every=eval_every, **overrides)
    config.validate()
    return config


def setup_torch(threads: int | None = None) -> int:
    """Use every core this process may run on and flush denormals (large speed-up on CPU).

    Also makes OpenMP threads sleep instead of spin while they wait (``OMP_WAIT_POLICY=PASSIVE``,
    unless set otherwise; effective only if torch is not imported yet): on the shared 2-core
    development machine, with other jobs running, a SAC gradient step took 590 ms with 2 spinning
    threads, 33 ms with 2 passive ones and 32 ms with one thread.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    if threads is None:
        try:
            threads = len(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            threads = os.cpu_count() or 1
    torch.set_num_threads(max(1, threads))
    torch.set_flush_denormal(True)
    return torch.get_num_threads()


# --- results -------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    run_id: str
    run_name: str
    experiment_id: str
    tracking_uri: str
    steps: int
    total_steps: int
    interrupted: bool
    wall_seconds: float  # this invocation
    evaluations: list[tuple[int, float]]  # (step, success rate) of this invocation
    last_eval: Any = None  # EvaluationResult of the newest evaluation, if any
    signal: int | None = None  # the signal that interrupted the run (SIGINT for a KeyboardInterrupt)
    run_wall_seconds: float = 0.0  # every invocation of the run so far


# --- replay buffer and checkpoints --------------------------------------------------------------


def _step_dir(step: int) -> str:
    return f"checkpoints/step-{step:09d}"


class Checkpointer:
    """Writes and reads the checkpoints of one run (layout in the module docstring).

    Replay rows are numbered over the whole run (vector steps: one row holds all K sub-envs);
    SB3's buffer keeps row r at position ``r % buffer_size``, which is how chunks are put back."""

    def __init__(self, run, rows_total: int = 0, last_pos: int = 0, chunks: list[dict] | None = None, last_step: int = 0):
        self.run = run
        self.rows_total = rows_total  # replay rows added over the whole run
        self.last_pos = last_pos  # buffer.pos at the previous checkpoint
        self.last_step = last_step  # env step of the previous checkpoint
        self.chunks: list[dict] = list(chunks or [])

    def _rows_added(self, buffer, step: int) -> int:
        """Rows added since the previous checkpoint: the count the steps imply, made consistent with
        the buffer's position (they differ by one if Ctrl-C hit between a step and its storing)."""
        size = buffer.buffer_size
        delta = (buffer.pos - self.last_pos) % size
        counted = max(0, (step - self.last_step) // buffer.n_envs)
        return max(0, delta + size * round((counted - delta) / size))

    def save(self, model, step: int, extra: dict[str, Any]) -> str:
        """Write a checkpoint at ``step``; returns its artifact folder."""
        buffer = model.replay_buffer
        added = self._rows_added(buffer, step)
        if added:
            end = self.rows_total + added
            start = max(self.rows_total, end - buffer.buffer_size)  # older rows are overwritten already
            positions = (start + np.arange(end - start)) % buffer.buffer_size
            name = f"checkpoints/replay/rows-{start:09d}-{end:09d}.npz"
            path = self.run.path(name)
            tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
            with open(tmp, "wb") as fh:
                np.savez(fh, **{f: getattr(buffer, f)[positions] for f in _BUFFER_FIELDS if hasattr(buffer, f)})
            os.replace(tmp, path)
            self.run.commit(name)
            self.chunks = [c for c in self.chunks if c["file"] != name] + [{"file": name, "start": start, "end": end}]
            self.rows_total = end
        self.last_pos = buffer.pos
        self.last_step = step

        folder = _step_dir(step)
        stream = io.BytesIO()
        model.save(stream)
        _atomic_write_bytes(self.run.path(f"{folder}/model.zip"), stream.getvalue())
        self.run.commit(f"{folder}/model.zip")
        _atomic_write_bytes(self.run.path(f"{folder}/rng.pkl"), pickle.dumps(_rng_state(model)))
        self.run.commit(f"{folder}/rng.pkl")
        state = {
            "step": int(step),
            "rows_total": int(self.rows_total),
            "buffer_pos": int(buffer.pos),
            "buffer_full": bool(buffer.full),
            "buffer_rows": int(buffer.buffer_size),
            "n_envs": int(buffer.n_envs),
            "chunks": self.chunks,
            **extra,
        }
        self.run.write_text(f"{folder}/state.json", json.dumps(state, indent=1) + "\n")
        # The pointer goes last: a process killed above leaves the previous checkpoint in charge.
        self.run.set_tags({CHECKPOINT_TAG: folder, CHECKPOINT_STEP_TAG: str(step)})
        return folder

    @staticmethod
    def latest(run) -> str | None:
        return run.tags.get(CHECKPOINT_TAG)

    @classmethod
    def restore_buffer(cls, run, model, state: dict) -> "Checkpointer":
        """Fill ``model.replay_buffer`` from the chunks of ``state``; returns a checkpointer that
        continues that run's chunk sequence."""
        buffer = model.replay_buffer
        if buffer.buffer_size != state["buffer_rows"] or buffer.n_envs != state["n_envs"]:
            raise ValueError("the checkpoint's replay buffer layout does not match the model's")
        size = buffer.buffer_size
        rows_total = state["rows_total"]
        for chunk in state["chunks"]:
            if chunk["end"] <= rows_total - size:
                continue  # overwritten since
            with np.load(run.fetch(chunk["file"])) as data:
                n = chunk["end"] - chunk["start"]
                positions = (chunk["start"] + np.arange(n)) % size
                for f in _BUFFER_FIELDS:
                    if f in data.files and hasattr(buffer, f):
                        getattr(buffer, f)[positions] = data[f]
        buffer.pos = state["buffer_pos"]
        buffer.full = state["buffer_full"]
        if buffer.pos != rows_total % size:
            raise ValueError(f"inconsistent checkpoint: {rows_total} replay rows but buffer position {buffer.pos}")
        return cls(run, rows_total=rows_total, last_pos=buffer.pos, chunks=state["chunks"], last_step=state["step"])


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _rng_state(model) -> dict[str, Any]:
    import torch

    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def _set_rng_state(model, state: dict[str, Any]) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    model.action_space.np_random.bit_generator.state = state["action_space"]


# --- the callback --------------------------------------------------------------------------------


def _base_callback():
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


class _StopFlag:
    """The first Ctrl-C (SIGINT) or SIGTERM asks the training to stop at the next step (it then
    checkpoints); a second one raises KeyboardInterrupt (the checkpoint is still attempted).
    Installable from the main thread only; elsewhere only KeyboardInterrupt stops the training."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_request: Callable[[], None] | None = None):
        self.requested = False
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        self._on_request = on_request

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum
        if self._on_request is not None:
            self._on_request()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}
        return False


def make_callback(trainer: "_Trainer"):
    """The SB3 callback of a training run (built lazily: stable-baselines3 is imported here)."""
    BaseCallback = _base_callback()

    class TrackingCallback(BaseCallback):
        """Evaluation, metrics, checkpoints, progress and Ctrl-C, all keyed by environment steps.

        Periodic work runs at the start of a rollout (``_on_rollout_start``): then the buffer holds
        every transition counted in ``num_timesteps`` and every gradient step on them is done, so an
        evaluation or checkpoint sees a consistent state.
        """

        def __init__(self):
            super().__init__(verbose=0)
            self.t = trainer

        def _on_training_start(self) -> None:
            self.t.on_start(self.num_timesteps)

        def _on_rollout_start(self) -> None:
            self.t.periodic(self.model, self.num_timesteps)

        def _on_step(self) -> bool:
            self.t.on_step(self.num_timesteps)
            if self.t.stop.requested:
                self.t.stopped_in_step = True
                return False
            return True

    return TrackingCallback()


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


class _Trainer:
    """One invocation of training on a run (new or resumed)."""

    def __init__(self, run, config: SACConfig, spec: FilterSpec, model, checkpointer: Checkpointer, segment: int,
                 wall_before: float, progress: bool, console, eval_history: list[tuple[int, float]]):
        self.run = run
        self.config = config
        self.spec = spec
        self.model = model
        self.ckpt = checkpointer
        self.segment = segment
        self.wall_before = wall_before  # wall seconds of earlier invocations of this run
        self.console = console
        self.show_progress = progress
        self.stop = _StopFlag(self._stop_requested)
        self.evaluations: list[tuple[int, float]] = []
        self.last_eval = None
        self.last_success = eval_history[-1][1] if eval_history else None
        self._progress = None
        self._task = None
        self.stopped_in_step = False
        self._logged_step = None
        self.on_start(model.num_timesteps)  # again from the callback, when learn() starts

    # --- progress display ---
    def _stop_requested(self):
        what = "Ctrl-C" if self.stop.signum == signal.SIGINT else signal.Signals(self.stop.signum).name
        self.console.print(f"[yellow]{what}: stopping at the next step to save a checkpoint (again to abort)...[/yellow]", soft_wrap=True)

    def _success_text(self) -> str:
        return "–" if self.last_success is None else f"{100 * self.last_success:.1f} %"

    def on_start(self, step: int) -> None:
        c = self.config
        self.t0 = time.perf_counter()
        self.window = (step, self.t0, 0.0)  # (step, time, seconds spent outside training since)
        self.excluded = 0.0
        self.excluded_total = 0.0
        self.next_eval = _next_multiple(step, c.eval_every)
        self.next_log = _next_multiple(step, c.log_every)
        self.next_ckpt = _next_multiple(step, c.checkpoint_interval)
        self.step_at_start = step
        self._last_ui = 0.0
        self._sps = None

    def on_step(self, step: int) -> None:
        now = time.perf_counter()
        if self._progress is not None and now - self._last_ui > 0.25:
            self._last_ui = now
            self._update_progress(step)

    def _update_progress(self, step: int) -> None:
        self._progress.update(self._task, completed=step, sps=f"{self.training_speed(step):,.0f}", success=self._success_text())

    def periodic(self, model, step: int) -> None:
        c = self.config
        if step >= self.next_log:
            self.log_training(model, step)
            self.next_log = _next_multiple(step, c.log_every)
        if step >= self.next_eval:
            self.evaluate(model, step)
            self.next_eval = _next_multiple(step, c.eval_every)
        if step >= self.next_ckpt:
            self.checkpoint(model, step)
            self.next_ckpt = _next_multiple(step, c.checkpoint_interval)

    # --- the work ---
    def training_speed(self, step: int) -> float:
        """Env steps per second of training (evaluations and checkpoints excluded) since the start."""
        seconds = time.perf_counter() - self.t0 - self.excluded_total
        return (step - self.step_at_start) / seconds if seconds > 0 else 0.0

    def wall_seconds(self) -> float:
        return self.wall_before + (time.perf_counter() - self.t0)

    def log_training(self, model, step: int) -> None:
        w_step, w_time, _ = self.window
        now = time.perf_counter()
        train_time = (now - w_time) - self.excluded
        metrics: dict[str, float] = {
            k: float(v) for k, v in model.logger.name_to_value.items() if k.startswith("train/") and _is_number(v)
        }
        if train_time > 0 and step > w_step:
            self._sps = (step - w_step) / train_time
            metrics["time/steps_per_second"] = self._sps
        metrics["time/wall_seconds"] = self.wall_seconds()
        if model.ep_info_buffer:
            metrics["rollout/ep_rew_mean"] = float(np.mean([e["r"] for e in model.ep_info_buffer]))
            metrics["rollout/ep_len_mean"] = float(np.mean([e["l"] for e in model.ep_info_buffer]))
        if model.ep_success_buffer:
            metrics["rollout/success_rate"] = float(np.mean(model.ep_success_buffer))
        self.run.log_metrics(metrics, step)
        self._logged_step = step
        self.window = (step, now, 0.0)
        self.excluded = 0.0

    def evaluate(self, model, step: int):
        from cftool.evaluation import evaluate_policy

        c = self.config
        t = time.perf_counter()
        result = evaluate_policy(model, self.spec, n=c.eval_n, seed=c.eval_seed, num_envs=c.eval_num_envs)
        seconds = time.perf_counter() - t
        self.excluded += seconds
        self.excluded_total += seconds
        metrics = result.metrics()
        metrics["time/eval_seconds"] = seconds
        self.run.log_metrics(metrics, step)
        self.evaluations.append((step, result.success_rate))
        self.last_eval = result
        self.last_success = result.success_rate
        steps_text = "–" if not np.isfinite(result.mean_steps) else f"{result.mean_steps:.1f}"
        self.console.print(
            f"step {step:>9,d}  success {100 * result.success_rate:5.1f} % "
            f"[{100 * result.ci_low:.1f}, {100 * result.ci_high:.1f}] on {result.n}  "
            f"return {result.mean_return:8.2f}  steps {steps_text}  "
            f"({self.training_speed(step):,.0f} steps/s; eval {seconds:.1f} s)",
            highlight=False,
            soft_wrap=True,
        )
        if self._progress is not None:
            self._update_progress(step)
        return result

    def checkpoint(self, model, step: int) -> str:
        t = time.perf_counter()
        folder = self.ckpt.save(model, step, {"segment": self.segment, "wall_seconds": self.wall_seconds()})
        seconds = time.perf_counter() - t
        self.excluded += seconds
        self.excluded_total += seconds
        return folder

    # --- the loop ---
    def train(self) -> TrainResult:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        c, model = self.config, self.model
        start_step = model.num_timesteps
        t_start = time.perf_counter()
        callback = make_callback(self)
        interrupted = False
        if self.show_progress:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[sps]} steps/s"),
                TextColumn("success {task.fields[success]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
                transient=False,
            )
            self._task = self._progress.add_task(
                self.run.name, total=c.total_steps, completed=start_step, sps="–", success=self._success_text()
            )
            self._progress.start()
        if not getattr(model, "_custom_logger", False):
            from stable_baselines3.common.logger import Logger

            # Values only, no output: SB3's default logger creates an empty /tmp/SB3-<time> folder per learn().
            model.set_logger(Logger(folder=None, output_formats=[]))
        try:
            with self.stop:
                try:
                    model.learn(
                        total_timesteps=c.total_steps - start_step,
                        callback=callback,
                        log_interval=None,
                        reset_num_timesteps=False,
                        progress_bar=False,
                    )
                except KeyboardInterrupt:  # a second Ctrl-C, or one outside the main thread's handler
                    interrupted = True
            if self.stopped_in_step:
                interrupted = True
                # learn() left inside a step whose transition was never stored: uncount that step.
                model.num_timesteps -= model.n_envs
            interrupted = interrupted or self.stop.requested
            step = model.num_timesteps
            if interrupted:
                self.log_training(model, step)
            else:
                self.periodic(model, step)  # the work due at the last step (learn() ends before it)
                if not self.evaluations or self.evaluations[-1][0] != step:
                    self.evaluate(model, step)  # a final evaluation when the total is off the grid
                if self._logged_step != step:
                    self.log_training(model, step)
            if self.ckpt.last_step != step:
                self.checkpoint(model, step)
        finally:
            if self._progress is not None:
                self._update_progress(model.num_timesteps)
                self._progress.stop()
        return TrainResult(
            run_id=self.run.run_id,
            run_name=self.run.name,
            experiment_id=self.run.experiment_id,
            tracking_uri=self.run.tracking_uri,
            steps=model.num_timesteps,
            total_steps=c.total_steps,
            interrupted=interrupted,
            signal=(self.stop.signum or int(signal.SIGINT)) if interrupted else None,
            wall_seconds=time.perf_counter() - t_start,
            run_wall_seconds=self.wall_seconds(),
            evaluations=self.evaluations,
            last_eval=self.last_eval,
        )


def write_learning_curve(run, artifact_file: str = "plots/learning_curve.png") -> Path | None:
    """Plot the run's ``eval/success_rate`` (with its 95 % interval) against env steps as an
    artifact; returns its local path, or None when the run has no evaluation yet."""
    history = run.metric_history("eval/success_rate")
    if not history:
        return None
    low = dict(run.metric_history("eval/success_ci_low"))
    high = dict(run.metric_history("eval/success_ci_high"))
    from matplotlib.figure import Figure  # no pyplot: no backend, no global state

    steps = np.array([s for s, _ in history])
    rate = np.array([v for _, v in history])
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    ax.fill_between(steps, [low.get(s, np.nan) for s in steps], [high.get(s, np.nan) for s in steps], alpha=0.25, lw=0)
    ax.plot(steps, rate, marker="o", ms=3)
    ax.set(xlabel="environment steps", ylabel="success rate", ylim=(-0.02, 1.02), title=f"{run.name} ({run.run_id[:8]})")
    ax.grid(alpha=0.3)
    return run.log_figure(fig, artifact_file)


def _is_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


# --- entry points --------------------------------------------------------------------------------


def _make_env(spec: FilterSpec, num_envs: int, seed: int, segment: int):
    """The training VecEnv; segment g of a run (0 = first, +1 per resume) uses fresh training seeds."""
    from stable_baselines3.common.vec_env import VecMonitor

    from cftool.envs.vector import make_sb3_vec_env
    from cftool.evaluation import training_seeds

    base = int(training_seeds(seed, num_envs * (segment + 1))[num_envs * segment])
    with warnings.catch_warnings():  # SB3 asks every VecEnv for a render_mode attribute before it is set
        warnings.filterwarnings("ignore", message=r".*render_mode.*")
        env = VecMonitor(make_sb3_vec_env(num_envs, spec=spec))
    env.seed(base)
    return env, base


def _console(console):
    if console is not None:
        return console
    from rich.console import Console

    return Console(stderr=True)


def _spec_snapshot(run, spec_path: Path) -> tuple[FilterSpec, str]:
    """Store the spec file the run trains on as an artifact; train on exactly that snapshot."""
    text = Path(spec_path).read_text()
    artifact = f"spec/{Path(spec_path).name}"
    snapshot = run.write_text(artifact, text)
    return load_spec(snapshot), artifact


def train_sac(
    config: SACConfig,
    spec_path: str | Path,
    tracking_uri: str | None = None,
    progress: bool = True,
    console=None,
    on_run: Callable[[Any], None] | None = None,
    torch_threads: int | None = None,
    extra_tags: dict[str, Any] | None = None,
) -> TrainResult:
    """Train SAC from scratch into a new MLflow run (see the module docstring).

    ``torch_threads``: None = every core (:func:`setup_torch`). ``extra_tags`` are added to the
    run's tags when it is created (e.g. ``mlflow.parentRunId`` for a seed of ``--seeds``)."""
    config.validate()
    threads = setup_torch(torch_threads)  # before stable-baselines3 imports torch
    from stable_baselines3 import SAC

    from cftool import tracking

    console = _console(console)
    spec_path = Path(spec_path)
    text = spec_path.read_text()
    tags = tracking.standard_tags(
        "sac",
        config.filter,
        config.seed,
        variant=VARIANT,
        extra={
            tracking.SPEC_HASH_TAG: tracking.spec_hash(text),
            "total_steps": config.total_steps,
            "torch_threads": threads,
            **(extra_tags or {}),
        },
    )
    run = tracking.start_run(config.filter, tracking.run_name("sac", config.seed), tags=tags, config=config, tracking_uri=tracking_uri)
    if on_run is not None:
        on_run(run)
    try:
        spec, artifact = _spec_snapshot(run, spec_path)
        run.set_tags({"spec_artifact": artifact})
        env, base = _make_env(spec, config.num_envs, config.seed, segment=0)
        model = SAC("MlpPolicy", env, seed=config.seed, device="cpu", verbose=0, **config.sac.sb3_kwargs())
        env.seed(base)  # SAC(seed=...) re-seeds the env with the model seed; training seeds win
        run.set_tags({"env_seed": base})
        console.print(
            f"Run [bold]{run.name}[/bold] (id {run.run_id}) in experiment {tracking.experiment_name(config.filter)}"
            f" at {tracking.describe_uri(run.tracking_uri)}: SAC on {config.filter}, {config.total_steps:,d} steps, {config.num_envs} env(s),"
            f" evaluation every {config.eval_every:,d} steps on {config.eval_n} filters",
            highlight=False,
            soft_wrap=True,
        )
        trainer = _Trainer(run, config, spec, model, Checkpointer(run), 0, 0.0, progress, console, [])
        result = trainer.train()
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    _plot_quietly(run, console)
    run.finish("KILLED" if result.interrupted else "FINISHED")
    return result


def _plot_quietly(run, console) -> None:
    try:
        write_learning_curve(run)
    except Exception as exc:  # noqa: BLE001 - a missing plot must not fail a finished training
        console.print(f"[yellow]Warning: no learning-curve plot ({type(exc).__name__}: {exc})[/yellow]", soft_wrap=True)


def resume_sac(
    run_ref: str,
    total_steps: int | None = None,
    filter_name: str | None = None,
    tracking_uri: str | None = None,
    progress: bool = True,
    console=None,
    expect: dict[str, Any] | None = None,
    torch_threads: int | None = None,
) -> TrainResult:
    """Continue a run from its newest checkpoint up to ``total_steps`` (the run's total; default:
    the run's own ``total_steps``), in the same MLflow run with the same step counter.

    ``expect``: ``{"--option": (config attribute path, value)}`` of options the user gave; a value
    that differs from the run's own raises ValueError (a resumed run keeps its settings)."""
    threads = setup_torch(torch_threads)  # before stable-baselines3 imports torch
    from stable_baselines3 import SAC

    from cftool import tracking
    from cftool.config import config_from_dict

    console = _console(console)
    run = tracking.find_run(run_ref, filter_name, tracking_uri)
    tags = run.tags
    if tags.get("algorithm") != "sac":
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) is not a SAC run (algorithm={tags.get('algorithm')!r})")
    folder = tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint to resume from")
    config = config_from_dict(SACConfig, json.loads(run.fetch("config.json").read_text()))
    for option, (attribute, value) in (expect or {}).items():
        own = config
        for part in attribute.split("."):
            own = getattr(own, part)
        if value is not None and own != value:
            shown = ",".join(map(str, own)) if isinstance(own, tuple) else own
            raise ValueError(
                f"run {run.name} ({run.run_id}) has {option} {shown}: a resumed run keeps its settings (only --steps may change)"
            )
    state = json.loads(run.fetch(f"{folder}/state.json").read_text())
    step = int(state["step"])
    if total_steps is not None:
        config.total_steps = total_steps
    if config.total_steps <= step:
        raise ValueError(f"run {run.name} ({run.run_id}) is already at step {step:,d}: pass --steps larger than that to continue it")
    config.validate()
    spec = load_spec(run.fetch(tags.get("spec_artifact") or f"spec/{config.filter}.yaml"))
    status = run.get().info.status
    if status == "RUNNING":
        console.print(
            f"[yellow]Warning: run {run.name} is marked RUNNING (a crashed process, or one still training it).[/yellow]", soft_wrap=True
        )
    segment = int(state.get("segment", 0)) + 1
    env, base = _make_env(spec, config.num_envs, config.seed, segment)
    model = SAC.load(run.fetch(f"{folder}/model.zip"), env=env, device="cpu")
    env.seed(base)
    checkpointer = Checkpointer.restore_buffer(run, model, state)
    with open(run.fetch(f"{folder}/rng.pkl"), "rb") as fh:
        _set_rng_state(model, pickle.load(fh))
    model.num_timesteps = step
    run.mark_running()
    try:
        run.write_config_files(config)
        run.set_tags({"total_steps": config.total_steps, "torch_threads": threads, f"env_seed.{segment}": base})
        history = run.metric_history("eval/success_rate")
        console.print(
            f"Resuming run [bold]{run.name}[/bold] (id {run.run_id}) at step {step:,d} of {config.total_steps:,d}"
            f" from {folder}",
            highlight=False,
            soft_wrap=True,
        )
        trainer = _Trainer(run, config, spec, model, checkpointer, segment, float(state.get("wall_seconds", 0.0)),
                           progress, console, history)
        result = trainer.train()
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    _plot_quietly(run, console)
    run.finish("KILLED" if result.interrupted else "FINISHED")
    return result


def _finish_quietly(run, status: str) -> None:
    try:
        run.finish(status)
    except Exception:  # noqa: BLE001 - the original error matters more
        pass


def load_sac_policy(ref: str | Path, step: int | None = None, tracking_uri: str | None = None, filter_name: str | None = None):
    """A trained SAC model (it has SB3's ``predict``, so it *is* a :class:`cftool.agents.base.Policy`).

    ``ref``: a ``model.zip``, a checkpoint folder, or a run id / run name (its newest checkpoint,
    or the checkpoint at ``step``).
    """
    from stable_baselines3 import SAC

    path = Path(ref)
    if path.is_file():
        return SAC.load(path, device="cpu")
    if path.is_dir() and (path / "model.zip").is_file():
        return SAC.load(path / "model.zip", device="cpu")
    from cftool import tracking

    run = tracking.find_run(str(ref), filter_name, tracking_uri)
    folder = _step_dir(step) if step is not None else run.tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint")
    return SAC.load(run.fetch(f"{folder}/model.zip"), device="cpu")
