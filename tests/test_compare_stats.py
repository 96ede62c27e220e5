"""The statistics of ``cftool compare`` over seeds and shared filters (:mod:`cftool.compare_stats`),
the disjoint filter sets (:mod:`cftool.evaluation`), the per-filter successes training stores, and
``cftool compare --paired`` (:mod:`cftool.compare_paired`).

Bootstrap intervals are checked against the exact distribution of the statistic over every resample
(each multiset of draws with its multinomial probability), for cases whose quantiles sit well inside
one value's probability mass, so the fixed-seed Monte Carlo bootstrap cannot land elsewhere.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from cftool import compare_stats as cs
from cftool import evaluation
from cftool.cli import app
from cftool.evaluation import wilson_interval

runner = CliRunner()


def _distribution(values, statistic) -> dict[float, float]:
    """The exact bootstrap distribution {statistic: probability} of ``statistic`` over resamples of ``values``."""
    distinct, counts, n = sorted(set(values)), Counter(values), len(values)
    mass: Counter = Counter()
    for draw in itertools.combinations_with_replacement(range(len(distinct)), n):
        k = Counter(draw)
        probability = math.factorial(n)
        for i, c in k.items():
            probability *= (counts[distinct[i]] / n) ** c / math.factorial(c)
        mass[round(float(statistic(np.array([distinct[i] for i in draw]))), 9)] += probability
    return dict(mass)


def _quantiles(mass: dict[float, float], levels=(0.025, 0.975), margin=0.01) -> list[float]:
    """The ``levels`` quantiles of a distribution, each checked to lie ``margin`` inside one value's mass."""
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


# --- the final success over seeds ----------------------------------------------------------------


def test_three_seeds_on_shared_filters_give_a_wider_interval_than_the_pooled_wilson():
    """Issue 36: three seeds evaluated on the same 1000 filters tune 970, 990 and 1000 of them. Summed,
    2960 of 3000 "independent" filters give a narrow Wilson interval; the seeds are three draws of a
    training, and the mean of their rates has the bootstrap interval over them: [97 %, 100 %]
    (each end is a resample of one seed three times, 1/27 = 3.7 % of the resamples)."""
    successes, n = [970, 990, 1000], [1000] * 3
    rates = [k / m for k, m in zip(successes, n)]
    assert _quantiles(_distribution(rates, np.mean)) == [0.97, 1.0]
    mean, low, high = cs.seed_mean_interval(successes, n)
    assert mean == pytest.approx(2960 / 3000)
    assert (low, high) == pytest.approx((0.97, 1.0))
    pooled = wilson_interval(2960, 3000)
    assert low < pooled[0] - 0.01 and high > pooled[1] + 0.005  # far wider than the pooled interval
    assert cs.bootstrap_mean(rates) == pytest.approx((mean, 0.97, 1.0))
    assert cs.seed_mean_interval(successes, n) == cs.seed_mean_interval(successes, n)  # fixed seed


def test_seeds_that_agree_keep_the_filters_uncertainty():
    """Three seeds at 1000 of 1000: every resample of seeds is 100 %, but 1000 filters do not show a
    rate of exactly 100 %: the interval is the seeds' (equal) Wilson interval, not [100, 100] and not
    the pooled Wilson of 3000 of 3000."""
    mean, low, high = cs.seed_mean_interval([1000] * 3, [1000] * 3)
    assert mean == 1.0 and (low, high) == pytest.approx(wilson_interval(1000, 1000))
    assert low < wilson_interval(3000, 3000)[0]
    assert cs.seed_mean_interval([198], [200]) == pytest.approx((0.99, *wilson_interval(198, 200)))  # one seed
    assert all(math.isnan(v) for v in cs.seed_mean_interval([], []))


# --- the ratio of median steps -------------------------------------------------------------------


