"""The circuit model's invariants: reciprocity, losslessness/passivity, Chebyshev equiripple,
transmission-zero placement, agreement of the three solvers (and the fast path's fallback), shapes,
and the Touchstone round trip."""

from __future__ import annotations

import numpy as np
import pytest

import cftool.sim.circuit as circuit
from cftool.design import chebyshev_g_values, chebyshev_prototype, lambda_to_mhz, transmission_zeros
from cftool.sim import SParameters, lowpass_frequency, s_parameters, s_parameters_direct, s_parameters_loop
from cftool.sim.filter import FilterModel
from cftool.spec import resolve_spec

F0, BW = 900e6, 20e6  # a 6p2z-like normalisation: 890–910 MHz passband
FREQ = np.linspace(850e6, 950e6, 101)
SOLVERS = [s_parameters, s_parameters_direct, s_parameters_loop]


def random_filters(rng: np.random.Generator, batch: int, n: int, lossy: bool = True):
    """Random but filter-like instances: a detuned inline main line plus random cross couplings.

    Returns (M ``[B, N, N]``, m_S ``[B, N]``, m_L ``[B, N]``, Qu ``[B, N]``).
    """
    M = np.zeros((batch, n, n))
    idx = np.arange(n)
    M[:, idx, idx] = rng.uniform(-0.5, 0.5, (batch, n))
    main = rng.uniform(0.4, 1.0, (batch, n - 1))
    M[:, idx[:-1], idx[1:]] = main
    M[:, idx[:-1] + 1, idx[:-1]] = main
    for i in range(n - 2):  # every second-neighbour coupling, like triplets and parasitics
        c = rng.uniform(-0.3, 0.3, batch)
        M[:, i, i + 2] = M[:, i + 2, i] = c
    m_s = np.zeros((batch, n))
    m_l = np.zeros((batch, n))
    m_s[:, 0] = rng.uniform(0.8, 1.3, batch)
    m_l[:, -1] = rng.uniform(0.8, 1.3, batch)
    qu = rng.uniform(500.0, 5000.0, (batch, n)) if lossy else np.full((batch, n), np.inf)
    return M, m_s, m_l, qu


def prototype_matrices(order: int, return_loss_db: float):
    """The all-pole Chebyshev prototype as (M, m_S, m_L)."""
    k, ms, ml = chebyshev_prototype(order, return_loss_db)
    M = np.diag(k, 1) + np.diag(k, -1)
    m_s, m_l = np.zeros(order), np.zeros(order)
    m_s[0], m_l[-1] = ms, ml
    return M, m_s, m_l


def freq_of_lambda(lam: np.ndarray) -> np.ndarray:
    return lambda_to_mhz(lam, F0, BW) * 1e6


# --- invariants ------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
@pytest.mark.parametrize("n", [3, 6, 8])
def test_reciprocity(solver, n):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(n), 6, n)
    s = solver(M, m_s, m_l, qu, F0, BW, FREQ)
    np.testing.assert_allclose(s.s12, s.s21, rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
@pytest.mark.parametrize("n", [3, 6, 8])
def test_lossless_network_is_unitary(solver, n):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(10 + n), 6, n, lossy=False)
    s = solver(M, m_s, m_l, qu, F0, BW, FREQ)
    np.testing.assert_allclose(np.abs(s.s11) ** 2 + np.abs(s.s21) ** 2, 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.abs(s.s22) ** 2 + np.abs(s.s12) ** 2, 1.0, rtol=0, atol=1e-12)
    # Columns orthogonal too (SᴴS = I), not only unit norm.
    np.testing.assert_allclose(np.conj(s.s11) * s.s12 + np.conj(s.s21) * s.s22, 0.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
def test_lossy_network_is_passive(solver):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(3), 20, 6)
    s = solver(M, m_s, m_l, qu, F0, BW, FREQ)
    S = s.stacked().reshape(*s.s11.shape, 2, 2)  # [B, F, 2, 2] as [[S11, S12], [S21, S22]]
    dissipation = np.eye(2) - np.conj(np.swapaxes(S, -1, -2)) @ S  # I − SᴴS, positive semidefinite
    assert np.linalg.eigvalsh(dissipation).min() >= -1e-12
    assert (np.abs(s.s11) ** 2 + np.abs(s.s21) ** 2).max() < 1.0
    # And it does dissipate: in the passband of a loaded filter the loss is clearly non-zero.
    assert (1.0 - np.abs(s.s11) ** 2 - np.abs(s.s21) ** 2).max() > 1e-4


