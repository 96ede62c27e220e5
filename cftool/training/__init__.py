"""The training layer shared by every trained agent (SAC, Dreamer, and any kind registered later).

* :mod:`.torch_setup`  one torch set-up for every command: thread count, flushed denormals
* :class:`RunConfig`   the fields every training run has (steps, evaluation, seed, …), from the neutral
  :mod:`cftool.runconfig` below the agents, which subclass it
* :mod:`.schedule`     :class:`Every`: "every N env steps" schedules (log, evaluate, checkpoint, milestone)
* :mod:`.checkpoints`  :class:`CheckpointStore`: atomic artifact writes, step folders, replay chunks, the
  ``cftool.checkpoint`` pointer tag
* :mod:`.lifecycle`    create or resume a tracked run (spec snapshot, config, state), stop on SIGINT and
  SIGTERM, finish it (learning curve, summary metrics, status); :class:`TrainResult`
* :mod:`.trainer`      :class:`Trainer`: the periodic work of one invocation (training metrics, the shared
  evaluation, checkpoints), timing and the progress bar; an agent supplies its loop and its state
* :mod:`.sac`, :mod:`.dreamer`  each built-in kind's trainer and entry points (the registry's
  ``train_module``), and loading a policy from a tracked run

An agent plugs in by subclassing :class:`~.trainer.Trainer` (its ``training_metrics``, ``policy`` and
``write_checkpoint``) and giving :class:`~.lifecycle.EntryPoints` its trainer builders (new and
resumed), which wrap :func:`~.lifecycle.start_run` / :func:`~.lifecycle.resume_run` and
:func:`~.lifecycle.execute`; its losses stay with the agent. Nothing here imports torch, mlflow or SB3
at import time.
"""

from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG, CheckpointStore, step_dir
from cftool.runconfig import RunConfig
from cftool.training.lifecycle import EntryPoints, RunSession, StopFlag, TrainResult, execute, resume_run, start_run
from cftool.training.schedule import Every, next_multiple
from cftool.training.torch_setup import auto_threads, bfloat16_note, setup_torch
from cftool.training.trainer import Trainer

__all__ = [
    "bfloat16_note",
    "CHECKPOINT_STEP_TAG",
    "CHECKPOINT_TAG",
    "CheckpointStore",
    "EntryPoints",
    "Every",
    "RunConfig",
    "RunSession",
    "StopFlag",
    "TrainResult",
    "Trainer",
    "auto_threads",
    "execute",
    "next_multiple",
    "resume_run",
    "setup_torch",
    "start_run",
    "step_dir",
]
