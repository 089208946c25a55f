"""``afm-lab gui``: the operator GUI (see afm_lab/ui and docs/gui.md)."""

from __future__ import annotations

import signal
import sys

from afm_lab.cli.common import checked, limit_help
from afm_lab.config.backends import BACKEND_NAMES
from afm_lab.config.limits import SIZES

#: ``--exit-after-s``: a finite time within the longest run the GUI is asked to last.
EXIT_AFTER_S = checked("exit_after_s", unit="s", min=0, max=SIZES.max_duration_s)
#: Bytes per pixel of a window's (and a screenshot's) ARGB image.
BYTES_PER_PIXEL = 4
SIZE_LIMIT_TEXT = (f"at least {SIZES.min_window_px[0]}x{SIZES.min_window_px[1]}, at most "
                   f"{SIZES.max_window_px} per side")

#: ``--screenshot``: the suffix of what is written, and the one placeholder a name may hold.
SCREENSHOT_SUFFIX = ".png"
PANEL_PLACEHOLDER = "{panel}"
#: ``--settings``: larger than any GUI state file (a few kB), small enough to read at once.
SETTINGS_MAX_BYTES = 16 * 1024 * 1024

#: What the ``gui`` extra installs (``pip install 'afm_lab[gui]'``).
GUI_MODULES = ("PySide6", "pyqtgraph", "shiboken6")


def register(sub) -> None:
    """Add the ``gui`` subcommand to the afm-lab parser."""
    p = sub.add_parser(
        "gui",
        help="operator GUI (drive, Z control, acquisition, experiments, simulation studies)",
        description="Start the operator GUI. The default backend is the virtual AFM in wall-clock time.",
    )
    p.add_argument("--backend", choices=BACKEND_NAMES, default=None,
                   help="instruments to use (default: the --config file's, else sim: the virtual AFM)")
    p.add_argument("--config", metavar="FILE", default=None, help="lab settings (TOML)")
    p.add_argument("--screenshot", metavar="FILE", default=None,
                   help="render offscreen, save a PNG after --exit-after-s seconds and exit "
                        "(a FILE containing {panel} saves one PNG per panel)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (--screenshot)")
    p.add_argument("--exit-after-s", metavar="N", type=EXIT_AFTER_S, default=None,
                   help=limit_help("close the window after N seconds (default with --screenshot: 3)", EXIT_AFTER_S))
    p.add_argument("--size", metavar="WxH", default=None,
                   help=f"window size, e.g. 1280x720; {SIZE_LIMIT_TEXT}")
    p.add_argument("--settings", metavar="FILE", default=None,
                   help="GUI state file (INI) instead of the per-user default")
    p.add_argument("--runs", metavar="DIR", default="runs", help="directory for run files (default: runs)")
    p.add_argument("--preset", metavar="FILE", default=None,
                   help="fill the entries from a settings preset (TOML, File > Save preset); "
                        "nothing is applied to the instruments")
    p.set_defaults(func=run)


def _parse_size(text: str | None) -> tuple[int, int] | None:
    from afm_lab.errors import InputError

    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError("size", text, "WIDTHxHEIGHT in pixels, e.g. 1280x720") from None
    min_w, min_h = SIZES.min_window_px
    if not (min_w <= w <= SIZES.max_window_px and min_h <= h <= SIZES.max_window_px):
        raise InputError("size", text, SIZE_LIMIT_TEXT)
    image_bytes = w * h * BYTES_PER_PIXEL
    if image_bytes > SIZES.max_array_bytes:  # one window image, before Qt allocates it
        raise InputError("size", text, f"a window image within {SIZES.max_array_bytes} bytes",
                         f"needs {image_bytes} bytes")
    return w, h


def check_screenshot(pattern: str, overwrite: bool = False) -> None:
    """Check ``--screenshot`` before the GUI starts: a new PNG name (an existing file only
    with ``overwrite``) in a writable folder, ending in ``.png`` (the bytes written are
    PNG), with no placeholder but ``{panel}``; a ``{panel}`` pattern must not match an
    existing file either. Raises OutputError naming ``screenshot``."""
    import glob

    from afm_lab.files import OutputError, check_new_file

    if not pattern.lower().endswith(SCREENSHOT_SUFFIX):
        raise OutputError("screenshot", pattern, f"a {SCREENSHOT_SUFFIX} file name",
                          "the screenshot is written as PNG")
    if "{" in pattern.replace(PANEL_PLACEHOLDER, "") or "}" in pattern.replace(PANEL_PLACEHOLDER, ""):
        raise OutputError("screenshot", pattern, f"no placeholder but {PANEL_PLACEHOLDER} (and no other braces)")
    if PANEL_PLACEHOLDER not in pattern:
        check_new_file(pattern, "screenshot", overwrite)
        return
    check_new_file(pattern.replace(PANEL_PLACEHOLDER, "panel"), "screenshot", True)  # the folder and the kind of path
    if not overwrite:
        taken = sorted(glob.glob("*".join(glob.escape(part) for part in pattern.split(PANEL_PLACEHOLDER))))
        if taken:
            check_new_file(taken[0], "screenshot", False)


