"""The simulator's fast path (compiled): S-parameters by eigendecomposition and pole–residue sums.

LAPACK's ``zgeev`` costs ~30 µs on an 8×8 matrix, almost all of it call overhead; these kernels do the
mathematics inside compiled loops over the batch (split over the cores by
:func:`cftool.sim.threads.run_split`), :data:`~cftool.sim.jit.LANES` instances at a time: every inner
loop runs over the lanes in real arithmetic, so it compiles to SIMD instructions and one instance's
chains of dependent operations overlap with the others'. Per instance: a Householder reduction to
Hessenberg form ``B = Q·H·Qᴴ`` (the reflectors are kept, Q is never formed); the eigenvalues by
single-shift QR with Wilkinson shifts and deflation (eigenvalues only: no Schur vectors are
accumulated); each eigenvector by inverse iteration on ``H`` (LU of the Hessenberg ``H − μ·I`` with
adjacent-row pivoting, two solves) and ``v = Q·y``; the residues of the three quadratic forms; their
pole–residue sums over frequency (vectorised over the grid). Instances whose QR iteration does not
converge, whose eigenvalues are ill-conditioned or nearly degenerate, or whose sums are not finite are
flagged for the caller's direct solve. A lane's arithmetic is the same whatever the other lanes hold,
so a result does not depend on the batch it was computed in (bit for bit). Divisions follow IEEE
(:func:`cftool.sim.jit.kernel`); the flags and the callers' checks catch non-finite results.

The environment's measurement (:mod:`cftool.sim.measurement`) runs the same per-instance pass and
continues with noise and masks.
"""

from __future__ import annotations

import numpy as np

from cftool.sim.jit import LANES, kernel
from cftool.sim.threads import run_split

_EPS = 2.220446049250313e-16


# --- small complex helpers (no library calls, no scaling branches: |values| are O(1) here) ----------
@kernel(inline="always")
def _abs1(z):
    return abs(z.real) + abs(z.imag)


@kernel(inline="always")
def _abs2(z):
    return z.real * z.real + z.imag * z.imag


@kernel(inline="always")
def _scale(z, s):
    return complex(z.real * s, z.imag * s)


@kernel(inline="always")
def _cdiv(a, b):
    inv = 1.0 / (b.real * b.real + b.imag * b.imag)
    return complex((a.real * b.real + a.imag * b.imag) * inv, (a.imag * b.real - a.real * b.imag) * inv)


@kernel(inline="always")
def _csqrt(w):
    """Principal square root of ``w`` in real arithmetic (measured faster than the library's)."""
    r = np.sqrt(w.real * w.real + w.imag * w.imag)
    re = np.sqrt(max(0.5 * (r + w.real), 0.0))
    im = np.sqrt(max(0.5 * (r - w.real), 0.0))
    return complex(re, im if w.imag >= 0.0 else -im)


# --- pole–residue sums ------------------------------------------------------------------------------
@kernel()
def _pole_sums(mr, mi, res, lam, acc, pm):
    """S-parameters from poles (``mr + j·mi``) and residues ``res`` ``[6, n]`` into ``pm`` (point-major
    ``[8·F]``, the observation's order); returns False when a sum is not finite (a pole on the grid).

    q(λ) = Σ_k r_k/(λ + μ_k) for the three forms, in real arithmetic (the f loop vectorises); then
    S11 = 1 + 2j·q_ss, S12 = S21 = −2j·q_sl (B complex symmetric: reciprocal), S22 = 1 + 2j·q_ll.
    """
    n_freq = lam.shape[0]
    for c in range(6):
        for f in range(n_freq):
            acc[c, f] = 0.0
    for k in range(mr.shape[0]):
        mk, nk = mr[k], mi[k]
        r0r, r0i, r1r, r1i, r2r, r2i = res[0, k], res[1, k], res[2, k], res[3, k], res[4, k], res[5, k]
        for f in range(n_freq):
            zr = lam[f] + mk
            scale = 1.0 / (zr * zr + nk * nk)
            hr = zr * scale
            hi = -nk * scale  # 1/(λ + μ_k) = hr + j·hi
            acc[0, f] += r0r * hr - r0i * hi
            acc[1, f] += r0r * hi + r0i * hr
            acc[2, f] += r1r * hr - r1i * hi
            acc[3, f] += r1r * hi + r1i * hr
            acc[4, f] += r2r * hr - r2i * hi
            acc[5, f] += r2r * hi + r2i * hr
    total = 0.0
    for f in range(n_freq):
        q0r, q0i, q1r, q1i, q2r, q2i = acc[0, f], acc[1, f], acc[2, f], acc[3, f], acc[4, f], acc[5, f]
        pm[8 * f] = 1.0 - 2.0 * q0i
        pm[8 * f + 1] = 2.0 * q0r
        pm[8 * f + 2] = 2.0 * q1i
        pm[8 * f + 3] = -2.0 * q1r
        pm[8 * f + 4] = 2.0 * q1i
        pm[8 * f + 5] = -2.0 * q1r
        pm[8 * f + 6] = 1.0 - 2.0 * q2i
        pm[8 * f + 7] = 2.0 * q2r
        total += q0r + q0i + q1r + q1i + q2r + q2i
    return np.isfinite(total)


