"""Network-analyser style plots of filter responses, as the paper's Figure 1.

``20·log10|S11|`` (green) and ``20·log10|S21|`` (red) against frequency in MHz, with every mask drawn
as a thick horizontal bar at its level over its band, in the colour of the trace it bounds (a darker
shade of it): the S11 return-loss mask in green, the S21 insertion-loss and rejection masks in red.
The legend names the traces and the masks (``S21 mask ≤ −55 dB``); the y axis spans the data and
every mask (:func:`response_limits`).

* :func:`plot_response` draws one instance into a new figure (or a given axes) and returns the figure.
* :func:`render_rgb` returns the same picture as an ``uint8 [H, W, 3]`` array; it keeps one figure per
  spec and only updates the curves, so an environment can call it every step
  (``render_mode="rgb_array"``); its y axis is fixed per spec (:func:`db_limits`).

Matplotlib is used through its object-oriented API with the Agg canvas (no pyplot, no GUI backend),
so plotting works headless and does not touch the global backend.
"""

from __future__ import annotations

import threading

import numpy as np

from cftool.sim.network import SParameters
from cftool.spec import FilterSpec

#: Colours of the paper's Figure 1.
CURVE_COLOURS = {"S11": "tab:green", "S21": "tab:red"}
#: Each mask in a darker shade of the colour of the trace it bounds.
MASK_COLOURS = {"S11": "darkgreen", "S21": "darkred"}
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


def _mask_colour(mask) -> str:
    return MASK_COLOURS["S11" if mask.parameter == "S11" else "S21"]


def mask_legend_label(mask) -> str:
    """``S21 mask ≤ −55 dB``: one legend entry for every mask of that parameter, bound and level."""
    bound = {"<=": "≤", ">=": "≥"}.get(mask.bound, mask.bound)
    return f"{mask.parameter} mask {bound} {mask.level_db:g} dB".replace("-", "−")


def _db(values: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.maximum(np.abs(values), 1e-15))


def _draw(ax, spec: FilterSpec, sparams: SParameters, index: int, title: str | None, ylim=None, legend: bool = False):
    """Draw curves, masks (labelled once per :func:`mask_legend_label`) and decorations into ``ax``;
    ``ylim`` (dB) defaults to :func:`response_limits` of the curves; ``legend`` puts the legend
    inside the axes (the env render). Returns the (S11, S21) line artists."""
    f = sparams.freq_mhz
    s11_db, s21_db = _db(sparams.s11[index]), _db(sparams.s21[index])
    (l11,) = ax.plot(f, s11_db, color=CURVE_COLOURS["S11"], lw=1.6, label="S11")
    (l21,) = ax.plot(f, s21_db, color=CURVE_COLOURS["S21"], lw=1.6, label="S21")
    labelled: set[str] = set()
    for mask in spec.masks:
        lo, hi = mask.band_mhz
        label = mask_legend_label(mask)
        shown = None if label in labelled else label  # one legend entry per parameter, bound and level
        ax.hlines(mask.level_db, lo, hi, colors=_mask_colour(mask), lw=3.0, zorder=3, label=shown)
        labelled.add(label)
    ax.set_xlim(float(f[0]), float(f[-1]))
    ax.set_ylim(*(ylim if ylim is not None else response_limits(spec, s11_db, s21_db)))
    ax.set_xlabel("Frequency (MHz)")
    ax.set_ylabel("S-parameter (dB)")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(loc="lower right", fontsize="small")
    ax.set_title(title if title is not None else spec.name)
    return l11, l21


def plot_response(spec: FilterSpec, sparams: SParameters, index: int = 0, ax=None, title: str | None = None, ylim=None):
    """Plot instance ``index`` of ``sparams`` with the spec's masks; returns the matplotlib figure.

    With ``ax=None`` a new :class:`matplotlib.figure.Figure` with an Agg canvas is created, its legend
    to the right of the axes, clear of the curves (save it with ``fig.savefig(path)``); otherwise the
    curves go into ``ax`` without a legend (:func:`add_legend` adds one for a figure of several
    panels) and ``ax.figure`` is returned. ``ylim`` (dB): default :func:`response_limits`.
    """
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(9.0, 5.0), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        _draw(ax, spec, sparams, index, title, ylim)
        add_legend(fig, ax, loc="outside right upper")
        return fig
    _draw(ax, spec, sparams, index, title, ylim)
    return ax.figure


def add_legend(fig, ax, loc: str = "outside upper center", ncols: int = 1):
    """One legend for ``fig`` outside its axes (a constrained layout makes room), with the entries of
    ``ax``: traces and masks. ``loc``: matplotlib's ``outside …`` locations."""
    handles, labels = ax.get_legend_handles_labels()
    return fig.legend(handles, labels, loc=loc, ncols=ncols, fontsize="small", frameon=False)


class _Renderer:
    """One cached figure for a spec, drawn by blitting.

    The static parts (axes, grid, masks, legend, and the title in its two states) are rendered once
    into background buffers; each frame restores a background and draws only the two curves and the
    mask bars over them.
    """

    def __init__(self, spec: FilterSpec, sparams: SParameters, index: int):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=RENDER_SIZE_IN, dpi=RENDER_DPI, layout="constrained")
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot()
        self.freq = np.array(sparams.freq_hz, copy=True)
        self.l11, self.l21 = _draw(self.ax, spec, sparams, index, spec.name, ylim=db_limits(spec), legend=True)
        self.overlay = [*self.ax.collections, self.ax.get_legend()]  # drawn over the curves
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
