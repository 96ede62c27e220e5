"""The figures a user looks at: ``simulate --plot`` (masks in the legend, in colours of their own
under the traces, failed masks marked, y limits from the data and the masks), ``evaluate --figure``
(one legend, clear of every panel) and ``compare``'s ``curves.png`` (baselines as horizontal lines)
and ``profiles.png`` (every group's line visible). The PNGs are drawn for real; the checks read the
matplotlib figures behind them (artists, colours, labels) and, where visibility is the point, their
pixels."""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgb
from typer.testing import CliRunner

from cftool import compare as cmp
from cftool.cli import app
from cftool.plotting import (
    CURVE_COLOURS,
    FAIL_COLOUR,
    FAILED_PANEL_LABEL,
    FAIL_GID,
    FAIL_MIN_WIDTH,
    MASK_GID,
    db_limits,
    mask_legend_label,
    plot_response,
    response_limits,
)
from cftool.sim.masks import MaskEvaluator
from cftool.simulate import simulate
from cftool.spec import resolve_spec

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def db(values) -> np.ndarray:
    return 20 * np.log10(np.abs(values))


def legend_entries(fig) -> dict[str, object]:
    """Label → legend handle of the figure's one legend."""
    (legend,) = fig.legends
    return {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles)}


def handle_rgb(handle) -> tuple[float, float, float]:
    """The RGB colour a legend handle shows (a line, a collection or a patch)."""
    if hasattr(handle, "get_color") and not hasattr(handle, "get_facecolor"):
        colour = handle.get_color()
    elif hasattr(handle, "get_colors"):  # a LineCollection (matplotlib's hlines)
        colour = handle.get_colors()[0]
    else:
        colour = handle.get_facecolor()
    colour = np.atleast_2d(np.asarray(to_rgb(colour) if isinstance(colour, str) else colour))[0]
    return tuple(float(c) for c in colour[:3])


def same_family(a, b) -> bool:
    """Whether two RGB colours would be read as one: both chromatic with (circularly) close hues, or both grey."""
    (ha, la, sa), (hb, lb, sb) = colorsys.rgb_to_hls(*a), colorsys.rgb_to_hls(*b)
    if sa < 0.15 or sb < 0.15 or min(la, lb) < 0.08:  # a grey or near-black one
        return sa < 0.15 and sb < 0.15
    return min(abs(ha - hb), 1 - abs(ha - hb)) < 0.08


def edge_violation(spec):
    """The nominal 8p4z response with |S21| at the first point of the upper stopband raised to
    −53 dB (the mask: ≤ −55 dB): one failed mask, by 2 dB at one grid point on the band edge."""
    nominal = simulate(spec).sparams
    stop = next(
        i for i, m in enumerate(spec.masks) if m.bound == "<=" and m.parameter == "S21" and m.band_mhz[0] > 4900
    )
    k = int(np.flatnonzero(spec.mask_point_masks()[stop])[0])
    s21 = nominal.s21.copy()
    s21[0, k] *= 10 ** (-53 / 20) / abs(s21[0, k])
    return dataclasses.replace(nominal, s21=s21), stop, k


