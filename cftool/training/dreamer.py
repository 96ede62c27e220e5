"""Dreamer training on the batched environment, on the shared training layer (:mod:`cftool.training`).

The agent itself (networks, losses, replay, loading ``agent.pt``) is :mod:`cftool.agents.dreamer`; this
module is the part that needs the training layer and the tracking store.

The loop (:meth:`DreamerTrainer.loop`): K filters (:class:`~cftool.envs.vector.CavityFilterVectorEnv`)
step together; each vector step counts K environment steps. The first ``prefill`` steps act
uniformly at random; then ``pretrain`` updates run once, and updates (world model, actor, critic)
follow the replay ratio: after ``s ≥ prefill`` steps the agent has done
``pretrain + floor((s − prefill) · train_ratio / (batch_size · batch_length))`` updates —
``train_ratio`` is DreamerV3's replayed env steps per env step; without it, one update every
``train_every`` steps — counted across a resume. The training layer logs the means of the update
metrics since the previous log (``train/*``: recon_nll, reward_loss, kl, actor_loss, critic_loss,
decoder_std_mean/min/max, imagined return, …), the episodes finished meanwhile (``rollout/*``), the
throughput, and the shared evaluation (``eval/*``); a run that plans (``plan_candidates`` > 1) also
logs the actor's mode alone at its milestones and at the end (``eval_actor/*``).

Checkpoint files (besides the shared ``state.json``: step, updates, replay stream sizes, chunk list)::

    checkpoints/step-000004000/agent.pt     networks, optimisers, counters, random-generator states
    checkpoints/replay/chunk-000004000.npz  replay rows added since the previous checkpoint

Replay chunks are append-only, and the state's stream sizes cut a newer chunk back. ``--resume``
continues the same run with the same step and update counters; the episodes in progress are not
restored (new ones start, from training seeds not used before in the run).
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.agents.dreamer import AGENT_FILE
from cftool.agents.dreamer.checkpoint import load_agent_file, needs_masks
from cftool.agents.dreamer.config import DreamerConfig
from cftool.training import EntryPoints, RunSession, Trainer, bfloat16_note
from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG  # noqa: F401 - re-exported


def target_updates(config: DreamerConfig, step: int) -> int:
    """Updates a run has done after ``step`` env steps (see the module docstring)."""
    if step < config.prefill:
        return 0
    done = step - config.prefill
    if config.train_ratio is None:
        return config.pretrain + done // config.train_every
    return config.pretrain + math.floor(done * config.train_ratio / (config.batch_size * config.batch_length) + 1e-9)


class DreamerTrainer(Trainer):
    """One invocation of Dreamer training on a run (new or resumed)."""

    log_line_keys = (
        "train/recon_nll",
        "train/reward_loss",
        "train/kl",
        "train/decoder_std_mean",
        "train/actor_loss",
        "train/critic_loss",
        "rollout/ep_return_mean",
    )

    def __init__(
        self,
        session: RunSession,
        agent,
        progress: bool = True,
        chunks: list[str] | None = None,
        rng_state: dict | None = None,
    ):
        from cftool.envs.vector import CavityFilterVectorEnv

        config = session.config
        self.agent = agent
        self._step = session.step
        self.chunks = list(chunks or [])
        self.saved_sizes = agent.replay.sizes() if chunks else [0] * len(agent.replay.streams)
        self.rng = np.random.default_rng(config.seed + 7919 * (session.segment + 1))
        if rng_state is not None:
            self.rng.bit_generator.state = rng_state
        self.env = CavityFilterVectorEnv(num_envs=config.num_envs, spec=session.spec)
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._episodes: list[tuple[float, bool, int, bool]] = []  # (return, success, length, mode actions)
        super().__init__(session, progress)

    @property
    def step(self) -> int:
        return self._step

    @property
    def updates(self) -> int:
        return int(self.agent.updates)

    def policy(self):
        self.agent.flush()  # overlap_updates: evaluate the actor every update so far has trained
        return self.agent

    def evaluate(self, step: int, n: int | None = None, milestone: bool = False):
        """The shared evaluation; with ``plan_candidates`` > 1, at milestones and at the end, also the
        actor's mode alone on the same filters (``eval_actor/*``), so a reader sees what the planner adds."""
        result = super().evaluate(step, n, milestone)
        if milestone and self.config.plan_candidates > 1:
            self._evaluate_actor_alone(step, result.n)
        return result

    def _evaluate_actor_alone(self, step: int, n: int) -> None:
        """``eval_actor/*`` at ``step``: the policy with ``plan_candidates`` 1 (the planner's generator
        is left untouched; no random draws, so training goes on exactly as without it)."""
        import dataclasses
        import time

        from cftool import evaluation

        c, agent = self.config, self.agent
        t = time.perf_counter()
        planning = agent.config
        agent.config = dataclasses.replace(planning, plan_candidates=1)
        try:
            result = evaluation.evaluate_policy(agent, self.spec, n=n, seed=c.eval_seed, num_envs=c.eval_num_envs)
        finally:
            agent.config = planning
        self.run.log_metrics({**result.metrics("eval_actor/"), "eval_actor/n": result.n}, step)
        seconds = time.perf_counter() - t
        self._exclude(seconds)
        self.print_evaluation(step, result, f"actor alone, without the planner; eval {seconds:.1f} s")

    def loop(self) -> bool:
        c, agent, env = self.config, self.agent, self.env
        k = c.num_envs
        obs, _ = env.reset(seed=self.session.env_seed)
        agent.replay.add_first(obs)
        state = None
        episode_start = np.ones(k, dtype=bool)
        returns = np.zeros(k)
        lengths = np.zeros(k, dtype=int)
        mode = np.zeros(k, dtype=bool)  # sub-envs whose episode acts with the policy's mode
        while self._step < c.total_steps and not self.stop.requested:
            if c.collect_mode_fraction > 0 and episode_start.any():  # drawn per episode (no draws when off)
                mode[episode_start] = self.rng.random(int(episode_start.sum())) < c.collect_mode_fraction
            if self._step < c.prefill:
                actions = self.rng.uniform(-1.0, 1.0, (k, agent.action_dim)).astype(np.float32)
            else:
                explore = mode if c.collect_mode_fraction > 0 else False
                actions, state = agent.predict(obs, state, episode_start, deterministic=explore, noise=c.expl_noise)
            obs, reward, term, trunc, infos = env.step(actions)
            done = term | trunc
            agent.replay.add_step(obs, actions, reward, term, trunc, infos.get("final_obs") if done.any() else None)
            returns += reward
            lengths += 1
            for i in np.flatnonzero(done):
                self._episodes.append((float(returns[i]), bool(term[i]), int(lengths[i]), bool(mode[i])))
            returns[done], lengths[done] = 0.0, 0
            episode_start = done
            self._step += k
            target = target_updates(c, self._step)
            while agent.updates < target and agent.replay.can_sample(c.batch_length):
                for key, value in agent.update().items():  # per key: an overlapped update reports
                    self._sums[key] = self._sums.get(key, 0.0) + value  # its actor-critic half later
                    self._counts[key] = self._counts.get(key, 0) + 1
                if self.stop.requested:
                    break
            self.periodic(self._step)
        return self.stop.requested

    def training_metrics(self) -> dict[str, float]:
        metrics = {k: v / self._counts[k] for k, v in self._sums.items()}
        metrics["train/updates"] = self.agent.updates
        metrics["train/replay_rows"] = self.agent.replay.rows
        if self._episodes:
            metrics["rollout/ep_return_mean"] = float(np.mean([e[0] for e in self._episodes]))
            metrics["rollout/success_rate"] = float(np.mean([e[1] for e in self._episodes]))
            metrics["rollout/ep_len_mean"] = float(np.mean([e[2] for e in self._episodes]))
            metrics["rollout/episodes"] = len(self._episodes)
            if self.config.collect_mode_fraction > 0:
                modal = [e[1] for e in self._episodes if e[3]]
                metrics["rollout/mode_episodes"] = len(modal)
                if modal:
                    metrics["rollout/mode_success_rate"] = float(np.mean(modal))
        self._sums, self._counts, self._episodes = {}, {}, []
        return metrics

    def write_checkpoint(self, folder: str, step: int) -> dict[str, Any]:
        import torch

        replay = self.agent.replay
        sizes = replay.sizes()
        if any(s > p for s, p in zip(sizes, self.saved_sizes + [0] * len(sizes))):
            name = f"checkpoints/replay/chunk-{step:09d}.npz"
            self.store.write_npz(name, replay.chunk_since(self.saved_sizes))
            self.chunks = [c for c in self.chunks if c != name] + [name]
            self.saved_sizes = sizes
        stream = io.BytesIO()
        torch.save(
            {
                "agent": self.agent.state_dict(),
                "trainer_rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            },
            stream,
        )
        self.store.write_bytes(f"{folder}/{AGENT_FILE}", stream.getvalue())
        return {"updates": int(self.agent.updates), "replay_sizes": [int(s) for s in sizes], "chunks": self.chunks}


def _description(config: DreamerConfig) -> str:
    source = config.model.reward_source
    masks = {"masks": ", rewards read through the masks", "margins": ", rewards from learned mask margins"}.get(
        source, ""
    )
    if config.model.mask_margin_db > 0:
        masks += f" {config.model.mask_margin_db:g} dB inside their levels"
    ends = ", imagination ends at tuned states" if config.model.success_terminates else ""
    plans = (
        f", evaluated with the best of {config.plan_candidates} candidate actions a step"
        if config.plan_candidates > 1
        else ""
    )
    return f"Dreamer (decoder σ {config.model.decoder_std}{masks}{ends}{plans})"


def _details(config: DreamerConfig) -> str:
    every = "" if config.train_ratio is not None else f": one update every {config.train_every} steps"
    dtype = ", bfloat16 products" if config.model.compute_dtype == "bfloat16" else ""
    ratio = f"train ratio {config.replay_ratio:g} (replayed steps per env step{every})"
    return f", prefill {config.prefill:,d}, {ratio}{dtype}"


def _new_agent(session: RunSession):
    import torch

    from cftool.agents.dreamer.agent import DreamerAgent

    config = session.config
    note = bfloat16_note(config.model.compute_dtype, "model.compute_dtype")
    if note:
        session.console.print(f"[yellow]{note}[/yellow]")
    torch.manual_seed(config.seed)
    agent = DreamerAgent(config, session.spec.obs_dim, session.spec.n_screws, seed=config.seed, spec=session.spec)
    agent.threads = session.threads
    return agent


def _new_trainer(progress: bool) -> Callable[[RunSession], DreamerTrainer]:
    def build(session: RunSession) -> DreamerTrainer:
        config = session.config
        agent = _new_agent(session)
        if config.dataset:
            episodes, steps = agent.replay.add_dataset(config.dataset, config.dataset_root)
            session.console.print(
                f"Warm start: {episodes} episodes ({steps:,d} steps) of dataset {config.dataset} in the replay"
            )
            session.run.set_tags({"dataset_episodes": episodes, "dataset_steps": steps})
        return DreamerTrainer(session, agent, progress)

    return build


def _resumed_trainer(progress: bool) -> Callable[[RunSession], DreamerTrainer]:
    def build(session: RunSession) -> DreamerTrainer:
        import torch

        agent = _new_agent(session)
        saved = torch.load(
            session.store.fetch(f"{session.folder}/{AGENT_FILE}"), map_location="cpu", weights_only=False
        )
        agent.load_state_dict(saved["agent"])
        torch.set_rng_state(saved["torch_rng"])
        chunks = [session.store.read_npz(name) for name in session.state["chunks"]]
        agent.replay.load_chunks(chunks, session.state["replay_sizes"])
        return DreamerTrainer(session, agent, progress, chunks=session.state["chunks"], rng_state=saved["trainer_rng"])

    return build


def _check_dataset(config: DreamerConfig, spec_path: Path) -> None:
    """A warm-start dataset must fit the filter and hold no evaluation filters (before any run exists)."""
    if config.dataset:
        from cftool.spec import load_spec
        from cftool.training.datasets import check_training_dataset

        spec = load_spec(spec_path)
        check_training_dataset(config.dataset, config.dataset_root, spec.obs_dim, spec.n_screws)


#: The registry's entry points (cftool.agents.registry.AgentKind.training): train and resume.
ENTRY_POINTS = EntryPoints(
    "dreamer",
    _new_trainer,
    _resumed_trainer,
    describe=lambda config: (_description(config), _details(config)),
    check=_check_dataset,
)
train = train_dreamer = ENTRY_POINTS.train
resume = resume_dreamer = ENTRY_POINTS.resume


def load_dreamer_policy(
    ref: str | Path, step: int | None = None, tracking_uri: str | None = None, filter_name: str | None = None
):
    """A trained :class:`DreamerAgent` (a :class:`cftool.agents.base.Policy`) from a checkpoint's
    ``agent.pt``, a checkpoint folder, or a run id / name (its newest checkpoint, or the one at ``step``)."""
    import json

    from cftool import tracking
    from cftool.training.checkpoints import step_dir

    path = Path(ref)
    if path.is_dir():
        path = path / AGENT_FILE
    config = spec_file = None
    if not path.is_file():
        run = tracking.find_run(str(ref), filter_name, tracking_uri)
        folder = step_dir(step) if step is not None else run.tags.get(CHECKPOINT_TAG)
        if not folder:
            raise tracking.TrackingError(f"run {run.name} ({run.run_id}) has no checkpoint")
        config = json.loads(run.fetch("config.json").read_text())
        path = run.fetch(f"{folder}/{AGENT_FILE}")
        if needs_masks(config):
            from cftool.training.lifecycle import run_spec_file

            spec_file = run_spec_file(run, config["filter"])
    return load_agent_file(Path(path), config, spec_file)
