"""``cftool compare`` on a synthetic MLflow store whose curves and evaluations are known.

The store holds: SAC (3 seeds) reaching 90 % at 40k/50k/60k and 99 % at 60k/70k/80k; Dreamer with
the learned decoder (3 seeds, plus an older failed rerun of seed 0) reaching 90 % at 10k/10k/20k and
99 % at 20k/30k/never; Dreamer with σ = 1 (one seed, from an older store without ``run_kind``);
10 000-filter evaluation runs with known successes; two random-policy baseline evaluations; a
parent run and a comparison run that must be ignored; an evaluation of a training run that is not
in the store, and one of a checkpoint file without a training run.
"""

from __future__ import annotations

import math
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

runner = CliRunner()


def _training_run(algorithm: str, variant: str, seed: str, steps, rates, n: int | None, status: str = "FINISHED", kind: bool = True,
                  spec_sha: str = SPEC_SHA):  # fmt: skip
    tags = tracking.standard_tags(algorithm, FILTER, int(seed), variant=variant, extra={tracking.SPEC_HASH_TAG: spec_sha})
    if not kind:
        del tags[tracking.RUN_KIND_TAG]  # an older store: no run_kind tag
    run = tracking.start_run(FILTER, tracking.run_name(algorithm, int(seed), variant), tags=tags)
    run.log_params({"eval_n": 500 if n is None else n})
    for step, rate in zip(steps, rates):
        metrics = {"eval/success_rate": rate, "eval/mean_return": 10 * rate}
        if n is not None:
            k = round(rate * n)
            low, high = wilson_interval(k, n)
            metrics.update({"eval/n": n, "eval/success_ci_low": low, "eval/success_ci_high": high})
        run.log_metrics(metrics, step)
    run.finish(status)
    return run


def _evaluation_run(training, algorithm: str, variant: str, seed: str, step: int, successes: int, n: int = 10_000,
                    spec_sha: str | None = SPEC_SHA):  # fmt: skip
    tags = tracking.standard_tags(algorithm, FILTER, int(seed), variant=variant, extra={tracking.RUN_KIND_TAG: tracking.RUN_KIND_EVALUATION})
    if spec_sha is not None:
        tags[tracking.SPEC_HASH_TAG] = spec_sha
    if training is not None:
        tags[tracking.TRAINING_RUN_TAG] = training if isinstance(training, str) else training.run_id
    run = tracking.start_run(FILTER, f"eval-{algorithm}-seed{seed}", tags=tags)
    low, high = wilson_interval(successes, n)
    run.log_metrics({"eval/success_rate": successes / n, "eval/success_ci_low": low, "eval/success_ci_high": high, "eval/n": n}, step)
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
        runs["dreamer-failed"] = _training_run("dreamer", "learned", "0", DREAMER_STEPS, [0.1] * 8 + [0.95, 0.999], DREAMER_EVAL_N, status="FAILED")
        for seed, curve in SAC_CURVES.items():
            runs[f"sac{seed}"] = _training_run("sac", "sb3-default", seed, SAC_STEPS, curve, None)
        for seed, curve in DREAMER_CURVES.items():
            runs[f"dreamer{seed}"] = _training_run("dreamer", "learned", seed, DREAMER_STEPS, curve, DREAMER_EVAL_N)
        runs["original"] = _training_run("dreamer", "fixed1", "0", DREAMER_STEPS, ORIGINAL_CURVE, DREAMER_EVAL_N, kind=False)
        # a parent run with a curve of its own, and an earlier comparison run: both must be ignored
        parent = tracking.start_run(FILTER, "sac-seeds0-2", tags={"algorithm": "sac", "variant": "sb3-default", "filter": FILTER,
                                                                   "seed": "0-2", tracking.RUN_KIND_TAG: tracking.RUN_KIND_PARENT})  # fmt: skip
        parent.log_metrics({"eval/success_rate": 1.0}, 1_000)
        parent.finish()
        tracking.start_run(FILTER, "compare", tags={tracking.RUN_KIND_TAG: tracking.RUN_KIND_COMPARISON}).finish()
        for seed, k in SAC_FINAL.items():
            _evaluation_run(runs[f"sac{seed}"], "sac", "sb3-default", seed, 100_000, k)
        # a newer evaluation of an earlier checkpoint of SAC seed 0: the final one is the 100k one
        _evaluation_run(runs["sac0"], "sac", "sb3-default", "0", 50_000, 9_000)
        for seed, k in DREAMER_FINAL.items():
            _evaluation_run(runs[f"dreamer{seed}"], "dreamer", "learned", seed, 50_000, k)
        _evaluation_run(runs["original"], "dreamer", "fixed1", "0", 50_000, 6_981)
        _evaluation_run("0" * 32, "sac", "sb3-default", "5", 100_000, 10_000)  # its training run is not in the store
        for seed, k in RANDOM_FINAL.items():
            _evaluation_run(None, "random", "default", seed, 0, k)
        _evaluation_run(None, "sac", "sb3-default", "7", 100_000, 9_999)  # `evaluate --checkpoint FILE`: no training run
        # runs of an earlier version of the spec: a PPO that would be its own group, its evaluation (no
        # hash tag: it follows its training run) and a random baseline; all left out unless asked for
        runs["old-spec"] = _training_run("ppo", "default", "0", SAC_STEPS, SAC_CURVES["0"], None, spec_sha=OLD_SPEC_SHA)
        _evaluation_run(runs["old-spec"], "ppo", "default", "0", 100_000, 5_000, spec_sha=None)
        _evaluation_run(None, "random", "default", "3", 0, 500, spec_sha=OLD_SPEC_SHA)
    return root, uri, runs


