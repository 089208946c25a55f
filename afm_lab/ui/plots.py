"""pyqtgraph helpers shared by the panels: colours, plot set-up for long records, strip
charts fed from a history snapshot."""

from __future__ import annotations

import weakref

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QEvent, QObject, QRectF, Qt, QTimer
from PySide6.QtWidgets import QGraphicsItem, QSizePolicy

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


#: Font size of a colour key in a plot title (pt).
KEY_FONT_PT = 8


def title_with_key(plot: pg.PlotWidget, title: str, key) -> None:
    """Title the plot with a colour key of its curves, ``key`` = ((name, colour index),
    ...): for plots whose curves fill the whole view, where a legend box would cover
    them."""
    names = ", ".join(f'<span style="color:{color(i)}">&#9644; {name}</span>' for name, i in key)
    # The key in a smaller font than the title, so both fit across a plot 1024 px screens leave.
    plot.setTitle(f'{title} <span style="font-size:{KEY_FONT_PT}pt">{names}</span>')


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


#: Most points handed to a plot item per curve (the envelope of 4096 bins: each bin's
#: maximum and minimum, a bin per pixel column of a plot as wide as a 4K screen, 3840
#: px). A longer curve is min/max decimated on the worker that produced it, so the GUI
#: thread sets small arrays only; twice the bins doubled the paint time of a record.
CURVE_POINTS = 8192


