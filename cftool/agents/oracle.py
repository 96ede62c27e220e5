"""The optimising oracle: knows the hidden true state and solves for a screw setting that tunes.

It exists to prove the spec is reachable under the non-tunables (``benchmarks/env_calibration.py``
asks ≥ 99.5 % of instances), never as an agent: a real tuner does not see Qu, parasitics or drift.

For each instance it solves ``min_d ‖hinge(d)‖²`` by least squares (scipy), where ``hinge`` are the
noise-free response's dB distances to the masks tightened by a safety margin (measurement noise and
jitter must not undo the tuning), with finite-difference Jacobians computed in one batched simulator
call; a few restarts around θ* if it stalls. It then turns the screws toward the solution at most one
unit action per step, and re-solves with a larger margin if it arrives and the filter is still not tuned.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from cftool.sim.circuit import s_parameters
from cftool.sim.filter import FilterModel, NonTunables
from cftool.spec import FilterSpec


class OracleSolver:
    """Finds screw offsets meeting every mask (with margins) for known non-tunables."""

    def __init__(
        self, spec: FilterSpec, margin_le_db: float = 1.0, margin_ge_db: float = 0.1, restarts: int = 4, seed: int = 0
    ):
        self.spec = spec
        self.model = FilterModel(spec)
        self.point_masks = spec.mask_point_masks()
        self.restarts = restarts
        self.rng = np.random.default_rng(seed)
        self.margin_le_db, self.margin_ge_db = margin_le_db, margin_ge_db

    def _residuals(self, offsets: np.ndarray, nt: NonTunables, extra_margin: float) -> np.ndarray:
        """Hinge residuals ``[B, n_mask_points]`` in dB for offsets ``[B, m]`` (one instance's nt)."""
        batch = offsets.shape[0]
        nt_b = NonTunables(
            *(np.repeat(getattr(nt, f), batch, axis=0) for f in ("qu", "port_scale", "parasitic", "drift_mhz"))
        )
        M, m_s, m_l, qu = self.model.assemble(self.model.parameters(offsets), nt_b)
        s = s_parameters(M, m_s, m_l, qu, self.spec.f0_hz, self.spec.bw_hz, self.model.freq_hz)
        out = []
        for mask, points in zip(self.spec.masks, self.point_masks):
            values = s.db(mask.parameter)[:, points]
            if mask.bound == "<=":
                out.append(np.maximum(values - (mask.level_db - self.margin_le_db - extra_margin), 0.0))
            else:
                out.append(np.maximum((mask.level_db + self.margin_ge_db + 0.1 * extra_margin) - values, 0.0))
        return np.concatenate(out, axis=1)

    def solve(
        self, nt: NonTunables, start: np.ndarray | None = None, extra_margin: float = 0.0
    ) -> tuple[np.ndarray, float]:
        """Offsets ``[m]`` for one instance (``nt`` with batch 1) and the remaining squared violation."""
        m = self.model.n_screws
        stop = self.spec.screws.end_stop
        h = 1e-6

        def fun(d):
            return self._residuals(d[None], nt, extra_margin)[0]

        def jac(d):
            probes = d[None] + np.vstack([np.zeros(m), h * np.eye(m)])
            r = self._residuals(probes, nt, extra_margin)
            return ((r[1:] - r[0]) / h).T

        starts = [np.zeros(m) if start is None else np.asarray(start, dtype=float)]
        best, best_cost = starts[0], np.inf
        for attempt in range(self.restarts + 1):
            x0 = (
                starts[0]
                if attempt == 0
                else 0.3 * self.rng.uniform(-1, 1, m) * np.minimum(self.model.detune_range, 1.0)
            )
            res = least_squares(
                fun,
                np.clip(x0, -stop + 1e-9, stop - 1e-9),
                jac=jac,
                bounds=(-stop, stop),
                xtol=1e-10,
                ftol=1e-10,
                max_nfev=60,
            )
            cost = float(np.sum(res.fun**2))
            if cost < best_cost:
                best, best_cost = res.x, cost
            if best_cost == 0.0:
                break
        return best, best_cost


class OraclePolicy:
    """Batched oracle policy (``uses_true_state``): moves every screw toward an :class:`OracleSolver` solution."""

    uses_true_state = True

    def __init__(self, spec: FilterSpec, seed: int = 0, max_resolves: int = 3, **solver_kwargs):
        self.solver = OracleSolver(spec, seed=seed, **solver_kwargs)
        self.max_resolves = max_resolves
        self.resolves: np.ndarray | None = None
        self.info: dict | None = None
        self.targets: np.ndarray | None = None
        self.extra_margin: np.ndarray | None = None

    def observe_true_state(self, info: dict[str, np.ndarray]) -> None:
        self.info = info

    def _nt(self, i: int) -> NonTunables:
        inf = self.info
        return NonTunables(
            inf["qu"][i : i + 1],
            inf["port_scale"][i : i + 1],
            inf["parasitic"][i : i + 1],
            np.atleast_1d(inf["drift_mhz"][i]),
        )

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        offsets = np.asarray(self.info["offsets"], dtype=float)
        k = offsets.shape[0]
        if self.targets is None or self.targets.shape[0] != k:
            self.targets = np.zeros_like(offsets)
            self.extra_margin = np.zeros(k)
            self.resolves = np.zeros(k, dtype=int)
            episode_start = np.ones(k, dtype=bool)
        starting = np.ones(k, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        arrived = np.all(np.abs(self.targets - offsets) < 1e-5, axis=1)  # float32 actions
        self.resolves[starting] = 0
        self.extra_margin[starting] = 0.0
        for i in np.flatnonzero(starting | (arrived & (self.resolves < self.max_resolves))):
            # Arrived but not tuned (else the episode would have ended): ask for more margin.
            if not starting[i]:
                self.resolves[i] += 1
                self.extra_margin[i] += 0.5
            start = None if starting[i] else self.targets[i]
            self.targets[i], _ = self.solver.solve(self._nt(i), start=start, extra_margin=self.extra_margin[i])
        return np.clip(self.targets - offsets, -1.0, 1.0).astype(np.float32), state
