"""Network-analyser style plots of filter responses, as the paper's Figure 1.

``20·log10|S11|`` (green) and ``20·log10|S21|`` (red) against frequency in MHz. Every mask is a
limit line at its level over its band, in black/grey (colours of their own, never a trace's), one
line style per kind (:data:`MASK_STYLES`: S11 return loss dashed, S21 insertion loss solid, S21
rejection dash-dotted), with a hatched strip on its forbidden side; masks lie under the traces so
a trace on its limit stays visible. A mask the response fails (:class:`~cftool.sim.masks.MaskEvaluator`'s
verdict, the environment's) is marked in :data:`FAIL_COLOUR`: the frequencies where the trace is on
the wrong side are shaded over the whole height (so a one-point violation at a band edge shows), the
area between trace and level is filled, that part of the limit line is redrawn, and a triangle marks
the worst point with the excess beside it (``1.6 dB over``; not in small panels). The legend names
the traces, the masks (``S21 mask ≤ −55 dB``) and each failure (``failed: S21 ≤ −55 dB`` /
``@ 5050–5200 MHz, by 1.6 dB``, two lines; in a figure of several panels one entry,
:data:`FAILED_PANEL_LABEL`); the y axis spans the data and every mask (:func:`response_limits`).

* :func:`plot_response` draws one instance into a new figure (or a given axes) and returns the figure.
* :func:`render_rgb` returns the same picture as an ``uint8 [H, W, 3]`` array (masks, no failure
  marks: its title says tuned or not); it keeps one figure per spec and only updates the curves, so
  an environment can call it every step (``render_mode="rgb_array"``); its y axis is fixed per spec
  (:func:`db_limits`).

Matplotlib is used through its object-oriented API with the Agg canvas (no pyplot, no GUI backend),
so plotting works headless and does not touch the global backend.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from cftool.sim.network import SParameters
from cftool.spec import FilterSpec, Mask

#: Colours of the paper's Figure 1.
CURVE_COLOURS = {"S11": "tab:green", "S21": "tab:red"}
#: Colour and line style of each mask kind, ``(parameter, bound)``: a black/grey family no trace uses.
MASK_STYLES = {
    ("S11", "<="): ("black", (0, (6, 2))),  # return loss: dashed
    ("S11", ">="): ("black", (0, (1, 1.5))),
    ("S21", ">="): ("black", "-"),  # insertion loss: solid
    ("S21", "<="): ("dimgrey", (0, (8, 2, 1.5, 2))),  # rejection: dash-dotted
}
#: Failed masks: shading, fill, limit line and worst-point marker, in a colour no trace or mask uses.
FAIL_COLOUR = "#d000d0"
#: The one legend label of the failure marks in a figure of several panels (``evaluate --figure``).
FAILED_PANEL_LABEL = "failed mask: shaded, ▼/▲ at the worst point"
#: Narrowest failure shade, as a fraction of the frequency axis (so a one-point violation shows).
FAIL_MIN_WIDTH = 0.015
#: Height (dB) of the hatched strip on a mask's forbidden side.
FORBIDDEN_STRIP_DB = 2.5
#: Artist gids, so a test (or a user) can find the masks and the failure marks in a figure.
MASK_GID, FAIL_GID = "mask", "failed"
#: Size of :func:`render_rgb` images: inches and dpi (640 × 400 pixels).
RENDER_SIZE_IN = (6.4, 4.0)
RENDER_DPI = 100
#: :func:`response_limits`: dB of room below the lowest of data and masks, and how far below the
#: deepest mask a null (a transmission zero, −100 dB and lower) may pull the axis.
MARGIN_DB = 5.0
NULL_DEPTH_DB = 60.0


def db_limits(spec: FilterSpec) -> tuple[float, float]:
    """Fixed y-range (dB) for a spec: 25 dB below its deepest mask, rounded to 10 dB, up to +2 dB
    (the figure :func:`render_rgb` redraws, whose axes do not change)."""
    lowest = min(m.level_db for m in spec.masks)
    return float(10.0 * np.floor((lowest - 25.0) / 10.0)), 2.0


def response_limits(spec: FilterSpec, *traces_db: np.ndarray) -> tuple[float, float]:
    """The y-range (dB) that shows ``traces_db`` and every mask of ``spec``: from
    :data:`MARGIN_DB` below the lowest of both, rounded down to 10 dB (but at most
    :data:`NULL_DEPTH_DB` below the deepest mask, so one deep null does not squash the rest), to
    2 dB above 0 dB or above the highest value."""
    lowest_mask = min(m.level_db for m in spec.masks)
    highest_mask = max(m.level_db for m in spec.masks)
    values = np.concatenate([np.ravel(t) for t in traces_db]) if traces_db else np.array([lowest_mask])
    values = values[np.isfinite(values)]
    data_low = float(values.min()) if values.size else lowest_mask
    data_high = float(values.max()) if values.size else 0.0
    low = max(min(data_low, lowest_mask) - MARGIN_DB, lowest_mask - NULL_DEPTH_DB)
    high = max(0.0, data_high, highest_mask) + 2.0
    return float(10.0 * np.floor(low / 10.0)), float(np.ceil(high))


def mask_style(mask) -> tuple[str, object]:
    """(colour, matplotlib line style) of ``mask``'s limit line (:data:`MASK_STYLES`)."""
    return MASK_STYLES[(mask.parameter, mask.bound)]


