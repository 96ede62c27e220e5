"""Bad input found late or as a traceback (issue 37, item 6): one line, the right exit code, before
any work starts or any run or file exists."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cftool.cli import app

runner = CliRunner()


def one_line(result, code: int = 2) -> str:
    """The one ``Error: ...`` line of a refused command (no traceback, nothing on stdout)."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    return lines[0]


@pytest.fixture
def cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    return tmp_path


@pytest.fixture
def no_evaluation(monkeypatch):
    """Fail the test if an evaluation (or a training) starts."""
    import cftool.evaluation

    def refuse(*args, **kwargs):
        raise AssertionError("the evaluation ran")

    monkeypatch.setattr(cftool.evaluation, "evaluate_policy", refuse)


# --- a folder as --tracking-uri ------------------------------------------------------------------


@pytest.mark.parametrize(
    "command",
    [
        ["train-sac", "--filter", "6p2z", "--steps", "10"],
        ["train-dreamer", "--filter", "6p2z", "--steps", "10"],
        ["train-sac", "--filter", "6p2z", "--seeds", "0-1"],
        ["evaluate", "--policy", "zero", "--filter", "6p2z", "--n", "5", "--no-progress"],
        ["compare", "--filter", "6p2z", "--no-log"],
        [
            "collect",
            "--filter",
            "6p2z",
            "--policy",
            "sac-seed0",
            "--episodes",
            "1",
            "--dataset-id",
            "cftool/6p2z-run-v0",
        ],
    ],
    ids=["train-sac", "train-dreamer", "seeds", "evaluate", "compare", "collect"],
)
def test_a_folder_tracking_uri_is_one_usage_error_before_any_work(cwd, no_evaluation, command):
    """MLflow 3.7+ refuses its file store with an 81-line traceback once the run is created (for
    train-sac after loading torch; for evaluate after the whole evaluation)."""
    result = runner.invoke(app, [*command, "--tracking-uri", str(cwd / "store")])
    line = one_line(result, 2)
    assert "MLflow's file store" in line and f"--tracking-uri sqlite:///{cwd / 'store'}.db" in line
    assert sorted(p.name for p in cwd.iterdir()) == []  # no folder, no mlflow.db, no dataset, no compare-*/


# --- evaluate --figure that cannot be written ------------------------------------------------------


def _unwritable_figure(tmp_path: Path) -> Path:
    """A PNG path in a folder that refuses new files (for root too: /proc takes no files)."""
    if os.geteuid() == 0:
        return Path("/proc/cftool-figure.png")
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    return folder / "figure.png"


def test_evaluate_with_an_unwritable_figure_fails_before_evaluating_or_logging(cwd, no_evaluation):
    """It used to evaluate, fail to draw, and log a FINISHED evaluation run that `compare` then
    showed as a baseline row."""
    figure = _unwritable_figure(cwd)
    db = cwd / "m.db"
    args = ["evaluate", "--policy", "zero", "--filter", "6p2z", "--n", "5", "--no-progress"]
    result = runner.invoke(app, [*args, "--figure", str(figure), "--tracking-uri", f"sqlite:///{db}"])
    line = one_line(result, 2)
    assert f"--figure {figure}: cannot write there (" in line
    assert not db.exists() and not figure.exists()


def test_evaluate_figure_probe_leaves_nothing_and_keeps_an_existing_file(tmp_path):
    from cftool.evaluate import _unwritable

    new = tmp_path / "new.png"
    assert _unwritable(new) is None and list(tmp_path.iterdir()) == []
    old = tmp_path / "old.png"
    old.write_bytes(b"kept")
    assert _unwritable(old) is None and old.read_bytes() == b"kept"
    assert _unwritable(tmp_path) == "it is a folder"


# --- spec files ----------------------------------------------------------------------------------


def _spec_with(tmp_path: Path, edit) -> Path:
    import yaml

    from cftool.spec import SPEC_DIR

    raw = yaml.safe_load((SPEC_DIR / "6p2z.yaml").read_text())
    edit(raw)
    path = tmp_path / "typo.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.update(maskz=r.pop("masks")), "field 'maskz': unknown key (did you mean 'masks'?)"),
        (
            lambda r: r["masks"][2].update(paramter=r["masks"][2].pop("parameter")),
            "field 'masks.2.paramter': unknown key (did you mean 'parameter'?)",
        ),
        (lambda r: r["grid"].update(step=1.0), "field 'grid.step': unknown key (did you mean 'step_mhz'?)"),
        (lambda r: r.update(colour="red"), "field 'colour': unknown key"),
    ],
    ids=["maskz", "mask-paramter", "grid-step", "no-close-key"],
)
def test_a_misspelt_spec_key_is_named_with_the_close_match(tmp_path, edit, message):
    """``maskz:`` was reported as "masks: Field required (and 1 more)", naming no unknown key."""
    from cftool.spec import SpecError, load_spec

    path = _spec_with(tmp_path, edit)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert str(info.value) == f"{path}: {message}"  # the typo explains the missing key: no "(and 1 more)"


