"""``cftool compare``: the paper's sample-complexity table and learning curves from the tracked runs.

The computations are pure functions of pandas DataFrames (:class:`CompareData`), so they are
tested without MLflow; :func:`load_store` is the one function that reads the store (through
:mod:`cftool.tracking`) and :func:`log_comparison` the one that writes to it.

What is read (the run contract of :mod:`cftool.tracking`)
    *Training runs* (``run_kind`` training, or no ``run_kind`` tag) are grouped by their ``algorithm``
    and ``variant`` tags; their ``eval/success_rate`` history (step = environment steps) is the
    learning curve of one seed. When several training runs share a group and a seed (a rerun), the
    newest finished one that has evaluated is used, else the newest one that has evaluated; the
    others are listed as notes. Runs that have not evaluated yet are left out (a note says so).
    *Evaluation runs* (``run_kind`` evaluation) with a ``training_run_id`` give the final success
    rate of that training run: the evaluation at the highest training step evaluated (the newest one
    among evaluations of the same step), with its ``eval/n`` filters. A training run without an
    evaluation run falls back to its last in-training evaluation (``eval/n``, else the ``eval_n``
    param, filters); the ``final from`` column says which. Evaluation runs without a training run
    (baseline policies: random, oracle, ...) are rows of their own, with a final success and no
    steps: the newest evaluation per ``seed`` tag, pooled over seeds (an evaluation of a checkpoint
    file outside the store is such a row too, labelled ``<group> (checkpoints)``).
    *Parent* runs of multi-seed trainings and earlier *comparison* runs are ignored. Runs of another
    version of the filter's spec file (``spec_sha256`` tag) are left out unless asked for: a
    recalibrated spec is another task.

What is computed, per group (algorithm, variant)
    Final success: successes and filters pooled over the seeds (``round(rate · n)`` per seed) with a
    95 % Wilson interval (:func:`cftool.evaluation.wilson_interval`), and the mean of the per-seed
    rates.

    Steps to a target: per seed, the first evaluation step whose success rate is at least the target
    (the in-training evaluations only, not the 10 000-filter evaluation runs). The rule for seeds
    that never reach the target: they are counted (``reached`` = k of N) and the group's median and
    interval are reported **only when every seed reached it**. A median over the seeds that reached
    it would be biased low (it drops exactly the slow seeds), and a censored median would need every
    unreached seed to have trained longer than the steps the median uses, which runs of different
    lengths do not guarantee; so a group with an unreached seed shows "k/N reached" and no number.
    The interval is a percentile bootstrap over seeds of the median (``scipy.stats.bootstrap``,
    9 999 resamples, fixed seed :data:`BOOTSTRAP_SEED`: reproducible, and always within the seeds'
    minimum and maximum; BCa is unstable for the few, tied values of 10 seeds); with one seed, or
    seeds that all agree, the interval is the value itself.

    Ratio against SAC: the reference group's median steps divided by the group's (the paper's
    "4× fewer steps"); the reference is algorithm ``sac`` with variant ``sb3-default`` or
    ``default`` (else the only SAC group there is). Undefined (NaN) where either median is.

    Curve: at every evaluation step common to the group's seeds, the mean success rate over the seeds
    and a 95 % t-interval over seeds (``scipy.stats.t``; clipped to [0, 1]); with one seed the band
    is that evaluation's own 95 % Wilson interval.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd
    from rich.table import Table

    from cftool.tracking import TrackedRun

#: Success-rate targets of the paper's tables.
DEFAULT_TARGETS = (0.9, 0.99)
#: Seed of the bootstrap resampling (so the intervals are reproducible).
BOOTSTRAP_SEED = 0
BOOTSTRAP_RESAMPLES = 9999
CONFIDENCE = 0.95
#: Variants of SAC that are the reference of the ratios.
REFERENCE_ALGORITHM = "sac"
REFERENCE_VARIANTS = ("sb3-default", "default")
#: Files written to ``--out`` and logged to the comparison run.
OUTPUT_FILES = ("summary.csv", "summary.md", "curves.csv", "curves.png")
_EPS = 1e-12

RUN_COLUMNS = ["run_id", "algorithm", "variant", "seed", "status", "start_time", "eval_n"]
CURVE_COLUMNS = ["run_id", "step", "success_rate", "ci_low", "ci_high", "n"]
EVAL_COLUMNS = ["run_id", "training_run_id", "algorithm", "variant", "seed", "step", "n", "success_rate", "start_time"]


class CompareError(ValueError):
    """A comparison that cannot be made (no runs, bad targets); the message is one line."""


# --- data ----------------------------------------------------------------------------------------


@dataclass
class CompareData:
    """What a comparison reads, as plain tables.

    ``runs``: the training runs, one row each (:data:`RUN_COLUMNS`; ``seed`` a string, ``eval_n``
    the run's param or NaN). ``curves``: their in-training evaluations (:data:`CURVE_COLUMNS`, one
    row per run and step; ``ci_low``/``ci_high``/``n`` NaN where not logged). ``evaluations``: the
    evaluation runs (:data:`EVAL_COLUMNS`; ``training_run_id`` empty for baselines).
    """

    filter_name: str
    runs: "pd.DataFrame"
    curves: "pd.DataFrame"
    evaluations: "pd.DataFrame"
    notes: list[str] = field(default_factory=list)


@dataclass
class Comparison:
    """The result: one summary row per group, the mean curves, and notes for the user."""

    filter_name: str
    targets: tuple[float, ...]
    summary: "pd.DataFrame"
    curves: "pd.DataFrame"
    reference: str | None  # label of the SAC reference group, None if there is none
    notes: list[str] = field(default_factory=list)


def empty_frames() -> tuple["pd.DataFrame", "pd.DataFrame", "pd.DataFrame"]:
    """Empty ``runs``, ``curves`` and ``evaluations`` tables with the right columns."""
    import pandas as pd

    return pd.DataFrame(columns=RUN_COLUMNS), pd.DataFrame(columns=CURVE_COLUMNS), pd.DataFrame(columns=EVAL_COLUMNS)


def parse_targets(text: str) -> tuple[float, ...]:
    """``"0.9,0.99"`` → ``(0.9, 0.99)``; each in (0, 1], duplicates dropped. Raises CompareError."""
    targets: list[float] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise CompareError(f"--targets {text!r}: {part!r} is not a number (give success rates such as 0.9,0.99)") from None
        if not (0.0 < value <= 1.0) or math.isnan(value):
            raise CompareError(f"--targets {text!r}: {part} is not a success rate in (0, 1] (e.g. 0.9 for 90 %)")
        if value not in targets:
            targets.append(value)
    if not targets:
        raise CompareError("--targets is empty: give success rates such as 0.9,0.99")
    return tuple(targets)


def target_label(target: float) -> str:
    """``0.9`` → ``"90"``, ``0.995`` → ``"99.5"`` (the percentage, for column names)."""
    return f"{round(target * 100, 6):g}"


def group_label(algorithm: str, variant: str) -> str:
    """``sac/sb3-default``, ``dreamer/learned``; a ``default`` variant is left out (``random``)."""
    return algorithm if variant in ("", "default") else f"{algorithm}/{variant}"


def _seed_key(seed: str) -> tuple[int, Any]:
    try:
        return (0, int(seed))
    except (TypeError, ValueError):
        return (1, str(seed))


def select_training_runs(runs: "pd.DataFrame", evaluated: set[str] | None = None) -> tuple["pd.DataFrame", list[str]]:
    """One training run per (algorithm, variant, seed): among the runs that have evaluated (all, when
    ``evaluated`` is None), the newest FINISHED one, else the newest one.

    Returns the selected rows (sorted by group and seed) and a note per run left out or unfinished.
    """
    notes: list[str] = []
    if runs.empty:
        return runs.copy(), notes
    has_evals = runs["run_id"].isin(evaluated) if evaluated is not None else True
    ordered = runs.assign(_evaluated=has_evals, _finished=runs["status"] == "FINISHED")
    ordered = ordered.sort_values(["_evaluated", "_finished", "start_time"], ascending=[False, False, False])
    keep = ordered.drop_duplicates(["algorithm", "variant", "seed"], keep="first")
    dropped = ordered.loc[~ordered.index.isin(keep.index)]
    used = {(r.algorithm, r.variant, r.seed): r.run_id for r in keep.itertuples()}
    for row in dropped.itertuples():
        notes.append(
            f"{group_label(row.algorithm, row.variant)} seed {row.seed}: run {row.run_id} ({row.status}) left out; "
            f"run {used[(row.algorithm, row.variant, row.seed)]} of the same seed is used"
        )
    for row in keep.itertuples():
        if row.status != "FINISHED":
            notes.append(f"{group_label(row.algorithm, row.variant)} seed {row.seed}: run {row.run_id} is {row.status}; its evaluations so far are used")
    keep = keep.drop(columns=["_evaluated", "_finished"])
    keep = keep.assign(_key=keep["seed"].map(_seed_key)).sort_values(["algorithm", "variant", "_key"]).drop(columns="_key")
    return keep.reset_index(drop=True), notes


# --- statistics ----------------------------------------------------------------------------------


def steps_to_target(steps: Sequence[float], rates: Sequence[float], target: float) -> float:
    """The first step (in step order) whose success rate is at least ``target``; NaN if none."""
    order = np.argsort(np.asarray(steps, dtype=float), kind="stable")
    s = np.asarray(steps, dtype=float)[order]
    r = np.asarray(rates, dtype=float)[order]
    hit = np.flatnonzero(r >= target - _EPS)
    return float(s[hit[0]]) if hit.size else float("nan")


def _bootstrap_kwargs() -> dict[str, Any]:
    from scipy import stats

    name = "rng" if "rng" in inspect.signature(stats.bootstrap).parameters else "random_state"
    return {name: np.random.default_rng(BOOTSTRAP_SEED)}


def median_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(median, low, high): the median of ``values`` and a percentile-bootstrap interval over them
    (fixed seed). One value, or values that all agree, give an interval equal to the median."""
    x = np.asarray(values, dtype=float)
    if x.size == 0 or np.isnan(x).any():
        return float("nan"), float("nan"), float("nan")
    median = float(np.median(x))
    if x.size == 1 or np.all(x == x[0]):
        return median, median, median
    from scipy import stats

    result = stats.bootstrap(
        (x,), np.median, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=confidence, method="percentile", **_bootstrap_kwargs()
    )
    low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    return median, min(low, median), max(high, median)