# --- Chebyshev prototype ----------------------------------------------------------------------


def test_chebyshev_g_values_match_tables():
    """Matthaei–Young–Jones, 0.1 dB ripple (return loss 16.426 dB)."""
    rl = -10.0 * np.log10(1.0 - 10.0 ** (-0.1 / 10.0))
    np.testing.assert_allclose(chebyshev_g_values(3, rl), [1.0, 1.0316, 1.1474, 1.0316, 1.0], atol=6e-5)
    np.testing.assert_allclose(chebyshev_g_values(4, rl), [1.0, 1.1088, 1.3062, 1.7704, 0.8181, 1.3554], atol=6e-5)


@pytest.mark.parametrize("order", [3, 4, 5, 6, 8])
@pytest.mark.parametrize("return_loss_db", [20.0, 26.0])
def test_chebyshev_prototype_is_equiripple(order, return_loss_db):
    M, m_s, m_l = prototype_matrices(order, return_loss_db)
    lam = np.linspace(-1.0, 1.0, 40001)
    s11 = s_parameters(M, m_s, m_l, np.inf, F0, BW, freq_of_lambda(lam)).db("S11")[0]
    # Every ripple peak, band edges included, sits at the design level.
    peaks = np.flatnonzero((s11[1:-1] > s11[:-2]) & (s11[1:-1] >= s11[2:])) + 1
    levels = np.concatenate([[s11[0]], s11[peaks], [s11[-1]]])
    assert len(peaks) == order - 1
    np.testing.assert_allclose(levels, -return_loss_db, atol=0.01)
    assert s11.max() <= -return_loss_db + 0.01
    # N reflection zeros in between, and beyond the band edges the return loss only gets worse.
    dips = np.flatnonzero((s11[1:-1] < s11[:-2]) & (s11[1:-1] <= s11[2:])) + 1
    assert len(dips) == order and s11[dips].max() < -50.0
    outside = s_parameters(M, m_s, m_l, np.inf, F0, BW, freq_of_lambda(np.array([-1.05, 1.05]))).db("S11")[0]
    assert (outside > -return_loss_db).all()


# --- transmission zeros -------------------------------------------------------------------------


def test_triplet_zero_is_where_the_cofactor_vanishes():
    """Triplet 1-2-3 with cross coupling 1-3, ports at 1 and 3: S21 ∝ cofactor C13 = M12·M23 − M13(λ + M22),
    so the single finite zero is at λ_z = M12·M23/M13 − M22."""
    M12, M23, M13, M22 = 0.9, 0.7, 0.35, -0.25
    M = np.array([[0.1, M12, M13], [M12, M22, M23], [M13, M23, -0.05]])
    m_s, m_l = np.array([1.1, 0, 0]), np.array([0, 0, 1.05])
    lam_z = M12 * M23 / M13 - M22
    f_z = freq_of_lambda(np.array([lam_z]))
    assert np.abs(s_parameters(M, m_s, m_l, np.inf, F0, BW, f_z).s21[0, 0]) < 1e-12
    # A wrong sign convention (e.g. λ − M) or a wrong cofactor would move the zero: check around it.
    near = freq_of_lambda(lam_z + np.array([-0.05, 0.05]))
    assert (np.abs(s_parameters(M, m_s, m_l, np.inf, F0, BW, near).s21[0]) > 1e-3).all()
    np.testing.assert_allclose(transmission_zeros(M, 0, 2), [lam_z], atol=1e-12)
    # With loss the zero becomes a notch (numerator zero at λ_z + jδ): its minimum on a 10 kHz
    # grid is within one grid step.
    grid = np.linspace(f_z[0] - 2e6, f_z[0] + 2e6, 401)
    s21 = np.abs(s_parameters(M, m_s, m_l, 3000.0, F0, BW, grid).s21[0])
    assert abs(grid[np.argmin(s21)] - f_z[0]) <= grid[1] - grid[0]