def test_a_misspelt_key_among_other_errors_counts_them(tmp_path):
    from cftool.spec import SpecError, load_spec

    path = _spec_with(tmp_path, lambda r: (r.update(maskz=r.pop("masks")), r["grid"].pop("step_mhz")))
    with pytest.raises(SpecError, match=r"field 'maskz': unknown key \(did you mean 'masks'\?\) \(and 1 more\)$"):
        load_spec(path)


@pytest.mark.parametrize(
    "command",
    [
        ["simulate"],
        ["train-sac", "--steps", "10"],
        ["evaluate", "--policy", "zero", "--n", "5"],
        ["compare", "--no-log"],
        ["collect", "--policy", "zero", "--episodes", "1", "--dataset-id", "cftool/6p2z-bin-v0"],
    ],
    ids=["simulate", "train-sac", "evaluate", "compare", "collect"],
)
def test_a_binary_spec_file_is_one_line(cwd, no_evaluation, command):
    """It was a 52-line UnicodeDecodeError traceback."""
    binary = cwd / "filter.yaml"
    binary.write_bytes(bytes(range(256)) * 8)
    result = runner.invoke(app, [*command, "--spec", str(binary)])
    line = one_line(result, 2)
    assert line == f"Error: {binary}: not a text file (byte 128 is not UTF-8); a spec file is YAML text"
    assert sorted(p.name for p in cwd.iterdir()) == ["filter.yaml"]


# --- names that name nothing -----------------------------------------------------------------------


def test_collect_resume_of_a_missing_dataset_says_so(cwd):
    """It said "give --filter or --spec", as if the dataset were there."""
    root = cwd / "datasets"
    base = ["collect", "--episodes", "3", "--dataset-root", str(root)]
    made = runner.invoke(app, [*base, "--filter", "6p2z", "--policy", "zero", "--dataset-id", "cftool/6p2z-zero-v0"])
    assert made.exit_code == 0, made.output
    before = sorted(p.relative_to(cwd) for p in cwd.rglob("*"))
    typo = runner.invoke(app, [*base, "--dataset-id", "cftool/6p2z-zero-v1", "--resume"])
    path = root / "cftool" / "6p2z-zero-v1" / "data"
    assert one_line(typo, 2) == (
        f"Error: no dataset cftool/6p2z-zero-v1 to resume at {path} (did you mean cftool/6p2z-zero-v0?); "
        "to start it, give --filter (or --spec) and --policy"
    )
    other = runner.invoke(app, [*base, "--dataset-id", "elsewhere/mine-v3", "--resume"])
    assert "no dataset elsewhere/mine-v3 to resume at " in one_line(other, 2)
    assert "did you mean" not in other.stderr
    assert sorted(p.relative_to(cwd) for p in cwd.rglob("*")) == before  # nothing created


def test_compare_of_an_unknown_filter_says_unknown_filter(cwd):
    """``compare --filter 9p9z`` said "no training runs of filter '9p9z'"."""
    from cftool import tracking

    uri = f"sqlite:///{cwd / 'm.db'}"
    result = runner.invoke(app, ["compare", "--filter", "9p9z", "--tracking-uri", uri])
    line = one_line(result, 2)
    assert line.startswith("Error: unknown filter '9p9z': not a built-in filter (6p2z, 8p4z)")
    assert "no experiment cftool-9p9z in " in line and "--spec FILE" in line
    assert sorted(p.name for p in cwd.iterdir()) == []  # no store created by looking, no compare-9p9z/

    tracking.get_or_create_experiment("myfilter", uri)  # a spec file's filter with an experiment: known
    known = runner.invoke(app, ["compare", "--filter", "myfilter", "--tracking-uri", uri])
    assert known.exit_code == 1 and "no training runs of filter 'myfilter'" in known.stderr, known.output
