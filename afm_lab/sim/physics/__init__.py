"""The physics of the driven cantilever: model and parameters, tip-sample forces, the
compiled kernels, steady state, sweeps, sensitivity, studies and the thesis's figures.
Imports nothing from the plant or the emulators.

The kernels are compiled with numba's on-disk cache, which needs a writable folder: the
package's ``__pycache__`` or the user's cache folder. When neither is writable (a
read-only install for a user without a home) and ``NUMBA_CACHE_DIR`` is not set, the
cache goes to a folder under the temporary folder instead (``numba_cache_fallback``);
numba would otherwise refuse to import the kernels ("no locator available")."""

from __future__ import annotations

import os
import sys
import tempfile


def _writable_folder(path: str) -> bool:
    """True when ``path`` is (or can be made) a folder a file can be created in; numba
    checks its cache folders the same way."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except (OSError, ValueError):
        return False
    return True


def _user_cache_folder() -> str:
    """numba's per-user cache folder (its ``appdirs.user_cache_dir("numba")``)."""
    if sys.platform.startswith("win"):
        return os.path.join(os.environ.get("LOCALAPPDATA") or os.path.expanduser("~"), "numba", "numba", "Cache")
    if sys.platform == "darwin":
        return os.path.expanduser("~/Library/Caches/numba")
    return os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "numba")


def numba_cache_fallback() -> str | None:
    """Point numba's cache at ``<tempdir>/afm_lab-numba-cache-<uid>`` when
    ``NUMBA_CACHE_DIR`` is unset and neither this package's ``__pycache__`` nor the user
    cache folder is writable. Returns the folder set, or None when nothing was changed.
    Called once, before the kernels import numba."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    here = os.path.dirname(os.path.abspath(__file__))
    if _writable_folder(os.path.join(here, "__pycache__")) or _writable_folder(_user_cache_folder()):
        return None
    uid = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    folder = os.path.join(tempfile.gettempdir(), f"afm_lab-numba-cache-{uid}")
    os.environ["NUMBA_CACHE_DIR"] = folder
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba was imported first (read its environment already)
        config.CACHE_DIR = folder  # type: ignore[attr-defined]
    return folder


numba_cache_fallback()
