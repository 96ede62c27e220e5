"""Whether a change kept training's numbers: every logged metric (timings left out) of the same-named
runs in two SQLite stores, the worst relative difference per run.

    # the same seed and steps, before and after a change (each tree on PYTHONPATH in turn):
    cftool train-sac --filter 6p2z --seed 0 --steps 2000 --eval-every 1000 --eval-n 50 --threads 1 \\
        --tracking-uri sqlite:///old/mlflow.db
    python benchmarks/same_metrics.py old/mlflow.db new/mlflow.db
"""

from __future__ import annotations

import argparse
import math
import sqlite3


def load(path: str) -> dict[tuple[str, str, int], float]:
    """``{(run name, metric key, step): value}`` of every metric but timings and throughput."""
    with sqlite3.connect(path) as db:
        rows = db.execute(
            "select r.name, m.key, m.step, m.value from metrics m join runs r on r.run_uuid = m.run_uuid"
        ).fetchall()
    skip = ("time/", "per_second", "seconds")
    return {(name, key, step): value for name, key, step, value in rows if not any(s in key for s in skip)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old")
    parser.add_argument("new")
    args = parser.parse_args()
    old, new = load(args.old), load(args.new)
    common = set(old) & set(new)
    for run in sorted({k[0] for k in common}):
        keys = [k for k in common if k[0] == run]
        diffs = [
            (0.0 if math.isnan(old[k]) and math.isnan(new[k]) else abs(old[k] - new[k]) / max(abs(old[k]), 1e-12), k)
            for k in keys
        ]
        worst, where = max(diffs)
        print(
            f"{run}: {len(keys)} values, worst relative difference {worst:.3g}" + (f" at {where[1:]}" if worst else "")
        )
    for side, only in (("old", set(old) - set(new)), ("new", set(new) - set(old))):
        if only:
            print(f"only in {side}: {sorted({(k[0], k[1]) for k in only})}")


if __name__ == "__main__":
    main()
