"""``cftool compare``: the paper's sample-complexity table and learning curves from the tracked runs.

The computations are pure functions of pandas DataFrames (:class:`CompareData`), so they are
tested without MLflow; :func:`load_store` is the one function that reads the store (through
:mod:`cftool.tracking`) and :func:`log_comparison` the one that writes to it.

What is read (the run contract of :mod:`cftool.tracking`)
    *Training runs* (``run_kind`` training, or no ``run_kind`` tag) are grouped by their ``algorithm``
    and ``variant`` tags and by the filters they were evaluated on (the ``eval_seed`` param: 0 the test
    filters, another the validation filters, :func:`cftool.evaluation.filter_set`; a group on validation
    filters is labelled ``dreamer/learned [eval seed 1]``: filter sets are never pooled); their
    ``eval/success_rate`` history (step = environment steps) is the learning curve of one seed. When
    several training runs share a group and a seed (a rerun), the newest finished one that has evaluated
    is used, else the newest one that has evaluated; the others are listed as notes. Runs that have not
    evaluated yet are left out (a note says so). Within a group, only the runs trained with the settings
    of its newest evaluated run are used (their params, less those of how a run is evaluated, logged and
    named): a variant name made under a former default would otherwise pool two configurations into one
    curve; a note names each run left out and the settings that differ (``pool_settings`` /
    ``--pool-settings`` keeps them all). *Evaluation runs* (``run_kind`` evaluation) with a
    ``training_run_id`` on the training run's own filter set (``eval_seed`` tag) give the final success
    rate of that training run (those on another filter set are rows of their own, kind ``evaluation``):
    the evaluation at the highest training step evaluated (among evaluations of the same step the
    largest, most filters, then the newest), with its ``eval/n`` filters. A training run without an
    evaluation run falls back to its last in-training evaluation (``eval/n``, else the ``eval_n`` param,
    filters); the ``final from`` column says which. Evaluation runs without a training run (baseline
    policies: random, oracle, extract, ...) are rows of their own, with a final success and no steps:
    per ``seed`` tag the largest evaluation (most filters; the newest among equals, so a quick 20-filter
    check does not replace a 200-filter one), one row per policy and filter set, the mean over its seeds
    as for training groups (an evaluation of a checkpoint file outside the store is such a row too,
    labelled ``<group> (checkpoints)``). *Parent* runs of multi-seed trainings and earlier *comparison*
    runs are ignored. Runs of another version of the filter's spec file (``spec_sha256`` tag) are left
    out unless asked for: a recalibrated spec is another task.

What is computed, per group (algorithm, variant, filter set)
    Final success: the mean of the per-seed rates with a 95 % interval over seeds
    (:func:`cftool.compare_stats.seed_mean_interval`: a percentile bootstrap over seeds, never narrower
    than the mean of the seeds' own Wilson intervals). Successes are not pooled over seeds: the seeds
    share the evaluation filters, so 3 × 1000 episodes are not 3000 independent trials. The evaluated
    policy (``policy``: ``actor``, or ``planner (N)`` where a Dreamer acts with the best of N candidate
    actions, from its ``plan_candidates`` param) is named. Beside them, the field's aggregate (Agarwal
    et al. 2021, the ``rliable`` package): the interquartile mean (IQM) of the seeds' final success
    rates with a 95 % stratified-bootstrap interval (one task, so the strata are the seeds;
    :data:`RLIABLE_RESAMPLES` resamples, fixed seed), and a performance profile (fraction of seeds whose
    final success exceeds τ, with its bootstrap band) in ``profiles.png``/``profiles.csv``. Training
    groups only: a baseline's seeds are evaluation seeds, not training runs.

    Steps to a target: per seed, the first evaluation step whose success rate is at least the target
    (the in-training evaluations only, not the 10 000-filter evaluation runs). A seed that never reaches
    it is censored at its last evaluated step L: it needs more than L steps (``>L`` in ``_per_seed``).
    The group's median and its interval are reported **only when every seed reached it**: a median over
    the seeds that reached it would be biased low (it drops exactly the slow seeds). Otherwise the group
    has a **lower bound**, the median of the per-seed values with each unreached seed at its L (each
    true value is at least its entry, and a median cannot fall when its values rise), printed "≥ 300k
    (k/N reached)" and never as a median. The interval is a percentile bootstrap over seeds of the
    median (``scipy.stats.bootstrap``, 9 999 resamples, fixed seed :data:`BOOTSTRAP_SEED`: reproducible,
    and always within the seeds' minimum and maximum; BCa is unstable for the few, tied values of 10
    seeds); with one seed, or seeds that all agree, the interval is the value itself.

    Ratio against SAC: the reference group's median steps divided by the group's (the paper's "4× fewer
    steps"), with a 95 % percentile bootstrap over the seeds of both
    (:func:`cftool.compare_stats.ratio_interval`); the reference is the SAC group on the same filter
    set, algorithm ``sac`` with variant ``sb3-default`` or ``default`` (else the only SAC group there
    is). Where SAC only has a lower bound (it did not reach the target within its steps) and the group a
    median, the ratio is a lower bound, "≥ 4.28×" (rounded down); where the group only has a lower bound
    and SAC a median, an upper bound, "≤ 0.72×" (rounded up); where both have only bounds, nothing is
    known ("–", NaN). ``ratio_vs_sac_T_bound`` says which: ``exact``, ``lower``, ``upper`` or empty. A
    lower bound's interval is open above (``[l, ∞)``: every resampled ratio is a lower bound too), an
    upper bound's starts at 0.

    Paired comparisons of two runs on the same filters (McNemar's exact test): ``--paired``,
    :mod:`cftool.compare_paired`.

    Curve: at every evaluation step common to the group's seeds, the mean success rate over the seeds
    and a 95 % t-interval over seeds (``scipy.stats.t``; clipped to [0, 1]); with one seed the band is
    that evaluation's own 95 % Wilson interval.
"""

from __future__ import annotations

import functools
import inspect
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

from cftool import compare_stats
from cftool.compare_stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE  # the bootstrap's settings

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd
    from rich.table import Table

    from cftool.tracking import TrackedRun

#: Success-rate targets of the paper's tables.
DEFAULT_TARGETS = (0.9, 0.99)
#: Resamples of rliable's stratified bootstrap (the IQM interval and the performance-profile band):
#: rliable's own default for profiles. Its bootstrap calls the statistic once per resample in Python
#: (measured here: 0.7 s of CPU for 2000 IQM resamples of 3 seeds), so 50 000 would add ~20 s per group.
RLIABLE_RESAMPLES = 2000
#: Thresholds τ of the performance profile, in percent of filters tuned (0.1 % apart: success rates
#: crowd near 100 %).
PROFILE_TAUS = tuple(t / 10 for t in range(1001))
#: Variants of SAC that are the reference of the ratios.
REFERENCE_ALGORITHM = "sac"
REFERENCE_VARIANTS = ("sb3-default", "default")
#: Console width of the table written to a file or a pipe (no terminal to fit): one table, not parts,
#: for three targets with their ratio intervals.
PIPE_WIDTH = 320
#: Files written to ``--out`` and logged to the comparison run.
OUTPUT_FILES = (
    "summary.csv",
    "summary.md",
    "curves.csv",
    "curves.png",
    "profiles.csv",
    "profiles.png",
    "seeds.csv",
)
_EPS = 1e-12

RUN_COLUMNS = ["run_id", "algorithm", "variant", "seed", "status", "start_time", "eval_n", "settings", "eval_seed"]
CURVE_COLUMNS = ["run_id", "step", "success_rate", "ci_low", "ci_high", "n"]
EVAL_COLUMNS = [
    "run_id",
    "training_run_id",
    "algorithm",
    "variant",
    "seed",
    "step",
    "n",
    "success_rate",
    "start_time",
    "eval_seed",
]
#: Per-seed final success of the training groups (:attr:`Comparison.finals`).
FINAL_COLUMNS = ["group", "seed", "run_id", "step", "n", "successes", "success_rate", "source"]
#: Per-seed rows of :func:`seed_table` before the per-target columns ``steps_to_T``.
SEED_COLUMNS = ["group", "seed", "run_id", "last_step"]


class CompareError(ValueError):
    """A comparison that cannot be made (no runs, bad targets); the message is one line."""


# --- data ----------------------------------------------------------------------------------------


@dataclass
class CompareData:
    """What a comparison reads, as plain tables.

    ``runs``: the training runs, one row each (:data:`RUN_COLUMNS`; ``seed`` a string, ``eval_n``
    the run's param or NaN, ``settings`` its :func:`training_settings`, None where unknown).
    ``curves``: their in-training evaluations (:data:`CURVE_COLUMNS`, one row per run and step;
    ``ci_low``/``ci_high``/``n`` NaN where not logged). ``evaluations``: the evaluation runs
    (:data:`EVAL_COLUMNS`; ``training_run_id`` empty for baselines).
    """

    filter_name: str
    runs: "pd.DataFrame"
    curves: "pd.DataFrame"
    evaluations: "pd.DataFrame"
    notes: list[str] = field(default_factory=list)


