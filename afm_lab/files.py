"""Every file afm_lab writes goes through here: new names only, atomic, one writer per folder.

The promises (``docs/architecture.md``, "Files"):

* **Nothing is written over an existing file** unless the caller passes
  ``overwrite=True`` (the CLI's ``--overwrite``): ``OutputError`` names the field and path.
* **No half file under a final name**: the content goes to a hidden temporary name in
  the same folder (``.<name>.<hex>.part``), is flushed and fsynced, and only then gets its
  final name (``os.link``, which refuses an existing name, or ``os.replace`` when
  overwriting); the folder is fsynced too. A failure (disk full, a kill) leaves at most
  the temporary file, which ``stale_parts`` lists and ``afm-lab runs recover`` cleans.
* **One writer per output folder**: ``FolderLock`` claims a folder with an OS file lock
  on ``.afm_lab.lock`` (released by the OS when the process dies, so a kill -9 leaves no
  stale claim); a second writer gets ``FolderBusy`` naming the holder.

Paths are checked before any work starts (``check_new_file``, ``check_output_folder``)
so a long run does not fail at its end on a read-only or missing folder.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import IO, Any, Callable

from afm_lab.errors import InputError, InstrumentBusy

#: Suffix of the hidden temporary files (``.<final name>.<8 hex>.part``).
PART_SUFFIX = ".part"
#: Name of the lock file ``FolderLock`` keeps in a claimed folder.
LOCK_NAME = ".afm_lab.lock"


class OutputError(InputError):
    """An output path cannot be written: it exists (and overwriting was not asked for), it
    is a folder, its folder is missing/read-only, or the disk is full. One line, exit 2."""

    def __init__(self, field: str, path: Any, limit: str, detail: str = "") -> None:
        super().__init__(field, str(path), limit, detail)
        # "out of range" (InputError's wording) does not fit a path: say what is needed
        msg = f"{field}={str(path)!r} cannot be written: needs {limit}"
        self.args = (msg + (f" ({detail})" if detail else ""),)

    def __str__(self) -> str:
        return str(self.args[0])


class FolderBusy(InstrumentBusy):
    """Another process (or job) writes into this output folder; nothing was written."""

    def __init__(self, folder: Path, holder: str, requester: str = "") -> None:
        super().__init__("output folder", holder, requester, what=f"the output folder {folder}")
        self.folder = folder


def _reason(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno == errno.EDQUOT:
        return "disk quota exceeded"
    return exc.strerror or type(exc).__name__


def temp_name(path: Path) -> Path:
    """The hidden temporary name beside ``path`` that a writer fills first."""
    return path.parent / f".{path.name}.{uuid.uuid4().hex[:8]}{PART_SUFFIX}"


def _nearest_existing(folder: Path) -> Path:
    p = folder
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _creatable_in(folder: Path) -> str | None:
    """Why no file can be created in the existing ``folder`` (None when one can). A real
    probe: permission bits do not tell (root, read-only mounts, /proc and /sys)."""
    probe = temp_name(folder / "probe")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        return _reason(exc)
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass
    return None


#: The hint of a refusal to replace an existing file (commands with ``--overwrite``).
OVERWRITE_HINT = "refusing to overwrite; pass --overwrite to replace it"
#: The hint for run files: nothing replaces one (a run is data that cannot be re-taken).
RUN_FILE_HINT = "refusing to overwrite: run files are never overwritten; choose a new name"
#: What a writer's temporary names add to the final name, at most: ``.<name>.<8 hex>.part``
#: and the run-file journal folder beside it, ``.<name>.<8 hex>.journal.part``.
TEMP_NAME_EXTRA = len(".") + len(".") + 8 + len(".journal") + len(PART_SUFFIX)
#: Offsets where an HDF5 file's signature may sit (0, then doubling from 512).
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_HDF5_OFFSETS = (0,) + tuple(512 << k for k in range(24))


def is_hdf5_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is a file that holds an HDF5 signature (a run file, whatever its
    name): read at the offsets the HDF5 format allows, no h5py needed. False when unreadable."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            for offset in _HDF5_OFFSETS:
                if offset + len(_HDF5_SIGNATURE) > size:
                    break
                fh.seek(offset)
                if fh.read(len(_HDF5_SIGNATURE)) == _HDF5_SIGNATURE:
                    return True
    except OSError:
        return False
    return False


def _normalized(path: str | os.PathLike) -> Path:
    """``path`` with ``.`` and ``..`` resolved in the text (``a/x/../b`` -> ``a/b``): a
    folder chain is never created through a name that only appears in ``..`` steps."""
    return Path(os.path.normpath(os.fspath(path)))


def _limit(folder: Path, name: str, default: int) -> int:
    try:
        value = os.pathconf(folder, name)
    except (OSError, ValueError, AttributeError):
        return default
    return value if value and value > 0 else default


def _exists(p: Path) -> bool:
    try:
        return p.exists() or p.is_symlink()
    except OSError:  # e.g. a name too long to look up
        return False


def _check_lengths(field: str, p: Path, last_extra: int, path_extra: int) -> None:
    """Refuse a path component longer than the file system's NAME_MAX (the last one plus
    ``last_extra`` bytes a temporary name adds) or a path (plus ``path_extra``) reaching
    PATH_MAX, before the path is looked up at all (that would fail with ENAMETOOLONG)."""
    base = p.parent
    while not _exists(base) and base != base.parent:
        base = base.parent
    name_max = _limit(base, "PC_NAME_MAX", 255)
    path_max = _limit(base, "PC_PATH_MAX", 4096)
    parts = p.parts
    for i, part in enumerate(parts):
        extra = last_extra if i == len(parts) - 1 else 0
        n = len(os.fsencode(part))
        if n + extra > name_max:
            more = f" and {extra} for a temporary name" if extra else ""
            raise OutputError(field, p, f"names of at most {name_max} bytes{more}",
                              f"{part[:16]}... has {n} bytes")
    n = len(os.fsencode(os.path.abspath(p))) + path_extra
    if n >= path_max:
        raise OutputError(field, p, f"a path shorter than {path_max} bytes",
                          f"{n} bytes with the names written inside it")


def check_new_file(path: str | os.PathLike, field: str = "path", overwrite: bool = False,
                   hint: str | None = None) -> Path:
    """Check that ``path`` can be created (or, with ``overwrite``, replaced) now.

    Refuses an empty path, an existing file (unless ``overwrite``), an HDF5 run file
    even with ``overwrite`` (run files are never overwritten), a folder, a folder chain
    that runs into a file, a name longer than the file system allows, or a folder that
    is not writable. Missing folders are fine (writers create them). ``hint`` replaces
    the refusal's advice (default: pass --overwrite), for commands without that option.
    Returns the path with ``.``/``..`` resolved. Raises OutputError naming ``field``.
    """
    if isinstance(path, bool) or not isinstance(path, (str, os.PathLike)) or os.fspath(path) == "":
        raise OutputError(field, path, "a file path")
    if "\x00" in os.fspath(path):
        raise OutputError(field, path, "a file path without NUL characters")
    p = _normalized(path)
    _check_lengths(field, p, TEMP_NAME_EXTRA, TEMP_NAME_EXTRA)
    if p.is_dir():
        raise OutputError(field, p, "a file path, not a folder")
    if p.exists() or p.is_symlink():
        if p.is_file() and is_hdf5_file(p):
            raise OutputError(field, p, "a file name that does not exist yet", f"it is a run file; {RUN_FILE_HINT}")
        if not overwrite:
            raise OutputError(field, p, "a file name that does not exist yet", hint or OVERWRITE_HINT)
        if not p.is_file():
            raise OutputError(field, p, "a regular file to overwrite")
    _check_writable_base(field, p, p.parent, "a path in a writable folder")
    return p


def check_output_folder(folder: str | os.PathLike, field: str = "out") -> Path:
    """Check that ``folder`` is (or can be created as) a writable folder whose names fit
    the file system. Returns it with ``.``/``..`` resolved (``a/x/../b`` -> ``a/b``), so
    nothing is created under a name that only appears in ``..`` steps. Raises OutputError."""
    if isinstance(folder, bool) or not isinstance(folder, (str, os.PathLike)) or os.fspath(folder) == "":
        raise OutputError(field, folder, "a folder path")
    if "\x00" in os.fspath(folder):
        raise OutputError(field, folder, "a folder path without NUL characters")
    p = _normalized(folder)
    # room for the files written inside: the lock file, writers' temporary names
    _check_lengths(field, p, 0, len(os.sep + LOCK_NAME) + TEMP_NAME_EXTRA)
    if p.exists() and not p.is_dir():
        raise OutputError(field, p, "a folder", "it is a file")
    _check_writable_base(field, p, p, "a writable folder")
    return p


def _check_writable_base(field: str, p: Path, folder: Path, needs: str) -> None:
    """OutputError unless the nearest existing ancestor of ``folder`` (``folder`` itself
    when it exists) is a folder in which a file can be created now."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputError(field, p, "a path whose folders are folders", f"{base} is a file")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(field, p, needs, f"{base} is not writable")
    why = _creatable_in(base)
    if why is not None:
        raise OutputError(field, p, needs, f"no file can be created in {base}: {why}")


