"""Behaviour pinned across refactors of the training layer (golden values recorded from the former code).

``tests/golden/training.json`` holds the metric histories of a seeded 300-step SAC run and a seeded
tiny Dreamer run (one torch thread), written by ``tests/golden/record_training.py`` before the
training layer was shared. SAC must reproduce them bit for bit; Dreamer within float tolerance (its
update may reorder floating-point operations).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

GOLDEN = json.loads((Path(__file__).parent / "golden" / "training.json").read_text())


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
    from cftool.spec import SPEC_DIR

    config = sac.config_from_options("6p2z", steps=300, seed=0, eval_every=100, eval_n=8, net_arch="32,32", buffer_size=5000,
                                     threads=1)  # fmt: skip
    result = sac.train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    return tracking.find_run(result.run_id, tracking_uri=uri)


def _dreamer_run(uri: str):
    from cftool import tracking
    from cftool.agents.dreamer.config import tiny_config
    from cftool.agents.dreamer.train import train_dreamer
    from cftool.spec import SPEC_DIR

    result = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    return tracking.find_run(result.run_id, tracking_uri=uri)


def test_sac_reproduces_the_golden_run_bit_for_bit(store):
    run = _sac_run(store)
    for key, expected in GOLDEN["sac"].items():
        _same(run.metric_history(key), expected, rel=0.0)
    assert [s for s, _ in run.metric_history("eval/n")] == [100, 200, 300]  # what the shared layer adds


def test_dreamer_reproduces_the_golden_run(store):
    run = _dreamer_run(store)
    for key, expected in GOLDEN["dreamer"].items():
        _same(run.metric_history(key), expected, rel=1e-4)