@dataclass
class Comparison:
    """The result: one summary row per group, the mean curves, the training groups' per-seed final
    success (:data:`FINAL_COLUMNS`, what the IQM and the performance profile are taken over), and
    notes for the user."""

    filter_name: str
    targets: tuple[float, ...]
    summary: "pd.DataFrame"
    curves: "pd.DataFrame"
    reference: str | None  # label of the SAC reference group, None if there is none
    notes: list[str] = field(default_factory=list)
    finals: "pd.DataFrame | None" = None
    seeds: "pd.DataFrame | None" = None  # :func:`seed_table`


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
            raise CompareError(
                f"--targets {text!r}: {part!r} is not a number (give success rates such as 0.9,0.99)"
            ) from None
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


def group_label(algorithm: str, variant: str, eval_seed: int = 0) -> str:
    """``sac/sb3-default``, ``dreamer/learned``; a ``default`` variant is left out (``random``); runs
    evaluated on validation filters (an evaluation seed other than 0) are another group,
    ``dreamer/learned [eval seed 1]``."""
    label = algorithm if variant in ("", "default") else f"{algorithm}/{variant}"
    return label if int(eval_seed) == 0 else f"{label} [eval seed {int(eval_seed)}]"


def with_eval_seed(frame: "pd.DataFrame") -> "pd.DataFrame":
    """``frame`` with an integer ``eval_seed`` column (0, the test filters, where it is missing: the
    default of every run that did not log one)."""
    if "eval_seed" not in frame:
        return frame.assign(eval_seed=0)
    return frame.assign(eval_seed=frame["eval_seed"].fillna(0).astype(int))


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
    runs = with_eval_seed(runs)
    if runs.empty:
        return runs.copy(), notes
    has_evals = runs["run_id"].isin(evaluated) if evaluated is not None else True
    ordered = runs.assign(_evaluated=has_evals, _finished=runs["status"] == "FINISHED")
    ordered = ordered.sort_values(["_evaluated", "_finished", "start_time"], ascending=[False, False, False])
    key = ["algorithm", "variant", "eval_seed", "seed"]  # a seed evaluated on other filters is another group's
    keep = ordered.drop_duplicates(key, keep="first")
    dropped = ordered.loc[~ordered.index.isin(keep.index)]
    used = {(r.algorithm, r.variant, r.eval_seed, r.seed): r.run_id for r in keep.itertuples()}
    for row in dropped.itertuples():
        notes.append(
            f"{group_label(row.algorithm, row.variant, row.eval_seed)} seed {row.seed}: run {row.run_id} "
            f"({row.status}) left out; run {used[(row.algorithm, row.variant, row.eval_seed, row.seed)]} of the "
            "same seed is used"
        )
    for row in keep.itertuples():
        if row.status != "FINISHED":
            notes.append(
                f"{group_label(row.algorithm, row.variant, row.eval_seed)} seed {row.seed}: run {row.run_id} is "
                f"{row.status}; its evaluations so far are used"
            )
    keep = keep.drop(columns=["_evaluated", "_finished"])
    keep = (
        keep.assign(_key=keep["seed"].map(_seed_key))
        .sort_values(["algorithm", "variant", "eval_seed", "_key"])
        .drop(columns="_key")
    )
    return keep.reset_index(drop=True), notes


def training_settings(params: dict[str, str]) -> tuple[tuple[str, str], ...]:
    """The params that say what a run trains, sorted: all but those of how it is evaluated, logged,
    computed or named (:data:`cftool.runconfig.RUN_ONLY_FIELDS`) and where its filter and
    data come from (the spec file is checked by its hash instead)."""
    from cftool.runconfig import RUN_ONLY_FIELDS

    ignored = RUN_ONLY_FIELDS | {"filter", "spec_file", "dataset_root"}
    return tuple(sorted((k, str(v)) for k, v in params.items() if k not in ignored))


def config_defaults(algorithm: str) -> dict[str, str]:
    """The flattened field defaults of the algorithm's config class (:class:`cftool.agents.registry.AgentKind`
    ``config_class``; fields without a default left out), as params are written; empty for an
    unknown algorithm. A setting an older run did not log had this value: cftool adds an option
    with a default that keeps the former behaviour."""
    import dataclasses

    from cftool.agents import registry
    from cftool.config import flatten_config

    kind = registry.kinds().get(algorithm)
    if kind is None or kind.config_class is None or not dataclasses.is_dataclass(kind.config_class):
        return {}

    def defaults(cls) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
                out[f.name] = defaults(type(value)) if dataclasses.is_dataclass(value) else value
        return out

    return flatten_config(defaults(kind.config_class))


def setting_differences(
    a: Sequence[tuple[str, str]], b: Sequence[tuple[str, str]], defaults: dict[str, str] | None = None
) -> list[tuple[str, str, str]]:
    """``(key, value in a, value in b)`` for every setting whose values differ. A key only one of them
    logged takes its value in ``defaults`` (:func:`config_defaults`) for the other (a later version
    logs settings an earlier one did not have), and is no difference where it has no default."""
    left, right, defaults = dict(a), dict(b), defaults or {}
    out = []
    for key in sorted(left.keys() | right.keys()):
        mine, theirs = left.get(key, defaults.get(key)), right.get(key, defaults.get(key))
        if mine is not None and theirs is not None and mine != theirs:
            out.append((key, mine, theirs))
    return out


def keep_newest_settings(runs: "pd.DataFrame", evaluated: set[str]) -> tuple["pd.DataFrame", list[str]]:
    """Per group (algorithm, variant), only the runs trained with the settings of the group's newest
    evaluated run; a note per run left out names the settings that differ. A variant's name is a
    label, so runs made under a former default share it with the current ones; pooled, they would
    make one curve of two configurations. Runs whose settings are unknown (None) are kept."""
    if runs.empty or "settings" not in runs:
        return runs, []
    notes: list[str] = []
    drop = []
    for (algorithm, variant), members in runs.groupby(["algorithm", "variant"], sort=False):
        has_settings = members["settings"].map(lambda x: isinstance(x, tuple))
        known = members[members["run_id"].isin(evaluated) & has_settings]
        if known.empty:
            continue
        newest = known.sort_values("start_time", ascending=False).iloc[0]
        defaults = config_defaults(algorithm)
        for row in known.itertuples():  # a run that has not evaluated is left out anyway, with its own note
            if row.run_id == newest.run_id:
                continue
            diff = setting_differences(row.settings, newest.settings, defaults)
            if not diff:
                continue
            drop.append(row.Index)
            shown = ", ".join(f"{k}={mine} (not {theirs})" for k, mine, theirs in diff[:3])
            more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
            notes.append(
                f"{group_label(algorithm, variant)} seed {row.seed}: run {row.run_id} left out: trained with "
                f"{shown}{more}, unlike the group's newest run {newest.run_id}; --pool-settings keeps it"
            )
    return runs.drop(index=drop), notes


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
        (x,),
        np.median,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=confidence,
        method="percentile",
        **_bootstrap_kwargs(),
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


def _rliable():
    """rliable's ``library``, ``metrics`` and ``plot_utils`` modules, imported on first use (they pull
    in arch, statsmodels, seaborn and pyplot: seconds). Raises CompareError if they cannot be imported.

    rliable 1.2 requires arch < 8, and arch 7 calls pandas' private ``deprecate_kwarg(old, new)`` when
    it is imported; pandas 3 made that ``deprecate_kwarg(klass, old, new)``. Under pandas 3 the old
    form is passed on with ``klass=FutureWarning`` for the duration of that one import, and the
    function is restored after it.
    """
    import sys

    if "rliable.library" not in sys.modules:
        import pandas
        from pandas.util import _decorators

        original = getattr(_decorators, "deprecate_kwarg", None)
        adapt = original is not None and int(pandas.__version__.split(".")[0]) >= 3 and "arch" not in sys.modules
        if adapt:

            def deprecate_kwarg(*args: Any, **kwargs: Any) -> Any:
                if args and isinstance(args[0], str):  # arch's (old_arg_name, new_arg_name)
                    args = (FutureWarning, *args)
                return original(*args, **kwargs)

            _decorators.deprecate_kwarg = deprecate_kwarg
        try:
            import rliable.library  # noqa: F401
            import rliable.metrics  # noqa: F401
            import rliable.plot_utils  # noqa: F401
        except Exception as exc:  # noqa: BLE001 - a broken install: one line, not arch's traceback
            raise CompareError(
                f"cannot import rliable (the IQM and performance profiles): {type(exc).__name__}: {exc}"
            ) from exc
        finally:
            if adapt:
                _decorators.deprecate_kwarg = original
    import rliable.library
    import rliable.metrics
    import rliable.plot_utils

    return rliable.library, rliable.metrics, rliable.plot_utils


