"""Sequence replay for Dreamer, on numpy: one append-only stream of rows per sub-environment.

Rows follow :mod:`cftool.data.replay`'s convention (DreamerV3's): row t of an episode holds o_t,
the action a_{t-1} and reward r_{t-1} that led to it (zeros at t = 0), and the flags ``is_first``,
``is_last``, ``is_terminal``. Sub-environment i appends its rows to stream i as it steps (the
batched env's same-step autoreset gives the last row of an episode and the first row of the next
in the same step), so the newest steps are sampleable at once. Windows of ``L`` consecutive rows
are drawn uniformly over every stream's valid starts and may run across an episode boundary
(``is_first`` resets the world model there).

:meth:`SequenceReplay.add_dataset` warm-starts from an HDF5 dataset written by ``cftool collect``
(its episodes laid end to end in extra streams). Streams are append-only, so a checkpoint stores
just the rows added since the previous one (:meth:`chunk_since`) and a replay is rebuilt by
concatenating the chunks (:meth:`load_chunks`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIELDS = ("obs", "action", "reward", "is_first", "is_last", "is_terminal")


class _Stream:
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


class SequenceReplay:
    """Per-sub-environment streams of rows (see the module docstring)."""

    def __init__(self, obs_dim: int, action_dim: int, num_envs: int):
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.num_envs = int(num_envs)
        self.streams = [_Stream(self.obs_dim, self.action_dim) for _ in range(self.num_envs)]

    # --- filling ---------------------------------------------------------------------------------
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

    def add_episode(
        self, observations, actions, rewards, terminations, truncations=None, stream: int | None = None
    ) -> None:
        """A whole stored episode (T+1 observations, T of the rest), appended to ``stream`` (a new
        extra stream by default)."""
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
            self.streams.append(_Stream(self.obs_dim, self.action_dim))
            stream = len(self.streams) - 1
        self.streams[stream].append(rows)

    def add_dataset(self, dataset_id: str, root: str | Path | None = None) -> tuple[int, int]:
        """Warm start: every episode of an HDF5 (Minari layout) dataset, end to end in one extra
        stream. Returns (episodes, steps) added."""
        from cftool.data import open_dataset

        with open_dataset(dataset_id, root) as ds:
            if ds.obs_dim != self.obs_dim or ds.action_dim != self.action_dim:
                raise ValueError(
                    f"dataset {dataset_id} has observations of {ds.obs_dim} and actions of {ds.action_dim} floats; "
                    f"this filter needs {self.obs_dim} and {self.action_dim}"
                )
            self.streams.append(_Stream(self.obs_dim, self.action_dim, capacity=ds.total_steps + ds.total_episodes))
            stream = len(self.streams) - 1
            episodes = steps = 0
            for ep in ds.episodes():
                self.add_episode(
                    ep.observations, ep.actions, ep.rewards, ep.terminations, ep.truncations, stream=stream
                )
                episodes += 1
                steps += len(ep)
        return episodes, steps

    # --- sampling --------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        return sum(s.size for s in self.streams)

    def __len__(self) -> int:
        return self.rows

    def can_sample(self, length: int) -> bool:
        return any(s.size >= length for s in self.streams)

    def sample(self, batch_size: int, length: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch_size`` windows of ``length`` rows: ``obs`` [B, L, obs_dim], ``action`` [B, L, m],
        ``reward`` [B, L], flags [B, L] bool."""
        counts = np.array([max(0, s.size - length + 1) for s in self.streams], dtype=np.int64)
        total = counts.sum()
        if total == 0:
            raise ValueError(f"no stream holds {length} rows yet ({self.rows} rows in {len(self.streams)} streams)")
        flat = rng.integers(0, total, size=batch_size)
        bounds = np.cumsum(counts)
        which = np.searchsorted(bounds, flat, side="right")
        starts = flat - (bounds[which] - counts[which])
        out = {
            k: np.empty((batch_size, length) + self.streams[0].data[k].shape[1:], self.streams[0].data[k].dtype)
            for k in FIELDS
        }
        for b, (s, t) in enumerate(zip(which, starts)):
            data = self.streams[s].data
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