@pytest.fixture
def in_store(store, monkeypatch):
    root, uri, runs = store
    monkeypatch.chdir(root)  # artifacts go to ./mlruns of the store's folder
    monkeypatch.delenv(tracking.TRACKING_URI_ENV, raising=False)
    return root, uri, runs


@pytest.fixture
def comparison(in_store) -> cmp.Comparison:
    _, uri, _ = in_store
    return cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA), (0.9, 0.99))


def _row(comparison: cmp.Comparison, group: str) -> dict:
    rows = comparison.summary[comparison.summary["group"] == group]
    assert len(rows) == 1, comparison.summary["group"].tolist()
    return rows.iloc[0].to_dict()


# --- the comparison from the store ---------------------------------------------------------------


def test_groups_ignore_parent_comparison_and_failed_rerun(comparison):
    groups = ["sac/sb3-default", "dreamer/fixed1", "dreamer/learned", "random", "sac/sb3-default (checkpoints)"]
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
    for label, lo, med, hi in (("90", 40_000, 50_000, 60_000), ("99", 60_000, 70_000, 80_000)):
        low, high = sac[f"steps_to_{label}_ci_low"], sac[f"steps_to_{label}_ci_high"]
        assert lo <= low <= med <= high <= hi
        assert low < high  # three different seeds: not a degenerate interval
        assert sac[f"ratio_vs_sac_{label}"] == 1.0

    learned = _row(comparison, "dreamer/learned")
    assert learned["steps_to_90_per_seed"] == "10000;10000;20000"  # seed 1 is exactly 0.90 at 10k: reached
    assert learned["steps_to_90_median"] == 10_000
    assert 10_000 <= learned["steps_to_90_ci_low"] <= 10_000 <= learned["steps_to_90_ci_high"] <= 20_000
    assert learned["ratio_vs_sac_90"] == pytest.approx(5.0)  # 50k / 10k: "5× fewer steps"
    # one seed never reaches 99 %: counted, and no median or ratio
    assert learned["steps_to_99_per_seed"] == "20000;30000;-"
    assert learned["steps_to_99_reached"] == 2
    assert math.isnan(learned["steps_to_99_median"]) and math.isnan(learned["ratio_vs_sac_99"])

    original = _row(comparison, "dreamer/fixed1")  # one seed that never reaches 90 %
    assert original["steps_to_90_reached"] == 0 and math.isnan(original["steps_to_90_median"])


def test_bootstrap_interval_is_reproducible(in_store):
    _, uri, _ = in_store
    first = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA)).summary
    second = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA)).summary
    pd.testing.assert_frame_equal(first, second)


