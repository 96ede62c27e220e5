"""Repeatable nominal design of a spec's filter: coupling values synthesised and optimised against the masks.

The nominal (tuned) coupling values stored in a spec file come from here (``python -m cftool.design``).
The filter is designed the way production filters are, with room to tune into (DESIGN.md, "The two
reference filters"), at nominal Qu:

* passband return loss held at a target about 6 dB better than the S11 mask (26 dB for a −20 dB
  mask); at the optimum it comes out equiripple at that level;
* insertion loss (passband S21) at least 0.2 dB better than its mask, and (by default) still meeting
  the mask at the lowest Qu the spec's non-tunables draw, ``Qu·(1 − qu_rel)``;
* subject to those, the worst stopband rejection margin is maximised (it must end ≥ 1 dB).

Method, in two steps:

1. **Synthesis** (lossless): a generalised Chebyshev filtering function of order N with the
   topology's number of finite transmission zeros (placed in symmetric pairs just outside the
   stopband edges) and the target return loss. Its reflection zeros follow in closed form
   (Σₙ arccos xₙ(λ) = (k + ½)π); the coupling values in the spec's topology are then found by
   Levenberg–Marquardt on Amari's conditions: S11 = 0 at the reflection zeros, S21 = 0 at the
   transmission zeros, |S11(±1)| = the ripple level. Several Chebyshev-prototype starts (with cross
   couplings of a few sizes and signs); this converges to machine precision.
2. **Polish** at nominal Qu (loss flattens the return-loss ripple near the band edges): the
   epigraph problem "max t such that every mask point of a grid ``oversample``× finer than the
   spec's meets its tightened level, rejection points by t" is solved by bisection on t, each step a
   least-squares fit of the hinge residuals max(0, tightened level − margin), warm-started. The
   transmission zeros move to where they balance the stopband lobes.

The same two steps with the cross couplings forced to 0 give the all-pole filter of the same order
(the Chebyshev prototype, lossy-polished), which cannot meet the rejection masks: the reason the
cross-coupling screws exist. :func:`single_screw_tolerances` measures how far each screw alone may
turn before the nominal filter fails its spec.

Units: frequencies in MHz (Hz where named ``_hz``), levels in dB, λ the normalised low-pass frequency
of :func:`cftool.sim.circuit.lowpass_frequency`, couplings normalised as in the spec
(``M_ij = BW_ij/BW``, ``m = √R``), screw offsets in unit actions (1 = 1080°).

Command line::

    python -m cftool.design --filter 6p2z [--write]

prints the design, the all-pole comparison and the single-screw tolerances; ``--write`` rewrites the
``nominal:`` block and the design comment block of the spec file in place (the rest stays as it is).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tempfile
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.optimize

from cftool.sim.circuit import lowpass_frequency, s_parameters
from cftool.sim.filter import FilterModel
from cftool.sim.masks import MaskEvaluator
from cftool.spec import DEGREES_PER_UNIT_ACTION, SPEC_DIR, FilterSpec, SpecError, load_spec, resolve_spec

# --- Chebyshev prototype -----------------------------------------------------------------------


def chebyshev_g_values(order: int, return_loss_db: float) -> np.ndarray:
    """Closed-form low-pass Chebyshev element values ``g_0 … g_{N+1}`` (Matthaei, Young, Jones).

    Args:
        order: number of resonators N ≥ 1.
        return_loss_db: equiripple passband return loss, dB (> 0), e.g. 26.

    Returns:
        ``[N + 2]`` array; ``g_0 = 1``, the ripple band is the normalised interval λ ∈ [−1, 1].
    """
    if order < 1:
        raise ValueError("order must be at least 1")
    if return_loss_db <= 0:
        raise ValueError("return_loss_db must be > 0")
    # Ripple (dB) that corresponds to the return loss: |S21|² = 1 − |S11|² at the ripple peaks.
    ripple_db = -10.0 * math.log10(1.0 - 10.0 ** (-return_loss_db / 10.0))
    beta = math.log(1.0 / math.tanh(ripple_db * math.log(10.0) / 40.0))
    gamma = math.sinh(beta / (2.0 * order))
    k = np.arange(1, order + 1)
    a = np.sin((2 * k - 1) * math.pi / (2 * order))
    b = gamma**2 + np.sin(k * math.pi / order) ** 2
    g = [1.0, 2.0 * a[0] / gamma]
    for i in range(2, order + 1):
        g.append(4.0 * a[i - 2] * a[i - 1] / (b[i - 2] * g[i - 1]))
    g.append(1.0 if order % 2 else 1.0 / math.tanh(beta / 4.0) ** 2)
    return np.asarray(g)


def chebyshev_prototype(order: int, return_loss_db: float) -> tuple[list[float], float, float]:
    """All-pole Chebyshev coupling values for the normalised coupling-matrix model.

    Synchronous resonators (M_ii = 0), main-line couplings ``M_{i,i+1} = 1/√(g_i g_{i+1})`` and port
    couplings ``m_S = 1/√(g_0 g_1)``, ``m_L = 1/√(g_N g_{N+1})``. With λ = ±1 at the passband edges
    the lossless response has an equiripple return loss of exactly ``return_loss_db`` in the passband.

    Returns:
        (main-line couplings ``[N − 1]`` as a list, m_S, m_L).
    """
    g = chebyshev_g_values(order, return_loss_db)
    couplings = [float(1.0 / math.sqrt(g[i] * g[i + 1])) for i in range(1, order)]
    return couplings, float(1.0 / math.sqrt(g[0] * g[1])), float(1.0 / math.sqrt(g[order] * g[order + 1]))


# --- transmission zeros ------------------------------------------------------------------------


def transmission_zeros(M: np.ndarray, source: int, load: int) -> np.ndarray:
    """Finite transmission zeros (normalised λ, complex) of a coupling matrix.

    S21 ∝ m_Lᵀ adj(A) m_S, so with single port couplings the zeros are the roots of the cofactor of
    A(λ) = λI + M without row ``load`` and column ``source`` (losses and port loading sit on the
    removed row/column, or shift λ uniformly, so only M matters). That cofactor is
    ``det(λE + F)``, a matrix pencil; its finite generalised eigenvalues are the zeros.

    Args:
        M: real symmetric ``[N, N]`` coupling matrix.
        source, load: 0-based resonators the ports couple to.

    Returns:
        ``[n_zeros]`` complex λ values, sorted by real part.
    """
    n = M.shape[0]
    rows = [i for i in range(n) if i != load]
    cols = [j for j in range(n) if j != source]
    E = np.eye(n)[np.ix_(rows, cols)]
    F = np.asarray(M, dtype=float)[np.ix_(rows, cols)]
    alpha, beta = scipy.linalg.eig(F, -E, right=False, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-9 * np.maximum(np.abs(alpha), 1.0)
    zeros = alpha[finite] / beta[finite]
    return zeros[np.argsort(zeros.real)]


def lambda_to_mhz(lam: np.ndarray | float, f0_hz: float, bw_hz: float) -> np.ndarray:
    """Inverse of λ(f) = (f0/bw)(f/f0 − f0/f): frequency in MHz for real normalised λ."""
    x = np.asarray(lam, dtype=float) * bw_hz / (2.0 * f0_hz)
    return f0_hz * (x + np.sqrt(x * x + 1.0)) / 1e6


def generalized_chebyshev_reflection_zeros(order: int, zeros: np.ndarray | list[float]) -> np.ndarray:
    """Reflection zeros (roots of F, normalised λ, ascending) of a generalised Chebyshev function.

    For real finite transmission zeros λₙ (|λₙ| > 1; the remaining ``order − len(zeros)`` at infinity)
    the filtering function is C_N(λ) = cos(Σₙ arccos xₙ(λ)) in the passband, xₙ = (λ − 1/λₙ)/(1 − λ/λₙ)
    (xₙ = λ for a zero at infinity). The sum falls monotonically from Nπ at λ = −1 to 0 at λ = 1, so
    the N reflection zeros are where it crosses (k + ½)π.
    """
    zeros = np.asarray(zeros, dtype=float)
    if np.any(np.abs(zeros) <= 1.0):
        raise ValueError("transmission zeros must lie outside the passband, |λ| > 1")

    def phase(lam: float) -> float:
        x = np.concatenate([(lam - 1.0 / zeros) / (1.0 - lam / zeros), np.full(order - zeros.size, lam)])
        return float(np.sum(np.arccos(np.clip(x, -1.0, 1.0))))

    edge = 1.0 - 1e-15
    roots = [
        scipy.optimize.brentq(lambda lam, k=k: phase(lam) - (k + 0.5) * math.pi, -edge, edge, xtol=1e-15, rtol=1e-15)
        for k in range(order)
    ]
    return np.sort(roots)


def generalized_chebyshev_response(
    lam: np.ndarray, order: int, return_loss_db: float, zeros: np.ndarray | list[float] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """Ideal lossless |S11|² and |S21|² of a generalised Chebyshev filter at normalised λ ``[F]``.

    ``|S21|² = 1/(1 + ε²C_N(λ)²)`` with C_N(λ) = cosh(Σₙ arccosh xₙ(λ)) and ε set so that the ripple
    peaks have exactly ``return_loss_db``. Returns (|S11|², |S21|²), each ``[F]``.
    """
    lam = np.asarray(lam, dtype=float)
    zeros = np.asarray(zeros, dtype=float)
    r2 = 10.0 ** (-return_loss_db / 10.0)
    eps2 = r2 / (1.0 - r2)  # |S11|² = ε²/(1 + ε²) where |C_N| = 1
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # λ at a zero: C = ∞, S21 = 0
        x = [(lam - 1.0 / z) / (1.0 - lam / z) for z in zeros] + [lam] * (order - zeros.size)
        c = np.cosh(np.sum(np.arccosh(np.asarray(x, dtype=complex)), axis=0)).real
        s21 = 1.0 / (1.0 + eps2 * c * c)
    return 1.0 - s21, s21


def realizable_zero_count(spec: FilterSpec) -> int:
    """Finite transmission zeros the topology can realise: N − 1 − (shortest source–load path length).

    (The minimum-path rule for coupled-resonator networks without a direct source–load coupling.)
    """
    n = spec.n_resonators
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for i, j in spec.coupling_pairs:
        neighbours[int(i)].add(int(j))
        neighbours[int(j)].add(int(i))
    dist = {spec.source_index: 0}
    queue = deque([spec.source_index])
    while queue:
        i = queue.popleft()
        for j in neighbours[i]:
            if j not in dist:
                dist[j] = dist[i] + 1
                queue.append(j)
    if spec.load_index not in dist:
        raise ValueError(f"{spec.name}: the topology does not connect source and load")
    return n - 1 - dist[spec.load_index]


# --- parameter vector ------------------------------------------------------------------------


class _Layout:
    """The design vector ``x = [M_11 … M_NN, k_1 … k_C, m_S, m_L]`` of a spec, optionally reduced.

    A reduced vector ``y`` maps to ``x = T·y``; the all-pole variant drops the cross couplings (the
    topology couplings between resonators that are not neighbours), which stay at 0.
    """

    def __init__(self, spec: FilterSpec, all_pole: bool = False):
        self.spec = spec
        n, pairs = spec.n_resonators, spec.coupling_pairs
        self.n, self.n_couplings = n, len(pairs)
        self.size = n + self.n_couplings + 2
        self.cross = np.array([abs(int(i) - int(j)) != 1 for i, j in pairs], dtype=bool)
        keep = np.ones(self.size, dtype=bool)
        if all_pole:
            keep[n + np.flatnonzero(self.cross)] = False
        self.T = np.eye(self.size)[:, keep]
        self.all_pole = all_pole

    def full(self, y: np.ndarray) -> np.ndarray:
        """Reduced ``[..., n_red]`` → full ``[..., size]``."""
        return y @ self.T.T

    def reduce(self, x: np.ndarray) -> np.ndarray:
        """Full → reduced (drops the fixed entries)."""
        return x @ self.T

    def matrices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Full vectors ``[B, size]`` → (M ``[B, N, N]``, m_S ``[B, N]``, m_L ``[B, N]``)."""
        x = np.atleast_2d(x)
        batch, n, spec = x.shape[0], self.n, self.spec
        M = np.zeros((batch, n, n))
        idx = np.arange(n)
        M[:, idx, idx] = x[:, :n]
        pairs = spec.coupling_pairs
        k = x[:, n : n + self.n_couplings]
        M[:, pairs[:, 0], pairs[:, 1]] = k
        M[:, pairs[:, 1], pairs[:, 0]] = k
        m_s, m_l = np.zeros((batch, n)), np.zeros((batch, n))
        m_s[:, spec.source_index] = x[:, -2]
        m_l[:, spec.load_index] = x[:, -1]
        return M, m_s, m_l

    def split(self, x: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...], float, float]:
        """One full vector → (resonators, couplings, m_S, m_L) as plain floats."""
        n, c = self.n, self.n_couplings
        return tuple(map(float, x[:n])), tuple(map(float, x[n : n + c])), float(x[-2]), float(x[-1])