def mask_legend_label(mask) -> str:
    """``S21 mask ≤ −55 dB``: one legend entry for every mask of that parameter, bound and level."""
    return f"{mask.parameter} mask {_bound(mask)} {mask.level_db:g} dB".replace("-", "−")


def failure_legend_label(failure: "MaskFailure") -> str:
    """``failed: S21 ≤ −55 dB`` and ``@ 5050–5200 MHz, by 1.6 dB`` (two lines): the mask and its
    worst excess."""
    mask = failure.mask
    lo, hi = mask.band_mhz
    text = f"failed: {mask.parameter} {_bound(mask)} {mask.level_db:g} dB\n@ {lo:g}–{hi:g} MHz"
    return f"{text}, by {failure.excess_db:.1f} dB".replace("-", "−")


def _bound(mask) -> str:
    return {"<=": "≤", ">=": "≥"}.get(mask.bound, mask.bound)


def _db(values: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.maximum(np.abs(values), 1e-15))


@dataclass(frozen=True)
class MaskFailure:
    """A mask instance ``index`` of a response fails: ``violating`` (bool ``[F]``) marks the grid
    points of its band on the wrong side of its level, ``excess_db`` (> 0) is the worst distance
    to it, at ``worst_mhz``."""

    mask: Mask
    violating: np.ndarray
    excess_db: float
    worst_mhz: float


def mask_failures(spec: FilterSpec, sparams: SParameters, index: int = 0) -> list[MaskFailure]:
    """The masks instance ``index`` of ``sparams`` fails, in spec order. Pass or fail is
    :class:`~cftool.sim.masks.MaskEvaluator`'s verdict (the environment's and ``simulate``'s); the
    violating points are those of the mask's band beyond its level (at least its worst point)."""
    from cftool.sim.masks import MaskEvaluator

    evaluator = MaskEvaluator(spec)
    report = evaluator.evaluate(sparams[index])
    traces = {"S11": _db(sparams.s11[index]), "S21": _db(sparams.s21[index])}
    failures = []
    for i, mask in enumerate(spec.masks):
        if report.passed[0, i]:
            continue
        inside = evaluator.point_masks[i]
        beyond = np.where(inside, evaluator.sign[i] * (traces[mask.parameter] - mask.level_db), -np.inf)
        worst = int(np.argmax(beyond))
        violating = beyond > 0.0
        violating[worst] = True
        failures.append(MaskFailure(mask, violating, float(-report.margin_db[0, i]), float(sparams.freq_mhz[worst])))
    return failures


def _draw_masks(ax, spec: FilterSpec) -> None:
    """Each mask as a limit line in its :func:`mask_style` (legend: once per :func:`mask_legend_label`)
    with a hatched strip of :data:`FORBIDDEN_STRIP_DB` on its forbidden side, all under the traces."""
    labelled: set[str] = set()
    for mask in spec.masks:
        lo, hi = mask.band_mhz
        colour, style = mask_style(mask)
        label = mask_legend_label(mask)
        shown = None if label in labelled else label  # one legend entry per parameter, bound and level
        labelled.add(label)
        ax.plot([lo, hi], [mask.level_db] * 2, color=colour, ls=style, lw=2.0, zorder=2.2, label=shown, gid=MASK_GID)
        beyond = mask.level_db + (FORBIDDEN_STRIP_DB if mask.bound == "<=" else -FORBIDDEN_STRIP_DB)
        ax.fill_between(
            [lo, hi],
            mask.level_db,
            beyond,
            facecolor="none",
            edgecolor=colour,
            hatch="////",
            lw=0,
            alpha=0.35,
            zorder=2.1,
        )


