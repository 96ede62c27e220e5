"""``cftool simulate``: mask table, detuned instances, JSON, plots, Touchstone files, errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.cli import app
from cftool.spec import SPEC_DIR, resolve_spec

REPO = Path(__file__).resolve().parent.parent
CUSTOM = REPO / "examples" / "custom_filter.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, ["simulate", *args])


def run_json(*args: str) -> dict:
    result = run(*args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # the whole of stdout is one JSON object


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_nominal_table_lists_every_mask(name):
    result = run("--filter", name)
    assert result.exit_code == 0, result.output
    spec = resolve_spec(name)
    for mask in spec.masks:
        assert mask.label in result.stdout
    assert result.stdout.count("PASS") + result.stdout.count("FAIL") == len(spec.masks)
    assert "tuned" in result.stdout.lower()
    assert "nominal" in result.stdout


def test_detuned_8p4z_fails_differs_from_nominal_and_is_reproducible():
    first = run_json("--filter", "8p4z", "--detuned", "--seed", "3")
    second = run_json("--filter", "8p4z", "--detuned", "--seed", "3")
    nominal = run_json("--filter", "8p4z")
    assert first == second
    assert first["detuned"] is True and first["seed"] == 3
    assert first["tuned"] is False
    assert not all(m["passed"] for m in first["masks"])
    assert [m["worst_db"] for m in first["masks"]] != [m["worst_db"] for m in nominal["masks"]]
    other = run_json("--filter", "8p4z", "--detuned", "--seed", "4")
    assert [m["worst_db"] for m in other["masks"]] != [m["worst_db"] for m in first["masks"]]


def test_detuned_instance_is_the_environment_draw():
    """Seed N must give the first draw of a fresh ``default_rng(N)``, as ``env.reset(seed=N)`` does."""
    from cftool.sim.filter import FilterModel
    from cftool.sim.masks import MaskEvaluator
    from cftool.simulate import simulate

    spec = resolve_spec("6p2z")
    model = FilterModel(spec)
    offsets, nt = model.sample(np.random.default_rng(11), 1)
    expected = model.response(offsets, nt)
    result = simulate(spec, detuned=True, seed=11)
    np.testing.assert_array_equal(result.sparams.s21, expected.s21)
    np.testing.assert_array_equal(result.offsets, offsets[0])
    np.testing.assert_array_equal(result.report.worst_db, MaskEvaluator(spec).evaluate(expected).worst_db)


def test_json_schema():
    data = run_json("--filter", "6p2z")
    assert set(data) == {"filter", "detuned", "seed", "tuned", "masks", "single_screw_tolerances"}
    assert data["filter"] == "6p2z" and data["detuned"] is False and data["seed"] is None
    spec = resolve_spec("6p2z")
    assert len(data["masks"]) == len(spec.masks)
    for row, mask in zip(data["masks"], spec.masks):
        assert set(row) == {"label", "parameter", "band_mhz", "bound", "level_db", "worst_db", "margin_db", "passed"}
        assert row["label"] == mask.label and row["parameter"] == mask.parameter
        assert row["band_mhz"] == list(mask.band_mhz) and row["level_db"] == mask.level_db
        assert row["passed"] == (row["margin_db"] >= 0)
    assert data["tuned"] == all(row["passed"] for row in data["masks"])
    # The single-screw tolerances are the ones the design recorded in the spec file's comment
    # ("R1 0.2158 (233 deg), ..."), to the 4 decimals written there, in screw order.
    tolerances = data["single_screw_tolerances"]
    recorded = re.findall(r"([RK][\d-]+) (\d+\.\d{4}) \((\d+) deg\)", (SPEC_DIR / "6p2z.yaml").read_text())
    assert [name for name, _, _ in recorded] == spec.screw_names == list(tolerances)
    for name, unit_actions, degrees in recorded:
        value = tolerances[name]
        assert value["unit_actions"] == pytest.approx(float(unit_actions), abs=5.1e-5)
        assert value["degrees"] == pytest.approx(value["unit_actions"] * 1080.0, rel=1e-12)
        assert value["degrees"] == pytest.approx(float(degrees), abs=0.51)


def test_unknown_filter_is_one_line_exit_2():
    result = run("--filter", "nosuchfilter")
    assert result.exit_code == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "nosuchfilter" in lines[0]


def test_seed_without_detuned_is_a_usage_error():
    result = run("--filter", "6p2z", "--seed", "3")
    assert result.exit_code == 2
    assert "--detuned" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("option, name", [("--plot", "out.png"), ("--touchstone", "out.s2p")])
def test_unwritable_output_is_one_line_exit_1(tmp_path, option, name):
    target = tmp_path / "missing-dir" / name
    result = run("--filter", "6p2z", option, str(target))
    assert result.exit_code == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:") and str(target) in lines[0]
    assert "Traceback" not in result.output
    assert not target.exists()


def test_touchstone_needs_s2p_suffix(tmp_path):
    result = run("--filter", "6p2z", "--touchstone", str(tmp_path / "out.txt"))
    assert result.exit_code == 2
    assert ".s2p" in result.stderr


@pytest.mark.parametrize("name", ["x.gif", "x.tiff", "x"])
def test_plot_in_an_unsupported_format_is_one_line_exit_2(tmp_path, name):
    target = tmp_path / name
    result = run("--filter", "6p2z", "--plot", str(target), "--json")
    assert result.exit_code == 2 and result.stdout == "" and "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: --plot") and "unsupported image format" in lines[0]
    assert ".png" in lines[0] and str(target) in lines[0]
    assert list(tmp_path.iterdir()) == []  # refused before anything was simulated or written


def test_plot_writes_png(tmp_path):
    import matplotlib.image

    target = tmp_path / "response.png"
    result = run("--filter", "8p4z", "--detuned", "--seed", "3", "--plot", str(target))
    assert result.exit_code == 0, result.output
    assert target.stat().st_size > 0
    assert target.read_bytes()[:8] == PNG_MAGIC
    image = matplotlib.image.imread(target)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100


@pytest.mark.parametrize(
    "name, points, start_mhz, stop_mhz",
    [("6p2z", 101, 850.0, 950.0), ("8p4z", 121, 4600.0, 5200.0)],
)
def test_touchstone_round_trip(tmp_path, name, points, start_mhz, stop_mhz):
    import skrf

    from cftool.simulate import simulate

    target = tmp_path / f"{name}.s2p"
    result = run("--filter", name, "--detuned", "--seed", "5", "--touchstone", str(target))
    assert result.exit_code == 0, result.output
    network = skrf.Network(str(target))
    assert network.nports == 2
    assert len(network.f) == points
    np.testing.assert_allclose(network.f, np.linspace(start_mhz, stop_mhz, points) * 1e6)
    expected = simulate(resolve_spec(name), detuned=True, seed=5).sparams
    np.testing.assert_allclose(network.s[:, 0, 0], expected.s11[0], atol=1e-9)
    np.testing.assert_allclose(network.s[:, 1, 0], expected.s21[0], atol=1e-9)
    np.testing.assert_allclose(network.s[:, 0, 1], expected.s12[0], atol=1e-9)
    np.testing.assert_allclose(network.s[:, 1, 1], expected.s22[0], atol=1e-9)


def test_json_with_outputs_keeps_stdout_clean(tmp_path):
    data = run_json("--filter", "6p2z", "--plot", str(tmp_path / "a.png"), "--touchstone", str(tmp_path / "a.s2p"))
    assert data["filter"] == "6p2z"
    assert (tmp_path / "a.png").is_file() and (tmp_path / "a.s2p").is_file()


def test_custom_spec_example(tmp_path):
    result = run(
        "--spec", str(CUSTOM), "--plot", str(tmp_path / "custom.png"), "--touchstone", str(tmp_path / "custom.s2p")
    )
    assert result.exit_code == 0, result.output
    spec = resolve_spec(spec_file=CUSTOM)
    for mask in spec.masks:
        assert mask.label in result.stdout
    nominal = run_json("--spec", str(CUSTOM))
    assert nominal["filter"] == spec.name
    assert nominal["tuned"] is True  # the example's nominal meets its own masks, with margin
    assert min(m["margin_db"] for m in nominal["masks"]) > 0.5
    detuned = run_json("--spec", str(CUSTOM), "--detuned", "--seed", "1")
    assert detuned["tuned"] is False


def test_render_rgb_is_uint8_image_and_reuses_its_figure():
    from cftool.plotting import render_rgb
    from cftool.simulate import simulate

    spec = resolve_spec("6p2z")
    a = render_rgb(spec, simulate(spec, detuned=True, seed=1).sparams)
    b = render_rgb(spec, simulate(spec, detuned=True, seed=2).sparams)
    a_again = render_rgb(spec, simulate(spec, detuned=True, seed=1).sparams)
    assert a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and a.shape == b.shape
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, a_again)


def test_plot_response_into_given_axes():
    from matplotlib.figure import Figure

    from cftool.plotting import plot_response
    from cftool.simulate import simulate

    spec = resolve_spec("8p4z")
    fig = Figure()
    ax = fig.add_subplot()
    assert plot_response(spec, simulate(spec).sparams, ax=ax, title="x") is fig
    assert ax.get_title() == "x"
    from cftool.plotting import MASK_GID

    assert [line.get_label() for line in ax.lines if line.get_gid() is None] == ["S11", "S21"]
    assert len([line for line in ax.lines if line.get_gid() == MASK_GID]) == len(spec.masks)  # tuned: no failures


def test_cli_import_stays_light():
    code = (
        "import sys, cftool.cli; heavy = {'matplotlib', 'skrf', 'torch', 'mlflow'} & set(sys.modules); "
        "print(sorted(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_detuned_seed_matches_env_reset(name):
    """``cftool simulate --detuned --seed N`` shows the filter ``env.reset(seed=N)`` starts from."""
    import gymnasium as gym

    import cftool.envs  # noqa: F401  (registers the ids; an ImportError here is a failure, not a skip)
    from cftool.simulate import simulate

    env = gym.make(f"cftool/CavityFilter-{name}-v0")
    try:
        _, info = env.reset(seed=3)
    finally:
        env.close()
    result = simulate(resolve_spec(name), detuned=True, seed=3)
    np.testing.assert_array_equal(info["offsets"], result.offsets)
