"""pyqtgraph helpers shared by the panels: colours, plot set-up for long records, strip
charts fed from a history snapshot."""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt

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


def add_legend(plot: pg.PlotWidget, top_right: bool = True):
    """A legend on a half-transparent white box (readable over curves)."""
    return plot.addLegend(offset=(-10, 10) if top_right else (10, 10), brush=pg.mkBrush(255, 255, 255, 210),
                          pen=pg.mkPen("#bbbbbb"))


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