def test_final_success_pools_the_latest_evaluation_of_each_seed(comparison):
    sac = _row(comparison, "sac/sb3-default")
    k = sum(SAC_FINAL.values())  # the 50k evaluation of seed 0 (9 000) is not the final one
    assert (sac["final_successes"], sac["final_n"]) == (k, 30_000)
    assert sac["final_success"] == pytest.approx(0.999)
    ci = stats.binomtest(k, 30_000).proportion_ci(method="wilson")
    assert (sac["final_ci_low"], sac["final_ci_high"]) == pytest.approx((ci.low, ci.high))
    assert sac["final_seed_mean"] == pytest.approx(np.mean([v / 10_000 for v in SAC_FINAL.values()]))
    assert sac["final_source"] == "evaluate" and sac["final_step_min"] == sac["final_step_max"] == 100_000

    learned = _row(comparison, "dreamer/learned")  # seed 2: its last training evaluation, 0.984 of 250
    assert (learned["final_successes"], learned["final_n"]) == (9950 + 9900 + 246, 20_250)
    assert learned["final_source"] == "mixed"
    low, high = wilson_interval(20_096, 20_250)
    assert (learned["final_ci_low"], learned["final_ci_high"]) == pytest.approx((low, high))

    original = _row(comparison, "dreamer/fixed1")
    assert original["final_success"] == pytest.approx(0.6981) and original["final_n"] == 10_000


def test_baseline_evaluations_are_rows_without_steps(comparison):
    random = _row(comparison, "random")
    assert random["kind"] == "baseline" and random["seeds"] == 2
    assert (random["final_successes"], random["final_n"]) == (20, 20_000)
    assert math.isnan(random["steps_to_90_median"]) and math.isnan(random["final_step_min"])
    checkpoint = _row(comparison, "sac/sb3-default (checkpoints)")  # not pooled into the SAC training group
    assert checkpoint["kind"] == "baseline" and (checkpoint["final_successes"], checkpoint["final_n"]) == (9_999, 10_000)
    assert (comparison.curves["group"] != "random").all()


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
    assert "| dreamer/learned | 3 |" in markdown and "2/3 seeds reached" in markdown and "5.00×" in markdown
    curves = pd.read_csv(paths[2])
    assert set(curves["group"]) == {"sac/sb3-default", "dreamer/learned", "dreamer/fixed1"}
    assert paths[3].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    run = cmp.log_comparison(comparison, paths, uri)
    info = run.get()
    assert info.data.tags[tracking.RUN_KIND_TAG] == tracking.RUN_KIND_COMPARISON and info.info.status == "FINISHED"
    assert info.info.experiment_id == tracking.get_or_create_experiment(FILTER, uri)
    assert sorted(a.path for a in run.client.list_artifacts(run.run_id)) == sorted(cmp.OUTPUT_FILES)
    assert run.fetch("summary.md").read_text() == markdown


# --- the command ---------------------------------------------------------------------------------


def _comparison_runs(uri: str) -> list[str]:
    return [r.info.run_id for r in tracking.list_runs(FILTER, uri) if tracking.run_kind(r.data.tags) == tracking.RUN_KIND_COMPARISON]


def test_cli_prints_the_table_writes_and_logs(in_store, tmp_path):
    _, uri, _ = in_store
    before = set(_comparison_runs(uri))
    out = tmp_path / "cmp"
    result = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(out), "--log-x"])
    assert result.exit_code == 0, result.output
    for text in ("sac/sb3-default", "dreamer/learned", "random", "5.00×", "2/3 seeds reached", "99.90 [", "30,000", "50k [40k, 60k]"):
        assert text in result.stdout, text
    assert all((out / name).is_file() for name in cmp.OUTPUT_FILES)
    new = set(_comparison_runs(uri)) - before
    assert len(new) == 1 and new.pop() in result.stdout
    assert "Note:" in result.stderr and "Traceback" not in result.output