def make_folder(folder: str | os.PathLike, field: str = "out") -> Path:
    """Create ``folder`` (and its parents) if missing; OutputError when that fails."""
    p = check_output_folder(folder, field)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(field, p, "a folder that can be created", _reason(exc)) from None
    return p


def _fsync_path(path: Path) -> None:
    """fsync what ``path`` names (a file or a folder), best effort."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    """Flush a closed file's data to the disk (for files written by other libraries, e.g.
    h5py, before they get their final name)."""
    _fsync_path(path)


def fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (no-op where folders cannot be opened)."""
    if not sys.platform.startswith("win"):
        _fsync_path(folder)


def claim_final_name(tmp: Path, path: Path, field: str = "path", overwrite: bool = False) -> Path:
    """Give the finished temporary file ``tmp`` its final name ``path``.

    Without ``overwrite`` the name is claimed with ``os.link`` (atomic, refuses an
    existing name, so two writers racing for one name cannot both win); with it,
    ``os.replace``. ``tmp`` is removed on success. Raises OutputError (the temporary file
    is then kept and named in the message, so nothing is lost)."""
    if overwrite:
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(field, path, "a file that can be replaced", f"{_reason(exc)}; the data "
                              f"is kept as {tmp}") from None
        fsync_folder(path.parent)
        return path
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise OutputError(field, path, "a file name that does not exist yet",
                          f"it appeared while writing; refusing to overwrite; the data is kept as {tmp}") from None
    except OSError:
        # Filesystems without hard links: check, then rename (a small race accepted).
        if path.exists():
            raise OutputError(field, path, "a file name that does not exist yet",
                              f"it appeared while writing; the data is kept as {tmp}") from None
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(field, path, "a file that can be created", f"{_reason(exc)}; the data is "
                              f"kept as {tmp}") from None
        fsync_folder(path.parent)
        return path
    os.unlink(tmp)
    fsync_folder(path.parent)
    return path


