"""``cftool compare`` on a synthetic MLflow store whose curves and evaluations are known.

The store holds, for 6p2z: SAC (3 seeds) reaching 90 % at 40k/50k/60k and 99 % at 60k/70k/80k;
Dreamer with the learned decoder (3 seeds, plus an older failed rerun of seed 0) reaching 90 % at
10k/10k/20k and 99 % at 20k/30k/never; Dreamer with σ = 1 (one seed, from an older store without
``run_kind``) that never reaches 90 %; 10 000-filter evaluation runs with known successes (and a
newer 20-filter one of the same checkpoint); random, oracle and extract baseline evaluations (the
oracle's newest one is on 20 filters, its largest on 200); a parent run and a comparison run that
must be ignored; an evaluation of a training run that is not in the store, and one of a checkpoint
file without a training run.

For 8p4z (issue 18's situation): one SAC seed that never reaches 90 % within its 300k steps, Dreamer
(3 seeds) reaching 90 % at 60k/70k/90k and 99 % at 90k/100k/never, and a Dreamer σ = 1 seed at 0 %
throughout: the lower-bound forms of the table.

Exact bootstrap intervals are pinned by enumerating every resample (:func:`_exact_quantiles`), for
cases whose quantiles sit well inside one value's probability mass, so the Monte Carlo bootstrap
cannot land elsewhere.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from typer.testing import CliRunner

from cftool import compare as cmp
from cftool import tracking
from cftool.cli import app
from cftool.evaluation import wilson_interval
from cftool.spec import SPEC_DIR

FILTER = "6p2z"
#: Runs of the packaged spec file carry its hash (as real runs do); OLD_SPEC stands for an earlier version.
SPEC_SHA = tracking.spec_hash((SPEC_DIR / f"{FILTER}.yaml").read_text())
BOUNDS_FILTER = "8p4z"
BOUNDS_SPEC_SHA = tracking.spec_hash((SPEC_DIR / f"{BOUNDS_FILTER}.yaml").read_text())
OLD_SPEC_SHA = tracking.spec_hash("an earlier version of the spec")
SAC_STEPS = [10_000 * i for i in range(1, 11)]  # 10k … 100k
SAC_CURVES = {
    "0": [0.10, 0.30, 0.60, 0.92, 0.95, 0.99, 0.985, 0.996, 0.997, 0.998],  # 90 % at 40k, 99 % at 60k (then dips)
    "1": [0.05, 0.20, 0.50, 0.85, 0.92, 0.97, 0.991, 0.995, 0.996, 0.997],  # 50k, 70k
    "2": [0.05, 0.10, 0.40, 0.70, 0.80, 0.93, 0.96, 0.993, 0.995, 0.996],  # 60k, 80k
}
DREAMER_STEPS = [5_000 * i for i in range(1, 11)]  # 5k … 50k
DREAMER_CURVES = {
    "0": [0.50, 0.92, 0.96, 0.992, 0.994, 0.994, 0.995, 0.995, 0.996, 0.996],  # 90 % at 10k, 99 % at 20k
    "1": [0.60, 0.90, 0.95, 0.97, 0.98, 0.992, 0.993, 0.994, 0.995, 0.995],  # 10k (exactly 0.90), 30k
    "2": [0.30, 0.70, 0.85, 0.91, 0.95, 0.96, 0.97, 0.98, 0.984, 0.984],  # 20k, never 99 %
}
ORIGINAL_CURVE = [0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.55, 0.60]  # Dreamer σ = 1, one seed
DREAMER_EVAL_N = 250
SAC_FINAL = {"0": 9990, "1": 9995, "2": 9985}  # successes of 10 000 at 100k
DREAMER_FINAL = {"0": 9950, "1": 9900}  # seed 2 has no evaluation run: its last training evaluation counts
RANDOM_FINAL = {"0": 12, "1": 8}
# 8p4z: SAC never at 90 % by 300k; Dreamer at 90 % from 60k/70k/90k, at 99 % from 90k/100k/never
BOUNDS_SAC_STEPS = [25_000 * i for i in range(1, 13)]  # 25k … 300k
BOUNDS_SAC_CURVE = [0.0, 0.0, 0.02, 0.1, 0.3, 0.5, 0.6, 0.7, 0.8, 0.85, 0.88, 0.89]
BOUNDS_DREAMER_STEPS = [10_000 * i for i in range(1, 11)]  # 10k … 100k
BOUNDS_DREAMER_CURVES = {
    "0": [0, 0, 0, 0, 0.026, 0.95, 0.97, 0.98, 0.99, 0.995],
    "1": [0, 0, 0, 0, 0, 0.2, 0.92, 0.96, 0.985, 0.99],
    "2": [0, 0, 0, 0, 0, 0, 0.4, 0.8, 0.93, 0.97],
}
#: rliable resamples in this module's tests unless a test sets them (the default costs ~1 s per group).
FAST_RESAMPLES = 200
DEFAULT_RLIABLE_RESAMPLES = cmp.RLIABLE_RESAMPLES

runner = CliRunner()


def _training_run(
    algorithm: str,
    variant: str,
    seed: str,
    steps,
    rates,
    n: int | None,
    status: str = "FINISHED",
    kind: bool = True,
    spec_sha: str = SPEC_SHA,
    filter_name: str = FILTER,
    params: dict | None = None,
):
    tags = tracking.standard_tags(
        algorithm, filter_name, int(seed), variant=variant, extra={tracking.SPEC_HASH_TAG: spec_sha}
    )
    if not kind:
        del tags[tracking.RUN_KIND_TAG]  # an older store: no run_kind tag
    run = tracking.start_run(filter_name, tracking.run_name(algorithm, int(seed), variant), tags=tags)
    run.log_params({"eval_n": 500 if n is None else n, **(params or {})})
    for step, rate in zip(steps, rates):
        metrics = {"eval/success_rate": rate, "eval/mean_return": 10 * rate}
        if n is not None:
            k = round(rate * n)
            low, high = wilson_interval(k, n)
            metrics.update({"eval/n": n, "eval/success_ci_low": low, "eval/success_ci_high": high})
        run.log_metrics(metrics, step)
    run.finish(status)
    return run


def _evaluation_run(
    training,
    algorithm: str,
    variant: str,
    seed: str,
    step: int,
    successes: int,
    n: int = 10_000,
    spec_sha: str | None = SPEC_SHA,
    params: dict | None = None,
):
    tags = tracking.standard_tags(
        algorithm, FILTER, int(seed), variant=variant, extra={tracking.RUN_KIND_TAG: tracking.RUN_KIND_EVALUATION}
    )
    if spec_sha is not None:
        tags[tracking.SPEC_HASH_TAG] = spec_sha
    if training is not None:
        tags[tracking.TRAINING_RUN_TAG] = training if isinstance(training, str) else training.run_id
    run = tracking.start_run(FILTER, f"eval-{algorithm}-seed{seed}", tags=tags)
    if params:
        run.log_params(params)
    low, high = wilson_interval(successes, n)
    run.log_metrics(
        {"eval/success_rate": successes / n, "eval/success_ci_low": low, "eval/success_ci_high": high, "eval/n": n},
        step,
    )
    run.finish()
    return run


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The synthetic store; returns (folder, tracking URI, {name: run})."""
    root = tmp_path_factory.mktemp("compare")
    uri = f"sqlite:///{root}/mlflow.db"
    runs = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        mp.setenv(tracking.TRACKING_URI_ENV, uri)
        # an older rerun of dreamer seed 0 that failed: left out in favour of the finished one
        runs["dreamer-failed"] = _training_run(
            "dreamer", "learned", "0", DREAMER_STEPS, [0.1] * 8 + [0.95, 0.999], DREAMER_EVAL_N, status="FAILED"
        )
        for seed, curve in SAC_CURVES.items():
            runs[f"sac{seed}"] = _training_run("sac", "sb3-default", seed, SAC_STEPS, curve, None)
        for seed, curve in DREAMER_CURVES.items():
            runs[f"dreamer{seed}"] = _training_run("dreamer", "learned", seed, DREAMER_STEPS, curve, DREAMER_EVAL_N)
        runs["original"] = _training_run(
            "dreamer", "fixed1", "0", DREAMER_STEPS, ORIGINAL_CURVE, DREAMER_EVAL_N, kind=False
        )
        # a parent run with a curve of its own, and an earlier comparison run: both must be ignored
        parent = tracking.start_run(
            FILTER,
            "sac-seeds0-2",
            tags={
                "algorithm": "sac",
                "variant": "sb3-default",
                "filter": FILTER,
                "seed": "0-2",
                tracking.RUN_KIND_TAG: tracking.RUN_KIND_PARENT,
            },
        )
        parent.log_metrics({"eval/success_rate": 1.0}, 1_000)
        parent.finish()
        tracking.start_run(FILTER, "compare", tags={tracking.RUN_KIND_TAG: tracking.RUN_KIND_COMPARISON}).finish()
        for seed, k in SAC_FINAL.items():
            _evaluation_run(runs[f"sac{seed}"], "sac", "sb3-default", seed, 100_000, k)
        # a newer evaluation of an earlier checkpoint of SAC seed 0: the final one is the 100k one
        _evaluation_run(runs["sac0"], "sac", "sb3-default", "0", 50_000, 9_000)
        # a newer, smaller evaluation of SAC seed 1's final checkpoint: the 10 000-filter one stays its final
        _evaluation_run(runs["sac1"], "sac", "sb3-default", "1", 100_000, 20, n=20)
        for seed, k in DREAMER_FINAL.items():
            _evaluation_run(runs[f"dreamer{seed}"], "dreamer", "learned", seed, 50_000, k)
        _evaluation_run(runs["original"], "dreamer", "fixed1", "0", 50_000, 6_981)
        _evaluation_run("0" * 32, "sac", "sb3-default", "5", 100_000, 10_000)  # its training run is not in the store
        for seed, k in RANDOM_FINAL.items():
            _evaluation_run(None, "random", "default", seed, 0, k)
        _evaluation_run(None, "oracle", "default", "0", 0, 198, n=200)
        _evaluation_run(None, "oracle", "default", "0", 0, 20, n=20)  # newer and smaller: not the baseline row
        _evaluation_run(None, "extract", "default", "0", 0, 150, n=200)
        _evaluation_run(
            None, "sac", "sb3-default", "7", 100_000, 9_999
        )  # `evaluate --checkpoint FILE`: no training run
        # runs of an earlier version of the spec: a PPO that would be its own group, its evaluation (no
        # hash tag: it follows its training run) and a random baseline; all left out unless asked for
        runs["old-spec"] = _training_run("ppo", "default", "0", SAC_STEPS, SAC_CURVES["0"], None, spec_sha=OLD_SPEC_SHA)
        _evaluation_run(runs["old-spec"], "ppo", "default", "0", 100_000, 5_000, spec_sha=None)
        _evaluation_run(None, "random", "default", "3", 0, 500, spec_sha=OLD_SPEC_SHA)
        # 8p4z: the lower bounds
        bounds = {"filter_name": BOUNDS_FILTER, "spec_sha": BOUNDS_SPEC_SHA}
        runs["bounds-sac"] = _training_run(
            "sac", "sb3-default", "0", BOUNDS_SAC_STEPS, BOUNDS_SAC_CURVE, None, **bounds
        )
        for seed, curve in BOUNDS_DREAMER_CURVES.items():
            runs[f"bounds-dreamer{seed}"] = _training_run(
                "dreamer", "learned", seed, BOUNDS_DREAMER_STEPS, curve, DREAMER_EVAL_N, **bounds
            )
        runs["bounds-zero"] = _training_run(
            "dreamer", "fixed1", "0", BOUNDS_DREAMER_STEPS, [0.0] * 10, DREAMER_EVAL_N, **bounds
        )
    return root, uri, runs


