"""Coupling-matrix extraction tuner (``--policy extract``): success, steps and time per tuning step.

For each filter: success rate with its 95 % Wilson interval and the mean steps of the successful
episodes on ``n`` evaluation filters (``cftool.evaluation.evaluate_policy(policy, spec, n=n,
seed=0)``, the same filters every agent is evaluated on), the evaluation's wall time per episode
step, and the policy's own time per tuning step and filter with ``--num-envs`` filters batched: the
first step of an episode (a multi-start cold fit) and the warm steps after it (mean of 3).

    python benchmarks/extract.py [--filters 6p2z,8p4z] [--n 1000] [--num-envs 256]
        [--target masks|nominal] [--per-resonator-qu]

The last lines are ``<filter> success=<f> ci=[<lo>,<hi>] mean_steps=<f> eval_ms_per_step=<f>
first_step_ms=<f> warm_step_ms=<f>``. The evaluation's time per step includes the idle sub-envs the
engine keeps stepping once the seeds run out (they start new episodes, i.e. cold fits).
"""

from __future__ import annotations

import argparse
import time

from rich.console import Console
from rich.table import Table

import numpy as np

from cftool.agents.extract import ExtractionPolicy
from cftool.envs.core import TuningCore
from cftool.evaluation import evaluate_policy, evaluation_seeds
from cftool.spec import resolve_spec


def policy_step_ms(policy: ExtractionPolicy, spec, k: int) -> tuple[float, float]:
    """Milliseconds per filter of one batched ``predict`` on ``k`` filters: (cold first step, warm step)."""
    core = TuningCore(spec, num_envs=k)
    for i, s in enumerate(evaluation_seeds(1, k)):
        core.seed(i, int(s))
    obs, _ = core.reset()
    start = time.perf_counter()
    actions, _ = policy.predict(obs, None, np.ones(k, dtype=bool))
    cold = time.perf_counter() - start
    warm = 0.0
    for _ in range(3):
        obs = core.step(actions).obs
        start = time.perf_counter()
        actions, _ = policy.predict(obs, None, np.zeros(k, dtype=bool))
        warm += (time.perf_counter() - start) / 3
    return 1e3 * cold / k, 1e3 * warm / k


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filters", default="6p2z,8p4z")
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", default="masks", choices=["masks", "nominal"])
    parser.add_argument("--per-resonator-qu", action="store_true")
    args = parser.parse_args()

    table = Table(
        title=f"extract (target={args.target}, {'per-resonator' if args.per_resonator_qu else 'common'} Qu), "
        f"n={args.n}, seed={args.seed}"
    )
    for col in (
        "filter",
        "success",
        "95 % CI",
        "mean steps",
        "failures per mask",
        "eval s",
        "eval ms / step",
        "policy ms / filter: first step",
        "warm step",
    ):
        table.add_column(col)
    lines = []
    for name in args.filters.split(","):
        spec = resolve_spec(name)
        policy = ExtractionPolicy(spec, target=args.target, per_resonator_qu=args.per_resonator_qu)
        start = time.perf_counter()
        result = evaluate_policy(policy, spec, n=args.n, seed=args.seed, num_envs=args.num_envs)
        seconds = time.perf_counter() - start
        steps = int(result.lengths.sum())  # every episode's steps: the policy ran once per filter-step
        ms = 1e3 * seconds / steps
        cold_ms, warm_ms = policy_step_ms(
            ExtractionPolicy(spec, target=args.target, per_resonator_qu=args.per_resonator_qu), spec, args.num_envs
        )
        failures = ", ".join(f"{k}: {v}" for k, v in result.failures_per_mask.items() if v)
        table.add_row(
            name,
            f"{result.success_rate:.1%} ({result.successes}/{result.n})",
            f"[{result.ci_low:.1%}, {result.ci_high:.1%}]",
            f"{result.mean_steps:.2f}",
            failures or "-",
            f"{seconds:.0f}",
            f"{ms:.1f}",
            f"{cold_ms:.1f}",
            f"{warm_ms:.2f}",
        )
        lines.append(
            f"{name} success={result.success_rate:.4f} ci=[{result.ci_low:.4f},{result.ci_high:.4f}] "
            f"mean_steps={result.mean_steps:.2f} "
            f"eval_ms_per_step={ms:.2f} first_step_ms={cold_ms:.2f} warm_step_ms={warm_ms:.2f}"
        )
    Console(width=180).print(table)
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