@pytest.mark.parametrize("name, detuned", [("8p4z", False), ("8p4z", True), ("6p2z", True)])
def test_simulate_plot_labels_the_masks_and_shows_them_all(name, detuned):
    spec = resolve_spec(name)
    result = simulate(spec, detuned=detuned, seed=3 if detuned else None)
    fig = plot_response(spec, result.sparams, 0, title="t")
    ax = fig.axes[0]
    # the legend: both traces, one entry per distinct mask (8p4z's two stopbands share one), then the failures
    assert len(fig.legends) == 1 and ax.get_legend() is None
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    masks = list(dict.fromkeys(mask_legend_label(m) for m in spec.masks))
    assert labels[:2] == ["S11", "S21"]
    assert labels[2 : 2 + len(masks)] == masks
    assert all(label.startswith("failed: ") for label in labels[2 + len(masks) :])
    if name == "8p4z":
        assert "S21 mask ≤ −55 dB" in labels and "S11 mask ≤ −20 dB" in labels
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


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_masks_have_colours_of_their_own_and_lie_under_the_traces(name):
    """Issue 37: the mask bars were darker shades of their traces' colours (dark green S11, dark red
    every S21 mask) and drawn over the traces (the −1.5 dB bar hid the S21 trace)."""
    spec = resolve_spec(name)
    fig = plot_response(spec, simulate(spec).sparams, 0)
    entries = legend_entries(fig)
    traces = [to_rgb(CURVE_COLOURS[p]) for p in ("S11", "S21")]
    assert np.allclose([handle_rgb(entries[p]) for p in ("S11", "S21")], traces)
    mask_labels = list(dict.fromkeys(mask_legend_label(m) for m in spec.masks))
    for label in mask_labels:
        colour = handle_rgb(entries[label])
        assert not any(same_family(colour, t) for t in traces), (label, colour)
        assert not same_family(colour, to_rgb(FAIL_COLOUR)), label
    # one style per mask kind: the legend tells them apart by line style
    styles = {label: (handle_rgb(entries[label]), str(entries[label].get_linestyle())) for label in mask_labels}
    kinds = {(m.parameter, m.bound): styles[mask_legend_label(m)] for m in spec.masks}
    assert len(set(kinds.values())) == len(kinds)
    ax = fig.axes[0]
    bars = [a for a in ax.get_children() if a.get_gid() == MASK_GID]
    assert len(bars) == len(spec.masks)
    curves = [line for line in ax.get_lines() if line.get_label() in ("S11", "S21")]
    assert max(b.get_zorder() for b in bars) < min(c.get_zorder() for c in curves)


def test_a_tuned_filter_has_no_failure_marks():
    spec = resolve_spec("6p2z")
    result = simulate(spec)
    assert result.tuned
    fig = plot_response(spec, result.sparams, 0)
    assert not [a for a in fig.axes[0].get_children() if a.get_gid() == FAIL_GID]
    assert not [label for label in legend_entries(fig) if label.startswith("failed")]


@pytest.mark.parametrize("name, seed", [("6p2z", 4), ("8p4z", 1)])
def test_each_failed_mask_of_a_detuned_filter_is_marked_and_labelled(name, seed):
    spec = resolve_spec(name)
    result = simulate(spec, detuned=True, seed=seed)
    failed = [m for m, ok in zip(spec.masks, result.report.passed[0]) if not ok]
    assert failed and len(failed) < len(spec.masks)  # some masks pass: only the others are marked
    fig = plot_response(spec, result.sparams, 0)
    entries = legend_entries(fig)
    marked = [label for label in entries if label.startswith("failed: ")]
    assert len(marked) == len(failed)
    for mask, label, margin in zip(failed, marked, result.report.margin_db[0][~result.report.passed[0]]):
        lo, hi = mask.band_mhz
        assert f"{lo:g}–{hi:g} MHz" in label and f"by {-margin:.1f} dB" in label
        assert not same_family(handle_rgb(entries[label]), to_rgb(CURVE_COLOURS[mask.parameter]))
    # the shades of the failures cover each failed mask's worst point, and no band of a passed mask alone
    ax = fig.axes[0]
    spans = [a.get_window_extent() for a in ax.patches if a.get_gid() == FAIL_GID]
    spans = [ax.transData.inverted().transform([[b.x0, b.y0], [b.x1, b.y1]])[:, 0] for b in spans]
    f = result.sparams.freq_mhz
    evaluator = MaskEvaluator(spec)
    for i, mask in enumerate(spec.masks):
        trace = db(result.sparams.s11[0] if mask.parameter == "S11" else result.sparams.s21[0])
        inside = evaluator.point_masks[i]
        beyond = evaluator.sign[i] * (trace - mask.level_db)
        worst = f[inside][np.argmax(beyond[inside])]
        covered = any(lo <= worst <= hi for lo, hi in spans)
        assert covered == (mask in failed), (mask.label, worst)


