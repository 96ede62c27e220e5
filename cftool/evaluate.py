"""``cftool evaluate``: load an agent, run the shared evaluation engine, log an evaluation run.

What is evaluated (:func:`resolve_target`, exactly one source):

* ``--run RUN`` — a training run (id or name, :func:`cftool.tracking.find_run`): its ``algorithm``
  tag says SAC or Dreamer, its newest checkpoint (or the one at ``--step``) is loaded, and the filter
  is the spec snapshot stored with the run (``spec_artifact`` tag). ``--filter`` only narrows the
  search by name.
* ``--checkpoint PATH`` — a SAC checkpoint (``model.zip`` or its ``checkpoints/step-N/`` folder) or a
  Dreamer one (``agent.pt`` or its folder); the filter is ``--filter``/``--spec``, else the spec
  snapshot stored next to the checkpoint (``<artifacts>/spec/*.yaml``). A checkpoint inside a run's
  artifact folder (``…/<run id>/artifacts/checkpoints/step-N``) of the store is linked to that run.
* ``--policy NAME`` — any policy :func:`cftool.agents.base.make_policy` builds (the baselines), on
  ``--filter``/``--spec``, seeded with the evaluation seed.
* none of them — the newest FINISHED training run with a checkpoint (of ``--filter`` if given).

The numbers come from :func:`cftool.evaluation.evaluate_policy` — the engine training uses — on the
filters of :func:`cftool.evaluation.evaluation_seeds` (disjoint from every training seed), so the same
``--seed`` gives the same filters, and, for a deterministic agent, the same numbers whatever
``--num-envs`` is (a random policy's draws depend on the batch size).

The evaluation run (:func:`log_evaluation`) goes to the filter's experiment, named
``eval-<training run name>`` (``eval-<policy>`` for baselines), tagged with :func:`standard_tags`
(algorithm, variant and training seed copied from the training run; for a baseline, algorithm = the
policy name and seed = the evaluation seed) plus ``run_kind=evaluation``, ``training_run_id``,
``eval_seed``, ``checkpoint_step`` and ``policy``; params ``n``, ``seed``, ``num_envs``, ``step``;
metrics ``eval/success_rate``, ``eval/success_ci_low``, ``eval/success_ci_high``,
``eval/mean_return``, ``eval/mean_steps``, ``eval/n``, ``time/eval_seconds`` and the summary metrics
(:func:`cftool.tracking.log_summary`: success in %, its interval, env steps, n) at step = the
checkpoint's environment step (0 for a baseline); artifacts ``evaluation.json`` (the ``--json``
object), ``episodes.csv`` (seed, success, steps, return per episode), the spec file, and the
``--figure`` plot under ``plots/``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.messages import one_line as _one_line
from cftool.loading import Target, TargetError, from_checkpoint, from_run, newest_training_run, resolve_spec_file
from cftool.spec import FilterSpec

#: Episodes drawn by ``--figure`` (the first ones by evaluation seed) and panels per episode.
FIGURE_EPISODES = 3
FIGURE_STEPS = (0, 1, 2, 3)  # as the paper's Figure 3 (initial, after 1, 2 and 3 steps); the last step is added
#: Image formats ``--figure`` writes.
FIGURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg")
# The error every part of an evaluation raises, and what it plays: shared with `collect` (cftool.loading).
EvaluateError = TargetError


@dataclass
class EvaluateOutcome:
    """What :func:`evaluate` did: the statistics, the ``--json`` object and the files written."""

    target: Target
    result: Any  # cftool.evaluation.EvaluationResult
    num_envs: int
    wall_seconds: float
    payload: dict[str, Any]
    run: Any = None  # the evaluation's TrackedRun (None with log=False)
    dataset_path: Path | None = None
    figure_path: Path | None = None
    error: str | None = None  # the figure or the run could not be written (the numbers are still valid)

    @property
    def env_steps(self) -> int:
        return int(self.result.lengths.sum())


# --- what to evaluate ----------------------------------------------------------------------------


def resolve_target(
    run: str | None = None,
    checkpoint: str | Path | None = None,
    policy: str | None = None,
    filter_name: str | None = None,
    spec_file: str | Path | None = None,
    step: int | None = None,
    seed: int = 0,
    tracking_uri: str | None = None,
    notes: list[str] | None = None,
) -> Target:
    """The :class:`Target` of one ``cftool evaluate`` (see the module docstring); raises
    :class:`EvaluateError` with one line for anything that cannot be evaluated. ``--run NAME`` means
    the newest run of that name with a checkpoint; what was passed over goes into ``notes``."""
    given = [
        name
        for name, value in (("--run", run), ("--checkpoint", checkpoint), ("--policy", policy))
        if value is not None
    ]
    if len(given) > 1:
        raise EvaluateError(f"give one of --run, --checkpoint and --policy, not {' and '.join(given)}")
    if filter_name is not None and spec_file is not None:
        raise EvaluateError("give either --filter or --spec, not both")
    if step is not None and step < 0:
        raise EvaluateError("--step must be >= 0")
    if step is not None and (checkpoint is not None or policy is not None):
        raise EvaluateError(
            "--step picks a checkpoint of a training run: "
            "use it with --run (or give that checkpoint's folder to --checkpoint)"
        )
    if policy is not None:
        return _policy_target(policy, filter_name, spec_file, seed)
    if checkpoint is not None:
        return from_checkpoint(Path(checkpoint), filter_name, spec_file, tracking_uri)
    if spec_file is not None:
        raise EvaluateError(
            "a training run is evaluated on the spec snapshot stored with it: "
            "drop --spec (or give --checkpoint or --policy)"
        )
    from cftool import tracking

    try:
        if run is not None:
            tracked = tracking.find_run(run, filter_name, tracking_uri, require_checkpoint=True)
            if tracked.lookup_note and notes is not None:
                notes.append(tracked.lookup_note)
        else:
            tracked = newest_training_run(filter_name, tracking_uri)
    except tracking.RunNotFound as exc:
        raise EvaluateError(str(exc)) from None
    except tracking.TrackingError as exc:
        raise EvaluateError(str(exc), usage=False) from None
    return from_run(tracked, step, filter_name)


def set_planning(target: Target, candidates: int) -> None:
    """``--plan N``: the Dreamer agent of ``target`` acts with the best of N candidate actions
    (``plan_candidates``, :meth:`~cftool.agents.dreamer.behavior.ActorCritic.plan`)."""
    config = getattr(target.policy, "config", None)
    if target.algorithm != "dreamer" or not hasattr(config, "plan_candidates"):
        raise EvaluateError(
            f"--plan applies to Dreamer agents, which plan with their world model; not to {target.label}"
        )
    if candidates < 1:
        raise EvaluateError(f"--plan {candidates}: give at least 1 candidate (1: the actor's mode alone)")
    config.plan_candidates = int(candidates)


def planning_of(policy) -> int | None:
    """The candidate actions a Dreamer policy acts with (``plan_candidates``); None for other policies."""
    value = getattr(getattr(policy, "config", None), "plan_candidates", None)
    return None if value is None else int(value)


def _policy_target(name: str, filter_name: str | None, spec_file: str | Path | None, seed: int) -> Target:
    from cftool.agents.base import make_policy

    if filter_name is None and spec_file is None:
        raise EvaluateError(f"--policy {name} needs the filter to evaluate on: add --filter or --spec")
    spec, text, file_name = resolve_spec_file(filter_name, spec_file)
    try:
        policy = make_policy(name, spec, seed=seed)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise EvaluateError(" ".join(str(exc).strip("'\"").split())) from None
    return Target(
        policy, spec, policy_name=name, algorithm=name, variant="default", spec_text=text, spec_file_name=file_name
    )


# --- the evaluation ------------------------------------------------------------------------------


def _unwritable(path: Path) -> str | None:
    """Why ``path`` cannot be written, or None: an existing file must open for writing (opened for
    appending, so nothing changes), a new one must be creatable in its folder (a probe file,
    removed at once). Checked before the evaluation, so a figure that cannot be written fails in
    seconds and no evaluation run is logged without it."""
    import tempfile

    try:
        if path.exists():
            if path.is_dir():
                return "it is a folder"
            with open(path, "ab"):
                pass
        else:
            fd, probe = tempfile.mkstemp(prefix=".cftool-check-", suffix=path.suffix, dir=path.parent)
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


def check_options(n: int, seed: int, num_envs: int, figure: Path | None = None, dataset_id: str | None = None) -> None:
    """Argument checks that need no store and no model (raise :class:`EvaluateError`)."""
    from cftool.evaluation import evaluation_seeds

    if n < 1:
        raise EvaluateError("--n must be at least 1")
    if num_envs < 1:
        raise EvaluateError("--num-envs must be at least 1")
    if seed < 0:
        raise EvaluateError("--seed must be >= 0")
    try:
        evaluation_seeds(seed, n)
    except ValueError as exc:
        raise EvaluateError(str(exc)) from None
    if figure is not None:
        if figure.suffix.lower().lstrip(".") not in FIGURE_FORMATS:
            raise EvaluateError(
                f"--figure {figure}: unsupported image format; use one of {', '.join('.' + f for f in FIGURE_FORMATS)}"
            )
        if not figure.parent.resolve().is_dir():
            raise EvaluateError(f"--figure {figure}: no folder {figure.parent}")
        reason = _unwritable(figure)
        if reason is not None:
            raise EvaluateError(f"--figure {figure}: cannot write there ({reason})")
    if dataset_id is not None:
        from cftool.data import DatasetIdError, parse_dataset_id

        try:
            parse_dataset_id(dataset_id)
        except DatasetIdError as exc:
            raise EvaluateError(str(exc)) from None


def evaluate(
    target: Target,
    n: int = 10_000,
    seed: int = 0,
    num_envs: int = 256,
    tracking_uri: str | None = None,
    dataset_id: str | None = None,
    root: str | Path | None = None,
    figure: str | Path | None = None,
    progress: Callable[[Any], None] | None = None,
    log: bool = True,
) -> EvaluateOutcome:
    """Evaluate ``target`` on the ``n`` filters of evaluation seed ``seed`` (``num_envs`` at a time).

    ``dataset_id``: keep every trajectory as a Minari-layout dataset under ``root``; ``figure``: draw
    the first :data:`FIGURE_EPISODES` episodes step by step; ``progress`` is called with each
    finished episode's :class:`~cftool.evaluation.EpisodeSummary`. With ``log`` the result is logged
    as an evaluation run (:func:`log_evaluation`). A figure or a run that cannot be written after the
    evaluation leaves the numbers in the outcome and says why in ``outcome.error``. Raises
    :class:`EvaluateError`, :class:`~cftool.tracking.TrackingError` (a store that cannot be opened),
    :class:`~cftool.data.DatasetError` (a dataset that exists), ``OSError`` (a disk that refuses the
    data; the episodes written so far are kept) and ``KeyboardInterrupt``.
    """
    from cftool.evaluation import evaluate_policy, evaluation_seeds

    figure = Path(figure) if figure is not None else None
    check_options(n, seed, num_envs, figure, dataset_id)
    if log:  # an unreachable store fails now, not after the evaluation
        from cftool import tracking

        tracking.check_store(tracking_uri)  # creates nothing: no empty store is left if the evaluation fails
    writer = _open_dataset(target, dataset_id, root, n, seed) if dataset_id is not None else None
    shown = set(int(s) for s in evaluation_seeds(seed, min(n, FIGURE_EPISODES))) if figure is not None else set()
    records: dict[int, Any] = {}

    def on_episode(record) -> None:
        if writer is not None:
            writer.append_episode(record, {"filter": target.spec.name, "policy": target.policy_name})
        if record.seed in shown:
            records[record.seed] = record

    record = writer is not None or figure is not None
    t0 = time.perf_counter()
    try:
        result = evaluate_policy(
            target.policy,
            target.spec,
            n=n,
            seed=seed,
            num_envs=num_envs,
            progress=progress,
            record=record,
            on_episode=on_episode if record else None,
        )
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()  # the episodes listed so far stay readable
        raise
    wall = time.perf_counter() - t0
    outcome = EvaluateOutcome(
        target, result, num_envs, wall, payload={}, dataset_path=None if writer is None else writer.data_path
    )
    if figure is not None:
        try:
            first = int(evaluation_seeds(seed, 1)[0])
            labels = [f"episode {s - first}" for s in sorted(records)]
            write_episode_figure(
                target.spec, [records[s] for s in sorted(records)], figure, labels=labels, title=target.label
            )
            outcome.figure_path = figure
        except (OSError, ValueError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else _one_line(exc)
            outcome.error = f"cannot write figure {figure}: {reason}"
    outcome.payload = result_payload(outcome)
    if log:
        try:
            outcome.run = log_evaluation(outcome, tracking_uri)
            outcome.payload["evaluation_run_id"] = outcome.run.run_id
        except Exception as exc:  # noqa: BLE001 - keep the numbers: the caller reports them, then the error
            from cftool.tracking import describe_uri, resolve_tracking_uri

            outcome.error = (
                f"cannot log the evaluation run to {describe_uri(resolve_tracking_uri(tracking_uri))}: {_one_line(exc)}"
            )
    return outcome


def _open_dataset(target: Target, dataset_id: str, root, n: int, seed: int):
    """A new dataset for the trajectories (fails before any episode is played if it exists)."""
    from cftool import __version__
    from cftool.data.metadata import author, env_spec_json
    from cftool.data import DatasetExistsError, DatasetWriter, data_dir
    from cftool.envs.single import make_spaces

    path = data_dir(dataset_id, root)
    if (path / "metadata.json").exists() or (path / "main_data.hdf5").exists():
        raise DatasetExistsError(f"dataset {dataset_id} already exists at {path}; choose another --save-dataset id")
    spec = target.spec
    obs_space, act_space = make_spaces(spec)
    block = {
        "format_version": 1,
        "cftool_version": __version__,
        "filter": spec.name,
        "spec": spec.model_dump(mode="json"),
        "seed": seed,
        "seed_scheme": "cftool.evaluation.evaluation_seeds",
        "episodes_requested": n,
        "masks": [m.label for m in spec.masks],
        # No "policy" key: `cftool collect --resume` (training seeds) refuses this dataset.
        "evaluation": {
            "policy": target.policy_name,
            "algorithm": target.algorithm,
            "variant": target.variant,
            "training_run_id": target.training_run_id,
            "checkpoint": target.checkpoint,
            "step": target.step,
        },
    }
    return DatasetWriter.create(
        path,
        dataset_id=dataset_id,
        observation_space=obs_space,
        action_space=act_space,
        algorithm_name=target.policy_name,
        author=author(),
        description=f"cftool evaluate: {target.label} on the {spec.name} cavity filter, evaluation seed {seed}",
        env_spec=env_spec_json(spec, None),
        extra={"cftool": block},
    )


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def result_payload(outcome: EvaluateOutcome) -> dict[str, Any]:
    """The ``--json`` object (NaN, e.g. ``mean_steps`` without a success, becomes null)."""
    t, r = outcome.target, outcome.result
    return {
        "policy": t.policy_name,
        "algorithm": t.algorithm,
        "variant": t.variant,
        "filter": t.spec.name,
        "training_run_id": t.training_run_id,
        "training_run_name": t.training_run_name,
        "checkpoint": t.checkpoint,
        "step": t.step,
        "plan_candidates": planning_of(t.policy),
        "n": r.n,
        "seed": r.seed,
        "num_envs": outcome.num_envs,
        "successes": r.successes,
        "success_rate": r.success_rate,
        "ci_low": r.ci_low,
        "ci_high": r.ci_high,
        "mean_steps": _finite(r.mean_steps),
        "mean_return": _finite(r.mean_return),
        "failures_per_mask": dict(r.failures_per_mask),
        "env_steps": outcome.env_steps,
        "wall_seconds": round(outcome.wall_seconds, 3),
    }


def log_evaluation(outcome: EvaluateOutcome, tracking_uri: str | None = None):
    """Log ``outcome`` as an evaluation run (tags, params, metrics, artifacts: see the module docstring)."""
    from cftool import tracking

    t, r = outcome.target, outcome.result
    extra: dict[str, Any] = {
        tracking.RUN_KIND_TAG: tracking.RUN_KIND_EVALUATION,
        "eval_seed": r.seed,
        "checkpoint_step": t.step,
        "policy": t.policy_name,
    }
    if t.training_run_id:
        extra[tracking.TRAINING_RUN_TAG] = t.training_run_id
    if t.checkpoint:
        extra["checkpoint"] = t.checkpoint
    if t.spec_text is not None:
        extra[tracking.SPEC_HASH_TAG] = tracking.spec_hash(t.spec_text)
    seed = t.training_seed if t.training_seed is not None else r.seed
    tags = tracking.standard_tags(t.algorithm, t.spec.name, seed, t.variant, extra=extra)
    run = tracking.start_run(t.spec.name, t.run_name, tags=tags, tracking_uri=tracking_uri)
    try:
        params = {"n": r.n, "seed": r.seed, "num_envs": outcome.num_envs, "step": t.step, "policy": t.policy_name}
        if (plan := planning_of(t.policy)) is not None:
            params["plan_candidates"] = plan
        run.log_params(params)
        run.log_metrics({**r.metrics(), "eval/n": r.n, "time/eval_seconds": outcome.wall_seconds}, step=t.step)
        tracking.log_summary(run, r, t.step)
        payload = {**outcome.payload, "evaluation_run_id": run.run_id}
        run.write_text("evaluation.json", json.dumps(payload, indent=2, allow_nan=False) + "\n")
        rows = ["seed,success,steps,return"] + [
            f"{s},{int(ok)},{length},{ret:.6g}"
            for s, ok, length, ret in zip(_seeds(r), r.success, r.lengths, r.returns)
        ]
        run.write_text("episodes.csv", "\n".join(rows) + "\n")
        if t.spec_text is not None:
            run.write_text(f"spec/{t.spec_file_name or t.spec.name + '.yaml'}", t.spec_text)
        if outcome.figure_path is not None:
            run.log_artifact(outcome.figure_path, "plots")
    except BaseException:
        try:
            run.finish("FAILED")
        except Exception:  # noqa: BLE001 - the original error matters more
            pass
        raise
    run.finish("FINISHED")
    return run


def _seeds(result) -> np.ndarray:
    from cftool.evaluation import evaluation_seeds

    return evaluation_seeds(result.seed, result.n)


# --- the figure ----------------------------------------------------------------------------------


def figure_steps(length: int) -> list[int]:
    """The steps drawn for an episode of ``length`` steps: :data:`FIGURE_STEPS` and the last one."""
    return sorted({t for t in FIGURE_STEPS if t <= length} | {length})


def episode_figure(spec: FilterSpec, records: list, labels: list[str] | None = None, title: str | None = None):
    """The paper's Figure 3 for a few episodes: one row per episode (``records``:
    :class:`~cftool.data.Episode` objects, ``labels``: a name per row), one panel per drawn step
    (:func:`figure_steps`) showing |S11| and |S21| in dB of the measured response against MHz, with
    the masks and its failed masks marked (:mod:`cftool.plotting`). Returns a matplotlib figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cftool.envs.observation import observation_sparams
    from cftool.plotting import FAILED_PANEL_LABEL, add_legend, plot_response
    from cftool.sim.masks import MaskEvaluator

    if not records:
        raise ValueError("no episode to draw")
    evaluator = MaskEvaluator(spec)
    steps = [figure_steps(len(r.actions)) for r in records]
    cols = max(len(s) for s in steps)
    fig = Figure(figsize=(3.6 * cols, 2.9 * len(records)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(records), cols, squeeze=False)
    labels = labels or [f"seed {r.seed}" for r in records]
    for row, (record, drawn, label) in enumerate(zip(records, steps, labels)):
        outcome = ("tuned" if record.terminations[-1] else "not tuned") + f" in {len(record.actions)} steps"
        for col in range(cols):
            ax = axes[row][col]
            if col >= len(drawn):
                ax.set_axis_off()
                continue
            t = drawn[col]
            sparams = observation_sparams(spec, record.observations[t])
            met = bool(evaluator.evaluate(sparams).tuned[0])
            when = "initial" if t == 0 else f"after {t} step{'s' if t > 1 else ''}"
            plot_response(
                spec, sparams, ax=ax, title=f"{when}{' — tuned' if met else ''}", fail_label=FAILED_PANEL_LABEL
            )
            if col == 0:
                ax.set_ylabel(f"{label} ({outcome})\nS-parameter (dB)")
            else:
                ax.set_ylabel("")
    drawn_axes = [ax for row_axes in axes for ax in row_axes if ax.axison]
    low, high = min(ax.get_ylim()[0] for ax in drawn_axes), max(ax.get_ylim()[1] for ax in drawn_axes)
    for ax in drawn_axes:  # one scale for every panel, from all their data and the masks
        ax.set_ylim(low, high)
    add_legend(fig, drawn_axes, loc="outside lower center", ncols=0)  # traces, masks, failed: one row
    if title:
        fig.suptitle(f"{title} on {spec.name}")
    return fig


def write_episode_figure(
    spec: FilterSpec,
    records: list,
    path: str | Path,
    labels: list[str] | None = None,
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Draw :func:`episode_figure` into ``path`` (format from the suffix)."""
    path = Path(path)
    episode_figure(spec, records, labels, title).savefig(path, dpi=dpi)
    return path


# --- the report ----------------------------------------------------------------------------------


class EvaluationProgress:
    """A progress bar on stderr (:class:`cftool.progress.ProgressBar`): episodes done, success so
    far, elapsed and remaining time."""

    def __init__(self, total: int, description: str = "evaluate"):
        from cftool.progress import ProgressBar

        self.total = total
        self.description = description
        self.done = 0
        self.successes = 0
        self._bar = ProgressBar(description, total, ("episodes · success {task.fields[success]}",), every_s=0.1)

    def __enter__(self) -> "EvaluationProgress":
        self._bar.start(success="–")
        return self

    def update(self, summary) -> None:
        """Count one finished episode (an :class:`~cftool.evaluation.EpisodeSummary`)."""
        self.done += 1
        self.successes += int(summary.success)
        self._bar.update(self.done, force=self.done == self.total, success=f"{self.successes / self.done:.1%}")

    def stop(self) -> None:
        self._bar.draw(self.done)
        self._bar.stop()

    def __exit__(self, *exc) -> None:
        self.stop()


def print_report(outcome: EvaluateOutcome, console=None) -> None:
    """The Rich table of an evaluation: success with its 95 % Wilson interval, steps, return,
    failures per mask, n, seed, wall time; then the files and the run written."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    t, r = outcome.target, outcome.result
    table = Table(title=f"Evaluation of {t.label} on {t.spec.name}", title_justify="left", show_header=False)
    table.add_column("quantity", no_wrap=True)
    table.add_column("value", justify="right")
    table.add_row("success rate", f"[bold]{100 * r.success_rate:.2f} %[/bold] ({r.successes:,d} of {r.n:,d})")
    table.add_row("95 % interval (Wilson)", f"[{100 * r.ci_low:.2f}, {100 * r.ci_high:.2f}] %")
    table.add_row("mean steps to tune", "–" if not np.isfinite(r.mean_steps) else f"{r.mean_steps:.2f}")
    table.add_row("mean return", f"{r.mean_return:.2f}")
    table.add_section()
    failed = r.n - r.successes
    for label, count in r.failures_per_mask.items():
        share = f" ({count / failed:.0%} of failures)" if failed else ""
        table.add_row(f"failures: {label}", f"{count:,d}{share}")
    table.add_section()
    table.add_row("n", f"{r.n:,d}")
    table.add_row("seed", str(r.seed))
    table.add_row("checkpoint step", f"{t.step:,d}")
    if (plan := planning_of(t.policy)) is not None:
        table.add_row("acting", "the actor's mode" if plan == 1 else f"best of {plan} candidates (one imagined step)")
    rate = outcome.env_steps / outcome.wall_seconds if outcome.wall_seconds > 0 else 0.0
    table.add_row(
        "wall time",
        f"{outcome.wall_seconds:.1f} s ({min(outcome.num_envs, r.n)} filters at a time, {rate:,.0f} env steps/s)",
    )
    console.print(table)
    if outcome.run is not None:
        from cftool.tracking import describe_uri

        console.print(
            f"Logged evaluation run {outcome.run.name} (id {outcome.run.run_id}) "
            f"at {describe_uri(outcome.run.tracking_uri)}",
            highlight=False,
            soft_wrap=True,
        )
    if outcome.dataset_path is not None:
        console.print(f"Wrote {r.n:,d} episodes to dataset {outcome.dataset_path}", highlight=False, soft_wrap=True)
    if outcome.figure_path is not None:
        console.print(f"Wrote {outcome.figure_path}", highlight=False, soft_wrap=True)