def _stratified_bootstrap(scores: np.ndarray, statistic, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """rliable's point estimate and percentile interval of ``statistic`` over ``scores`` (runs × 1 task),
    from :data:`RLIABLE_RESAMPLES` resamples. Returns (point, [low, high] rows).

    rliable 1.2's ``StratifiedBootstrap`` draws its resamples from NumPy's global generator (it
    ignores the ``random_state`` it is given), so the global generator is seeded with
    :data:`BOOTSTRAP_SEED` for the call and its state restored after it: reproducible, the same
    resamples for every group, and no change to anyone else's random numbers."""
    library, _, _ = _rliable()
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState that rliable passes it
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            point, interval = library.get_interval_estimates(
                {"scores": scores},
                func=statistic,
                reps=RLIABLE_RESAMPLES,
                confidence_interval_size=confidence,
                random_state=np.random.RandomState(BOOTSTRAP_SEED),
            )
    finally:
        np.random.set_state(state)
    return np.asarray(point["scores"], dtype=float), np.asarray(interval["scores"], dtype=float)


def iqm_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(IQM, low, high): rliable's interquartile mean of ``values`` (one per seed) and its
    stratified-bootstrap percentile interval; NaN for no values or a NaN among them. One value, or
    values that all agree, have every resample equal to them: the interval is the IQM itself."""
    x = np.asarray(values, dtype=float)
    if x.size == 0 or np.isnan(x).any():
        return float("nan"), float("nan"), float("nan")
    _, metrics, _ = _rliable()

    def statistic(scores: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(scores)])

    if np.all(x == x[0]):
        iqm = float(statistic(x.reshape(-1, 1))[0])
        return iqm, iqm, iqm
    point, interval = _stratified_bootstrap(x.reshape(-1, 1), statistic, confidence)
    return float(point[0]), float(interval[0, 0]), float(interval[1, 0])


def performance_profile(
    values: Sequence[float], taus: Sequence[float] = PROFILE_TAUS, confidence: float = CONFIDENCE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rliable's score distribution: the fraction of ``values`` (final success per seed, %) above each
    τ of ``taus`` (ascending, %), with its stratified-bootstrap band. Returns (fraction, low, high).

    rliable evaluates it at the distinct values (and the first τ) only: a resample holds only the
    seeds' own values, so every resample's profile, and hence each percentile of them, is constant
    from one value up to the next; the profile at each τ is the one at the largest of these points
    not above it. Resamples do not depend on the thresholds, so this is what rliable gives on the
    whole grid, for 1 000 thresholds at the cost of ~10."""
    library, _, _ = _rliable()
    x = np.asarray(values, dtype=float)
    tau = np.asarray(taus, dtype=float)
    points = np.unique(np.concatenate([tau[:1], x[(x >= tau[0]) & (x <= tau[-1])]]))

    def statistic(scores: np.ndarray) -> np.ndarray:
        return library.score_distributions(scores, points)

    if np.all(x == x[0]):
        point = statistic(x.reshape(-1, 1))
        low, high = point, point
    else:
        point, interval = _stratified_bootstrap(x.reshape(-1, 1), statistic, confidence)
        low, high = interval[0], interval[1]
    at = np.searchsorted(points, tau, side="right") - 1
    return np.asarray(point, dtype=float)[at], np.asarray(low, dtype=float)[at], np.asarray(high, dtype=float)[at]


def _successes(rate: float, n: float) -> int:
    return int(round(float(rate) * float(n)))


# --- the comparison ------------------------------------------------------------------------------


def _final_per_run(runs: "pd.DataFrame", curves: "pd.DataFrame", evaluations: "pd.DataFrame") -> "pd.DataFrame":
    """Per selected training run: the final step, n, successes, rate and where it came from, from
    evaluation runs on the run's own filter set (its ``eval_seed``) only."""
    import pandas as pd

    rows = []
    evals = with_eval_seed(evaluations)
    evals = evals[evals["training_run_id"].astype(str) != ""]
    for run in with_eval_seed(runs).itertuples():
        mine = evals[(evals["training_run_id"] == run.run_id) & (evals["eval_seed"] == run.eval_seed)]
        mine = mine.dropna(subset=["n", "success_rate"])
        mine = mine[mine["n"] > 0]
        if not mine.empty:
            last = mine.sort_values(["step", "n", "start_time"]).iloc[-1]
            n = int(last["n"])
            rows.append(
                {
                    "run_id": run.run_id,
                    "step": float(last["step"]),
                    "n": n,
                    "successes": _successes(last["success_rate"], n),
                    "source": "evaluate",
                }
            )
            continue
        curve = curves[curves["run_id"] == run.run_id].sort_values("step")
        if curve.empty:
            continue
        last = curve.iloc[-1]
        n = last["n"] if pd.notna(last["n"]) else run.eval_n
        if pd.isna(n) or n <= 0:
            continue
        n = int(n)
        rows.append(
            {
                "run_id": run.run_id,
                "step": float(last["step"]),
                "n": n,
                "successes": _successes(last["success_rate"], n),
                "source": "training",
            }
        )
    return pd.DataFrame(rows, columns=["run_id", "step", "n", "successes", "source"])


def _final_stats(finals: "pd.DataFrame") -> dict[str, Any]:
    """The final success of a group's seeds (``finals``: per seed ``n``, ``successes``, ``step``,
    ``source``): the mean of the per-seed rates with :func:`cftool.compare_stats.seed_mean_interval`
    (never a Wilson interval of successes summed over the seeds: they share the filters), and the
    filters per seed (``final_n`` the fewest, ``final_n_max`` the most)."""
    nan = float("nan")
    if finals.empty:
        return {
            "final_source": "",
            "final_n": 0,
            "final_n_max": 0,
            "final_success": nan,
            "final_ci_low": nan,
            "final_ci_high": nan,
            "final_step_min": nan,
            "final_step_max": nan,
        }
    mean, low, high = compare_stats.seed_mean_interval(finals["successes"].to_numpy(), finals["n"].to_numpy())
    sources = sorted(set(finals["source"]))
    return {
        "final_source": sources[0] if len(sources) == 1 else "mixed",
        "final_n": int(finals["n"].min()),
        "final_n_max": int(finals["n"].max()),
        "final_success": mean,
        "final_ci_low": low,
        "final_ci_high": high,
        "final_step_min": float(finals["step"].min()),
        "final_step_max": float(finals["step"].max()),
    }


def _format_seed_steps(values: Iterable[float], last_steps: Iterable[float]) -> str:
    """``40000;>300000``: a seed's steps to the target, or ``>L`` for one not there at its last evaluation L."""
    return ";".join(f">{int(last)}" if math.isnan(v) else str(int(v)) for v, last in zip(values, last_steps))


def ratio_against(reference_steps: float, reference_exact: bool, steps: float, exact: bool) -> tuple[float, str]:
    """(ratio, kind) of the reference's steps to a target over a group's (see the module docstring).

    ``*_steps`` is a median when ``*_exact``, else a lower bound. ``kind``: ``exact``; ``lower`` (the
    reference has only a bound, so the ratio is at least the value); ``upper`` (the group has only a
    bound); ``""`` with NaN when both have only bounds or a value is missing.
    """
    if math.isnan(reference_steps) or math.isnan(steps) or steps <= 0 or reference_steps <= 0:
        return float("nan"), ""
    if not (reference_exact or exact):
        return float("nan"), ""
    kind = "exact" if reference_exact and exact else ("lower" if exact else "upper")
    return reference_steps / steps, kind


def reference_group(groups: Sequence[tuple[str, str]]) -> tuple[str, str] | None:
    """The SAC group the ratios are taken against (see the module docstring), or None."""
    for variant in REFERENCE_VARIANTS:
        if (REFERENCE_ALGORITHM, variant) in groups:
            return (REFERENCE_ALGORITHM, variant)
    sac = [g for g in groups if g[0] == REFERENCE_ALGORITHM]
    return sac[0] if len(sac) == 1 else None


def evaluated_policy(algorithm: str, settings: Sequence[tuple[str, str]] | None) -> str:
    """What a training run's evaluations play: ``planner (16)`` where it acts with the best of 16
    candidate actions scored by its world model (``plan_candidates`` > 1, from its params, else the
    config's default), else ``actor`` (the actor's deterministic action)."""
    known = dict(settings) if isinstance(settings, tuple) else {}
    value = known.get("plan_candidates", _default_plan_candidates(algorithm))
    try:
        candidates = int(value) if value is not None else 1
    except ValueError:
        candidates = 1
    return f"planner ({candidates})" if candidates > 1 else "actor"


@functools.lru_cache(maxsize=None)
def _default_plan_candidates(algorithm: str) -> str | None:
    return config_defaults(algorithm).get("plan_candidates")


def _group_policy(algorithm: str, members: "pd.DataFrame") -> str:
    settings = members["settings"] if "settings" in members else [None] * len(members)
    return ", ".join(sorted({evaluated_policy(algorithm, s) for s in settings}))


def _selected_runs(data: CompareData) -> "pd.DataFrame":
    """The training runs a comparison uses: one per group and seed, and only those that evaluated."""
    evaluated = set(data.curves["run_id"])
    runs, _ = select_training_runs(data.runs, evaluated)
    return runs[runs["run_id"].isin(evaluated)]


def _groups(runs: "pd.DataFrame") -> tuple[list[tuple[str, str, int]], dict[int, tuple[str, str]]]:
    """The training groups (algorithm, variant, eval_seed), test filters first and each filter set's
    SAC reference first within it, and the reference of each filter set (:func:`reference_group`)."""
    keys = list(dict.fromkeys(zip(runs["algorithm"], runs["variant"], runs["eval_seed"].astype(int))))
    ordered, references = [], {}
    for eval_seed in sorted({k[2] for k in keys}):
        mine = [k for k in keys if k[2] == eval_seed]
        ref = reference_group([k[:2] for k in mine])
        if ref is not None:
            references[eval_seed] = ref
            mine.remove((*ref, eval_seed))
            mine.insert(0, (*ref, eval_seed))
        ordered += mine
    return ordered, references


def final_per_seed(data: CompareData) -> "pd.DataFrame":
    """The final success of every seed of the training groups (:data:`FINAL_COLUMNS`), one row per seed."""
    import pandas as pd

    runs = _selected_runs(data)
    finals = _final_per_run(runs, data.curves, data.evaluations)
    labels = {r.run_id: (group_label(r.algorithm, r.variant, r.eval_seed), r.seed) for r in runs.itertuples()}
    finals = finals.assign(
        group=[labels[i][0] for i in finals["run_id"]],
        seed=[labels[i][1] for i in finals["run_id"]],
        success_rate=finals["successes"] / finals["n"].where(finals["n"] > 0),
    )
    return pd.DataFrame(finals, columns=FINAL_COLUMNS).reset_index(drop=True)


def _target_columns(label: str, per_seed: list[float], last_steps: list[float]) -> dict[str, Any]:
    """The ``steps_to_T_*`` columns of one group from its seeds' steps (NaN: not reached by ``last_steps``)."""
    reached = int(sum(not math.isnan(v) for v in per_seed))
    if reached == len(per_seed):
        median, low, high = median_interval(per_seed)
        bound = float("nan")
    else:  # each unreached seed needs more than its last evaluated step
        median = low = high = float("nan")
        bound = float(np.median([last if math.isnan(v) else v for v, last in zip(per_seed, last_steps)]))
    return {
        f"steps_to_{label}_median": median,
        f"steps_to_{label}_ci_low": low,
        f"steps_to_{label}_ci_high": high,
        f"steps_to_{label}_lower_bound": bound,
        f"steps_to_{label}_reached": reached,
        f"steps_to_{label}_per_seed": _format_seed_steps(per_seed, last_steps),
    }


def summarize(
    data: CompareData,
    targets: Sequence[float] = DEFAULT_TARGETS,
    finals: "pd.DataFrame | None" = None,
    seeds: "pd.DataFrame | None" = None,
) -> "pd.DataFrame":
    """One row per group: seeds, final success, its IQM, steps to each target and the ratio against SAC.

    Columns: ``group, algorithm, variant, kind`` (training | baseline | evaluation: a training
    group's evaluation runs on another filter set), ``eval_seed``, ``filters`` (test | validation),
    ``policy`` (:func:`evaluated_policy`), ``seeds`` (count), ``seed_list``, ``final_*`` (see
    :func:`_final_stats`), ``final_iqm``, ``final_iqm_ci_low``, ``final_iqm_ci_high`` (rliable, over
    the seeds' final rates; NaN for baselines), and per target label ``T`` (``90``):
    ``steps_to_T_median``, ``_ci_low``, ``_ci_high`` (NaN unless every seed reached it),
    ``steps_to_T_lower_bound`` (NaN when every seed reached it), ``_reached`` (seeds that reached
    it), ``_per_seed`` (``40000;50000;>100000``), ``ratio_vs_sac_T``, ``ratio_vs_sac_T_bound``
    (``exact``, ``lower``, ``upper`` or empty) and ``ratio_vs_sac_T_ci_low``/``_ci_high`` (95 %
    bootstrap over seeds, :func:`cftool.compare_stats.ratio_interval`; inf / 0 at an open end),
    against the SAC group on the same filter set. ``finals``: :func:`final_per_seed` of ``data``,
    and ``seeds``: :func:`seed_table` of ``data`` and ``targets``, if already computed.
    """
    import pandas as pd

    from cftool.evaluation import filter_set

    runs = _selected_runs(data)
    finals = final_per_seed(data) if finals is None else finals
    seeds = seed_table(data, targets, finals) if seeds is None else seeds
    per_run = seeds.set_index("run_id")
    rows: list[dict[str, Any]] = []
    steps: dict[tuple[str, str, int], dict[str, tuple[list[float], list[float]]]] = {}
    groups, references = _groups(runs)
    for algorithm, variant, eval_seed in groups:
        members = runs[
            (runs["algorithm"] == algorithm) & (runs["variant"] == variant) & (runs["eval_seed"] == eval_seed)
        ]
        row: dict[str, Any] = {
            "group": group_label(algorithm, variant, eval_seed),
            "algorithm": algorithm,
            "variant": variant,
            "kind": "training",
            "eval_seed": eval_seed,
            "filters": filter_set(eval_seed),
            "policy": _group_policy(algorithm, members),
            "seeds": len(members),
            "seed_list": ";".join(members["seed"].astype(str)),
        }
        mine = finals[finals["run_id"].isin(set(members["run_id"]))]
        row.update(_final_stats(mine))
        iqm, low, high = iqm_interval(mine["success_rate"].to_numpy())
        row.update({"final_iqm": iqm, "final_iqm_ci_low": low, "final_iqm_ci_high": high})
        mine_steps = per_run.loc[list(members["run_id"])]
        last_steps = [float(v) for v in mine_steps["last_step"]]
        steps[(algorithm, variant, eval_seed)] = {}
        for target in targets:
            label = target_label(target)
            per_seed = [float(v) for v in mine_steps[f"steps_to_{label}"]]
            steps[(algorithm, variant, eval_seed)][label] = (per_seed, last_steps)
            row.update(_target_columns(label, per_seed, last_steps))
        rows.append(row)
    for row, key in zip(rows, groups):
        ref = references.get(key[2])
        for target in targets:
            label = target_label(target)
            if ref is None:
                estimate = compare_stats.RatioEstimate(float("nan"), "", float("nan"), float("nan"))
            else:
                estimate = compare_stats.ratio_interval(*steps[(*ref, key[2])][label], *steps[key][label])
                if key[:2] == ref and estimate.kind == "exact":  # the reference against itself
                    estimate = compare_stats.RatioEstimate(1.0, "exact", 1.0, 1.0)
            row[f"ratio_vs_sac_{label}"], row[f"ratio_vs_sac_{label}_bound"] = estimate.ratio, estimate.kind
            row[f"ratio_vs_sac_{label}_ci_low"], row[f"ratio_vs_sac_{label}_ci_high"] = estimate.low, estimate.high
    trained = {row["group"] for row in rows}
    for row in _baseline_rows(data.evaluations, targets) + _other_filter_rows(runs, data.evaluations, targets):
        if row["group"] in trained:  # e.g. `cftool evaluate --checkpoint FILE` of a run not in the store
            row["group"] += " (checkpoints)" if row["kind"] == "baseline" else " (evaluations)"
        rows.append(row)
    return pd.DataFrame(rows)


def seed_table(data: CompareData, targets: Sequence[float], finals: "pd.DataFrame") -> "pd.DataFrame":
    """One row per seed of the training groups: :data:`SEED_COLUMNS` (``last_step``: its last
    evaluated step), ``steps_to_T`` per target label (NaN where the seed had not reached it by
    ``last_step``), and its final success (``final_success``, ``final_ci_low``/``_high`` (Wilson),
    ``final_n``, ``final_step``, ``final_source``)."""
    import pandas as pd

    from cftool.evaluation import wilson_interval

    runs = _selected_runs(data)
    final = {row.run_id: row for row in finals.itertuples()}
    rows = []
    for row in runs.itertuples():
        curve = data.curves[data.curves["run_id"] == row.run_id]
        steps, rates = curve["step"].to_numpy(), curve["success_rate"].to_numpy()
        record: dict[str, Any] = {
            "group": group_label(row.algorithm, row.variant, row.eval_seed),
            "seed": row.seed,
            "run_id": row.run_id,
            "last_step": float(steps.max()),
        }
        for target in targets:
            record[f"steps_to_{target_label(target)}"] = steps_to_target(steps, rates, target)
        f = final.get(row.run_id)
        if f is not None and f.n > 0:
            low, high = wilson_interval(int(f.successes), int(f.n))
            record.update(
                final_success=f.successes / f.n,
                final_ci_low=low,
                final_ci_high=high,
                final_n=int(f.n),
                final_step=float(f.step),
                final_source=f.source,
            )
        rows.append(record)
    columns = SEED_COLUMNS + [f"steps_to_{target_label(t)}" for t in targets]
    columns += ["final_success", "final_ci_low", "final_ci_high", "final_n", "final_step", "final_source"]
    return pd.DataFrame(rows, columns=columns)


def _final_only_row(
    key: tuple[str, str, int], kind: str, finals: "pd.DataFrame", targets: Sequence[float], policy: str = ""
) -> dict[str, Any]:
    """A summary row with a final success and no steps (``finals``: one row per seed, in order)."""
    from cftool.evaluation import filter_set

    algorithm, variant, eval_seed = key
    nan = float("nan")
    row: dict[str, Any] = {
        "group": group_label(algorithm, variant, eval_seed),
        "algorithm": algorithm,
        "variant": variant,
        "kind": kind,
        "eval_seed": eval_seed,
        "filters": filter_set(eval_seed),
        "policy": policy,
        "seeds": len(finals),
        "seed_list": ";".join(finals["seed"].astype(str)),
    }
    row.update(_final_stats(finals))
    row.update({"final_iqm": nan, "final_iqm_ci_low": nan, "final_iqm_ci_high": nan})
    if kind == "baseline":
        row.update({"final_step_min": nan, "final_step_max": nan})
    for target in targets:
        label = target_label(target)
        row.update({f"steps_to_{label}_{k}": nan for k in ("median", "ci_low", "ci_high", "lower_bound")})
        row.update({f"steps_to_{label}_reached": 0, f"steps_to_{label}_per_seed": ""})
        row.update({f"ratio_vs_sac_{label}{k}": nan for k in ("", "_ci_low", "_ci_high")})
        row[f"ratio_vs_sac_{label}_bound"] = ""
    return row


def _as_finals(members: "pd.DataFrame") -> "pd.DataFrame":
    members = members.assign(_key=members["seed"].map(_seed_key)).sort_values("_key")
    return members.assign(
        n=members["n"].astype(int),
        successes=[_successes(r, n) for r, n in zip(members["success_rate"], members["n"])],
        source="evaluate",
    )


def _baseline_rows(evaluations: "pd.DataFrame", targets: Sequence[float]) -> list[dict[str, Any]]:
    """Rows of the evaluation runs of baseline policies (no training run), one per policy and filter
    set: final success only, from the largest evaluation of each seed (most filters; the newest among
    equals)."""
    base = with_eval_seed(evaluations)
    base = base[base["training_run_id"].astype(str) == ""].dropna(subset=["n", "success_rate"])
    base = base[base["n"] > 0]
    rows = []
    for key, members in base.groupby(["algorithm", "variant", "eval_seed"], sort=True):
        largest = members.sort_values(["n", "start_time"]).drop_duplicates("seed", keep="last")
        rows.append(_final_only_row((key[0], key[1], int(key[2])), "baseline", _as_finals(largest), targets))
    return rows


def _other_filter_rows(
    runs: "pd.DataFrame", evaluations: "pd.DataFrame", targets: Sequence[float]
) -> list[dict[str, Any]]:
    """Rows (kind ``evaluation``) of the evaluation runs of selected training runs on another filter
    set than the one they trained with (e.g. test-filter checkpoints on validation filters): per
    group and filter set, each training run's evaluation at its highest step (most filters, then the
    newest). They are never pooled with the group's own evaluations."""
    evals = with_eval_seed(evaluations).dropna(subset=["n", "success_rate"])
    own = dict(zip(runs["run_id"], runs["eval_seed"].astype(int)))
    evals = evals[evals["training_run_id"].isin(own.keys()) & (evals["n"] > 0)]
    evals = evals[evals["eval_seed"] != evals["training_run_id"].map(own)]
    policies = dict(zip(runs["run_id"], [evaluated_policy(r.algorithm, r.settings) for r in _settings_rows(runs)]))
    rows = []
    for key, members in evals.groupby(["algorithm", "variant", "eval_seed"], sort=True):
        last = members.sort_values(["step", "n", "start_time"]).drop_duplicates("training_run_id", keep="last")
        policy = ", ".join(sorted({policies[i] for i in last["training_run_id"]}))
        rows.append(_final_only_row((key[0], key[1], int(key[2])), "evaluation", _as_finals(last), targets, policy))
    return rows


def _settings_rows(runs: "pd.DataFrame"):
    return (runs if "settings" in runs else runs.assign(settings=None)).itertuples()


def curve_summary(data: CompareData) -> "pd.DataFrame":
    """The mean success curve of each training group with its 95 % band over seeds.

    Columns ``group, algorithm, variant, eval_seed, step, seeds, mean, low, high, band`` (``t`` over
    seeds, or ``wilson`` for a group of one seed); only the steps every seed of the group evaluated.
    """
    import pandas as pd

    from cftool.evaluation import wilson_interval

    runs = _selected_runs(data)
    rows = []
    for (algorithm, variant, eval_seed), members in runs.groupby(["algorithm", "variant", "eval_seed"], sort=False):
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
                    low, high = (
                        wilson_interval(_successes(mean, n), int(n))
                        if pd.notna(n) and n > 0
                        else (float("nan"), float("nan"))
                    )
                band = "wilson"
            else:
                mean, low, high = t_band(values.to_numpy())
                band = "t"
            rows.append(
                {
                    "group": group_label(algorithm, variant, eval_seed),
                    "algorithm": algorithm,
                    "variant": variant,
                    "eval_seed": int(eval_seed),
                    "step": int(step),
                    "seeds": len(ids),
                    "mean": mean,
                    "low": float(low),
                    "high": float(high),
                    "band": band,
                }
            )
    columns = ["group", "algorithm", "variant", "eval_seed", "step", "seeds", "mean", "low", "high", "band"]
    return pd.DataFrame(rows, columns=columns)


def compare(data: CompareData, targets: Sequence[float] = DEFAULT_TARGETS) -> Comparison:
    """The whole comparison of one filter's runs. Raises CompareError when there are no training runs."""
    from cftool.evaluation import filter_set_label

    if data.runs.empty:
        raise CompareError(f"no training runs of filter {data.filter_name!r}")
    evaluated = set(data.curves["run_id"])
    runs, notes = select_training_runs(data.runs, evaluated)
    for row in runs.itertuples():
        if row.run_id not in evaluated:
            notes.append(
                f"{group_label(row.algorithm, row.variant, row.eval_seed)} seed {row.seed}: run {row.run_id} has no "
                "evaluations yet; left out"
            )
    if not evaluated & set(runs["run_id"]):
        raise CompareError(f"no training run of filter {data.filter_name!r} has evaluated yet (no eval/success_rate)")
    known = set(data.runs["run_id"])
    orphans = data.evaluations[
        (data.evaluations["training_run_id"].astype(str) != "") & ~data.evaluations["training_run_id"].isin(known)
    ]
    for row in orphans.itertuples():
        notes.append(
            f"evaluation run {row.run_id} evaluated training run {row.training_run_id}, which is not in this "
            "experiment; left out"
        )
    finals = final_per_seed(data)
    seeds = seed_table(data, targets, finals)
    summary = summarize(data, targets, finals, seeds)
    groups, references = _groups(_selected_runs(data))
    sets = sorted({g[2] for g in groups})
    for eval_seed in sets:
        if eval_seed not in references:
            where = "" if len(sets) == 1 else f" on the {filter_set_label(eval_seed)} filters"
            notes.append(f"no SAC training runs{where}: their ratios against SAC are left empty")
    if len(set(summary["eval_seed"])) > 1:
        named = ", ".join(filter_set_label(s) for s in sorted(set(summary["eval_seed"])))
        notes.append(
            f"runs were evaluated on {named} filters: each filter set has its own groups (never pooled), "
            "and ratios are taken against SAC on the same filters"
        )
    ref = references.get(sets[0]) if sets else None
    curves = curve_summary(data)
    order = {group: i for i, group in enumerate(summary["group"])}  # the table's order: SAC first
    curves = curves.sort_values(
        ["group", "step"], key=lambda c: c.map(order) if c.name == "group" else c, kind="stable"
    ).reset_index(drop=True)
    seeds = seeds.sort_values("group", key=lambda c: c.map(order), kind="stable").reset_index(drop=True)
    return Comparison(
        data.filter_name,
        tuple(targets),
        summary,
        curves,
        None if ref is None else group_label(*ref, sets[0]),
        data.notes + notes,
        finals=finals,
        seeds=seeds,
    )


# --- formatting ----------------------------------------------------------------------------------


def format_steps(steps: float, round_down: bool = False) -> str:
    """``16000`` → ``16k``, ``1000000`` → ``1M``, ``12500`` → ``12.5k`` (4 significant digits).

    ``round_down``: truncate instead of rounding, for a lower bound (``1234567`` → ``1.234M``), so
    the printed bound never exceeds the true one."""
    if steps is None or math.isnan(steps):
        return "–"
    scale, suffix = (1e6, "M") if abs(steps) >= 1e6 else (1e3, "k") if abs(steps) >= 1e3 else (1.0, "")
    value = steps / scale
    if round_down and value > 0:
        quantum = 10.0 ** (4 - (math.floor(math.log10(value)) + 1))
        value = math.floor(value * quantum + 1e-9) / quantum
    return f"{value:.4g}{suffix}"


def format_ratio(ratio: float, kind: str) -> str:
    """``5.00×``; a lower bound ``≥ 4.28×`` rounded down, an upper bound ``≤ 0.72×`` rounded up; ``–`` if none."""
    if math.isnan(ratio) or not kind:
        return "–"
    if kind == "lower":
        return f"≥ {math.floor(ratio * 100 + 1e-9) / 100:.2f}×"
    if kind == "upper":
        return f"≤ {math.ceil(ratio * 100 - 1e-9) / 100:.2f}×"
    return f"{ratio:.2f}×"


def _percent(x: float) -> str:
    return f"{100 * x:.2f}"


#: The columns before the per-target ones (the final success part of the table).
_FINAL_HEADERS = ["Group", "Seeds", "Filters", "Policy", "Final success % [95 % CI]", "IQM % [95 % CI]", "n", "at step"]


def _filters_cell(r: dict[str, Any]) -> str:
    """``test (0)``, ``validation (1)``: the filter set and evaluation seed of a summary row."""
    eval_seed = int(r.get("eval_seed", 0))
    return f"{r.get('filters', 'test' if eval_seed == 0 else 'validation')} ({eval_seed})"


def _n_cell(r: dict[str, Any]) -> str:
    """Filters per seed: ``1,000``, or ``250–1,000`` where the seeds' final evaluations differ."""
    low, high = int(r["final_n"]), int(r.get("final_n_max", r["final_n"]) or r["final_n"])
    return f"{low:,d}" if high == low else f"{low:,d}–{high:,d}"


def _ratio_cell(r: dict[str, Any], label: str) -> str:
    estimate = compare_stats.RatioEstimate(
        r[f"ratio_vs_sac_{label}"],
        r[f"ratio_vs_sac_{label}_bound"],
        r.get(f"ratio_vs_sac_{label}_ci_low", float("nan")),
        r.get(f"ratio_vs_sac_{label}_ci_high", float("nan")),
    )
    return compare_stats.format_ratio_interval(estimate)


def table_rows(comparison: Comparison) -> tuple[list[str], list[list[str]]]:
    """Headers and cells of the paper-style table (shared by the Rich and Markdown tables): the
    :data:`_FINAL_HEADERS` columns, then per target its steps and its ratio against SAC."""
    headers = list(_FINAL_HEADERS)
    for target in comparison.targets:
        label = target_label(target)
        headers += [f"Steps to {label} % [95 % CI]", f"vs SAC ({label} %)"]
    rows = []
    for r in comparison.summary.to_dict("records"):
        if r["final_n"]:
            final = f"{_percent(r['final_success'])} [{_percent(r['final_ci_low'])}, {_percent(r['final_ci_high'])}]"
            if r["final_source"] in ("training", "mixed"):
                final += " *"
            n = _n_cell(r)
        else:
            final, n = "–", "–"
        iqm = (
            "–"
            if math.isnan(r["final_iqm"])
            else f"{_percent(r['final_iqm'])} [{_percent(r['final_iqm_ci_low'])}, {_percent(r['final_iqm_ci_high'])}]"
        )
        if math.isnan(r["final_step_min"]):
            at = "–"
        elif r["final_step_min"] == r["final_step_max"]:
            at = format_steps(r["final_step_min"])
        else:
            at = f"{format_steps(r['final_step_min'])}–{format_steps(r['final_step_max'])}"
        policy = r.get("policy") or "–"
        cells = [r["group"], str(r["seeds"]), _filters_cell(r), policy, final, iqm, n, at]
        for target in comparison.targets:
            label = target_label(target)
            if r["kind"] != "training":
                cells += ["–", "–"]
                continue
            median = r[f"steps_to_{label}_median"]
            if math.isnan(median):
                bound = format_steps(r[f"steps_to_{label}_lower_bound"], round_down=True)
                steps = f"≥ {bound} ({r[f'steps_to_{label}_reached']}/{r['seeds']} reached)"
            else:
                low, high = r[f"steps_to_{label}_ci_low"], r[f"steps_to_{label}_ci_high"]
                steps = f"{format_steps(median)} [{format_steps(low)}, {format_steps(high)}]"
            cells += [steps, _ratio_cell(r, label)]
        rows.append(cells)
    return headers, rows


def seed_rows(comparison: Comparison) -> tuple[list[str], list[list[str]]]:
    """Headers and cells of the per-seed table: each training seed's steps to every target (``> L``
    where it was not there at its last evaluation L) and its final success with its Wilson interval."""
    headers = ["Group", "Seed", "Run"] + [f"Steps to {target_label(t)} %" for t in comparison.targets]
    headers += ["Final success % [95 % CI]", "n", "at step"]
    rows = []
    records = comparison.seeds.to_dict("records") if comparison.seeds is not None else []
    for r in records:
        cells = [r["group"], str(r["seed"]), r["run_id"][:8]]
        for target in comparison.targets:
            value = r[f"steps_to_{target_label(target)}"]
            cells.append(f"> {format_steps(r['last_step'])}" if math.isnan(value) else format_steps(value))
        if not math.isnan(float(r["final_n"])):
            final = f"{_percent(r['final_success'])} [{_percent(r['final_ci_low'])}, {_percent(r['final_ci_high'])}]"
            if r["final_source"] == "training":
                final += " *"
            cells += [final, f"{int(r['final_n']):,d}", format_steps(r["final_step"])]
        else:
            cells += ["–", "–", "–"]
        rows.append(cells)
    return headers, rows


def seed_caption(comparison: Comparison) -> str:
    return (
        'Per seed: the first evaluation step at or above each target, "> L" where the seed had not reached it by '
        "its last evaluation L; final success with its 95 % Wilson interval (* from the last in-training "
        "evaluation, no evaluation run)."
    )


def rich_seed_table(comparison: Comparison) -> "Table":
    """The per-seed table for the console."""
    from rich.table import Table

    headers, rows = seed_rows(comparison)
    table = Table(
        title=f"Per seed on {comparison.filter_name}", caption=seed_caption(comparison), caption_justify="left"
    )
    for i, name in enumerate(headers):
        table.add_column(name, justify="left" if i < 3 else "right", overflow="fold")
    for cells in rows:
        table.add_row(*cells)
    return table


def table_caption(comparison: Comparison) -> str:
    """The legend under the table."""
    text = (
        f"Filter {comparison.filter_name}. Filters: the evaluation filters each row's numbers come from, test "
        "(evaluation seed 0) or validation (another evaluation seed); rows of different filter sets are never "
        "pooled. Policy: what was evaluated, the actor or the planner (best of N candidate actions scored by the "
        "world model). Final success: the mean of the seeds' final success rates, from the evaluation runs (* marks "
        "a group where some seed has none and its last in-training evaluation is used); 95 % interval: a "
        f"percentile bootstrap over seeds ({BOOTSTRAP_RESAMPLES} resamples, fixed seed), widened where narrower to "
        "the mean of the seeds' Wilson intervals (the seeds share the filters, so their successes are not pooled); "
        "n: filters per seed. "
        f"IQM: interquartile mean of the seeds' final success rates, 95 % stratified-bootstrap interval (rliable, "
        f"{RLIABLE_RESAMPLES} resamples). "
        "Steps to a target: first evaluation step at or above it, median over seeds with a 95 % bootstrap interval "
        'when every seed reached it; else "≥ x (k/N reached)", a lower bound: the median with each unreached seed '
        "at its last evaluated step."
    )
    if comparison.reference:
        text += (
            f" vs SAC: median steps of {comparison.reference} (SAC on the same filters) / median steps of the group, "
            'with a 95 % bootstrap interval over the seeds of both; "≥ x [l, ∞)" where SAC has seeds that did not '
            "reach the target within their steps (their last step stands in: the ratio and the interval's lower "
            'end are lower bounds), "≤ x [0, h]" where the group has such seeds, "–" where both have.'
        )
    return text


class FittedTable:
    """The paper-style table as a Rich renderable that fits the width it is printed in.

    When the whole table fits (its natural width, nothing wrapped), it is one table. Otherwise it is
    printed as several tables that each repeat the group column: the final-success columns, then as
    many targets (steps and ratio) per table as fit; a part that is still too wide wraps its cells
    at spaces, and a word wider than its column is folded, never cut to "…"."""

    def __init__(self, comparison: Comparison) -> None:
        self.headers, self.rows = table_rows(comparison)
        self.title, self.caption = f"Sample complexity on {comparison.filter_name}", table_caption(comparison)

    def part(self, columns: Sequence[int], title: str | None = None, caption: str | None = None) -> "Table":
        from rich.table import Table

        table = Table(title=title, caption=caption, caption_justify="left")
        for i in columns:
            table.add_column(self.headers[i], justify="left" if i == 0 else "right", overflow="fold")
        for cells in self.rows:
            table.add_row(*(cells[i] for i in columns))
        return table

    def _natural(self, console, columns: Sequence[int]) -> int:
        return console.measure(self.part(columns), options=console.options.update(width=100_000)).maximum

    def parts(self, console, width: int) -> list[list[int]]:
        """The column indices of each table printed at ``width`` characters."""
        everything = list(range(len(self.headers)))
        if self._natural(console, everything) <= width:
            return [everything]
        first = len(_FINAL_HEADERS)
        parts: list[list[int]] = [list(range(first))]
        current = [0]
        for start in range(first, len(self.headers), 2):
            candidate = current + [start, start + 1]
            if len(current) > 1 and self._natural(console, candidate) > width:
                parts.append(current)
                candidate = [0, start, start + 1]
            current = candidate
        if len(current) > 1:
            parts.append(current)
        return parts

    def __rich_console__(self, console, options):
        from rich.text import Text

        parts = self.parts(console, options.max_width)
        if len(parts) == 1:
            yield self.part(parts[0], self.title, self.caption)
            return
        for i, columns in enumerate(parts):
            yield self.part(columns, self.title if i == 0 else None)
        yield Text(self.caption)  # the full width, not that of the last part


def rich_table(comparison: Comparison) -> FittedTable:
    """The table in the paper's form, for the console (:class:`FittedTable`: one table, or several
    when the console is narrower than the table)."""
    return FittedTable(comparison)


def markdown_table(comparison: Comparison) -> str:
    """The same table as GitHub Markdown, with its legend."""
    headers, rows = table_rows(comparison)
    lines = [
        f"## Sample complexity on {comparison.filter_name}",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|",
    ]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in rows]
    lines += ["", table_caption(comparison), ""]
    headers, rows = seed_rows(comparison)
    if rows:
        lines += [
            "### Per seed",
            "",
            "| " + " | ".join(headers) + " |",
            "|" + "|".join(["---"] * 3 + ["---:"] * (len(headers) - 3)) + "|",
        ]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in rows]
        lines += ["", seed_caption(comparison), ""]
    return "\n".join(lines)