def _settings_line_ok(line: str) -> bool:
    """A line QSettings' INI format writes or skips: blank, a ``;``/``#`` comment, a
    ``[section]`` or ``key=value`` (with a non-empty key)."""
    text = line.strip()
    if not text or text[0] in ";#":
        return True
    if text.startswith("[") and text.endswith("]"):
        return True
    key, sep, _ = text.partition("=")
    return bool(sep and key.strip())


def check_settings(path: str) -> None:
    """Check ``--settings`` before Qt starts: a file path in a writable folder; an existing
    file must be a writable settings (INI) file: UTF-8 text of ``[section]``,
    ``key=value``, blank and comment lines. Qt would read anything and replace it on
    exit, so a wrong file given by mistake would be lost. Raises InputFileError naming
    ``settings``; the file is only read."""
    import os

    from afm_lab.errors import InputFileError
    from afm_lab.files import check_new_file

    p = check_new_file(path, "settings", overwrite=True)  # a folder, under a file, a read-only folder
    if not p.exists():
        return
    if not os.access(p, os.R_OK | os.W_OK):
        raise InputFileError("settings", str(p), "a settings file that can be read and written",
                         "no read/write permission")
    if p.stat().st_size > SETTINGS_MAX_BYTES:
        raise InputFileError("settings", str(p), f"a settings (INI) file of at most {SETTINGS_MAX_BYTES} bytes")
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputFileError("settings", str(p), "a settings (INI) file of UTF-8 text",
                         f"byte {exc.start} is not UTF-8; the file is left as it is") from None
    except OSError as exc:
        raise InputFileError("settings", str(p), "a readable settings file", exc.strerror or type(exc).__name__) from None
    for n, line in enumerate(text.splitlines(), 1):
        if "\x00" in line or not _settings_line_ok(line):
            raise InputFileError("settings", str(p), "a settings (INI) file: [section], key=value, blank or comment "
                             "lines", f"line {n} is none of these; the file is left as it is")


def _no_display() -> bool:
    """True on Linux without an X11/Wayland display and no Qt platform chosen."""
    import os

    if not sys.platform.startswith("linux") or os.environ.get("QT_QPA_PLATFORM"):
        return False
    return not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(args) -> int:
    """Start the GUI; returns the exit status."""
    from afm_lab.files import check_output_folder

    size = _parse_size(args.size)
    if args.screenshot is not None:
        check_screenshot(args.screenshot, args.overwrite)
    if args.settings is not None:
        check_settings(args.settings)
    check_output_folder(args.runs, "runs")
    if args.config is not None:
        # A bad file ends here with exit 2 and one line, not in a window with no rig.
        from afm_lab.cli.common import load_config

        load_config(args.config)
    # The CLI's Ctrl-C handler records a request that stops procedures at their next
    # check (afm_lab.interrupts); a GUI session must not inherit one from the terminal:
    # its jobs are stopped with STOP. Python's own handler is put back.
    from afm_lab import interrupts

    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupts.clear()
    try:
        import PySide6  # noqa: F401 - the gui extra; afm_lab.ui imports them lazily
        import pyqtgraph  # noqa: F401
    except ImportError as exc:
        if (exc.name or "").split(".")[0] not in GUI_MODULES:
            raise
        sys.stderr.write(f"afm-lab: error: the GUI needs the gui extra ({exc.name} is not installed): "
                         "pip install 'afm_lab[gui]'\n")
        return 1
    from afm_lab.ui.app import run_gui

    preset = getattr(args, "preset", None)
    if preset is not None:
        # A file that is no preset ends here with exit 2 and one line, before a window opens.
        from afm_lab.ui.presets import read_preset

        read_preset(preset, "preset")
    if args.screenshot is None and _no_display():
        sys.stderr.write("afm-lab: error: no display to open the window on (DISPLAY / WAYLAND_DISPLAY are not set); "
                         "run it on a desktop, or render offscreen with --screenshot FILE --exit-after-s N "
                         "(or QT_QPA_PLATFORM=offscreen)\n")
        return 1
    return run_gui(backend=args.backend, config_path=args.config, screenshot=args.screenshot,
                   exit_after_s=args.exit_after_s, settings_path=args.settings, runs_dir=args.runs, size=size,
                   overwrite=args.overwrite, preset=preset)
