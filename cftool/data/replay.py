"""Feeding stored episodes to the agents: Dreamer-style sequence batches and SB3 replay buffers.

Sequence convention (:class:`SequenceReplay`, as in DreamerV3's PyTorch ports): an episode of T
steps becomes T+1 *rows*; row t holds

==================  ==========================================================================
``obs``             o_t
``action``          a_{t-1}, the action that led to o_t (zeros at t = 0)
``reward``          r_{t-1}, the reward received for it (0 at t = 0)
``is_first``        t = 0 (o_t comes from a reset: the recurrent state starts afresh)
``is_last``         t = T (the episode ended here, terminated or truncated)
``is_terminal``     t = T and the episode terminated (no bootstrapping past o_t); a truncated
                    episode's last row has ``is_last`` but not ``is_terminal``
==================  ==========================================================================

A batch is ``B`` windows of ``L`` consecutive rows of the episodes laid end to end, so a window
may run from one episode into the next; ``is_first`` marks where (the world model resets there).
With ``cross_episodes=False`` windows stay inside one episode (episodes with fewer than L rows,
T+1 < L, are then never sampled).

SB3 (:func:`fill_replay_buffer`): transition t of an episode is ``(o_t, o_{t+1}, a_t, r_t)`` with
``done = terminated or truncated`` and — when the buffer has ``handle_timeout_termination`` — the
``timeouts`` flag set for truncations, exactly what stable-baselines3 stores when it collects the
same steps from a VecEnv (``TimeLimit.truncated``), so SAC bootstraps through the horizon.
"""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np


