""":class:`DreamerAgent`: world model + actor–critic + replay, one object.

``agent.predict(obs [K, obs_dim], state, episode_start [K], deterministic)`` follows the
:class:`cftool.agents.base.Policy` protocol (SB3's signature), so the shared evaluation engine runs
it: ``state`` carries the RSSM state and the previous action of each of the K filters and is reset
where ``episode_start`` is true. :meth:`DreamerAgent.update` is one training update (world model,
then actor and critic on imagination started from the batch's posterior states); :attr:`backend`
says how it runs (``model.backend``, :mod:`.accel`).

Checkpoints (:meth:`state_dict` / :meth:`load_state_dict`): networks, the three optimisers, the
update counter; the replay is saved separately in chunks (:mod:`.replay`). The optimisers take
fused steps (:func:`~.networks.fused_optimizer`); the parameter names and the optimiser state are
those of the former per-tensor optimisers, so older checkpoints load as they are, and loading keeps
the fused step (:func:`_load_optimizer`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cftool.agents.dreamer.accel import backend_used
from cftool.agents.dreamer.accel.allocator import keep_freed_memory
from cftool.agents.dreamer.accel.overlap import OverlappedUpdates
from cftool.agents.dreamer.behavior import ActorCritic
from cftool.agents.dreamer.config import DreamerConfig
from cftool.agents.dreamer.networks import set_compute_dtype
from cftool.agents.dreamer.replay import SequenceReplay
from cftool.agents.dreamer.world_model import WorldModel


#: Seed of the planner's candidate draws, restarted with every rollout (evaluation) it acts in.
PLAN_SEED = 0


class DreamerAgent:
    uses_true_state = False
    #: Torch threads to (re)apply before acting and updating (None: leave torch alone). numba's
    #: parallel simulator kernel resets the OpenMP thread count that torch reads (measured: after
    #: one 256-filter evaluation torch ran on 2 threads again, and a 1-second update took 26 s on
    #: a loaded 2-core machine), so the trainer pins it here.
    threads: int | None = None

    def __init__(
        self,
        config: DreamerConfig,
        obs_dim: int,
        action_dim: int,
        num_envs: int | None = None,
        seed: int | None = None,
        spec=None,
    ):
        """``spec``: the filter's :class:`~cftool.spec.FilterSpec`, for ``model.reward_source`` "masks" /
        "margins" and ``model.success_terminates`` (default: the one ``config.filter`` /
        ``config.spec_file`` names)."""
        self.config = config
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        if seed is not None:
            torch.manual_seed(seed)
        mask_reward = None
        if config.model.needs_masks:
            from cftool.agents.dreamer.mask_reward import MaskReward
            from cftool.spec import resolve_spec

            if spec is None:
                spec = resolve_spec(None, config.spec_file) if config.spec_file else resolve_spec(config.filter)
            mask_reward = MaskReward(spec)
        #: "fused" or "reference": ``model.backend`` where the fused one covers the model (:func:`.accel.supports`)
        self.backend = backend_used(config.model)
        self.wm = WorldModel(self.obs_dim, self.action_dim, config.model, mask_reward)
        self.ac = ActorCritic(self.wm.rssm.feat_dim, self.action_dim, config.model)
        for module in (self.wm, self.ac):
            set_compute_dtype(module, config.model.compute_dtype)
        self.replay = SequenceReplay(self.obs_dim, self.action_dim, num_envs or config.num_envs)
        self.rng = np.random.default_rng(seed)
        self.updates = 0
        self._plan_generator: torch.Generator | None = None
        self._overlap = OverlappedUpdates(self)

    # --- acting (the Policy protocol) -------------------------------------------------------------
    @torch.no_grad()
    def predict(
        self, observation, state: Any = None, episode_start=None, deterministic: Any = True, noise: float = 0.0
    ):
        """Actions ``[K, m]`` and the new state. ``deterministic``: a bool (mode actions and latents, or
        samples), or a bool array ``[K]`` choosing the mode action per filter (training collection with
        ``collect_mode_fraction``; latents are sampled). With ``plan_candidates`` > 1 the deterministic
        action is the best of that many candidates by one imagined step (:meth:`ActorCritic.plan`); its
        draws restart from :data:`PLAN_SEED` with every new rollout (``state`` None), so an evaluation
        repeats exactly."""
        self._pin_threads()
        obs = torch.as_tensor(np.asarray(observation, np.float32))
        k = obs.shape[0]
        rssm = self.wm.rssm
        if state is None or state[0]["deter"].shape[0] != k:
            latent, prev_action = rssm.initial(k), torch.zeros(k, self.action_dim)
            first = torch.ones(k, dtype=torch.bool)
        else:
            latent, prev_action = state
            first = (
                torch.zeros(k, dtype=torch.bool)
                if episode_start is None
                else torch.as_tensor(np.asarray(episode_start, bool))
            )
        embed = self.wm.encoder(obs)
        per_filter = not isinstance(deterministic, (bool, np.bool_))  # latents are sampled for all filters then
        post, _ = rssm.obs_step(latent, prev_action, embed, first, sample=per_filter or not deterministic)
        feat = rssm.feat(post)
        plans = self.config.plan_candidates > 1 and not per_filter and bool(deterministic)
        if plans and (state is None or self._plan_generator is None):  # a new rollout: the same draws again
            self._plan_generator = torch.Generator().manual_seed(PLAN_SEED)
        if per_filter:  # the mode where true, a sample elsewhere
            mode = torch.as_tensor(np.asarray(deterministic, bool)).unsqueeze(-1)
            action = torch.where(mode, self.ac.actor(feat, deterministic=True), self.ac.actor(feat))
        elif plans:
            action = self.ac.plan(
                self.wm, post, self.config.plan_candidates, self.config.plan_noise, self._plan_generator
            )
        else:
            action = self.ac.actor(feat, deterministic=bool(deterministic))
        if noise > 0:
            action = (action + noise * torch.randn_like(action)).clamp(-1, 1)
        new_state = ({"deter": post["deter"], "stoch": post["stoch"]}, action)
        return action.numpy().astype(np.float32), new_state

    def _pin_threads(self) -> None:
        """Torch at :attr:`threads` (one when :attr:`overlaps`: each of its two threads has a core)."""
        if self.threads is None:
            return
        threads = 1 if self.overlaps else self.threads
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)

    # --- learning ----------------------------------------------------------------------------------
    def sample_batch(self) -> dict[str, torch.Tensor]:
        c = self.config
        data = self.replay.sample(c.batch_size, c.batch_length, self.rng)
        return {k: torch.as_tensor(v) for k, v in data.items()}

    def update(self, batch: dict[str, torch.Tensor] | None = None) -> dict[str, float]:
        """One update of world model, actor and critic; returns the metrics. Overlapped
        (:attr:`overlaps`), the actor–critic half runs beside the next update's world-model half
        (:class:`.accel.overlap.OverlappedUpdates`: the same updates; the metrics are the world model's
        of this update and the actor–critic's of the previous one)."""
        self._pin_threads()
        keep_freed_memory()
        batch = self.sample_batch() if batch is None else batch
        if self.overlaps:
            metrics = self._overlap.update(batch)
        else:
            self.flush()  # a held half from an overlapped stretch first (the order of the updates)
            post, metrics = self.wm.update(batch)
            metrics.update(self.ac.update(self.wm, self._imagination_starts(post)))
        self.updates += 1
        return metrics

    def _imagination_starts(self, post: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``imag_starts`` posterior states ``[N, ·]`` drawn from the batch's, without replacement."""
        start = {k: post[k].reshape(-1, post[k].shape[-1]) for k in ("deter", "stoch")}
        n = start["deter"].shape[0]
        m = self.config.model.imag_starts
        if m is not None and m < n:
            idx = torch.as_tensor(self.rng.choice(n, size=m, replace=False))
            start = {k: v[idx] for k, v in start.items()}
        return start

    # --- overlapped updates (``overlap_updates``, :mod:`.accel.overlap`) ----------------------------
    @property
    def overlaps(self) -> bool:
        """Whether updates overlap: ``overlap_updates``, two or more :attr:`threads` (a core for each
        half), and the fused backend, whose imagination takes its normal draws from the caller."""
        return bool(self.config.overlap_updates and (self.threads or 1) >= 2 and self.backend == "fused")

    def _behaviour_update(self, world_model: WorldModel, start: dict[str, torch.Tensor], noise) -> dict[str, float]:
        """The actor–critic half on imagination in ``world_model`` (a copy as the update left it)."""
        return self.ac.update(world_model, start, noise)

    def flush(self) -> dict[str, float]:
        """Finish a held actor–critic update now (``overlap_updates``), so the actor, the critic and a
        checkpoint are where the sequential updates leave them; its metrics (none when nothing was held)."""
        return self._overlap.flush()

    # --- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, counters and generator states, after :meth:`flush`."""
        self.flush()
        return {
            "world_model": self.wm.state_dict(),
            "model_opt": self.wm.opt.state_dict(),
            "actor_critic": self.ac.state_dict(),
            "actor_opt": self.ac.actor_opt.state_dict(),
            "critic_opt": self.ac.critic_opt.state_dict(),
            **({"alpha_opt": self.ac.alpha_opt.state_dict()} if self.ac.alpha_opt is not None else {}),
            "ac_updates": self.ac.updates,
            "updates": self.updates,
            "rng": self.rng.bit_generator.state,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._overlap.drop()  # a held actor-critic update belongs to the state being replaced
        self.wm.load_state_dict(state["world_model"])
        _load_optimizer(self.wm.opt, state["model_opt"])
        self.ac.load_state_dict(state["actor_critic"])
        _load_optimizer(self.ac.actor_opt, state["actor_opt"])
        _load_optimizer(self.ac.critic_opt, state["critic_opt"])
        if self.ac.alpha_opt is not None and "alpha_opt" in state:
            _load_optimizer(self.ac.alpha_opt, state["alpha_opt"])
        self.ac.updates = int(state["ac_updates"])
        self.updates = int(state["updates"])
        self.rng.bit_generator.state = state["rng"]

    def save(self, path: str | Path) -> None:
        """Networks + optimisers + config in one torch file (no replay)."""
        from cftool.config import config_to_dict

        torch.save({"config": config_to_dict(self.config), **self.state_dict()}, path)

    @classmethod
    def load(cls, path: str | Path) -> DreamerAgent:
        """An agent from :meth:`save`'s file (a trained policy for evaluation)."""
        from cftool.config import config_from_dict

        state = torch.load(path, map_location="cpu", weights_only=False)
        config = config_from_dict(DreamerConfig, state["config"])
        agent = cls(config, state["obs_dim"], state["action_dim"])
        agent.load_state_dict(state)
        return agent


#: Optimiser settings that say how a step runs, not what it computes: kept from the optimiser as
#: built when a checkpoint is loaded (``load_state_dict`` would take the saved ones, so checkpoints
#: of the former per-tensor Adam, ``fused=None``, would turn the fused step off again).
_IMPLEMENTATION_FLAGS = ("fused", "foreach", "capturable", "differentiable")


def _load_optimizer(opt: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """``opt.load_state_dict(state)`` keeping ``opt``'s :data:`_IMPLEMENTATION_FLAGS`."""
    kept = [{k: g[k] for k in _IMPLEMENTATION_FLAGS if k in g} for g in opt.param_groups]
    opt.load_state_dict(state)
    for group, flags in zip(opt.param_groups, kept):
        group.update(flags)
