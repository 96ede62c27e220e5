"""``cftool <command> --help`` at 80 columns (issue 37, item 9): typer's six-column option table left
each option's help ~18 characters and cut words with "…" (``$MLFLOW_TRACKING…``)."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from cftool.cli import app

runner = CliRunner()
GROUP = typer.main.get_command(app)
COMMANDS = sorted(GROUP.list_commands(None))
WIDTH = 80


def option_helps(name: str) -> list[str]:
    """The help text of each shown option of command ``name``, whitespace-normalised (click's records)."""
    import click

    try:
        from typer._click import Context
    except ImportError:  # a typer that runs on the click package
        Context = click.Context
    parent = Context(GROUP, info_name="cftool")
    command = GROUP.get_command(parent, name)
    ctx = Context(command, info_name=name, parent=parent)
    records = [p.get_help_record(ctx) for p in command.get_params(ctx)]
    return [" ".join(r[1].split()) for r in records if r is not None and r[1]]


def help_column(lines: list[str], first_help: str) -> tuple[int, str]:
    """Where the help column starts (from the first option's first help word) and its text, read down
    the panel, whitespace-normalised."""
    first_word = first_help.split()[0]
    start = next(i for i, line in enumerate(lines) if line.startswith("╭─ Options"))
    column = lines[start + 1].index(" " + first_word + " ") + 1
    rows = [line[column:].rstrip().removesuffix("│") for line in lines[start + 1 :] if line.startswith("│")]
    return column, " ".join(" ".join(rows).split())


def test_the_command_list_is_not_cut_at_80_columns():
    result = runner.invoke(app, ["--help"], env={"COLUMNS": str(WIDTH)})
    assert result.exit_code == 0 and "…" not in result.stdout
    assert all(len(line) <= WIDTH for line in result.stdout.splitlines())
    for name in COMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_help_is_whole_and_wide_enough_at_80_columns(name):
    result = runner.invoke(app, [name, "--help"], env={"COLUMNS": str(WIDTH)})
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert "…" not in text, text  # nothing cut off
    lines = text.splitlines()
    assert all(len(line) <= WIDTH for line in lines)
    helps = option_helps(name)
    column, shown = help_column(lines, helps[0])
    assert WIDTH - column - 2 >= 40, f"the help column is {WIDTH - column - 2} characters wide"
    for help_text in helps:  # every word of every option's help, in order, none folded or dropped
        assert help_text in shown, help_text


def test_compare_output_folders_are_ignored_by_git():
    """``cftool compare`` writes ``compare-<filter>/`` into the working directory, often the checkout."""
    import shutil
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    for path in ("compare-6p2z/summary.csv", "compare-my-filter/summary.md"):
        check = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=root)
        assert check.returncode == 0, f"{path} is not ignored"