@pytest.fixture(autouse=True)
def fast_rliable(monkeypatch):
    """Fewer rliable resamples (the IQM and profile bands) in every test unless the test sets its own."""
    monkeypatch.setattr(cmp, "RLIABLE_RESAMPLES", FAST_RESAMPLES)


@pytest.fixture
def in_store(store, monkeypatch):
    root, uri, runs = store
    monkeypatch.chdir(root)  # artifacts go to ./mlruns of the store's folder
    monkeypatch.delenv(tracking.TRACKING_URI_ENV, raising=False)
    return root, uri, runs


def _compare_store(uri: str, filter_name: str, spec_sha: str) -> cmp.Comparison:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cmp, "RLIABLE_RESAMPLES", FAST_RESAMPLES)
        return cmp.compare(cmp.load_store(filter_name, uri, spec_sha256=spec_sha), (0.9, 0.99))


@pytest.fixture(scope="module")
def comparison(store) -> cmp.Comparison:
    """The 6p2z comparison (computed once: the tests only read it)."""
    return _compare_store(store[1], FILTER, SPEC_SHA)


@pytest.fixture(scope="module")
def bounds(store) -> cmp.Comparison:
    """The 8p4z comparison, where SAC never reached 90 %."""
    return _compare_store(store[1], BOUNDS_FILTER, BOUNDS_SPEC_SHA)


def _exact_quantiles(values, statistic, levels=(0.025, 0.975), margin=0.01) -> list[float]:
    """The ``levels`` quantiles of ``statistic`` over every bootstrap resample of ``values``, exactly
    (each multiset of draws with its multinomial probability), checking that each quantile lies at
    least ``margin`` inside one value's probability mass, so that a Monte Carlo bootstrap of ~10⁴
    resamples (standard error ≈ 0.0016 at 2.5 %) gives the same value."""
    distinct = sorted(set(values))
    counts, n = Counter(values), len(values)
    mass: Counter = Counter()
    for draw in itertools.combinations_with_replacement(range(len(distinct)), n):
        k = Counter(draw)
        probability = math.factorial(n)
        for i, c in k.items():
            probability *= (counts[distinct[i]] / n) ** c / math.factorial(c)
        mass[round(float(statistic(np.array([distinct[i] for i in draw]))), 9)] += probability
    support = sorted(mass)
    cdf = np.cumsum([mass[v] for v in support])
    assert cdf[-1] == pytest.approx(1.0)
    out = []
    for level in levels:
        i = int(np.searchsorted(cdf, level))
        below = cdf[i - 1] if i else 0.0
        assert below <= level - margin and cdf[i] >= level + margin, (level, support[i], below, cdf[i])
        out.append(support[i])
    return out


def _row(comparison: cmp.Comparison, group: str) -> dict:
    rows = comparison.summary[comparison.summary["group"] == group]
    assert len(rows) == 1, comparison.summary["group"].tolist()
    return rows.iloc[0].to_dict()


# --- the comparison from the store ---------------------------------------------------------------


def test_groups_ignore_parent_comparison_and_failed_rerun(comparison):
    groups = [
        "sac/sb3-default",
        "dreamer/fixed1",
        "dreamer/learned",
        "extract",
        "oracle",
        "random",
        "sac/sb3-default (checkpoints)",
    ]
    assert comparison.summary["group"].tolist() == groups
    assert comparison.reference == "sac/sb3-default"
    sac = _row(comparison, "sac/sb3-default")
    assert sac["seeds"] == 3 and sac["seed_list"] == "0;1;2"  # the parent run "0-2" is not a fourth seed
    learned = _row(comparison, "dreamer/learned")
    assert learned["seeds"] == 3
    assert any("left out" in note and "FAILED" in note for note in comparison.notes)
    assert any("0" * 32 in note and "not in this experiment" in note for note in comparison.notes)


