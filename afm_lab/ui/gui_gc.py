"""Python's cyclic garbage collector runs only in the GUI thread while the GUI lives.

The collector runs in whichever thread happens to allocate. When a worker thread (a
study, an acquisition) collects a cycle that holds Qt objects, shiboken destroys those
QObjects in the worker while the GUI thread, holding the GIL, destroys others: both wait
on Qt's and Python's locks and the application deadlocks (seen in CI when a numba
compile in a worker triggered a collection). pyqtgraph's ``GarbageCollector`` is the
documented remedy: automatic collection off, collection on a QTimer in the GUI thread.

A full (generation 2) collection walks every tracked object and holds the GIL the whole
time: about 250 ms with the main window open (150 000 objects: Qt wrappers, pyqtgraph
items, numpy/scipy modules), so the event loop and the Z loop thread stall. ``freeze()``
after start-up moves the long-lived objects to the permanent generation (``gc.freeze``):
later collections scan only what was allocated since (well under a millisecond).
"""

from __future__ import annotations

import gc

_collector = None

#: How often the GUI thread collects (seconds).
GUI_GC_INTERVAL_S = 1.0


def install() -> None:
    """Collect garbage only in the GUI thread from now on (idempotent; call from the GUI
    thread, after the QApplication exists)."""
    global _collector
    if _collector is None:
        from pyqtgraph.util.garbage_collector import GarbageCollector

        _collector = GarbageCollector(interval=GUI_GC_INTERVAL_S)


def freeze() -> None:
    """Collect now (GUI thread), then leave every object alive now out of all later
    collections (``gc.freeze``): call once the window is built. Objects created later
    are still collected; ``uninstall`` unfreezes."""
    gc.collect()
    gc.freeze()


def installed() -> bool:
    """True while the GUI-thread collector is active (automatic collection is off)."""
    return _collector is not None and not gc.isenabled()


def uninstall() -> None:
    """Collect everything now (in the calling thread: the GUI thread; frozen objects too)
    and give automatic collection back to Python."""
    global _collector
    if _collector is not None:
        _collector.timer.stop()
        _collector = None
    gc.unfreeze()
    gc.collect()
    gc.enable()