def _start_points(spec: FilterSpec, layout: _Layout, return_loss_db: float) -> list[np.ndarray]:
    """Full start vectors: the Chebyshev prototype plus cross couplings of a few sizes and signs.

    Sizes follow the section formulas, so the zeros start out of band but near it: a triplet's
    zero sits at λ = M_ab·M_bc/M_ac − M_bb, a synchronous quadruplet's pair at
    λ² = M_bc² − M_ab·M_bc·M_cd/M_ad. Starts are deterministic.
    """
    n, pairs = layout.n, spec.coupling_pairs
    main, m_s, m_l = chebyshev_prototype(n, return_loss_db)
    base = np.zeros(layout.size)
    base[-2], base[-1] = m_s, m_l
    cross = []
    for c, (i, j) in enumerate(pairs):
        lo, hi = sorted((int(i), int(j)))
        if hi - lo == 1:
            base[n + c] = main[lo]
        else:
            cross.append((c, lo, hi))
    if layout.all_pole or not cross:
        return [base]
    starts = []
    # Alternate the sign from one cross coupling to the next (triplets: one zero below the
    # passband, one above), and the opposite assignment; zeros at |λ| ≈ 2 and 1.6.
    for flip in (0, 1):
        for lam_z in (2.0, 1.6):
            x = base.copy()
            for q, (c, lo, hi) in enumerate(cross):
                path = float(np.prod(main[lo:hi]))  # main-line couplings the cross coupling bridges
                if hi - lo == 2:
                    x[n + c] = (-1.0) ** (q + flip) * path / lam_z
                else:
                    middle = float(np.prod(main[lo + 1 : hi - 1])) if hi - lo == 3 else 1.0
                    scale = 1.0 if (q + flip) % 2 == 0 else 0.6  # different sizes: different zero pairs
                    x[n + c] = -scale * path / max(lam_z**2 - middle**2, 0.5)
            starts.append(x)
    return starts