def write_atomic(path: str | os.PathLike, write: Callable[[IO], Any], *, mode: str = "wb",
                 overwrite: bool = False, field: str = "path", encoding: str | None = None,
                 newline: str | None = None) -> Path:
    """Write a new file atomically: ``write(fh)`` fills a hidden temporary file in the
    same folder (created if missing), which is flushed, fsynced and then given its final
    name. On any failure the temporary file is removed and nothing appears under
    ``path``. Returns the path. Raises OutputError (exists, folder, not writable, disk
    full); exceptions raised by ``write`` itself propagate unchanged."""
    p = check_new_file(path, field, overwrite)
    make_folder(p.parent, field)
    tmp = temp_name(p)
    try:
        try:
            with open(tmp, mode, encoding=encoding, newline=newline) as fh:
                write(fh)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OutputError(field, p, "a file that can be written", _reason(exc)) from None
        claim_final_name(tmp, p, field, overwrite)
    finally:
        if tmp.exists():
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return p


def write_text(path: str | os.PathLike, text: str, *, overwrite: bool = False, field: str = "path",
               encoding: str = "utf-8") -> Path:
    """``write_atomic`` of a text (``\\n`` line ends on every platform)."""
    return write_atomic(path, lambda fh: fh.write(text), mode="w", overwrite=overwrite, field=field,
                        encoding=encoding, newline="\n")


