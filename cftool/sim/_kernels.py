"""Compiled (numba) kernel of the fast path: eigendecomposition and pole–residue sums per instance.

LAPACK's ``zgeev`` costs ~30 µs on an 8×8 matrix, almost all of it call overhead, and that bounded the
numpy fast path. This kernel does the same mathematics inside one compiled loop over the batch
(``prange`` over both cores): unitary Hessenberg reduction, shifted QR iterations to the complex Schur
form ``H = Z·T·Zᴴ``, eigenvectors by back substitution on ``T``, then the residues of the four
quadratic forms and their pole–residue sums over frequency. Instances whose QR iteration does not
converge, or whose eigenvalues are ill-conditioned, are flagged for the direct solve.
"""

from __future__ import annotations

import os

import numpy as np

# numba's OpenMP layer shares libgomp with torch and resets torch's thread count on every parallel
# call (measured: a pinned 1-thread Dreamer update went back to 2 threads and ran 25x slower on a
# loaded machine). Its own work-queue layer leaves torch alone; a user's NUMBA_THREADING_LAYER wins.
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

from numba import njit, prange  # noqa: E402

_EPS = 2.220446049250313e-16
#: Reassociation and fused multiply-adds, but IEEE inf/nan semantics kept (the caller checks them).
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, fastmath=_FASTMATH)
def _schur_eig(A, V, mu):
    """Eigenvalues ``mu`` and unit eigenvectors (columns of ``V``) of the n×n complex ``A`` (overwritten).

    Returns False when the QR iteration did not converge.
    """
    n = A.shape[0]
    Z = np.zeros((n, n), dtype=np.complex128)
    for i in range(n):
        Z[i, i] = 1.0
    v = np.zeros(n, dtype=np.complex128)
    # 1. Householder reduction to upper Hessenberg form, A = Z·H·Zᴴ.
    for k in range(n - 2):
        norm = 0.0
        for i in range(k + 1, n):
            norm += A[i, k].real ** 2 + A[i, k].imag ** 2
        norm = np.sqrt(norm)
        if norm == 0.0:
            continue
        x0 = A[k + 1, k]
        phase = x0 / abs(x0) if abs(x0) > 0.0 else 1.0 + 0.0j
        alpha = -phase * norm
        vnorm = 0.0
        for i in range(k + 1, n):
            v[i] = A[i, k]
        v[k + 1] -= alpha
        for i in range(k + 1, n):
            vnorm += v[i].real ** 2 + v[i].imag ** 2
        vnorm = np.sqrt(vnorm)
        if vnorm == 0.0:
            continue
        for i in range(k + 1, n):
            v[i] /= vnorm
        for j in range(n):  # A ← (I − 2vvᴴ) A
            s = 0.0j
            for i in range(k + 1, n):
                s += np.conj(v[i]) * A[i, j]
            for i in range(k + 1, n):
                A[i, j] -= 2.0 * v[i] * s
        for i in range(n):  # A ← A (I − 2vvᴴ), Z ← Z (I − 2vvᴴ)
            s = 0.0j
            t = 0.0j
            for j in range(k + 1, n):
                s += A[i, j] * v[j]
                t += Z[i, j] * v[j]
            for j in range(k + 1, n):
                A[i, j] -= 2.0 * s * np.conj(v[j])
                Z[i, j] -= 2.0 * t * np.conj(v[j])
        for i in range(k + 2, n):
            A[i, k] = 0.0
    # 2. Single-shift QR with Wilkinson shifts and deflation → upper triangular T (in A).
    hi = n - 1
    iterations = 0
    while hi > 0:
        # Find the active block [lo, hi]: the first negligible subdiagonal entry above hi.
        lo = hi
        while lo > 0:
            if abs(A[lo, lo - 1]) <= _EPS * (abs(A[lo, lo]) + abs(A[lo - 1, lo - 1])):
                A[lo, lo - 1] = 0.0
                break
            lo -= 1
        if lo == hi:
            hi -= 1
            iterations = 0
            continue
        iterations += 1
        if iterations > 60:
            return False
        # Wilkinson shift: the eigenvalue of the trailing 2×2 closer to A[hi, hi].
        a, b, c, d = A[hi - 1, hi - 1], A[hi - 1, hi], A[hi, hi - 1], A[hi, hi]
        tr_half = 0.5 * (a + d)
        disc = np.sqrt(0.25 * (a - d) ** 2 + b * c)
        l1, l2 = tr_half + disc, tr_half - disc
        shift = l1 if abs(l1 - d) < abs(l2 - d) else l2
        if iterations % 11 == 0:  # exceptional shift against rare cycling
            shift = d + abs(c)
        # One implicit QR step on the block via Givens rotations (bulge chase).
        x = A[lo, lo] - shift
        y = A[lo + 1, lo]
        for k in range(lo, hi):
            r = np.sqrt(abs(x) ** 2 + abs(y) ** 2)
            if r == 0.0:
                cs, sn = 1.0 + 0.0j, 0.0j
            else:
                cs, sn = x / r, y / r
            # rows k, k+1 ← Gᴴ rows, with G = [[cs, -conj(sn)], [sn, conj(cs)]]
            for j in range(max(lo, k - 1), n):
                t1, t2 = A[k, j], A[k + 1, j]
                A[k, j] = np.conj(cs) * t1 + np.conj(sn) * t2
                A[k + 1, j] = -sn * t1 + cs * t2
            # columns k, k+1 ← columns · G
            top = min(k + 2, hi)
            for i in range(0, top + 1):
                t1, t2 = A[i, k], A[i, k + 1]
                A[i, k] = t1 * cs + t2 * sn
                A[i, k + 1] = -t1 * np.conj(sn) + t2 * np.conj(cs)
            for i in range(n):
                t1, t2 = Z[i, k], Z[i, k + 1]
                Z[i, k] = t1 * cs + t2 * sn
                Z[i, k + 1] = -t1 * np.conj(sn) + t2 * np.conj(cs)
            if k < hi - 1:
                x = A[k + 1, k]
                y = A[k + 2, k]
    # 3. Eigenvectors of T by back substitution, then V = Z·Y, unit 2-norm columns.
    tnorm = 0.0
    for i in range(n):
        for j in range(i, n):
            tnorm = max(tnorm, abs(A[i, j]))
    small = _EPS * max(tnorm, 1e-300)
    y = np.zeros(n, dtype=np.complex128)
    for k in range(n):
        mu[k] = A[k, k]
        for i in range(n):
            y[i] = 0.0
        y[k] = 1.0
        for j in range(k - 1, -1, -1):
            s = 0.0j
            for l in range(j + 1, k + 1):
                s += A[j, l] * y[l]
            den = A[j, j] - mu[k]
            if abs(den) < small:
                den = small
            y[j] = -s / den
        norm = 0.0
        for i in range(n):
            s = 0.0j
            for l in range(k + 1):
                s += Z[i, l] * y[l]
            V[i, k] = s
            norm += s.real ** 2 + s.imag ** 2
        norm = np.sqrt(norm)
        for i in range(n):
            V[i, k] /= norm
    return True


