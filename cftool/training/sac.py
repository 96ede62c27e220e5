"""SAC training: SB3's ``learn()`` with the shared training layer as one SB3 callback.

The agent itself (config, FastSAC, loading ``model.zip``) is :mod:`cftool.agents.sac`; this module is the
part that needs the training layer and the tracking store (:func:`load_sac_policy` finds a run's checkpoint).

SAC runs with SB3's own defaults (``MlpPolicy``; :class:`~.config.SACHyperparams` mirrors them) as
:class:`cftool.agents.sac.fast.FastSAC` (SB3's SAC with a cheaper CPU step: the same updates up to
float rounding, about 1.6× the steps/s on 8p4z, plain SB3 ``model.zip`` checkpoints) on the
SB3 ``VecEnv`` over the batched core (:func:`cftool.envs.vector.make_sb3_vec_env`, in SB3's
``VecMonitor`` for episode statistics). :class:`SACTrainer` is a :class:`cftool.training.Trainer`:
its loop is ``model.learn()``, whose callback calls the shared periodic work at the start of every
rollout (then the buffer holds every transition counted in ``num_timesteps`` and every gradient step
on them is done, so an evaluation or checkpoint sees a consistent state). With K sub-environments SB3
counts K steps per vector step, and so do we.

Checkpoint files (besides the shared ``state.json``)::

    checkpoints/step-000005000/model.zip    SB3 model (policy, optimisers, entropy coefficient, counters)
    checkpoints/step-000005000/rng.pkl      python / numpy / torch / action-space generator states
    checkpoints/replay/rows-000000000-000005000.npz   replay rows added since the previous checkpoint

The run's tag ``sac_step`` says which training step ran: ``fast`` (FastSAC's) or ``sb3`` (SB3's, where
the fast step does not apply; ``sac_step_detail`` says why).

The replay buffer is saved incrementally (each checkpoint writes only the rows added since the
previous one). ``--resume`` loads model, replay buffer and random-generator states and continues the
same run with the same step counter (``reset_num_timesteps=False``); the episodes in progress are not
restored (new ones start from training seeds not used before in the run).
"""

from __future__ import annotations

import io
import pickle
import random
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.agents.sac import KIND, MODEL_FILE
from cftool.spec import FilterSpec
from cftool.training import CheckpointStore, EntryPoints, RunSession, Trainer, bfloat16_note
from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG  # noqa: F401 - re-exported

_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: Run tags saying which training step ran: ``fast`` (FastSAC's) or ``sb3`` (SB3's own, the fallback),
#: and FastSAC's own words for it (``fast``, or ``SB3 (<why the fast step does not apply>)``).
STEP_TAG = "sac_step"
STEP_DETAIL_TAG = "sac_step_detail"