def filters_note(comparison: Comparison) -> str:
    """Which evaluation filters a figure shows, for its title: ``test filters (eval seed 0)``, or,
    when groups of several filter sets are drawn, how their labels say which."""
    from cftool.evaluation import filter_set

    summary = comparison.summary
    sets = sorted({int(s) for s in summary["eval_seed"]}) if "eval_seed" in summary and len(summary) else [0]
    if len(sets) == 1:
        return f"{filter_set(sets[0])} filters (eval seed {sets[0]})"
    return "test filters (eval seed 0) unless the label says [eval seed s]: validation filters"


def _group_colors(comparison: Comparison) -> dict[str, str]:
    """One colour per training group (matplotlib's default cycle, in the table's order), shared by both figures."""
    training = (
        comparison.summary.loc[comparison.summary["kind"] == "training", "group"]
        if not comparison.summary.empty
        else []
    )
    return {group: f"C{i % 10}" for i, group in enumerate(training)}


#: Per training group, in the table's order (cycled): line style and marker, so that two groups whose
#: lines coincide (both at 100 %) stay told apart by more than their colour.
GROUP_LINESTYLES = ("-", (0, (5, 2)), (0, (1, 1.2)), (0, (6, 2, 1.5, 2)))
GROUP_MARKERS = ("o", "s", "^", "D", "v", "P")
#: Baselines (random, oracle, ...): line styles, and their ``zorder`` above the curves and bands.
BASELINE_LINESTYLES = ((0, (1, 1.5)), (0, (6, 2, 1.5, 2)), (0, (5, 2, 1, 2, 1, 2)), (0, (8, 3)))
BASELINE_ZORDER = 4


