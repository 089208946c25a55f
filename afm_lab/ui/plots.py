"""pyqtgraph helpers shared by the panels: colours, plot set-up for long records, strip
charts fed from a history snapshot."""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QSizePolicy

#: Colour cycle with good contrast on white (Tableau 10).
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
           "#7f7f7f", "#bcbd22")


def color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def pen(i: int, width: float = 1.5, style=Qt.SolidLine):
    return pg.mkPen(color(i), width=width, style=style)


def make_plot(parent=None, x_label: str = "", y_label: str = "", x_units: str | None = None,
              y_units: str | None = None, title: str | None = None, si_prefix: bool = True) -> pg.PlotWidget:
    """A white plot with a grid and axis labels. ``si_prefix`` False keeps raw numbers
    (normalized quantities must not be shown as 'x0.001')."""
    w = pg.PlotWidget(parent, title=title)
    w.showGrid(x=True, y=True, alpha=0.3)
    if x_label:
        w.setLabel("bottom", x_label, units=x_units)
    if y_label:
        w.setLabel("left", y_label, units=y_units)
    if not si_prefix:
        for axis in ("bottom", "left"):
            w.getAxis(axis).enableAutoSIPrefix(False)
    return w


#: Legend offsets by corner (pyqtgraph: negative = from the right / bottom edge).
LEGEND_CORNERS = {"top right": (-10, 10), "top left": (10, 10), "bottom right": (-10, -10), "bottom left": (10, -10)}


def add_legend(plot: pg.PlotWidget, corner: str = "top right"):
    """A legend on a half-transparent white box (readable over curves)."""
    return plot.addLegend(offset=LEGEND_CORNERS[corner], brush=pg.mkBrush(255, 255, 255, 210),
                          pen=pg.mkPen("#bbbbbb"))


def add_side_legend(plot: pg.PlotWidget):
    """A legend beside the plot's view box (right of it), so it never covers a curve
    however many there are; curves plotted with ``name=`` join it, as with
    ``addLegend``. It takes width only while it has entries."""
    item = plot.getPlotItem()
    legend = pg.LegendItem(offset=None, brush=pg.mkBrush(255, 255, 255, 0), pen=None)
    legend.setSizePolicy(QSizePolicy.Fixed, QSizePolicy.Fixed)  # its own height, at the top
    item.layout.addItem(legend, 2, 4)
    item.layout.setAlignment(legend, Qt.AlignTop | Qt.AlignLeft)
    item.legend = legend
    return legend


def title_with_key(plot: pg.PlotWidget, title: str, key) -> None:
    """Title the plot with a colour key of its curves, ``key`` = ((name, colour index),
    ...): for plots whose curves fill the whole view, where a legend box would cover
    them."""
    names = ", ".join(f'<span style="color:{color(i)}">&#9644; {name}</span>' for name, i in key)
    plot.setTitle(f"{title} {names}")


def configure_long_record(plot: pg.PlotWidget) -> None:
    """Settings that keep a multi-million-sample trace smooth to zoom and pan: peak
    downsampling to the screen resolution and drawing only what is in view."""
    item = plot.getPlotItem()
    item.setDownsampling(auto=True, mode="peak")
    item.setClipToView(True)


def curve_for_long_record(plot: pg.PlotWidget, i: int = 0, name: str | None = None) -> pg.PlotDataItem:
    """A curve item set up for long records (no symbols, no antialiasing, skip non-finite)."""
    return plot.plot(pen=pen(i, 1.0), name=name, skipFiniteCheck=True, antialias=False)


def set_curve(item: pg.PlotDataItem, x, y) -> None:
    """Update a curve with float arrays (empty arrays clear it)."""
    item.setData(np.asarray(x, dtype=float), np.asarray(y, dtype=float))


