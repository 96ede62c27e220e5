"""The periodic work of one training invocation, shared by every agent.

An agent subclasses :class:`Trainer` and supplies its loop (:meth:`Trainer.loop`: step the
environment, update, call :meth:`Trainer.periodic` with the env step), the policy that the shared
evaluation plays (:meth:`Trainer.policy`), its training metrics (:meth:`Trainer.training_metrics`)
and its checkpoint files (:meth:`Trainer.write_checkpoint`). The base class does the rest, keyed by
environment steps: training metrics every ``log_every``, the shared evaluation
(:func:`cftool.evaluation.evaluate_policy`, ``eval/*`` with ``eval/n``) every ``eval_every`` — on
``max(eval_n, milestone_n)`` filters at multiples of ``milestone_every`` and at the end (where an agent
may add its own, :meth:`Trainer.evaluate`'s ``milestone``) —,
checkpoints every ``checkpoint_interval`` (the newest ``keep_checkpoints`` and the milestones kept),
throughput with evaluation and checkpoint time left out, the progress bar, and a clean stop on
SIGINT/SIGTERM (a checkpoint at the step reached).
"""

from __future__ import annotations

import signal
import time
from typing import Any

from cftool.training.checkpoints import STATE_FILE, step_dir
from cftool.training.lifecycle import RunSession, StopFlag, TrainResult
from cftool.training.schedule import Every