def test_steps_to_target_medians_intervals_and_ratios(comparison):
    sac = _row(comparison, "sac/sb3-default")
    assert sac["steps_to_90_per_seed"] == "40000;50000;60000"
    assert sac["steps_to_99_per_seed"] == "60000;70000;80000"  # seed 0: first reached at 60k, despite the dip at 70k
    assert sac["steps_to_90_median"] == 50_000 and sac["steps_to_99_median"] == 70_000
    for label, values in (("90", [40_000, 50_000, 60_000]), ("99", [60_000, 70_000, 80_000])):
        # the percentile bootstrap of the median of 3 distinct values: 7/27 of the resamples have the
        # smallest as median, 7/27 the largest, so the 95 % interval is exactly [min, max]
        assert _exact_quantiles(values, np.median) == [min(values), max(values)]
        assert (sac[f"steps_to_{label}_ci_low"], sac[f"steps_to_{label}_ci_high"]) == (min(values), max(values))
        assert sac[f"ratio_vs_sac_{label}"] == 1.0 and sac[f"ratio_vs_sac_{label}_bound"] == "exact"
        assert math.isnan(sac[f"steps_to_{label}_lower_bound"])

    learned = _row(comparison, "dreamer/learned")
    assert learned["steps_to_90_per_seed"] == "10000;10000;20000"  # seed 1 is exactly 0.90 at 10k: reached
    assert learned["steps_to_90_median"] == 10_000
    # 20/27 of the resamples have median 10k, 7/27 have 20k
    assert _exact_quantiles([10_000, 10_000, 20_000], np.median) == [10_000, 20_000]
    assert (learned["steps_to_90_ci_low"], learned["steps_to_90_ci_high"]) == (10_000, 20_000)
    assert learned["ratio_vs_sac_90"] == pytest.approx(5.0) and learned["ratio_vs_sac_90_bound"] == "exact"  # 50k / 10k
    # one seed never reaches 99 % by its last evaluation (50k): no median, a lower bound on the steps
    # (the median of 20k, 30k and 50k) and so an upper bound on the ratio: 70k / 30k
    assert learned["steps_to_99_per_seed"] == "20000;30000;>50000"
    assert learned["steps_to_99_reached"] == 2
    assert math.isnan(learned["steps_to_99_median"]) and math.isnan(learned["steps_to_99_ci_low"])
    assert learned["steps_to_99_lower_bound"] == 30_000
    assert learned["ratio_vs_sac_99"] == pytest.approx(70 / 30) and learned["ratio_vs_sac_99_bound"] == "upper"

    original = _row(comparison, "dreamer/fixed1")  # one seed that never reaches 90 % in its 50k steps
    assert original["steps_to_90_reached"] == 0 and math.isnan(original["steps_to_90_median"])
    assert original["steps_to_90_per_seed"] == ">50000" and original["steps_to_90_lower_bound"] == 50_000
    assert original["ratio_vs_sac_90"] == pytest.approx(1.0) and original["ratio_vs_sac_90_bound"] == "upper"


def test_lower_bounds_where_sac_or_a_group_never_reached_a_target(bounds):
    """Issue 18's 8p4z: SAC's one seed is at 89 % after 300k steps."""
    assert bounds.reference == "sac/sb3-default"
    sac = _row(bounds, "sac/sb3-default")
    for label in ("90", "99"):
        assert sac[f"steps_to_{label}_reached"] == 0 and math.isnan(sac[f"steps_to_{label}_median"])
        assert sac[f"steps_to_{label}_per_seed"] == ">300000" and sac[f"steps_to_{label}_lower_bound"] == 300_000
        assert (
            math.isnan(sac[f"ratio_vs_sac_{label}"]) and sac[f"ratio_vs_sac_{label}_bound"] == ""
        )  # a bound against a bound
    learned = _row(bounds, "dreamer/learned")
    assert learned["steps_to_90_per_seed"] == "60000;70000;90000" and learned["steps_to_90_median"] == 70_000
    assert (learned["steps_to_90_ci_low"], learned["steps_to_90_ci_high"]) == (60_000, 90_000)
    # SAC reached 90 % after more than 300k steps, Dreamer at 70k: the ratio is at least 300k / 70k
    assert learned["ratio_vs_sac_90"] == pytest.approx(300 / 70) and learned["ratio_vs_sac_90_bound"] == "lower"
    # 99 %: Dreamer's seed 2 never reached it (bound: the median of 90k, 100k and its last 100k); SAC neither
    assert learned["steps_to_99_per_seed"] == "90000;100000;>100000" and learned["steps_to_99_lower_bound"] == 100_000
    assert math.isnan(learned["ratio_vs_sac_99"]) and learned["ratio_vs_sac_99_bound"] == ""
    zero = _row(bounds, "dreamer/fixed1")
    assert zero["steps_to_90_lower_bound"] == 100_000 and zero["ratio_vs_sac_90_bound"] == ""

    headers, rows = cmp.table_rows(bounds)
    cells = {row[0]: dict(zip(headers, row)) for row in rows}
    assert cells["sac/sb3-default"]["Steps to 90 % [95 % CI]"] == "≥ 300k (0/1 reached)"
    assert cells["sac/sb3-default"]["vs SAC (90 %)"] == "–"
    assert cells["dreamer/learned"]["Steps to 90 % [95 % CI]"] == "70k [60k, 90k]"
    # 4.2857 rounded down: a bound never overstated; its interval's lower end 300k / 90k (the resampled median
    # of 60k, 70k, 90k is 90k in 7/27 of the resamples), open above
    assert cells["dreamer/learned"]["vs SAC (90 %)"] == "≥ 4.28× [3.33, ∞)"
    assert cells["dreamer/learned"]["Steps to 99 % [95 % CI]"] == "≥ 100k (2/3 reached)"
    assert cells["dreamer/learned"]["vs SAC (99 %)"] == "–"
    assert cells["dreamer/fixed1"]["Steps to 90 % [95 % CI]"] == "≥ 100k (0/1 reached)"


def test_bounds_in_summary_csv_and_markdown_and_the_cli(in_store, bounds, tmp_path):
    _, uri, _ = in_store
    paths = cmp.write_outputs(bounds, tmp_path / "out")
    summary = pd.read_csv(paths[0], keep_default_na=False, na_values=[""]).set_index("group")
    assert summary.loc["dreamer/learned", "ratio_vs_sac_90"] == pytest.approx(300 / 70)
    assert summary.loc["dreamer/learned", "ratio_vs_sac_90_bound"] == "lower"
    assert (
        pd.isna(summary.loc["sac/sb3-default", "steps_to_90_median"])
        and summary.loc["sac/sb3-default", "steps_to_90_lower_bound"] == 300_000
    )
    assert summary.loc["sac/sb3-default", "steps_to_90_per_seed"] == ">300000"
    markdown = paths[1].read_text()
    assert (
        "| dreamer/learned | 3 | test (0) | actor |" in markdown
        and "| 70k [60k, 90k] | ≥ 4.28× [3.33, ∞) |" in markdown
    )
    assert "≥ 300k (0/1 reached)" in markdown and "a lower bound" in markdown
    result = runner.invoke(
        app, ["compare", "--filter", BOUNDS_FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "cli"), "--no-log"]
    )
    assert result.exit_code == 0, result.output
    for text in ("≥ 4.28×", "≥ 300k (0/1 reached)", "≥ 100k (2/3 reached)", "70k [60k, 90k]"):
        assert text in result.stdout, text
    assert "4.29×" not in result.stdout  # no rounded-up ratio that pretends SAC reached 90 %


def test_per_seed_table_gives_each_seeds_steps_and_final_success(in_store, bounds, tmp_path):
    """Issue 18's per-seed view: every training seed's steps to each target ("> L" where it was not
    there by its last evaluation L) and its final success, in the console, summary.md and seeds.csv."""
    _, uri, runs = in_store
    seeds = bounds.seeds.set_index(["group", "seed"])
    training = bounds.summary.loc[bounds.summary["kind"] == "training", "group"].tolist()
    assert list(dict.fromkeys(bounds.seeds["group"])) == training and len(bounds.seeds) == 5  # the summary's order
    assert seeds.loc[("dreamer/learned", "0"), "steps_to_90"] == 60_000
    assert seeds.loc[("dreamer/learned", "1"), "steps_to_99"] == 100_000
    assert math.isnan(seeds.loc[("dreamer/learned", "2"), "steps_to_99"])
    assert seeds.loc[("dreamer/learned", "2"), "last_step"] == 100_000
    assert seeds.loc[("dreamer/learned", "2"), "run_id"] == runs["bounds-dreamer2"].run_id
    k = round(0.97 * DREAMER_EVAL_N)
    assert seeds.loc[("dreamer/learned", "2"), "final_success"] == pytest.approx(k / DREAMER_EVAL_N)
    assert seeds.loc[("dreamer/learned", "2"), "final_ci_low"] == pytest.approx(wilson_interval(k, DREAMER_EVAL_N)[0])
    headers, rows = cmp.seed_rows(bounds)
    cells = dict(zip(headers, next(r for r in rows if r[0] == "dreamer/learned" and r[1] == "2")))
    assert cells["Steps to 90 %"] == "90k" and cells["Steps to 99 %"] == "> 100k" and cells["n"] == "250"
    sac = dict(zip(headers, rows[0]))
    assert sac["Group"] == "sac/sb3-default" and sac["Steps to 90 %"] == "> 300k"
    paths = cmp.write_outputs(bounds, tmp_path / "out")
    written = pd.read_csv(paths[cmp.OUTPUT_FILES.index("seeds.csv")], dtype={"seed": str})
    assert len(written) == 5 and written["steps_to_90"].isna().sum() == 2  # SAC and σ = 1
    markdown = paths[1].read_text()
    assert "### Per seed" in markdown and "| dreamer/learned | 2 |" in markdown and "| > 100k |" in markdown
    result = runner.invoke(
        app, ["compare", "--filter", BOUNDS_FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "cli"), "--no-log"]
    )
    assert result.exit_code == 0 and "Per seed on 8p4z" in result.stdout and "> 300k" in result.stdout