def write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = False, field: str = "path") -> Path:
    """``write_atomic`` of bytes."""
    return write_atomic(path, lambda fh: fh.write(data), overwrite=overwrite, field=field)


def write_json(path: str | os.PathLike, obj: Any, *, overwrite: bool = False, field: str = "path",
               default: Callable[[Any], Any] | None = None) -> Path:
    """``write_atomic`` of ``obj`` as indented JSON (``default`` as for ``json.dumps``)."""
    text = json.dumps(obj, indent=2, default=default) + "\n"
    return write_text(path, text, overwrite=overwrite, field=field)


def save_npy(path: str | os.PathLike, array: Any, *, overwrite: bool = False, field: str = "path") -> Path:
    """``write_atomic`` of one array in NumPy's ``.npy`` format."""
    import numpy as np

    return write_atomic(path, lambda fh: np.save(fh, np.asarray(array), allow_pickle=False),
                        overwrite=overwrite, field=field)


def save_npz(path: str | os.PathLike, *, overwrite: bool = False, field: str = "path", **arrays: Any) -> Path:
    """``write_atomic`` of named arrays in NumPy's ``.npz`` format (uncompressed, no
    pickles: every value must be a plain array or number)."""
    import numpy as np

    return write_atomic(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}),
                        overwrite=overwrite, field=field)


def save_figure(fig: Any, path: str | os.PathLike, *, overwrite: bool = False, field: str = "path",
                **savefig_kw: Any) -> Path:
    """``write_atomic`` of a matplotlib figure; the format follows the suffix of ``path``."""
    p = Path(path)
    fmt = p.suffix.lstrip(".").lower() or "png"
    return write_atomic(p, lambda fh: fig.savefig(fh, format=fmt, **savefig_kw), overwrite=overwrite, field=field)


def stale_parts(folder: str | os.PathLike, recursive: bool = True) -> list[Path]:
    """Hidden temporary files (``.*.part``, files or folders) left in ``folder`` by writers
    that did not finish (a kill, a crash), oldest first. A folder that is being written
    (``FolderLock`` held by a live process) is skipped."""
    root = Path(folder)
    if not root.is_dir():
        return []
    found: list[Path] = []
    folders = [root] + ([d for d in root.rglob("*") if d.is_dir() and not d.name.endswith(PART_SUFFIX)]
                        if recursive else [])
    for d in folders:
        if folder_holder(d) is not None:
            continue
        found += [p for p in d.iterdir() if p.name.startswith(".") and p.name.endswith(PART_SUFFIX)]
    return sorted(set(found), key=lambda p: (p.stat().st_mtime, str(p)))


# ---------------------------------------------------------------------- folder lock
def _lock_fd(fd: int) -> bool:
    """Take an exclusive, non-blocking OS lock on ``fd``; False when someone holds it."""
    if sys.platform.startswith("win"):
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)  # type: ignore[attr-defined]
        except OSError:
            return False
        return True
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _unlock_fd(fd: int) -> None:
    if sys.platform.startswith("win"):
        import msvcrt

        try:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)  # type: ignore[attr-defined]
        except OSError:
            pass
        return
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)


def _describe(info: dict) -> str:
    owner = info.get("owner") or "another afm-lab process"
    return f"{owner} (pid {info.get('pid', '?')} on {info.get('host', '?')}, since {info.get('started_utc', '?')})"


def folder_holder(folder: str | os.PathLike) -> str | None:
    """Who holds ``folder``'s lock now (one line), or None when nobody does."""
    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return None
    try:
        if _lock_fd(fd):
            _unlock_fd(fd)
            return None
        info: Any = {}
        # The holder writes its description just after taking the lock: a racing
        # second writer may look in between, so give it a moment (at most ~0.5 s).
        for _ in range(50):
            try:
                info = json.loads(path.read_text(encoding="utf-8") or "{}")
            except (OSError, ValueError):
                info = {}
            if info:
                break
            time.sleep(0.01)
        return _describe(info if isinstance(info, dict) else {})
    finally:
        os.close(fd)