class Checkpointer:
    """Writes and restores SAC's checkpoint files of one run (model, random generators, replay rows).

    Replay rows are numbered over the whole run (vector steps: one row holds all K sub-envs);
    SB3's buffer keeps row r at position ``r % buffer_size``, which is how chunks are put back."""

    def __init__(
        self, run, rows_total: int = 0, last_pos: int = 0, chunks: list[dict] | None = None, last_step: int = 0
    ):
        self.store = CheckpointStore(run)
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

    def save(self, model, folder: str, step: int) -> dict[str, Any]:
        """Write the replay rows since the previous checkpoint, ``model.zip`` and ``rng.pkl`` into
        ``folder``; returns SAC's part of ``state.json`` (the buffer layout and the chunk list)."""
        buffer = model.replay_buffer
        added = self._rows_added(buffer, step)
        if added:
            end = self.rows_total + added
            start = max(self.rows_total, end - buffer.buffer_size)  # older rows are overwritten already
            positions = (start + np.arange(end - start)) % buffer.buffer_size
            name = f"checkpoints/replay/rows-{start:09d}-{end:09d}.npz"
            self.store.write_npz(name, {f: getattr(buffer, f)[positions] for f in _BUFFER_FIELDS if hasattr(buffer, f)})
            self.chunks = [c for c in self.chunks if c["file"] != name] + [{"file": name, "start": start, "end": end}]
            self.rows_total = end
        self.last_pos = buffer.pos
        self.last_step = step
        stream = io.BytesIO()
        model.save(stream)
        self.store.write_bytes(f"{folder}/{MODEL_FILE}", stream.getvalue())
        self.store.write_bytes(f"{folder}/rng.pkl", pickle.dumps(rng_state(model)))
        return {
            "rows_total": int(self.rows_total),
            "buffer_pos": int(buffer.pos),
            "buffer_full": bool(buffer.full),
            "buffer_rows": int(buffer.buffer_size),
            "n_envs": int(buffer.n_envs),
            "chunks": self.chunks,
        }

    @classmethod
    def restore_buffer(cls, run, model, state: dict) -> "Checkpointer":
        """Fill ``model.replay_buffer`` from the chunks of ``state``; returns a checkpointer that
        continues that run's chunk sequence."""
        buffer = model.replay_buffer
        if buffer.buffer_size != state["buffer_rows"] or buffer.n_envs != state["n_envs"]:
            raise ValueError("the checkpoint's replay buffer layout does not match the model's")
        size = buffer.buffer_size
        rows_total = state["rows_total"]
        store = CheckpointStore(run)
        for chunk in state["chunks"]:
            if chunk["end"] <= rows_total - size:
                continue  # overwritten since
            data = store.read_npz(chunk["file"])
            positions = (chunk["start"] + np.arange(chunk["end"] - chunk["start"])) % size
            for f in _BUFFER_FIELDS:
                if f in data and hasattr(buffer, f):
                    getattr(buffer, f)[positions] = data[f]
        buffer.pos = state["buffer_pos"]
        buffer.full = state["buffer_full"]
        if buffer.pos != rows_total % size:
            raise ValueError(f"inconsistent checkpoint: {rows_total} replay rows but buffer position {buffer.pos}")
        return cls(run, rows_total=rows_total, last_pos=buffer.pos, chunks=state["chunks"], last_step=state["step"])


def rng_state(model) -> dict[str, Any]:
    import torch

    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def set_rng_state(model, state: dict[str, Any]) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    model.action_space.np_random.bit_generator.state = state["action_space"]


def make_env(spec: FilterSpec, num_envs: int, base_seed: int):
    """The training VecEnv, its filters drawn from training seed ``base_seed`` on."""
    from stable_baselines3.common.vec_env import VecMonitor

    from cftool.envs.vector import make_sb3_vec_env

    with warnings.catch_warnings():  # SB3 asks every VecEnv for a render_mode attribute before it is set
        warnings.filterwarnings("ignore", message=r".*render_mode.*")
        env = VecMonitor(make_sb3_vec_env(num_envs, spec=spec))
    env.seed(base_seed)
    return env


def _is_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


def make_callback(trainer: "SACTrainer"):
    """The SB3 callback that hands SB3's steps to the shared training layer."""
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainingLayerCallback(BaseCallback):
        def _on_rollout_start(self) -> None:
            trainer.periodic(self.num_timesteps)

        def _on_step(self) -> bool:
            trainer._tick(self.num_timesteps)
            if trainer.stop.requested:
                trainer.stopped_in_step = True
                return False
            return True

    return TrainingLayerCallback(verbose=0)


class SACTrainer(Trainer):
    """SAC on the shared training layer (see the module docstring)."""

    log_line_keys = ("train/actor_loss", "train/critic_loss", "train/ent_coef", "rollout/ep_rew_mean")

    def __init__(self, session: RunSession, model, checkpointer: Checkpointer, progress: bool = True):
        self.model = model
        self.ckpt = checkpointer
        self.stopped_in_step = False
        self._step_path: str | None = None  # the FastSAC path last tagged
        super().__init__(session, progress)

    @property
    def step(self) -> int:
        return int(self.model.num_timesteps)

    def policy(self):
        return self.model

    def loop(self) -> bool:
        model = self.model
        if not getattr(model, "_custom_logger", False):
            from stable_baselines3.common.logger import Logger

            # Values only, no output: SB3's default logger creates an empty /tmp/SB3-<time> folder per learn().
            model.set_logger(Logger(folder=None, output_formats=[]))
        model.learn(
            total_timesteps=self.config.total_steps - self.step,
            callback=make_callback(self),
            log_interval=None,
            reset_num_timesteps=False,
            progress_bar=False,
        )
        if self.stopped_in_step:
            # learn() left inside a step whose transition was never stored: uncount that step.
            model.num_timesteps -= model.n_envs
            return True
        return False

    def training_metrics(self) -> dict[str, float]:
        model = self.model
        self._tag_step_path()
        metrics = {
            k: float(v) for k, v in model.logger.name_to_value.items() if k.startswith("train/") and _is_number(v)
        }
        if model.ep_info_buffer:
            metrics["rollout/ep_rew_mean"] = float(np.mean([e["r"] for e in model.ep_info_buffer]))
            metrics["rollout/ep_len_mean"] = float(np.mean([e["l"] for e in model.ep_info_buffer]))
        if model.ep_success_buffer:
            metrics["rollout/success_rate"] = float(np.mean(model.ep_success_buffer))
        return metrics

    def write_checkpoint(self, folder: str, step: int) -> dict[str, Any]:
        return self.ckpt.save(self.model, folder, step)

    def _tag_step_path(self) -> None:
        """Tag the run with the training step that ran (:data:`STEP_TAG` ``fast`` or ``sb3``, and
        :data:`STEP_DETAIL_TAG`: FastSAC's :attr:`~cftool.agents.sac.fast.FastSAC.fast_path`, which
        says why SB3's), once the first gradient step has run and whenever it changes."""
        path = self.model.fast_path
        if path == self._step_path or path == "not run yet":
            return
        self.run.set_tags({STEP_TAG: "fast" if path == "fast" else "sb3", STEP_DETAIL_TAG: path})
        self._step_path = path


