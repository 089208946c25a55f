"""What wrote a data file: afm_lab's version, the git commit and whether the tree was
modified, and the versions of Python and the numerical / driver packages.

``provenance()`` is stored in every run file and in the demo's ``summary.json``. The git
state is read with ``git rev-parse HEAD`` and ``git status --porcelain`` in afm_lab's
source tree, but only when that tree is itself the top of a git checkout (an installed
wheel in a ``site-packages`` that happens to lie inside some other repository gets
None, not that repository's commit). "Dirty" means tracked files differ from the commit
(staged or not); untracked files do not count, as in ``git describe --dirty``. Package
versions come from the installed distributions' metadata (nothing is imported, so a
driver package's import-time cost or failure never matters); a package that is not
installed is None. Everything is computed once per process (``functools.cache``): a
long GUI session reports the state it started with.
"""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import afm_lab

#: Distributions whose versions are recorded (numerical core, file format, drivers).
PACKAGES = ("numpy", "scipy", "numba", "h5py", "nifgen", "niscope", "nidaqmx", "pyvisa", "pyvisa-py")
#: Seconds allowed per git call (a hung network filesystem must not stall a run).
GIT_TIMEOUT_S = 5.0
#: The directory holding the ``afm_lab`` package (the repository top in a checkout).
SOURCE_ROOT = Path(afm_lab.__file__).resolve().parent.parent


def _git(repo: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                             timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):  # no git, or it hung
        return None
    return out.stdout if out.returncode == 0 else None


@functools.cache
def git_state(repo: str | Path | None = None) -> dict:
    """``{"commit": 40-hex str | None, "dirty": bool | None}`` of ``repo`` (default:
    afm_lab's source tree). Both None when ``repo`` is not the top of a git work tree or
    git is unavailable. Cached per process and path."""
    root = Path(repo).resolve() if repo is not None else SOURCE_ROOT
    top = _git(root, "rev-parse", "--show-toplevel")
    if top is None or Path(top.strip()).resolve() != root:
        return {"commit": None, "dirty": None}
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    return {"commit": commit.strip() if commit else None,
            "dirty": None if status is None else bool(status.strip())}


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution in ``names`` (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@functools.cache
def _provenance() -> tuple:
    git = git_state()
    return (afm_lab.__version__, git["commit"], git["dirty"], platform.python_version(),
            sys.implementation.name, tuple(package_versions().items()))


def provenance() -> dict:
    """JSON-able provenance of this process (a new dict each call, cached contents)::

        {"software_version": "0.1.0", "git_commit": "ab12..." | None,
         "git_dirty": False | None, "python": "3.11.9", "python_implementation": "cpython",
         "packages": {"numpy": "2.4.6", ..., "niscope": None}}
    """
    version, commit, dirty, py, impl, pkgs = _provenance()
    return {"software_version": version, "git_commit": commit, "git_dirty": dirty, "python": py,
            "python_implementation": impl, "packages": dict(pkgs)}
