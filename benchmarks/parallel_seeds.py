"""Wall-clock of ``--seeds`` one after another against ``--seeds … --parallel 2``, measured in one run.

Both sides are the command as a user runs it: a subprocess ``python -m cftool train-sac --seeds 0-3
…`` in a temporary folder of its own with the default SQLite store (``./mlflow.db``), tiny SAC seeds
(a 16-unit network, evaluations on 4 filters), one torch thread per seed (``--threads 1``,
``OMP_NUM_THREADS=1``). The time includes starting Python and the imports; the parallel side also
starts a local Ray (2 CPUs) and the ``mlflow server`` that serves the SQLite store to the workers, and
each of its seeds starts a worker process of its own. The two sides must train the same runs: every
seed's final success and mean return are compared (equal, since each seed is the same training). Each
seed's own training time (its run's ``time/wall_seconds``) is printed too: it separates the fixed
costs (Python, Ray, the server) from two seeds sharing the cores.

On the 2-core development machine run it inside ``/work/runs/quiet.sh`` (the background trainings
paused). The last line is machine-readable::

    parallel_seeds seeds=4 steps=<steps> sequential_seconds=<s> parallel_seconds=<s>
        speedup=<sequential / parallel> same_results=<true|false>

(on one line).

Run: ``python benchmarks/parallel_seeds.py [--seeds 0-3] [--steps 1000] [--parallel 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cftool.multiseed import parse_seeds


def train(folder: Path, seeds: str, steps: int, parallel: int | None) -> tuple[float, dict[int, tuple[float, ...]]]:
    """(wall seconds, seed → (final success rate, final mean return, the run's own seconds)) of one
    ``train-sac --seeds`` subprocess."""
    command = [
        sys.executable,
        "-m",
        "cftool",
        "train-sac",
        "--filter",
        "6p2z",
        "--seeds",
        seeds,
        "--steps",
        str(steps),
        "--eval-every",
        str(max(1, steps // 2)),
        "--eval-n",
        "4",
        "--net-arch",
        "16",
        "--buffer-size",
        str(steps),
        "--threads",
        "1",
        "--no-progress",
    ]
    if parallel is not None:
        command += ["--parallel", str(parallel)]
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")}
    env["OMP_NUM_THREADS"] = "1"
    start = time.perf_counter()
    done = subprocess.run(command, cwd=folder, capture_output=True, text=True, env=env, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"train-sac failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}")
    return seconds, final_numbers(folder)


def final_numbers(folder: Path) -> dict[int, tuple[float, ...]]:
    """Each child run's last ``eval/success_rate``, ``eval/mean_return`` and ``time/wall_seconds`` (the
    run's own time, from its start to its last log: no Python start, no Ray, no server), from the store."""
    code = (
        "import json; from cftool import tracking; runs = tracking.list_runs('6p2z', 'sqlite:///mlflow.db');"
        "print(json.dumps({r.data.tags['seed']: [r.data.metrics[k] for k in ('eval/success_rate',"
        " 'eval/mean_return', 'time/wall_seconds')] for r in runs if 'mlflow.parentRunId' in r.data.tags}))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=folder, capture_output=True, text=True, check=True).stdout
    return {int(seed): tuple(values) for seed, values in json.loads(out).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-3")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--parallel", type=int, default=2)
    args = parser.parse_args()
    n = len(parse_seeds(args.seeds))
    print(f"{platform.node()}: {os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    root = Path(tempfile.mkdtemp(prefix="cftool-parallel-bench-"))
    try:
        (root / "sequential").mkdir()
        (root / "parallel").mkdir()
        seq_seconds, seq = train(root / "sequential", args.seeds, args.steps, None)
        print(f"sequential  --seeds {args.seeds}: {seq_seconds:7.1f} s")
        par_seconds, par = train(root / "parallel", args.seeds, args.steps, args.parallel)
        print(f"--parallel {args.parallel} --seeds {args.seeds}: {par_seconds:7.1f} s")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    same = {s: v[:2] for s, v in seq.items()} == {s: v[:2] for s, v in par.items()} and len(seq) == n
    nan = (float("nan"),) * 3
    for seed in sorted(seq):
        p = par.get(seed, nan)
        print(
            f"  seed {seed}: success {seq[seed][0]:.3f} / {p[0]:.3f}, mean return {seq[seed][1]:.2f} / {p[1]:.2f},"
            f" the run's own time {seq[seed][2]:.1f} s / {p[2]:.1f} s (sequential / parallel)"
        )
    seq_runs, par_runs = sum(v[2] for v in seq.values()), sum(v[2] for v in par.values())
    print(
        f"the runs' own time, summed: sequential {seq_runs:.1f} s (the rest of the command"
        f" {seq_seconds - seq_runs:.1f} s); parallel {par_runs:.1f} s, {args.parallel} at once"
    )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(
        f"parallel_seeds seeds={n} steps={args.steps} sequential_seconds={seq_seconds:.1f}"
        f" parallel_seconds={par_seconds:.1f} speedup={seq_seconds / par_seconds:.2f}"
        f" same_results={'true' if same else 'false'}"
    )


if __name__ == "__main__":
    main()