def test_runs_of_other_spec_versions_are_left_out_unless_asked_for(in_store, tmp_path):
    _, uri, _ = in_store
    kept = cmp.compare(cmp.load_store(FILTER, uri, spec_sha256=SPEC_SHA))
    assert not any(g.startswith("ppo") for g in kept.summary["group"])
    random_row = _row(kept, "random")
    assert random_row["final_n"] == 20_000  # seeds 0 and 1; seed 3 was evaluated on the old spec
    assert any("left out 1 training and 2 evaluation run(s) of other versions" in note for note in kept.notes)
    pooled = cmp.compare(cmp.load_store(FILTER, uri))
    assert _row(pooled, "ppo")["final_n"] == 10_000
    assert _row(pooled, "random")["final_n"] == 30_000
    # the CLI selects the packaged spec's runs by default and all of them with --all-specs
    default = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "a"), "--no-log"])
    assert default.exit_code == 0 and "ppo" not in default.stdout and "other versions" in default.stderr, default.output
    # a comment edit is the same spec; a run logged with the hash of the file's text still matches
    text = (SPEC_DIR / f"{FILTER}.yaml").read_text()
    assert tracking.spec_hash("# a new comment\n" + text) == SPEC_SHA
    assert tracking.spec_hash(text.replace("horizon: 100", "horizon: 50")) != SPEC_SHA
    import hashlib

    assert hashlib.sha256(text.encode()).hexdigest() in tracking.spec_hashes(text)
    everything = runner.invoke(app, ["compare", "--filter", FILTER, "--tracking-uri", uri, "--out", str(tmp_path / "b"), "--no-log", "--all-specs"])
    assert everything.exit_code == 0 and "ppo" in everything.stdout, everything.output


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
    for args in (["--filter", "8p4z", "--tracking-uri", uri], ["--filter", FILTER, "--tracking-uri", f"sqlite:///{tmp_path}/empty.db"]):
        result = runner.invoke(app, ["compare", *args, "--out", str(tmp_path / "x")])
        assert result.exit_code == 1, result.output
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "no training runs of filter" in lines[0], result.stderr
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
    median, low, high = cmp.median_interval(values)
    assert median == 16_000 and min(values) <= low <= median <= high <= max(values)
    assert cmp.median_interval(values) == (median, low, high)  # fixed bootstrap seed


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
    assert [cmp.format_steps(s) for s in (16_000, 12_500, 1_000_000, 700, float("nan"))] == ["16k", "12.5k", "1M", "700", "–"]


def test_selection_prefers_evaluated_then_finished_then_newest_runs():
    def run(run_id, seed, status, start):
        return {"run_id": run_id, "algorithm": "sac", "variant": "sb3-default", "seed": seed, "status": status, "start_time": start, "eval_n": 500}

    runs = pd.DataFrame([run("old-killed", "0", "KILLED", 1), run("new-running", "0", "RUNNING", 2),  # the newer has not evaluated
                         run("a-finished", "1", "FINISHED", 3), run("b-failed", "1", "FAILED", 4),
                         run("x", "2", "FINISHED", 5), run("y", "2", "FINISHED", 6)])  # fmt: skip
    selected, notes = cmp.select_training_runs(runs, evaluated={"old-killed", "a-finished", "b-failed", "x", "y"})
    assert selected["run_id"].tolist() == ["old-killed", "a-finished", "y"]
    assert any("new-running" in n and "old-killed of the same seed is used" in n for n in notes)
    assert any("old-killed is KILLED" in n for n in notes)


def test_reference_is_sac_and_missing_sac_leaves_ratios_empty():
    runs = pd.DataFrame(
        [{"run_id": f"r{i}", "algorithm": "dreamer", "variant": "learned", "seed": str(i), "status": "FINISHED", "start_time": i, "eval_n": 100}
         for i in range(2)]  # fmt: skip
    )
    curves = pd.DataFrame([{"run_id": f"r{i}", "step": s, "success_rate": r, "ci_low": np.nan, "ci_high": np.nan, "n": np.nan}
                           for i in range(2) for s, r in ((1000, 0.5), (2000, 0.95))])  # fmt: skip
    _, _, evaluations = cmp.empty_frames()
    result = cmp.compare(cmp.CompareData("toy", runs, curves, evaluations), (0.9,))
    row = result.summary.iloc[0]
    assert result.reference is None and math.isnan(row["ratio_vs_sac_90"]) and row["steps_to_90_median"] == 2000
    assert row["final_source"] == "training" and (row["final_successes"], row["final_n"]) == (190, 200)  # eval_n param
    assert any("no SAC" in note for note in result.notes)
    assert cmp.reference_group([("sac", "tuned"), ("dreamer", "learned")]) == ("sac", "tuned")
    assert cmp.reference_group([("sac", "a"), ("sac", "b")]) is None
    with pytest.raises(cmp.CompareError, match="no training runs"):
        cmp.compare(cmp.CompareData("toy", *cmp.empty_frames()))
