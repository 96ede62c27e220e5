"""Calibration of the tuning MDP: is the task meaningful, reachable and fast to simulate?

Per filter: success rate of the zero action, of a random policy, of returning the screws to their
tuned angles θ*, and of the optimising oracle (knows the true parameters, non-tunables included,
and solves for a screw setting that meets every mask); the mean initial reward; env steps/s of one
``CavityFilterEnv`` against the batched core with 256 sub-envs, measured in the same run: the two
alternate for ``--speed-rounds`` rounds and the best round of each counts (the one least disturbed
by other jobs on a shared machine; the median is printed too).

    python benchmarks/env_calibration.py [--filters 6p2z,8p4z] [--n 1000] [--n-oracle 200]
    python benchmarks/env_calibration.py --speed-only [--speed-rounds 3] [--seconds 3] [--ceiling]

``--ceiling`` (with ``--speed-only``) adds a third measurement: the batched core with its
eigendecomposition made free — computed for the first lane group of each step only and reused for
every other instance, so each env step costs only what the rest of the step costs now (pole sums,
noise, masks, Python). Its ratio to the single env bounds what any faster eigensolver could reach on
this machine (the observations are wrong: a timing experiment only).

The last lines are ``<filter> oracle_success=<f> random_success=<f> zero_success=<f> batched_speedup=<f>``
(``--speed-only``: ``<filter> batched_speedup=<f>``, plus ``eig_free_speedup=<f>`` with ``--ceiling``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from cftool.agents.base import make_policy
from cftool.sim import eigensolver, measurement, threads
from cftool.envs import CavityFilterEnv
from cftool.envs.core import TuningCore
from cftool.evaluation import evaluate_policy, evaluation_seeds
from cftool.spec import resolve_spec


def steps_per_second(spec, batched: int, seconds: float = 3.0) -> float:
    """Random-action env steps/s: one env (``batched == 0``) or the batched core with that many sub-envs."""
    rng = np.random.default_rng(0)
    if batched == 0:
        env = CavityFilterEnv(spec=spec)
        env.reset(seed=0)
        actions = rng.uniform(-1, 1, (256, spec.n_screws)).astype(np.float32)
        env.step(actions[0])  # warm-up (JIT compile, caches)
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            _, _, term, trunc, _ = env.step(actions[steps % 256])
            if term or trunc:
                env.reset()
            steps += 1
        return steps / (time.perf_counter() - start)
    core = TuningCore(spec, num_envs=batched)
    core.reset()
    actions = rng.uniform(-1, 1, (batched, spec.n_screws))
    core.step(actions)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        result = core.step(actions)
        done = np.flatnonzero(result.terminated | result.truncated)
        if done.size:
            core.reset(done)
        steps += batched
    return steps / (time.perf_counter() - start)


def speed(spec, rounds: int = 3, seconds: float = 3.0, batched: int = 256, ceiling: bool = False) -> dict[str, float]:
    """Single-env and batched steps/s (and, with ``ceiling``, batched with the eigendecomposition
    free), alternating for ``rounds`` rounds: best and median of each."""
    runs: dict[str, list[float]] = {"single": [], "batched": [], "eig_free": []}
    for _ in range(rounds):
        runs["single"].append(steps_per_second(spec, 0, seconds))
        runs["batched"].append(steps_per_second(spec, batched, seconds))
        if ceiling:
            real = measurement.measure_batch
            measurement.measure_batch = _eig_free_measure_batch()
            try:
                runs["eig_free"].append(steps_per_second(spec, batched, seconds))
            finally:
                measurement.measure_batch = real
    out = {}
    for key, values in runs.items():
        if values:
            out[key] = max(values)
            out[f"{key}_median"] = float(np.median(values))
    return out


_EIG_FREE = None


def _eig_free_measure_batch():
    """``measure_batch`` with one eigendecomposition per call (the first lane group's), whose poles and
    residues serve every instance (timing only; see ``--ceiling``)."""
    global _EIG_FREE
    if _EIG_FREE is None:
        from numba import njit

        @njit(nogil=True)
        def chunk(lo, hi, w0, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition):
            w = eigensolver._lanes_work(w0[0].shape[0], lam.shape[0])
            w[8][:] = w0[8]  # poles
            w[9][:] = w0[9]
            w[13][:] = w0[13]  # residues
            w[14][:] = w0[14]  # conditions
            for b in range(lo, hi):
                condition[b] = eigensolver._forms_lane((b - lo) % eigensolver.LANES, lam, w)
                measurement._measure_row(
                    b, w[17], w[16], w[18], keys[b], counters[b], sigma, masks, obs, measured, worst, violation
                )

        @njit
        def first_group(B, m_s, m_l, lam):
            w = eigensolver._lanes_work(B.shape[1], lam.shape[0])
            eigensolver._eig_lanes(B, 0, w)
            eigensolver._residues_lanes(m_s, m_l, 0, w)
            return w

        real = measurement.measure_batch  # (not yet patched: this runs before the first patch)

        def measure_batch(B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition):
            if B.shape[0] < eigensolver.LANES:
                real(B, m_s, m_l, lam, keys, counters, sigma, masks, obs, measured, worst, violation, condition)
                return
            args = (
                first_group(B, m_s, m_l, lam),
                lam,
                keys,
                counters,
                sigma,
                masks,
                obs,
                measured,
                worst,
                violation,
                condition,
            )
            threads.run_split(chunk, B.shape[0], args)

        _EIG_FREE = measure_batch
    return _EIG_FREE


def mean_initial_reward(spec, n: int) -> float:
    core = TuningCore(spec, num_envs=n)
    for i, s in enumerate(evaluation_seeds(0, n)):
        core.seed(i, int(s))
    _, report = core.reset()
    return float(np.mean(-core.reward_scale * report.total_violation_db))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filters", default="6p2z,8p4z")
    parser.add_argument("--n", type=int, default=1000, help="episodes for the zero, random and θ* policies")
    parser.add_argument("--n-oracle", type=int, default=200, help="instances for the oracle")
    parser.add_argument("--seconds", type=float, default=3.0, help="timing window per speed measurement")
    parser.add_argument(
        "--speed-rounds", type=int, default=3, help="alternating single/batched speed rounds (best counts)"
    )
    parser.add_argument("--speed-only", action="store_true", help="only the steps/s comparison (no policies)")
    parser.add_argument(
        "--ceiling", action="store_true", help="with --speed-only: also batched with the eigendecomposition free"
    )
    args = parser.parse_args()
    console = Console() if sys.stdout.isatty() else Console(width=160)  # piped: room for every column
    lines = []
    if args.speed_only:
        load = os.getloadavg()[0]
        table = Table(
            title=f"env steps/s, random actions (best of {args.speed_rounds} "
            f"alternating rounds of {args.seconds:g} s; load {load:.1f})"
        )
        columns = [
            "filter",
            "single env",
            "batched (256)",
            "speedup",
            "median single",
            "median batched",
            "median speedup",
        ]
        if args.ceiling:
            columns += ["batched, eig. free", "speedup, eig. free"]
        for col in columns:
            table.add_column(col, justify="right")
        for name in args.filters.split(","):
            sp = speed(resolve_spec(name), args.speed_rounds, args.seconds, ceiling=args.ceiling)
            row = [
                name,
                f"{sp['single']:,.0f}",
                f"{sp['batched']:,.0f}",
                f"{sp['batched'] / sp['single']:.1f}×",
                f"{sp['single_median']:,.0f}",
                f"{sp['batched_median']:,.0f}",
                f"{sp['batched_median'] / sp['single_median']:.1f}×",
            ]
            line = f"{name} batched_speedup={sp['batched'] / sp['single']:.2f}"
            if args.ceiling:
                row += [f"{sp['eig_free']:,.0f}", f"{sp['eig_free'] / sp['single']:.1f}×"]
                line += f" eig_free_speedup={sp['eig_free'] / sp['single']:.2f}"
            table.add_row(*row)
            lines.append(line)
        console.print(table)
        for line in lines:
            print(line)
        return
    for name in args.filters.split(","):
        spec = resolve_spec(name)
        table = Table(title=f"{name}: calibration (evaluation seeds 0..)")
        for col in ("policy", "episodes", "success", "95 % CI", "mean steps (succ.)", "mean return", "time s"):
            table.add_column(col, justify="right")
        rates = {}
        for policy, n in (("zero", args.n), ("random", args.n), ("tuned-angles", args.n), ("oracle", args.n_oracle)):
            start = time.perf_counter()
            res = evaluate_policy(make_policy(policy, spec, seed=0), spec, n=n, seed=0, num_envs=min(256, n))
            rates[policy] = res.success_rate
            table.add_row(
                policy,
                str(res.n),
                f"{100 * res.success_rate:.2f} %",
                f"{100 * res.ci_low:.2f}–{100 * res.ci_high:.2f} %",
                f"{res.mean_steps:.2f}",
                f"{res.mean_return:.1f}",
                f"{time.perf_counter() - start:.1f}",
            )
            if policy == "oracle":
                table.caption = "oracle failures per mask: " + ", ".join(
                    f"{k}: {v}" for k, v in res.failures_per_mask.items()
                )
        console.print(table)
        sp = speed(spec, args.speed_rounds, args.seconds)
        single, batched = sp["single"], sp["batched"]
        console.print(
            f"{name}: mean initial reward {mean_initial_reward(spec, 1000):.2f}; env steps/s single {single:,.0f}, "
            f"batched (256 sub-envs) {batched:,.0f}, speedup {batched / single:.1f}× "
            f"(best of {args.speed_rounds} alternating rounds; "
            f"medians {sp['single_median']:,.0f} and {sp['batched_median']:,.0f})"
        )
        lines.append(
            f"{name} oracle_success={rates['oracle']:.4f} random_success={rates['random']:.4f} "
            f"zero_success={rates['zero']:.4f} batched_speedup={batched / single:.2f}"
        )
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