class Trainer:
    """One invocation of training on a run (new or resumed); see the module docstring."""

    #: ``train/…`` keys shown in the log line printed without a progress bar.
    log_line_keys: tuple[str, ...] = ()

    def __init__(self, session: RunSession, progress: bool = True):
        self.session = session
        self.run, self.config, self.spec = session.run, session.config, session.spec
        self.console = session.console
        self.store = session.store
        self.segment = session.segment
        self.wall_before = float(session.state.get("wall_seconds", 0.0))  # earlier invocations of the run
        self.show_progress = progress
        self.stop = StopFlag(self._stop_requested)
        self.evaluations: list[tuple[int, float]] = []
        self.last_eval = None
        self.last_success = session.state.get("last_success")
        if self.last_success is None and session.resumed:
            history = self.run.metric_history("eval/success_rate")
            self.last_success = history[-1][1] if history else None
        self.last_ckpt_step: int | None = session.step if session.resumed else None
        self._prune_failed = False
        self._last_metrics: dict[str, float] = {}
        self._logged_step: int | None = None
        self._progress = None

    # --- what an agent supplies ------------------------------------------------------------------
    def loop(self) -> bool:
        """Train from :attr:`step` to the run's total, calling :meth:`periodic` after every env step
        and returning early when ``self.stop.requested``; returns True if it stopped early."""
        raise NotImplementedError

    @property
    def step(self) -> int:
        """Env steps reached."""
        raise NotImplementedError

    def policy(self) -> Any:
        """The :class:`cftool.agents.base.Policy` the shared evaluation plays (deterministic actions)."""
        raise NotImplementedError

    def training_metrics(self) -> dict[str, float]:
        """``train/*`` and ``rollout/*`` since the previous log."""
        return {}

    def write_checkpoint(self, folder: str, step: int) -> dict[str, Any]:
        """Write the agent's files of the checkpoint in ``folder`` (model, optimisers, replay chunks,
        random-generator states); return the agent's part of ``state.json``."""
        raise NotImplementedError

    @property
    def updates(self) -> int | None:
        """Gradient updates so far, for agents that count them apart from env steps (else None)."""
        return None

    # --- the schedule ----------------------------------------------------------------------------
    def start_clock(self, step: int) -> None:
        c = self.config
        self.t0 = time.perf_counter()
        self.step_at_start = step
        self.window = (step, self.updates or 0, self.t0)  # (step, updates, time) of the previous log
        self.excluded = 0.0  # seconds of evaluations and checkpoints since the previous log
        self.excluded_total = 0.0  # … since the start of this invocation
        self.log_schedule = Every(c.log_every, step)
        self.eval_schedule = Every(c.eval_every, step)
        self.milestone_schedule = Every(c.milestone_every, step)
        self.checkpoint_schedule = Every(c.checkpoint_interval, step)

    def periodic(self, step: int) -> None:
        """The work due at ``step``: log, evaluate (a milestone's size when one is due), checkpoint."""
        if self.log_schedule.due(step):
            self.log_training(step)
        if self.eval_schedule.due(step):
            milestone = self.milestone_schedule.due(step)
            n = self.config.final_eval_n if milestone else self.config.eval_n
            self.evaluate(step, n, milestone=milestone or step >= self.config.total_steps)
        if self.checkpoint_schedule.due(step):
            self.checkpoint(step)
        self._tick(step)

    def train(self) -> TrainResult:
        """Run :meth:`loop`, then the work due at the end: a final evaluation (unless one ran at this
        step), the last training metrics and a checkpoint at the step reached."""
        interrupted = False
        self.start_clock(self.step)
        self._start_progress()
        try:
            with self.stop:
                try:
                    interrupted = self.loop()
                except KeyboardInterrupt:  # a second Ctrl-C, or one outside the main thread's handler
                    interrupted = True
            interrupted = interrupted or self.stop.requested
            step = self.step
            if interrupted:
                self.log_training(step)
            else:
                self.periodic(step)
                if not self.evaluations or self.evaluations[-1][0] != step:
                    self.evaluate(step, self.config.final_eval_n, milestone=True)
                if self._logged_step != step:
                    self.log_training(step)
            if self.last_ckpt_step != step:
                self.checkpoint(step)
        finally:
            self._stop_progress()
        return TrainResult(
            run_id=self.run.run_id,
            run_name=self.run.name,
            experiment_id=self.run.experiment_id,
            tracking_uri=self.run.tracking_uri,
            steps=self.step,
            total_steps=self.config.total_steps,
            interrupted=interrupted,
            signal=(self.stop.signum or int(signal.SIGINT)) if interrupted else None,
            wall_seconds=time.perf_counter() - self.t0,
            run_wall_seconds=self.wall_seconds(),
            evaluations=self.evaluations,
            last_eval=self.last_eval,
            updates=self.updates,
        )

    # --- the work --------------------------------------------------------------------------------
    def wall_seconds(self) -> float:
        """Wall seconds of the whole run: earlier invocations and this one."""
        return self.wall_before + (time.perf_counter() - self.t0)

    def training_speed(self, step: int) -> float:
        """Env steps per second of training (evaluations and checkpoints left out) since the start."""
        seconds = time.perf_counter() - self.t0 - self.excluded_total
        return (step - self.step_at_start) / seconds if seconds > 0 else 0.0

    def _exclude(self, seconds: float) -> None:
        self.excluded += seconds
        self.excluded_total += seconds

    def log_training(self, step: int) -> None:
        now = time.perf_counter()
        w_step, w_updates, w_time = self.window
        train_time = (now - w_time) - self.excluded
        metrics = self.training_metrics()
        updates = self.updates
        if train_time > 0 and step > w_step:
            metrics["time/steps_per_second"] = (step - w_step) / train_time
            if updates is not None:
                metrics["time/updates_per_second"] = (updates - w_updates) / train_time
        metrics["time/wall_seconds"] = self.wall_seconds()
        self.run.log_metrics(metrics, step)
        self._last_metrics = metrics
        if not self.show_progress:
            shown = [
                k for k in (*self.log_line_keys, "time/steps_per_second", "time/updates_per_second") if k in metrics
            ]
            counter = "" if updates is None else f"  updates {updates:>7,d}"
            self.console.print(
                f"step {step:>9,d}{counter}  " + "  ".join(f"{k.split('/')[-1]} {metrics[k]:.4g}" for k in shown),
                highlight=False,
            )
        self.window = (step, updates or 0, now)
        self.excluded = 0.0
        self._logged_step = step

    def evaluate(self, step: int, n: int | None = None, milestone: bool = False):
        """The shared evaluation on ``n`` (default ``eval_n``) filters of the evaluation seed;
        ``milestone``: a milestone's or the run's last one (where an agent may add its own)."""
        from cftool import evaluation

        c = self.config
        t = time.perf_counter()
        result = evaluation.evaluate_policy(
            self.policy(), self.spec, n=n or c.eval_n, seed=c.eval_seed, num_envs=c.eval_num_envs
        )
        seconds = time.perf_counter() - t
        self.run.log_metrics({**result.metrics(), "eval/n": result.n, "time/eval_seconds": seconds}, step)
        self._save_successes(step, result)
        self._exclude(time.perf_counter() - t)
        self.evaluations.append((step, result.success_rate))
        self.last_eval, self.last_success = result, result.success_rate
        ups = self._last_metrics.get("time/updates_per_second")
        speed = f"{self.training_speed(step):,.0f} steps/s" + ("" if ups is None else f", {ups:.2f} updates/s")
        self.print_evaluation(step, result, f"{speed}; eval {seconds:.1f} s")
        self._tick(step, force=True)
        return result

    def print_evaluation(self, step: int, result, note: str) -> None:
        """One line of an evaluation: success rate [95 % interval] on n, mean return and steps, ``(note)``."""
        steps_text = "–" if result.mean_steps != result.mean_steps else f"{result.mean_steps:.1f}"  # NaN: no success
        self.console.print(
            f"step {step:>9,d}  success {100 * result.success_rate:5.1f} % "
            f"[{100 * result.ci_low:.1f}, {100 * result.ci_high:.1f}] on {result.n}  "
            f"return {result.mean_return:8.2f}  steps {steps_text}  ({note})",
            highlight=False,
        )

    def _save_successes(self, step: int, result) -> None:
        """The evaluation's per-filter successes as an artifact (:func:`cftool.evaluation.successes_artifact`,
        ~1 KB per 1000 filters), written atomically, for paired comparisons on the same filters."""
        import os

        import numpy as np

        from cftool.evaluation import successes_artifact

        name = successes_artifact(result.seed, step)
        target = self.run.path(name)
        tmp = target.with_name(f".tmp{os.getpid()}-{target.name}")
        np.save(tmp, np.asarray(result.success, dtype=bool))
        os.replace(tmp, target)
        self.run.commit(name)

    def checkpoint(self, step: int) -> str:
        """A complete checkpoint at ``step``: the agent's files, ``state.json``, then the pointer tag."""
        t = time.perf_counter()
        folder = step_dir(step)
        state = {
            "step": int(step),
            **self.write_checkpoint(folder, step),
            "segment": self.segment,
            "wall_seconds": self.wall_seconds(),
            "last_success": self.last_success,
        }
        self.store.write_json(f"{folder}/{STATE_FILE}", state)
        self.store.publish(folder, step)  # last: a process killed above leaves the previous one in charge
        self.last_ckpt_step = step
        self._prune(step)
        self._exclude(time.perf_counter() - t)
        return folder

    def _prune(self, step: int) -> None:
        """The retention rule after the checkpoint at ``step`` (``keep_checkpoints`` newest and the
        milestones); a failure to delete warns once and leaves the checkpoints as they are."""
        c = self.config
        if self._prune_failed:
            return
        try:
            self.store.prune(step, c.keep_checkpoints, c.milestone_every)
        except Exception as exc:  # noqa: BLE001 - a checkpoint kept too many never stops a training
            self._prune_failed = True
            self.console.print(
                f"[yellow]Warning: old checkpoints are kept ({type(exc).__name__}: {' '.join(str(exc).split())})"
                "[/yellow]",
                highlight=False,
            )

    # --- stop and progress -----------------------------------------------------------------------
    def _stop_requested(self) -> None:
        what = "Ctrl-C" if self.stop.signum == signal.SIGINT else signal.Signals(self.stop.signum).name
        self.console.print(
            f"[yellow]{what}: stopping at the next step to save a checkpoint (again to abort)...[/yellow]"
        )

    def _success_text(self) -> str:
        return "–" if self.last_success is None else f"{100 * self.last_success:.1f} %"

    def _start_progress(self) -> None:
        if not self.show_progress:
            return
        from cftool.progress import ProgressBar

        speed = "{task.fields[sps]} steps/s" + (" · {task.fields[ups]} updates/s" if self.updates is not None else "")
        texts = (speed, "success {task.fields[success]}")
        self._progress = ProgressBar(self.run.name, self.config.total_steps, texts, console=self.console, every_s=0.25)
        self._progress.start(self.step_at_start, sps="–", ups="–", success=self._success_text())

    def _tick(self, step: int, force: bool = False) -> None:
        if self._progress is None or not self._progress.due(force):
            return
        ups = self._last_metrics.get("time/updates_per_second")
        self._progress.draw(
            step,
            sps=f"{self.training_speed(step):,.0f}",
            ups="–" if ups is None else f"{ups:.2f}",
            success=self._success_text(),
        )

    def _stop_progress(self) -> None:
        if self._progress is not None:
            self._tick(self.step, force=True)
            self._progress.stop()
            self._progress = None
