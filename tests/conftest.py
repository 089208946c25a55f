"""Test set-up shared by every test module.

Qt runs offscreen (no display in CI); every random number is seeded by the tests.
"""

import atexit
import gc
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")
# Simulated imaging caches its response surfaces on disk: the suite keeps its own cache
# (computed once per run, shared with the CLI subprocesses), never the user's.
os.environ["AFM_LAB_CACHE_DIR"] = tempfile.mkdtemp(prefix="afm_lab-test-cache-")
atexit.register(shutil.rmtree, os.environ["AFM_LAB_CACHE_DIR"], True)



@pytest.fixture(autouse=True)
def _collect_qt_garbage_in_the_main_thread(request):
    """GUI tests: no automatic garbage collection while workers run (the main window
    installs the GUI-thread collector, see afm_lab/ui/gui_gc.py); afterwards collect in
    the main thread, once qtbot has closed the widgets, and re-enable it."""
    if "qtbot" not in request.fixturenames:
        yield
        return
    gc.disable()
    yield
    from afm_lab.ui import gui_gc

    gui_gc.uninstall()


@pytest.fixture(scope="module")
def rm():
    """A pyvisa-py resource manager (the VISA tests' client side)."""
    import pyvisa

    manager = pyvisa.ResourceManager("@py")
    yield manager
    manager.close()


@pytest.fixture
def servers():
    """The virtual AFM's AWG, scope and DAQ served on ephemeral loopback ports (a module
    that needs other settings defines its own ``servers``)."""
    from afm_lab.sim.emulators.server import SimInstrumentServers

    srv = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0).start()
    try:
        yield srv
    finally:
        srv.stop()