def test_partial_sac_seeds_give_a_lower_bound_from_the_median_of_reached_and_last_steps():
    def run(run_id, algorithm, seed):
        return {
            "run_id": run_id,
            "algorithm": algorithm,
            "variant": "sb3-default" if algorithm == "sac" else "learned",
            "seed": seed,
            "status": "FINISHED",
            "start_time": 1,
            "eval_n": 100,
        }

    runs = pd.DataFrame([run("s0", "sac", "0"), run("s1", "sac", "1"), run("d0", "dreamer", "0")])
    points = [
        ("s0", 250_000, 0.91),
        ("s0", 300_000, 0.95),
        ("s1", 250_000, 0.5),
        ("s1", 300_000, 0.8),
        ("d0", 70_000, 0.9),
    ]
    curves = pd.DataFrame(
        [
            {"run_id": r, "step": s, "success_rate": v, "ci_low": np.nan, "ci_high": np.nan, "n": np.nan}
            for r, s, v in points
        ]
    )
    result = cmp.compare(cmp.CompareData("toy", runs, curves, cmp.empty_frames()[2]), (0.9,))
    sac, dreamer = _row(result, "sac/sb3-default"), _row(result, "dreamer/learned")
    assert sac["steps_to_90_per_seed"] == "250000;>300000" and sac["steps_to_90_reached"] == 1
    assert sac["steps_to_90_lower_bound"] == 275_000  # the median of 250k and (more than) 300k
    assert dreamer["ratio_vs_sac_90"] == pytest.approx(275 / 70) and dreamer["ratio_vs_sac_90_bound"] == "lower"
    # the resampled SAC median is 250k (both draws of seed 0) in 1/4 of the resamples: the lower end 250k / 70k
    assert cmp.table_rows(result)[1][1][-1] == "≥ 3.92× [3.57, ∞)"


def test_ratio_intervals_over_seeds_and_their_bounds(comparison, bounds):
    """The bootstrap interval over seeds of the ratio of median steps (SAC's resampled independently
    of the group's): exact where every seed of both reached the target, [l, ∞) where SAC has only a
    lower bound, [0, h] where the group has, nothing where both have."""

    def exact(reference, group):
        a, b = _distribution(reference), _distribution(group)  # the resampled medians and their probabilities
        ratio: Counter = Counter()
        for (x, p), (y, q) in itertools.product(a.items(), b.items()):
            ratio[round(x / y, 9)] += p * q
        return _quantiles_of(ratio)

    learned = _row(comparison, "dreamer/learned")
    low, high = exact([40_000, 50_000, 60_000], [10_000, 10_000, 20_000])
    assert (low, high) == (2.0, 6.0)
    assert (learned["ratio_vs_sac_90_ci_low"], learned["ratio_vs_sac_90_ci_high"]) == pytest.approx((low, high))
    # 99 %: seed 2 at > 50k, so the group's steps are lower bounds and the ratio an upper one: [0, h]
    _, high = exact([60_000, 70_000, 80_000], [20_000, 30_000, 50_000])
    assert learned["ratio_vs_sac_99_bound"] == "upper" and high == 4.0
    assert (learned["ratio_vs_sac_99_ci_low"], learned["ratio_vs_sac_99_ci_high"]) == (0.0, pytest.approx(high))
    sac = _row(comparison, "sac/sb3-default")
    assert (sac["ratio_vs_sac_90"], sac["ratio_vs_sac_90_ci_low"], sac["ratio_vs_sac_90_ci_high"]) == (1.0, 1.0, 1.0)

    # 8p4z: SAC's one seed at > 300k: a lower bound, open above; nothing where both only have bounds
    learned = _row(bounds, "dreamer/learned")
    low, _ = exact([300_000], [60_000, 70_000, 90_000])
    assert learned["ratio_vs_sac_90_bound"] == "lower" and low == pytest.approx(300 / 90)
    assert (learned["ratio_vs_sac_90_ci_low"], learned["ratio_vs_sac_90_ci_high"]) == (pytest.approx(low), math.inf)
    assert math.isnan(learned["ratio_vs_sac_99_ci_low"]) and math.isnan(learned["ratio_vs_sac_99_ci_high"])
    summary = bounds.summary.set_index("group")
    assert summary.loc["dreamer/fixed1", "ratio_vs_sac_90_bound"] == "" and math.isnan(
        summary.loc["dreamer/fixed1", "ratio_vs_sac_90_ci_low"]
    )


def _distribution(values) -> dict[float, float]:
    """The exact bootstrap distribution {median: probability} over every resample of ``values``."""
    distinct, counts, n = sorted(set(values)), Counter(values), len(values)
    mass: Counter = Counter()
    for draw in itertools.combinations_with_replacement(range(len(distinct)), n):
        k = Counter(draw)
        probability = math.factorial(n)
        for i, c in k.items():
            probability *= (counts[distinct[i]] / n) ** c / math.factorial(c)
        mass[float(np.median([distinct[i] for i in draw]))] += probability
    return dict(mass)


def _quantiles_of(mass, levels=(0.025, 0.975), margin=0.01) -> list[float]:
    support = sorted(mass)
    cdf = np.cumsum([mass[v] for v in support])
    out = []
    for level in levels:
        i = int(np.searchsorted(cdf, level))
        assert (cdf[i - 1] if i else 0.0) <= level - margin and cdf[i] >= level + margin
        out.append(support[i])
    return out


def test_filter_sets_are_separate_groups_and_the_evaluated_policy_is_named(tmp_path, monkeypatch):
    """Issue 39: runs evaluated on validation filters (eval_seed 1) are groups of their own, never
    pooled with test-filter runs of the same variant (nor their evaluation runs on another filter set
    with the run's own); ratios are taken against SAC on the same filters; tables, curves and figures
    say which filters each number comes from. A Dreamer that plans (plan_candidates > 1) is named
    the planner."""
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv(tracking.TRACKING_URI_ENV, uri)
    steps = [10_000, 20_000]
    _training_run("sac", "sb3-default", "0", steps, [0.5, 0.95], 1000, params={"eval_seed": 0})
    test_runs = [
        _training_run("dreamer", "learned", seed, steps, [0.95, 1.0], 1000, params={"eval_seed": 0})
        for seed in ("0", "1")
    ]
    for seed in ("0", "1"):
        _training_run("dreamer", "learned", seed, steps, [0.2, 0.5], 250, params={"eval_seed": 1})
    _training_run("dreamer", "plan", "0", steps, [0.6, 0.99], 1000, params={"eval_seed": 0, "plan_candidates": 16})
    _evaluation_run(test_runs[0], "dreamer", "learned", "0", 20_000, 990, n=1000, params={"seed": 0})
    _evaluation_run(test_runs[0], "dreamer", "learned", "0", 20_000, 800, n=1000, params={"seed": 1})
    result = cmp.compare(cmp.load_store(FILTER, uri), (0.9,))
    summary = result.summary.set_index("group")
    assert list(summary.index) == [
        "sac/sb3-default",
        "dreamer/learned",
        "dreamer/plan",
        "dreamer/learned [eval seed 1]",
        "dreamer/learned [eval seed 1] (evaluations)",
    ]
    test, validation = summary.loc["dreamer/learned"], summary.loc["dreamer/learned [eval seed 1]"]
    assert (test["filters"], test["eval_seed"], validation["filters"], validation["eval_seed"]) == (
        "test",
        0,
        "validation",
        1,
    )
    assert test["seeds"] == validation["seeds"] == 2 and validation["steps_to_90_per_seed"] == ">20000;>20000"
    # seed 0's final is its evaluation on the test filters (990 of 1000), not the one on validation filters
    assert test["final_success"] == pytest.approx((0.99 + 1.0) / 2) and test["final_n"] == 1000
    cross = summary.loc["dreamer/learned [eval seed 1] (evaluations)"]
    assert (cross["kind"], cross["final_success"], cross["final_n"], cross["filters"]) == (
        "evaluation",
        0.8,
        1000,
        "validation",
    )
    assert test["ratio_vs_sac_90"] == 2.0 and math.isnan(validation["ratio_vs_sac_90"])  # no SAC on validation
    assert "no SAC training runs on the validation (eval seed 1) filters" in " ".join(result.notes)
    assert any("never pooled" in note for note in result.notes)
    assert (summary.loc["dreamer/plan", "policy"], test["policy"], summary.loc["sac/sb3-default", "policy"]) == (
        "planner (16)",
        "actor",
        "actor",
    )
    headers, rows = cmp.table_rows(result)
    cells = {row[0]: dict(zip(headers, row)) for row in rows}
    assert cells["dreamer/learned [eval seed 1]"]["Filters"] == "validation (1)"
    assert cells["dreamer/learned"]["Filters"] == "test (0)" and cells["dreamer/plan"]["Policy"] == "planner (16)"
    assert set(result.curves["eval_seed"]) == {0, 1}
    assert cmp.filters_note(result).startswith("test filters (eval seed 0) unless the label says [eval seed s]")
    ax = cmp.curves_figure(result).axes[0]
    assert "[eval seed s]" in ax.get_title()
    only_test = cmp.compare(cmp.load_store(FILTER, uri), (0.9,))
    only_test.summary = only_test.summary[only_test.summary["eval_seed"] == 0]
    assert cmp.filters_note(only_test) == "test filters (eval seed 0)"


