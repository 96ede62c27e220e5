"""Simulator throughput: responses per second of the three S-parameter solvers.

For each built-in filter, ``--batch`` random detuned instances are drawn with
:meth:`FilterModel.sample` (so the matrices are the ones the environment simulates: Qu spread,
parasitic couplings, drift) and all four S-parameters are computed on the spec's full grid by

* ``s_parameters``         the fast path (eigendecomposition + pole–residue sums, compiled kernel),
* ``s_parameters_numpy``   the same method with numpy's batched LAPACK ``eig`` (thread pool), where present,
* ``s_parameters_direct``  one batched linear solve per (instance, frequency point),
* ``s_parameters_loop``    a Python loop of per-frequency solves (on ``--loop-batch`` instances,
  scaled to responses/s).

Each solver runs once to warm up and then ``--repeats`` times; the best time is reported (the best
time is the least disturbed by other processes on a shared machine; the median is printed too).
The last line is machine-readable::

    8p4z responses_per_s=<fast path, responses/s> speedup_vs_loop=<fast / loop>

Run: ``python benchmarks/simulator.py [--batch 1024] [--loop-batch 32] [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cftool.sim import circuit
from cftool.sim.circuit import s_parameters, s_parameters_direct, s_parameters_loop
from cftool.sim.filter import FilterModel
from cftool.spec import resolve_spec

FILTERS = ("6p2z", "8p4z")


def _instances(name: str, batch: int, seed: int = 0):
    spec = resolve_spec(name)
    model = FilterModel(spec)
    offsets, nt = model.sample(np.random.default_rng(seed), batch)
    M, m_s, m_l, qu = model.assemble(model.parameters(offsets), nt)
    return spec, (M, m_s, m_l, qu, spec.f0_hz, spec.bw_hz, spec.freq_hz())


def _take(args, n: int):
    M, m_s, m_l, qu, f0, bw, freq = args
    return M[:n], m_s[:n], m_l[:n], qu[:n], f0, bw, freq


def _time(fn, args, repeats: int) -> tuple[float, float]:
    """(best, median) seconds of ``fn(*args)`` over ``repeats`` runs after one warm-up run."""
    fn(*args)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - start)
    return min(times), float(np.median(times))


def run(batch: int, loop_batch: int, repeats: int) -> dict[str, dict[str, float]]:
    results = {}
    for name in FILTERS:
        spec, args = _instances(name, batch)
        fast = s_parameters(*args).stacked()
        direct = s_parameters_direct(*args).stacked()
        loop = s_parameters_loop(*_take(args, min(loop_batch, batch))).stacked()
        numpy_path = getattr(circuit, "s_parameters_numpy", None)
        row = {
            "n": spec.n_resonators,
            "points": spec.grid.points,
            "fast_vs_direct": float(np.abs(fast - direct).max()),
            "direct_vs_loop": float(np.abs(direct[: len(loop)] - loop).max()),
        }
        timed = [("fast", s_parameters, batch, repeats)]
        if numpy_path is not None:
            row["numpy_vs_direct"] = float(np.abs(numpy_path(*args).stacked() - direct).max())
            timed.append(("numpy", numpy_path, batch, repeats))
        for key, fn, n, reps in (
            *timed,
            ("direct", s_parameters_direct, batch, max(2, repeats // 2)),
            ("loop", s_parameters_loop, min(loop_batch, batch), max(2, repeats // 3)),
        ):
            best, median = _time(fn, _take(args, n), reps)
            row[f"{key}_per_s"] = n / best
            row[f"{key}_median_per_s"] = n / median
        results[name] = row
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024, help="instances per call of the fast and direct paths")
    parser.add_argument("--loop-batch", type=int, default=32, help="instances for the (slow) per-frequency loop")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs of the fast path (fewer for the slow ones)")
    opts = parser.parse_args()

    results = run(opts.batch, opts.loop_batch, opts.repeats)

    from rich.console import Console
    from rich.table import Table

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    table = Table(
        title=(
            f"Simulator throughput, responses/s (best of runs; median in brackets) — batch {opts.batch}, "
            f"loop batch {opts.loop_batch}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
            f"{platform.machine()}, load average {load}"
        ),
        title_justify="left",
    )
    with_numpy = all("numpy_per_s" in r for r in results.values())
    columns = ["filter", "N × points", "fast path"] + (["numpy eig path"] if with_numpy else [])
    for col in (
        *columns,
        "batched direct",
        "per-frequency loop",
        "fast / direct",
        "fast / loop",
        "max |fast − direct|",
    ):
        table.add_column(col, justify="left" if col == "filter" else "right")
    for name, r in results.items():
        table.add_row(
            name,
            f"{r['n']} × {r['points']}",
            f"{r['fast_per_s']:,.0f} ({r['fast_median_per_s']:,.0f})",
            *([f"{r['numpy_per_s']:,.0f} ({r['numpy_median_per_s']:,.0f})"] if with_numpy else []),
            f"{r['direct_per_s']:,.0f} ({r['direct_median_per_s']:,.0f})",
            f"{r['loop_per_s']:,.0f} ({r['loop_median_per_s']:,.0f})",
            f"{r['fast_per_s'] / r['direct_per_s']:.1f}×",
            f"{r['fast_per_s'] / r['loop_per_s']:.0f}×",
            f"{r['fast_vs_direct']:.1e}",
        )
    Console(width=160).print(table)
    r = results["8p4z"]
    print(f"8p4z responses_per_s={r['fast_per_s']:.1f} speedup_vs_loop={r['fast_per_s'] / r['loop_per_s']:.1f}")


if __name__ == "__main__":
    main()