def _group_styles(comparison: Comparison) -> dict[str, dict[str, Any]]:
    """Per training group: ``color`` (:func:`_group_colors`), ``linestyle``, ``marker`` and, for
    lines drawn one over another, ``linewidth`` (the first widest) and ``zorder`` (the first lowest),
    so a later, thinner line runs inside an earlier, wider one and both stay visible."""
    styles = {}
    for i, (group, color) in enumerate(_group_colors(comparison).items()):
        styles[group] = {
            "color": color,
            "linestyle": GROUP_LINESTYLES[i % len(GROUP_LINESTYLES)],
            "marker": GROUP_MARKERS[i % len(GROUP_MARKERS)],
            "linewidth": max(1.2, 3.4 - 0.7 * i),
            "zorder": 3 + 0.01 * i,
        }
    return styles


def _baseline_rows_drawn(comparison: Comparison) -> list[dict[str, Any]]:
    """The summary's baseline rows with a final success (the horizontal lines of :func:`curves_figure`)."""
    summary = comparison.summary
    if summary.empty:
        return []
    return summary[(summary["kind"] == "baseline") & (summary["final_n"] > 0)].to_dict("records")


def _steps_axis(ax) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: format_steps(x) if x else "0"))


def curves_figure(comparison: Comparison, log_x: bool = False):
    """Mean success curve (%) with its 95 % band per training group (solid, in the colour and with
    the marker of :func:`_group_styles`), the targets, and every baseline (random, oracle, extract,
    ...) as a labelled dashed horizontal line over the curves and bands (matplotlib Figure, Agg
    canvas); the title says when there is none.

    The y axis reaches below 0 % so a curve that stays at 0 is drawn above the x axis, not on it; the
    legend sits outside the axes, so it covers no band."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import PercentFormatter

    fig = Figure(figsize=(9, 4.8))
    ax = fig.add_subplot()
    styles = _group_styles(comparison)
    for group, curve in comparison.curves.groupby("group", sort=False):
        curve = curve.sort_values("step")
        seeds = int(curve["seeds"].iloc[0])
        style = styles.get(group, {"color": None, "linestyle": "-", "marker": "o", "linewidth": 1.6, "zorder": 3})
        ax.plot(
            curve["step"],
            100 * curve["mean"],
            **{**style, "linestyle": "-", "linewidth": min(style["linewidth"], 2.2)},  # dashes: baselines
            markersize=4,
            label=f"{group} ({seeds} seed{'s' if seeds != 1 else ''})",
        )
        ax.fill_between(
            curve["step"],
            100 * curve["low"],
            100 * curve["high"],
            color=style["color"],
            alpha=0.2,
            linewidth=0,
            zorder=2,
        )
    baselines = _baseline_rows_drawn(comparison)
    for i, row in enumerate(baselines):
        ax.axhline(
            100 * row["final_success"],
            color=f"C{(len(styles) + i) % 10}",
            linestyle=BASELINE_LINESTYLES[i % len(BASELINE_LINESTYLES)],
            linewidth=1.8,
            zorder=BASELINE_ZORDER,
            label=f"{row['group']}: {_percent(row['final_success'])} % of {int(row['final_n']):,d} filters",
        )
    for target in comparison.targets:
        ax.axhline(100 * target, color="grey", linestyle="--", linewidth=0.8, zorder=0)
        ax.annotate(
            f"{target_label(target)} %",
            (1, 100 * target),
            xycoords=("axes fraction", "data"),
            xytext=(3, 0),
            textcoords="offset points",
            fontsize=7,
            color="grey",
            va="center",
        )
    if log_x:
        ax.set_xscale("log")
    else:
        _steps_axis(ax)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.yaxis.set_major_formatter(PercentFormatter(100, decimals=0))
    ax.set_ylim(-4, 104)
    lines = (
        "baselines as horizontal lines"
        if baselines
        else "no baseline evaluation in the store (cftool evaluate --policy random)"
    )
    ax.set_title(
        f"{comparison.filter_name}: mean success over seeds, 95 % interval; {lines}\n{filters_note(comparison)}",
        fontsize=10,
    )
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.06, 1.0), fontsize=8, frameon=False)
    return fig


def performance_profiles(comparison: Comparison) -> "pd.DataFrame":
    """rliable's performance profile of each training group over its seeds' final success
    (:func:`performance_profile` at :data:`PROFILE_TAUS`): columns ``group, seeds, tau`` (%),
    ``fraction`` (of seeds with final success > τ), ``low, high`` (95 % stratified-bootstrap band)."""
    import pandas as pd

    columns = ["group", "seeds", "tau", "fraction", "low", "high"]
    finals = comparison.finals
    if finals is None or finals.empty:
        return pd.DataFrame(columns=columns)
    frames = []
    for group in comparison.summary.loc[comparison.summary["kind"] == "training", "group"]:
        values = 100 * finals.loc[finals["group"] == group, "success_rate"].to_numpy(dtype=float)
        if values.size == 0 or np.isnan(values).any():
            continue
        fraction, low, high = performance_profile(values)
        frames.append(
            pd.DataFrame(
                {
                    "group": group,
                    "seeds": values.size,
                    "tau": PROFILE_TAUS,
                    "fraction": fraction,
                    "low": low,
                    "high": high,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)[columns] if frames else pd.DataFrame(columns=columns)


def profiles_figure(comparison: Comparison, profiles: "pd.DataFrame"):
    """The performance profiles (rliable's ``plot_performance_profiles``) on a matplotlib Figure, one
    style per group (:func:`_group_styles`: colour, line style, marker, the first drawn widest and
    lowest), markers staggered along τ so that coinciding profiles (every seed above 98 %) show each
    group's line and marks."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import PercentFormatter

    _, _, plot_utils = _rliable()
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    styles = _group_styles(comparison)
    default = {"color": "C0", "linestyle": "-", "marker": "o", "linewidth": 2.0, "zorder": 3}
    curves, bands, named = {}, {}, {}
    for group, frame in profiles.groupby("group", sort=False):
        seeds = int(frame["seeds"].iloc[0])
        name = f"{group} ({seeds} seed{'s' if seeds != 1 else ''})"
        named[name] = styles.get(group, default)
        curves[name] = frame["fraction"].to_numpy(dtype=float)
        bands[name] = (frame["low"].to_numpy(dtype=float), frame["high"].to_numpy(dtype=float))
    plot_utils.plot_performance_profiles(
        curves,
        np.asarray(PROFILE_TAUS),
        performance_profile_cis=bands,
        ax=ax,
        colors={name: style["color"] for name, style in named.items()},
        linestyles={name: style["linestyle"] for name, style in named.items()},
        xticks=[0, 20, 40, 60, 80, 90, 100],
        xlabel="final success rate τ",
        ylabel="fraction of seeds with final success > τ",
        labelsize="medium",
        ticklabelsize="small",
        alpha=0.2,
    )
    step = max(1, len(PROFILE_TAUS) // 10)
    lines = {line.get_label(): line for line in ax.get_lines()}
    for i, (name, style) in enumerate(named.items()):
        offset = (i * step) // max(1, len(named))  # each group's markers at other τ
        lines[name].set(
            marker=style["marker"],
            markevery=slice(offset, None, step),
            markersize=6,
            markeredgecolor="white",
            markeredgewidth=0.6,
            linewidth=style["linewidth"],
            zorder=style["zorder"],
        )
    ax.xaxis.set_major_formatter(PercentFormatter(100, decimals=0))
    ax.set_xlim(0, 100)
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(
        f"{comparison.filter_name}: performance profiles over seeds (rliable), 95 % stratified-bootstrap bands"
        f"\n{filters_note(comparison)}",
        fontsize=10,
    )
    if curves:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return fig


def _save_figure(fig, path: Path) -> None:
    import os

    tmp = path.with_name(f".tmp{os.getpid()}-{path.name}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)


def write_outputs(comparison: Comparison, out_dir: Path, log_x: bool = False) -> list[Path]:
    """Write :data:`OUTPUT_FILES` to ``out_dir`` (created); returns their paths. Raises OSError."""
    import pandas as pd

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / name for name in OUTPUT_FILES]
    comparison.summary.to_csv(paths[0], index=False)
    paths[1].write_text(markdown_table(comparison))
    comparison.curves.to_csv(paths[2], index=False)
    _save_figure(curves_figure(comparison, log_x=log_x), paths[3])
    profiles = performance_profiles(comparison)
    profiles.to_csv(paths[4], index=False)
    _save_figure(profiles_figure(comparison, profiles), paths[5])
    seeds = comparison.seeds if comparison.seeds is not None else pd.DataFrame(columns=SEED_COLUMNS)
    seeds.to_csv(paths[6], index=False)
    return paths


# --- the store -----------------------------------------------------------------------------------


def _int_or(value: Any, default: int) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return default


def _float_or_nan(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def load_store(
    filter_name: str,
    tracking_uri: str | None = None,
    spec_sha256: str | set[str] | None = None,
    pool_settings: bool = False,
) -> CompareData:
    """Read the filter's training and evaluation runs from the store (see the module docstring).

    ``spec_sha256``: keep only runs of that version of the spec (their ``spec_sha256`` tag is this
    value or one of this set, see :func:`cftool.tracking.spec_hashes`;
    an evaluation run without the tag follows its training run): a recalibrated spec is another
    task, and its runs must not pool with the old ones. None keeps every run.

    ``pool_settings``: keep every run of a group, whatever its settings (default: only those of the
    group's newest evaluated run, :func:`keep_newest_settings`)."""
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
        base = {
            "run_id": run.info.run_id,
            "algorithm": tags.get("algorithm", "unknown"),
            "variant": tags.get("variant", "default") or "default",
            "seed": tags.get("seed", "?"),
            "start_time": run.info.start_time or 0,
        }
        if kind == tracking.RUN_KIND_TRAINING:
            params = run.data.params
            status = run.info.status
            if status == "RUNNING" and tracking.process_state(tags.get(tracking.PROCESS_TAG)) == "gone":
                status = "RUNNING (its process is gone)"
            train_rows.append(
                {
                    **base,
                    "status": status,
                    "eval_n": _float_or_nan(params.get("eval_n")),
                    "settings": training_settings(params),
                    "eval_seed": _int_or(params.get("eval_seed"), 0),
                }
            )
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
    if not pool_settings:
        kept, notes = keep_newest_settings(runs, set(curves["run_id"]))
        left_out = set(runs["run_id"]) - set(kept["run_id"])
        runs = kept.reset_index(drop=True)
        curves = curves[~curves["run_id"].isin(left_out)].reset_index(drop=True)
        eval_rows = [row for row in eval_rows if row[1] not in left_out]
    if other_spec["training"] or other_spec["evaluation"]:
        notes.append(
            f"left out {other_spec['training']} training and {other_spec['evaluation']} evaluation run(s) "
            f"of other versions of the {filter_name} spec (their spec_sha256 differs from the spec file's); "
            "--all-specs includes them"
        )
    evaluations = []
    defaults = {algorithm: config_defaults(algorithm) for algorithm in {row["algorithm"] for row in train_rows}}
    acting = {  # the plan_candidates each training run acted with (the default where it logged none)
        row["run_id"]: dict(row["settings"]).get("plan_candidates", defaults[row["algorithm"]].get("plan_candidates"))
        for row in train_rows
    }
    other_policy: dict[tuple[str, str], int] = {}  # (training run, plan_candidates) -> evaluations left out
    for base, training_run_id, run in eval_rows:
        plan = run.data.params.get("plan_candidates")
        if plan is not None and acting.get(training_run_id) not in (None, plan):
            key = (training_run_id, plan)
            other_policy[key] = other_policy.get(key, 0) + 1
            continue
        tracked = tracking.TrackedRun(base["run_id"], uri)
        history = tracked.metric_history("eval/success_rate")
        n = run.data.metrics.get("eval/n", _float_or_nan(run.data.params.get("n")))
        if not history or math.isnan(n):
            notes.append(f"evaluation run {base['run_id']} has no eval/success_rate or eval/n; left out")
            continue
        step, rate = history[-1]
        evaluations.append(
            {
                **base,
                "training_run_id": training_run_id,
                "step": float(step),
                "n": float(n),
                "success_rate": float(rate),
                "eval_seed": _int_or(run.data.tags.get("eval_seed", run.data.params.get("seed")), 0),
            }
        )
    for (training_run_id, plan), count in other_policy.items():  # one line per training run, not per evaluation
        notes.append(
            f"left out {count} evaluation run(s) of training run {training_run_id[:8]} that acted with "
            f"plan_candidates={plan} (the training run's: {acting[training_run_id]}); they measure another policy"
        )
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
