"""The circuit matrices of a batch (compiled): the environment's step before the fast path."""

from __future__ import annotations

from cftool.sim.jit import kernel


@kernel(fast=False)  # no fastmath: the same IEEE operations, in the same order, as FilterModel.assemble + prepare
def prepared_batch(
    params,
    drift_mhz,
    parasitic,
    port_scale,
    qu,
    pairs,
    parasitic_pairs,
    tunable_ports,
    source_index,
    load_index,
    source_nominal,
    load_nominal,
    f0_hz,
    bw_hz,
    B,
    m_s,
    m_l,
):
    """``B``, ``m_s``, ``m_l`` of :func:`cftool.sim.circuit.prepare` applied to
    :meth:`cftool.sim.filter.FilterModel.assemble` — bit for bit, in one pass without temporaries.

    ``params`` ``[batch, n_params]``, ``pairs`` / ``parasitic_pairs`` ``[·, 2]`` upper-triangle index
    pairs, ``B`` ``[batch, N, N]`` complex and ``m_s`` / ``m_l`` ``[batch, N]`` are filled.
    """
    batch, n = B.shape[0], B.shape[1]
    n_couplings = pairs.shape[0]
    for b in range(batch):
        for i in range(n):
            for j in range(n):
                B[b, i, j] = 0.0
            m_s[b, i] = 0.0
            m_l[b, i] = 0.0
        shift = -2.0 * drift_mhz[b] * 1e6 / bw_hz
        for c in range(n_couplings):
            x = params[b, n + c]
            B[b, pairs[c, 0], pairs[c, 1]] = x
            B[b, pairs[c, 1], pairs[c, 0]] = x
        for c in range(parasitic_pairs.shape[0]):
            x = parasitic[b, c]
            B[b, parasitic_pairs[c, 0], parasitic_pairs[c, 1]] = x
            B[b, parasitic_pairs[c, 1], parasitic_pairs[c, 0]] = x
        if tunable_ports:
            src, load = params[b, params.shape[1] - 2], params[b, params.shape[1] - 1]
        else:
            src, load = source_nominal * port_scale[b, 0], load_nominal * port_scale[b, 1]
        m_s[b, source_index] = src
        m_l[b, load_index] = load
        for i in range(n):
            for j in range(n):
                im = -(m_s[b, i] * m_s[b, j] + m_l[b, i] * m_l[b, j])
                if i == j:
                    im = im - f0_hz / (bw_hz * qu[b, i])
                    B[b, i, i] = complex(params[b, i] + shift, im)
                else:
                    B[b, i, j] = complex(B[b, i, j].real, im)
