"""Coupling-matrix circuit model: S-parameters of coupled-resonator filters.

The standard N+2 coupling-matrix model (Cameron, Kudsia, Mansour) with the source and load nodes
eliminated. For a filter with N resonators, normalised to centre frequency ``f0`` and bandwidth ``bw``::

    λ(f) = (f0/bw)·(f/f0 − f0/f)
    g_i  = f0/(bw·Qu_i)
    B    = M − j·diag(g) − j·(m_S m_Sᵀ + m_L m_Lᵀ)          (complex symmetric, frequency independent)
    A(λ) = λ·I + B
    S11 = 1 + 2j·m_Sᵀ A⁻¹ m_S     S22 = 1 + 2j·m_Lᵀ A⁻¹ m_L
    S21 = −2j·m_Lᵀ A⁻¹ m_S        S12 = −2j·m_Sᵀ A⁻¹ m_L

Three solvers with the same signature:

* :func:`s_parameters` (fast path): one eigendecomposition ``B = V·diag(μ)·V⁻¹`` per instance turns
  every S-parameter into a pole–residue sum ``c + Σ_k r_k/(λ + μ_k)``: O(N³) per instance plus O(N)
  per frequency point, in a compiled kernel (:mod:`cftool.sim.eigensolver`; eight instances at a time
  in SIMD lanes, smaller remainders one by one). Instances whose eigenvalues are ill-conditioned
  (near-defective B) fall back to the direct solve.
* :func:`s_parameters_numpy`: the same method on numpy's batched LAPACK ``eig`` (the kernel's baseline).
* :func:`s_parameters_direct`: one batched linear solve per (instance, frequency).
* :func:`s_parameters_loop`: a Python loop of per-frequency solves; the reference the tests and the
  benchmark compare against.
"""

from __future__ import annotations

import numpy as np

from cftool.sim.network import SParameters

#: Instances whose worst eigenvalue condition number exceeds this use the direct solve instead; the
#: fast path's error grows with its square, and sampled environment instances stay below ~30.
EIG_CONDITION_LIMIT = 1e3


def lowpass_frequency(freq_hz: np.ndarray, f0_hz: float, bw_hz: float) -> np.ndarray:
    """Normalised low-pass frequency λ(f) = (f0/bw)(f/f0 − f0/f), shape ``[freq]``."""
    freq_hz = np.asarray(freq_hz, dtype=float)
    return (f0_hz / bw_hz) * (freq_hz / f0_hz - f0_hz / freq_hz)


def _prepare(M, m_s, m_l, qu, f0_hz, bw_hz):
    """Broadcast the inputs to a batch and build the frequency-independent matrix B ``[batch, N, N]``."""
    M = np.asarray(M, dtype=float)
    if M.ndim == 2:
        M = M[None]
    batch, n, _ = M.shape
    m_s = np.broadcast_to(np.asarray(m_s, dtype=float), (batch, n))
    m_l = np.broadcast_to(np.asarray(m_l, dtype=float), (batch, n))
    qu = np.broadcast_to(np.asarray(qu, dtype=float), (batch, n))
    loss = f0_hz / (bw_hz * qu)  # 0 where Qu = inf
    B = M.astype(complex)
    B -= 1j * (m_s[:, :, None] * m_s[:, None, :] + m_l[:, :, None] * m_l[:, None, :])
    idx = np.arange(n)
    B[:, idx, idx] -= 1j * loss
    return B, m_s, m_l


def prepare(M, m_s, m_l, qu, f0_hz: float, bw_hz: float):
    """(B ``[batch, N, N]``, m_S, m_L ``[batch, N]``), C-contiguous, as the compiled kernels take them."""
    B, m_s, m_l = _prepare(M, m_s, m_l, qu, f0_hz, bw_hz)
    return np.ascontiguousarray(B), np.ascontiguousarray(m_s), np.ascontiguousarray(m_l)


def direct_from_prepared(B, m_s, m_l, lam) -> np.ndarray:
    """(S11, S12, S21, S22) ``[4, batch, F]`` of prepared instances by the direct solve (the fallback)."""
    return _forms_to_s(_direct_forms(B, m_s, m_l, lam))


#: Factor and offset that turn the quadratic forms q_ab = m_aᵀ A⁻¹ m_b into (S11, S12, S21, S22).
_FORM_SCALE = np.array([2j, -2j, -2j, 2j])[:, None, None]
_FORM_OFFSET = np.array([1.0, 0.0, 0.0, 1.0])[:, None, None]


