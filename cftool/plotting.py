"""Network-analyser style plots of filter responses, as the paper's Figure 1.

``20·log10|S11|`` (green) and ``20·log10|S21|`` (red) against frequency in MHz, with every mask drawn
as a horizontal bar at its level over its band: the S11 passband mask in red, the S21 passband
(insertion loss) mask in black, the S21 stopband (rejection) masks in blue.

* :func:`plot_response` draws one instance into a new figure (or a given axes) and returns the figure.
* :func:`render_rgb` returns the same picture as an ``uint8 [H, W, 3]`` array; it keeps one figure per
  spec and only updates the curves, so an environment can call it every step
  (``render_mode="rgb_array"``).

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
MASK_COLOURS = {"S11": "red", "S21_pass": "black", "S21_stop": "blue"}
#: Size of :func:`render_rgb` images: inches and dpi (640 × 400 pixels).
RENDER_SIZE_IN = (6.4, 4.0)
RENDER_DPI = 100


def db_limits(spec: FilterSpec) -> tuple[float, float]:
    """Fixed y-range (dB) for a spec: 25 dB below its deepest mask, rounded to 10 dB, up to +2 dB."""
    lowest = min(m.level_db for m in spec.masks)
    return float(10.0 * np.floor((lowest - 25.0) / 10.0)), 2.0


def _mask_colour(spec: FilterSpec, mask) -> str:
    if mask.parameter == "S11":
        return MASK_COLOURS["S11"]
    lo, hi = mask.band_mhz
    in_passband = lo < spec.passband.stop_mhz and hi > spec.passband.start_mhz
    return MASK_COLOURS["S21_pass" if in_passband else "S21_stop"]


def _db(values: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.maximum(np.abs(values), 1e-15))


def _draw(ax, spec: FilterSpec, sparams: SParameters, index: int, title: str | None):
    """Draw curves, masks and decorations into ``ax``; returns the (S11, S21) line artists."""
    f = sparams.freq_mhz
    (l11,) = ax.plot(f, _db(sparams.s11[index]), color=CURVE_COLOURS["S11"], lw=1.6, label="S11")
    (l21,) = ax.plot(f, _db(sparams.s21[index]), color=CURVE_COLOURS["S21"], lw=1.6, label="S21")
    for mask in spec.masks:
        lo, hi = mask.band_mhz
        ax.hlines(mask.level_db, lo, hi, colors=_mask_colour(spec, mask), lw=2.5, zorder=3)
    ax.set_xlim(float(f[0]), float(f[-1]))
    ax.set_ylim(*db_limits(spec))
    ax.set_xlabel("Frequency (MHz)")
    ax.set_ylabel("S-parameter (dB)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    ax.set_title(title if title is not None else spec.name)
    return l11, l21


def plot_response(spec: FilterSpec, sparams: SParameters, index: int = 0, ax=None, title: str | None = None):
    """Plot instance ``index`` of ``sparams`` with the spec's masks; returns the matplotlib figure.

    With ``ax=None`` a new :class:`matplotlib.figure.Figure` with an Agg canvas is created (save it with
    ``fig.savefig(path)``); otherwise the curves go into ``ax`` and ``ax.figure`` is returned.
    """
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(8.0, 5.0), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
    _draw(ax, spec, sparams, index, title)
    return ax.figure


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
        self.l11, self.l21 = _draw(self.ax, spec, sparams, index, spec.name)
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