def test_ratio_interval_of_medians_over_seeds_exact_and_bounds():
    """SAC at 40k/50k/60k, a group at 10k/10k/20k: ratio 5. The resampled SAC median is 40k, 50k, 60k
    with 7, 13, 7 in 27, the group's 10k or 20k with 20 and 7 in 27; the ratio's 2.5 % point is
    40k/20k (6.7 % of the mass) and its 97.5 % point 60k/10k (19.2 %)."""
    ref, grp = [40e3, 50e3, 60e3], [10e3, 10e3, 20e3]
    a, b = _distribution(ref, np.median), _distribution(grp, np.median)
    ratio = Counter()
    for (x, p), (y, q) in itertools.product(a.items(), b.items()):
        ratio[round(x / y, 9)] += p * q
    assert _quantiles(dict(ratio)) == [2.0, 6.0]
    estimate = cs.ratio_interval(ref, ref, grp, grp)
    assert estimate == cs.RatioEstimate(pytest.approx(5.0), "exact", pytest.approx(2.0), pytest.approx(6.0))
    assert cs.format_ratio_interval(estimate) == "5.00× [2.00, 6.00]"

    # SAC's one seed never reached the target by 300k: a lower bound, its interval open above
    lower = cs.ratio_interval([math.nan], [300e3], [60e3, 70e3, 90e3], [100e3] * 3)
    assert (lower.kind, lower.ratio, lower.low, lower.high) == ("lower", pytest.approx(300 / 70), 300 / 90, math.inf)
    assert cs.format_ratio_interval(lower) == "≥ 4.28× [3.33, ∞)"  # rounded down, never overstated
    # the group's seed 2 never reached it by 50k: an upper bound
    upper = cs.ratio_interval([60e3, 70e3, 80e3], [100e3] * 3, [20e3, 30e3, math.nan], [50e3] * 3)
    assert (upper.kind, upper.ratio, upper.low, upper.high) == ("upper", pytest.approx(70 / 30), 0.0, 4.0)
    assert cs.format_ratio_interval(upper) == "≤ 2.34× [0, 4.00]"
    both = cs.ratio_interval([math.nan], [300e3], [math.nan], [100e3])
    assert both.kind == "" and math.isnan(both.ratio) and cs.format_ratio_interval(both) == "–"
    assert cs.ratio_interval([10e3], [10e3], [5e3], [5e3]) == cs.RatioEstimate(2.0, "exact", 2.0, 2.0)  # one seed


# --- McNemar's exact test ------------------------------------------------------------------------


def test_mcnemar_exact_p_value_of_a_hand_computed_case():
    """100 shared filters: both tune 85, only A 8, only B 1, neither 6. Under the null each of the 9
    discordant filters goes either way with probability 1/2; the two-sided p-value is
    P(X ≤ 1) + P(X ≥ 8) for X ~ Binomial(9, 1/2) = (1 + 9 + 9 + 1) / 512 = 0.0390625."""
    a = np.array([True] * 85 + [True] * 8 + [False] * 1 + [False] * 6)
    b = np.array([True] * 85 + [False] * 8 + [True] * 1 + [False] * 6)
    order = np.random.default_rng(3).permutation(100)  # the order of the filters does not matter
    result = cs.mcnemar_exact(a[order], b[order])
    assert (result.n, result.both, result.only_a, result.only_b, result.neither) == (100, 85, 8, 1, 6)
    assert (result.a_successes, result.b_successes) == (93, 86)
    assert result.p_value == pytest.approx(20 / 512, rel=1e-12)
    # the Wilson intervals of 93 % and 86 % of 100 overlap; the paired test separates them
    assert wilson_interval(86, 100)[1] > wilson_interval(93, 100)[0]
    assert cs.mcnemar_exact(b, a).p_value == pytest.approx(20 / 512)  # symmetric
    assert cs.mcnemar_exact(a, a).p_value == 1.0  # no discordant filter
    with pytest.raises(ValueError, match="one length"):
        cs.mcnemar_exact(a, b[:50])


# --- filter sets ---------------------------------------------------------------------------------