def test_ratio_kinds_and_bound_formats():
    assert cmp.ratio_against(50_000, True, 10_000, True) == (5.0, "exact")
    assert cmp.ratio_against(300_000, False, 70_000, True) == (pytest.approx(300 / 70), "lower")
    assert cmp.ratio_against(70_000, True, 30_000, False) == (pytest.approx(70 / 30), "upper")
    for args in ((300_000, False, 100_000, False), (float("nan"), True, 1.0, True), (1.0, True, 0.0, True)):
        ratio, kind = cmp.ratio_against(*args)
        assert math.isnan(ratio) and kind == ""
    assert cmp.format_ratio(300 / 70, "lower") == "≥ 4.28×" and cmp.format_ratio(300 / 70, "exact") == "4.29×"
    assert cmp.format_ratio(70 / 30, "upper") == "≤ 2.34×"  # 2.333 rounded up: an upper bound
    assert (
        cmp.format_ratio(4.2, "lower") == "≥ 4.20×" and cmp.format_ratio(0.29, "lower") == "≥ 0.29×"
    )  # no float floor error
    assert cmp.format_ratio(float("nan"), "") == "–"
    assert cmp.format_steps(1_234_567) == "1.235M" and cmp.format_steps(1_234_567, round_down=True) == "1.234M"
    assert (
        cmp.format_steps(300_000, round_down=True) == "300k" and cmp.format_steps(12_999, round_down=True) == "12.99k"
    )


def test_bootstrap_interval_is_reproducible(in_store):
    _, uri, _ = in_store
    first = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA)).summary
    second = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA)).summary
    pd.testing.assert_frame_equal(first, second)


def _envelope(successes, n):
    """The interval :func:`cftool.compare_stats.seed_mean_interval` gives, from the exact bootstrap
    quantiles of the mean over seeds and the mean of the seeds' Wilson intervals."""
    rates = [k / m for k, m in zip(successes, n)]
    low, high = _exact_quantiles(rates, np.mean)
    wilson = np.array([wilson_interval(k, m) for k, m in zip(successes, n)])
    return min(low, wilson[:, 0].mean()), max(high, wilson[:, 1].mean())


def test_final_success_is_the_mean_of_each_seeds_latest_evaluation(comparison):
    sac = _row(comparison, "sac/sb3-default")
    # the 50k evaluation of seed 0 (9 000), and seed 1's newer 20-filter one, are not the final ones
    successes = list(SAC_FINAL.values())
    assert sac["final_success"] == pytest.approx(np.mean(successes) / 10_000) and sac["final_n"] == 10_000
    assert (sac["final_ci_low"], sac["final_ci_high"]) == pytest.approx(_envelope(successes, [10_000] * 3))
    pooled = stats.binomtest(sum(successes), 30_000).proportion_ci(method="wilson")
    assert sac["final_ci_low"] < pooled.low and sac["final_ci_high"] > pooled.high  # not 30 000 independent trials
    assert sac["final_source"] == "evaluate" and sac["final_step_min"] == sac["final_step_max"] == 100_000

    learned = _row(comparison, "dreamer/learned")  # seed 2: its last training evaluation, 0.984 of 250
    assert (learned["final_n"], learned["final_n_max"]) == (250, 10_000)
    assert learned["final_success"] == pytest.approx(np.mean([0.995, 0.99, 0.984]))
    assert learned["final_source"] == "mixed"
    low, high = _envelope([9950, 9900, 246], [10_000, 10_000, 250])
    assert (learned["final_ci_low"], learned["final_ci_high"]) == pytest.approx((low, high))

    original = _row(comparison, "dreamer/fixed1")
    assert original["final_success"] == pytest.approx(0.6981) and original["final_n"] == 10_000
    # the IQM of three seeds trims none of them (rliable: 25 % of 3 rounds down to 0): their mean rate
    assert learned["final_iqm"] == pytest.approx(np.mean([0.995, 0.99, 0.984]))
    assert 0.984 <= learned["final_iqm_ci_low"] < learned["final_iqm"] < learned["final_iqm_ci_high"] <= 0.995
    finals = comparison.finals.set_index(["group", "seed"])
    assert finals.loc[("dreamer/learned", "2"), "success_rate"] == pytest.approx(246 / 250)
    assert finals.loc[("sac/sb3-default", "1"), "n"] == 10_000


def test_baseline_evaluations_are_rows_without_steps(comparison):
    random = _row(comparison, "random")
    assert random["kind"] == "baseline" and random["seeds"] == 2
    assert (random["final_success"], random["final_n"]) == (pytest.approx(0.001), 10_000)  # 12 and 8 of 10 000
    assert math.isnan(random["steps_to_90_median"]) and math.isnan(random["final_step_min"])
    assert math.isnan(random["final_iqm"]) and random["ratio_vs_sac_90_bound"] == ""
    checkpoint = _row(comparison, "sac/sb3-default (checkpoints)")  # not pooled into the SAC training group
    assert checkpoint["kind"] == "baseline" and (checkpoint["final_success"], checkpoint["final_n"]) == (
        pytest.approx(0.9999),
        10_000,
    )
    assert (comparison.curves["group"] != "random").all()


def test_baseline_rows_take_the_largest_evaluation_not_the_newest(comparison):
    oracle = _row(comparison, "oracle")  # 198 of 200, then a newer 20-filter check (20 of 20)
    assert (oracle["final_success"], oracle["final_n"], oracle["seeds"]) == (pytest.approx(0.99), 200, 1)
    assert (oracle["final_ci_low"], oracle["final_ci_high"]) == pytest.approx(wilson_interval(198, 200))  # one seed
    extract = _row(comparison, "extract")
    assert (extract["final_success"], extract["final_n"]) == (pytest.approx(0.75), 200)


def test_curve_mean_and_band(comparison):
    curves = comparison.curves.set_index(["group", "step"])
    point = curves.loc[("sac/sb3-default", 50_000)]
    values = [0.95, 0.92, 0.80]  # the three SAC seeds at 50k
    half = stats.t.ppf(0.975, 2) * np.std(values, ddof=1) / math.sqrt(3)
    assert point["mean"] == pytest.approx(0.89)
    assert half == pytest.approx(0.19717, abs=1e-4)  # t(0.975, 2) = 4.3027, sd 0.0794
    assert point["low"] == pytest.approx(0.89 - half) and point["high"] == 1.0  # clipped to a success rate
    assert point["band"] == "t" and point["seeds"] == 3
    assert sorted(comparison.curves.loc[comparison.curves["group"] == "sac/sb3-default", "step"]) == SAC_STEPS
    one = curves.loc[("dreamer/fixed1", 25_000)]  # one seed: the evaluation's Wilson interval (75 of 250)
    assert one["band"] == "wilson" and one["mean"] == pytest.approx(0.30)
    assert (one["low"], one["high"]) == pytest.approx(wilson_interval(75, 250))


