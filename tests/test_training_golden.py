"""Behaviour pinned across refactors of the training layer (golden values recorded from the former code).

``tests/golden/training.json`` holds the metric histories of a seeded 300-step SAC run and a seeded
tiny Dreamer run (one torch thread), written by ``tests/golden/record_training.py`` before the
training layer was shared. SAC must reproduce them to 1e-6 and Dreamer to 1e-4 (its update may
reorder floating-point operations): numba's kernels differ in the last bits between a process that
compiled them and one that loaded them from the cache (about 1e-15 in the S-parameters,
tests/test_kernels.py), and training amplifies that. Within one process a run is bit-identical to
itself (``test_the_same_run_twice_gives_identical_histories``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

GOLDEN = json.loads((Path(__file__).parent / "golden" / "training.json").read_text())
#: The behaviour settings the golden Dreamer run was recorded with (the defaults changed since),
#: stored with the values by the recorder.
GOLDEN_DREAMER_SETTINGS = GOLDEN["dreamer_settings"]


def _same(history, expected, rel: float) -> None:
    assert [s for s, _ in history] == [s for s, _ in expected]
    for (_, got), (_, want) in zip(history, expected):
        if math.isnan(want):
            assert math.isnan(got)
        else:
            assert got == pytest.approx(want, rel=rel, abs=rel * 1e-3)


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def _sac_run(uri: str):
    from cftool import tracking
    from cftool.agents import sac
    from cftool.training import sac as sac_training
    from cftool.spec import SPEC_DIR

    config = sac.config_from_options(
        "6p2z", steps=300, seed=0, eval_every=100, eval_n=8, net_arch="32,32", buffer_size=5000, threads=1
    )
    result = sac_training.train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    return tracking.find_run(result.run_id, tracking_uri=uri)


def _dreamer_run(uri: str):
    from cftool import tracking
    from cftool.agents.dreamer.config import tiny_config
    from cftool.training.dreamer import train_dreamer
    from cftool.spec import SPEC_DIR

    result = train_dreamer(
        tiny_config("6p2z", **GOLDEN_DREAMER_SETTINGS), SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False
    )
    return tracking.find_run(result.run_id, tracking_uri=uri)


def test_sac_reproduces_the_golden_run(store):
    run = _sac_run(store)
    for key, expected in GOLDEN["sac"].items():
        _same(run.metric_history(key), expected, rel=1e-6)
    assert [s for s, _ in run.metric_history("eval/n")] == [100, 200, 300]  # what the shared layer adds


def test_dreamer_reproduces_the_golden_run(store):
    run = _dreamer_run(store)
    for key, expected in GOLDEN["dreamer"].items():
        _same(run.metric_history(key), expected, rel=1e-4)


def test_the_same_run_twice_gives_identical_histories(tmp_path, monkeypatch):
    from cftool.evaluation import evaluate_policy
    from cftool.spec import resolve_spec
    from cftool.training.sac import load_sac_policy

    histories = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        run = _sac_run(f"sqlite:///{tmp_path / name / 'mlflow.db'}")
        histories.append({k: run.metric_history(k) for k in GOLDEN["sac"]})
    assert histories[0] == histories[1] or all(
        np.allclose(np.array(histories[0][k]), np.array(histories[1][k]), rtol=0, atol=0, equal_nan=True)
        for k in GOLDEN["sac"]
    )
    # each logged eval/mean_return at step S is a fresh evaluation of the step-S checkpoint on the same filters
    config = json.loads(run.fetch("config.json").read_text())
    for step, value in run.metric_history("eval/mean_return"):
        policy = load_sac_policy(run.run_id, step=step, tracking_uri=run.tracking_uri)
        fresh = evaluate_policy(
            policy, resolve_spec("6p2z"), n=config["eval_n"], seed=config["eval_seed"], num_envs=config["eval_num_envs"]
        )
        assert fresh.mean_return == value, step