def test_quadruplet_zero_pair():
    """Synchronous quadruplet with cross coupling 1-4 of the opposite sign: a real pair at
    λ² = M23² − M12·M23·M34/M14."""
    M12, M23, M34, M14 = 0.9, 0.7, 0.8, -0.15
    M = np.zeros((4, 4))
    for (i, j), v in {(0, 1): M12, (1, 2): M23, (2, 3): M34, (0, 3): M14}.items():
        M[i, j] = M[j, i] = v
    lam_z = np.sqrt(M23**2 - M12 * M23 * M34 / M14)
    m_s, m_l = np.array([1.1, 0, 0, 0]), np.array([0, 0, 0, 1.1])
    s21 = s_parameters(M, m_s, m_l, np.inf, F0, BW, freq_of_lambda(np.array([-lam_z, lam_z]))).s21[0]
    assert np.abs(s21).max() < 1e-12
    np.testing.assert_allclose(transmission_zeros(M, 0, 3).real, [-lam_z, lam_z], atol=1e-12)


def test_cascaded_triplets_of_the_6p2z_nominal():
    """Each triplet of the stored 6p2z nominal contributes its own zero, M_ab·M_bc/M_ac − M_bb."""
    spec = resolve_spec("6p2z")
    M, m_s, m_l = spec.nominal_matrices()
    expected = np.sort([M[0, 1] * M[1, 2] / M[0, 2] - M[1, 1], M[3, 4] * M[4, 5] / M[3, 5] - M[4, 4]])
    assert expected[0] < -1.0 < 1.0 < expected[1]  # one below, one above the passband
    np.testing.assert_allclose(np.sort(transmission_zeros(M, 0, 5).real), expected, atol=1e-10)
    f_z = lambda_to_mhz(expected, spec.f0_hz, spec.bw_hz) * 1e6
    assert np.abs(s_parameters(M, m_s, m_l, np.inf, spec.f0_hz, spec.bw_hz, f_z).s21).max() < 1e-12


# --- solver agreement and the fallback -------------------------------------------------------------


