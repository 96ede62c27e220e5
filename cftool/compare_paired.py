"""``cftool compare --paired RUN_A RUN_B``: two runs on the same evaluation filters, filter by filter.

Two success rates measured on the same filters are not independent: their Wilson intervals may
overlap while the filters one policy tunes and the other does not all go one way. McNemar's exact
test (:func:`cftool.compare_stats.mcnemar_exact`) uses exactly those discordant filters.

Where the per-filter outcomes come from:

* a training run: its in-training evaluations (``evaluations/eval-seed-S/step-N.npy``, written since
  :func:`cftool.evaluation.successes_artifact` exists; older runs have none) and its evaluation runs
  (``episodes.csv``) that played the policy it trained to act with (same ``plan_candidates``);
* an evaluation run: its ``episodes.csv`` (e.g. the actor alone against the planner of one run).

Filter j of evaluation seed S is the same filter in every run (``evaluation_seeds(S, n)[j]``), so
two evaluations on S share their first ``min(n_a, n_b)`` filters. The pair is taken at ``step`` (or
the highest step both have), on one filter set (the test filters when both have them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from cftool.compare_stats import McNemar, mcnemar_exact

if TYPE_CHECKING:  # pragma: no cover
    from rich.table import Table

    from cftool.tracking import TrackedRun

_NPY = re.compile(r"^evaluations/eval-seed-(\d+)/step-(\d+)\.npy$")


class PairedError(ValueError):
    """A paired comparison that cannot be made (a run without per-filter outcomes, no common step)."""


@dataclass
class Outcomes:
    """One evaluation of a run whose per-filter successes can be read (``load()``: bool ``[n]``)."""

    run_id: str
    name: str
    step: int
    eval_seed: int
    n: int
    source: str  # "training" (an in-training evaluation) or "evaluation run <id>"
    policy: str
    load: Callable[[], np.ndarray]
    start_time: int = 0


@dataclass
class PairedResult:
    a: Outcomes
    b: Outcomes
    test: McNemar


def _policy(plan_candidates: str | None) -> str:
    try:
        candidates = int(plan_candidates) if plan_candidates is not None else 1
    except ValueError:
        candidates = 1
    return f"planner ({candidates})" if candidates > 1 else "actor"


def _episode_successes(run: "TrackedRun", eval_seed: int, n: int) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        import pandas as pd

        from cftool.evaluation import evaluation_seeds

        episodes = pd.read_csv(run.fetch("episodes.csv")).sort_values("seed")
        if not np.array_equal(episodes["seed"].to_numpy(), evaluation_seeds(eval_seed, n)):
            raise PairedError(
                f"evaluation run {run.run_id}: its episodes.csv does not hold the {n} filters of eval seed {eval_seed}"
            )
        return episodes["success"].to_numpy().astype(bool)

    return load


def _evaluation_outcomes(info, uri: str) -> Outcomes | None:
    """The outcomes of one FINISHED evaluation run (``info``: an MLflow Run), None if it has no n."""
    from cftool import tracking

    tags, params = info.data.tags, info.data.params
    try:
        n = int(float(params.get("n", info.data.metrics.get("eval/n"))))
        step = int(float(tags.get("checkpoint_step", params.get("step", 0)) or 0))
        eval_seed = int(tags.get("eval_seed", params.get("seed", 0)))
    except (TypeError, ValueError):
        return None
    run = tracking.TrackedRun(info.info.run_id, uri, info.info.experiment_id, info.info.run_name)
    return Outcomes(
        run.run_id,
        run.name,
        step,
        eval_seed,
        n,
        f"evaluation run {run.run_id[:8]}",
        _policy(params.get("plan_candidates")),
        _episode_successes(run, eval_seed, n),
        info.info.start_time or 0,
    )


def _training_outcomes(run: "TrackedRun", info, uri: str) -> list[Outcomes]:
    """A training run's in-training evaluations with stored successes and its evaluation runs of the
    policy it trained to act with."""
    from cftool import tracking

    params = info.data.params
    policy = _policy(params.get("plan_candidates"))
    found: list[Outcomes] = []
    filters = {int(step): int(n) for step, n in run.metric_history("eval/n")}
    folders = [a.path for a in run.client.list_artifacts(run.run_id, "evaluations") if a.is_dir]
    for folder in folders:
        for artifact in run.client.list_artifacts(run.run_id, folder):
            match = _NPY.match(artifact.path)
            if match is None:
                continue
            eval_seed, step, path = int(match.group(1)), int(match.group(2)), artifact.path
            n = filters.get(step, 0)
            found.append(
                Outcomes(
                    run.run_id,
                    run.name,
                    step,
                    eval_seed,
                    n,
                    "training",
                    policy,
                    lambda path=path: np.load(run.fetch(path)).astype(bool),
                )
            )
    evaluations = tracking.list_runs(None, uri, filter_string=f"tags.{tracking.TRAINING_RUN_TAG} = '{run.run_id}'")
    for evaluation in evaluations:
        if evaluation.info.status != "FINISHED":
            continue
        outcomes = _evaluation_outcomes(evaluation, uri)
        if outcomes is not None and outcomes.policy == policy:
            found.append(outcomes)
    return found


def available_outcomes(ref: str, filter_name: str | None, uri: str) -> list[Outcomes]:
    """Every evaluation of run ``ref`` (id or name) with per-filter successes. Raises
    :class:`cftool.tracking.TrackingError` for a run that does not exist."""
    from cftool import tracking

    run = tracking.find_run(ref, filter_name, uri)
    info = run.get()
    if tracking.run_kind(info.data.tags) == tracking.RUN_KIND_EVALUATION:
        outcomes = _evaluation_outcomes(info, uri)
        return [] if outcomes is None else [outcomes]
    return _training_outcomes(run, info, uri)


def _choose(a: list[Outcomes], b: list[Outcomes], step: int | None) -> tuple[Outcomes, Outcomes]:
    """The pair at ``step`` (else the highest step both have), on the test filters where both have
    them; per run, the evaluation with the most filters there (the newest among equals)."""
    if step is not None:
        a, b = [o for o in a if o.step == step], [o for o in b if o.step == step]
    common = {(o.step, o.eval_seed) for o in a} & {(o.step, o.eval_seed) for o in b}
    if not common:
        return None, None  # type: ignore[return-value]
    key = max(common, key=lambda k: (k[0], k[1] == 0, -k[1]))

    def best(outcomes: list[Outcomes]) -> Outcomes:
        mine = [o for o in outcomes if (o.step, o.eval_seed) == key]
        return max(mine, key=lambda o: (o.n, o.start_time))

    return best(a), best(b)


def _describe(outcomes: list[Outcomes]) -> str:
    if not outcomes:
        return "none"
    keys = sorted({(o.step, o.eval_seed) for o in outcomes})
    shown = ", ".join(f"{s} (eval seed {e})" for s, e in keys[-6:])
    return ("…, " if len(keys) > 6 else "") + shown


def paired_comparison(filter_name: str | None, run_a: str, run_b: str, step: int | None, uri: str) -> PairedResult:
    """McNemar's exact test of runs ``run_a`` and ``run_b`` on their common filters (module docstring).
    Raises :class:`PairedError` (one line) or :class:`cftool.tracking.TrackingError`."""
    a, b = available_outcomes(run_a, filter_name, uri), available_outcomes(run_b, filter_name, uri)
    for ref, outcomes in ((run_a, a), (run_b, b)):
        if not outcomes:
            raise PairedError(
                f"run {ref} has no per-filter outcomes (runs trained before they were stored have none): "
                "evaluate a checkpoint of it with `cftool evaluate --run RUN --step S`"
            )
    first, second = _choose(a, b, step)
    if first is None:
        at = f" at step {step}" if step is not None else ""
        raise PairedError(
            f"runs {run_a} and {run_b} have no evaluation on the same filters{at}: {run_a} has steps "
            f"{_describe(a)}; {run_b} has {_describe(b)}"
        )
    x, y = first.load(), second.load()
    n = min(x.size, y.size)
    first.n, second.n = x.size, y.size
    return PairedResult(first, second, mcnemar_exact(x[:n], y[:n]))


def rich_paired_table(result: PairedResult) -> "Table":
    """The two runs' success on the common filters, the discordant counts and McNemar's p-value."""
    from rich.table import Table

    from cftool.compare import format_steps
    from cftool.evaluation import filter_set_label, wilson_interval

    t = result.test
    a, b = result.a, result.b
    caption = (
        f"On the first {t.n:,d} filters of {filter_set_label(a.eval_seed)} at step {format_steps(a.step)}: "
        f"both tuned {t.both:,d}, only A {t.only_a:,d}, only B {t.only_b:,d}, neither {t.neither:,d}. "
        f"McNemar's exact test (two-sided binomial test of the {t.only_a + t.only_b:,d} discordant filters): "
        f"p = {t.p_value:.4g}."
    )
    table = Table(title="Paired comparison on the same filters", caption=caption, caption_justify="left")
    for name in ("", "Run", "Name", "Policy", "From", "Success % [95 % Wilson]", "of filters"):
        table.add_column(name, overflow="fold")
    for tag, outcomes, successes in (("A", a, t.a_successes), ("B", b, t.b_successes)):
        low, high = wilson_interval(successes, t.n)
        table.add_row(
            tag,
            outcomes.run_id[:8],
            outcomes.name,
            outcomes.policy,
            outcomes.source,
            f"{100 * successes / t.n:.2f} [{100 * low:.2f}, {100 * high:.2f}]",
            f"{t.n:,d} (of {outcomes.n:,d})",
        )
    return table
