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

Rows sit in append-only streams: one per sub-environment of a training run (its steps as they come,
the batched env's same-step autoreset giving the last row of an episode and the first of the next
in one step) and extra ones holding stored episodes laid end to end. A batch is ``B`` windows of
``L`` consecutive rows of one stream, drawn uniformly over all streams' valid starts, so a window
may run from one episode into the next; ``is_first`` marks where (the world model resets there).
With ``cross_episodes=False`` windows stay inside one episode (episodes with fewer than L rows,
T+1 < L, are then never sampled).

SB3 (:func:`fill_replay_buffer`): transition t of an episode is ``(o_t, o_{t+1}, a_t, r_t)`` with
``done = terminated or truncated`` and — when the buffer has ``handle_timeout_termination`` — the
``timeouts`` flag set for truncations, exactly what stable-baselines3 stores when it collects the
same steps from a VecEnv (``TimeLimit.truncated``), so SAC bootstraps through the horizon.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import numpy as np


FIELDS = ("obs", "action", "reward", "is_first", "is_last", "is_terminal")


class _Stream:
    """One append-only run of rows (the fields of :data:`FIELDS`), grown by doubling."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int = 256):
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.size = 0
        self.data = self._empty(capacity)

    def _empty(self, n: int) -> dict[str, np.ndarray]:
        return {
            "obs": np.zeros((n, self.obs_dim), np.float32),
            "action": np.zeros((n, self.action_dim), np.float32),
            "reward": np.zeros(n, np.float32),
            "is_first": np.zeros(n, bool),
            "is_last": np.zeros(n, bool),
            "is_terminal": np.zeros(n, bool),
        }

    def reserve(self, n: int) -> None:
        cap = len(self.data["reward"])
        if self.size + n > cap:
            new = self._empty(max(2 * cap, self.size + n))
            for k in FIELDS:
                new[k][: self.size] = self.data[k][: self.size]
            self.data = new

    def append(self, rows: dict[str, np.ndarray]) -> None:
        n = len(rows["reward"])
        self.reserve(n)
        for k in FIELDS:
            self.data[k][self.size : self.size + n] = rows[k]
        self.size += n

    def view(self, start: int = 0, end: int | None = None) -> dict[str, np.ndarray]:
        end = self.size if end is None else end
        return {k: self.data[k][start:end] for k in FIELDS}

    def starts(self, length: int, cross_episodes: bool) -> np.ndarray | int:
        """Where a window of ``length`` rows may start: their number when every row up to
        ``size - length`` may (``cross_episodes``), else the row indices (no ``is_first`` inside)."""
        n = int(max(0, self.size - length + 1))
        if cross_episodes or n == 0:
            return n
        first = np.cumsum(self.data["is_first"][: self.size])  # episode number of each row
        starts = np.arange(n)
        return starts[first[starts] == first[starts + length - 1]]


class SequenceReplay:
    """Rows (see the module docstring) in append-only *streams*, sampled as fixed-length windows.

    Streams ``0 … num_envs-1`` take a batched environment's steps as they come (:meth:`add_first`,
    :meth:`add_step`: the newest steps are sampleable at once); stored episodes go end to end into
    extra streams (:meth:`add_episode`, :meth:`add_dataset`, :meth:`from_dataset`). Windows are drawn
    uniformly over every stream's valid starts and never span two streams. Streams only grow, so a
    checkpoint stores the rows added since the previous one (:meth:`chunk_since`) and a replay is
    rebuilt by concatenating the chunks (:meth:`load_chunks`).
    """

    def __init__(self, obs_dim: int, action_dim: int, num_envs: int = 0):
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.num_envs = int(num_envs)
        self.streams = [_Stream(self.obs_dim, self.action_dim) for _ in range(self.num_envs)]

    # --- filling ---------------------------------------------------------------------------------
    @classmethod
    def from_dataset(cls, dataset, indices: Iterable[int] | None = None) -> SequenceReplay:
        """All (or the given) episodes of a :class:`~cftool.data.Dataset`, end to end in one stream."""
        replay = cls(dataset.obs_dim, dataset.action_dim)
        replay.add_episodes(dataset.episodes(indices), capacity=dataset.total_steps + dataset.total_episodes)
        return replay

    def add_dataset(self, dataset_id: str, root: str | Path | None = None) -> tuple[int, int]:
        """Warm start: every episode of an HDF5 (Minari layout) dataset, end to end in one new
        stream. Returns (episodes, steps) added."""
        from cftool.data import open_dataset

        with open_dataset(dataset_id, root) as ds:
            if ds.obs_dim != self.obs_dim or ds.action_dim != self.action_dim:
                raise ValueError(
                    f"dataset {dataset_id} has observations of {ds.obs_dim} and actions of {ds.action_dim} floats; "
                    f"this filter needs {self.obs_dim} and {self.action_dim}"
                )
            return self.add_episodes(ds.episodes(), capacity=ds.total_steps + ds.total_episodes)

    def add_episodes(self, episodes: Iterable[Any], capacity: int = 256) -> tuple[int, int]:
        """Episode-likes (:class:`~cftool.data.Episode`) end to end in one new stream of room for
        ``capacity`` rows; returns (episodes, steps) added."""
        self.streams.append(_Stream(self.obs_dim, self.action_dim, capacity=max(1, capacity)))
        stream = len(self.streams) - 1
        count = steps = 0
        for ep in episodes:
            self.add_episode(ep.observations, ep.actions, ep.rewards, ep.terminations, ep.truncations, stream=stream)
            count += 1
            steps += len(ep.rewards)
        return count, steps

    def add_episode(
        self, observations, actions, rewards, terminations, truncations=None, stream: int | None = None
    ) -> None:
        """One whole episode (T+1 observations, T of the rest), appended to ``stream`` (by default
        the newest extra stream, a new one if there is none)."""
        obs = np.asarray(observations, np.float32).reshape(-1, self.obs_dim)
        steps = obs.shape[0] - 1
        if steps < 1:
            raise ValueError("an episode needs at least one step")
        rows = {
            "obs": obs,
            "action": np.concatenate(
                [np.zeros((1, self.action_dim), np.float32), np.asarray(actions, np.float32).reshape(steps, -1)]
            ),
            "reward": np.concatenate([[0.0], np.asarray(rewards, np.float32).reshape(steps)]).astype(np.float32),
            "is_first": np.zeros(steps + 1, bool),
            "is_last": np.zeros(steps + 1, bool),
            "is_terminal": np.zeros(steps + 1, bool),
        }
        rows["is_first"][0] = True
        rows["is_last"][-1] = True
        rows["is_terminal"][-1] = bool(np.asarray(terminations).reshape(-1)[-1])
        if stream is None:
            if len(self.streams) == self.num_envs:
                self.streams.append(_Stream(self.obs_dim, self.action_dim))
            stream = len(self.streams) - 1
        self.streams[stream].append(rows)

    def add_first(self, obs: np.ndarray, envs=None) -> None:
        """First rows (``is_first``) of new episodes in the given sub-envs (all by default)."""
        envs = range(self.num_envs) if envs is None else envs
        for row, i in enumerate(envs):
            self.streams[i].append(self._row(obs[row], None, 0.0, first=True))

    def add_step(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        final_obs: np.ndarray | None = None,
    ) -> None:
        """One batched env step. ``obs`` is what the env returned (for finished sub-envs already the
        next episode's first observation, with the finished episode's last one in ``final_obs``)."""
        done = np.asarray(terminated) | np.asarray(truncated)
        for i in range(self.num_envs):
            last = final_obs[i] if done[i] and final_obs is not None else obs[i]
            self.streams[i].append(self._row(last, action[i], reward[i], last=done[i], terminal=terminated[i]))
            if done[i]:
                self.streams[i].append(self._row(obs[i], None, 0.0, first=True))

    def _row(self, obs, action, reward, first=False, last=False, terminal=False) -> dict[str, np.ndarray]:
        return {
            "obs": np.asarray(obs, np.float32).reshape(1, self.obs_dim),
            "action": np.zeros((1, self.action_dim), np.float32)
            if action is None
            else np.asarray(action, np.float32).reshape(1, -1),
            "reward": np.asarray([reward], np.float32),
            "is_first": np.asarray([first]),
            "is_last": np.asarray([bool(last)]),
            "is_terminal": np.asarray([bool(terminal)]),
        }

    # --- sampling --------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        return sum(s.size for s in self.streams)

    @property
    def episodes(self) -> int:
        """Episodes begun (rows with ``is_first``)."""
        return int(sum(s.data["is_first"][: s.size].sum() for s in self.streams))

    def __len__(self) -> int:
        return self.rows

    def can_sample(self, length: int) -> bool:
        return any(s.size >= length for s in self.streams)

    def sample(
        self, batch_size: int, length: int, rng: np.random.Generator | int | None = None, cross_episodes: bool = True
    ) -> dict[str, np.ndarray]:
        """``batch_size`` windows of ``length`` rows, drawn uniformly over the valid starts of all
        streams (with ``cross_episodes=False`` only windows inside one episode).

        Returns ``obs`` [B, L, obs_dim] float32, ``action`` [B, L, m] float32, ``reward`` [B, L]
        float32 and ``is_first`` / ``is_last`` / ``is_terminal`` [B, L] bool.
        """
        if length < 1:
            raise ValueError("length must be at least 1")
        starts = [s.starts(length, cross_episodes) for s in self.streams]
        counts = np.array([n if isinstance(n, int) else len(n) for n in starts], dtype=np.int64)
        total = counts.sum()
        if total == 0:
            where = "in one episode" if not cross_episodes else "in one stream"
            raise ValueError(
                f"no sequence of {length} rows {where} ({self.rows} rows, {self.episodes} episodes, "
                f"{len(self.streams)} streams)"
            )
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        flat = rng.integers(0, total, size=batch_size)
        bounds = np.cumsum(counts)
        which = np.searchsorted(bounds, flat, side="right")
        offsets = flat - (bounds[which] - counts[which])
        out = {
            k: np.empty((batch_size, length) + self.streams[0].data[k].shape[1:], self.streams[0].data[k].dtype)
            for k in FIELDS
        }
        for b, (s, t) in enumerate(zip(which, offsets)):
            data, t = self.streams[s].data, t if isinstance(starts[s], int) else starts[s][t]
            for k in FIELDS:
                out[k][b] = data[k][t : t + length]
        return out

    # --- checkpoints -----------------------------------------------------------------------------
    def sizes(self) -> list[int]:
        return [s.size for s in self.streams]

    def chunk_since(self, sizes: list[int]) -> dict[str, np.ndarray]:
        """The rows added since ``sizes`` (a previous :meth:`sizes`), as flat arrays for ``np.savez``."""
        out: dict[str, np.ndarray] = {}
        for i, s in enumerate(self.streams):
            start = sizes[i] if i < len(sizes) else 0
            part = s.view(start)
            for k in FIELDS:
                out[f"{i}/{k}"] = part[k]
        out["num_streams"] = np.asarray(len(self.streams))
        return out

    def load_chunks(self, chunks: list[dict[str, np.ndarray]], sizes: list[int] | None = None) -> None:
        """Rebuild from chunks in order (truncated to ``sizes`` if given)."""
        for chunk in chunks:
            n = int(chunk["num_streams"])
            while len(self.streams) < n:
                self.streams.append(_Stream(self.obs_dim, self.action_dim))
            for i in range(n):
                self.streams[i].append({k: chunk[f"{i}/{k}"] for k in FIELDS})
        if sizes is not None:
            del self.streams[len(sizes) :]
            for s, n in zip(self.streams, sizes):
                s.size = min(s.size, n)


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