@pytest.mark.parametrize("n", [2, 6, 8])
@pytest.mark.parametrize("lossy", [True, False])
def test_fast_path_matches_direct_and_loop(n, lossy):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(100 + n + lossy), 40, n, lossy)
    fast = s_parameters(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    direct = s_parameters_direct(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    np.testing.assert_allclose(fast, direct, rtol=0, atol=1e-9)
    loop = s_parameters_loop(M[:8], m_s[:8], m_l[:8], qu[:8], F0, BW, FREQ).stacked()
    np.testing.assert_allclose(fast[:8], loop, rtol=0, atol=1e-9)
    np.testing.assert_allclose(direct[:8], loop, rtol=0, atol=1e-12)


def test_fast_path_on_a_large_batch_uses_the_parallel_kernel():
    """Batches above the kernel's serial limit (and above one chunk) give the same answers."""
    M, m_s, m_l, qu = random_filters(np.random.default_rng(7), 600, 8)
    fast = s_parameters(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    direct = s_parameters_direct(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    np.testing.assert_allclose(fast, direct, rtol=0, atol=1e-9)


def defective_instance(perturbation: float = 0.0):
    """Two resonators whose B = [[−j·s², m], [m, −j·l²]] is defective for m = |s² − l²|/2.

    Its eigenvalues coincide and it has one eigenvector: the pole–residue form does not exist
    (v_kᵀ v_k = 0); ``perturbation`` moves it slightly off, to a near-defective, ill-conditioned B.
    """
    s2, l2 = 1.5, 0.5
    m = abs(s2 - l2) / 2 + perturbation
    M = np.array([[0.0, m], [m, 0.0]])
    return M, np.array([np.sqrt(s2), 0.0]), np.array([0.0, np.sqrt(l2)])


@pytest.fixture
def direct_spy(monkeypatch):
    """Records the batch size of every fallback call of the fast path."""
    calls: list[int] = []
    original = circuit._direct_forms

    def spy(B, m_s, m_l, lam, *args, **kwargs):
        calls.append(B.shape[0])
        return original(B, m_s, m_l, lam, *args, **kwargs)

    monkeypatch.setattr(circuit, "_direct_forms", spy)
    return calls


@pytest.mark.parametrize("perturbation", [0.0, 1e-14, 1e-13])  # eigenvalue condition 4e7, 5e6, 1.6e6
def test_near_defective_instance_falls_back_to_the_direct_solve(direct_spy, perturbation):
    rng = np.random.default_rng(5)
    good, m_s_good, m_l_good, _ = random_filters(rng, 2, 2, lossy=False)
    bad, m_s_bad, m_l_bad = defective_instance(perturbation)
    M = np.stack([good[0], bad, good[1]])
    m_s = np.stack([m_s_good[0], m_s_bad, m_s_good[1]])
    m_l = np.stack([m_l_good[0], m_l_bad, m_l_good[1]])
    lam = np.linspace(-3, 3, 61)  # includes λ = 0, where the defective pole sits (μ = −j)
    freq = freq_of_lambda(lam)
    fast = s_parameters(M, m_s, m_l, np.inf, F0, BW, freq)
    assert direct_spy == [1]  # exactly the defective instance was redone
    loop = s_parameters_loop(M, m_s, m_l, np.inf, F0, BW, freq)
    np.testing.assert_allclose(fast.stacked(), loop.stacked(), rtol=0, atol=1e-9)
    assert np.isfinite(fast.stacked()).all()


def test_ill_conditioned_instance_is_accurate():
    """Condition 5e5: the pole–residue error would be ~eps·cond² ≈ 1e-4, so it must take the direct solve."""
    M, m_s, m_l = defective_instance(1e-12)  # eigenvalue condition 5e5
    freq = freq_of_lambda(np.linspace(-3, 3, 61))
    fast = s_parameters(M, m_s, m_l, np.inf, F0, BW, freq)
    loop = s_parameters_loop(M, m_s, m_l, np.inf, F0, BW, freq)
    np.testing.assert_allclose(fast.stacked(), loop.stacked(), rtol=0, atol=1e-9)


def test_condition_limit_sends_everything_to_the_fallback(monkeypatch, direct_spy):
    """Every condition number is ≥ 1: with the limit below 1 each instance takes the direct solve."""
    monkeypatch.setattr(circuit, "EIG_CONDITION_LIMIT", 0.5)
    M, m_s, m_l, qu = random_filters(np.random.default_rng(9), 12, 6)
    fast = s_parameters(M, m_s, m_l, qu, F0, BW, FREQ)
    assert direct_spy == [12]
    np.testing.assert_allclose(
        fast.stacked(), s_parameters_loop(M, m_s, m_l, qu, F0, BW, FREQ).stacked(), rtol=0, atol=1e-12
    )


def test_well_conditioned_batches_do_not_fall_back(direct_spy):
    M, m_s, m_l, qu = random_filters(np.random.default_rng(4), 50, 8)
    s_parameters(M, m_s, m_l, qu, F0, BW, FREQ)
    assert direct_spy == []


def test_nearly_degenerate_eigenvalues():
    """Two almost decoupled identical halves: well-conditioned but nearly equal eigenvalues must fall back."""
    M = np.zeros((4, 4))
    M[0, 1] = M[1, 0] = M[2, 3] = M[3, 2] = 0.8
    M[1, 2] = M[2, 1] = 1e-12  # the halves [1, 2] and [3, 4] (mirrored ports) share their poles
    m_s, m_l = np.array([1.0, 0, 0, 0]), np.array([0, 0, 0, 1.0])
    fast = s_parameters(M, m_s, m_l, np.inf, F0, BW, FREQ)
    loop = s_parameters_loop(M, m_s, m_l, np.inf, F0, BW, FREQ)
    np.testing.assert_allclose(fast.stacked(), loop.stacked(), rtol=0, atol=1e-9)


# --- shapes ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS, ids=lambda f: f.__name__)
def test_batch_shapes(solver):
    n, freq = 6, FREQ[:17]
    M, m_s, m_l, qu = random_filters(np.random.default_rng(2), 5, n)
    s = solver(M, m_s, m_l, qu, F0, BW, freq)
    assert s.batch_size == 5
    for name in ("S11", "S12", "S21", "S22"):
        assert s.get(name).shape == (5, 17) and s.db(name).shape == (5, 17)
    assert s.stacked().shape == (5, 17, 4)
    # A single unbatched matrix keeps a batch axis of 1; Qu may be scalar, [N] or [B, N].
    single = solver(M[0], m_s[0], m_l[0], 2000.0, F0, BW, freq)
    assert single.s21.shape == (1, 17)
    per_resonator = solver(M[0], m_s[0], m_l[0], np.full(n, 2000.0), F0, BW, freq)
    np.testing.assert_allclose(single.stacked(), per_resonator.stacked(), atol=1e-14)
    broadcast_ports = solver(M, m_s[0], m_l[0], 2000.0, F0, BW, freq)
    assert broadcast_ports.s11.shape == (5, 17)
    # Selecting instances keeps the batch axis.
    assert s[2].s11.shape == (1, 17) and s[1:4].batch_size == 3
    np.testing.assert_array_equal(s[2].s21[0], s.s21[2])


def test_lowpass_frequency_maps_the_band_edges_to_plus_minus_one():
    spec = resolve_spec("8p4z")
    lam = lowpass_frequency(np.array([spec.passband.start_mhz, spec.passband.stop_mhz]) * 1e6, spec.f0_hz, spec.bw_hz)
    np.testing.assert_allclose(lam, [-1.0, 1.0], atol=1e-12)
    f = np.linspace(4600e6, 5200e6, 7)
    np.testing.assert_allclose(
        lambda_to_mhz(lowpass_frequency(f, spec.f0_hz, spec.bw_hz), spec.f0_hz, spec.bw_hz) * 1e6, f
    )


# --- Touchstone --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, points", [("6p2z", 101), ("8p4z", 121)])
def test_touchstone_round_trip(tmp_path, name, points):
    import skrf  # a hard dependency: missing, the suite fails here

    spec = resolve_spec(name)
    model = FilterModel(spec)
    offsets, nt = model.sample(np.random.default_rng(0), 3)
    s = model.response(offsets, nt)
    path = s.write_touchstone(tmp_path / f"{name}.s2p", index=1)
    assert path.is_file()
    network = skrf.Network(str(path))
    assert network.nports == 2 and len(network.f) == points
    np.testing.assert_allclose(network.f, spec.freq_hz(), rtol=1e-12)
    expected = s[1].stacked()[0]  # [F, 4] as S11, S12, S21, S22
    read = np.stack([network.s[:, 0, 0], network.s[:, 0, 1], network.s[:, 1, 0], network.s[:, 1, 1]], axis=-1)
    np.testing.assert_allclose(read, expected, rtol=0, atol=1e-9)


def test_touchstone_needs_the_s2p_suffix(tmp_path):
    spec = resolve_spec("6p2z")
    s = FilterModel(spec).nominal_response()
    assert isinstance(s, SParameters)
    with pytest.raises(ValueError, match="s2p"):
        s.write_touchstone(tmp_path / "filter.txt")


def test_kernel_split_over_threads_is_bit_identical(monkeypatch):
    """A batch split over 1, 2 or 3 threads (uneven chunks, the one-at-a-time tail included) gives
    the same bits; the thread count follows set_kernel_threads, then CFTOOL_SIM_THREADS."""
    from cftool.sim import _kernels

    M, m_s, m_l, qu = random_filters(np.random.default_rng(5), 4 * _kernels.PARALLEL_MIN_BATCH + 3, 6)
    results = []
    try:
        for threads in (1, 2, 3):
            _kernels.set_kernel_threads(threads)
            assert _kernels.kernel_threads() == threads
            results.append(s_parameters(M, m_s, m_l, qu, F0, BW, FREQ).stacked())
        _kernels.set_kernel_threads(None)
        monkeypatch.setenv("CFTOOL_SIM_THREADS", "3")
        assert _kernels.kernel_threads() == 3
        monkeypatch.setenv("CFTOOL_SIM_THREADS", "many")
        with pytest.warns(UserWarning, match="not a positive integer"):
            assert _kernels.kernel_threads() >= 1
        with pytest.raises(ValueError, match=">= 1"):
            _kernels.set_kernel_threads(0)
    finally:
        _kernels.set_kernel_threads(None)
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])


def test_parallel_kernel_leaves_torch_threads_alone():
    """numba's OpenMP layer would reset torch's thread count; the kernels split batches over Python
    threads instead."""
    import torch

    from cftool.sim._kernels import PARALLEL_MIN_BATCH

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        M, m_s, m_l, qu = random_filters(np.random.default_rng(3), 2 * PARALLEL_MIN_BATCH, 6)
        s_parameters(M, m_s, m_l, qu, F0, BW, FREQ)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


# --- the compiled kernels: batch independence and the counter-based normals -----------------------------


def test_fast_path_lanes_and_single_instances_agree():
    """Full groups of LANES instances take the SIMD kernel, the rest the one-at-a-time kernel: the
    same result to rounding, for an instance alone, in a full batch, or at any offset of a partial one."""
    from cftool.sim._kernels import LANES

    M, m_s, m_l, qu = random_filters(np.random.default_rng(12), 3 * LANES + 5, 8)
    full = s_parameters(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    alone = np.concatenate([s_parameters(M[i], m_s[i], m_l[i], qu[i], F0, BW, FREQ).stacked() for i in range(len(M))])
    np.testing.assert_allclose(alone, full, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(
        s_parameters(M[:LANES], m_s[:LANES], m_l[:LANES], qu[:LANES], F0, BW, FREQ).stacked(), full[:LANES]
    )
    shifted = s_parameters(M[3:20], m_s[3:20], m_l[3:20], qu[3:20], F0, BW, FREQ).stacked()
    np.testing.assert_allclose(shifted, full[3:20], rtol=0, atol=1e-11)
    direct = s_parameters_direct(M, m_s, m_l, qu, F0, BW, FREQ).stacked()
    np.testing.assert_allclose(full, direct, rtol=0, atol=1e-9)
    np.testing.assert_allclose(alone, direct, rtol=0, atol=1e-9)


def test_counter_based_normals():
    """Reproducible per (key, counter, stream), different across them, and standard normal."""
    from scipy import stats

    from cftool.sim._kernels import normals_batch

    def draw(keys, counters, stream, count):
        out = np.empty((len(keys), count))
        normals_batch(np.asarray(keys, dtype=np.uint64), np.asarray(counters, dtype=np.int64), stream, out)
        return out

    a = draw([7, 7, 8], [3, 4, 3], 0, 1001)
    np.testing.assert_array_equal(a, draw([7, 7, 8], [3, 4, 3], 0, 1001))
    np.testing.assert_array_equal(a[:, :10], draw([7, 7, 8], [3, 4, 3], 0, 10))  # a prefix of the same stream
    assert not np.array_equal(a[0], a[1]) and not np.array_equal(a[0], a[2])
    assert not np.array_equal(a[0], draw([7], [3], 1, 1001)[0])
    assert abs(np.corrcoef(a)[np.triu_indices(3, 1)]).max() < 0.15
    x = draw(np.arange(400) * 7919, np.zeros(400), 0, 5000).ravel()  # 2e6 normals
    n = x.size
    assert abs(x.mean()) < 5 / np.sqrt(n) and abs(x.var() - 1) < 5 * np.sqrt(2 / n)
    assert stats.kstest(x, "norm").pvalue > 1e-4
    for threshold in (1.0, 2.0, 3.0, 3.6541528853610088):  # the ziggurat's tail starts at 3.654
        p = 2 * stats.norm.sf(threshold)
        assert abs((np.abs(x) > threshold).sum() - n * p) < 5 * np.sqrt(n * p)
