"""The circuit model against references computed by hand, not against another solver.

The solver tests (``test_sim.py``) compare the solvers with each other, but they all build
B = M − j·diag(g) − j·(m_S m_Sᵀ + m_L m_Lᵀ) with the same code, so a wrong loss term, a wrong port
term or a drift of the wrong sign would pass them (passivity still holds). Here the model's numbers
are checked against closed forms: a single resonator at f0, Cohn's insertion loss of a lossy
Chebyshev filter, the frequency shift that ``drift_mhz`` gives, and the numpy pole–residue solver
(``s_parameters_numpy``) on all of these plus its fallback.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import cftool.sim.circuit as circuit
from cftool.sim import s_parameters, s_parameters_direct, s_parameters_loop, s_parameters_numpy
from cftool.sim.filter import FilterModel
from cftool.spec import resolve_spec

SOLVERS = [s_parameters, s_parameters_numpy, s_parameters_direct, s_parameters_loop]
F0, BW, QU = 900e6, 20e6, 3000.0  # the 6p2z normalisation: 890–910 MHz, f0/(BW·Qu) = 0.015
DB_PER_NEPER = 20.0 / math.log(10.0)  # 8.686 dB: 10·log10(e²)


# --- one resonator ---------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
def test_one_resonator_at_f0(solver):
    """N = 1, M = 0, m_S = m_L = m: at λ = 0, B = −j(g + 2m²), so S21 = 2m²/(g + 2m²) and
    S11 = g/(g + 2m²), real and positive, with g = f0/(BW·Qu) = 0.015 here."""
    g = F0 / (BW * QU)
    assert g == pytest.approx(0.015)
    s = solver(np.zeros((1, 1)), [1.0], [1.0], QU, F0, BW, np.array([F0]))
    assert abs(s.s21[0, 0]) == pytest.approx(0.99256, abs=5e-6)  # 2 / 2.015
    np.testing.assert_allclose(s.s21[0, 0], 2.0 / (g + 2.0), rtol=1e-12)
    np.testing.assert_allclose(s.s11[0, 0], g / (g + 2.0), rtol=1e-10)
    np.testing.assert_allclose(s.s12[0, 0], s.s21[0, 0], rtol=1e-12)
    # Weaker ports, m = 0.3: 2m² = 0.18 and S21 = 0.18/0.195 = 0.923: the same loss costs more.
    s = solver(np.zeros((1, 1)), [0.3], [0.3], QU, F0, BW, np.array([F0]))
    np.testing.assert_allclose(s.s21[0, 0], 0.18 / (g + 0.18), rtol=1e-12)


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
def test_one_resonator_off_resonance_and_detuned(solver):
    """Off f0 (λ ≠ 0) and detuned (M_11 = δ): S21 = −2j·m²/(λ + δ − j(g + 2m²)), the Lorentzian of a
    resonance at λ = −δ with half-width g + 2m² — the frequency variable and the detuning sign."""
    g = F0 / (BW * QU)
    freq = np.array([880e6, 895e6, 900e6, 905e6, 930e6])
    lam = (F0 / BW) * (freq / F0 - F0 / freq)
    for delta in (0.0, 0.4, -1.1):
        s = solver(np.full((1, 1), delta), [1.0], [1.0], QU, F0, BW, freq)
        expected = -2j / (lam + delta - 1j * (g + 2.0))
        np.testing.assert_allclose(s.s21[0], expected, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(s.s11[0], 1.0 + 2j / (lam + delta - 1j * (g + 2.0)), rtol=1e-10, atol=1e-14)
    # A resonator tuned to f_i: M_11 = (f0/BW)(f0/f_i − f_i/f0) puts the peak of |S21| at f_i.
    f_i = 903e6
    delta = (F0 / BW) * (F0 / f_i - f_i / F0)
    fine = np.linspace(900e6, 906e6, 6001)
    s = solver(np.full((1, 1), delta), [1.0], [1.0], QU, F0, BW, fine)
    assert fine[np.argmax(np.abs(s.s21[0]))] == pytest.approx(f_i, abs=1e3)


# --- a lossy Chebyshev filter --------------------------------------------------------------------


def chebyshev_g(order: int, return_loss_db: float) -> list[float]:
    """Low-pass prototype g-values g_0 … g_{N+1} (Matthaei, Young, Jones, eq. 4.05-2), from the ripple."""
    ripple_db = -10.0 * math.log10(1.0 - 10.0 ** (-return_loss_db / 10.0))
    beta = math.log(1.0 / math.tanh(ripple_db / (2.0 * DB_PER_NEPER)))
    gamma = math.sinh(beta / (2 * order))
    a = [math.sin((2 * k - 1) * math.pi / (2 * order)) for k in range(1, order + 1)]
    b = [gamma**2 + math.sin(k * math.pi / order) ** 2 for k in range(1, order + 1)]
    g = [1.0, 2.0 * a[0] / gamma]
    for k in range(2, order + 1):
        g.append(4.0 * a[k - 2] * a[k - 1] / (b[k - 2] * g[k - 1]))
    g.append(1.0 if order % 2 else 1.0 / math.tanh(beta / 4.0) ** 2)
    return g


def inline_filter(g: list[float]):
    """(M, m_S, m_L) of the inline filter of g-values: M_{i,i+1} = 1/√(g_i g_{i+1}), and port couplings
    m_S² = 1/(g_0 g_1), m_L² = 1/(g_N g_{N+1})."""
    n = len(g) - 2
    k = [1.0 / math.sqrt(g[i] * g[i + 1]) for i in range(1, n)]
    M = np.diag(k, 1) + np.diag(k, -1)
    m_s, m_l = np.zeros(n), np.zeros(n)
    m_s[0], m_l[-1] = 1.0 / math.sqrt(g[0] * g[1]), 1.0 / math.sqrt(g[n] * g[n + 1])
    return M, m_s, m_l


def test_hand_g_values_are_the_design_modules():
    from cftool.design import chebyshev_g_values

    np.testing.assert_allclose(chebyshev_g_values(6, 26.0), chebyshev_g(6, 26.0), rtol=1e-4)


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
def test_chebyshev_insertion_loss_at_f0_is_cohns(solver):
    """6 poles, 26 dB return loss, Qu 3000: at f0 the insertion loss is the dissipation
    4.343·Σg_i·f0/(BW·Qu) (Cohn 1959) plus the mismatch of the ripple peak that an even order has at
    λ = 0, −10·log10(1 − 10^(−2.6)) = 0.0109 dB: 0.496 + 0.011 dB."""
    order, rl = 6, 26.0
    g = chebyshev_g(order, rl)
    M, m_s, m_l = inline_filter(g)
    dissipation_db = (10.0 / math.log(10.0)) * sum(g[1 : order + 1]) * F0 / (BW * QU)
    mismatch_db = -10.0 * math.log10(1.0 - 10.0 ** (-rl / 10.0))
    assert dissipation_db == pytest.approx(0.4964, abs=1e-4) and mismatch_db == pytest.approx(0.01092, abs=1e-5)
    lossless = solver(M, m_s, m_l, np.inf, F0, BW, np.array([F0]))
    assert -20 * np.log10(abs(lossless.s21[0, 0])) == pytest.approx(mismatch_db, rel=1e-3)
    assert 20 * np.log10(abs(lossless.s11[0, 0])) == pytest.approx(-rl, abs=1e-3)
    lossy = solver(M, m_s, m_l, QU, F0, BW, np.array([F0]))
    insertion_loss_db = -20 * np.log10(abs(lossy.s21[0, 0]))
    assert insertion_loss_db == pytest.approx(dissipation_db + mismatch_db, rel=0.02)
    # Twice the loss (Qu / 2) about doubles the dissipation: the loss enters through g = f0/(BW·Qu).
    lossier = solver(M, m_s, m_l, QU / 2, F0, BW, np.array([F0]))
    assert -20 * np.log10(abs(lossier.s21[0, 0])) == pytest.approx(2 * dissipation_db + mismatch_db, rel=0.03)


# --- the drift of the non-tunables ------------------------------------------------------------------


def s11_dips_mhz(model: FilterModel, drift_mhz: float) -> np.ndarray:
    """Frequencies (MHz) of the local minima of |S11| in and near the passband of the nominal filter
    with every resonance drifted by ``drift_mhz``, each refined to 1e-6 MHz."""
    spec = model.spec
    nt = replace(model.nominal_non_tunables(1), drift_mhz=np.array([drift_mhz]))
    M, m_s, m_l, qu = model.assemble(model.parameters(np.zeros((1, model.n_screws))), nt)

    def s11_db(f_mhz):
        s = s_parameters(M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, np.atleast_1d(f_mhz) * 1e6)
        return 20 * np.log10(np.abs(s.s11[0]))

    lo, hi = spec.passband.start_mhz - 3, spec.passband.stop_mhz + 3
    grid = np.linspace(lo, hi, 2601)  # 0.01 MHz
    level = s11_db(grid)
    minima = np.flatnonzero((level[1:-1] < level[:-2]) & (level[1:-1] < level[2:])) + 1
    dips = []
    for i in minima:
        res = minimize_scalar(
            lambda f: float(s11_db(f)[0]), bounds=(grid[i - 1], grid[i + 1]), method="bounded", options={"xatol": 1e-6}
        )
        dips.append(res.x)
    return np.array(dips)


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_positive_drift_moves_the_response_up_in_frequency(name):
    """``drift_mhz = +1`` shifts every resonance up by 1 MHz (M_ii −= 2·Δf/BW): each S11 dip moves up
    by 1.00 ± 0.05 MHz (not exactly 1: dλ/df varies across the band by ±BW/(2·f0)); −1 moves them down."""
    model = FilterModel(resolve_spec(name))
    base = s11_dips_mhz(model, 0.0)
    assert len(base) == model.n_resonators  # one reflection zero per resonator (lossy: shallow dips)
    up, down = s11_dips_mhz(model, 1.0), s11_dips_mhz(model, -1.0)
    assert len(up) == len(down) == len(base)
    np.testing.assert_allclose(up - base, 1.0, atol=0.05)
    np.testing.assert_allclose(down - base, -1.0, atol=0.05)


# --- the numpy pole–residue solver ------------------------------------------------------------------


def random_filters(rng: np.random.Generator, batch: int, n: int, lossy: bool = True):
    """Inline, detuned, with second-neighbour cross couplings (M ``[B,N,N]``, m_S, m_L ``[B,N]``, Qu ``[B,N]``)."""
    M = np.zeros((batch, n, n))
    idx = np.arange(n)
    M[:, idx, idx] = rng.uniform(-0.5, 0.5, (batch, n))
    main = rng.uniform(0.4, 1.0, (batch, n - 1))
    M[:, idx[:-1], idx[1:]] = M[:, idx[1:], idx[:-1]] = main
    for i in range(n - 2):
        M[:, i, i + 2] = M[:, i + 2, i] = rng.uniform(-0.3, 0.3, batch)
    m_s, m_l = np.zeros((batch, n)), np.zeros((batch, n))
    m_s[:, 0] = rng.uniform(0.8, 1.3, batch)
    m_l[:, -1] = rng.uniform(0.8, 1.3, batch)
    qu = rng.uniform(500.0, 5000.0, (batch, n)) if lossy else np.full((batch, n), np.inf)
    return M, m_s, m_l, qu


FREQ = np.linspace(850e6, 950e6, 101)


@pytest.mark.parametrize("n", [2, 6, 8])
def test_numpy_solver_equals_the_per_frequency_loop(n):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(n), 10, n)
    got = s_parameters_numpy(M, m_s, m_l, qu, F0, BW, FREQ)
    want = s_parameters_loop(M, m_s, m_l, qu, F0, BW, FREQ)
    assert got.s11.shape == (10, FREQ.size)
    np.testing.assert_allclose(got.stacked(), want.stacked(), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(got.freq_hz, FREQ)
    lossless = s_parameters_numpy(*random_filters(np.random.default_rng(n), 4, n, lossy=False), F0, BW, FREQ)
    np.testing.assert_allclose(np.abs(lossless.s11) ** 2 + np.abs(lossless.s21) ** 2, 1.0, rtol=0, atol=1e-12)


def test_numpy_solver_in_chunks_and_its_fallback(monkeypatch):
    """A batch split over the thread pool's chunks, with one defective instance in the last chunk: only that
    instance is redone by the direct solve (its chunk-relative index turned into the batch index), and every
    instance equals the direct solve."""
    calls: list[int] = []
    original = circuit._direct_forms

    def spy(B, *args, **kwargs):
        calls.append(B.shape[0])
        return original(B, *args, **kwargs)

    monkeypatch.setattr(circuit, "_direct_forms", spy)
    monkeypatch.setattr(circuit, "FAST_CHUNK", 16)  # 100 instances: several chunks, whatever the pool's size
    M, m_s, m_l, qu = random_filters(np.random.default_rng(11), 100, 2, lossy=False)
    # B = [[−j·1.5, 0.5], [0.5, −j·0.5]]: a double eigenvalue with one eigenvector (no pole–residue form).
    M[97] = [[0.0, 0.5], [0.5, 0.0]]
    m_s[97], m_l[97] = [math.sqrt(1.5), 0.0], [0.0, math.sqrt(0.5)]
    lam = np.linspace(-3, 3, 61)  # includes λ = 0, where the defective pole sits
    freq = F0 * (lam * BW / F0 + np.sqrt((lam * BW / F0) ** 2 + 4)) / 2
    got = s_parameters_numpy(M, m_s, m_l, qu, F0, BW, freq)
    assert calls == [1]
    assert np.isfinite(got.stacked()).all()
    direct = s_parameters_direct(M, m_s, m_l, qu, F0, BW, freq)
    np.testing.assert_allclose(got.stacked(), direct.stacked(), rtol=0, atol=1e-9)