def _to_sparameters(freq_hz, stacked: np.ndarray) -> SParameters:
    """Wrap a ``[4, batch, freq]`` array (S11, S12, S21, S22) as :class:`SParameters` (views, no copies)."""
    return SParameters(np.asarray(freq_hz, dtype=float), stacked[0], stacked[1], stacked[2], stacked[3])


def _forms_to_s(forms: np.ndarray) -> np.ndarray:
    """``[4, batch, freq]`` quadratic forms → S-parameters in the same layout."""
    return forms * _FORM_SCALE + _FORM_OFFSET


def _direct_forms(B, m_s, m_l, lam, chunk: int = 64):
    """Quadratic forms by batched direct solves, chunked over the batch to bound memory."""
    batch, n, _ = B.shape
    out = np.empty((4, batch, lam.size), dtype=complex)
    eye = np.eye(n)
    rhs_all = np.stack([m_s, m_l], axis=-1).astype(complex)  # [batch, N, 2]
    for start in range(0, batch, chunk):
        sl = slice(start, start + chunk)
        A = B[sl, None, :, :] + lam[None, :, None, None] * eye  # [b, F, N, N]
        rhs = np.broadcast_to(rhs_all[sl, None], (A.shape[0], lam.size, n, 2))
        x = np.linalg.solve(A, rhs)  # [b, F, N, 2]: A⁻¹ m_S, A⁻¹ m_L
        ms, ml = m_s[sl, None, :], m_l[sl, None, :]
        out[0, sl] = np.einsum("bfn,bfn->bf", ms, x[..., 0])
        out[1, sl] = np.einsum("bfn,bfn->bf", ms, x[..., 1])
        out[2, sl] = np.einsum("bfn,bfn->bf", ml, x[..., 0])
        out[3, sl] = np.einsum("bfn,bfn->bf", ml, x[..., 1])
    return out


def _pole_residue_chunk(B, ports, lam):
    """Quadratic forms of one chunk by eigendecomposition; also returns the eigenvalue condition.

    For complex symmetric B the left eigenvectors are the transposed right ones, so
    V⁻¹ = diag(1/(v_kᵀ v_k))·Vᵀ and no inverse is needed; 1/|v_kᵀ v_k| (unit-norm v_k) is the
    condition number of eigenvalue k, which flags near-defective instances.
    """
    mu, V = np.linalg.eig(B)  # [b, N], [b, N, N]; columns of V have unit 2-norm
    proj = np.einsum("bnk,bnp->bkp", V, ports)  # v_kᵀ m_p, [b, N, 2]
    norm = np.einsum("bnk,bnk->bk", V, V)  # v_kᵀ v_k
    with np.errstate(divide="ignore", invalid="ignore"):
        source = proj[..., 0] / norm
        residues = np.stack(
            [proj[..., 0] * source, source * proj[..., 1], source * proj[..., 1], proj[..., 1] ** 2 / norm],
            axis=-1,
        )  # [b, N, 4] in (S11, S12, S21, S22) order
        condition = np.max(1.0 / np.abs(norm), axis=1)
        # Nearly equal eigenvalues: eigenvectors that are not complex-orthogonal break V⁻¹ = diag·Vᵀ.
        gram = np.abs(np.einsum("bnk,bnl->bkl", V, V))
        gram[:, np.arange(V.shape[1]), np.arange(V.shape[1])] = 0.0
        condition[gram.max(axis=(1, 2)) > 1e-8] = np.inf
    h = np.reciprocal(lam[None, :, None] + mu[:, None, :])  # [b, F, N]
    return np.moveaxis(h @ residues, -1, 0), condition  # [4, b, F], [b]


_POOL = None


def _thread_pool():
    """A small shared pool: LAPACK and large numpy kernels release the GIL, so chunks run in parallel."""
    global _POOL
    if _POOL is None:
        import os
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1)), thread_name_prefix="cftool-sim")
    return _POOL


#: Largest chunk of the fast path: small enough for the [chunk, freq, N] temporaries to stay in
#: cache, large enough to amortise numpy's per-call overhead (measured best at 128–256).
FAST_CHUNK = 256


def _redo_direct(out: np.ndarray, bad: np.ndarray, B, m_s, m_l, lam) -> None:
    """Overwrite the instances ``bad`` of ``out`` ``[4, batch, F]`` with the direct solve (the fallback)."""
    if bad.size:
        out[:, bad] = direct_from_prepared(B[bad], m_s[bad], m_l[bad], lam)