# --- one instance at a time (batches smaller than LANES, and a batch's last instances) -----------
@kernel()
def _eig_one(A, H, Z, V, mu, y, lw):
    """Eigenvalues ``mu`` and unit eigenvectors (columns of ``V``) of the n×n complex ``A`` (overwritten).

    The same algorithm as :func:`_eig_lanes` for one matrix in complex arithmetic, with the QR
    rotations restricted to the active block, and the inverse iterations of all eigenvalues run
    together (innermost loops over the eigenvalues). ``H``, ``Z`` (n×n), ``y`` (n) and ``lw`` (see
    :func:`_work_one`) are work arrays. Returns False when the QR iteration did not converge.
    """
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            Z[i, j] = 0.0
    # 1. Householder reduction to upper Hessenberg form, A = Q·H·Qᴴ with Q = P₀·P₁·…·P_{n−3},
    #    P_k = I − 2·v_k·v_kᴴ; v_k (unit, zero above row k+1) is kept in column k of Z.
    for k in range(n - 2):
        tail = 0.0
        for i in range(k + 2, n):
            tail += _abs2(A[i, k])
        if tail == 0.0:
            continue  # this column is already in Hessenberg form
        x0 = A[k + 1, k]
        ax0 = np.sqrt(_abs2(x0))
        norm = np.sqrt(tail + ax0 * ax0)
        phase = _scale(x0, 1.0 / ax0) if ax0 > 0.0 else 1.0 + 0.0j
        # v = x + phase·norm·e₁ (reflects x onto −phase·norm·e₁); ‖v‖² = 2·norm·(norm + |x₀|)
        for i in range(k + 2, n):
            y[i] = A[i, k]
        y[k + 1] = x0 + _scale(phase, norm)
        inv = 1.0 / np.sqrt(2.0 * norm * (norm + ax0))
        for i in range(k + 1, n):
            y[i] = _scale(y[i], inv)
            Z[i, k] = y[i]
        for j in range(k + 1, n):  # A ← (I − 2vvᴴ) A (column k is set below; columns < k are zero there)
            s = 0.0j
            for i in range(k + 1, n):
                s += np.conj(y[i]) * A[i, j]
            s = _scale(s, 2.0)
            for i in range(k + 1, n):
                A[i, j] -= y[i] * s
        for i in range(n):  # A ← A (I − 2vvᴴ)
            s = 0.0j
            for j in range(k + 1, n):
                s += A[i, j] * y[j]
            s = _scale(s, 2.0)
            for j in range(k + 1, n):
                A[i, j] -= s * np.conj(y[j])
        A[k + 1, k] = _scale(phase, -norm)
        for i in range(k + 2, n):
            A[i, k] = 0.0
    hnorm = 0.0
    for i in range(n):
        for j in range(n):
            H[i, j] = A[i, j]
            hnorm = max(hnorm, _abs1(A[i, j]))
    # 2. Eigenvalues: single-shift QR with Wilkinson shifts, rotations restricted to the active block.
    hi = n - 1
    iterations = 0
    while hi > 0:
        lo = hi
        while lo > 0:  # the first negligible subdiagonal entry above hi
            if _abs1(A[lo, lo - 1]) <= _EPS * (_abs1(A[lo, lo]) + _abs1(A[lo - 1, lo - 1])):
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
        a, b, c, d = A[hi - 1, hi - 1], A[hi - 1, hi], A[hi, hi - 1], A[hi, hi]
        tr_half = 0.5 * (a + d)
        disc = _csqrt(0.25 * (a - d) * (a - d) + b * c)
        l1, l2 = tr_half + disc, tr_half - disc
        shift = l1 if _abs2(l1 - d) < _abs2(l2 - d) else l2
        if iterations % 11 == 0:  # exceptional shift against rare cycling
            shift = d + _abs1(c)
        x = A[lo, lo] - shift
        z = A[lo + 1, lo]
        for k in range(lo, hi):
            # Rotation with a real cosine: Gᴴ·[x; z] = [r·x/|x|; 0].
            ax2 = _abs2(x)
            r2 = ax2 + _abs2(z)
            if r2 == 0.0:
                cs = 1.0
                sn = 0.0j
            elif ax2 == 0.0:
                cs = 0.0
                sn = _scale(z, 1.0 / np.sqrt(r2))
            else:
                ax = np.sqrt(ax2)
                inv_r = 1.0 / np.sqrt(r2)
                cs = ax * inv_r
                sn = _scale(z * np.conj(x), inv_r / ax)
            csn = np.conj(sn)
            for j in range(max(lo, k - 1), hi + 1):  # rows k, k+1 ← Gᴴ·rows
                t1, t2 = A[k, j], A[k + 1, j]
                A[k, j] = _scale(t1, cs) + csn * t2
                A[k + 1, j] = _scale(t2, cs) - sn * t1
            for i in range(lo, min(k + 2, hi) + 1):  # columns k, k+1 ← columns·G
                t1, t2 = A[i, k], A[i, k + 1]
                A[i, k] = _scale(t1, cs) + t2 * sn
                A[i, k + 1] = _scale(t2, cs) - t1 * csn
            if k < hi - 1:
                x = A[k + 1, k]
                z = A[k + 2, k]
    for k in range(n):
        mu[k] = A[k, k]
    # 3. Eigenvectors: inverse iteration on H for all eigenvalues at once (the innermost loops run
    #    over the eigenvalues, in real arithmetic, and vectorise; the LUs differ only in their
    #    pivots, taken by selects), then v = Q·y. Work arrays: lw.
    Wr, Wi, yr, yi, lmr, lmi, pv, tr, ti = lw
    small = _EPS * max(hnorm, 1e-300)
    for i in range(n):
        for j in range(max(0, i - 1), n):
            hr = H[i, j].real
            hm = H[i, j].imag
            for k in range(n):
                Wr[i, j, k] = hr
                Wi[i, j, k] = hm
        for k in range(n):
            Wr[i, i, k] -= mu[k].real
            Wi[i, i, k] -= mu[k].imag
    # LU of the Hessenberg H − μ_k·I with adjacent-row pivoting; the diagonal of U is replaced by
    # its reciprocal, the multipliers go to lm.
    for i in range(n):
        if i < n - 1:
            for k in range(n):
                pv[i, k] = abs(Wr[i + 1, i, k]) + abs(Wi[i + 1, i, k]) > abs(Wr[i, i, k]) + abs(Wi[i, i, k])
            for j in range(i, n):
                for k in range(n):
                    sw = pv[i, k]
                    ar, am, br, bm = Wr[i, j, k], Wi[i, j, k], Wr[i + 1, j, k], Wi[i + 1, j, k]
                    Wr[i, j, k] = br if sw else ar
                    Wi[i, j, k] = bm if sw else am
                    Wr[i + 1, j, k] = ar if sw else br
                    Wi[i + 1, j, k] = am if sw else bm
        for k in range(n):
            dr, dm = Wr[i, i, k], Wi[i, i, k]
            tiny = abs(dr) + abs(dm) < small
            dr = small if tiny else dr
            dm = 0.0 if tiny else dm
            inv = 1.0 / (dr * dr + dm * dm)
            Wr[i, i, k] = dr * inv
            Wi[i, i, k] = -dm * inv
        if i < n - 1:
            for k in range(n):
                nr, nm, dr, dm = Wr[i + 1, i, k], Wi[i + 1, i, k], Wr[i, i, k], Wi[i, i, k]
                lmr[i, k] = nr * dr - nm * dm
                lmi[i, k] = nr * dm + nm * dr
            for j in range(i + 1, n):
                for k in range(n):
                    ar, am, mr, mm = Wr[i, j, k], Wi[i, j, k], lmr[i, k], lmi[i, k]
                    Wr[i + 1, j, k] -= mr * ar - mm * am
                    Wi[i + 1, j, k] -= mr * am + mm * ar
    for i in range(n):
        for k in range(n):
            yr[i, k] = 1.0
            yi[i, k] = 0.0
    for sweep in range(2):
        if sweep:  # y ← (L⁻¹·P)·(y/‖y‖); the first sweep solves U·y = 1, as LAPACK's zlaein does
            for k in range(n):
                tr[k] = 0.0
            for i in range(n):
                for k in range(n):
                    tr[k] += yr[i, k] * yr[i, k] + yi[i, k] * yi[i, k]
            for k in range(n):
                tr[k] = 1.0 / np.sqrt(tr[k])
            for i in range(n):
                for k in range(n):
                    yr[i, k] *= tr[k]
                    yi[i, k] *= tr[k]
            for i in range(n - 1):
                for k in range(n):
                    sw = pv[i, k]
                    ar, am, br, bm = yr[i, k], yi[i, k], yr[i + 1, k], yi[i + 1, k]
                    ur = br if sw else ar
                    um = bm if sw else am
                    lr = ar if sw else br
                    lmm = am if sw else bm
                    yr[i, k] = ur
                    yi[i, k] = um
                    yr[i + 1, k] = lr - (lmr[i, k] * ur - lmi[i, k] * um)
                    yi[i + 1, k] = lmm - (lmr[i, k] * um + lmi[i, k] * ur)
        for j in range(n - 1, -1, -1):  # U·y = rhs
            for l in range(j + 1, n):
                for k in range(n):
                    wr, wm, vr, vm = Wr[j, l, k], Wi[j, l, k], yr[l, k], yi[l, k]
                    yr[j, k] -= wr * vr - wm * vm
                    yi[j, k] -= wr * vm + wm * vr
            for k in range(n):
                ar, am, dr, dm = yr[j, k], yi[j, k], Wr[j, j, k], Wi[j, j, k]
                yr[j, k] = ar * dr - am * dm
                yi[j, k] = ar * dm + am * dr
    for r in range(n - 3, -1, -1):  # v = Q·y = P₀·(P₁·(…·y)); Q is unitary: ‖v‖ = ‖y‖
        for k in range(n):
            tr[k] = 0.0
            ti[k] = 0.0
        for i in range(r + 1, n):
            zr = Z[i, r].real
            zm = -Z[i, r].imag
            for k in range(n):
                tr[k] += zr * yr[i, k] - zm * yi[i, k]
                ti[k] += zr * yi[i, k] + zm * yr[i, k]
        for i in range(r + 1, n):
            zr = 2.0 * Z[i, r].real
            zm = 2.0 * Z[i, r].imag
            for k in range(n):
                yr[i, k] -= zr * tr[k] - zm * ti[k]
                yi[i, k] -= zr * ti[k] + zm * tr[k]
    for k in range(n):
        tr[k] = 0.0
    for i in range(n):
        for k in range(n):
            tr[k] += yr[i, k] * yr[i, k] + yi[i, k] * yi[i, k]
    for k in range(n):
        tr[k] = 1.0 / np.sqrt(tr[k])
    for i in range(n):
        for k in range(n):
            V[i, k] = complex(yr[i, k] * tr[k], yi[i, k] * tr[k])
    return True