def _draw_failures(ax, spec: FilterSpec, sparams: SParameters, index: int, label: str | None = None) -> None:
    """Mark every failed mask (:func:`mask_failures`) in :data:`FAIL_COLOUR`: a full-height shade
    over each run of violating points (half a grid step beyond them, at least :data:`FAIL_MIN_WIDTH`
    of the axis), the area between trace and level, the limit line over the run, and a triangle at
    the worst point; legend: :func:`failure_legend_label` and the excess in dB beside the triangle,
    or ``label`` for every failure and no text (a figure of several panels)."""
    from matplotlib.colors import to_rgb

    f = sparams.freq_mhz
    pad = max(0.5 * float(np.median(np.diff(f))) if f.size > 1 else 0.5, 0.5 * FAIL_MIN_WIDTH * float(np.ptp(f)))
    traces = {"S11": _db(sparams.s11[index]), "S21": _db(sparams.s21[index])}
    for failure in mask_failures(spec, sparams, index):
        mask, trace = failure.mask, traces[failure.mask.parameter]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], failure.violating.astype(np.int8), [0]])))
        for first, stop in zip(edges[::2], edges[1::2]):  # runs [first, stop) of violating points
            lo, hi = f[first] - pad, f[stop - 1] + pad
            ax.axvspan(lo, hi, color=FAIL_COLOUR, alpha=0.12, lw=0, zorder=0.5, gid=FAIL_GID)
            lo, hi = max(lo, mask.band_mhz[0]), min(hi, mask.band_mhz[1])
            ax.plot([lo, hi], [mask.level_db] * 2, color=FAIL_COLOUR, lw=3.0, zorder=2.4, gid=FAIL_GID)
        rgb = to_rgb(FAIL_COLOUR)
        fill = ax.fill_between(f, trace, mask.level_db, where=failure.violating, fc=(*rgb, 0.2), ec=(*rgb, 0.6))
        fill.set(hatch="//", lw=0, zorder=2.0, gid=FAIL_GID, label=label or failure_legend_label(failure))
        worst = int(np.argmin(np.abs(f - failure.worst_mhz)))
        upper = mask.bound == "<="
        ax.plot(  # pointing from the trace towards the allowed side
            f[worst], trace[worst], "v" if upper else "^", ms=8, color=FAIL_COLOUR, mec="black", mew=0.6, zorder=4
        )[0].set_gid(FAIL_GID)
        if label is None:  # one plot: the excess beside the worst point (too crowded in small panels)
            _annotate_excess(ax, f[worst], trace[worst], failure.excess_db, upper)


def _annotate_excess(ax, x: float, y: float, excess_db: float, upper: bool) -> None:
    """``1.6 dB over`` (``under`` for a ≥ mask) next to the worst point (``x`` MHz, ``y`` dB), on the
    side towards the middle of the axes, in :data:`FAIL_COLOUR` on a white backing."""
    low, high = ax.get_ylim()
    left, right = ax.get_xlim()
    above, on_right = y < 0.5 * (low + high), x > 0.5 * (left + right)
    ax.annotate(
        f"{excess_db:.1f} dB {'over' if upper else 'under'}",
        (x, y),
        xytext=(-7 if on_right else 7, 7 if above else -7),
        textcoords="offset points",
        ha="right" if on_right else "left",
        va="bottom" if above else "top",
        fontsize="small",
        fontweight="bold",
        color=FAIL_COLOUR,
        bbox={"fc": "white", "ec": "none", "alpha": 0.75, "pad": 1.0},
        zorder=5,
        gid=FAIL_GID,
    )


def _draw(ax, spec, sparams, index, title, ylim=None, legend=False, failures=True, fail_label: str | None = None):
    """Draw curves (zorder 3), masks under them, failure marks (``failures``; legend label
    ``fail_label``, default one per failure) and decorations into ``ax``; ``ylim`` (dB) defaults to
    :func:`response_limits` of the curves; ``legend`` puts the legend inside the axes (the env
    render). Returns the (S11, S21) line artists."""
    f = sparams.freq_mhz
    s11_db, s21_db = _db(sparams.s11[index]), _db(sparams.s21[index])
    (l11,) = ax.plot(f, s11_db, color=CURVE_COLOURS["S11"], lw=1.6, zorder=3, label="S11")
    (l21,) = ax.plot(f, s21_db, color=CURVE_COLOURS["S21"], lw=1.6, zorder=3, label="S21")
    _draw_masks(ax, spec)
    ax.set_xlim(float(f[0]), float(f[-1]))
    ax.set_ylim(*(ylim if ylim is not None else response_limits(spec, s11_db, s21_db)))
    if failures:
        _draw_failures(ax, spec, sparams, index, fail_label)
    ax.set_xlabel("Frequency (MHz)")
    ax.set_ylabel("S-parameter (dB)")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(loc="lower right", fontsize="small")
    ax.set_title(title if title is not None else spec.name)
    return l11, l21