class SequenceReplay:
    """Episodes as rows (see the module docstring), sampled as fixed-length sequences."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int = 1024):
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self._size = 0
        self._episodes = 0
        self._alloc(max(1, capacity))
        self._starts_cache: dict[tuple[int, bool], np.ndarray] = {}

    def _alloc(self, capacity: int) -> None:
        old = getattr(self, "_obs", None)
        obs = np.zeros((capacity, self.obs_dim), np.float32)
        action = np.zeros((capacity, self.action_dim), np.float32)
        reward = np.zeros(capacity, np.float32)
        flags = {k: np.zeros(capacity, bool) for k in ("is_first", "is_last", "is_terminal")}
        episode = np.zeros(capacity, np.int64)
        if old is not None:
            n = self._size
            obs[:n], action[:n], reward[:n], episode[:n] = (
                self._obs[:n],
                self._action[:n],
                self._reward[:n],
                self._episode[:n],
            )
            for k in flags:
                flags[k][:n] = self._flags[k][:n]
        self._obs, self._action, self._reward, self._flags, self._episode = obs, action, reward, flags, episode

    # --- filling ---------------------------------------------------------------------------------
    @classmethod
    def from_dataset(cls, dataset, indices: Iterable[int] | None = None) -> SequenceReplay:
        """All (or the given) episodes of a :class:`~cftool.data.Dataset`."""
        replay = cls(dataset.obs_dim, dataset.action_dim, capacity=max(1, dataset.total_steps + dataset.total_episodes))
        for episode in dataset.episodes(indices):
            replay.add_episode(
                episode.observations, episode.actions, episode.rewards, episode.terminations, episode.truncations
            )
        return replay

    def add_episode(self, observations, actions, rewards, terminations, truncations=None) -> None:
        """Append one episode (arrays as stored: T+1 observations, T of the rest)."""
        obs = np.asarray(observations, np.float32).reshape(-1, self.obs_dim)
        steps = obs.shape[0] - 1
        act = np.asarray(actions, np.float32).reshape(steps, self.action_dim)
        rew = np.asarray(rewards, np.float32).reshape(steps)
        term = np.asarray(terminations, bool).reshape(steps)
        if steps < 1:
            raise ValueError("an episode needs at least one step")
        rows = steps + 1
        if self._size + rows > self._obs.shape[0]:
            self._alloc(max(2 * self._obs.shape[0], self._size + rows))
        s = slice(self._size, self._size + rows)
        self._obs[s] = obs
        self._action[s] = 0.0
        self._action[self._size + 1 : self._size + rows] = act
        self._reward[s] = 0.0
        self._reward[self._size + 1 : self._size + rows] = rew
        for k in self._flags:
            self._flags[k][s] = False
        self._flags["is_first"][self._size] = True
        self._flags["is_last"][self._size + steps] = True
        self._flags["is_terminal"][self._size + steps] = bool(term[-1])
        self._episode[s] = self._episodes
        self._episodes += 1
        self._size += rows
        self._starts_cache.clear()

    # --- sampling --------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        return self._size

    @property
    def episodes(self) -> int:
        return self._episodes

    def __len__(self) -> int:
        return self._size

    def valid_starts(self, length: int, cross_episodes: bool = True) -> np.ndarray:
        """Row indices where a window of ``length`` rows may start."""
        key = (length, cross_episodes)
        if key not in self._starts_cache:
            if length < 1:
                raise ValueError("length must be at least 1")
            n = self._size - length + 1
            starts = np.arange(max(n, 0))
            if not cross_episodes and n > 0:
                ep = self._episode[: self._size]
                starts = starts[ep[starts] == ep[starts + length - 1]]
            self._starts_cache[key] = starts
        return self._starts_cache[key]

    def sample(
        self, batch_size: int, length: int, rng: np.random.Generator | int | None = None, cross_episodes: bool = True
    ) -> dict[str, np.ndarray]:
        """``batch_size`` windows of ``length`` rows, drawn uniformly over the valid starts.

        Returns ``obs`` [B, L, obs_dim] float32, ``action`` [B, L, m] float32, ``reward`` [B, L]
        float32 and ``is_first`` / ``is_last`` / ``is_terminal`` [B, L] bool.
        """
        starts = self.valid_starts(length, cross_episodes)
        if not len(starts):
            where = "in one episode" if not cross_episodes else "in the replay"
            raise ValueError(f"no sequence of {length} rows {where} ({self._size} rows, {self._episodes} episodes)")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        idx = rng.choice(starts, size=batch_size)[:, None] + np.arange(length)
        return {
            "obs": self._obs[idx],
            "action": self._action[idx],
            "reward": self._reward[idx],
            "is_first": self._flags["is_first"][idx],
            "is_last": self._flags["is_last"][idx],
            "is_terminal": self._flags["is_terminal"][idx],
        }


def sample_sequences(
    dataset, batch_size: int, length: int, seed: int | None = None, cross_episodes: bool = True
) -> dict[str, np.ndarray]:
    """One batch of sequences from a dataset (loads it; keep a :class:`SequenceReplay` to sample often)."""
    return SequenceReplay.from_dataset(dataset).sample(batch_size, length, rng=seed, cross_episodes=cross_episodes)


# --- stable-baselines3 ---------------------------------------------------------------------------
def _transitions(episode) -> dict[str, np.ndarray]:
    obs = np.asarray(episode.observations)
    term = np.asarray(episode.terminations, bool)
    trunc = np.asarray(episode.truncations, bool)
    return {
        "obs": obs[:-1],
        "next_obs": obs[1:],
        "action": np.asarray(episode.actions),
        "reward": np.asarray(episode.rewards, np.float32),
        "done": (term | trunc).astype(np.float32),
        "timeout": (trunc & ~term).astype(np.float32),
    }


def fill_replay_buffer(buffer, episodes: Iterable[Any]) -> int:
    """Add every transition of ``episodes`` (a :class:`~cftool.data.Dataset` or Episode-likes) to an
    SB3 ``ReplayBuffer``, as ``buffer.add`` would one step at a time; returns the number added.

    With ``n_envs = K > 1`` consecutive transitions fill the K columns of a row; the last
    ``total % K`` transitions, which cannot fill a row, are left out. A buffer smaller than the data
    keeps the newest transitions, as sequential adds would.
    """
    from gymnasium import spaces

    if isinstance(buffer.observation_space, spaces.Dict):
        raise TypeError("dict observation spaces (DictReplayBuffer) are not supported")
    k = buffer.n_envs
    staged: list[dict[str, np.ndarray]] = []
    staged_n = 0
    added = 0
    for episode in episodes:
        part = _transitions(episode)
        staged.append(part)
        staged_n += len(part["reward"])
        if staged_n >= max(k, 4096):
            added += _flush_rows(buffer, staged, keep_remainder=True)
            staged_n = sum(len(p["reward"]) for p in staged)
    added += _flush_rows(buffer, staged, keep_remainder=False)
    return added


def _flush_rows(buffer, staged: list[dict[str, np.ndarray]], keep_remainder: bool) -> int:
    if not staged:
        return 0
    k = buffer.n_envs
    batch = {key: np.concatenate([p[key] for p in staged]) for key in staged[0]}
    n = len(batch["reward"])
    rows = n // k
    used = rows * k
    staged.clear()
    if keep_remainder and used < n:
        staged.append({key: v[used:] for key, v in batch.items()})
    if rows == 0:
        return 0
    data = {key: v[:used].reshape(rows, k, *v.shape[1:]) for key, v in batch.items()}
    if buffer.optimize_memory_usage:  # obs and next obs share one array: replay SB3's own add()
        for r in range(rows):
            infos = [{"TimeLimit.truncated": bool(t)} for t in data["timeout"][r]]
            buffer.add(
                data["obs"][r], data["next_obs"][r], data["action"][r], data["reward"][r], data["done"][r], infos
            )
        return used
    size = buffer.buffer_size
    first = max(0, rows - size)  # rows that later rows would overwrite anyway
    idx = (buffer.pos + np.arange(first, rows)) % size
    obs_shape = buffer.observations.shape[2:]
    buffer.observations[idx] = data["obs"][first:].reshape(len(idx), k, *obs_shape)
    buffer.next_observations[idx] = data["next_obs"][first:].reshape(len(idx), k, *obs_shape)
    buffer.actions[idx] = data["action"][first:].reshape(len(idx), k, buffer.action_dim)
    buffer.rewards[idx] = data["reward"][first:]
    buffer.dones[idx] = data["done"][first:]
    if buffer.handle_timeout_termination:
        buffer.timeouts[idx] = data["timeout"][first:]
    end = buffer.pos + rows
    if end >= size:
        buffer.full = True
    buffer.pos = end % size
    return used


def make_replay_buffer(
    dataset,
    buffer_size: int | None = None,
    device: str = "cpu",
    n_envs: int = 1,
    handle_timeout_termination: bool = True,
):
    """An SB3 ``ReplayBuffer`` for the dataset's spaces, filled with its transitions.

    ``buffer_size`` defaults to the dataset's number of steps.
    """
    from stable_baselines3.common.buffers import ReplayBuffer

    buffer = ReplayBuffer(
        buffer_size or max(dataset.total_steps, n_envs),
        dataset.observation_space,
        dataset.action_space,
        device=device,
        n_envs=n_envs,
        handle_timeout_termination=handle_timeout_termination,
    )
    fill_replay_buffer(buffer, dataset)
    return buffer