@kernel()
def _work_one(n, n_freq):
    """Work arrays of :func:`_forms_one` (allocated once per chunk of instances)."""
    return (
        np.empty((n, n), dtype=np.complex128),  # A
        np.empty((n, n), dtype=np.complex128),  # H
        np.empty((n, n), dtype=np.complex128),  # Z
        np.empty((n, n), dtype=np.complex128),  # V
        np.empty(n, dtype=np.complex128),  # mu
        np.empty(n, dtype=np.complex128),  # y
        (  # inverse iteration, all eigenvalues at once (last axis): LU, vectors, multipliers, pivots
            np.empty((n, n, n)),
            np.empty((n, n, n)),
            np.empty((n, n)),
            np.empty((n, n)),
            np.empty((n, n)),
            np.empty((n, n)),
            np.empty((n, n), dtype=np.bool_),
            np.empty(n),
            np.empty(n),
        ),
        np.empty((6, n), dtype=np.float64),  # residues (re, im) of the S11, S21, S22 forms
        np.empty((6, n_freq), dtype=np.float64),  # the three forms over frequency (re, im)
        np.empty(8 * n_freq, dtype=np.float64),  # measured response, same layout
        np.empty(8 * n_freq, dtype=np.float64),  # clean response, point-major (Re, Im) × (S11, S12, S21, S22)
        np.empty(4 * n_freq, dtype=np.uint64),  # random words of one noise draw
    )