# --- step 1: synthesis ------------------------------------------------------------------------


#: Largest residual (|S| units) at which a synthesis counts as exact.
SYNTHESIS_TOL = 1e-9


def synthesize(
    spec: FilterSpec,
    return_loss_db: float,
    zeros: np.ndarray | list[float] = (),
    *,
    all_pole: bool = False,
    starts: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, float]:
    """Lossless coupling values in the spec's topology for a generalised Chebyshev response.

    Args:
        spec: gives the topology, ports, f0 and bandwidth.
        return_loss_db: equiripple return loss, dB.
        zeros: finite transmission zeros, normalised λ (|λ| > 1).
        all_pole: keep the cross couplings at 0 (then ``zeros`` must be empty).
        starts: full start vectors; default the Chebyshev-based starts of :func:`_start_points`.

    Returns:
        (full vector ``[M_11 … M_NN, k_1 … k_C, m_S, m_L]``, largest residual); the first start whose
        residual is below :data:`SYNTHESIS_TOL` wins, otherwise the best one.
    """
    layout = _Layout(spec, all_pole=all_pole)
    zeros = np.sort(np.asarray(zeros, dtype=float))
    if zeros.size > (0 if all_pole else realizable_zero_count(spec)):
        raise ValueError(f"{spec.name}: the topology cannot realise {zeros.size} finite transmission zeros")
    refl = generalized_chebyshev_reflection_zeros(spec.n_resonators, zeros)
    ripple = 10.0 ** (-return_loss_db / 20.0)
    lam = np.concatenate([refl, zeros, [-1.0, 1.0]])
    freq_hz = lambda_to_mhz(lam, spec.f0_hz, spec.bw_hz) * 1e6
    nr, nz = refl.size, zeros.size

    def residual_batch(Y: np.ndarray) -> np.ndarray:
        M, m_s, m_l = layout.matrices(layout.full(Y))
        s = s_parameters(M, m_s, m_l, np.inf, spec.f0_hz, spec.bw_hz, freq_hz)
        s11, s21 = s.s11[:, :nr], s.s21[:, nr : nr + nz]
        return np.hstack([s11.real, s11.imag, s21.real, s21.imag, np.abs(s.s11[:, nr + nz :]) - ripple])

    def jacobian(y: np.ndarray) -> np.ndarray:
        h = 1e-7
        R = residual_batch(np.vstack([y, y + h * np.eye(y.size)]))
        return ((R[1:] - R[0]) / h).T

    best = None
    for x0 in starts if starts is not None else _start_points(spec, layout, return_loss_db):
        fit = scipy.optimize.least_squares(
            lambda y: residual_batch(y[None])[0],
            layout.reduce(x0),
            jac=jacobian,
            method="lm",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
            max_nfev=400,
        )
        worst = float(np.max(np.abs(fit.fun)))
        if best is None or worst < best[1]:
            best = (layout.full(fit.x), worst)
        if worst < SYNTHESIS_TOL:
            break
    if best is None:
        raise ValueError("synthesize needs at least one start vector")
    return best


# --- step 2: polish against the masks on a fine grid -----------------------------------------


@dataclass(frozen=True)
class _FineGrid:
    """All masks' points on a grid ``oversample``× finer than the spec's, concatenated."""

    freq_hz: np.ndarray  # [P]
    slices: tuple[slice, ...]  # per mask, into freq_hz
    level: np.ndarray  # [P] the mask level of each point, dB
    sign: np.ndarray  # [P] +1 for "<=" masks, −1 for ">=" masks
    is_s11: np.ndarray  # [P] bool: the point constrains S11 (else S21)


def _fine_grid(spec: FilterSpec, oversample: int, kinds: tuple[str, ...] | None = None) -> _FineGrid:
    """Fine grid of the masks (only those whose role is in ``kinds``, default all)."""
    step = spec.grid.step_mhz / oversample
    freqs, slices, level, sign, is_s11 = [], [], [], [], []
    start = 0
    for mask, kind in zip(spec.masks, _mask_kinds(spec)):
        if kinds is not None and kind not in kinds:
            slices.append(slice(start, start))
            continue
        lo, hi = mask.band_mhz
        count = int(math.floor((hi - lo) / step + 1e-9)) + 1
        f = lo + step * np.arange(count)
        if hi - f[-1] > 1e-9:  # always include the band's upper edge
            f = np.append(f, hi)
        freqs.append(f)
        slices.append(slice(start, start + f.size))
        start += f.size
        level.append(np.full(f.size, mask.level_db))
        sign.append(np.full(f.size, 1.0 if mask.bound == "<=" else -1.0))
        is_s11.append(np.full(f.size, mask.parameter == "S11"))
    cat = lambda parts, dtype=float: np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)  # noqa: E731
    return _FineGrid(cat(freqs) * 1e6, tuple(slices), cat(level), cat(sign), cat(is_s11, bool))


def _mask_kinds(spec: FilterSpec) -> list[str]:
    """Role of each mask in the design: "return_loss", "insertion_loss" or "rejection"."""
    return [
        "return_loss" if m.parameter == "S11" else ("insertion_loss" if m.bound == ">=" else "rejection")
        for m in spec.masks
    ]


