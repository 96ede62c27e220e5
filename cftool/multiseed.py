"""``--seeds`` of ``train-sac`` and ``train-dreamer``: the paper's multi-seed protocol as one command.

The seeds train one after another. A *parent* run (tag ``run_kind=parent``, with the ``algorithm``,
``variant`` and ``filter`` tags of its children and ``seeds`` = the seed list) is created first;
each seed is then an ordinary training run, created with the tag ``mlflow.parentRunId`` = the
parent's id — MLflow's own nesting, so ``mlflow ui`` shows the seeds under the parent, and every
reader of training runs (``cftool evaluate``, ``cftool compare``, ``--resume``) sees them as usual.
The parent gets ``child.<seed>`` tags (the seeds' run ids) as they start and ``seeds.json`` (the
summary) when it ends; it is FINISHED when every seed finished, KILLED when one was interrupted.

A Ctrl-C stops the seed in progress the way a single training stops (at the next step, after saving
a checkpoint); the seeds after it are not started. The result says which seed to ``--resume`` and
which seeds are left.

With ``--parallel`` > 1 or ``--ray-address`` the same parent and child runs are trained side by side
as Ray tasks (:mod:`cftool.parallel`, which shares :func:`open_parent` and :func:`close_parent`).
"""

from __future__ import annotations

import json
import re
import signal
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

#: Tag of a child run pointing at its parent (MLflow's convention for nested runs).
PARENT_RUN_TAG = "mlflow.parentRunId"
_RANGE = re.compile(r"^(\d+)-(\d+)$")


def parse_seeds(text: str, max_seed: int = 213) -> list[int]:
    """``"0-9"`` → ``[0, …, 9]``, ``"0,3,5"`` → ``[0, 3, 5]``, ``"4"`` → ``[4]`` (ranges and lists
    mix: ``"0-2,7"``). Raises ValueError with one line for anything else, repeats, or seeds outside
    ``0..max_seed``."""
    seeds: list[int] = []
    parts = [p.strip() for p in str(text).split(",")]
    for part in parts:
        match = _RANGE.match(part)
        if match:
            lo, hi = int(match.group(1)), int(match.group(2))
            if lo > hi:
                raise ValueError(f"--seeds {text!r}: the range {part} runs backwards (write {hi}-{lo})")
            seeds.extend(range(lo, hi + 1))
        elif part.isdigit():
            seeds.append(int(part))
        else:
            raise ValueError(f"--seeds {text!r}: give seeds as a range (0-9), a list (0,3,5) or one seed (4)")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ValueError(f"--seeds {text!r}: seed {repeated[0]} is given twice")
    high = [s for s in seeds if s > max_seed]
    if high:
        raise ValueError(f"--seeds {text!r}: seed {high[0]} is out of range (training seeds are 0..{max_seed})")
    return seeds


def format_seeds(seeds: Sequence[int]) -> str:
    """The shortest ``--seeds`` text for ``seeds``: ``[0..9]`` → ``"0-9"``, ``[0, 3, 5]`` → ``"0,3,5"``."""
    out: list[str] = []
    seeds = list(seeds)
    i = 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        out.append(str(seeds[i]) if j - i < 2 else f"{seeds[i]}-{seeds[j]}")
        if j - i == 1:
            out.append(str(seeds[j]))
        i = j + 1
    return ",".join(out)


@dataclass
class SeedOutcome:
    """One seed's training: its TrainResult (SAC or Dreamer)."""

    seed: int
    result: Any

    @property
    def interrupted(self) -> bool:
        return bool(self.result.interrupted)


@dataclass
class MultiSeedResult:
    parent_run_id: str
    parent_name: str
    tracking_uri: str
    seeds: list[int]
    outcomes: list[SeedOutcome] = field(default_factory=list)
    interrupted: bool = False
    interrupted_seed: int | None = None  # the seed whose run was stopped with a checkpoint (resume it), if any
    interrupted_run_id: str | None = None
    signal: int | None = None  # the signal that stopped it (SIGINT for Ctrl-C)
    # Seeds side by side (cftool.parallel): every interrupted seed with a checkpoint (seed → run id), the
    # seeds that failed (seed → one line; their runs are FAILED) and the retries after a worker died.
    interrupted_runs: dict[int, str] = field(default_factory=dict)
    failed: dict[int, str] = field(default_factory=dict)
    retries: dict[int, int] = field(default_factory=dict)

    @property
    def resumable(self) -> dict[int, str]:
        """Interrupted seeds to continue with ``--resume`` (seed → run id)."""
        if self.interrupted_runs:
            return dict(sorted(self.interrupted_runs.items()))
        if self.interrupted_seed is not None and self.interrupted_run_id is not None:
            return {self.interrupted_seed: self.interrupted_run_id}
        return {}

    @property
    def remaining(self) -> list[int]:
        """Seeds not started (an interrupted seed is resumed with --resume, a failed one is not
        listed either)."""
        started = {o.seed for o in self.outcomes} | (
            {self.interrupted_seed} if self.interrupted_seed is not None else set()
        )
        started |= set(self.interrupted_runs) | set(self.failed)
        return [s for s in self.seeds if s not in started]

    def summary(self) -> list[dict[str, Any]]:
        """One row per started seed: run, steps, final success with its 95 % interval and n, time."""
        rows = []
        for o in self.outcomes:
            r, ev = o.result, o.result.last_eval
            rows.append(
                {
                    "seed": o.seed,
                    "run_id": r.run_id,
                    "run_name": r.run_name,
                    "steps": r.steps,
                    "total_steps": r.total_steps,
                    "interrupted": bool(r.interrupted),
                    "wall_seconds": round(float(r.wall_seconds), 1),
                    "success_rate": None if ev is None else ev.success_rate,
                    "ci_low": None if ev is None else ev.ci_low,
                    "ci_high": None if ev is None else ev.ci_high,
                    "eval_n": None if ev is None else ev.n,
                }
            )
        return rows