def test_training_validation_and_test_filters_are_pairwise_disjoint():
    """Issue 39: training seed t owns the seeds [t·10⁷, (t+1)·10⁷), all below 2³¹; validation filters
    (eval seed 1) are [2³¹ + 10⁷, 2³¹ + 2·10⁷), test filters (eval seed 0) [2³¹, 2³¹ + 10⁷): the seed
    ranges are disjoint for every training seed and the largest evaluations. The filters themselves
    (first draws of their generators) differ too, on a sample of each set."""
    per_run = 10_000_000
    training = [evaluation.training_seeds(t, per_run) for t in (0, 1, 213)]
    validation, test = evaluation.evaluation_seeds(1, per_run), evaluation.evaluation_seeds(0, per_run)
    assert evaluation.filter_set(0) == "test" and evaluation.filter_set(1) == "validation"
    assert evaluation.filter_set_label(1) == "validation (eval seed 1)"
    ranges = [(int(s[0]), int(s[-1])) for s in (*training, validation, test)]
    for (lo1, hi1), (lo2, hi2) in itertools.combinations(ranges, 2):
        assert hi1 < lo2 or hi2 < lo1, (lo1, hi1, lo2, hi2)
    assert int(training[-1][-1]) < 2**31 <= int(test[0]) and int(test[-1]) < int(validation[0])
    assert not any(evaluation.is_evaluation_seed(int(s[-1])) for s in training)
    assert all(evaluation.is_evaluation_seed(int(s[0])) for s in (validation, test))
    with pytest.raises(ValueError):
        evaluation.training_seeds(214, 1)  # a training seed whose range would reach the evaluation seeds
    with pytest.raises(ValueError):
        evaluation.evaluation_seeds(0, per_run + 1)  # an evaluation larger than its range

    from cftool.envs.core import TuningCore
    from cftool.spec import resolve_spec

    spec = resolve_spec("6p2z")
    core = TuningCore(spec, num_envs=1)

    def offsets(seeds, resets=1):
        drawn = []
        for seed in seeds:
            core.seed(0, int(seed))
            for _ in range(resets):  # a training env draws its next filters from the same generator
                core.reset()
                drawn.append(core.offsets[0].round(12).tobytes())
        return drawn

    sample = {
        "training": offsets(evaluation.training_seeds(0, 20), resets=5),
        "validation": offsets(evaluation.evaluation_seeds(1, 100)),
        "test": offsets(evaluation.evaluation_seeds(0, 100)),
    }
    everything = [o for drawn in sample.values() for o in drawn]
    assert len(set(everything)) == len(everything) == 300


# --- per-filter successes of training, and --paired ----------------------------------------------


@pytest.mark.slow  # a tiny Dreamer training: ~15 s alone, a minute on a loaded machine
def test_training_stores_each_evaluations_per_filter_successes(tmp_path, monkeypatch):
    from cftool import tracking
    from cftool.agents.dreamer.config import tiny_config
    from cftool.training.dreamer import train_dreamer
    from cftool.spec import SPEC_DIR

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(tracking.TRACKING_URI_ENV, raising=False)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = tiny_config("6p2z", total_steps=40, eval_every=20, eval_n=3, eval_seed=1)
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=uri)
    rates = dict(run.metric_history("eval/success_rate"))
    assert sorted(rates) == [20, 40]
    for step, rate in rates.items():
        success = np.load(run.fetch(evaluation.successes_artifact(1, step)))
        assert success.dtype == bool and success.shape == (3,) and success.mean() == pytest.approx(rate)
    assert np.array_equal(np.load(run.fetch("evaluations/eval-seed-1/step-40.npy")), result.last_eval.success)


def _run_with_successes(uri, name, seed, successes: dict[int, np.ndarray], eval_seed=0, params=None):
    """A training run whose in-training evaluations at each step stored ``successes`` (as training does)."""
    from cftool import tracking

    tags = tracking.standard_tags("dreamer", "6p2z", seed, variant=name)
    run = tracking.start_run("6p2z", f"dreamer-{name}-seed{seed}", tags=tags, tracking_uri=uri)
    run.log_params({"eval_seed": eval_seed, **(params or {})})
    for step, success in successes.items():
        run.log_metrics({"eval/success_rate": float(success.mean()), "eval/n": success.size}, step)
        np.save(run.path(evaluation.successes_artifact(eval_seed, step)), success)
    run.finish()
    return run