@kernel()
def _forms_one(b, B, m_s, m_l, lam, work):
    """Clean S-parameters of instance ``b`` into ``work[-2]`` (point-major ``[8·F]``, the observation's
    order); returns the instance's eigenvalue condition.

    The condition is the worst 1/|v_kᵀ v_k| (unit v_k), or inf when the QR iteration failed, an
    eigenvector is isotropic, two eigenvectors are not complex-orthogonal (nearly equal eigenvalues:
    each may be well-conditioned while V⁻¹ ≠ diag(1/vᵀv)·Vᵀ), or a sum is not finite. The caller
    redoes instances above its limit with the direct solve.
    """
    A, H, Z, V, mu, y, lw, res, acc, _, pm, _ = work
    n = B.shape[1]
    for i in range(n):
        for j in range(n):
            A[i, j] = B[b, i, j]
    if not _eig_one(A, H, Z, V, mu, y, lw):
        return np.inf
    # Complex symmetric B: V⁻¹ = diag(1/(v_kᵀ v_k))·Vᵀ; residues of m_aᵀ (λ + B)⁻¹ m_b.
    worst = 0.0
    for k in range(n):
        ps = 0.0j
        pl = 0.0j
        vv = 0.0j
        for i in range(n):
            ps += V[i, k] * m_s[b, i]
            pl += V[i, k] * m_l[b, i]
            vv += V[i, k] * V[i, k]
        a2 = _abs2(vv)
        if a2 == 0.0:
            return np.inf
        worst = max(worst, 1.0 / np.sqrt(a2))
        ivv = _cdiv(1.0 + 0.0j, vv)
        r0 = ps * ps * ivv
        r1 = ps * pl * ivv
        r2 = pl * pl * ivv
        res[0, k] = r0.real
        res[1, k] = r0.imag
        res[2, k] = r1.real
        res[3, k] = r1.imag
        res[4, k] = r2.real
        res[5, k] = r2.imag
    for i in range(n):  # nearly equal eigenvalues: flag any pair with |v_iᵀ v_j| above 1e-8
        for j in range(i + 1, n):
            vij = 0.0j
            for l in range(n):
                vij += V[l, i] * V[l, j]
            if _abs2(vij) > 1e-16:
                return np.inf
    return worst if _pole_sums(mu.real, mu.imag, res, lam, acc, pm) else np.inf


# --- eigendecomposition, LANES instances at a time -------------------------------------------------


@kernel()
def _lanes_work(n, n_freq):
    """Per-thread work arrays of :func:`_eig_lanes`, :func:`_residues_lanes` and :func:`_forms_lane`."""
    L = LANES
    return (
        np.empty((n, n, L)),  # 0 Ar   the matrix, reduced to Hessenberg form, then QR-iterated
        np.empty((n, n, L)),  # 1 Ai
        np.empty((n, n, L)),  # 2 Hr   the Hessenberg form
        np.empty((n, n, L)),  # 3 Hi
        np.empty((n, n, L)),  # 4 Zr   Householder vectors (column k: reflector k)
        np.empty((n, n, L)),  # 5 Zi
        np.empty((n, n, L)),  # 6 Vr   unit eigenvectors (columns)
        np.empty((n, n, L)),  # 7 Vi
        np.empty((n, L)),  # 8 mur  eigenvalues
        np.empty((n, L)),  # 9 mui
        np.empty((12, L)),  # 10 lane scalars
        np.empty((3, L), dtype=np.int64),  # 11 lo, hi, iterations
        np.empty(L, dtype=np.bool_),  # 12 converged
        np.empty((6, n, L)),  # 13 residues (re, im) of the S11, S21, S22 forms
        np.empty(L),  # 14 condition
        np.empty((6, n_freq)),  # 15 the three forms over frequency
        np.empty(8 * n_freq),  # 16 measured response (point-major)
        np.empty(8 * n_freq),  # 17 clean response, point-major (Re, Im) × (S11, S12, S21, S22)
        np.empty(4 * n_freq, dtype=np.uint64),  # 18 random words of one noise draw
        (  # 19 inverse iteration over q = e·LANES + l: LU (re, im), vectors, multipliers, pivots, scalars
            np.empty((n, n, n * L)),
            np.empty((n, n, n * L)),
            np.empty((n, n * L)),
            np.empty((n, n * L)),
            np.empty((n, n * L)),
            np.empty((n, n * L)),
            np.empty((n, n * L), dtype=np.bool_),
            np.empty((4, n * L)),
        ),
    )