class FolderLock:
    """Claim an output folder for one writer::

        with FolderLock("runs/today", owner="afm-lab demo"):
            ...  # write into runs/today

    The folder is created if missing. A second ``FolderLock`` on the same folder, from
    this or any other process, raises ``FolderBusy`` naming the holder (``owner``, pid,
    host, start time) while the first is held. The OS drops the lock when the process
    dies, so a killed writer never blocks the folder; the lock file stays (it is reused).
    """

    def __init__(self, folder: str | os.PathLike, owner: str = "", requester: str = "") -> None:
        self.folder = _normalized(folder)
        self.owner = owner or f"afm-lab (pid {os.getpid()})"
        self.requester = requester
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "FolderLock":
        """Take the lock; raises FolderBusy or OutputError (folder not writable)."""
        if self._fd is not None:
            return self
        make_folder(self.folder, "out")
        path = self.folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError("out", self.folder, "a writable folder", _reason(exc)) from None
        if not _lock_fd(fd):
            os.close(fd)
            raise FolderBusy(self.folder, folder_holder(self.folder) or "another afm-lab process", self.requester)
        info = {"owner": self.owner, "pid": os.getpid(), "host": socket.gethostname(),
                "started_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
        data = json.dumps(info).encode()
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0) if hasattr(os, "pwrite") else os.write(fd, data)
        except OSError:
            pass  # the lock itself is what counts; the description is best effort
        self._fd = fd
        return self

    def release(self) -> None:
        """Drop the lock (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            _unlock_fd(fd)
        finally:
            os.close(fd)

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()



# ---------------------------------------------------------------------- append-only logs
class AppendLog:
    """An append-only file whose every line is on the disk when ``append`` returns
    (flush + fsync): the one kind of file afm_lab writes in place, because a torn last
    line is all a kill can leave and readers ignore it (the run-file journal). The writer
    holds an OS lock on it while it lives (``log_in_use``; dropped when the process dies).
    Raises OutputError when the file cannot be opened or written."""

    def __init__(self, path: str | os.PathLike, field: str = "log") -> None:
        self.path = Path(path)
        self.field = field
        try:
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError(field, self.path, "a file that can be created", _reason(exc)) from None
        _lock_fd(self._fd)  # best effort: the log works without it, only ``log_in_use`` needs it
        fsync_folder(self.path.parent)

    def append(self, data: bytes) -> None:
        """Append ``data`` and make it durable before returning."""
        if self._fd is None:
            raise OutputError(self.field, self.path, "an open log", "it was closed")
        try:
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError as exc:
            raise OutputError(self.field, self.path, "a file that can be written", _reason(exc)) from None

    def close(self) -> None:
        """Close (idempotent); the OS lock goes with the descriptor."""
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass


def log_in_use(path: str | os.PathLike) -> bool:
    """True while a live ``AppendLog`` holds the file at ``path``."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        if _lock_fd(fd):
            _unlock_fd(fd)
            return False
        return True
    finally:
        os.close(fd)


def remove_part(path: str | os.PathLike) -> list[str]:
    """Delete a writer's leftover: a hidden ``.part`` file, or a ``.part`` folder with
    everything in it. Anything not named like one is refused (OutputError), so a wrong
    argument cannot delete real data. Returns the paths removed (none when missing)."""
    import shutil

    p = Path(path)
    if not (p.name.startswith(".") and p.name.endswith(PART_SUFFIX)):
        raise OutputError("part", p, "a hidden '.<name>...part' file or folder left by a writer")
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
        return [str(p)]
    if p.exists() or p.is_symlink():
        try:
            p.unlink()
        except OSError as exc:
            raise OutputError("part", p, "a file that can be removed", _reason(exc)) from None
        return [str(p)]
    return []
