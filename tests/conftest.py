"""Shared test set-up."""

import pytest


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_pytest_tmp(tmp_path_factory):
    """SB3's default logger makes a folder per learn() (``SB3_LOGDIR`` or ``/tmp/SB3-<time>``): keep
    the ones tests that call ``learn`` directly make under pytest's own temporary directory."""
    mp = pytest.MonkeyPatch()
    mp.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3-logs")))
    yield
    mp.undo()