class Overview:
    """Min/max envelope of a long uniformly sampled trace: bin start times repeated
    twice and each bin's maximum then minimum (what peak downsampling draws). Build it
    with ``Overview.of`` on a worker thread; the GUI thread then never touches all the
    samples."""

    def __init__(self, x: np.ndarray, y: np.ndarray, n_samples: int, dt_s: float) -> None:
        self.x = x
        self.y = y
        self.n_samples = n_samples
        self.dt_s = dt_s

    @classmethod
    def of(cls, volts: np.ndarray, dt_s: float, bins: int = 8192) -> "Overview":
        v = np.asarray(volts, dtype=float)
        n = v.size
        if n == 0:
            return cls(np.zeros(0), np.zeros(0), 0, dt_s)
        per = max(1, int(np.ceil(n / bins)))
        m = n // per
        head = v[: m * per].reshape(m, per)
        hi, lo = head.max(axis=1), head.min(axis=1)
        starts = np.arange(m) * per
        if m * per < n:  # the last, shorter bin
            tail = v[m * per:]
            hi, lo = np.append(hi, tail.max()), np.append(lo, tail.min())
            starts = np.append(starts, m * per)
        x = np.repeat(starts * dt_s, 2)
        y = np.empty(2 * hi.size)
        y[0::2], y[1::2] = hi, lo
        return cls(x, y, n, dt_s)


class LongRecordCurve:
    """A multi-million-sample trace that stays smooth to zoom and pan.

    Wide views show the ``Overview`` envelope (a few thousand points); once the visible
    span holds at most ``detail_samples`` samples, the raw samples of that span are
    drawn on top (pyqtgraph's peak downsampling and clip-to-view then work on at most
    that many). Auto-range follows the whole record (the detail item ignores bounds).
    """

    def __init__(self, plot: pg.PlotWidget, i: int = 0, detail_samples: int = 400_000) -> None:
        configure_long_record(plot)
        self.plot = plot
        self.detail_samples = int(detail_samples)
        self.overview_item = plot.plot(pen=pen(i, 1.0), skipFiniteCheck=True, antialias=False)
        self.detail_item = pg.PlotDataItem(pen=pen(i, 1.0), skipFiniteCheck=True, antialias=False)
        self.detail_item.setDownsampling(auto=True, method="peak")
        self.detail_item.setClipToView(True)
        plot.addItem(self.detail_item, ignoreBounds=True)
        self._pen = pen(i, 1.0)
        self.volts: np.ndarray | None = None
        self.overview: Overview | None = None
        self._shown: tuple[int, int] | None = None
        plot.getViewBox().sigXRangeChanged.connect(self._on_range)

    def set_record(self, volts: np.ndarray, dt_s: float, overview: Overview | None = None) -> None:
        """Show a trace (time from 0 at ``dt_s`` per sample)."""
        self.volts = np.asarray(volts)
        self.overview = overview if overview is not None else Overview.of(self.volts, dt_s)
        self._shown = None
        self.detail_item.setData([], [])
        self.overview_item.setPen(self._pen)
        self.overview_item.setData(self.overview.x, self.overview.y)
        self.plot.enableAutoRange()
        self._on_range()

    def clear(self) -> None:
        self.volts = self.overview = None
        self._shown = None
        self.overview_item.setData([], [])
        self.detail_item.setData([], [])

    def drawn_points(self) -> int:
        """Points handed to the screen (overview or detail), for tests and benchmarks."""
        item = self.detail_item if self._shown is not None else self.overview_item
        x, _ = item.curve.getData()
        return 0 if x is None else int(len(x))

    def _on_range(self, *_args) -> None:
        if self.volts is None or self.overview is None or self.volts.size == 0:
            return
        lo, hi = self.plot.getViewBox().viewRange()[0]
        dt = self.overview.dt_s
        n = self.volts.size
        i0 = max(0, int(np.floor(lo / dt)) - 1)
        i1 = min(n, int(np.ceil(hi / dt)) + 2)
        if i1 - i0 <= self.detail_samples and i1 > i0:
            # Zoomed in: raw samples of the visible span (plus a margin for panning).
            span = i1 - i0
            j0, j1 = max(0, i0 - span // 2), min(n, i1 + span // 2)
            if self._shown is None or not (self._shown[0] <= i0 and i1 <= self._shown[1]) \
                    or (self._shown[1] - self._shown[0]) > 4 * span:
                self._shown = (j0, j1)
                self.detail_item.setData(np.arange(j0, j1) * dt, np.asarray(self.volts[j0:j1], dtype=float))
                self.overview_item.setPen(None)
        elif self._shown is not None:
            self._shown = None
            self.detail_item.setData([], [])
            self.overview_item.setPen(self._pen)