@kernel()
def _eig_lanes(B, b0, w):
    """Eigenvalues (w[8], w[9]) and unit eigenvectors (columns of w[6], w[7]) of the LANES complex
    n×n matrices ``B[b0 : b0 + LANES]``; w[12][l] is False where the QR iteration failed.

    1. Householder reduction to upper Hessenberg form, A = Q·H·Qᴴ, Q = P₀·…·P_{n−3}.
    2. Eigenvalues: single-shift QR with Wilkinson shifts and deflation, per lane; each step applies
       one implicit QR sweep to every lane that has an active block (identity rotations elsewhere),
       over whole rows and columns.
    3. Eigenvectors: inverse iteration on H (LU with adjacent-row pivoting, two solves), v = Q·y,
       for all n·LANES (eigenvalue, lane) pairs at once (pivots taken by selects).
    """
    Ar, Ai, Hr, Hi, Zr, Zi, Vr, Vi, mur, mui, t, st, ok = w[:13]
    n = B.shape[1]
    for i in range(n):
        for j in range(n):
            for l in range(LANES):
                z = B[b0 + l, i, j]
                Ar[i, j, l] = z.real
                Ai[i, j, l] = z.imag
                Zr[i, j, l] = 0.0
                Zi[i, j, l] = 0.0
    # 1. Hessenberg reduction.
    for k in range(n - 2):
        for l in range(LANES):
            t[0, l] = 0.0
        for i in range(k + 2, n):
            for l in range(LANES):
                t[0, l] += Ar[i, k, l] * Ar[i, k, l] + Ai[i, k, l] * Ai[i, k, l]
        for l in range(LANES):
            x0r, x0i = Ar[k + 1, k, l], Ai[k + 1, k, l]
            ax0 = np.sqrt(x0r * x0r + x0i * x0i)
            norm = np.sqrt(t[0, l] + ax0 * ax0)
            nz = ax0 > 0.0
            iax = 1.0 / ax0
            pr = x0r * iax if nz else 1.0
            pi = x0i * iax if nz else 0.0
            skip = t[0, l] == 0.0  # already Hessenberg in this column: no reflector
            t[1, l] = pr * norm  # phase·norm: v = x + phase·norm·e₁ reflects x onto −phase·norm·e₁
            t[2, l] = pi * norm
            t[3, l] = 0.0 if skip else 1.0 / np.sqrt(2.0 * norm * (norm + ax0))
            t[4, l] = x0r if skip else -t[1, l]
            t[5, l] = x0i if skip else -t[2, l]
        for l in range(LANES):
            Zr[k + 1, k, l] = (Ar[k + 1, k, l] + t[1, l]) * t[3, l]
            Zi[k + 1, k, l] = (Ai[k + 1, k, l] + t[2, l]) * t[3, l]
        for i in range(k + 2, n):
            for l in range(LANES):
                Zr[i, k, l] = Ar[i, k, l] * t[3, l]
                Zi[i, k, l] = Ai[i, k, l] * t[3, l]
        for j in range(k + 1, n):  # A ← (I − 2vvᴴ)·A (column k is set below)
            for l in range(LANES):
                t[6, l] = 0.0
                t[7, l] = 0.0
            for i in range(k + 1, n):
                for l in range(LANES):
                    vr, vi, ar, ai = Zr[i, k, l], Zi[i, k, l], Ar[i, j, l], Ai[i, j, l]
                    t[6, l] += vr * ar + vi * ai
                    t[7, l] += vr * ai - vi * ar
            for i in range(k + 1, n):
                for l in range(LANES):
                    vr, vi, sr, si = Zr[i, k, l], Zi[i, k, l], 2.0 * t[6, l], 2.0 * t[7, l]
                    Ar[i, j, l] -= vr * sr - vi * si
                    Ai[i, j, l] -= vr * si + vi * sr
        for i in range(n):  # A ← A·(I − 2vvᴴ)
            for l in range(LANES):
                t[6, l] = 0.0
                t[7, l] = 0.0
            for j in range(k + 1, n):
                for l in range(LANES):
                    vr, vi, ar, ai = Zr[j, k, l], Zi[j, k, l], Ar[i, j, l], Ai[i, j, l]
                    t[6, l] += ar * vr - ai * vi
                    t[7, l] += ar * vi + ai * vr
            for j in range(k + 1, n):
                for l in range(LANES):
                    vr, vi, sr, si = Zr[j, k, l], Zi[j, k, l], 2.0 * t[6, l], 2.0 * t[7, l]
                    Ar[i, j, l] -= sr * vr + si * vi
                    Ai[i, j, l] -= si * vr - sr * vi
        for l in range(LANES):
            Ar[k + 1, k, l] = t[4, l]
            Ai[k + 1, k, l] = t[5, l]
        for i in range(k + 2, n):
            for l in range(LANES):
                Ar[i, k, l] = 0.0
                Ai[i, k, l] = 0.0
    for l in range(LANES):
        t[11, l] = 0.0
    for i in range(n):
        for j in range(n):
            for l in range(LANES):
                Hr[i, j, l] = Ar[i, j, l]
                Hi[i, j, l] = Ai[i, j, l]
                t[11, l] = max(t[11, l], abs(Ar[i, j, l]) + abs(Ai[i, j, l]))  # ‖H‖ (max, |·|₁)
    # 2. Eigenvalues.
    lo_, hi_, it_ = st[0], st[1], st[2]
    for l in range(LANES):
        hi_[l] = n - 1
        it_[l] = 0
        ok[l] = True
    while True:
        kmin, kmax = n, -1
        for l in range(LANES):  # per lane: deflate, then the shift of its active block
            lo_[l] = n  # inactive unless an active block is found
            if not ok[l]:
                continue
            while hi_[l] > 0:
                h = hi_[l]
                lo = h
                while lo > 0:  # the first negligible subdiagonal entry above h
                    if abs(Ar[lo, lo - 1, l]) + abs(Ai[lo, lo - 1, l]) <= _EPS * (
                        abs(Ar[lo, lo, l])
                        + abs(Ai[lo, lo, l])
                        + abs(Ar[lo - 1, lo - 1, l])
                        + abs(Ai[lo - 1, lo - 1, l])
                    ):
                        Ar[lo, lo - 1, l] = 0.0
                        Ai[lo, lo - 1, l] = 0.0
                        break
                    lo -= 1
                if lo < h:
                    break
                hi_[l] -= 1
                it_[l] = 0
            h = hi_[l]
            if h == 0:
                continue
            it_[l] += 1
            if it_[l] > 60:
                ok[l] = False
                continue
            lo_[l] = lo
            kmin = min(kmin, lo)
            kmax = max(kmax, h - 1)
            a = complex(Ar[h - 1, h - 1, l], Ai[h - 1, h - 1, l])
            b = complex(Ar[h - 1, h, l], Ai[h - 1, h, l])
            c = complex(Ar[h, h - 1, l], Ai[h, h - 1, l])
            d = complex(Ar[h, h, l], Ai[h, h, l])
            tr_half = 0.5 * (a + d)
            disc = _csqrt(0.25 * (a - d) * (a - d) + b * c)
            l1, l2 = tr_half + disc, tr_half - disc
            shift = l1 if _abs2(l1 - d) < _abs2(l2 - d) else l2
            if it_[l] % 11 == 0:  # exceptional shift against rare cycling
                shift = d + _abs1(c)
            t[0, l] = Ar[lo, lo, l] - shift.real  # x of the first rotation
            t[1, l] = Ai[lo, lo, l] - shift.imag
        if kmax < 0:
            break
        for k in range(kmin, kmax + 1):
            km = max(k - 1, 0)
            for l in range(LANES):  # rotations with a real cosine, Gᴴ·[x; z] = [r·x/|x|; 0]
                first = k == lo_[l]
                active = lo_[l] <= k and k < hi_[l]
                xr = t[0, l] if first else Ar[k, km, l]
                xi = t[1, l] if first else Ai[k, km, l]
                zr = Ar[k + 1, lo_[l] if first else km, l] if k + 1 < n else 0.0
                zi = Ai[k + 1, lo_[l] if first else km, l] if k + 1 < n else 0.0
                ax2 = xr * xr + xi * xi
                r2 = ax2 + zr * zr + zi * zi
                ax = np.sqrt(ax2)
                inv_r = 1.0 / np.sqrt(r2)
                q = inv_r / ax
                cs = ax * inv_r
                snr = (zr * xr + zi * xi) * q
                sni = (zi * xr - zr * xi) * q
                xzero = ax2 == 0.0
                cs = 0.0 if xzero else cs
                snr = zr * inv_r if xzero else snr
                sni = zi * inv_r if xzero else sni
                identity = (not active) or r2 == 0.0
                t[2, l] = 1.0 if identity else cs
                t[3, l] = 0.0 if identity else snr
                t[4, l] = 0.0 if identity else sni
            for j in range(km, kmax + 2):  # rows k, k+1 ← Gᴴ·rows (up to the largest active hi)
                for l in range(LANES):
                    cs, snr, sni = t[2, l], t[3, l], t[4, l]
                    ar, ai, br, bi = Ar[k, j, l], Ai[k, j, l], Ar[k + 1, j, l], Ai[k + 1, j, l]
                    Ar[k, j, l] = cs * ar + snr * br + sni * bi
                    Ai[k, j, l] = cs * ai + snr * bi - sni * br
                    Ar[k + 1, j, l] = cs * br - (snr * ar - sni * ai)
                    Ai[k + 1, j, l] = cs * bi - (snr * ai + sni * ar)
            for i in range(kmin, min(k + 2, kmax + 1) + 1):  # columns k, k+1 ← columns·G (from the smallest lo)
                for l in range(LANES):
                    cs, snr, sni = t[2, l], t[3, l], t[4, l]
                    ar, ai, br, bi = Ar[i, k, l], Ai[i, k, l], Ar[i, k + 1, l], Ai[i, k + 1, l]
                    Ar[i, k, l] = cs * ar + (br * snr - bi * sni)
                    Ai[i, k, l] = cs * ai + (br * sni + bi * snr)
                    Ar[i, k + 1, l] = cs * br - (ar * snr + ai * sni)
                    Ai[i, k + 1, l] = cs * bi - (ai * snr - ar * sni)
    for k in range(n):
        for l in range(LANES):
            mur[k, l] = Ar[k, k, l]
            mui[k, l] = Ai[k, k, l]
    # 3. Eigenvectors of all eigenvalues of all lanes at once: the innermost loops run over
    #    q = e·LANES + l (eigenvalue e of lane l), n·LANES long, in the arrays of w[19].
    Er, Ei, er, ei, elr, eli, epv, et = w[19]
    nq = n * LANES
    for i in range(n):
        for j in range(max(0, i - 1), n):
            for e in range(n):
                for l in range(LANES):
                    Er[i, j, e * LANES + l] = Hr[i, j, l]
                    Ei[i, j, e * LANES + l] = Hi[i, j, l]
        for e in range(n):
            for l in range(LANES):
                Er[i, i, e * LANES + l] -= mur[e, l]
                Ei[i, i, e * LANES + l] -= mui[e, l]
    for l in range(LANES):
        et[1, l] = _EPS * max(t[11, l], 1e-300)  # the smallest pivot of lane l
    for e in range(n):
        for l in range(LANES):
            et[0, e * LANES + l] = et[1, l]
    # LU of H − μ·I with adjacent-row pivoting; the diagonal of U is replaced by its reciprocal, the
    # multipliers go to el.
    for i in range(n):
        if i < n - 1:
            for q in range(nq):
                epv[i, q] = abs(Er[i + 1, i, q]) + abs(Ei[i + 1, i, q]) > abs(Er[i, i, q]) + abs(Ei[i, i, q])
            for j in range(i, n):
                for q in range(nq):
                    sw = epv[i, q]
                    ar, ai, br, bi = Er[i, j, q], Ei[i, j, q], Er[i + 1, j, q], Ei[i + 1, j, q]
                    Er[i, j, q] = br if sw else ar
                    Ei[i, j, q] = bi if sw else ai
                    Er[i + 1, j, q] = ar if sw else br
                    Ei[i + 1, j, q] = ai if sw else bi
        for q in range(nq):
            dr, di = Er[i, i, q], Ei[i, i, q]
            small = et[0, q]
            tiny = abs(dr) + abs(di) < small
            dr = small if tiny else dr
            di = 0.0 if tiny else di
            inv = 1.0 / (dr * dr + di * di)
            Er[i, i, q] = dr * inv
            Ei[i, i, q] = -di * inv
        if i < n - 1:
            for q in range(nq):
                nr, ni, dr, di = Er[i + 1, i, q], Ei[i + 1, i, q], Er[i, i, q], Ei[i, i, q]
                elr[i, q] = nr * dr - ni * di
                eli[i, q] = nr * di + ni * dr
            for j in range(i + 1, n):
                for q in range(nq):
                    ar, ai, mr, mi = Er[i, j, q], Ei[i, j, q], elr[i, q], eli[i, q]
                    Er[i + 1, j, q] -= mr * ar - mi * ai
                    Ei[i + 1, j, q] -= mr * ai + mi * ar
    for i in range(n):
        for q in range(nq):
            er[i, q] = 1.0
            ei[i, q] = 0.0
    for sweep in range(2):
        if sweep:  # y ← (L⁻¹·P)·(y/‖y‖); the first sweep solves U·y = 1, as LAPACK's zlaein does
            for q in range(nq):
                et[2, q] = 0.0
            for i in range(n):
                for q in range(nq):
                    et[2, q] += er[i, q] * er[i, q] + ei[i, q] * ei[i, q]
            for q in range(nq):
                et[2, q] = 1.0 / np.sqrt(et[2, q])
            for i in range(n):
                for q in range(nq):
                    er[i, q] *= et[2, q]
                    ei[i, q] *= et[2, q]
            for i in range(n - 1):
                for q in range(nq):
                    sw = epv[i, q]
                    ar, ai, br, bi = er[i, q], ei[i, q], er[i + 1, q], ei[i + 1, q]
                    ur = br if sw else ar
                    ui = bi if sw else ai
                    wr = ar if sw else br
                    wi = ai if sw else bi
                    er[i, q] = ur
                    ei[i, q] = ui
                    er[i + 1, q] = wr - (elr[i, q] * ur - eli[i, q] * ui)
                    ei[i + 1, q] = wi - (elr[i, q] * ui + eli[i, q] * ur)
        for j in range(n - 1, -1, -1):  # U·y = rhs
            for m in range(j + 1, n):
                for q in range(nq):
                    wr, wi, vr, vi = Er[j, m, q], Ei[j, m, q], er[m, q], ei[m, q]
                    er[j, q] -= wr * vr - wi * vi
                    ei[j, q] -= wr * vi + wi * vr
            for q in range(nq):
                ar, ai, dr, di = er[j, q], ei[j, q], Er[j, j, q], Ei[j, j, q]
                er[j, q] = ar * dr - ai * di
                ei[j, q] = ar * di + ai * dr
    for r in range(n - 3, -1, -1):  # v = Q·y = P₀·(P₁·(…·y)); Q is unitary: ‖v‖ = ‖y‖
        for e in range(n):
            for l in range(LANES):
                q = e * LANES + l
                sr = 0.0
                si = 0.0
                for i in range(r + 1, n):
                    zr, zi, vr, vi = Zr[i, r, l], Zi[i, r, l], er[i, q], ei[i, q]
                    sr += zr * vr + zi * vi
                    si += zr * vi - zi * vr
                et[2, q] = 2.0 * sr
                et[3, q] = 2.0 * si
        for i in range(r + 1, n):
            for e in range(n):
                for l in range(LANES):
                    q = e * LANES + l
                    zr, zi, sr, si = Zr[i, r, l], Zi[i, r, l], et[2, q], et[3, q]
                    er[i, q] -= zr * sr - zi * si
                    ei[i, q] -= zr * si + zi * sr
    for q in range(nq):
        et[2, q] = 0.0
    for i in range(n):
        for q in range(nq):
            et[2, q] += er[i, q] * er[i, q] + ei[i, q] * ei[i, q]
    for q in range(nq):
        et[2, q] = 1.0 / np.sqrt(et[2, q])
    for i in range(n):
        for e in range(n):
            for l in range(LANES):
                q = e * LANES + l
                Vr[i, e, l] = er[i, q] * et[2, q]
                Vi[i, e, l] = ei[i, q] * et[2, q]