def test_a_one_point_stopband_violation_at_the_band_edge_is_visible():
    """Issue 37: an 8p4z stopband violation at the band edge was invisible. Here |S21| exceeds the
    −55 dB mask by 2 dB at the first grid point of the upper stopband only."""
    spec = resolve_spec("8p4z")
    sparams, stop, k = edge_violation(spec)
    report = MaskEvaluator(spec).evaluate(sparams)
    assert [bool(p) for p in report.passed[0]] == [i != stop for i in range(len(spec.masks))]
    fig = plot_response(spec, sparams, 0)
    fig.canvas.draw()
    labels = [label for label in legend_entries(fig) if label.startswith("failed")]
    assert labels == ["failed: S21 ≤ −55 dB\n@ 5050–5200 MHz, by 2.0 dB"]
    ax = fig.axes[0]
    f = sparams.freq_mhz[k]
    (span,) = [p for p in ax.patches if p.get_gid() == FAIL_GID]
    box = span.get_window_extent()
    lo, hi = ax.transData.inverted().transform([[box.x0, box.y0], [box.x1, box.y1]])[:, 0]
    assert lo <= f <= hi and hi - lo >= FAIL_MIN_WIDTH * np.ptp(sparams.freq_mhz) - 1e-9
    assert box.width >= 8 and box.height >= 0.9 * ax.get_window_extent().height  # a full-height strip, not a hairline
    marker = [line for line in ax.get_lines() if line.get_gid() == FAIL_GID and line.get_marker() in ("v", "^")]
    assert [(float(m.get_xdata()[0]), float(m.get_ydata()[0])) for m in marker] == [pytest.approx((f, -53.0))]
    assert any(t.get_gid() == FAIL_GID and "2.0 dB over" in t.get_text() for t in ax.texts)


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
    assert labels == ["S11", "S21", "S11 mask ≤ −20 dB", "S21 mask ≥ −1.5 dB", "S21 mask ≤ −35 dB", FAILED_PANEL_LABEL]
    for ax in panels:  # failure marks in the panels of a response that fails, none where it is tuned
        marks = [a for a in ax.get_children() if a.get_gid() == FAIL_GID]
        assert bool(marks) != ax.get_title().endswith("tuned"), ax.get_title()
    assert any(ax.get_title().endswith("tuned") for ax in panels) and not all(
        ax.get_title().endswith("tuned") for ax in panels
    )
    assert len({ax.get_ylim() for ax in panels}) == 1  # one scale for every panel
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legend = fig.legends[0].get_window_extent(renderer)
    assert not any(overlaps(legend, ax.get_window_extent(renderer)) for ax in panels)
    path = write_episode_figure(spec, records, tmp_path / "episodes.png", title="oracle")
    assert path.read_bytes()[:8] == PNG_MAGIC


# --- compare's figures -----------------------------------------------------------------------------

STEPS = [10_000 * i for i in range(1, 9)]


def small_comparison(baselines: bool) -> cmp.Comparison:
    """Two training groups that both end at 100 %, and (``baselines``) a random baseline at 0.1 %
    and an oracle at 100 %: lines that coincide with the curves' ends."""
    rates = {
        "sac/sb3-default": [0.1, 0.3, 0.6, 0.9, 1.0, 1.0, 1.0, 1.0],
        "dreamer/learned": [0.5, 0.9, 1, 1, 1, 1, 1, 1],
    }
    curves = pd.DataFrame(
        [
            {"group": g, "step": step, "mean": r, "low": max(0.0, r - 0.05), "high": min(1.0, r + 0.05), "seeds": 3}
            for g, rs in rates.items()
            for step, r in zip(STEPS, rs)
        ]
    )
    rows = [{"group": g, "kind": "training", "seeds": 3, "final_n": 3000, "final_success": 1.0} for g in rates]
    if baselines:
        rows += [
            {"group": "random/default", "kind": "baseline", "seeds": 1, "final_n": 20_000, "final_success": 0.001},
            {"group": "oracle/default", "kind": "baseline", "seeds": 1, "final_n": 200, "final_success": 1.0},
        ]
    return cmp.Comparison("6p2z", (0.9, 0.99), pd.DataFrame(rows), curves, "sac/sb3-default")