def t_band(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(mean, low, high): the mean of ``values`` over seeds with a t-interval, clipped to [0, 1]."""
    x = np.asarray(values, dtype=float)
    mean = float(x.mean())
    if x.size < 2:
        return mean, float("nan"), float("nan")
    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    if sem == 0.0:
        return mean, mean, mean
    from scipy import stats

    low, high = stats.t.interval(confidence, df=x.size - 1, loc=mean, scale=sem)
    return mean, max(0.0, float(low)), min(1.0, float(high))


def _successes(rate: float, n: float) -> int:
    return int(round(float(rate) * float(n)))


# --- the comparison ------------------------------------------------------------------------------


def _final_per_run(runs: "pd.DataFrame", curves: "pd.DataFrame", evaluations: "pd.DataFrame") -> "pd.DataFrame":
    """Per selected training run: the final step, n, successes, rate and where it came from."""
    import pandas as pd

    rows = []
    evals = evaluations[evaluations["training_run_id"].astype(str) != ""]
    for run in runs.itertuples():
        mine = evals[evals["training_run_id"] == run.run_id].dropna(subset=["n", "success_rate"])
        mine = mine[mine["n"] > 0]
        if not mine.empty:
            last = mine.sort_values(["step", "start_time"]).iloc[-1]
            n = int(last["n"])
            rows.append({"run_id": run.run_id, "step": float(last["step"]), "n": n, "successes": _successes(last["success_rate"], n),
                         "source": "evaluate"})  # fmt: skip
            continue
        curve = curves[curves["run_id"] == run.run_id].sort_values("step")
        if curve.empty:
            continue
        last = curve.iloc[-1]
        n = last["n"] if pd.notna(last["n"]) else run.eval_n
        if pd.isna(n) or n <= 0:
            continue
        n = int(n)
        rows.append({"run_id": run.run_id, "step": float(last["step"]), "n": n, "successes": _successes(last["success_rate"], n),
                     "source": "training"})  # fmt: skip
    return pd.DataFrame(rows, columns=["run_id", "step", "n", "successes", "source"])


def _final_stats(finals: "pd.DataFrame") -> dict[str, Any]:
    from cftool.evaluation import wilson_interval

    if finals.empty:
        nan = float("nan")
        return {"final_source": "", "final_n": 0, "final_successes": 0, "final_success": nan, "final_ci_low": nan,
                "final_ci_high": nan, "final_seed_mean": nan, "final_step_min": nan, "final_step_max": nan}  # fmt: skip
    n, k = int(finals["n"].sum()), int(finals["successes"].sum())
    low, high = wilson_interval(k, n)
    sources = sorted(set(finals["source"]))
    return {
        "final_source": sources[0] if len(sources) == 1 else "mixed",
        "final_n": n,
        "final_successes": k,
        "final_success": k / n,
        "final_ci_low": low,
        "final_ci_high": high,
        "final_seed_mean": float((finals["successes"] / finals["n"]).mean()),
        "final_step_min": float(finals["step"].min()),
        "final_step_max": float(finals["step"].max()),
    }


def _format_seed_steps(values: Iterable[float]) -> str:
    return ";".join("-" if math.isnan(v) else str(int(v)) for v in values)


def reference_group(groups: Sequence[tuple[str, str]]) -> tuple[str, str] | None:
    """The SAC group the ratios are taken against (see the module docstring), or None."""
    for variant in REFERENCE_VARIANTS:
        if (REFERENCE_ALGORITHM, variant) in groups:
            return (REFERENCE_ALGORITHM, variant)
    sac = [g for g in groups if g[0] == REFERENCE_ALGORITHM]
    return sac[0] if len(sac) == 1 else None


def summarize(data: CompareData, targets: Sequence[float] = DEFAULT_TARGETS) -> "pd.DataFrame":
    """One row per group: seeds, final success, steps to each target and the ratio against SAC.

    Columns: ``group, algorithm, variant, kind`` (training | baseline), ``seeds`` (count),
    ``seed_list``, ``final_*`` (see :func:`_final_stats`), and per target label ``T`` (``90``):
    ``steps_to_T_median``, ``_ci_low``, ``_ci_high``, ``_reached`` (seeds that reached it),
    ``_per_seed`` (``40000;50000;-``), ``ratio_vs_sac_T``.
    """
    import pandas as pd

    runs, _ = select_training_runs(data.runs, set(data.curves["run_id"]))
    runs = runs[runs["run_id"].isin(set(data.curves["run_id"]))]
    finals = _final_per_run(runs, data.curves, data.evaluations)
    rows: list[dict[str, Any]] = []
    groups = list(dict.fromkeys(zip(runs["algorithm"], runs["variant"])))
    ref = reference_group(groups)
    if ref is not None:
        groups.remove(ref)
        groups.insert(0, ref)
    for algorithm, variant in groups:
        members = runs[(runs["algorithm"] == algorithm) & (runs["variant"] == variant)]
        row: dict[str, Any] = {"group": group_label(algorithm, variant), "algorithm": algorithm, "variant": variant, "kind": "training",
                               "seeds": len(members), "seed_list": ";".join(members["seed"].astype(str))}  # fmt: skip
        row.update(_final_stats(finals[finals["run_id"].isin(set(members["run_id"]))]))
        for target in targets:
            label = target_label(target)
            per_seed = []
            for run_id in members["run_id"]:
                curve = data.curves[data.curves["run_id"] == run_id]
                per_seed.append(steps_to_target(curve["step"].to_numpy(), curve["success_rate"].to_numpy(), target))
            reached = int(sum(not math.isnan(v) for v in per_seed))
            median, low, high = median_interval(per_seed) if reached == len(per_seed) else (float("nan"),) * 3
            row.update({f"steps_to_{label}_median": median, f"steps_to_{label}_ci_low": low, f"steps_to_{label}_ci_high": high,
                        f"steps_to_{label}_reached": reached, f"steps_to_{label}_per_seed": _format_seed_steps(per_seed)})  # fmt: skip
        rows.append(row)
    for target in targets:
        label = target_label(target)
        ref_median = rows[0][f"steps_to_{label}_median"] if ref is not None else float("nan")
        for row in rows:
            median = row[f"steps_to_{label}_median"]
            ok = not (math.isnan(ref_median) or math.isnan(median) or median <= 0)
            row[f"ratio_vs_sac_{label}"] = ref_median / median if ok else float("nan")
    trained = {row["group"] for row in rows}
    for row in _baseline_rows(data.evaluations, targets):
        if row["group"] in trained:  # e.g. `cftool evaluate --checkpoint FILE` of a run not in the store
            row["group"] += " (checkpoints)"
        rows.append(row)
    return pd.DataFrame(rows)


def _baseline_rows(evaluations: "pd.DataFrame", targets: Sequence[float]) -> list[dict[str, Any]]:
    """Rows of the evaluation runs of baseline policies (no training run): final success only."""
    base = evaluations[evaluations["training_run_id"].astype(str) == ""].dropna(subset=["n", "success_rate"])
    base = base[base["n"] > 0]
    rows = []
    for (algorithm, variant), members in base.groupby(["algorithm", "variant"], sort=True):
        newest = members.sort_values("start_time").drop_duplicates("seed", keep="last")
        newest = newest.assign(_key=newest["seed"].map(_seed_key)).sort_values("_key")
        finals = newest.assign(n=newest["n"].astype(int), successes=[_successes(r, n) for r, n in zip(newest["success_rate"], newest["n"])],
                               source="evaluate")  # fmt: skip
        row: dict[str, Any] = {"group": group_label(algorithm, variant), "algorithm": algorithm, "variant": variant, "kind": "baseline",
                               "seeds": len(newest), "seed_list": ";".join(newest["seed"].astype(str))}  # fmt: skip
        row.update(_final_stats(finals))
        row["final_step_min"] = row["final_step_max"] = float("nan")
        for target in targets:
            label = target_label(target)
            row.update({f"steps_to_{label}_median": float("nan"), f"steps_to_{label}_ci_low": float("nan"),
                        f"steps_to_{label}_ci_high": float("nan"), f"steps_to_{label}_reached": 0,
                        f"steps_to_{label}_per_seed": "", f"ratio_vs_sac_{label}": float("nan")})  # fmt: skip
        rows.append(row)
    return rows


def curve_summary(data: CompareData) -> "pd.DataFrame":
    """The mean success curve of each training group with its 95 % band over seeds.

    Columns ``group, algorithm, variant, step, seeds, mean, low, high, band`` (``t`` over seeds, or
    ``wilson`` for a group of one seed); only the steps every seed of the group evaluated.
    """
    import pandas as pd

    from cftool.evaluation import wilson_interval

    runs, _ = select_training_runs(data.runs, set(data.curves["run_id"]))
    runs = runs[runs["run_id"].isin(set(data.curves["run_id"]))]
    rows = []
    for (algorithm, variant), members in runs.groupby(["algorithm", "variant"], sort=False):
        ids = list(members["run_id"])
        curves = data.curves[data.curves["run_id"].isin(ids)].drop_duplicates(["run_id", "step"], keep="last")
        wide = curves.pivot(index="step", columns="run_id", values="success_rate").dropna()
        for step, values in wide.iterrows():
            if len(ids) == 1:
                point = curves[curves["step"] == step].iloc[0]
                mean = float(point["success_rate"])
                low, high = point["ci_low"], point["ci_high"]
                if pd.isna(low) or pd.isna(high):
                    n = point["n"] if pd.notna(point["n"]) else members["eval_n"].iloc[0]
                    low, high = wilson_interval(_successes(mean, n), int(n)) if pd.notna(n) and n > 0 else (float("nan"), float("nan"))
                band = "wilson"
            else:
                mean, low, high = t_band(values.to_numpy())
                band = "t"
            rows.append({"group": group_label(algorithm, variant), "algorithm": algorithm, "variant": variant, "step": int(step),
                         "seeds": len(ids), "mean": mean, "low": float(low), "high": float(high), "band": band})  # fmt: skip
    return pd.DataFrame(rows, columns=["group", "algorithm", "variant", "step", "seeds", "mean", "low", "high", "band"])


def compare(data: CompareData, targets: Sequence[float] = DEFAULT_TARGETS) -> Comparison:
    """The whole comparison of one filter's runs. Raises CompareError when there are no training runs."""
    if data.runs.empty:
        raise CompareError(f"no training runs of filter {data.filter_name!r}")
    evaluated = set(data.curves["run_id"])
    runs, notes = select_training_runs(data.runs, evaluated)
    for row in runs.itertuples():
        if row.run_id not in evaluated:
            notes.append(f"{group_label(row.algorithm, row.variant)} seed {row.seed}: run {row.run_id} has no evaluations yet; left out")
    if not evaluated & set(runs["run_id"]):
        raise CompareError(f"no training run of filter {data.filter_name!r} has evaluated yet (no eval/success_rate)")
    known = set(data.runs["run_id"])
    orphans = data.evaluations[(data.evaluations["training_run_id"].astype(str) != "") & ~data.evaluations["training_run_id"].isin(known)]
    for row in orphans.itertuples():
        notes.append(f"evaluation run {row.run_id} evaluated training run {row.training_run_id}, which is not in this experiment; left out")
    summary = summarize(data, targets)
    ref = reference_group(list(zip(summary.loc[summary["kind"] == "training", "algorithm"], summary.loc[summary["kind"] == "training", "variant"])))
    if ref is None:
        notes.append("no SAC training runs: the ratios against SAC are left empty")
    curves = curve_summary(data)
    order = {group: i for i, group in enumerate(summary["group"])}  # the table's order: SAC first
    curves = curves.sort_values(["group", "step"], key=lambda c: c.map(order) if c.name == "group" else c, kind="stable").reset_index(drop=True)
    return Comparison(data.filter_name, tuple(targets), summary, curves, None if ref is None else group_label(*ref), data.notes + notes)


# --- formatting ----------------------------------------------------------------------------------


def format_steps(steps: float) -> str:
    """``16000`` → ``16k``, ``1000000`` → ``1M``, ``12500`` → ``12.5k``."""
    if steps is None or math.isnan(steps):
        return "–"
    if abs(steps) >= 1e6:
        return f"{steps / 1e6:.4g}M"
    if abs(steps) >= 1e3:
        return f"{steps / 1e3:.4g}k"
    return f"{steps:.4g}"


def _percent(x: float) -> str:
    return f"{100 * x:.2f}"


def table_rows(comparison: Comparison) -> tuple[list[str], list[list[str]]]:
    """Headers and cells of the paper-style table (shared by the Rich and Markdown tables)."""
    headers = ["Group", "Seeds", "Final success % [95 % CI]", "n", "at step"]
    for target in comparison.targets:
        label = target_label(target)
        headers += [f"Steps to {label} % median [95 % CI]", f"vs SAC ({label} %)"]
    rows = []
    for r in comparison.summary.to_dict("records"):
        if r["final_n"]:
            final = f"{_percent(r['final_success'])} [{_percent(r['final_ci_low'])}, {_percent(r['final_ci_high'])}]"
            if r["final_source"] in ("training", "mixed"):
                final += " *"
            n = f"{int(r['final_n']):,d}"
        else:
            final, n = "–", "–"
        if math.isnan(r["final_step_min"]):
            at = "–"
        elif r["final_step_min"] == r["final_step_max"]:
            at = format_steps(r["final_step_min"])
        else:
            at = f"{format_steps(r['final_step_min'])}–{format_steps(r['final_step_max'])}"
        cells = [r["group"], str(r["seeds"]), final, n, at]
        for target in comparison.targets:
            label = target_label(target)
            if r["kind"] != "training":
                cells += ["–", "–"]
                continue
            median = r[f"steps_to_{label}_median"]
            if math.isnan(median):
                steps = f"{r[f'steps_to_{label}_reached']}/{r['seeds']} seeds reached"
            else:
                low, high = r[f"steps_to_{label}_ci_low"], r[f"steps_to_{label}_ci_high"]
                steps = f"{format_steps(median)} [{format_steps(low)}, {format_steps(high)}]"
            ratio = r[f"ratio_vs_sac_{label}"]
            cells += [steps, "–" if math.isnan(ratio) else f"{ratio:.2f}×"]
        rows.append(cells)
    return headers, rows


def table_caption(comparison: Comparison) -> str:
    """The legend under the table."""
    text = (
        f"Filter {comparison.filter_name}. Final success: successes pooled over seeds, 95 % Wilson interval, from the "
        "evaluation runs (* marks a group where some seed has none and its last in-training evaluation is used). "
        "Steps to a target: first evaluation step at or above it, median over seeds with a 95 % bootstrap interval; "
        "shown only when every seed reached it."
    )
    if comparison.reference:
        text += f" vs SAC: median steps of {comparison.reference} / median steps of the group."
    return text


def rich_table(comparison: Comparison) -> "Table":
    """The table in the paper's form, for the console."""
    from rich.table import Table

    headers, rows = table_rows(comparison)
    table = Table(title=f"Sample complexity on {comparison.filter_name}", caption=table_caption(comparison), caption_justify="left")
    for i, header in enumerate(headers):
        table.add_column(header, justify="left" if i == 0 else "right")
    for cells in rows:
        table.add_row(*cells)
    return table


def markdown_table(comparison: Comparison) -> str:
    """The same table as GitHub Markdown, with its legend."""
    headers, rows = table_rows(comparison)
    lines = [f"## Sample complexity on {comparison.filter_name}", "", "| " + " | ".join(headers) + " |",
             "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]  # fmt: skip
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in rows]
    lines += ["", table_caption(comparison), ""]
    return "\n".join(lines)


def curves_figure(comparison: Comparison, log_x: bool = False):
    """Mean success curve with its 95 % band per training group (matplotlib Figure, Agg canvas)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.5))
    ax = fig.add_subplot()
    for group, curve in comparison.curves.groupby("group", sort=False):
        curve = curve.sort_values("step")
        seeds = int(curve["seeds"].iloc[0])
        (line,) = ax.plot(curve["step"], 100 * curve["mean"], label=f"{group} ({seeds} seed{'s' if seeds != 1 else ''})")
        ax.fill_between(curve["step"], 100 * curve["low"], 100 * curve["high"], color=line.get_color(), alpha=0.2, linewidth=0)
    for target in comparison.targets:
        ax.axhline(100 * target, color="grey", linestyle="--", linewidth=0.8)
        ax.annotate(f"{target_label(target)} %", (0, 100 * target), xycoords=("axes fraction", "data"), xytext=(2, -9),
                    textcoords="offset points", fontsize=7, color="grey")  # fmt: skip
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100.5)
    ax.set_title(f"{comparison.filter_name}: mean success over seeds, 95 % interval")
    ax.grid(True, alpha=0.3)
    if not comparison.curves.empty:
        ax.legend(loc="lower right")
    return fig


def write_outputs(comparison: Comparison, out_dir: Path, log_x: bool = False) -> list[Path]:
    """Write :data:`OUTPUT_FILES` to ``out_dir`` (created); returns their paths. Raises OSError."""
    import os

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / name for name in OUTPUT_FILES]
    comparison.summary.to_csv(paths[0], index=False)
    paths[1].write_text(markdown_table(comparison))
    comparison.curves.to_csv(paths[2], index=False)
    tmp = paths[3].with_name(f".tmp{os.getpid()}-{paths[3].name}")
    curves_figure(comparison, log_x=log_x).savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, paths[3])
    return paths


# --- the store -----------------------------------------------------------------------------------


def _float_or_nan(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def load_store(filter_name: str, tracking_uri: str | None = None, spec_sha256: str | set[str] | None = None) -> CompareData:
    """Read the filter's training and evaluation runs from the store (see the module docstring).

    ``spec_sha256``: keep only runs of that version of the spec (their ``spec_sha256`` tag is this
    value or one of this set, see :func:`cftool.tracking.spec_hashes`;
    an evaluation run without the tag follows its training run): a recalibrated spec is another
    task, and its runs must not pool with the old ones. None keeps every run."""
    import pandas as pd

    from cftool import tracking

    uri = tracking.resolve_tracking_uri(tracking_uri)
    raw = tracking.list_runs(filter_name, uri)
    train_rows, eval_rows = [], []
    wanted = {spec_sha256} if isinstance(spec_sha256, str) else spec_sha256
    other_spec = {"training": 0, "evaluation": 0}
    kept_training: set[str] = set()
    for run in raw:
        tags = run.data.tags
        kind = tracking.run_kind(tags)
        if wanted is not None and kind == tracking.RUN_KIND_TRAINING:
            if tags.get(tracking.SPEC_HASH_TAG) not in wanted:
                other_spec["training"] += 1
                continue
            kept_training.add(run.info.run_id)
        base = {"run_id": run.info.run_id, "algorithm": tags.get("algorithm", "unknown"), "variant": tags.get("variant", "default") or "default",
                "seed": tags.get("seed", "?"), "start_time": run.info.start_time or 0}  # fmt: skip
        if kind == tracking.RUN_KIND_TRAINING:
            train_rows.append({**base, "status": run.info.status, "eval_n": _float_or_nan(run.data.params.get("eval_n"))})
        elif kind == tracking.RUN_KIND_EVALUATION and run.info.status == "FINISHED":
            eval_rows.append((base, tags.get(tracking.TRAINING_RUN_TAG, ""), run))
    if wanted is not None:
        kept_eval = []
        for base, training_run_id, run in eval_rows:
            tag = run.data.tags.get(tracking.SPEC_HASH_TAG)
            same = tag in wanted if tag is not None else training_run_id in kept_training
            if same:
                kept_eval.append((base, training_run_id, run))
            else:
                other_spec["evaluation"] += 1
        eval_rows = kept_eval
    runs = pd.DataFrame(train_rows, columns=RUN_COLUMNS)
    curve_frames = []
    for run_id in runs["run_id"]:
        tracked = tracking.TrackedRun(run_id, uri)
        history = tracked.metric_history("eval/success_rate")
        if not history:
            continue
        frame = pd.DataFrame(history, columns=["step", "success_rate"]).drop_duplicates("step", keep="last")
        for key, column in (("eval/success_ci_low", "ci_low"), ("eval/success_ci_high", "ci_high"), ("eval/n", "n")):
            values = dict(tracked.metric_history(key))
            frame[column] = frame["step"].map(values).astype(float)
        frame.insert(0, "run_id", run_id)
        curve_frames.append(frame[CURVE_COLUMNS])
    curves = pd.concat(curve_frames, ignore_index=True) if curve_frames else pd.DataFrame(columns=CURVE_COLUMNS)
    notes = []
    if other_spec["training"] or other_spec["evaluation"]:
        notes.append(
            f"left out {other_spec['training']} training and {other_spec['evaluation']} evaluation run(s) of other versions of "
            f"the {filter_name} spec (their spec_sha256 differs from the spec file's); --all-specs includes them"
        )
    evaluations = []
    for base, training_run_id, run in eval_rows:
        tracked = tracking.TrackedRun(base["run_id"], uri)
        history = tracked.metric_history("eval/success_rate")
        n = run.data.metrics.get("eval/n", _float_or_nan(run.data.params.get("n")))
        if not history or math.isnan(n):
            notes.append(f"evaluation run {base['run_id']} has no eval/success_rate or eval/n; left out")
            continue
        step, rate = history[-1]
        evaluations.append({**base, "training_run_id": training_run_id, "step": float(step), "n": float(n), "success_rate": float(rate)})
    evals = pd.DataFrame(evaluations, columns=EVAL_COLUMNS)
    return CompareData(filter_name, runs, curves, evals, notes)


def log_comparison(comparison: Comparison, paths: Sequence[Path], tracking_uri: str | None = None) -> "TrackedRun":
    """A comparison run (``run_kind`` comparison) in the filter's experiment holding ``paths``."""
    from cftool import __version__, tracking

    tags = {
        tracking.RUN_KIND_TAG: tracking.RUN_KIND_COMPARISON,
        "filter": comparison.filter_name,
        "targets": ",".join(f"{t:g}" for t in comparison.targets),
        "groups": ",".join(comparison.summary["group"]),
        "cftool_version": __version__,
    }
    commit, _ = tracking.git_state()
    if commit:
        tags["git_commit"] = commit
    run = tracking.start_run(comparison.filter_name, "compare", tags=tags, tracking_uri=tracking_uri)
    try:
        for path in paths:
            run.log_artifact(path)
    except BaseException:
        run.finish("FAILED")
        raise
    run.finish()
    return run
