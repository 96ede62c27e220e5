"""Overlapped Dreamer updates: update k's actor–critic half on a second thread beside update k + 1's
world-model half (``overlap_updates``; 1.7× two threads sequentially on the 2-core machine, docs/speed.md).

The held half imagines on a copy of the world model as update k left it, from the same start states
and with the rollout's normal draws made when the sequential update makes them, so every update
computes what it computes sequentially and the random generators advance alike. Until the next
update (or :meth:`OverlappedUpdates.flush`) the actor is one update behind; an update's metrics are
its world model's and the previous update's actor–critic's.
"""

from __future__ import annotations

import copy

import torch


class OverlappedUpdates:
    """The scheduler of one :class:`~cftool.agents.dreamer.agent.DreamerAgent`; the actor–critic half
    runs as ``agent._behaviour_update(world_model, start, noise)`` (the fused imagination takes ``noise``)."""

    def __init__(self, agent):
        self.agent = agent
        self.pending: tuple | None = None  # (world-model copy, start states, rollout noise) of the held half
        self._imagined_wm = None
        self._executor = None

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """The held half on the worker thread while the world model steps on ``batch``; then this
        update's half is held."""
        agent = self.agent
        pending, self.pending = self.pending, None
        running = self._pool().submit(agent._behaviour_update, *pending) if pending is not None else None
        post, metrics = agent.wm.update(batch)
        if running is not None:
            metrics.update(running.result())
        self._stage(agent._imagination_starts(post))
        return metrics

    def flush(self) -> dict[str, float]:
        """Run a held half now (its metrics; none when nothing is held)."""
        pending, self.pending = self.pending, None
        return self.agent._behaviour_update(*pending) if pending is not None else {}

    def drop(self) -> None:
        """Forget a held half (it belongs to a state being replaced)."""
        self.pending = None

    def _stage(self, start: dict[str, torch.Tensor]) -> None:
        """Hold the half of the update just done: the world model's parameters copied into the one the
        imagination reads, and the rollout's normal draws made now, where the sequential update makes them."""
        from cftool.agents.dreamer.accel.fused import imagination_noise

        agent = self.agent
        if self._imagined_wm is None:  # a copy without the optimiser (memo: the optimiser maps to None)
            self._imagined_wm = copy.deepcopy(agent.wm, memo={id(agent.wm.opt): None})
        with torch.no_grad():
            for target, source in zip(self._imagined_wm.parameters(), agent.wm.parameters()):
                target.copy_(source)
        noise = imagination_noise(start["stoch"], agent.action_dim, agent.config.model.horizon)
        self.pending = (self._imagined_wm, start, noise)

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dreamer-behaviour")
        return self._executor