def s_parameters(M, m_s, m_l, qu, f0_hz: float, bw_hz: float, freq_hz) -> SParameters:
    """S-parameters by eigendecomposition and pole–residue sums (the fast path, compiled).

    Args:
        M: coupling matrix, real symmetric, ``[batch, N, N]`` or ``[N, N]`` (normalised units).
        m_s, m_l: source / load coupling vectors, ``[batch, N]`` or ``[N]``.
        qu: unloaded Q per resonator, ``[batch, N]``, ``[N]`` or scalar; ``inf`` for lossless.
        f0_hz, bw_hz: centre frequency and bandwidth the matrix is normalised to, in Hz.
        freq_hz: frequency grid ``[freq]`` in Hz.

    Returns:
        :class:`SParameters` with ``[batch, freq]`` complex arrays.
    """
    from cftool.sim.eigensolver import pole_residue_batch

    B, m_s, m_l = prepare(M, m_s, m_l, qu, f0_hz, bw_hz)
    lam = lowpass_frequency(freq_hz, f0_hz, bw_hz)
    out = np.empty((4, B.shape[0], lam.size), dtype=complex)
    condition = np.empty(B.shape[0])
    pole_residue_batch(B, m_s, m_l, lam, out, condition)
    bad = np.flatnonzero(~(condition <= EIG_CONDITION_LIMIT) | ~np.isfinite(out).all(axis=(0, 2)))
    _redo_direct(out, bad, B, m_s, m_l, lam)
    return _to_sparameters(freq_hz, out)


def s_parameters_numpy(M, m_s, m_l, qu, f0_hz: float, bw_hz: float, freq_hz) -> SParameters:
    """The same pole–residue method as :func:`s_parameters` with numpy's (LAPACK) batched ``eig``.

    Kept as the reference the compiled kernel is measured against (``benchmarks/simulator.py``);
    same arguments and result as :func:`s_parameters`.
    """
    B, m_s, m_l = _prepare(M, m_s, m_l, qu, f0_hz, bw_hz)
    lam = lowpass_frequency(freq_hz, f0_hz, bw_hz)
    ports = np.stack([m_s, m_l], axis=-1).astype(complex)
    out = np.empty((4, B.shape[0], lam.size), dtype=complex)
    # Equal chunks, a multiple of the pool's workers, so both cores finish together.
    batch = B.shape[0]
    workers = _thread_pool()._max_workers if batch >= 2 * 32 else 1
    n_chunks = workers * max(1, -(-batch // (FAST_CHUNK * workers)))
    size = -(-batch // n_chunks)
    starts = range(0, batch, size)

    def work(start: int) -> np.ndarray:
        sl = slice(start, start + size)
        forms, condition = _pole_residue_chunk(B[sl], ports[sl], lam)
        out[:, sl] = _forms_to_s(forms)
        ok = np.isfinite(condition) & (condition <= EIG_CONDITION_LIMIT) & np.isfinite(forms).all(axis=(0, 2))
        return start + np.flatnonzero(~ok)

    pool = _thread_pool() if len(starts) > 1 else None
    bad = np.concatenate(list(pool.map(work, starts)) if pool else [work(0)])
    _redo_direct(out, bad, B, m_s, m_l, lam)
    return _to_sparameters(freq_hz, out)


def s_parameters_direct(M, m_s, m_l, qu, f0_hz: float, bw_hz: float, freq_hz) -> SParameters:
    """S-parameters by one batched linear solve per frequency point (same arguments as :func:`s_parameters`)."""
    B, m_s, m_l = _prepare(M, m_s, m_l, qu, f0_hz, bw_hz)
    lam = lowpass_frequency(freq_hz, f0_hz, bw_hz)
    return _to_sparameters(freq_hz, _forms_to_s(_direct_forms(B, m_s, m_l, lam)))


def s_parameters_loop(M, m_s, m_l, qu, f0_hz: float, bw_hz: float, freq_hz) -> SParameters:
    """Reference: a Python loop of per-frequency solves (slow; same arguments as :func:`s_parameters`)."""
    B, m_s, m_l = _prepare(M, m_s, m_l, qu, f0_hz, bw_hz)
    lam = lowpass_frequency(freq_hz, f0_hz, bw_hz)
    batch, n, _ = B.shape
    forms = np.empty((4, batch, lam.size), dtype=complex)
    eye = np.eye(n)
    for b in range(batch):
        rhs = np.stack([m_s[b], m_l[b]], axis=-1)
        for f, lam_f in enumerate(lam):
            x = np.linalg.solve(B[b] + lam_f * eye, rhs)
            forms[:, b, f] = [m_s[b] @ x[:, 0], m_s[b] @ x[:, 1], m_l[b] @ x[:, 0], m_l[b] @ x[:, 1]]
    return _to_sparameters(freq_hz, _forms_to_s(forms))