def test_files_are_written_and_logged_to_a_comparison_run(in_store, comparison, tmp_path):
    _, uri, _ = in_store
    paths = cmp.write_outputs(comparison, tmp_path / "out")
    assert [p.name for p in paths] == list(cmp.OUTPUT_FILES)
    summary = pd.read_csv(paths[0])
    assert summary["group"].tolist() == comparison.summary["group"].tolist()
    assert summary.loc[summary["group"] == "dreamer/learned", "ratio_vs_sac_90"].item() == pytest.approx(5.0)
    markdown = paths[1].read_text()
    assert (
        "| dreamer/learned | 3 | test (0) | actor |" in markdown
        and "≥ 30k (2/3 reached) | ≤ 2.34× [0, 4.00] |" in markdown
        and "5.00× [2.00, 6.00]" in markdown
    )
    curves = pd.read_csv(paths[2])
    assert set(curves["group"]) == {"sac/sb3-default", "dreamer/learned", "dreamer/fixed1"}
    assert paths[3].read_bytes()[:8] == paths[5].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the performance profile: dreamer/learned's seeds end at 99.5 %, 99.0 % and 98.4 % (246 of 250)
    profiles = pd.read_csv(paths[4]).set_index(["group", "tau"])
    assert set(profiles.index.get_level_values("group")) == {"sac/sb3-default", "dreamer/learned", "dreamer/fixed1"}
    for tau, fraction in ((98.3, 1.0), (98.5, 2 / 3), (98.9, 2 / 3), (99.1, 1 / 3), (99.4, 1 / 3), (99.6, 0.0)):
        assert profiles.loc[("dreamer/learned", tau), "fraction"] == pytest.approx(fraction), tau
    assert (
        profiles.loc[("dreamer/fixed1", 69.8), "fraction"] == 1.0
        and profiles.loc[("dreamer/fixed1", 69.9), "fraction"] == 0.0
    )
    assert (
        profiles.loc["dreamer/fixed1", "low"] == profiles.loc["dreamer/fixed1", "fraction"]
    ).all()  # one seed: no band

    run = cmp.log_comparison(comparison, paths, uri)
    info = run.get()
    assert info.data.tags[tracking.RUN_KIND_TAG] == tracking.RUN_KIND_COMPARISON and info.info.status == "FINISHED"
    assert info.info.experiment_id == tracking.get_or_create_experiment(FILTER, uri)
    assert sorted(a.path for a in run.client.list_artifacts(run.run_id)) == sorted(cmp.OUTPUT_FILES)
    assert run.fetch("summary.md").read_text() == markdown


def _drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    return fig.axes[0], fig.canvas.get_renderer()


def test_curves_figure_shows_zero_curves_baselines_and_an_outside_legend(comparison, bounds):
    ax, renderer = _drawn(cmp.curves_figure(comparison))
    lines = {line.get_label(): line for line in ax.get_lines()}
    # random: the mean of its two seeds (12 and 8 of 10 000 each)
    for group, successes, n in (("oracle", 198, 200), ("extract", 150, 200), ("random", 10, 10_000)):
        label = f"{group}: {100 * successes / n:.2f} % of {n:,d} filters"
        assert label in lines, sorted(lines)
        assert np.allclose(lines[label].get_ydata(), 100 * successes / n)  # a horizontal line, in %
    legend = ax.get_legend()
    assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1  # beside the axes, over no band
    assert {t.get_text() for t in legend.get_texts()} >= {"dreamer/learned (3 seeds)", "oracle: 99.00 % of 200 filters"}
    assert ax.yaxis.get_major_formatter()(50, 0) == "50%"

    ax, _ = _drawn(cmp.curves_figure(bounds))
    zero = next(line for line in ax.get_lines() if line.get_label() == "dreamer/fixed1 (1 seed)")
    assert set(zero.get_ydata()) == {0.0}
    y_zero = ax.transData.transform((50_000, 0.0))[1]
    assert y_zero - ax.get_window_extent().y0 > 5  # pixels above the x axis, not hidden on it


def test_table_fits_80_columns(in_store, comparison, tmp_path):
    _, uri, _ = in_store
    result = runner.invoke(
        app,
        ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "o"), "--no-log"],
        env={"COLUMNS": "80"},
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    lines = lines[: next(i for i, line in enumerate(lines) if line.startswith("Wrote "))]  # the table and its legend
    assert max(len(line) for line in lines) <= 80, max(lines, key=len)
    assert "…" not in result.stdout  # nothing cut
    for text in (
        "sac/sb3-default",
        "dreamer/learned",
        "(checkpoints)",
        "50k [40k, 60k]",
        "≥ 30k (2/3 reached)",
        "≤ 2.34×",
        "5.00×",
    ):
        assert text in result.stdout, text
    assert result.stdout.count("Group") >= 2  # split into parts that repeat the group column
    import io

    from rich.console import Console

    wide = Console(width=cmp.PIPE_WIDTH, file=io.StringIO())  # what the command uses for a file or a pipe: one table
    wide.print(cmp.rich_table(comparison))
    text = wide.file.getvalue()
    assert text.count("Group") == 1, text
    row = next(line for line in text.splitlines() if "dreamer/learned" in line)
    learned = _row(comparison, "dreamer/learned")
    final = f"98.97 [{100 * learned['final_ci_low']:.2f}, {100 * learned['final_ci_high']:.2f}]"
    assert "10k [10k, 20k]" in row and "≤ 2.34×" in row and final in row  # the whole row on one line


# --- the command ---------------------------------------------------------------------------------


def _comparison_runs(uri: str) -> list[str]:
    return [
        r.info.run_id
        for r in tracking.list_runs(FILTER, uri)
        if tracking.run_kind(r.data.tags) == tracking.RUN_KIND_COMPARISON
    ]


def test_cli_prints_the_table_writes_and_logs(in_store, tmp_path):
    _, uri, _ = in_store
    before = set(_comparison_runs(uri))
    out = tmp_path / "cmp"
    result = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(out), "--log-x"])
    assert result.exit_code == 0, result.output
    for text in (
        "sac/sb3-default",
        "dreamer/learned",
        "random",
        "oracle",
        "5.00×",
        "≥ 30k (2/3 reached)",
        "99.90 [",
        "10,000",
        "50k [40k, 60k]",
        "IQM",
    ):
        assert text in result.stdout, text
    assert all((out / name).is_file() for name in cmp.OUTPUT_FILES)
    new = set(_comparison_runs(uri)) - before
    assert len(new) == 1 and new.pop() in result.stdout
    assert "Note:" in result.stderr and "Traceback" not in result.output and "Warning" not in result.stderr


def test_runs_of_other_spec_versions_are_left_out_unless_asked_for(in_store, tmp_path):
    _, uri, _ = in_store
    kept = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA))
    assert not any(g.startswith("ppo") for g in kept.summary["group"])
    random_row = _row(kept, "random")
    assert random_row["seed_list"] == "0;1"  # seed 3 was evaluated on the old spec
    assert any("left out 1 training and 2 evaluation run(s) of other versions" in note for note in kept.notes)
    pooled = cmp.compare(cmp.load_store(FILTER, uri))
    assert _row(pooled, "ppo")["final_n"] == 10_000
    assert _row(pooled, "random")["seed_list"] == "0;1;3"
    # the CLI selects the packaged spec's runs by default and all of them with --all-specs
    default = runner.invoke(
        app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "a"), "--no-log"]
    )
    assert default.exit_code == 0 and "ppo" not in default.stdout and "other versions" in default.stderr, default.output
    # a comment edit is the same spec; a run logged with the hash of the file's text still matches
    text = (SPEC_DIR / f"{FILTER}.yaml").read_text()
    assert tracking.spec_hash("# a new comment\n" + text) == SPEC_SHA
    assert tracking.spec_hash(text.replace("horizon: 100", "horizon: 50")) != SPEC_SHA
    import hashlib

    assert hashlib.sha256(text.encode()).hexdigest() in tracking.spec_hashes(text)
    everything = runner.invoke(
        app,
        ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "b"), "--no-log", "--all-specs"],
    )
    assert everything.exit_code == 0 and "ppo" in everything.stdout, everything.output


