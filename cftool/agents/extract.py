"""A classical model-based tuner: coupling-matrix extraction (after Harscher, Vahldieck, Amari 2001).

Every step, for every sub-environment, the policy does what an engineer with a circuit model does:

1. **Extract.** Fit the coupling-matrix model of the known topology to the measured S-parameters
   (the observation, nothing else) by nonlinear least squares on the complex residual of all four
   S-parameters over the grid. The fitted vector ``x`` (:class:`ExtractionModel`) holds the
   resonator entries M_ii, the topology's couplings (spec order), the source and load couplings and
   the loss ``g = f0/(BW·Qu)`` (one common value by default, or one per resonator). Each step is
   warm-started from the previous estimate moved by the screw model's prediction of the last turn,
   and a few Levenberg–Marquardt iterations suffice: by default all sub-environments are fitted
   together (:meth:`ExtractionModel.fit_batch`, forward-difference Jacobians in one simulator call),
   or one at a time by :func:`scipy.optimize.least_squares` (``batched_fit=False``, the same
   objective, about 3× slower end to end). The first step of an episode (and any step after a fit
   that lost track) is a multi-start cold fit (:meth:`ExtractionPolicy.cold_fit`): from the nominal
   alone, LM lands in a local minimum for about one filter in six.

   What the response reveals and the model holds: M_ii (the common frequency drift is absorbed into
   them: a resonance up by Δf is M_ii down by 2Δf/BW, exactly as :meth:`FilterModel.assemble`
   applies it), the couplings, the port couplings (tunable or not) and Qu. **Parasitic couplings are
   outside the model**: the fit cannot represent them. Measured on 6p2z: they leave the fit residual
   at the noise level (they are mostly absorbed by an equivalent matrix of the topology) but move
   the fitted parameters by about 1.5e-2 from the true ones; the closed loop tunes the *fitted*
   matrix, i.e. the response, so this matters little, and the mask target below also adds the
   residual the model cannot explain.

2. **Choose a target.** Either the nominal tuned parameters (``target="nominal"``), or
   (``target="masks"``, the default, see the measurements in the module's tests and
   ``benchmarks/extract.py``) tunable parameters that meet every mask with a safety margin *given the
   estimated non-tunables* (Qu and, where they are not tunable, the port couplings): least squares on
   the dB hinge violations of the fitted model plus the current fit residual (measured − model: the
   part the model cannot explain, mostly parasitics), warm-started from the previous target.

3. **Turn the screws.** Map the parameter error to screw turns through the spec's screw model
   (:meth:`FilterModel.parameters`: sensitivity with cross-talk, nonlinearity): invert it at the
   current estimate to get the estimated screw offsets d̂, then take Gauss–Newton steps on
   ``parameters(d) = target`` with the Jacobian ∂p/∂d evaluated numerically at the estimate, each
   solved by least squares; the turn is clipped to the action range [−1, 1] (and to the end stops).

The policy never reads ``info`` (no ``observe_true_state``, ``uses_true_state = False``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares

from cftool.envs.observation import observation_to_s
from cftool.sim.circuit import s_parameters
from cftool.sim.filter import FilterModel
from cftool.spec import FilterSpec


class ExtractionModel:
    """The circuit model the tuner fits: a parameter vector ``x`` → S-parameters on the spec's grid.

    ``x`` (length :attr:`n_fit`) is ``[M_11 … M_NN, k_1 … k_C, m_S, m_L, g…]`` in normalised units:
    resonator entries (drift included), the topology's couplings in spec order, the source and load
    couplings (absolute, the non-zero entries of m_S and m_L), and the loss ``g = f0/(BW·Qu)`` — one
    value for all resonators (``per_resonator_qu=False``) or one per resonator. There are no parasitic
    couplings in this model.

    The tunable part (what the screws move, in :class:`FilterModel`'s parameter order
    ``[M_ii, k, (m_S, m_L)]``) is ``x[tunable_index]``.
    """

    def __init__(self, spec: FilterSpec, per_resonator_qu: bool = False):
        self.spec = spec
        self.model = FilterModel(spec)
        n, c = self.model.n_resonators, self.model.n_couplings
        self.n, self.c = n, c
        self.per_resonator_qu = per_resonator_qu
        self.n_loss = n if per_resonator_qu else 1
        self.n_fit = n + c + 2 + self.n_loss
        self.port_slice = slice(n + c, n + c + 2)
        self.loss_slice = slice(n + c + 2, self.n_fit)
        self.tunable_index = np.arange(n + c + (2 if spec.screws.tunable_ports else 0))
        self.pairs = self.model.coupling_pairs_array
        self.freq_hz = spec.freq_hz()
        self.n_freq = self.freq_hz.size
        self.loss_scale = spec.f0_hz / spec.bw_hz  # g = loss_scale / Qu
        nominal_loss = np.full(self.n_loss, self.loss_scale / spec.nominal.qu)
        self.x_nominal = np.concatenate(
            [
                spec.nominal.resonators,
                spec.nominal.couplings,
                [spec.nominal.source_coupling, spec.nominal.load_coupling],
                nominal_loss,
            ]
        ).astype(float)

    # --- x ↔ circuit --------------------------------------------------------------------------
    def qu(self, x: np.ndarray) -> np.ndarray:
        """Unloaded Q ``[B, N]`` of fit vectors ``x`` ``[B, n_fit]``."""
        g = np.atleast_2d(x)[:, self.loss_slice]
        return np.broadcast_to(self.loss_scale / g, (g.shape[0], self.n)).copy()

    def response(self, x: np.ndarray) -> np.ndarray:
        """Noise-free S-parameters ``[B, 4, F]`` (S11, S12, S21, S22) of fit vectors ``x`` ``[B, n_fit]``."""
        x = np.atleast_2d(x)
        batch, n = x.shape[0], self.n
        M = np.zeros((batch, n, n))
        idx = np.arange(n)
        M[:, idx, idx] = x[:, :n]
        M[:, self.pairs[:, 0], self.pairs[:, 1]] = x[:, n : n + self.c]
        M[:, self.pairs[:, 1], self.pairs[:, 0]] = x[:, n : n + self.c]
        m_s, m_l = np.zeros((batch, n)), np.zeros((batch, n))
        m_s[:, self.spec.source_index] = x[:, self.port_slice.start]
        m_l[:, self.spec.load_index] = x[:, self.port_slice.start + 1]
        s = s_parameters(M, m_s, m_l, self.qu(x), self.spec.f0_hz, self.spec.bw_hz, self.freq_hz)
        return np.stack([s.s11, s.s12, s.s21, s.s22], axis=1)

    # --- the fit --------------------------------------------------------------------------------
    def residual(self, x: np.ndarray, measured: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Real residuals ``[B, 8·F]`` (Re, Im of model − measured, weighted) for ``x`` ``[B, n_fit]``."""
        d = (self.response(x) - measured) * weight
        return np.concatenate([d.real, d.imag], axis=1).reshape(d.shape[0], -1)

    def fit(self, x0: np.ndarray, measured: np.ndarray, max_nfev: int = 30) -> tuple[np.ndarray, float]:
        """Least-squares extraction for one instance.

        Args:
            x0: start ``[n_fit]``.
            measured: complex S-parameters ``[4, F]``; points the environment clipped to ±1 are
                left out (their true value is unknown).
            max_nfev: Levenberg–Marquardt function-evaluation budget.

        Returns:
            The fitted ``x`` ``[n_fit]`` and the RMS residual per real component (compare with the
            measurement noise σ).
        """
        clipped = (np.abs(measured.real) >= 1.0) | (np.abs(measured.imag) >= 1.0)
        weight = (~clipped).astype(float)
        meas = measured[None]
        h = 1e-7
        eye = h * np.eye(self.n_fit)

        def fun(x):
            return self.residual(x[None], meas, weight)[0]

        def jac(x):
            # Forward differences, all n_fit probes in one batched simulator call.
            r = self.residual(np.vstack([x, x + eye]), meas, weight)
            return ((r[1:] - r[0]) / h).T

        res = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", max_nfev=max_nfev, ftol=1e-6, xtol=1e-8)
        return res.x, float(np.sqrt(np.sum(res.fun**2) / max(1, weight.sum() * 2)))

    def fit_batch(self, x0: np.ndarray, measured: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Levenberg–Marquardt for many instances at once (the warm-started fits).

        The same problem as :meth:`fit`, vectorised over the batch: each iteration builds every
        instance's forward-difference Jacobian in one simulator call of ``B·(n_fit+1)`` circuits and
        solves the Marquardt-scaled normal equations batched, with one damping factor per instance
        (an instance's step is kept only where it lowers that instance's cost).

        Args:
            x0: starts ``[B, n_fit]`` (close to the solution: a warm start).
            measured: complex S-parameters ``[B, 4, F]``; clipped points are left out as in :meth:`fit`.
            iterations: LM iterations (each one Jacobian and one trial step).

        Returns:
            Fitted ``x`` ``[B, n_fit]`` and the RMS residual per real component ``[B]``.
        """
        clipped = (np.abs(measured.real) >= 1.0) | (np.abs(measured.imag) >= 1.0)
        weight = (~clipped).astype(float)
        batch, p = x0.shape
        h = 1e-7
        x = np.array(x0, dtype=float, copy=True)
        r = self.residual(x, measured, weight)
        cost = np.sum(r**2, axis=1)
        damping = np.full(batch, 1e-3)
        eye = np.eye(p)
        w_rep = np.repeat(weight, p, axis=0)
        m_rep = np.repeat(measured, p, axis=0)
        for _ in range(iterations):
            probes = (x[:, None, :] + h * eye).reshape(-1, p)
            J = (self.residual(probes, m_rep, w_rep).reshape(batch, p, -1) - r[:, None, :]) / h  # [B, P, R]
            A = J @ J.transpose(0, 2, 1)  # JᵀJ [B, P, P]
            g = J @ r[:, :, None]  # Jᵀr [B, P, 1]
            diag = np.maximum(np.diagonal(A, axis1=1, axis2=2), 1e-12)
            step = -np.linalg.solve(A + damping[:, None, None] * diag[:, :, None] * eye, g)[..., 0]
            x_try = x + step
            r_try = self.residual(x_try, measured, weight)
            cost_try = np.sum(r_try**2, axis=1)
            better = cost_try < cost
            x[better], r[better], cost[better] = x_try[better], r_try[better], cost_try[better]
            damping = np.where(better, np.maximum(damping / 5.0, 1e-7), damping * 10.0)
        return x, np.sqrt(cost / np.maximum(1.0, 2.0 * weight.sum(axis=(1, 2))))


class MaskTarget:
    """Tunable parameters that meet every mask for given non-tunables (the ``target="masks"`` choice).

    Solves ``min_p ‖hinge(p)‖²`` where ``hinge`` are the dB distances of the mask points to their
    levels tightened by a margin (``margin_le_db`` below ≤ levels, ``margin_ge_db`` above ≥ levels),
    for the response ``model(p, non-tunables) + correction``: the correction is the extraction's
    residual (measured − fitted model), which carries what the model cannot represent (parasitic
    couplings) into the target.
    """

    def __init__(self, fit_model: ExtractionModel, margin_le_db: float = 1.0, margin_ge_db: float = 0.1):
        self.fm = fit_model
        self.point_masks = fit_model.spec.mask_point_masks()
        self.masks = fit_model.spec.masks
        self.margin_le_db, self.margin_ge_db = margin_le_db, margin_ge_db
        self._param_rows = {"S11": 0, "S12": 1, "S21": 2, "S22": 3}

    def hinge(self, p: np.ndarray, x_fit: np.ndarray, correction: np.ndarray, extra_margin=0.0) -> np.ndarray:
        """Hinge residuals ``[B, n_mask_points]`` (dB) of tunables ``p`` ``[B, n_tunable]``.

        ``x_fit`` ``[B or 1, n_fit]`` supplies the non-tunables, ``correction`` ``[B or 1, 4, F]`` is
        added to the model response, ``extra_margin`` (dB, scalar or ``[B]``) tightens the margins.
        """
        p = np.atleast_2d(p)
        x = np.array(np.broadcast_to(np.atleast_2d(x_fit), (p.shape[0], self.fm.n_fit)))
        x[:, self.fm.tunable_index] = p
        # A fitted loss ≤ 0 (noise on a near-lossless fit) would make the target a gain circuit.
        x[:, self.fm.loss_slice] = np.maximum(x[:, self.fm.loss_slice], 1e-6)
        s = self.fm.response(x) + correction
        extra = np.broadcast_to(np.asarray(extra_margin, dtype=float), (p.shape[0],))[:, None]
        out = []
        for mask, points in zip(self.masks, self.point_masks):
            values = 20.0 * np.log10(np.maximum(np.abs(s[:, self._param_rows[mask.parameter], points]), 1e-15))
            if mask.bound == "<=":
                out.append(np.maximum(values - (mask.level_db - self.margin_le_db - extra), 0.0))
            else:
                out.append(np.maximum((mask.level_db + self.margin_ge_db + 0.1 * extra) - values, 0.0))
        return np.concatenate(out, axis=1)

    def solve(
        self, p0: np.ndarray, x_fit: np.ndarray, correction: np.ndarray, extra_margin: float = 0.0, max_nfev: int = 30
    ) -> np.ndarray:
        """Target tunables ``[n_tunable]`` for one instance (``x_fit`` ``[n_fit]``, ``correction``
        ``[4, F]``), by scipy's trust-region least squares from ``p0``; ``p0`` itself if it already
        meets the margins."""
        h = 1e-7
        eye = h * np.eye(p0.size)

        def fun(p):
            return self.hinge(p[None], x_fit[None], correction[None], extra_margin)[0]

        def jac(p):
            r = self.hinge(np.vstack([p, p + eye]), x_fit[None], correction[None], extra_margin)
            return ((r[1:] - r[0]) / h).T

        if not np.any(fun(p0) > 0.0):
            return p0
        return least_squares(fun, p0, jac=jac, method="trf", x_scale="jac", max_nfev=max_nfev).x


@dataclass
class _Slot:
    """Per-sub-environment memory between steps."""

    x: np.ndarray  # fit estimate (after the last action: its prediction), [n_fit]
    d: np.ndarray  # estimated screw offsets d̂ of that estimate, [m]
    target: np.ndarray  # target tunables, [n_tunable]
    extra_margin: float = 0.0
    steps: int = 0
    rms: float = 0.0  # RMS residual of the last fit


class ExtractionPolicy:
    """Coupling-matrix extraction tuner (see the module docstring); the :class:`~cftool.agents.base.Policy` protocol.

    Args:
        spec: the filter spec (topology, nominal, screw model, masks — all read from it).
        seed: seeds the prior draws of the multi-start cold fits.
        target: ``"masks"`` (tunables meeting the masks for the estimated non-tunables) or
            ``"nominal"`` (the nominal tuned parameters).
        per_resonator_qu: fit one Qu per resonator instead of a common Qu.
        max_nfev: scipy's function-evaluation budget per warm fit when ``batched_fit`` is off.
        gauss_newton_steps: Gauss–Newton iterations on the screw model per action.
        max_extra_margin_db: a filter whose screws reached the target but is not tuned asks the mask
            target for 0.5 dB more margin each time, up to this much.
        arrived: the largest screw turn (unit actions) at which the screws count as at the target;
            above the turns the fit's noise alone asks for (≈ 1e-3), below the screws' tolerances (≈ 0.1).
        batched_fit: warm-started fits by :meth:`ExtractionModel.fit_batch` (all sub-environments
            at once) instead of scipy's ``least_squares`` per instance (the reference; slower).
        warm_iterations: LM iterations of a batched warm fit.
        n_starts, n_refine, cold_iterations: prior draws scored by a cold fit, how many of the
            best are refined, and their LM iterations (:meth:`cold_fit`).
        lost_rms: a fit whose RMS residual (per real component) exceeds this (or 4× the spec's
            measurement noise, if larger) has lost track; the next step fits cold again. Good fits
            measured at 1e-3 to 3.4e-3 on 6p2z and 8p4z (noise, Qu spread, parasitics), local minima
            at 9e-3 and above.
    """

    uses_true_state = False

    def __init__(
        self,
        spec: FilterSpec,
        seed: int = 0,
        target: Literal["masks", "nominal"] = "masks",
        per_resonator_qu: bool = False,
        max_nfev: int = 30,
        gauss_newton_steps: int = 3,
        max_extra_margin_db: float = 1.5,
        batched_fit: bool = True,
        warm_iterations: int = 4,
        n_starts: int = 256,
        n_refine: int = 8,
        cold_iterations: int = 15,
        lost_rms: float = 0.006,
        arrived: float = 0.01,
    ):
        if target not in ("masks", "nominal"):
            raise ValueError(f"target must be 'masks' or 'nominal', not {target!r}")
        self.spec = spec
        self.seed = seed
        self.target_kind = target
        self.fit_model = ExtractionModel(spec, per_resonator_qu=per_resonator_qu)
        self.screws = self.fit_model.model
        self.mask_target = MaskTarget(self.fit_model)
        self.max_nfev = max_nfev
        self.batched_fit, self.warm_iterations = batched_fit, warm_iterations
        # A spec with more measurement noise than the reference filters has a higher residual floor.
        self.n_starts, self.n_refine, self.lost_rms = n_starts, n_refine, max(lost_rms, 4.0 * spec.noise.measurement)
        self.cold_iterations, self.arrived = cold_iterations, arrived
        self.rng = np.random.default_rng(seed)
        self.gauss_newton_steps = gauss_newton_steps
        self.max_extra_margin_db = max_extra_margin_db
        self.n_screws = spec.n_screws
        self.p_nominal = self.fit_model.x_nominal[self.fit_model.tunable_index]
        self.slots: list[_Slot] = []
        self.last_rms: np.ndarray | None = None  # [K] RMS fit residual of the last step (diagnostics)

    def _new_slot(self) -> _Slot:
        return _Slot(self.fit_model.x_nominal.copy(), np.zeros(self.n_screws), self.p_nominal.copy())

    # --- the screw model ----------------------------------------------------------------------
    def screw_jacobian(self, d: np.ndarray) -> np.ndarray:
        """∂p/∂d ``[B, n_params, m]`` of the screw model at offsets ``d`` ``[B, m]`` (central differences)."""
        d = np.atleast_2d(d)
        batch, m = d.shape
        h = 1e-4  # p is quadratic in d, so central differences are exact up to rounding
        probes = np.concatenate([d[:, None, :] + h * np.eye(m), d[:, None, :] - h * np.eye(m)], axis=1)
        p = self.screws.parameters(probes.reshape(-1, m)).reshape(batch, 2 * m, -1)
        return ((p[:, :m] - p[:, m:]) / (2 * h)).transpose(0, 2, 1)

    def solve_screws(self, p_goal: np.ndarray, d0: np.ndarray, steps: int | None = None) -> np.ndarray:
        """Offsets ``[B, m]`` whose screw-model parameters match ``p_goal`` ``[B, n_params]`` in the
        least-squares sense: Gauss–Newton from ``d0`` with the numerical Jacobian, each step by lstsq."""
        d = np.array(d0, dtype=float, copy=True)
        for _ in range(self.gauss_newton_steps if steps is None else steps):
            J = self.screw_jacobian(d)
            r = p_goal - self.screws.parameters(d)
            d += np.stack([np.linalg.lstsq(J[b], r[b], rcond=None)[0] for b in range(d.shape[0])])
        return d

    def screw_turns(self, p_est: np.ndarray, p_target: np.ndarray, d_est: np.ndarray) -> np.ndarray:
        """Screw turns ``[B, m]`` in [−1, 1] that move estimated tunables ``p_est`` toward ``p_target``.

        ``d_est`` ``[B, m]`` are the estimated offsets (``parameters(d_est) ≈ p_est``); the turn is the
        Gauss–Newton solution of ``parameters(d_est + a) − parameters(d_est) = p_target − p_est``,
        clipped per screw to the action range and to the end stops.
        """
        goal = self.screws.parameters(d_est) + (p_target - p_est)
        d_new = self.solve_screws(goal, d_est)
        stop = self.spec.screws.end_stop
        return np.clip(np.clip(d_new, -stop, stop) - d_est, -1.0, 1.0)

    def cold_fit(self, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Extraction without a warm start (multi-start), for ``C`` instances ``measured`` ``[C, 4, F]``.

        A single LM fit from the nominal lands in a local minimum for about one 6p2z instance in six
        (measured: 5/30). So every instance scores the nominal and ``n_starts`` draws from the spec's
        detuning prior by their residual (one batched simulator call for all), runs batched LM
        (:meth:`ExtractionModel.fit_batch`) from its best ``n_refine`` and keeps the best result.
        With 256 draws and 8 refined, 40/40 6p2z and 37/40 8p4z instances (noisy, parasitics) reach the
        global fit; a miss shows as a residual above ``lost_rms`` and is fitted cold again next step.

        Returns the fits ``[C, n_fit]`` and their RMS residuals ``[C]``.
        """
        fm = self.fit_model
        c, r, top = measured.shape[0], self.n_starts + 1, self.n_refine
        offsets = self.rng.uniform(-1.0, 1.0, (c * self.n_starts, self.n_screws)) * self.screws.detune_range
        starts = np.repeat(fm.x_nominal[None], c * r, axis=0).reshape(c, r, -1)
        starts[:, 1:, fm.tunable_index] = self.screws.parameters(offsets).reshape(c, self.n_starts, -1)
        weight = np.ones((c * r, *measured.shape[1:]))
        cost = np.sum(
            fm.residual(starts.reshape(c * r, -1), np.repeat(measured, r, axis=0), weight) ** 2, axis=1
        ).reshape(c, r)
        best = np.take_along_axis(starts, np.argsort(cost, axis=1)[:, :top, None], axis=1).reshape(c * top, -1)
        # Two stages: a few iterations from all refined starts, the rest from the best two only
        # (most of the cost of a cold fit is this refinement).
        first = min(5, self.cold_iterations)
        refined, rms = fm.fit_batch(best, np.repeat(measured, top, axis=0), iterations=first)
        keep = min(2, top)
        order = np.argsort(rms.reshape(c, top), axis=1)[:, :keep]
        refined = np.take_along_axis(refined.reshape(c, top, -1), order[:, :, None], axis=1).reshape(c * keep, -1)
        refined, rms = fm.fit_batch(refined, np.repeat(measured, keep, axis=0), iterations=self.cold_iterations - first)
        pick = np.argmin(rms.reshape(c, keep), axis=1)
        return refined.reshape(c, keep, -1)[np.arange(c), pick], rms.reshape(c, keep)[np.arange(c), pick]

    # --- the policy -----------------------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Screw turns ``[K, m]`` float32 in [−1, 1] for observations ``[K, obs_dim]``; ``state`` passes through.

        ``episode_start`` ``[K]`` bool resets the estimates of those sub-environments to the nominal.
        """
        fm = self.fit_model
        measured = observation_to_s(observation, fm.n_freq)
        k = measured.shape[0]
        if len(self.slots) != k:
            self.slots = [self._new_slot() for _ in range(k)]
            episode_start = np.ones(k, dtype=bool)
        starting = np.zeros(k, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        for i in np.flatnonzero(starting):
            self.slots[i] = self._new_slot()

        x_fit = np.stack([s.x for s in self.slots])
        rms = np.empty(k)
        # Cold fits: an episode's first step, or a sub-env whose last fit lost track (residual far
        # above the noise). Warm fits: a few batched LM iterations (or scipy per instance).
        cold = np.array([s.steps == 0 or s.rms > self.lost_rms for s in self.slots])
        if cold.any():
            x_fit[cold], rms[cold] = self.cold_fit(measured[cold])
        warm = np.flatnonzero(~cold)
        if warm.size and self.batched_fit:
            x_fit[warm], rms[warm] = fm.fit_batch(x_fit[warm], measured[warm], iterations=self.warm_iterations)
        for i in warm if not self.batched_fit else ():
            x_fit[i], rms[i] = fm.fit(x_fit[i], measured[i], max_nfev=self.max_nfev)
        self.last_rms = rms
        p_est = x_fit[:, fm.tunable_index]
        # Estimated offsets: invert the screw model at the fitted tunables (warm start: last estimate).
        d_est = self.solve_screws(p_est, np.stack([s.d for s in self.slots]))

        targets = np.stack([s.target for s in self.slots])
        if self.target_kind == "masks":
            # Re-solve only where the previous target misses the margins under the current estimate
            # (one batched check), and only from a trusted fit: a lost one would move it at random.
            correction = measured - fm.response(x_fit)
            extra = np.array([s.extra_margin for s in self.slots])
            missed = self.mask_target.hinge(targets, x_fit, correction, extra).max(axis=1) > 0.0
            for i in np.flatnonzero(missed & (rms <= self.lost_rms)):
                targets[i] = self.mask_target.solve(targets[i], x_fit[i], correction[i], extra[i])

        actions = self.screw_turns(p_est, targets, d_est)
        for i, slot in enumerate(self.slots):
            # Screws already at the target yet the episode goes on: the filter is not tuned, so the
            # target needs more margin than the model thought (noise, parasitics, estimate error).
            if self.target_kind == "masks" and slot.steps > 0 and np.max(np.abs(actions[i])) < self.arrived:
                slot.extra_margin = min(slot.extra_margin + 0.5, self.max_extra_margin_db)
            slot.target = targets[i]
            slot.rms = rms[i]
            slot.steps += 1
            slot.d = d_est[i] + actions[i]
            # Warm start of the next fit: the screw model's prediction of the parameters after this turn.
            x_next = x_fit[i].copy()
            x_next[fm.tunable_index] += (
                self.screws.parameters(slot.d[None])[0] - self.screws.parameters(d_est[i : i + 1])[0]
            )
            slot.x = x_next
        return actions.astype(np.float32), state