@kernel()
def _residues_lanes(m_s, m_l, b0, w):
    """Residues (w[13]) and eigenvalue conditions (w[14]) of the lanes after :func:`_eig_lanes`.

    Complex symmetric B: V⁻¹ = diag(1/(v_kᵀ v_k))·Vᵀ, so the residues of m_aᵀ (λ + B)⁻¹ m_b are
    (v_kᵀ m_a)(v_kᵀ m_b)/(v_kᵀ v_k). The condition is the worst 1/|v_kᵀ v_k| (unit v_k), or inf when
    the QR iteration failed, an eigenvector is isotropic, or two eigenvectors are not
    complex-orthogonal (|v_iᵀ v_j| > 1e-8: nearly equal eigenvalues, each may be well-conditioned
    while V⁻¹ ≠ diag(1/vᵀv)·Vᵀ).
    """
    Vr, Vi, t, ok, res, cond = w[6], w[7], w[10], w[12], w[13], w[14]
    n = Vr.shape[0]
    for l in range(LANES):
        cond[l] = 0.0 if ok[l] else np.inf
    for k in range(n):
        for c in range(6):
            t[c, :] = 0.0
        for i in range(n):
            for l in range(LANES):
                vr, vi, ms, ml = Vr[i, k, l], Vi[i, k, l], m_s[b0 + l, i], m_l[b0 + l, i]
                t[0, l] += vr * ms
                t[1, l] += vi * ms
                t[2, l] += vr * ml
                t[3, l] += vi * ml
                t[4, l] += vr * vr - vi * vi
                t[5, l] += 2.0 * vr * vi
        for l in range(LANES):
            psr, psi, plr, pli, vvr, vvi = t[0, l], t[1, l], t[2, l], t[3, l], t[4, l], t[5, l]
            a2 = vvr * vvr + vvi * vvi
            cond[l] = max(cond[l], 1.0 / np.sqrt(a2)) if a2 > 0.0 else np.inf
            ir, ii = vvr / a2, -vvi / a2  # 1/(vᵀv)
            sr, si = psr * psr - psi * psi, 2.0 * psr * psi  # (vᵀm_s)²
            res[0, k, l] = sr * ir - si * ii
            res[1, k, l] = sr * ii + si * ir
            sr, si = psr * plr - psi * pli, psr * pli + psi * plr
            res[2, k, l] = sr * ir - si * ii
            res[3, k, l] = sr * ii + si * ir
            sr, si = plr * plr - pli * pli, 2.0 * plr * pli
            res[4, k, l] = sr * ir - si * ii
            res[5, k, l] = sr * ii + si * ir
    for a in range(n):
        for b in range(a + 1, n):
            for l in range(LANES):
                t[0, l] = 0.0
                t[1, l] = 0.0
            for i in range(n):
                for l in range(LANES):
                    ar, ai, br, bi = Vr[i, a, l], Vi[i, a, l], Vr[i, b, l], Vi[i, b, l]
                    t[0, l] += ar * br - ai * bi
                    t[1, l] += ar * bi + ai * br
            for l in range(LANES):
                if t[0, l] * t[0, l] + t[1, l] * t[1, l] > 1e-16:
                    cond[l] = np.inf


