"""The batched tuning MDP that every environment class wraps.

:class:`TuningCore` holds K filter instances and steps them all with one call into a compiled kernel
(simulation, measurement noise, observation and mask evaluation fused per instance,
:func:`cftool.sim.measurement.measure_batch`). Each sub-environment owns its random generator: at reset
it draws the detuned instance and then a 64-bit episode key. Every later random number of the
episode is a function of (key, step count, stream) only — the non-tunables' jitter of step t is
stream 1 at counter t, the measurement noise after reset (t = 0) and after step t is stream 0 at
counter t (:mod:`cftool.sim.random_normals`: SplitMix64 from a hash of the three, ziggurat normals). So K
single environments seeded ``s, s+1, …`` and one batched environment seeded ``s`` draw exactly the
same instances, jitter and noise and produce the same transitions (the simulated responses agree to
~1e-13: a batch is simulated eight instances at a time in SIMD lanes, a single filter alone), and
the kernels draw the normals inside their parallel loop.

Observation (float32 ``[8·F]``, F grid points): point-major, for each grid point
``[Re S11, Im S11, Re S12, Im S12, Re S21, Im S21, Re S22, Im S22]`` of the *measured* response
(circuit response + complex Gaussian noise), clipped to [−1, 1]. ``obs.reshape(F, 4, 2)`` recovers it.

Reward: ``−reward_scale · Σ violation_dB`` over the mask points that miss their level (the mask
evaluation of the measured response, :mod:`cftool.sim.masks`); ``reward_scale`` defaults to
1/(number of mask points), i.e. minus the mean violation. When every mask is met the reward is
``success_bonus`` (100) and the episode terminates; it is truncated at the spec's horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cftool.envs.observation import observation_sparams
from cftool.sim import measurement, random_normals
from cftool.sim.circuit import EIG_CONDITION_LIMIT, direct_from_prepared, lowpass_frequency
from cftool.sim.filter import FilterModel, NonTunables
from cftool.sim.masks import MaskEvaluator, MaskReport
from cftool.sim.network import SParameters
from cftool.spec import FilterSpec


class _Measurement:
    """The measured response of one ``_measure`` call, computed when first asked for.

    The kernels do not store it while stepping (it would cost ~1 µs per sub-env and step for a
    result no agent sees); the prepared matrices and the random-stream positions are kept instead,
    and the counter-based noise makes the recomputation exact.
    """

    def __init__(self, core: "TuningCore", prepared: tuple, keys: np.ndarray, counters: np.ndarray):
        self._args = (core, prepared, keys, counters)
        self._value: SParameters | None = None

    def get(self) -> SParameters:
        if self._value is None:
            core, prepared, keys, counters = self._args
            self._value = core._run(prepared, keys, counters, keep_measured=True)[3]
            self._args = None
        return self._value


@dataclass
class StepResult:
    """One batched transition; arrays have a leading ``[K]`` axis.

    ``measured`` (the noisy response the observation and the masks come from, :class:`SParameters`
    ``[K, F]``) is computed on first access, exactly as the step drew it.
    """

    obs: np.ndarray  # [K, obs_dim] float32
    reward: np.ndarray  # [K] float64
    terminated: np.ndarray  # [K] bool
    truncated: np.ndarray  # [K] bool
    report: MaskReport
    _measurement: _Measurement = field(repr=False)

    @property
    def measured(self) -> SParameters:
        return self._measurement.get()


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
        self.keys = np.zeros(num_envs, dtype=np.uint64)  # per-episode key of the counter-based randoms
        self._lam = lowpass_frequency(self.model.freq_hz, spec.f0_hz, spec.bw_hz)
        self.last_report: MaskReport | None = None
        self._last_measurement: _Measurement | None = None

    # --- randomness ----------------------------------------------------------------------------
    def seed(self, index: int, seed: int | None) -> None:
        self.rngs[index] = np.random.default_rng(seed)

    def _draw_instances(self, indices: np.ndarray) -> None:
        """New instances for ``indices``, each from its own generator, followed by its episode key."""
        parts, offsets = [], []
        for i in indices:
            rng = self.rngs[i]
            d, nt = self.model.sample(rng, 1)
            offsets.append(d[0])
            parts.append(nt)
            self.keys[i] = rng.integers(0, 2**64, dtype=np.uint64)
        if len(parts):
            self.offsets[indices] = np.asarray(offsets)
            nt_new = NonTunables.concatenate(parts)
            for name in ("qu", "port_scale", "parasitic", "drift_mhz"):
                getattr(self.non_tunables, name)[indices] = getattr(nt_new, name)

    # --- the MDP ---------------------------------------------------------------------------------
    def _measure(self, indices: np.ndarray | None) -> tuple[np.ndarray, MaskReport, _Measurement]:
        """Simulate, add the measurement noise, pack the observations and evaluate the masks of
        ``indices`` (all sub-envs when None), at their current step counts."""
        if indices is None:
            offsets, nt, keys, counters = self.offsets, self.non_tunables, self.keys.copy(), self.steps.copy()
        else:
            offsets, nt, keys, counters = (
                self.offsets[indices],
                self.non_tunables[indices],
                self.keys[indices],
                self.steps[indices],
            )
        prepared = self.model.prepared(self.model.parameters(offsets), nt)
        obs, worst, violation, _ = self._run(prepared, keys, counters, keep_measured=False)
        return obs, self.masks.report(worst, violation), _Measurement(self, prepared, keys, counters)

    def _run(self, prepared: tuple, keys: np.ndarray, counters: np.ndarray, keep_measured: bool):
        """(obs, worst, violation, measured response or None) of prepared instances (B, m_S, m_L)."""
        B, m_s, m_l = prepared
        k = B.shape[0]
        obs = np.empty((k, self.obs_dim), dtype=np.float32)
        measured = np.empty((k if keep_measured else 0, self.obs_dim))  # the observation's layout, float64
        worst = np.empty((k, self.masks.n_masks))
        violation = np.empty((k, self.masks.n_masks))
        condition = np.empty(k)
        sigma = float(self.spec.noise.measurement)
        tables = self.masks.tables
        measurement.measure_batch(
            B, m_s, m_l, self._lam, keys, counters, sigma, tables, obs, measured, worst, violation, condition
        )
        bad = np.flatnonzero(~(condition <= EIG_CONDITION_LIMIT))
        if bad.size:  # near-defective instances: the direct solve, then the same noise and masks
            clean = direct_from_prepared(B[bad], m_s[bad], m_l[bad], self._lam)
            measurement.measure_rows(clean, bad, keys, counters, sigma, tables, obs, measured, worst, violation)
        sparams = None
        if keep_measured:
            sparams = observation_sparams(self.spec, measured, self.model.freq_hz)
        return obs, worst, violation, sparams

    def reset(self, indices=None) -> tuple[np.ndarray, MaskReport]:
        """Draw new detuned instances for ``indices`` (all by default); returns their observations."""
        all_envs = indices is None
        indices = np.arange(self.num_envs) if all_envs else np.asarray(indices, dtype=int)
        self._draw_instances(indices)
        self.steps[indices] = 0
        obs, report, _ = self._measure(None if all_envs else indices)
        return obs, report

    def step(self, actions: np.ndarray) -> StepResult:
        """Turn every screw of every sub-env by ``actions`` ``[K, m]`` (unit actions, clipped to [−1, 1])."""
        actions = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_envs, self.n_screws), -1.0, 1.0)
        self.offsets = self.model.clip_offsets(self.offsets + actions)
        self.steps += 1
        normals = np.empty((self.num_envs, self.model.n_jitter_normals))
        random_normals.normals_batch(self.keys, self.steps, random_normals.JITTER_STREAM, normals)
        self.non_tunables = self.model.jitter(self.non_tunables, normals)
        obs, report, measured = self._measure(None)
        tuned = report.tuned
        reward = np.where(tuned, self.success_bonus, -self.reward_scale * report.total_violation_db)
        truncated = (self.steps >= self.horizon) & ~tuned
        self.last_report, self._last_measurement = report, measured
        return StepResult(obs, reward, tuned.copy(), truncated, report, measured)

    def current_measured(self) -> SParameters:
        """The measured response of every sub-env at its current step, with the noise its last
        reset/step drew (the counter-based noise makes the recomputation exact): what a network
        analyser on the simulated filter would show, for writing it as a Touchstone file."""
        return self._measure(None)[2].get()

    def observe(self, measured: SParameters) -> tuple[np.ndarray, MaskReport]:
        """(observations ``[K, obs_dim]`` float32, mask report) of responses measured elsewhere (a
        network analyser), ``[K, F]`` on the spec's grid: the environment's own measurement kernel
        (:func:`cftool.sim.measurement.measure_rows`) with no noise added — the measurement already
        carries its own — so a response equal to the one an episode measured gives the same
        observation and masks bit for bit."""
        clean = np.ascontiguousarray(measured.stacked().transpose(2, 0, 1), dtype=np.complex128)  # [4, K, F]
        if clean.shape[2] != self.n_freq:
            raise ValueError(f"responses have {clean.shape[2]} grid points, the spec {self.n_freq}")
        k = clean.shape[1]
        obs = np.empty((k, self.obs_dim), dtype=np.float32)
        worst = np.empty((k, self.masks.n_masks))
        violation = np.empty((k, self.masks.n_masks))
        keys, counters = np.zeros(k, dtype=np.uint64), np.zeros(k, dtype=np.int64)
        rows = np.arange(k, dtype=np.int64)
        measurement.measure_rows(
            clean, rows, keys, counters, 0.0, self.masks.tables, obs, np.empty((0, self.obs_dim)), worst, violation
        )
        return obs, self.masks.report(worst, violation)

    @property
    def last_measured(self) -> SParameters | None:
        """The measured response of the last step (computed on first access)."""
        return None if self._last_measurement is None else self._last_measurement.get()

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
