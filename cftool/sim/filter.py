"""A physical filter type: the spec's screw model, detuned instances and their responses.

:class:`FilterModel` turns screw offsets into S-parameters for a batch of filter instances::

    d = θ − θ*                       screw offsets from the tuned angles, in unit actions (1 = 1080°)
    p = p_nominal + S·g(d)           tunable parameters, g(d) = d + nonlinearity·d²
    (M, m_S, m_L, Qu) = assemble(p, non-tunables)  →  S-parameters (:func:`cftool.sim.s_parameters`)

The tunable parameter vector ``p`` is ``[M_11 … M_NN, k_1 … k_C(, m_S, m_L)]``: resonator offsets,
the topology's couplings in spec order and, for filters with tunable ports, the two port couplings.
``S`` is sparse: a screw moves its own parameter, and by cross-talk a coupling screw also detunes the
two resonators it couples and a resonator screw slightly changes its adjacent couplings.

Non-tunables are drawn per instance (Qu per resonator, non-tunable port couplings, parasitic
couplings between resonators at most two apart that the topology does not couple, a common
frequency drift) and may jitter every step. The environment and ``cftool simulate --detuned`` draw
instances with :meth:`FilterModel.sample`, so the same seed gives the same filter everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cftool.sim.circuit import s_parameters
from cftool.sim.network import SParameters
from cftool.spec import FilterSpec


@dataclass(frozen=True)
class NonTunables:
    """Per-instance parameters no screw reaches; arrays have a leading batch axis."""

    qu: np.ndarray  # [B, N] unloaded Q per resonator
    port_scale: np.ndarray  # [B, 2] factors on the nominal source / load couplings (1 when tunable)
    parasitic: np.ndarray  # [B, P] values of the parasitic couplings, see FilterModel.parasitic_pairs
    drift_mhz: np.ndarray  # [B] common shift of every resonance, MHz

    def __getitem__(self, index) -> "NonTunables":
        return NonTunables(self.qu[index], self.port_scale[index], self.parasitic[index], self.drift_mhz[index])

    @staticmethod
    def concatenate(parts: list["NonTunables"]) -> "NonTunables":
        return NonTunables(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("qu", "port_scale", "parasitic", "drift_mhz"))
        )


class FilterModel:
    """The screw model and instance sampler of one spec (see the module docstring)."""

    def __init__(self, spec: FilterSpec):
        self.spec = spec
        n, pairs = spec.n_resonators, spec.coupling_pairs
        self.n_resonators = n
        self.n_couplings = len(pairs)
        self.n_screws = spec.n_screws
        nominal_k = np.asarray(spec.nominal.couplings, dtype=float)
        p_nominal = [np.asarray(spec.nominal.resonators, dtype=float), nominal_k]
        if spec.screws.tunable_ports:
            p_nominal.append(np.array([spec.nominal.source_coupling, spec.nominal.load_coupling]))
        self.p_nominal = np.concatenate(p_nominal)
        self.n_params = self.p_nominal.size

        # Sensitivity S [n_params, n_screws]; screws and parameters share the same order.
        sc = spec.screws
        S = np.zeros((self.n_params, self.n_screws))
        k_step = (
            sc.coupling_step * np.maximum(np.abs(nominal_k), 1e-3) * np.sign(np.where(nominal_k == 0, 1, nominal_k))
        )
        for i in range(n):
            S[i, i] = sc.resonator_step
            for c, (a, b) in enumerate(pairs):  # resonator screw → its adjacent couplings
                if i in (a, b):
                    S[n + c, i] = sc.crosstalk.resonator_to_coupling * k_step[c]
        for c, (a, b) in enumerate(pairs):
            S[n + c, n + c] = k_step[c]
            # Inserting a coupling screw lowers both resonances a little: M_ii moves with the coupling change.
            S[a, n + c] = S[b, n + c] = sc.crosstalk.coupling_to_resonator * abs(k_step[c])
        if sc.tunable_ports:
            base = n + self.n_couplings
            S[base, base] = sc.port_step * spec.nominal.source_coupling
            S[base + 1, base + 1] = sc.port_step * spec.nominal.load_coupling
        self.sensitivity = S

        # Largest initial offset per screw, in unit actions.
        det = spec.detuning
        detune = [
            np.full(n, det.resonator / sc.resonator_step),
            np.full(self.n_couplings, det.coupling / sc.coupling_step),
        ]
        if sc.tunable_ports:
            detune.append(np.full(2, det.port / sc.port_step))
        self.detune_range = np.concatenate(detune)

        coupled = {frozenset(map(int, p)) for p in pairs}
        self.parasitic_pairs = np.array(
            [(i, j) for i in range(n) for j in range(i + 1, min(i + 3, n)) if frozenset((i, j)) not in coupled],
            dtype=int,
        ).reshape(-1, 2)
        self.freq_hz = spec.freq_hz()
        # The index pairs as the compiled prepared() takes them.
        self._pairs_c = np.ascontiguousarray(self.coupling_pairs_array, dtype=np.int64)
        self._parasitic_c = np.ascontiguousarray(self.parasitic_pairs, dtype=np.int64)

    # --- sampling ---------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, batch: int = 1) -> tuple[np.ndarray, NonTunables]:
        """Draw ``batch`` i.i.d. detuned instances: (screw offsets d ``[B, m]``, non-tunables)."""
        offsets = rng.uniform(-1.0, 1.0, (batch, self.n_screws)) * self.detune_range
        return offsets, self.sample_non_tunables(rng, batch)

    def sample_non_tunables(self, rng: np.random.Generator, batch: int = 1) -> NonTunables:
        nt = self.spec.non_tunable
        qu = self.spec.nominal.qu * (1.0 + nt.qu_rel * rng.uniform(-1.0, 1.0, (batch, self.n_resonators)))
        port = 1.0 + nt.port_rel * rng.uniform(-1.0, 1.0, (batch, 2))
        if self.spec.screws.tunable_ports:
            port = np.ones((batch, 2))
        parasitic = nt.parasitic * rng.uniform(-1.0, 1.0, (batch, len(self.parasitic_pairs)))
        drift = nt.drift_mhz * rng.uniform(-1.0, 1.0, batch)
        return NonTunables(qu, port, parasitic, drift)

    def nominal_non_tunables(self, batch: int = 1) -> NonTunables:
        """The non-tunables of the design: nominal Qu, nominal ports, no parasitics, no drift."""
        return NonTunables(
            np.full((batch, self.n_resonators), self.spec.nominal.qu),
            np.ones((batch, 2)),
            np.zeros((batch, len(self.parasitic_pairs))),
            np.zeros(batch),
        )

    @property
    def n_jitter_normals(self) -> int:
        """How many standard normals one step's :meth:`jitter` consumes per instance."""
        return self.n_resonators + 2 + 1

    def jitter(self, nt: NonTunables, normals: np.ndarray) -> NonTunables:
        """One step's small random walk of the non-tunables (part of the transition's stochasticity).

        Args:
            nt: current non-tunables, batch B.
            normals: standard normals ``[B, n_jitter_normals]``, drawn by the caller so that each
                instance can use its own generator (batched and single environments agree).
        """
        noise = self.spec.noise
        n = self.n_resonators
        qu = nt.qu * (1.0 + noise.qu_jitter_rel * normals[:, :n])
        port = nt.port_scale
        if not self.spec.screws.tunable_ports:
            port = port * (1.0 + noise.port_jitter_rel * normals[:, n : n + 2])
        drift = nt.drift_mhz + noise.drift_jitter_mhz * normals[:, n + 2]
        return replace(nt, qu=qu, port_scale=port, drift_mhz=drift)

    # --- the model --------------------------------------------------------------------------
    def clip_offsets(self, offsets: np.ndarray) -> np.ndarray:
        """Apply the end stops: a screw cannot move past ±end_stop unit actions from θ*."""
        stop = self.spec.screws.end_stop
        return np.clip(offsets, -stop, stop)

    def parameters(self, offsets: np.ndarray) -> np.ndarray:
        """Tunable parameters ``[B, n_params]`` for screw offsets ``[B, m]`` (unit actions)."""
        offsets = np.atleast_2d(offsets)
        g = offsets + self.spec.screws.nonlinearity * offsets**2
        return self.p_nominal + g @ self.sensitivity.T

    def assemble(self, params: np.ndarray, nt: NonTunables):
        """Circuit matrices (M ``[B,N,N]``, m_S ``[B,N]``, m_L ``[B,N]``, Qu ``[B,N]``) of tunables + non-tunables."""
        spec, n = self.spec, self.n_resonators
        params = np.atleast_2d(params)
        batch = params.shape[0]
        M = np.zeros((batch, n, n))
        idx = np.arange(n)
        drift_shift = -2.0 * nt.drift_mhz * 1e6 / spec.bw_hz  # resonance up by Δf ⇒ M_ii down by 2Δf/BW
        M[:, idx, idx] = params[:, :n] + drift_shift[:, None]
        pairs = self.coupling_pairs_array
        M[:, pairs[:, 0], pairs[:, 1]] = params[:, n : n + self.n_couplings]
        pp = self.parasitic_pairs
        if len(pp):
            M[:, pp[:, 0], pp[:, 1]] = nt.parasitic
        M = np.triu(M, 1).transpose(0, 2, 1) + np.triu(M)
        if spec.screws.tunable_ports:
            src, load = params[:, -2], params[:, -1]
        else:
            src = spec.nominal.source_coupling * nt.port_scale[:, 0]
            load = spec.nominal.load_coupling * nt.port_scale[:, 1]
        m_s, m_l = np.zeros((batch, n)), np.zeros((batch, n))
        m_s[:, spec.source_index] = src
        m_l[:, spec.load_index] = load
        return M, m_s, m_l, nt.qu

    def prepared(self, params: np.ndarray, nt: NonTunables) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B ``[B,N,N]`` complex, m_S, m_L ``[B,N]``) of :func:`cftool.sim.circuit.prepare` on
        :meth:`assemble` — the same bits, compiled (the environment's step: 0.07 ms against 0.59 ms
        for the numpy pair on 256 8p4z instances)."""
        from cftool.sim.assembly import prepared_batch

        params = np.ascontiguousarray(np.atleast_2d(params), dtype=float)
        batch, n, spec = params.shape[0], self.n_resonators, self.spec
        B = np.empty((batch, n, n), dtype=complex)
        m_s, m_l = np.empty((batch, n)), np.empty((batch, n))
        prepared_batch(
            params,
            np.ascontiguousarray(nt.drift_mhz, dtype=float),
            np.ascontiguousarray(nt.parasitic, dtype=float),
            np.ascontiguousarray(nt.port_scale, dtype=float),
            np.ascontiguousarray(nt.qu, dtype=float),
            self._pairs_c,
            self._parasitic_c,
            bool(spec.screws.tunable_ports),
            int(spec.source_index),
            int(spec.load_index),
            float(spec.nominal.source_coupling),
            float(spec.nominal.load_coupling),
            float(spec.f0_hz),
            float(spec.bw_hz),
            B,
            m_s,
            m_l,
        )
        return B, m_s, m_l

    @property
    def coupling_pairs_array(self) -> np.ndarray:
        pairs = self.spec.coupling_pairs
        return np.sort(pairs, axis=1)  # upper triangle

    def response(self, offsets: np.ndarray, nt: NonTunables) -> SParameters:
        """Noise-free S-parameters ``[B, freq]`` of instances at screw offsets ``[B, m]``."""
        M, m_s, m_l, qu = self.assemble(self.parameters(offsets), nt)
        return s_parameters(M, m_s, m_l, qu, self.spec.f0_hz, self.spec.bw_hz, self.freq_hz)

    def nominal_response(self) -> SParameters:
        """The tuned filter at nominal non-tunables."""
        return self.response(np.zeros((1, self.n_screws)), self.nominal_non_tunables())