@kernel()
def _forms_lane(l, lam, w):
    """Clean S-parameters of lane ``l`` into w[17] (point-major ``[8·F]``, the observation's order);
    returns its condition (inf also when a sum is not finite: a pole on the grid).

    The loops of :func:`_pole_sums`, written out here on the lane's strided data (measured ~3 %
    faster than copying the lane out and calling it)."""
    mur, mui, res, cond, acc, pm = w[8], w[9], w[13], w[14], w[15], w[17]
    n = mur.shape[0]
    n_freq = lam.shape[0]
    if not cond[l] < np.inf:
        return np.inf
    for c in range(6):
        for f in range(n_freq):
            acc[c, f] = 0.0
    # q(λ) = Σ_k r_k/(λ + μ_k) for the three forms, in real arithmetic (the f loop vectorises).
    for k in range(n):
        mr = mur[k, l]
        mi = mui[k, l]
        r0r, r0i, r1r, r1i = res[0, k, l], res[1, k, l], res[2, k, l], res[3, k, l]
        r2r, r2i = res[4, k, l], res[5, k, l]
        for f in range(n_freq):
            zr = lam[f] + mr
            scale = 1.0 / (zr * zr + mi * mi)
            hr = zr * scale
            hi = -mi * scale  # 1/(λ + μ_k) = hr + j·hi
            acc[0, f] += r0r * hr - r0i * hi
            acc[1, f] += r0r * hi + r0i * hr
            acc[2, f] += r1r * hr - r1i * hi
            acc[3, f] += r1r * hi + r1i * hr
            acc[4, f] += r2r * hr - r2i * hi
            acc[5, f] += r2r * hi + r2i * hr
    # S11 = 1 + 2j·q_ss, S12 = S21 = −2j·q_sl (B complex symmetric: reciprocal), S22 = 1 + 2j·q_ll.
    total = 0.0
    for f in range(n_freq):
        q0r, q0i, q1r, q1i, q2r, q2i = acc[0, f], acc[1, f], acc[2, f], acc[3, f], acc[4, f], acc[5, f]
        pm[8 * f] = 1.0 - 2.0 * q0i
        pm[8 * f + 1] = 2.0 * q0r
        pm[8 * f + 2] = 2.0 * q1i
        pm[8 * f + 3] = -2.0 * q1r
        pm[8 * f + 4] = 2.0 * q1i
        pm[8 * f + 5] = -2.0 * q1r
        pm[8 * f + 6] = 1.0 - 2.0 * q2i
        pm[8 * f + 7] = 2.0 * q2r
        total += q0r + q0i + q1r + q1i + q2r + q2i
    if not np.isfinite(total):
        return np.inf
    return cond[l]