def plot_response(
    spec: FilterSpec,
    sparams: SParameters,
    index: int = 0,
    ax=None,
    title: str | None = None,
    ylim=None,
    fail_label: str | None = None,
):
    """Plot instance ``index`` of ``sparams`` with the spec's masks and its failed masks marked
    (module docstring); returns the matplotlib figure.

    With ``ax=None`` a new :class:`matplotlib.figure.Figure` with an Agg canvas is created, its legend
    to the right of the axes, clear of the curves (save it with ``fig.savefig(path)``); otherwise the
    curves go into ``ax`` without a legend (:func:`add_legend` adds one for a figure of several
    panels) and ``ax.figure`` is returned. ``ylim`` (dB): default :func:`response_limits`.
    ``fail_label``: one legend label for every failure (default: :func:`failure_legend_label` each).
    """
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(9.0, 5.0), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        _draw(ax, spec, sparams, index, title, ylim, fail_label=fail_label)
        add_legend(fig, ax, loc="outside right upper")
        return fig
    _draw(ax, spec, sparams, index, title, ylim, fail_label=fail_label)
    return ax.figure


def add_legend(fig, axes, loc: str = "outside upper center", ncols: int | None = None):
    """One legend for ``fig`` outside its axes (a constrained layout makes room), with the entries of
    ``axes`` (one or several; each label once, the first axes' first): traces, masks, failures.
    ``loc``: matplotlib's ``outside …`` locations; ``ncols``: default 1 (all in one row when given
    as 0)."""
    entries: dict[str, object] = {}
    for ax in [axes] if hasattr(axes, "get_legend_handles_labels") else axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    ncols = 1 if ncols is None else (ncols or max(1, len(entries)))
    return fig.legend(list(entries.values()), list(entries), loc=loc, ncols=ncols, fontsize="small", frameon=False)


class _Renderer:
    """One cached figure for a spec, drawn by blitting.

    The static parts (axes, grid, masks, legend, and the title in its two states) are rendered once
    into background buffers; each frame restores a background and draws only the two curves (over
    the masks) and the legend over them.
    """

    def __init__(self, spec: FilterSpec, sparams: SParameters, index: int):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=RENDER_SIZE_IN, dpi=RENDER_DPI, layout="constrained")
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot()
        self.freq = np.array(sparams.freq_hz, copy=True)
        self.l11, self.l21 = _draw(
            self.ax, spec, sparams, index, spec.name, ylim=db_limits(spec), legend=True, failures=False
        )
        self.overlay = [self.ax.get_legend()]  # drawn over the curves; the masks lie under them
        self.canvas.draw()
        self.fig.set_layout_engine("none")  # freeze the layout computed above
        for artist in (self.l11, self.l21, *self.overlay):
            artist.set_animated(True)
        self.backgrounds = {}
        for tuned in (False, True):
            self.ax.set_title(f"{spec.name} — {'tuned' if tuned else 'not tuned'}")
            self.canvas.draw()
            self.backgrounds[tuned] = self.canvas.copy_from_bbox(self.fig.bbox)
        from cftool.sim.masks import MaskEvaluator

        self.evaluator = MaskEvaluator(spec)
        self.lock = threading.Lock()

    def render(self, spec: FilterSpec, sparams: SParameters, index: int) -> np.ndarray:
        tuned = bool(self.evaluator.evaluate(sparams[index]).tuned[0])
        with self.lock:
            self.canvas.restore_region(self.backgrounds[tuned])
            self.l11.set_ydata(_db(sparams.s11[index]))
            self.l21.set_ydata(_db(sparams.s21[index]))
            for artist in (self.l11, self.l21, *self.overlay):
                self.ax.draw_artist(artist)
            return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


_RENDERERS: dict[tuple, _Renderer] = {}
_RENDERERS_LOCK = threading.Lock()


def render_rgb(spec: FilterSpec, sparams: SParameters, index: int = 0) -> np.ndarray:
    """Instance ``index`` as an RGB image ``uint8 [H, W, 3]`` (640 × 400 by default; fast on repeat calls).

    The figure of each spec is built once and reused; later calls only replace the two curves.
    """
    key = (spec.name, spec.grid, spec.passband, spec.masks, len(sparams.freq_hz))
    with _RENDERERS_LOCK:
        renderer = _RENDERERS.get(key)
        if renderer is None or not np.array_equal(renderer.freq, sparams.freq_hz):
            renderer = _RENDERERS[key] = _Renderer(spec, sparams, index)
    return renderer.render(spec, sparams, index)