def decimate_minmax(x, y, max_points: int = CURVE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` points of the curve (x, y) for a plot: the curve itself
    when it is that short, else each run of consecutive points reduced to its first x
    (twice) with the run's maximum then minimum y (what peak downsampling draws). Runs
    on a worker (it reads every point)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = y.size
    if n <= max_points:
        return x, y
    bins = max(1, max_points // 2)
    per = int(np.ceil(n / bins))
    m = int(np.ceil(n / per))
    pad = m * per - n
    yp = np.concatenate([y, np.full(pad, y[-1])]) if pad else y  # repeating the last value keeps min/max
    yy = yp.reshape(m, per)
    out_y = np.empty(2 * m)
    out_y[0::2], out_y[1::2] = yy.max(axis=1), yy.min(axis=1)
    return np.repeat(x[::per], 2), out_y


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
    def of(cls, volts: np.ndarray, dt_s: float, bins: int = CURVE_POINTS // 2) -> "Overview":
        """The envelope of ``volts`` in at most ``bins`` bins (2 * bins points)."""
        return Envelope.of(volts, dt_s, max_points=2 * bins).overview


def _bin_points(per: int, hi: np.ndarray, lo: np.ndarray, b0: int, b1: int, dt_s: float):
    """Bins ``b0:b1`` of ``per`` samples as plot points: each bin's start time twice, its
    maximum then its minimum."""
    x = np.repeat(np.arange(b0, b1) * (per * dt_s), 2)
    y = np.empty(2 * (b1 - b0))
    y[0::2], y[1::2] = hi[b0:b1], lo[b0:b1]
    return x, y


class Envelope:
    """Min/max pyramid of a long uniformly sampled trace (``dt_s`` per sample), built on
    a worker: levels of bins of ``FACTOR``, ``FACTOR**2``, ... samples, each bin's
    maximum and minimum, up to the first level of at most ``max_points / 2`` bins (the
    ``overview``). ``span(i0, i1, max_points)`` then gives any section of the trace as
    at most ``max_points`` points (raw samples when they fit) by slicing the finest level
    that fits: the GUI thread's work is proportional to the points drawn, not to the
    record."""

    FACTOR = 4  # the level step (``of`` combines 4 bins element-wise)

    def __init__(self, volts: np.ndarray, dt_s: float, levels: list, overview: Overview) -> None:
        self.volts = volts
        self.dt_s = float(dt_s)
        #: (samples per bin, bin maxima, bin minima), finest first.
        self.levels = levels
        self.overview = overview

    @property
    def n_samples(self) -> int:
        return int(self.volts.size)

    @classmethod
    def of(cls, volts, dt_s: float, max_points: int = CURVE_POINTS) -> "Envelope":
        v = np.asarray(volts, dtype=float)
        n = v.size
        levels: list = []
        if n == 0:
            return cls(v, dt_s, levels, Overview(np.zeros(0), np.zeros(0), 0, dt_s))
        hi = lo = v
        per = 1
        while 2 * hi.size > max_points:
            f = cls.FACTOR
            pad = (-hi.size) % f
            if pad:  # repeating the last bin keeps every bin's min/max
                hi = np.concatenate([hi, np.full(pad, hi[-1])])
                lo = np.concatenate([lo, np.full(pad, lo[-1])])
            # element-wise over strided views: a reduction along an axis of 4 is ~20x slower
            hi = np.maximum(np.maximum(hi[0::4], hi[1::4]), np.maximum(hi[2::4], hi[3::4]))
            lo = np.minimum(np.minimum(lo[0::4], lo[1::4]), np.minimum(lo[2::4], lo[3::4]))
            per *= f
            levels.append((per, hi, lo))
        x, y = _bin_points(per, hi, lo, 0, hi.size, dt_s) if levels else (np.arange(n) * dt_s, v)
        return cls(v, dt_s, levels, Overview(x, y, n, dt_s))

    def level_for(self, n_samples: int, max_points: int = CURVE_POINTS) -> int:
        """Samples per point of the finest level showing ``n_samples`` samples in at most
        ``max_points`` points (1: raw samples)."""
        if n_samples <= max_points:
            return 1
        for per, _, _ in self.levels:
            if 2 * int(np.ceil(n_samples / per)) <= max_points:
                return per
        return self.levels[-1][0] if self.levels else 1

    def span(self, i0: int, i1: int, max_points: int = CURVE_POINTS, per: int | None = None):
        """Samples ``i0:i1`` as (time s, volts) of at most about ``max_points`` points
        (raw samples when they fit, else the min/max envelope of the finest level that
        fits; ``per`` forces a level)."""
        i0, i1 = max(0, int(i0)), min(self.n_samples, int(i1))
        if i1 <= i0:
            return np.zeros(0), np.zeros(0)
        per = self.level_for(i1 - i0, max_points) if per is None else per
        if per == 1:
            return np.arange(i0, i1) * self.dt_s, np.asarray(self.volts[i0:i1], dtype=float)
        for p, hi, lo in self.levels:
            if p == per:
                return _bin_points(p, hi, lo, i0 // p, min(hi.size, -(-i1 // p)), self.dt_s)
        raise ValueError(f"no level of {per} samples per bin")


class LongRecordCurve:
    """A multi-million-sample trace that stays smooth to zoom and pan.

    Wide views show the ``Overview`` envelope (a few thousand points); zoomed in, the
    visible span (with a margin for panning) from the finest level of the ``Envelope``
    that fits in ``CURVE_POINTS / 2`` points, or the raw samples once the span holds at
    most ``detail_samples / 2`` samples. Every update hands the plot at most
    ``max(CURVE_POINTS, detail_samples)`` points. Auto-range follows the whole record
    (the detail item ignores bounds).
    """

    def __init__(self, plot: pg.PlotWidget, i: int = 0, detail_samples: int = 65_536) -> None:
        configure_long_record(plot)
        self.plot = plot
        self.detail_samples = int(detail_samples)
        self.overview_item = plot.plot(pen=pen(i, 1.0), skipFiniteCheck=True, antialias=False)
        self.detail_item = pg.PlotDataItem(pen=pen(i, 1.0), skipFiniteCheck=True, antialias=False)
        self.detail_item.setDownsampling(auto=True, method="peak")
        self.detail_item.setClipToView(True)
        plot.addItem(self.detail_item, ignoreBounds=True)
        self._pen = pen(i, 1.0)
        self.envelope: Envelope | None = None
        self._shown: tuple[int, int, int] | None = None  # (samples per point, j0, j1)
        plot.getViewBox().sigXRangeChanged.connect(self._on_range)

    @property
    def overview(self) -> Overview | None:
        return None if self.envelope is None else self.envelope.overview

    @property
    def volts(self) -> np.ndarray | None:
        return None if self.envelope is None else self.envelope.volts

    def set_record(self, volts: np.ndarray, dt_s: float, envelope: Envelope | None = None) -> None:
        """Show a trace (time from 0 at ``dt_s`` per sample). Pass the ``envelope`` made on
        a worker: without it the GUI thread reads every sample."""
        self.envelope = envelope if envelope is not None else Envelope.of(volts, dt_s)
        self._shown = None
        self.detail_item.setData([], [])
        self.overview_item.setPen(self._pen)
        self.overview_item.setData(self.envelope.overview.x, self.envelope.overview.y)
        self.plot.enableAutoRange()
        self._on_range()

    def clear(self) -> None:
        self.envelope = None
        self._shown = None
        self.overview_item.setData([], [])
        self.detail_item.setData([], [])

    def drawn_points(self) -> int:
        """Points handed to the screen (overview or detail), for tests and benchmarks."""
        item = self.detail_item if self._shown is not None else self.overview_item
        x, _ = item.curve.getData()
        return 0 if x is None else int(len(x))

    def _on_range(self, *_args) -> None:
        env = self.envelope
        if env is None or env.n_samples == 0:
            return
        lo, hi = self.plot.getViewBox().viewRange()[0]
        dt = env.dt_s
        n = env.n_samples
        i0 = max(0, int(np.floor(lo / dt)) - 1)
        i1 = min(n, int(np.ceil(hi / dt)) + 2)
        if i1 <= i0:
            return
        span = i1 - i0
        per = 1 if 2 * span <= self.detail_samples else env.level_for(span, CURVE_POINTS // 2)
        coarsest = env.levels[-1][0] if env.levels else 1
        if per >= coarsest and per > 1:
            if self._shown is not None:  # zoomed out: the overview
                self._shown = None
                self.detail_item.setData([], [])
                self.overview_item.setPen(self._pen)
            return
        shown = self._shown
        if shown is not None and shown[0] == per and shown[1] <= i0 and i1 <= shown[2]:
            return  # panning inside the margin already drawn
        j0, j1 = max(0, i0 - span // 2), min(n, i1 + span // 2)
        self._shown = (per, j0, j1)
        self.detail_item.setData(*env.span(j0, j1, per=per))
        self.overview_item.setPen(None)


#: Bins of the per-cycle amplitude's mean +- sigma band (several pixels each on a full-HD
#: plot: the band reads as a band, not as a block of zigzags).
BAND_BINS = 200


def binned_mean_std(x, y, max_bins: int = BAND_BINS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin centre x, mean y, standard deviation y) of ``y`` in at most ``max_bins`` runs
    of consecutive points (every point its own bin, sigma 0, when there are fewer).
    Runs on a worker (it reads every point)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = y.size
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    bins = min(n, max(1, int(max_bins)))
    edges = np.linspace(0, n, bins + 1).astype(np.int64)
    counts = np.diff(edges)
    s = np.add.reduceat(y, edges[:-1])
    s2 = np.add.reduceat(y * y, edges[:-1])
    mean = s / counts
    std = np.sqrt(np.maximum(s2 / counts - mean * mean, 0.0))
    xc = np.add.reduceat(x, edges[:-1]) / counts
    return xc, mean, std


class MeanBand:
    """A binned mean line over a light mean +- sigma band (``binned_mean_std``'s output),
    colour ``i`` of the palette; ``set(x, mean, std)`` on the GUI thread sets small
    arrays only."""

    def __init__(self, plot: pg.PlotWidget, i: int = 0, name: str = "mean", band_name: str = "mean ± σ") -> None:
        c = pg.mkColor(color(i))
        self.upper = pg.PlotDataItem(pen=None)
        self.lower = pg.PlotDataItem(pen=None)
        self.band = pg.FillBetweenItem(self.upper, self.lower, brush=pg.mkBrush(c.red(), c.green(), c.blue(), 90))
        self.band.setZValue(-1)
        for item in (self.upper, self.lower, self.band):
            plot.addItem(item, ignoreBounds=item is self.band)  # the path's bounds hold the origin
        self.mean = plot.plot(pen=pen(i, 1.2), name=name)
        legend = plot.getPlotItem().legend
        if legend is not None:
            legend.addItem(self.band, band_name)

    def set(self, x, mean, std) -> None:
        x, mean, std = (np.asarray(a, dtype=float) for a in (x, mean, std))
        self.mean.setData(x, mean)
        self.upper.setData(x, mean + std)
        self.lower.setData(x, mean - std)


class SelectionRegion(pg.LinearRegionItem):
    """A vertical region that stays grabbable however narrow it is against the view (30
    drive cycles of a 4 M-sample record are 0.06 % of it): it is drawn, and takes drags,
    at least ``min_px`` pixels wide around its centre, while ``getRegion`` stays the
    true selection. A press inside it moves it; its edges, marked with arrow handles,
    resize it (grabbed just outside)."""

    def __init__(self, min_px: float = 14.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.min_px = float(min_px)
        for line, marker in zip(self.lines, ("|>", "<|")):
            line.addMarker(marker, position=0.95, size=10.0)
            # under the region: a press inside it moves the whole selection (a narrow
            # one's edges would take it and resize instead); each edge is still
            # grabbed just outside the region
            line.setFlag(QGraphicsItem.GraphicsItemFlag.ItemStacksBehindParent)

    def boundingRect(self):
        # a copy: the base class keeps the rect it returns as its cache
        br = QRectF(super().boundingRect())
        px = self.pixelWidth()
        want = self.min_px * px if px else 0.0
        if br.width() < want:
            centre = br.center().x()
            br.setLeft(centre - want / 2)
            br.setRight(centre + want / 2)
        return br

    def viewTransformChanged(self) -> None:
        # a zoom changes how many data units min_px is
        self.prepareGeometryChange()
        super().viewTransformChanged()



#: Time from one plot's paint to the next plot's release in a ``StaggeredRepaint`` (ms):
#: the event loop handles what came in (clicks, keys, timers) in between.
REPAINT_GAP_MS = 5
#: A released plot that has not painted after this long (ms; hidden, or a busy machine)
#: no longer holds the next one back.
REPAINT_WAIT_MS = 250


class StaggeredRepaint(QObject):
    """Repaints a group of plot widgets one at a time, each in a paint pass of its own.

    Why: Qt paints every widget of a window that changed in one pass. A new record
    changes the Acquisition panel's four plots together, and the pass took about 100 ms
    of the GUI thread's CPU (axes and curves, pyqtgraph), 250-550 ms of wall time beside
    the operator's load on the 2-core machine (``benchmarks/bench_realtime.py
    --diagnose``), with clicks, keys and STOP waiting meanwhile. ``stagger()`` holds the
    group's repaints (``setUpdatesEnabled(False)``) and lets them go one by one in the
    group's order: the next once the one before has painted and ``gap_ms`` passed
    without another paint of it (pyqtgraph paints a plot again when the first paint
    changed its range or axes), or after ``REPAINT_WAIT_MS`` when it does not paint.

    Only the painting waits: the data are set on the plot items at once (what a test or
    an export reads is there already). A held widget does not render in ``grab()``:
    ``release_held_repaints()`` first (the window's screenshot does).
    """

    def __init__(self, widgets, gap_ms: int = REPAINT_GAP_MS, parent: QObject | None = None) -> None:
        super().__init__(parent)
        _STAGGERED.add(self)
        self.widgets = list(widgets)
        self.gap_ms = int(gap_ms)
        self._held: list = []
        self._painting = None  # the released widget's viewport, until it paints
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._release_next)

    def stagger(self) -> None:
        """Hold every widget of the group, then release them one at a time, the first at
        the next turn of the event loop (call after changing what several plots show,
        and when the group comes into view: hidden, they were let go at once)."""
        self._stop_watching()
        held = []
        for w in self.widgets:
            try:
                if w not in self._held:
                    w.setUpdatesEnabled(False)
            except RuntimeError:  # its Qt side already deleted
                continue
            held.append(w)
        self._held = held
        self._timer.start(0)

    def held(self) -> list:
        """The widgets whose repaint is still held, next first."""
        return list(self._held)

    def release_all(self) -> None:
        """Let every held widget repaint now (all in the next pass)."""
        self._timer.stop()
        self._stop_watching()
        while self._held:
            _enable_updates(self._held.pop(0))

    def eventFilter(self, obj, event) -> bool:  # noqa: N802 - Qt's name
        if obj is self._painting and event.type() == QEvent.Type.Paint:
            # Seen as the paint begins. Armed from a posted call, so the gap starts after
            # this pass and after any repaint this paint asks for (posted during it).
            self._timer.stop()  # the fallback: it did paint
            QTimer.singleShot(0, self, lambda viewport=obj: self._arm(viewport))
        return False

    def _arm(self, viewport) -> None:
        if self._painting is viewport:  # not a call left over from a widget before
            self._timer.start(self.gap_ms)

    def _stop_watching(self) -> None:
        if self._painting is not None:
            try:
                self._painting.removeEventFilter(self)
            except RuntimeError:  # its Qt side already deleted
                pass
            self._painting = None

    def _release_next(self) -> None:
        self._stop_watching()
        if not self._held:
            return
        w = self._held.pop(0)
        if not _enable_updates(w):  # schedules its whole repaint
            self._timer.start(0)
            return
        if not self._held:
            return
        if w.isVisible():
            self._painting = w.viewport() if hasattr(w, "viewport") else w
            self._painting.installEventFilter(self)
            self._timer.start(REPAINT_WAIT_MS)
        else:
            self._timer.start(0)


#: Every live ``StaggeredRepaint`` (``release_held_repaints``).
_STAGGERED: "weakref.WeakSet[StaggeredRepaint]" = weakref.WeakSet()


def _enable_updates(w) -> bool:
    """``w.setUpdatesEnabled(True)``; False when its Qt side is already deleted."""
    try:
        w.setUpdatesEnabled(True)
        return True
    except RuntimeError:
        return False


def release_held_repaints() -> None:
    """Let every ``StaggeredRepaint`` group's held widgets repaint now (before rendering
    a window into an image: a held widget renders stale or blank)."""
    for group in list(_STAGGERED):
        try:
            group.release_all()
        except RuntimeError:  # its Qt side already deleted
            pass