@kernel()
def _store(b, pm, out):
    for p in range(4):
        for f in range(out.shape[2]):
            out[p, b, f] = complex(pm[8 * f + 2 * p], pm[8 * f + 2 * p + 1])


@kernel()
def _forms_range(lo, hi, B, m_s, m_l, lam, out, condition):
    """Clean S-parameters of instances lo..hi−1 into ``out``: LANES at a time, the rest one by one."""
    n, nf = B.shape[1], lam.shape[0]
    w = _lanes_work(n, nf) if hi - lo >= LANES else _lanes_work(1, 1)  # (what goes unused stays small)
    w1 = _work_one(n, nf) if (hi - lo) % LANES else _work_one(1, 1)
    b0 = lo
    while b0 + LANES <= hi:
        _eig_lanes(B, b0, w)
        _residues_lanes(m_s, m_l, b0, w)
        for l in range(LANES):
            condition[b0 + l] = _forms_lane(l, lam, w)
            _store(b0 + l, w[17], out)
        b0 += LANES
    for b in range(b0, hi):
        condition[b] = _forms_one(b, B, m_s, m_l, lam, w1)
        _store(b, w1[-2], out)


@kernel(nogil=True)
def _forms_chunk(lo, hi, B, m_s, m_l, lam, out, condition):
    _forms_range(lo, hi, B, m_s, m_l, lam, out, condition)


def pole_residue_batch(B, m_s, m_l, lam, out, condition) -> None:
    """Fill ``out`` ``[4, batch, F]`` with (S11, S12, S21, S22) of every instance of ``B`` ``[batch, N, N]``.

    ``condition[b]`` receives the worst eigenvalue condition number (``inf`` when the instance must
    not use the pole–residue form); the caller redoes instances above its limit with the direct solve.
    """
    run_split(_forms_chunk, B.shape[0], (B, m_s, m_l, lam, out, condition))