def test_runs_of_a_former_default_are_left_out_of_the_variant_unless_pooled(tmp_path, monkeypatch):
    """Runs that share a variant name but were trained with other settings (a former default) are not
    pooled with the newest run's settings: the note names the differing settings. Run-only settings
    (threads, eval_n, seed, total_steps) are no difference; a setting an older run did not log counts
    as the config's default (``model.success_terminates`` false), one the config does not know is no
    difference."""
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv(tracking.TRACKING_URI_ENV, uri)
    monkeypatch.setattr(cmp, "RLIABLE_RESAMPLES", FAST_RESAMPLES)
    steps = [10_000, 20_000, 30_000]
    former = {"train_every": 5, "model.reward_source": "head", "threads": 2, "total_steps": 30_000}
    current = {"train_every": 5, "model.reward_source": "margins", "threads": 1, "total_steps": 100_000}
    made = {}
    for seed, curve in (("0", [0.0, 0.5, 0.95]), ("1", [0.0, 0.2, 0.91]), ("2", [0.0, 0.0, 0.1])):
        made[f"former{seed}"] = _training_run("dreamer", "learned", seed, steps, curve, 250, params=former)
    # seed 0 trained by a version without success_terminates (its default, false, then)
    made["older0"] = _training_run("dreamer", "learned", "0", steps, [0.9, 1.0, 1.0], 1000, params=current)
    for seed, extra in (("0", {}), ("1", {"model.an_option_of_a_later_version": 3})):
        settings = {**current, "model.success_terminates": "true", **extra}
        made[f"current{seed}"] = _training_run(
            "dreamer", "learned", seed, steps, [0.92, 1.0, 1.0], 1000, params=settings
        )
    data = cmp.load_store(FILTER, uri)
    kept = set(data.runs["run_id"])
    assert kept == {made["current0"].run_id, made["current1"].run_id}
    assert set(data.curves["run_id"]) == kept
    left_out = {n.split(": run ")[1].split()[0]: n for n in data.notes if "left out: trained with" in n}
    assert set(left_out) == {made[k].run_id for k in ("former0", "former1", "former2", "older0")}, data.notes
    for k in ("former0", "former1", "former2"):
        assert (
            "model.reward_source=head (not margins), model.success_terminates=false (not true)"
            in left_out[made[k].run_id]
        )
    assert "trained with model.success_terminates=false (not true), unlike" in left_out[made["older0"].run_id]
    row = _row(cmp.compare(data, (0.9,)), "dreamer/learned")
    assert row["seeds"] == 2 and row["steps_to_90_per_seed"] == "10000;10000"
    pooled = cmp.compare(cmp.load_store(FILTER, uri, pool_settings=True), (0.9,))
    row = _row(pooled, "dreamer/learned")  # the newest run per seed, and seed 2 of the former settings
    assert row["seeds"] == 3 and row["steps_to_90_per_seed"] == "10000;10000;>30000"
    monkeypatch.delenv(tracking.TRACKING_URI_ENV)
    cli = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--no-log", "--out", "a"])
    assert cli.exit_code == 0 and "train_every" not in cli.stderr and "(not margins)" in cli.stderr, cli.output
    cli = runner.invoke(
        app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--no-log", "--out", "b", "--pool-settings"]
    )
    assert cli.exit_code == 0 and "left out: trained with" not in cli.stderr, cli.output


def test_a_running_run_whose_process_is_gone_is_named_so(tmp_path, monkeypatch):
    import subprocess
    import sys

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv(tracking.TRACKING_URI_ENV, uri)
    gone = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    tag = tracking.process_tag(gone.pid)
    gone.kill()
    gone.wait()
    crashed = _training_run("dreamer", "learned", "0", [10_000], [0.5], 250, status="RUNNING")
    crashed.set_tags({tracking.PROCESS_TAG: tag})
    live = _training_run("dreamer", "learned", "1", [10_000], [0.5], 250, status="RUNNING")  # this process
    notes = cmp.compare(cmp.load_store(FILTER, uri), (0.9,)).notes
    assert f"dreamer/learned seed 0: run {crashed.run_id} is RUNNING (its process is gone); " in " ".join(notes)
    assert f"dreamer/learned seed 1: run {live.run_id} is RUNNING; its evaluations so far are used" in notes


def test_evaluations_acting_otherwise_than_their_training_run_are_left_out_in_one_note(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv(tracking.TRACKING_URI_ENV, uri)
    planned = _training_run("dreamer", "learned", "0", [10_000], [0.5], 250, params={"plan_candidates": 16})
    for successes in (100, 200, 300):  # the actor's mode alone: another policy than the one trained to plan
        _evaluation_run(planned, "dreamer", "learned", "0", 10_000, successes, n=1000, params={"plan_candidates": 1})
    _evaluation_run(planned, "dreamer", "learned", "0", 10_000, 990, n=1000, params={"plan_candidates": 16})
    data = cmp.load_store(FILTER, uri)
    left_out = [note for note in data.notes if "another policy" in note]
    assert left_out == [
        f"left out 3 evaluation run(s) of training run {planned.run_id[:8]} that acted with plan_candidates=1 "
        "(the training run's: 16); they measure another policy"
    ]
    assert data.evaluations["success_rate"].tolist() == [0.99]  # only the evaluation acting as trained
    row = _row(cmp.compare(data, (0.9,)), "dreamer/learned")
    assert (row["final_n"], row["final_success"]) == (1000, pytest.approx(0.99))


def test_cli_default_out_folder_and_no_log(in_store):
    root, uri, _ = in_store
    before = set(_comparison_runs(uri))
    result = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--targets", "0.5", "--no-log"])
    assert result.exit_code == 0, result.output
    assert "Steps to 50 %" in result.stdout
    summary = pd.read_csv(Path(root) / f"compare-{FILTER}" / "summary.csv")
    assert summary.loc[summary["group"] == "sac/sb3-default", "steps_to_50_per_seed"].item() == "30000;30000;40000"
    assert set(_comparison_runs(uri)) == before


@pytest.mark.parametrize("targets", ["1.5", "0", "-0.9", "0.9,abc", ",", "nan"])
def test_cli_bad_targets_exit_2(in_store, targets):
    _, uri, _ = in_store
    result = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--targets", targets])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: --targets"), result.stderr


def test_cli_no_training_runs_exit_1(in_store, tmp_path):
    _, uri, _ = in_store
    for args, code, reason in (
        (["--filter", "4p0z", "--tracking-uri", uri], 2, "unknown filter '4p0z'"),  # no spec, no experiment
        (["--filter", FILTER, "--tracking-uri", f"sqlite:///{tmp_path}/empty.db"], 1, "no training runs of filter"),
    ):
        result = runner.invoke(app, ["compare", *args, "--out", str(tmp_path / "x")])
        assert result.exit_code == code, result.output
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and reason in lines[0], result.stderr
    assert not (tmp_path / "x").exists()


def test_cli_usage_errors_exit_2(tmp_path):
    for args in ([], ["--filter", FILTER, "--spec", str(tmp_path / "x.yaml")]):
        result = runner.invoke(app, ["compare", *args])
        assert result.exit_code == 2, result.output
        assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("Error:"), result.stderr


# --- the pure computations -----------------------------------------------------------------------


def test_median_interval_degenerate_cases():
    assert cmp.median_interval([16_000]) == (16_000, 16_000, 16_000)  # one seed: the value itself
    assert cmp.median_interval([5.0, 5.0, 5.0]) == (5.0, 5.0, 5.0)
    assert all(math.isnan(v) for v in cmp.median_interval([1.0, float("nan")]))
    values = [12e3, 16e3, 16e3, 20e3, 24e3, 16e3, 28e3, 12e3, 16e3, 20e3]
    assert cmp.median_interval(values) == cmp.median_interval(values)  # fixed bootstrap seed


def test_median_interval_of_a_known_case():
    """11 seeds at 1k … 11k: a resample's median is at most the j-th value with probability
    P(Binomial(11, j/11) ≥ 6); the 2.5 % and 97.5 % points fall inside the masses of 3k and 9k."""
    values = [1_000.0 * j for j in range(1, 12)]
    cdf = stats.binom.sf(5, 11, np.arange(1, 12) / 11)  # P(resampled median ≤ the j-th value), j = 1 … 11
    low, high = int(np.searchsorted(cdf, 0.025)), int(np.searchsorted(cdf, 0.975))
    assert (values[low], values[high]) == (3_000, 9_000)
    assert (
        cdf[low - 1] < 0.025 - 0.01 < 0.025 + 0.01 < cdf[low]
        and cdf[high - 1] < 0.975 - 0.01 < 0.975 + 0.01 < cdf[high]
    )  # far from MC noise
    assert cmp.median_interval(values) == (6_000, 3_000, 9_000)
    # a skewed case, where a mean (or a BCa) interval would differ: the median's interval stays on the seeds' values
    skewed = values[:-1] + [100_000.0]
    assert cmp.median_interval(skewed) == (6_000, 3_000, 9_000)