def train_seeds(
    algorithm: str,
    variant: str,
    filter_name: str,
    seeds: Sequence[int],
    train_one: Callable[[int, dict[str, str]], Any],
    tracking_uri: str | None = None,
    params: Mapping[str, Any] | None = None,
    extra_tags: Mapping[str, Any] | None = None,
) -> MultiSeedResult:
    """Train ``seeds`` one after another under one parent run (see the module docstring).

    ``train_one(seed, tags)`` trains one seed into a new run created with ``tags`` (the parent link)
    and returns its TrainResult (``run_id``, ``run_name``, ``steps``, ``interrupted``, ``last_eval``, …).
    ``params``: the parent's MLflow params (the shared config). An exception from a seed marks the
    parent FAILED and propagates; a KeyboardInterrupt outside a seed's own handler (while a run
    starts, between seeds) stops the protocol like a Ctrl-C inside one.
    """
    seeds = list(seeds)
    parent, out = open_parent(algorithm, variant, filter_name, seeds, tracking_uri, extra_tags)
    text = format_seeds(seeds)
    status = "FAILED"
    try:
        if params:
            parent.log_params(params)
        for seed in seeds:
            try:
                result = train_one(seed, {PARENT_RUN_TAG: parent.run_id, "parent_seeds": text})
            except KeyboardInterrupt:  # while the seed's run started (no handler yet): no checkpoint unless it has one
                out.interrupted, out.signal = True, int(signal.SIGINT)
                out.interrupted_run_id = _resumable_child(parent, seed, out.tracking_uri)
                out.interrupted_seed = seed if out.interrupted_run_id else None
                break
            parent.set_tags({f"child.{seed}": result.run_id})
            out.outcomes.append(SeedOutcome(seed, result))
            if result.interrupted:
                out.interrupted, out.interrupted_seed, out.interrupted_run_id = True, seed, result.run_id
                out.signal = getattr(result, "signal", None) or int(signal.SIGINT)
                break
        status = "KILLED" if out.interrupted else "FINISHED"
    finally:
        close_parent(parent, out, status)
    return out


def open_parent(
    algorithm: str,
    variant: str,
    filter_name: str,
    seeds: Sequence[int],
    tracking_uri: str | None = None,
    extra_tags: Mapping[str, Any] | None = None,
):
    """Create the parent run of ``seeds`` (see the module docstring); returns it with an empty
    :class:`MultiSeedResult`. Shared by the sequential protocol and :mod:`cftool.parallel`."""
    from cftool import tracking
    from cftool.agents import registry

    seeds = list(seeds)
    if not seeds:
        raise ValueError("--seeds: no seed given")
    uri = tracking.resolve_tracking_uri(tracking_uri)
    text = format_seeds(seeds)
    tags = tracking.standard_tags(
        algorithm,
        filter_name,
        text,
        variant,
        extra={
            tracking.RUN_KIND_TAG: tracking.RUN_KIND_PARENT,
            "seeds": ",".join(map(str, seeds)),
            **(extra_tags or {}),
        },
    )
    kind = registry.get(algorithm)
    part = variant if kind is None else kind.name_part(variant)
    name = "-".join([algorithm] + ([part] if part else []) + [f"seeds{text}"])
    parent = tracking.start_run(filter_name, name, tags=tags, tracking_uri=uri)
    return parent, MultiSeedResult(parent.run_id, parent.name, uri, seeds)


def close_parent(parent, out: MultiSeedResult, status: str) -> None:
    """Write ``seeds.json`` (the summary) and end the parent run with ``status``, quietly: the runs
    themselves are what matters, and an error that led here matters more."""
    try:
        summary = {"seeds": out.seeds, "runs": out.summary(), "remaining": out.remaining}
        parent.write_text("seeds.json", json.dumps(summary, indent=1) + "\n")
    except Exception:  # noqa: BLE001 - the runs themselves are what matters
        pass
    try:
        parent.finish(status)
    except Exception:  # noqa: BLE001 - e.g. a store that went away; the original error matters more
        pass


def _resumable_child(parent, seed: int, uri: str) -> str | None:
    """The run of ``seed`` under ``parent`` if it holds a checkpoint to resume from, else None."""
    from cftool import tracking
    from cftool.training.checkpoints import CHECKPOINT_TAG

    try:
        for run in tracking.list_runs(None, uri, filter_string=f"tags.`{PARENT_RUN_TAG}` = '{parent.run_id}'"):
            if run.data.tags.get("seed") == str(seed) and run.data.tags.get(CHECKPOINT_TAG):
                return run.info.run_id
    except Exception:  # noqa: BLE001 - no store: nothing to resume
        return None
    return None
