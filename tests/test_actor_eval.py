"""A Dreamer run that plans (``plan_candidates`` > 1) also reports the actor's mode alone at its
milestones and at the end (``eval_actor/*``), without changing its own evaluation or its training.

Tiny runs (the ``tiny`` preset, 50 env steps, evaluations every 10 on 2 filters, milestones every 20
on 4) in one temporary MLflow store, a few seconds each.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.cli import app

runner = CliRunner()
#: Evaluations at 10, 20, …, 50; milestones at 20 and 40 (on 4 filters), and the end (50, an evaluation's 2).
ARGS = ["train-dreamer", "-f", "6p2z", "--preset", "tiny", "--steps", "50", "--eval-every", "10"]
ARGS += ["--eval-n", "2", "--milestone-every", "20", "--milestone-n", "4", "--no-progress", "--threads", "1"]
MILESTONES = [20, 40, 50]
ACTOR_KEYS = ["success_rate", "success_ci_low", "success_ci_high", "mean_return", "mean_steps", "n"]


@pytest.fixture(scope="module")
def uri(tmp_path_factory):
    """One store for the module's runs (a new SQLite store costs seconds of migrations)."""
    folder = tmp_path_factory.mktemp("actor_eval")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)
        patch.delenv("MLFLOW_TRACKING_URI", raising=False)
        yield f"sqlite:///{folder / 'mlflow.db'}"


def _train(uri: str, plan: int, suffix: str):
    """One tiny run (its variant suffix names it apart) and its tracked run."""
    from cftool import tracking

    sets = ["--set", f"plan_candidates={plan}", "--set", f"variant_suffix={suffix}"]
    out = runner.invoke(app, [*ARGS, *sets, "--tracking-uri", uri])
    assert out.exit_code == 0, out.output
    (run,) = [r for r in tracking.list_runs("6p2z", uri) if f"-{suffix}-" in r.info.run_name]
    return tracking.find_run(run.info.run_id, tracking_uri=uri), out.output


def _histories(run, prefix: str) -> dict[str, list[tuple[int, float]]]:
    return {key: run.metric_history(key) for key in run.get().data.metrics if key.startswith(prefix)}


def test_a_planning_run_reports_the_actor_alone_at_its_milestones_and_nothing_else_changes(uri, monkeypatch):
    from cftool.training import dreamer

    real = dreamer.DreamerTrainer._evaluate_actor_alone
    generator_states = []

    def checked(self, step, n):  # the planner's draws are not advanced by the actor-alone evaluation
        before = self.agent._plan_generator.get_state().clone()
        real(self, step, n)
        generator_states.append(bool((self.agent._plan_generator.get_state() == before).all()))

    monkeypatch.setattr(dreamer.DreamerTrainer, "_evaluate_actor_alone", checked)
    planned, output = _train(uri, 4, "plans")
    actor = _histories(planned, "eval_actor/")
    assert sorted(actor) == sorted(f"eval_actor/{k}" for k in ACTOR_KEYS)
    assert all([step for step, _ in history] == MILESTONES for history in actor.values()), actor
    evaluated = dict(planned.metric_history("eval/n"))  # the same filters as the evaluation beside it
    assert [v for _, v in actor["eval_actor/n"]] == [evaluated[step] for step in MILESTONES] == [4.0, 4.0, 2.0]
    assert generator_states == [True] * len(MILESTONES)
    lines = [line for line in output.splitlines() if "actor alone" in line]
    assert [line.split()[1] for line in lines] == [str(step) for step in MILESTONES], output

    monkeypatch.setattr(dreamer.DreamerTrainer, "_evaluate_actor_alone", lambda self, step, n: None)
    without, _ = _train(uri, 4, "ablated")  # the same run without the feature
    assert _histories(without, "eval_actor/") == {}
    for prefix in ("eval/", "train/"):  # its evaluation and its training, number for number (NaN: no success)
        history = _histories(planned, prefix)
        assert len(history) > 4 and len(history["eval/n" if prefix == "eval/" else "train/updates"]) == 5
        np.testing.assert_equal(history, _histories(without, prefix))


def test_a_run_that_does_not_plan_logs_no_actor_alone_evaluation(uri):
    run, output = _train(uri, 1, "single")
    assert _histories(run, "eval_actor/") == {} and "actor alone" not in output
    assert [step for step, _ in run.metric_history("eval/n")] == list(range(10, 51, 10))
