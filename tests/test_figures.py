"""The figures a user looks at: ``simulate --plot`` (masks in the legend, each in the colour of its
trace, y limits from the data and the masks) and ``evaluate --figure`` (one legend, clear of every
panel). The PNGs are drawn for real; the checks read the matplotlib figures behind them."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from typer.testing import CliRunner

from cftool.cli import app
from cftool.plotting import (
    CURVE_COLOURS,
    MASK_COLOURS,
    db_limits,
    mask_legend_label,
    plot_response,
    response_limits,
)
from cftool.simulate import simulate
from cftool.spec import resolve_spec

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def db(values) -> np.ndarray:
    return 20 * np.log10(np.abs(values))


@pytest.mark.parametrize("name, detuned", [("8p4z", False), ("8p4z", True), ("6p2z", True)])
def test_simulate_plot_labels_and_colours_the_masks_and_shows_them_all(name, detuned):
    spec = resolve_spec(name)
    result = simulate(spec, detuned=detuned, seed=3 if detuned else None)
    fig = plot_response(spec, result.sparams, 0, title="t")
    ax = fig.axes[0]
    # the legend: both traces and one entry per distinct mask (8p4z's two stopbands share one)
    assert len(fig.legends) == 1 and ax.get_legend() is None
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:2] == ["S11", "S21"]
    assert labels[2:] == list(dict.fromkeys(mask_legend_label(m) for m in spec.masks))
    if name == "8p4z":
        assert "S21 mask ≤ −55 dB" in labels and "S11 mask ≤ −20 dB" in labels
    # each mask in a darker shade of its trace's colour: same hue, less light
    assert len(ax.collections) == len(spec.masks)
    for mask, bars in zip(spec.masks, ax.collections):
        colour = tuple(bars.get_colors()[0][:3])
        trace = "S11" if mask.parameter == "S11" else "S21"
        assert np.allclose(colour, to_rgb(MASK_COLOURS[trace]))
        hue, light, _ = colorsys.rgb_to_hls(*colour)
        trace_hue, trace_light, _ = colorsys.rgb_to_hls(*to_rgb(CURVE_COLOURS[trace]))
        assert min(abs(hue - trace_hue), 1 - abs(hue - trace_hue)) < 0.05 and light < trace_light  # hue is circular
    # y limits: every mask and the data (down to 60 dB below the deepest mask) with room to spare
    low, high = ax.get_ylim()
    deepest = min(m.level_db for m in spec.masks)
    data_low = min(db(result.sparams.s11[0]).min(), db(result.sparams.s21[0]).min())
    assert low <= deepest - 5 and low <= max(data_low, deepest - 60) and high >= 2
    assert low % 10 == 0
    # the legend sits beside the axes, covering no curve
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert not overlaps(fig.legends[0].get_window_extent(renderer), ax.get_window_extent(renderer))


def test_response_limits():
    spec = resolve_spec("8p4z")  # deepest mask -55 dB
    assert response_limits(spec, np.array([-0.5, -30.0, -88.2])) == (-100.0, 2.0)
    assert response_limits(spec, np.array([-0.5, -20.0])) == (-60.0, 2.0)  # the mask, not the data, sets the bottom
    assert response_limits(spec, np.array([-300.0, 0.0])) == (-120.0, 2.0)  # a null does not squash the rest
    assert response_limits(spec, np.array([-10.0, 3.2, np.nan])) == (-60.0, 6.0)
    assert db_limits(spec) == (-80.0, 2.0)  # the env render keeps its fixed axis


def test_simulate_plot_writes_the_png(tmp_path):
    target = tmp_path / "8p4z.png"
    result = CliRunner().invoke(app, ["simulate", "--filter", "8p4z", "--plot", str(target)])
    assert result.exit_code == 0, result.output
    assert target.read_bytes()[:8] == PNG_MAGIC


def test_evaluate_figure_has_one_legend_clear_of_every_panel(tmp_path):
    from cftool.agents.base import make_policy
    from cftool.evaluate import FIGURE_EPISODES, episode_figure, write_episode_figure
    from cftool.evaluation import evaluate_policy, evaluation_seeds

    spec = resolve_spec("6p2z")
    records = []
    seeds = evaluation_seeds(0, FIGURE_EPISODES)
    evaluate_policy(
        make_policy("oracle", spec, seed=0),
        spec,
        n=FIGURE_EPISODES,
        seed=0,
        num_envs=FIGURE_EPISODES,
        record=True,
        on_episode=lambda r: records.append(r),
    )
    records.sort(key=lambda r: r.seed)
    assert [r.seed for r in records] == list(seeds)
    fig = episode_figure(spec, records, labels=[f"episode {i}" for i in range(len(records))], title="oracle")
    panels = [ax for ax in fig.axes if ax.axison]
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["S11", "S21", "S11 mask ≤ −20 dB", "S21 mask ≥ −1.5 dB", "S21 mask ≤ −35 dB"]
    assert len({ax.get_ylim() for ax in panels}) == 1  # one scale for every panel
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legend = fig.legends[0].get_window_extent(renderer)
    assert not any(overlaps(legend, ax.get_window_extent(renderer)) for ax in panels)
    path = write_episode_figure(spec, records, tmp_path / "episodes.png", title="oracle")
    assert path.read_bytes()[:8] == PNG_MAGIC
