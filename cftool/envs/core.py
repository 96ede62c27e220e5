"""The batched tuning MDP that every environment class wraps.

:class:`TuningCore` holds K filter instances and steps them all with one simulator call. Each
sub-environment owns its random generator and draws its randoms in a fixed order (instance at
reset; per step the non-tunables' jitter, then the measurement noise), so K single environments
seeded ``s, s+1, …`` and one batched environment seeded ``s`` produce the same transitions.

Observation (float32 ``[8·F]``, F grid points): point-major, for each grid point
``[Re S11, Im S11, Re S12, Im S12, Re S21, Im S21, Re S22, Im S22]`` of the *measured* response
(circuit response + complex Gaussian noise), clipped to [−1, 1]. ``obs.reshape(F, 4, 2)`` recovers it.

Reward: ``−reward_scale · Σ violation_dB`` over the mask points that miss their level (the mask
evaluation of the measured response, :mod:`cftool.sim.masks`); ``reward_scale`` defaults to
1/(number of mask points), i.e. minus the mean violation. When every mask is met the reward is
``success_bonus`` (100) and the episode terminates; it is truncated at the spec's horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cftool.sim.filter import FilterModel, NonTunables
from cftool.sim.masks import MaskEvaluator, MaskReport
from cftool.sim.network import SParameters
from cftool.spec import FilterSpec


@dataclass
class StepResult:
    """One batched transition; arrays have a leading ``[K]`` axis."""

    obs: np.ndarray  # [K, obs_dim] float32
    reward: np.ndarray  # [K] float64
    terminated: np.ndarray  # [K] bool
    truncated: np.ndarray  # [K] bool
    report: MaskReport
    measured: SParameters


class TuningCore:
    """K detuned filters, stepped together (see the module docstring for the MDP)."""

    def __init__(self, spec: FilterSpec, num_envs: int = 1):
        self.spec = spec
        self.model = FilterModel(spec)
        self.masks = MaskEvaluator(spec)
        self.num_envs = num_envs
        self.n_screws = spec.n_screws
        self.n_freq = spec.grid.points
        self.obs_dim = spec.obs_dim
        self.horizon = spec.episode.horizon
        self.success_bonus = spec.episode.success_bonus
        self.reward_scale = spec.episode.reward_scale or 1.0 / self.masks.n_points
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(num_envs)]
        self.offsets = np.zeros((num_envs, self.n_screws))
        self.non_tunables = self.model.nominal_non_tunables(num_envs)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.last_report: MaskReport | None = None
        self.last_measured: SParameters | None = None

    # --- randomness ----------------------------------------------------------------------------
    def seed(self, index: int, seed: int | None) -> None:
        self.rngs[index] = np.random.default_rng(seed)

    def _draw_instances(self, indices: np.ndarray) -> None:
        parts, offsets = [], []
        for i in indices:
            d, nt = self.model.sample(self.rngs[i], 1)
            offsets.append(d[0])
            parts.append(nt)
        if len(parts):
            self.offsets[indices] = np.asarray(offsets)
            nt_new = NonTunables.concatenate(parts)
            for field in ("qu", "port_scale", "parasitic", "drift_mhz"):
                getattr(self.non_tunables, field)[indices] = getattr(nt_new, field)

    def _draw_normals(self, indices: np.ndarray, count: int) -> np.ndarray:
        """``count`` standard normals per listed sub-env, each from its own generator, ``[len, count]``."""
        z = np.empty((len(indices), count))
        for row, i in enumerate(indices):
            self.rngs[i].standard_normal(out=z[row])
        return z

    def _noise_from_normals(self, z: np.ndarray) -> np.ndarray:
        """Complex measurement noise ``[k, 4, F]`` from ``[k, 8·F]`` standard normals (real parts first)."""
        z = z.reshape(-1, 2, 4, self.n_freq)
        return self.spec.noise.measurement * (z[:, 0] + 1j * z[:, 1])

    def _measurement_noise(self, indices: np.ndarray) -> np.ndarray:
        return self._noise_from_normals(self._draw_normals(indices, 8 * self.n_freq))

    # --- the MDP ---------------------------------------------------------------------------------
    def _measure(self, indices: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, MaskReport, SParameters]:
        nt = self.non_tunables[indices]
        clean = self.model.response(self.offsets[indices], nt)
        s = np.stack([clean.s11, clean.s12, clean.s21, clean.s22]) + noise.transpose(1, 0, 2)  # [4, k, F]
        measured = SParameters(clean.freq_hz, s[0], s[1], s[2], s[3])
        obs = np.empty((len(indices), self.n_freq, 4, 2), dtype=np.float32)
        obs[..., 0] = s.real.transpose(1, 2, 0)
        obs[..., 1] = s.imag.transpose(1, 2, 0)
        np.clip(obs, -1.0, 1.0, out=obs)
        return obs.reshape(len(indices), self.obs_dim), self.masks.evaluate(measured), measured

    def reset(self, indices=None) -> tuple[np.ndarray, MaskReport]:
        """Draw new detuned instances for ``indices`` (all by default); returns their observations."""
        indices = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=int)
        self._draw_instances(indices)
        self.steps[indices] = 0
        obs, report, _ = self._measure(indices, self._measurement_noise(indices))
        return obs, report

    def step(self, actions: np.ndarray) -> StepResult:
        """Turn every screw of every sub-env by ``actions`` ``[K, m]`` (unit actions, clipped to [−1, 1])."""
        actions = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_envs, self.n_screws), -1.0, 1.0)
        self.offsets = self.model.clip_offsets(self.offsets + actions)
        all_idx = np.arange(self.num_envs)
        n_jitter = self.model.n_jitter_normals
        z = self._draw_normals(all_idx, n_jitter + 8 * self.n_freq)  # per env: jitter, then measurement noise
        normals = z[:, :n_jitter]
        noise = self._noise_from_normals(z[:, n_jitter:])
        self.non_tunables = self.model.jitter(self.non_tunables, normals)
        self.steps += 1
        obs, report, measured = self._measure(all_idx, noise)
        tuned = report.tuned
        reward = np.where(tuned, self.success_bonus, -self.reward_scale * report.total_violation_db)
        truncated = (self.steps >= self.horizon) & ~tuned
        self.last_report, self.last_measured = report, measured
        return StepResult(obs, reward, tuned.copy(), truncated, report, measured)

    def clean_response(self, indices=None) -> SParameters:
        """Noise-free response of the current instances (for rendering and baselines)."""
        indices = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=int)
        return self.model.response(self.offsets[indices], self.non_tunables[indices])

    def info(self, index: int, report: MaskReport, row: int | None = None) -> dict:
        """The ``info`` dict of one sub-env. ``offsets``/``params``/``qu``/``drift_mhz`` are the true
        hidden state, for baselines and debugging only — an agent must not use them."""
        row = index if row is None else row
        nt = self.non_tunables
        return {
            "is_success": bool(report.tuned[row]),
            "violation_db": report.violation_db[row].copy(),
            "margin_db": report.margin_db[row].copy(),
            "offsets": self.offsets[index].copy(),
            "params": self.model.parameters(self.offsets[index : index + 1])[0],
            "qu": nt.qu[index].copy(),
            "port_scale": nt.port_scale[index].copy(),
            "parasitic": nt.parasitic[index].copy(),
            "drift_mhz": float(nt.drift_mhz[index]),
            "step": int(self.steps[index]),
        }

    def batch_info(self, report: MaskReport, indices=None) -> dict[str, np.ndarray]:
        """The same as :meth:`info` for many sub-envs at once, as arrays with a leading axis."""
        idx = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=int)
        nt = self.non_tunables
        return {
            "is_success": report.tuned.copy(),
            "violation_db": report.violation_db.copy(),
            "margin_db": report.margin_db.copy(),
            "offsets": self.offsets[idx].copy(),
            "params": self.model.parameters(self.offsets[idx]),
            "qu": nt.qu[idx].copy(),
            "port_scale": nt.port_scale[idx].copy(),
            "parasitic": nt.parasitic[idx].copy(),
            "drift_mhz": nt.drift_mhz[idx].copy(),
            "step": self.steps[idx].copy(),
        }