def _new_trainer(progress: bool) -> Callable[[RunSession], SACTrainer]:
    def build(session: RunSession) -> SACTrainer:
        from cftool.agents.sac.fast import FastSAC

        config = session.config
        env = make_env(session.spec, config.num_envs, session.env_seed)
        model = FastSAC("MlpPolicy", env, seed=config.seed, device="cpu", verbose=0, **config.sac.sb3_kwargs())
        model.compute_dtype = config.compute_dtype
        note = bfloat16_note(config.compute_dtype, "compute_dtype")
        if note:
            session.console.print(f"[yellow]{note}[/yellow]")
        env.seed(session.env_seed)  # SAC(seed=...) re-seeds the env with the model seed; training seeds win
        return SACTrainer(session, model, Checkpointer(session.run), progress)

    return build


def _resumed_trainer(progress: bool) -> Callable[[RunSession], SACTrainer]:
    def build(session: RunSession) -> SACTrainer:
        from cftool.agents.sac.fast import FastSAC

        store, folder = session.store, session.folder
        env = make_env(session.spec, session.config.num_envs, session.env_seed)
        model = FastSAC.load(store.fetch(f"{folder}/{MODEL_FILE}"), env=env, device="cpu")
        model.compute_dtype = session.config.compute_dtype  # not in model.zip: the run's config says it
        env.seed(session.env_seed)
        checkpointer = Checkpointer.restore_buffer(session.run, model, session.state)
        with open(store.fetch(f"{folder}/rng.pkl"), "rb") as fh:
            set_rng_state(model, pickle.load(fh))
        model.num_timesteps = session.step
        return SACTrainer(session, model, checkpointer, progress)

    return build


#: The registry's entry points (cftool.agents.registry.AgentKind.training): train and resume.
def _details(config) -> str:
    return ", bfloat16 products" if config.compute_dtype == "bfloat16" else ""


ENTRY_POINTS = EntryPoints("sac", _new_trainer, _resumed_trainer, describe=lambda config: ("SAC", _details(config)))
train = train_sac = ENTRY_POINTS.train
resume = resume_sac = ENTRY_POINTS.resume


def load_sac_policy(
    ref: str | Path, step: int | None = None, tracking_uri: str | None = None, filter_name: str | None = None
):
    """A trained SAC model (it has SB3's ``predict``, so it *is* a :class:`cftool.agents.base.Policy`).

    ``ref``: a ``model.zip``, a checkpoint folder, or a run id / run name (its newest checkpoint,
    or the checkpoint at ``step``)."""
    from cftool.training.checkpoints import step_dir

    path = Path(ref)
    if path.is_file():
        return KIND.load(path, None)
    if path.is_dir() and (path / MODEL_FILE).is_file():
        return KIND.load(path / MODEL_FILE, None)
    from cftool import tracking

    run = tracking.find_run(str(ref), filter_name, tracking_uri)
    folder = step_dir(step) if step is not None else run.tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint")
    return KIND.load(run.fetch(f"{folder}/{MODEL_FILE}"), None)
