"""The one progress bar (cftool.progress) and the one-line error text (cftool.messages)."""

from __future__ import annotations

import io
import subprocess
import sys

from rich.console import Console

from cftool.messages import one_line
from cftool.progress import ProgressBar


def _console() -> tuple[Console, io.StringIO]:
    out = io.StringIO()
    return Console(file=out, width=120, force_terminal=False, color_system=None), out


def test_bar_draws_label_count_and_fields_and_skips_redraws_within_the_interval(monkeypatch):
    console, out = _console()
    clock = [100.0]
    monkeypatch.setattr("cftool.progress.time.perf_counter", lambda: clock[0])
    bar = ProgressBar("run-1", 10, ("{task.fields[sps]} steps/s", "success {task.fields[ok]}"), console, every_s=0.25)
    with bar.start(2, sps="–", ok="–"):
        task = bar._progress.tasks[0]
        assert (task.completed, task.total, task.fields) == (2, 10, {"sps": "–", "ok": "–"})
        bar.update(5, sps="12", ok="50 %")  # the first redraw is due at once
        clock[0] += 0.1
        bar.update(6, sps="13", ok="60 %")  # 0.1 s later: skipped
        assert (task.completed, task.fields["sps"]) == (5, "12")
        bar.update(7, force=True, sps="14", ok="70 %")  # forced
        clock[0] += 0.3
        assert bar.due() and not bar.due()  # a due redraw restarts the interval
        bar.draw(10, sps="15", ok="80 %")
    assert not bar.started
    text = out.getvalue().splitlines()[-1]
    assert text.startswith("run-1 ") and "10/10 15 steps/s success 80 %" in text


def test_bar_without_interval_draws_every_update_and_ignores_calls_before_start():
    console, _ = _console()
    bar = ProgressBar("collect", 3, ("episodes · {task.fields[rate]} steps/s",), console, bold=False)
    bar.update(1, rate="9")  # not started: nothing to draw, no error
    bar.stop()
    bar.start(rate="0")
    for done in (1, 2, 3):
        bar.update(done, rate=str(done))
        assert bar._progress.tasks[0].completed == done
    bar.stop()


def test_importing_the_bar_does_not_import_rich():
    code = "import sys, cftool.progress, cftool.messages; print('rich' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_one_line_folds_white_space_and_cuts_long_messages():
    assert one_line(ValueError("a\n  b\tc ")) == "a b c"
    assert one_line("x" * 301) == "x" * 300 + "..." and one_line("x" * 300) == "x" * 300
    assert one_line(KeyError("k"), limit=2) == "'k..."
