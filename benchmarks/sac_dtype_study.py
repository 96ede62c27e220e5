"""SAC in float32 against SAC with bfloat16 products: steps to a success target, per seed, from one store.

Reads the SAC training runs of one filter (variants ``sb3-default`` = float32 and ``sb3-default-bf16``),
finds for each seed the first evaluation step at which ``eval/success_rate`` reaches each target
(a seed that never reaches it is a lower bound, written ``> last step``), the wall-clock seconds to
that step, and tests the difference of the paired per-seed steps (same seed, both arithmetics) with
an exact sign-flip permutation test of the mean difference (lower bounds enter at their last step,
which understates the slower arm).

    python benchmarks/sac_dtype_study.py --tracking-uri sqlite:////work/store/mlflow.db --filter 6p2z
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

VARIANTS = {"sb3-default": "float32", "sb3-default-bf16": "bfloat16"}


def first_step(steps: list[float], rates: list[float], target: float) -> tuple[float, bool]:
    """The first step whose rate reaches ``target`` (exact=True), else the last step (exact=False)."""
    for step, rate in zip(steps, rates):
        if rate >= target - 1e-12:
            return step, True
    return (steps[-1] if steps else float("nan")), False


def sign_flip_p(differences: np.ndarray) -> float:
    """Two-sided exact p-value of the mean of paired differences under random sign flips."""
    observed = abs(differences.mean())
    flips = [np.array(signs) for signs in itertools.product((1.0, -1.0), repeat=len(differences))]
    means = np.array([abs((differences * s).mean()) for s in flips])
    return float((means >= observed - 1e-9).mean())


def load(tracking_uri: str, filter_name: str) -> dict[tuple[str, int], dict]:
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    experiment = client.get_experiment_by_name(f"cftool-{filter_name}")
    runs = client.search_runs([experiment.experiment_id], "tags.algorithm = 'sac'", max_results=1000)
    out: dict[tuple[str, int], dict] = {}
    for run in runs:
        variant = run.data.tags.get("variant")
        if variant not in VARIANTS or run.data.tags.get("run_kind", "training") != "training":
            continue
        history = sorted(client.get_metric_history(run.info.run_id, "eval/success_rate"), key=lambda m: m.step)
        wall = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "time/wall_seconds")}
        out[(VARIANTS[variant], int(run.data.tags["seed"]))] = {
            "steps": [m.step for m in history],
            "rates": [m.value for m in history],
            "wall": wall,
            "status": run.info.status,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--filter", default="6p2z")
    parser.add_argument("--targets", default="0.9,0.99")
    args = parser.parse_args()
    targets = [float(t) for t in args.targets.split(",")]
    runs = load(args.tracking_uri, args.filter)
    seeds = sorted({seed for _, seed in runs})
    print(f"SAC on {args.filter}: float32 against bfloat16 products ({args.tracking_uri})\n")
    header = "| seed | arithmetic | last step | status |" + "".join(
        f" steps to {t:.0%} | wall to {t:.0%} |" for t in targets
    )
    print(header)
    print("|" + "---|" * (4 + 2 * len(targets)))
    paired: dict[float, list[tuple[float, float]]] = {t: [] for t in targets}
    for seed in seeds:
        found = {}
        for dtype in ("float32", "bfloat16"):
            run = runs.get((dtype, seed))
            if run is None or not run["steps"]:
                continue
            cells = []
            for target in targets:
                step, exact = first_step(run["steps"], run["rates"], target)
                found.setdefault(target, {})[dtype] = step
                wall = run["wall"].get(step)
                cells.append(f" {step:,.0f} |" if exact else f" > {step:,.0f} |")
                cells.append(f" {wall / 60:.1f} min |" if exact and wall else " – |")
            print(f"| {seed} | {dtype} | {run['steps'][-1]:,.0f} | {run['status']} |" + "".join(cells))
        for target in targets:
            pair = found.get(target, {})
            if len(pair) == 2:
                paired[target].append((pair["float32"], pair["bfloat16"]))
    print()
    for target in targets:
        pairs = np.array(paired[target])
        if len(pairs) < 2:
            print(f"{target:.0%}: fewer than two seeds with both arithmetics, no test")
            continue
        diff = pairs[:, 1] - pairs[:, 0]
        print(
            f"{target:.0%}: bfloat16 − float32 steps per seed {', '.join(f'{d:+,.0f}' for d in diff)}; "
            f"mean {diff.mean():+,.0f}; exact sign-flip p = {sign_flip_p(diff):.3f} over {len(diff)} seeds"
        )


if __name__ == "__main__":
    main()