def test_iqm_and_its_stratified_bootstrap_interval_of_a_known_case(monkeypatch):
    """Five seeds at 90, 90, 99, 99, 99 %: the IQM drops one seed at each end (96 %: not the median
    99 % nor the mean 95.4 %). A resample's IQM is 90 % when four or five draws are 90 % (8.7 %) and
    99 % when four or five are 99 % (33.7 %): the 95 % interval is exactly [90 %, 99 %]."""
    monkeypatch.setattr(cmp, "RLIABLE_RESAMPLES", DEFAULT_RLIABLE_RESAMPLES)
    rates = [0.90, 0.90, 0.99, 0.99, 0.99]
    iqm = stats.trim_mean(rates, 0.25)
    assert iqm == pytest.approx(0.96) and np.median(rates) == 0.99 and np.mean(rates) == pytest.approx(0.954)
    assert _exact_quantiles(rates, lambda x: stats.trim_mean(x, 0.25)) == [0.9, 0.99]
    assert cmp.iqm_interval(rates) == pytest.approx((0.96, 0.90, 0.99))
    assert cmp.iqm_interval([0.7]) == (0.7, 0.7, 0.7) and all(math.isnan(v) for v in cmp.iqm_interval([]))

    # the same through the comparison: five Dreamer seeds whose last evaluation (100 filters) is their final
    runs = pd.DataFrame(
        [
            {
                "run_id": f"r{i}",
                "algorithm": "dreamer",
                "variant": "learned",
                "seed": str(i),
                "status": "FINISHED",
                "start_time": i,
                "eval_n": 100,
            }
            for i in range(5)
        ]
    )
    curves = pd.DataFrame(
        [
            {"run_id": f"r{i}", "step": 1000, "success_rate": r, "ci_low": np.nan, "ci_high": np.nan, "n": np.nan}
            for i, r in enumerate(rates)
        ]
    )
    row = cmp.compare(cmp.CompareData("toy", runs, curves, cmp.empty_frames()[2]), (0.9,)).summary.iloc[0]
    assert (row["final_iqm"], row["final_iqm_ci_low"], row["final_iqm_ci_high"]) == pytest.approx((0.96, 0.90, 0.99))
    assert row["final_success"] == pytest.approx(0.954)  # the mean of the seeds' rates
    monkeypatch.setattr(cmp, "RLIABLE_RESAMPLES", FAST_RESAMPLES)
    assert cmp.iqm_interval(rates) == pytest.approx(
        (0.96, 0.90, 0.99)
    )  # the same with fewer resamples: the masses are wide


def test_performance_profile_equals_rliable_on_the_whole_grid():
    """The profile evaluated at the seeds' values only, then spread over the τ grid, is what rliable
    gives when it evaluates every τ (same resamples)."""
    library, _, _ = cmp._rliable()
    values = np.array([98.5, 97.0, 99.0, 12.3, 99.0])
    taus = np.linspace(0, 100, 201)
    fraction, low, high = cmp.performance_profile(values, taus)
    np.random.seed(cmp.BOOTSTRAP_SEED)  # rliable's stratified bootstrap draws from the global generator
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch: random_state is deprecated
        point, interval = library.get_interval_estimates(
            {"x": values[:, None]},
            lambda s: library.score_distributions(s, taus),
            reps=cmp.RLIABLE_RESAMPLES,
            random_state=np.random.RandomState(0),
        )
    np.testing.assert_array_equal(fraction, point["x"])
    np.testing.assert_array_equal(low, interval["x"][0])
    np.testing.assert_array_equal(high, interval["x"][1])
    assert fraction[taus == 98.5].item() == pytest.approx(0.4)  # 99.0 twice of five (> τ, not ≥)
    assert low[taus == 98.5].item() < 0.4 < high[taus == 98.5].item()


def test_rliable_import_restores_pandas_and_the_global_generator():
    from pandas.util import _decorators

    cmp._rliable()
    assert _decorators.deprecate_kwarg.__module__ == "pandas.util._decorators"  # the import-time adapter is gone
    # many distinct resampled IQMs, so a bootstrap that drew other resamples would show
    values = [0.11, 0.23, 0.37, 0.41, 0.58, 0.66, 0.79, 0.93]
    np.random.seed(123)
    expected = np.random.random_sample(3)
    np.random.seed(123)
    first = cmp.iqm_interval(values)
    assert np.array_equal(np.random.random_sample(3), expected)  # the bootstrap left the global generator as it was
    np.random.seed(7)
    assert cmp.iqm_interval(values) == first  # and does not depend on it


def test_steps_to_target_uses_step_order_and_the_first_hit():
    assert cmp.steps_to_target([30, 10, 20], [0.95, 0.5, 0.91], 0.9) == 20
    assert math.isnan(cmp.steps_to_target([10, 20], [0.5, 0.89999], 0.9))
    assert cmp.steps_to_target([10, 20], [0.5, 1.0], 1.0) == 20


def test_t_band():
    assert cmp.t_band([0.5, 0.5]) == (0.5, 0.5, 0.5)
    half = stats.t.ppf(0.975, 1) * 0.01  # sd 0.01·√2, sem 0.01
    assert cmp.t_band([0.50, 0.52]) == pytest.approx((0.51, 0.51 - half, 0.51 + half))
    assert cmp.t_band([0.2, 0.4])[1:] == (0.0, 1.0)  # clipped to a success rate


def test_parse_targets_and_labels():
    assert cmp.parse_targets("0.9, 0.99,0.9") == (0.9, 0.99)
    assert cmp.parse_targets("1") == (1.0,)
    assert [cmp.target_label(t) for t in (0.9, 0.99, 0.995, 1.0)] == ["90", "99", "99.5", "100"]
    assert [cmp.format_steps(s) for s in (16_000, 12_500, 1_000_000, 700, float("nan"))] == [
        "16k",
        "12.5k",
        "1M",
        "700",
        "–",
    ]


def test_selection_prefers_evaluated_then_finished_then_newest_runs():
    def run(run_id, seed, status, start):
        return {
            "run_id": run_id,
            "algorithm": "sac",
            "variant": "sb3-default",
            "seed": seed,
            "status": status,
            "start_time": start,
            "eval_n": 500,
        }

    runs = pd.DataFrame(
        [
            run("old-killed", "0", "KILLED", 1),
            run("new-running", "0", "RUNNING", 2),  # the newer has not evaluated
            run("a-finished", "1", "FINISHED", 3),
            run("b-failed", "1", "FAILED", 4),
            run("x", "2", "FINISHED", 5),
            run("y", "2", "FINISHED", 6),
        ]
    )
    selected, notes = cmp.select_training_runs(runs, evaluated={"old-killed", "a-finished", "b-failed", "x", "y"})
    assert selected["run_id"].tolist() == ["old-killed", "a-finished", "y"]
    assert any("new-running" in n and "old-killed of the same seed is used" in n for n in notes)
    assert any("old-killed is KILLED" in n for n in notes)


def test_reference_is_sac_and_missing_sac_leaves_ratios_empty():
    runs = pd.DataFrame(
        [
            {
                "run_id": f"r{i}",
                "algorithm": "dreamer",
                "variant": "learned",
                "seed": str(i),
                "status": "FINISHED",
                "start_time": i,
                "eval_n": 100,
            }
            for i in range(2)
        ]
    )
    curves = pd.DataFrame(
        [
            {"run_id": f"r{i}", "step": s, "success_rate": r, "ci_low": np.nan, "ci_high": np.nan, "n": np.nan}
            for i in range(2)
            for s, r in ((1000, 0.5), (2000, 0.95))
        ]
    )
    _, _, evaluations = cmp.empty_frames()
    result = cmp.compare(cmp.CompareData("toy", runs, curves, evaluations), (0.9,))
    row = result.summary.iloc[0]
    assert result.reference is None and math.isnan(row["ratio_vs_sac_90"]) and row["steps_to_90_median"] == 2000
    assert row["final_source"] == "training" and (row["final_success"], row["final_n"]) == (0.95, 100)  # eval_n param
    assert any("no SAC" in note for note in result.notes)
    assert cmp.reference_group([("sac", "tuned"), ("dreamer", "learned")]) == ("sac", "tuned")
    assert cmp.reference_group([("sac", "a"), ("sac", "b")]) is None
    with pytest.raises(cmp.CompareError, match="no training runs"):
        cmp.compare(cmp.CompareData("toy", *cmp.empty_frames()))