@njit(cache=True, fastmath=_FASTMATH)
def _instance(b, B, m_s, m_l, lam, out, condition):
    """S-parameters of instance ``b`` into ``out[:, b]``; its eigenvalue condition into ``condition[b]``."""
    n = B.shape[1]
    n_freq = lam.shape[0]
    A = B[b].copy()
    V = np.empty((n, n), dtype=np.complex128)
    mu = np.empty(n, dtype=np.complex128)
    if not _schur_eig(A, V, mu):
        condition[b] = np.inf
        return
    # Complex symmetric B: V⁻¹ = diag(1/(v_kᵀ v_k))·Vᵀ; residues of m_aᵀ (λ + B)⁻¹ m_b.
    r = np.empty((n, 3), dtype=np.complex128)  # columns: S11, S21 (= S12), S22
    worst = 0.0
    for k in range(n):
        ps = 0.0j
        pl = 0.0j
        vv = 0.0j
        for i in range(n):
            ps += V[i, k] * m_s[b, i]
            pl += V[i, k] * m_l[b, i]
            vv += V[i, k] * V[i, k]
        if abs(vv) == 0.0:
            condition[b] = np.inf
            return
        worst = max(worst, 1.0 / abs(vv))
        r[k, 0] = ps * ps / vv
        r[k, 1] = ps * pl / vv
        r[k, 2] = pl * pl / vv
    # Nearly equal eigenvalues: each may be well-conditioned while their eigenvectors are not
    # complex-orthogonal, and then V⁻¹ ≠ diag(1/vᵀv)·Vᵀ. Flag any pair with |v_iᵀ v_j| above 1e-8.
    for i in range(n):
        for j in range(i + 1, n):
            vij = 0.0j
            for l in range(n):
                vij += V[l, i] * V[l, j]
            if abs(vij) > 1e-8:
                condition[b] = np.inf
                return
    condition[b] = worst
    for f in range(n_freq):
        q0 = 0.0j
        q1 = 0.0j
        q2 = 0.0j
        for k in range(n):
            zr = lam[f] + mu[k].real
            zi = mu[k].imag
            scale = 1.0 / (zr * zr + zi * zi)
            h = complex(zr * scale, -zi * scale)  # 1/(λ + μ_k) without a complex division
            q0 += r[k, 0] * h
            q1 += r[k, 1] * h
            q2 += r[k, 2] * h
        out[0, b, f] = 1.0 + 2j * q0
        out[1, b, f] = -2j * q1  # S12 = S21: B is complex symmetric (reciprocal network)
        out[2, b, f] = -2j * q1
        out[3, b, f] = 1.0 + 2j * q2


@njit(parallel=True, cache=True, fastmath=_FASTMATH)
def _batch_parallel(B, m_s, m_l, lam, out, condition):
    for b in prange(B.shape[0]):
        _instance(b, B, m_s, m_l, lam, out, condition)


@njit(cache=True, fastmath=_FASTMATH)
def _batch_serial(B, m_s, m_l, lam, out, condition):
    for b in range(B.shape[0]):
        _instance(b, B, m_s, m_l, lam, out, condition)


#: Below this batch size the serial loop wins: starting the worker threads costs more than it saves.
PARALLEL_MIN_BATCH = 32


def pole_residue_batch(B, m_s, m_l, lam, out, condition) -> None:
    """Fill ``out`` ``[4, batch, F]`` with (S11, S12, S21, S22) of every instance of ``B`` ``[batch, N, N]``.

    ``condition[b]`` receives the worst eigenvalue condition number (``inf`` when the QR iteration
    failed); the caller redoes instances above its limit with the direct solve.
    """
    kernel = _batch_parallel if B.shape[0] >= PARALLEL_MIN_BATCH else _batch_serial
    kernel(B, m_s, m_l, lam, out, condition)