def _evaluation_with_episodes(uri, training, step, success, eval_seed=0, plan=None):
    """An evaluation run of ``training`` with its episodes.csv (as ``cftool evaluate`` writes it)."""
    from cftool import tracking

    extra = {
        tracking.RUN_KIND_TAG: tracking.RUN_KIND_EVALUATION,
        tracking.TRAINING_RUN_TAG: training.run_id,
        "eval_seed": eval_seed,
        "checkpoint_step": step,
    }
    run = tracking.start_run(
        "6p2z", "eval", tags=tracking.standard_tags("dreamer", "6p2z", 0, "x", extra=extra), tracking_uri=uri
    )
    params = {"n": success.size, "seed": eval_seed, "step": step}
    if plan is not None:
        params["plan_candidates"] = plan
    run.log_params(params)
    run.log_metrics({"eval/success_rate": float(success.mean()), "eval/n": success.size}, step)
    seeds = evaluation.evaluation_seeds(eval_seed, success.size)
    rows = ["seed,success,steps,return"] + [f"{s},{int(ok)},10,1.0" for s, ok in zip(seeds, success)]
    run.write_text("episodes.csv", "\n".join(rows) + "\n")
    run.finish()
    return run


def test_compare_paired_runs_mcnemar_on_the_common_filters(tmp_path, monkeypatch):
    """Run A tuned filters 0–92 of 100 at 16k (in training), run B 1000 filters in an evaluation
    run, of which the first 100 hold the hand-computed case above: the pair is taken on those 100,
    with p = 20/512. A run without stored outcomes, a step neither has, and --step alone are refused."""
    from cftool import tracking

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(tracking.TRACKING_URI_ENV, raising=False)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    a = np.array([True] * 93 + [False] * 7)
    b = np.array([True] * 85 + [False] * 8 + [True] * 1 + [False] * 6)
    run_a = _run_with_successes(uri, "learned", 0, {8000: np.zeros(100, bool), 16000: a})
    run_b = _run_with_successes(uri, "fixed001", 0, {16000: np.zeros(250, bool)})
    _evaluation_with_episodes(uri, run_b, 16000, np.concatenate([b, np.ones(900, bool)]))
    _evaluation_with_episodes(uri, run_b, 16000, np.ones(2000, bool), plan=16)  # another policy: not used
    _run_with_successes(uri, "validation", 1, {16000: a}, eval_seed=1)
    base = ["compare", "--filter", "6p2z", "--tracking-uri", uri]
    result = runner.invoke(
        app, [*base, "--paired", run_a.run_id, run_b.run_id, "--step", "16000"], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "p = 0.03906" in out and "only A 8, only B 1" in out and "both tuned 85" in out, out
    assert "93.00 [" in out and "86.00 [" in out and "100 (of 1,000)" in out and "test (eval seed 0)" in out
    # without --step: the highest step both have (16k)
    again = runner.invoke(app, [*base, "--paired", run_a.run_id, run_b.run_id], env={"COLUMNS": "200"})
    assert again.exit_code == 0 and "p = 0.03906" in again.stdout, again.output

    from cftool import compare_paired

    paired = compare_paired.paired_comparison("6p2z", run_a.run_id, run_b.run_id, 16000, uri)
    assert paired.test == cs.mcnemar_exact(a, b) and paired.b.source.startswith("evaluation run")

    plain = tracking.start_run("6p2z", "old", tags=tracking.standard_tags("dreamer", "6p2z", 2), tracking_uri=uri)
    plain.finish()
    for args, message in (
        (["--paired", run_a.run_id, run_b.run_id, "--step", "4000"], "no evaluation on the same filters at step 4000"),
        (["--paired", run_a.run_id, "dreamer-validation-seed1"], "no evaluation on the same filters"),
        (["--paired", run_a.run_id, plain.run_id], "has no per-filter outcomes"),
        (["--paired", run_a.run_id, "no-such-run"], "no run with id or name 'no-such-run'"),
        (["--step", "16000"], "--step picks the evaluations of --paired"),
    ):
        bad = runner.invoke(app, [*base, *args])
        assert bad.exit_code == 2, (args, bad.output)
        lines = bad.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in bad.output, (args, bad.stderr)
    assert stats.binomtest(8, 9).pvalue == pytest.approx(20 / 512)