def _point_margins(layout: _Layout, grid: _FineGrid, x: np.ndarray, qu: float) -> np.ndarray:
    """Margin (dB, > 0 where met) of every fine-grid point for full vectors ``[B, size]`` → ``[B, P]``."""
    if grid.freq_hz.size == 0:
        return np.zeros((np.atleast_2d(x).shape[0], 0))
    spec = layout.spec
    M, m_s, m_l = layout.matrices(x)
    s = s_parameters(M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, grid.freq_hz)
    db = np.where(grid.is_s11, s.db("S11"), s.db("S21"))
    return grid.sign * (grid.level - db)


class _Polish:
    """Hinge residuals max(0, required + t·[rejection point] − margin) of a design, in dB.

    Points: every mask point of the fine grid at nominal Qu, plus (optionally) the insertion-loss
    points again at the lowest Qu, where they must only meet the mask itself.
    """

    def __init__(
        self,
        layout: _Layout,
        oversample: int,
        return_loss_db: float,
        insertion_loss_margin_db: float,
        low_qu: float | None,
    ):
        spec = layout.spec
        self.layout = layout
        self.qu, self.low_qu = spec.nominal.qu, low_qu
        self.grid = _fine_grid(spec, oversample)
        self.low_grid = _fine_grid(spec, oversample, kinds=("insertion_loss",)) if low_qu else None
        required, rejection = np.zeros(self.grid.freq_hz.size), np.zeros(self.grid.freq_hz.size)
        for mask, kind, sl in zip(spec.masks, _mask_kinds(spec), self.grid.slices):
            if kind == "return_loss":
                required[sl] = return_loss_db + mask.level_db  # e.g. 26 − 20 = 6 dB over the mask
            elif kind == "insertion_loss":
                required[sl] = insertion_loss_margin_db
            else:
                rejection[sl] = 1.0
        n_low = self.low_grid.freq_hz.size if self.low_grid else 0
        self.required = np.concatenate([required, np.zeros(n_low)])
        self.rejection = np.concatenate([rejection, np.zeros(n_low)])
        self._key: bytes | None = None

    def margins(self, x: np.ndarray) -> np.ndarray:
        """Point margins ``[B, P]`` for full vectors ``[B, size]``."""
        m = _point_margins(self.layout, self.grid, x, self.qu)
        if self.low_grid is not None:
            m = np.hstack([m, _point_margins(self.layout, self.low_grid, x, self.low_qu)])
        return m

    def _evaluate(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Margins ``[P]`` and Jacobian ``[P, n_red]``: one batched call with forward differences."""
        key = y.tobytes()
        if key != self._key:
            h = 1e-7
            m = self.margins(self.layout.full(np.vstack([y, y + h * np.eye(y.size)])))
            self._value, self._jac, self._key = m[0], ((m[1:] - m[0]) / h).T, key
        return self._value, self._jac

    def residuals(self, y: np.ndarray, t: float) -> np.ndarray:
        value, _ = self._evaluate(y)
        return np.maximum(self.required + t * self.rejection - value, 0.0)

    def jacobian(self, y: np.ndarray, t: float) -> np.ndarray:
        value, jac = self._evaluate(y)
        active = self.required + t * self.rejection - value > 0.0
        return np.where(active[:, None], -jac, 0.0)

    def solve(self, y0: np.ndarray, t: float, max_nfev: int) -> tuple[np.ndarray, float]:
        """Least squares at rejection target ``t`` → (reduced vector, worst residual in dB)."""
        fit = scipy.optimize.least_squares(
            self.residuals,
            y0,
            jac=self.jacobian,
            args=(t,),
            method="lm",
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=max_nfev,
        )
        return fit.x, float(self.residuals(fit.x, t).max(initial=0.0))

    def rejection_margin(self, y: np.ndarray) -> float:
        """Worst margin over the rejection points, dB."""
        value, _ = self._evaluate(y)
        points = self.rejection > 0
        return float(np.min(value[points])) if points.any() else math.inf

    def run(self, x0: np.ndarray, max_nfev: int, resolution_db: float) -> tuple[np.ndarray, float] | None:
        """Largest rejection margin t at which the other targets still hold, from start ``x0``.

        First the return-loss and insertion-loss targets alone (t = −1000 dB, i.e. none); then
        bisection on t, each step warm-started from the best feasible point so far. Returns
        (full vector, t), or None when even the first fit misses its targets.
        """
        y, worst = self.solve(self.layout.reduce(x0), -1e3, max_nfev)
        if worst > FEASIBLE_TOL_DB:
            return None
        lo = self.rejection_margin(y)
        if not math.isfinite(lo):
            return self.layout.full(y), lo
        hi = lo + 16.0
        best = y
        while hi - lo > resolution_db:
            t = 0.5 * (lo + hi)
            y_t, worst = self.solve(best, t, max_nfev)
            if worst <= FEASIBLE_TOL_DB:
                best, lo = y_t, max(t, self.rejection_margin(y_t))
            else:
                hi = t
        return self.layout.full(best), lo


#: A least-squares end point meets its targets when no point misses by more than this, dB.
FEASIBLE_TOL_DB = 1e-4


# --- results ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DesignResult:
    """A nominal design and how it meets the masks (fine-grid values at nominal Qu unless noted).

    ``return_loss_db`` is positive (26 means |S11| ≤ −26 dB over the passband);
    ``insertion_loss_db`` is the worst passband S21 in dB (negative); ``rejection_db`` maps each
    stopband mask's label to its worst (highest) S21 in dB; the ``*_margin_db`` values are distances
    to the mask levels (> 0 where met). ``spec_margins_db`` are the margins on the spec's own grid as
    :class:`~cftool.sim.masks.MaskEvaluator` reports them.
    """

    filter_name: str
    resonators: tuple[float, ...]
    couplings: tuple[float, ...]
    source_coupling: float
    load_coupling: float
    qu: float
    target_return_loss_db: float
    return_loss_db: float
    return_loss_margin_db: float
    return_loss_peaks_db: tuple[float, ...]  # at the band edges and the local |S11| maxima between
    insertion_loss_db: float
    insertion_loss_margin_db: float
    low_qu: float | None  # the lowest Qu of the non-tunables' range (None: not checked)
    insertion_loss_low_qu_db: float | None  # worst passband S21 at low_qu
    rejection_db: dict[str, float]
    rejection_margin_db: dict[str, float]
    zeros_mhz: tuple[float, ...]  # real finite transmission zeros (of M), MHz
    spec_margins_db: dict[str, float]
    all_pole: bool
    method: str
    notes: tuple[str, ...] = ()
    all_pole_result: "DesignResult | None" = None  # same order, no cross couplings, same method
    all_pole_at_mask_result: "DesignResult | None" = None  # ditto at the mask's own return loss (no margin)

    @property
    def worst_rejection_margin_db(self) -> float:
        return min(self.rejection_margin_db.values()) if self.rejection_margin_db else math.inf

    @property
    def vector(self) -> np.ndarray:
        """The design as ``[M_11 … M_NN, k_1 … k_C, m_S, m_L]``."""
        return np.concatenate([self.resonators, self.couplings, [self.source_coupling, self.load_coupling]])


def spec_with_design(spec: FilterSpec, result: DesignResult) -> FilterSpec:
    """``spec`` with its nominal coupling values replaced by the design's (Qu unchanged)."""
    nominal = spec.nominal.model_copy(
        update={
            "resonators": result.resonators,
            "couplings": result.couplings,
            "source_coupling": result.source_coupling,
            "load_coupling": result.load_coupling,
        }
    )
    return spec.model_copy(update={"nominal": nominal})


def evaluate_design(
    spec: FilterSpec,
    x: np.ndarray,
    *,
    target_return_loss_db: float = float("nan"),
    oversample: int = 10,
    low_qu: float | None = None,
    all_pole: bool = False,
    method: str = "",
) -> DesignResult:
    """Measure a full design vector ``[size]`` at nominal Qu on the fine grid and on the spec grid."""
    layout = _Layout(spec)
    grid = _fine_grid(spec, oversample)
    qu = spec.nominal.qu
    x = np.asarray(x, dtype=float)
    margins = _point_margins(layout, grid, x[None], qu)[0]
    rl_db, rl_margin, il_db, il_margin = [], [], [], []
    rejection, rejection_margin = {}, {}
    for mask, kind, sl in zip(spec.masks, _mask_kinds(spec), grid.slices):
        worst_margin = float(margins[sl].min())
        worst_db = mask.level_db - worst_margin if mask.bound == "<=" else mask.level_db + worst_margin
        if kind == "return_loss":
            rl_db.append(-worst_db)
            rl_margin.append(worst_margin)
        elif kind == "insertion_loss":
            il_db.append(worst_db)
            il_margin.append(worst_margin)
        else:
            rejection[mask.label] = worst_db
            rejection_margin[mask.label] = worst_margin

    M, m_s, m_l = layout.matrices(x)
    # Equiripple check: return loss at the band edges and at the local maxima of |S11| in between.
    f = np.linspace(spec.passband.start_mhz, spec.passband.stop_mhz, 4001) * 1e6
    s11 = s_parameters(M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, f).db("S11")[0]
    inner = np.flatnonzero((s11[1:-1] > s11[:-2]) & (s11[1:-1] >= s11[2:])) + 1
    peaks = tuple(float(-v) for v in s11[np.concatenate([[0], inner, [s11.size - 1]])])

    il_low = None
    if low_qu is not None and il_db:
        low_grid = _fine_grid(spec, oversample, kinds=("insertion_loss",))
        s21 = s_parameters(M, m_s, m_l, low_qu, spec.f0_hz, spec.bw_hz, low_grid.freq_hz).db("S21")[0]
        il_low = float(s21.min())

    zeros = transmission_zeros(M[0], spec.source_index, spec.load_index)
    real = zeros[np.abs(zeros.imag) <= 1e-6 * np.maximum(1.0, np.abs(zeros.real))].real
    zeros_mhz = tuple(float(z) for z in lambda_to_mhz(real, spec.f0_hz, spec.bw_hz))

    evaluator = MaskEvaluator(spec)
    report = evaluator.evaluate(s_parameters(M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, spec.freq_hz()))
    resonators, couplings, m_src, m_load = layout.split(x)
    return DesignResult(
        filter_name=spec.name,
        resonators=resonators,
        couplings=couplings,
        source_coupling=m_src,
        load_coupling=m_load,
        qu=qu,
        target_return_loss_db=target_return_loss_db,
        return_loss_db=min(rl_db) if rl_db else math.nan,
        return_loss_margin_db=min(rl_margin) if rl_margin else math.nan,
        return_loss_peaks_db=peaks,
        insertion_loss_db=min(il_db) if il_db else math.nan,
        insertion_loss_margin_db=min(il_margin) if il_margin else math.nan,
        low_qu=low_qu,
        insertion_loss_low_qu_db=il_low,
        rejection_db=rejection,
        rejection_margin_db=rejection_margin,
        zeros_mhz=zeros_mhz,
        spec_margins_db={label: float(v) for label, v in zip(evaluator.labels, report.margin_db[0])},
        all_pole=all_pole,
        method=method,
    )


# --- the design ---------------------------------------------------------------------------------


def _stopband_edge_lambda(spec: FilterSpec) -> float:
    """|λ| of the stopband edge nearest to the passband (where the first zeros go)."""
    edges = []
    for mask, kind in zip(spec.masks, _mask_kinds(spec)):
        if kind == "rejection":
            lam = lowpass_frequency(np.asarray(mask.band_mhz) * 1e6, spec.f0_hz, spec.bw_hz)
            edges.append(np.min(np.abs(lam)))
    return float(min(edges)) if edges else 1.5


def _zero_guesses(n_zeros: int, edge: float) -> list[np.ndarray]:
    """Initial transmission zeros: symmetric pairs just beyond the stopband edge, two spreads."""
    guesses = []
    for spread in (1.04, 1.15):
        below = [-(edge * spread * 1.25**k) for k in range(n_zeros // 2)]
        above = [edge * spread * 1.25**k for k in range(n_zeros - n_zeros // 2)]
        guesses.append(np.sort(np.asarray(below + above)))
    return guesses


def _design_at(
    spec: FilterSpec,
    return_loss_db: float,
    *,
    all_pole: bool,
    insertion_loss_margin_db: float,
    low_qu: float | None,
    oversample: int,
    max_nfev: int,
    resolution_db: float,
) -> DesignResult:
    """Synthesis plus polish at one return-loss target; the best over the zero guesses."""
    layout = _Layout(spec, all_pole=all_pole)
    n_zeros = 0 if all_pole else realizable_zero_count(spec)
    guesses = _zero_guesses(n_zeros, _stopband_edge_lambda(spec)) if n_zeros else [np.zeros(0)]
    polish = _Polish(layout, oversample, return_loss_db, insertion_loss_margin_db, low_qu)
    best = None
    for zeros in guesses:
        x, residual = synthesize(spec, return_loss_db, zeros, all_pole=all_pole)
        if residual > 1e-6:
            continue
        found = polish.run(x, max_nfev, resolution_db)
        if found is not None and (best is None or found[1] > best[1]):
            best = found
    if best is None:
        raise RuntimeError(f"{spec.name}: no feasible design at {return_loss_db:g} dB return loss")
    zeros_text = f"{n_zeros} transmission zeros" if n_zeros else "no transmission zeros (all-pole)"
    low_text = f" and S21 >= mask at Qu = {low_qu:g}" if low_qu else ""
    method = (
        f"generalised Chebyshev synthesis ({spec.n_resonators} poles, {zeros_text}, {return_loss_db:g} dB) "
        f"by Levenberg-Marquardt on the coupling values, then at Qu = {spec.nominal.qu:g} "
        f"on a {oversample}x finer grid: "
        f"max worst stopband margin s.t. return loss >= {return_loss_db:g} dB, "
        f"S21 >= mask + {insertion_loss_margin_db:g} dB"
        f"{low_text} (bisection of least-squares fits), best of {len(guesses)} zero guess(es)"
    )
    return evaluate_design(
        spec,
        best[0],
        target_return_loss_db=return_loss_db,
        oversample=oversample,
        low_qu=low_qu,
        all_pole=all_pole,
        method=method,
    )


def design_nominal(
    spec: FilterSpec,
    target_return_loss_db: float = 26.0,
    *,
    min_return_loss_db: float = 25.0,
    return_loss_step_db: float = 0.25,
    rejection_margin_db: float = 1.0,
    insertion_loss_margin_db: float = 0.2,
    insertion_loss_at_low_qu: bool = True,
    oversample: int = 10,
    max_nfev: int = 200,
    resolution_db: float = 0.01,
    with_all_pole: bool = True,
) -> DesignResult:
    """Design the spec's nominal coupling values against its masks with design margins.

    Args:
        spec: the filter spec; its topology, masks, grid and nominal Qu are used, its nominal coupling
            values are not.
        target_return_loss_db: passband return loss to design for, dB (26 for a −20 dB mask).
        min_return_loss_db: when the worst stopband margin stays below ``rejection_margin_db``, the
            return loss is traded down in ``return_loss_step_db`` steps, not below this.
        rejection_margin_db: stopband margin the design must reach, dB.
        insertion_loss_margin_db: required passband S21 margin over its mask at nominal Qu, dB.
        insertion_loss_at_low_qu: also require the S21 mask at Qu·(1 − non_tunable.qu_rel), the
            lowest Qu an instance draws (no tuning can make up for loss).
        oversample: fine-grid density relative to the spec grid.
        max_nfev: evaluations per least-squares fit.
        resolution_db: bisection resolution of the rejection margin, dB.
        with_all_pole: also design the all-pole comparison (at the chosen return loss and at the
            mask's own return loss).

    Returns:
        The :class:`DesignResult`; its ``notes`` say whether the return loss had to be traded.
    """
    low_qu = spec.nominal.qu * (1.0 - spec.non_tunable.qu_rel) if insertion_loss_at_low_qu else None
    if low_qu is not None and low_qu >= spec.nominal.qu:
        low_qu = None
    options = dict(
        insertion_loss_margin_db=insertion_loss_margin_db,
        low_qu=low_qu,
        oversample=oversample,
        max_nfev=max_nfev,
        resolution_db=resolution_db,
    )
    rl = target_return_loss_db
    result = _design_at(spec, rl, all_pole=False, **options)
    while (
        result.worst_rejection_margin_db < rejection_margin_db and rl - return_loss_step_db >= min_return_loss_db - 1e-9
    ):
        rl = round(rl - return_loss_step_db, 6)
        result = _design_at(spec, rl, all_pole=False, **options)
    notes = []
    if rl < target_return_loss_db:
        notes.append(f"return loss traded from {target_return_loss_db:g} dB to {rl:g} dB to reach the rejection margin")
    if result.worst_rejection_margin_db < rejection_margin_db:
        notes.append(
            f"worst rejection margin {result.worst_rejection_margin_db:.2f} dB is below the {rejection_margin_db:g} dB "
            f"asked, even at {rl:g} dB return loss"
        )
    all_pole = all_pole_mask = None
    if with_all_pole:
        all_pole = _design_at(spec, rl, all_pole=True, **options)
        all_pole_mask = design_all_pole(spec, oversample=oversample, max_nfev=max_nfev, resolution_db=resolution_db)
    return replace(result, notes=tuple(notes), all_pole_result=all_pole, all_pole_at_mask_result=all_pole_mask)


def design_all_pole(
    spec: FilterSpec,
    return_loss_db: float | None = None,
    *,
    insertion_loss_margin_db: float = 0.0,
    oversample: int = 10,
    max_nfev: int = 200,
    resolution_db: float = 0.01,
) -> DesignResult:
    """The best all-pole filter of the spec's order (cross couplings 0), same method as the design.

    By default with no margins at all: return loss only as good as the S11 mask asks, insertion
    loss only meeting its mask at nominal Qu. That is the most an all-pole filter can do against the
    rejection masks, so a negative ``worst_rejection_margin_db`` shows the transmission zeros are needed.
    """
    if return_loss_db is None:
        return_loss_db = -max(m.level_db for m in spec.masks if m.parameter == "S11")
    return _design_at(
        spec,
        return_loss_db,
        all_pole=True,
        insertion_loss_margin_db=insertion_loss_margin_db,
        low_qu=None,
        oversample=oversample,
        max_nfev=max_nfev,
        resolution_db=resolution_db,
    )


# --- single-screw tolerances ----------------------------------------------------------------------


@dataclass(frozen=True)
class ScrewTolerance:
    """How far one screw alone may turn from its tuned angle before the nominal filter fails.

    ``positive`` / ``negative``: the smallest failing offset in that direction, unit actions
    (magnitudes; ``inf`` when the spec still holds at the end stop). ``failing_mask``: the label of
    the mask that fails first at the smaller of the two.
    """

    name: str
    positive: float
    negative: float
    failing_mask: str

    @property
    def tolerance(self) -> float:
        """The smaller magnitude of the two directions, unit actions."""
        return min(self.positive, self.negative)

    @property
    def degrees(self) -> float:
        return self.tolerance * DEGREES_PER_UNIT_ACTION


def screw_tolerance_table(spec: FilterSpec, *, scan_points: int = 120, iterations: int = 40) -> list[ScrewTolerance]:
    """Per-screw tolerances, both directions (see :func:`single_screw_tolerances`).

    Each screw is turned alone (the others at their tuned angles, nominal non-tunables, noise-free
    response :meth:`FilterModel.response`) over a geometric scan from 1e-5 unit actions to the end
    stop; the first failing scan point and the passing one before it bracket the boundary, which
    is then bisected. All screws and both directions run as one batch.
    """
    model = FilterModel(spec)
    evaluator = MaskEvaluator(spec)
    m = model.n_screws
    if not evaluator.evaluate(model.nominal_response()).tuned[0]:
        raise ValueError(f"{spec.name}: the nominal filter does not meet its own spec")
    stop = spec.screws.end_stop
    scan = np.geomspace(1e-5, stop, scan_points)  # [S]
    signs = np.array([1.0, -1.0])
    # Batch layout [screw, sign, scan]: offsets of one screw at a time.
    unit = np.eye(m)[:, None, None, :] * signs[None, :, None, None]  # [m, 2, 1, m]

    def passes(magnitudes: np.ndarray) -> np.ndarray:
        """``magnitudes [m, 2, K]`` → bool ``[m, 2, K]``: the spec still holds there."""
        offsets = (unit * magnitudes[..., None]).reshape(-1, m)
        nt = model.nominal_non_tunables(offsets.shape[0])
        return evaluator.evaluate(model.response(offsets, nt)).tuned.reshape(magnitudes.shape)

    ok = passes(np.broadcast_to(scan, (m, 2, scan.size)).copy())
    fails = ~ok
    has_fail = fails.any(axis=2)
    first = np.where(has_fail, fails.argmax(axis=2), scan.size - 1)  # [m, 2]
    hi = scan[first]
    lo = np.where(first > 0, scan[np.maximum(first - 1, 0)], 0.0)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        ok_mid = passes(mid[..., None])[..., 0]
        lo, hi = np.where(ok_mid, mid, lo), np.where(ok_mid, hi, mid)
    hi = np.where(has_fail, hi, np.inf)

    # Which mask fails first: evaluate just beyond the boundary of the smaller direction.
    table = []
    names = spec.screw_names
    for s in range(m):
        d = int(np.argmin(hi[s]))
        label = ""
        if np.isfinite(hi[s, d]):
            offset = np.zeros((1, m))
            offset[0, s] = signs[d] * hi[s, d]
            report = evaluator.evaluate(model.response(offset, model.nominal_non_tunables()))
            label = evaluator.labels[int(np.argmin(report.margin_db[0]))]
        table.append(ScrewTolerance(names[s], float(hi[s, 0]), float(hi[s, 1]), label))
    return table


def single_screw_tolerances(spec: FilterSpec) -> dict[str, float]:
    """Smallest offset of each screw alone (unit actions, 1 = 1080°) at which the spec fails.

    Both directions are checked and the smaller magnitude is returned; ``inf`` where the spec
    holds up to the end stop. Keys are ``spec.screw_names``. See :func:`screw_tolerance_table` for
    both directions, degrees and the mask that fails.
    """
    return {row.name: row.tolerance for row in screw_tolerance_table(spec)}


# --- spec file writing ----------------------------------------------------------------------------

DESIGN_BLOCK_START = "# --- nominal design"
DESIGN_BLOCK_END = "# --- end of nominal design ---"


def _yaml_float(value: float, digits: int = 6) -> str:
    """A float as PyYAML reads it back as a float: ~``digits`` significant digits, always with a dot."""
    value = float(f"{value:.{digits}g}")
    if abs(value) < 1e-9:  # round-off of an exactly-zero parameter
        return "0.0"
    text = f"{value:.{digits}g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        if "." not in mantissa:
            mantissa += ".0"
        return f"{mantissa}e{int(exponent):+03d}"  # YAML 1.1 floats need the dot and the sign
    return text if "." in text else text + ".0"


def _flow_list(values) -> str:
    return "[" + ", ".join(_yaml_float(v) for v in values) + "]"


def nominal_block(result: DesignResult) -> str:
    """The ``nominal:`` YAML block of a design (Qu as designed)."""
    return (
        "nominal:\n"
        f"  resonators: {_flow_list(result.resonators)}\n"
        f"  couplings: {_flow_list(result.couplings)}\n"
        f"  source_coupling: {_yaml_float(result.source_coupling)}\n"
        f"  load_coupling: {_yaml_float(result.load_coupling)}\n"
        f"  qu: {_yaml_float(result.qu)}\n"
    )


def _wrap_comment(
    text: str, width: int = 100, first: str = "# ", rest: str = "#   ", items: list[str] | None = None
) -> list[str]:
    """Wrap one statement into comment lines of at most ``width`` characters (unless a word is longer).

    With ``items``, wraps those (joined by ", ") without breaking any of them, and ignores ``text``.
    """
    words = items if items is not None else text.split()
    lines: list[str] = []
    line = ""
    for k, word in enumerate(words):
        word = word + ("," if items is not None and k < len(words) - 1 else "")
        prefix = rest if lines else first
        if line and len(prefix) + len(line) + 1 + len(word) > width:
            lines.append(prefix + line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    lines.append((rest if lines else first) + line)
    return lines


def design_comment(result: DesignResult, tolerances: list[ScrewTolerance], command: str) -> list[str]:
    """The comment block recording how the nominal was made and what it achieves."""

    def rejection_text(r: DesignResult) -> str:
        return ", ".join(f"{db:.2f} dB on {label.split('@ ')[1]}" for label, db in r.rejection_db.items())

    def level(r: DesignResult) -> str:
        masks = {label.split(" dB")[0].split()[-1] for label in r.rejection_db}
        return "/".join(sorted(masks))

    lines = [f"{DESIGN_BLOCK_START} (written by `{command}`; do not edit by hand) ---"]
    lines += _wrap_comment(f"Method: {result.method}.")
    lines += _wrap_comment(
        f"At nominal Qu = {result.qu:g} (fine grid): return loss "
        f"{result.return_loss_db:.2f} dB (mask margin {result.return_loss_margin_db:+.2f} dB; ripple peaks between "
        f"{min(result.return_loss_peaks_db):.2f} and {max(result.return_loss_peaks_db):.2f} dB); rejection "
        f"{rejection_text(result)} (mask {level(result)} dB, worst margin {result.worst_rejection_margin_db:+.2f} dB); "
        f"insertion loss {result.insertion_loss_db:.3f} dB (margin {result.insertion_loss_margin_db:+.2f} dB)"
        + (
            f", {result.insertion_loss_low_qu_db:.3f} dB at the lowest drawn Qu = {result.low_qu:g}."
            if result.insertion_loss_low_qu_db is not None
            else "."
        )
    )
    if result.zeros_mhz:
        lines += _wrap_comment("Transmission zeros: " + ", ".join(f"{z:.2f}" for z in result.zeros_mhz) + " MHz.")
    for note in result.notes:
        lines += _wrap_comment(f"Note: {note}.")
    comparisons = (
        ("All-pole filter of the same order (cross couplings 0), same method and margins", result.all_pole_result),
        ("Best all-pole filter against the masks alone (no margins)", result.all_pole_at_mask_result),
    )
    for label, r in comparisons:
        if r is not None:
            lines += _wrap_comment(
                f"{label}, {r.target_return_loss_db:g} dB return loss: best rejection {rejection_text(r)}, "
                f"worst margin {r.worst_rejection_margin_db:+.2f} dB: "
                f"{'fails' if r.worst_rejection_margin_db < 0 else 'meets'} the rejection masks."
            )
    lines += _wrap_comment(
        "Single-screw tolerances: the smallest offset of one screw alone (others tuned, nominal non-tunables, "
        "either direction) at which the spec fails, in unit actions (1 = 1080 deg) and degrees:"
    )
    cells = [f"{t.name} {t.tolerance:.4f} ({t.degrees:.0f} deg)" for t in tolerances]
    lines += _wrap_comment("", first="#   ", items=cells)
    lines.append(DESIGN_BLOCK_END)
    return lines


def rewrite_spec_text(text: str, result: DesignResult, comment_lines: list[str]) -> str:
    """Spec file text with the ``nominal:`` block and the design comment block replaced.

    The rest of the file stays as it is. The design block goes at the end of the leading comment
    header; an earlier design block and the "NOTE: ... provisional" line are removed.
    """
    lines = text.splitlines()
    header_end = 0
    while header_end < len(lines) and lines[header_end].startswith("#"):
        header_end += 1
    header, body = lines[:header_end], lines[header_end:]
    kept, inside = [], False
    for line in header:
        if line.startswith(DESIGN_BLOCK_START):
            inside = True
        if not inside and "provisional" not in line:
            kept.append(line)
        if line.startswith(DESIGN_BLOCK_END):
            inside = False
    body_text = "\n".join(body) + "\n"
    pattern = re.compile(r"^nominal:[^\n]*\n(?:[ \t]+[^\n]*\n|[ \t]*\n)*", re.MULTILINE)
    if not pattern.search(body_text):
        raise ValueError("the spec text has no top-level 'nominal:' block")
    body_text = pattern.sub(lambda _: nominal_block(result), body_text, count=1)
    return "\n".join(kept + comment_lines) + "\n" + body_text


def write_design(path: str | Path, result: DesignResult, tolerances: list[ScrewTolerance], command: str) -> Path:
    """Rewrite the spec file at ``path`` in place with the design; validated before it replaces the file."""
    path = Path(path)
    text = rewrite_spec_text(path.read_text(), result, design_comment(result, tolerances, command))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".yaml")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        load_spec(tmp)  # never leave an invalid spec behind
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# --- command line ----------------------------------------------------------------------------------


def _report(result: DesignResult, tolerances: list[ScrewTolerance] | None) -> str:
    out = [f"{result.filter_name}: {result.method}"]
    out.append(f"  resonators  {_flow_list(result.resonators)}")
    out.append(f"  couplings   {_flow_list(result.couplings)}")
    out.append(f"  m_S, m_L    {result.source_coupling:.6g}, {result.load_coupling:.6g}")
    out.append(
        f"  return loss {result.return_loss_db:.3f} dB (target {result.target_return_loss_db:g}; ripple peaks "
        + ", ".join(f"{p:.2f}" for p in result.return_loss_peaks_db)
        + ")"
    )
    il = f"  insertion loss {result.insertion_loss_db:.3f} dB (margin {result.insertion_loss_margin_db:+.3f})"
    if result.insertion_loss_low_qu_db is not None:
        il += f"; {result.insertion_loss_low_qu_db:.3f} dB at Qu = {result.low_qu:g}"
    out.append(il)
    for label, db in result.rejection_db.items():
        out.append(f"  rejection   {db:.2f} dB  ({label}, margin {result.rejection_margin_db[label]:+.2f})")
    if result.zeros_mhz:
        out.append("  zeros       " + ", ".join(f"{z:.3f}" for z in result.zeros_mhz) + " MHz")
    out.append("  spec-grid margins: " + "; ".join(f"{k}: {v:+.2f}" for k, v in result.spec_margins_db.items()))
    for note in result.notes:
        out.append(f"  note: {note}")
    for name, r in (("all-pole", result.all_pole_result), ("all-pole at mask RL", result.all_pole_at_mask_result)):
        if r is not None:
            out.append(
                f"  {name} ({r.target_return_loss_db:g} dB RL): rejection "
                + ", ".join(f"{db:.2f}" for db in r.rejection_db.values())
                + f" dB, worst margin {r.worst_rejection_margin_db:+.2f} dB, "
                f"insertion loss {r.insertion_loss_db:.3f} dB"
            )
    if tolerances:
        out.append("  single-screw tolerances (unit actions; +dir / -dir; degrees; first failing mask):")
        for t in tolerances:
            out.append(
                f"    {t.name:6s} {t.tolerance:.5f}  "
                f"(+{t.positive:.5f} / -{t.negative:.5f}; {t.degrees:.1f} deg; {t.failing_mask})"
            )
    return "\n".join(out)


def design_report(spec: FilterSpec, return_loss_db: float = 26.0) -> tuple[DesignResult, list[ScrewTolerance], str]:
    """The nominal design of ``spec`` as the spec file stores it (values rounded, re-measured), its
    single-screw tolerances and the printed report (``cftool design``, ``python -m cftool.design``)."""
    result = _rounded(spec, design_nominal(spec, return_loss_db))
    tolerances = screw_tolerance_table(spec_with_design(spec, result))
    return result, tolerances, _report(result, tolerances)


def main(argv: list[str] | None = None) -> int:
    """``python -m cftool.design --filter NAME|--spec FILE [--write]``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m cftool.design", description=__doc__.split("\n")[0])
    parser.add_argument("--filter", dest="filter_name", help="built-in filter (6p2z, 8p4z)")
    parser.add_argument("--spec", dest="spec_file", help="a spec YAML file instead of --filter")
    parser.add_argument("--return-loss", type=float, default=26.0, help="target return loss, dB (default 26)")
    parser.add_argument("--write", action="store_true", help="rewrite the spec file's nominal block and design comment")
    args = parser.parse_args(argv)
    try:
        spec = resolve_spec(args.filter_name, args.spec_file)
    except SpecError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 2
    path = Path(args.spec_file) if args.spec_file else SPEC_DIR / f"{spec.name}.yaml"
    result, tolerances, report = design_report(spec, args.return_loss)
    print(report)
    if args.write:
        source = f"--spec {args.spec_file}" if args.spec_file else f"--filter {spec.name}"
        write_design(path, result, tolerances, f"python -m cftool.design {source} --write")
        print(f"wrote {path}")
    return 0


def _rounded(spec: FilterSpec, result: DesignResult) -> DesignResult:
    """The design with its values rounded as the spec file stores them, re-measured (reports match the file)."""
    r = lambda v: float(_yaml_float(v))  # noqa: E731
    x = np.array([r(v) for v in result.vector])
    measured = evaluate_design(
        spec, x, target_return_loss_db=result.target_return_loss_db, low_qu=result.low_qu, method=result.method
    )
    return replace(
        measured,
        notes=result.notes,
        all_pole_result=result.all_pole_result,
        all_pole_at_mask_result=result.all_pole_at_mask_result,
    )


if __name__ == "__main__":
    sys.exit(main())