def drawn(fig):
    """Draw ``fig`` on an Agg canvas; returns (axes, RGB pixels [H, W, 3] in 0..1 inside the axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    ax = fig.axes[0]
    box = ax.get_window_extent()
    pixels = np.asarray(canvas.buffer_rgba())[..., :3] / 255.0
    height = pixels.shape[0]
    return ax, pixels[int(height - box.y1) + 2 : int(height - box.y0) - 2, int(box.x0) + 2 : int(box.x1) - 2]


def pixels_of(pixels, colour, tolerance=0.06) -> int:
    return int((np.abs(pixels - np.asarray(to_rgb(colour))).max(axis=-1) < tolerance).sum())


def test_curves_figure_draws_each_baseline_as_a_horizontal_line_over_the_curves():
    """Issue 37: the title promised baselines as horizontal lines that were not to be seen: drawn
    under the curves and bands, an oracle at 100 % or a random policy at 0 % vanished behind them."""
    comparison = small_comparison(baselines=True)
    ax, pixels = drawn(cmp.curves_figure(comparison))
    lines = {line.get_label(): line for line in ax.get_lines()}
    curves = [lines[f"{g} (3 seeds)"] for g in ("sac/sb3-default", "dreamer/learned")]
    top = max(a.get_zorder() for a in [*curves, *ax.collections])
    for label, percent in (
        ("random/default: 0.10 % of 20,000 filters", 0.1),
        ("oracle/default: 100.00 % of 200 filters", 100),
    ):
        line = lines[label]
        assert np.allclose(line.get_ydata(), percent) and list(line.get_xdata()) == [0, 1]  # across the axes
        assert line.get_zorder() > top and line.get_linestyle() not in ("-", "solid")
        assert pixels_of(pixels, line.get_color()) > 100, label  # to be seen, though a curve runs along it
    assert "baselines as horizontal lines" in ax.get_title()


def test_curves_figure_without_baselines_says_so():
    ax, _ = drawn(cmp.curves_figure(small_comparison(baselines=False)))
    assert "baselines as horizontal lines" not in ax.get_title() and "no baseline" in ax.get_title()
    assert not [line for line in ax.get_lines() if ": " in line.get_label()]


def test_profiles_figure_keeps_coinciding_profiles_apart():
    """Issue 37: in profiles.png one agent's line hid another's. Here both groups' profiles are the
    same (every seed above 98 %): each must still be seen, and told apart by more than colour."""
    comparison = small_comparison(baselines=False)
    fraction = np.where(np.asarray(cmp.PROFILE_TAUS) < 98.0, 1.0, 0.0)
    profiles = pd.concat(
        [
            pd.DataFrame(
                {
                    "group": g,
                    "seeds": 3,
                    "tau": cmp.PROFILE_TAUS,
                    "fraction": fraction,
                    "low": fraction,
                    "high": fraction,
                }
            )
            for g in ("sac/sb3-default", "dreamer/learned")
        ]
    )
    ax, pixels = drawn(cmp.profiles_figure(comparison, profiles))
    first, second = (line for line in ax.get_lines() if line.get_label().endswith("(3 seeds)"))
    assert first.get_color() != second.get_color() and first.get_linestyle() != second.get_linestyle()
    assert first.get_marker() not in ("", "None", None) and first.get_marker() != second.get_marker()
    taus = np.asarray(cmp.PROFILE_TAUS)
    marked = [set(taus[line.get_markevery()]) for line in (first, second)]
    assert marked[0] and marked[1] and not marked[0] & marked[1]  # the markers at other τ
    assert first.get_zorder() < second.get_zorder() and first.get_linewidth() > second.get_linewidth()
    for line in (first, second):
        assert pixels_of(pixels, line.get_color()) > 300, line.get_label()
