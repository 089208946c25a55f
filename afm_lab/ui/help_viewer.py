"""In-app help: the operator guide (docs/gui.md) in a viewer, opened at the section of the
panel on show (F1, Help > Help for this panel).

The guide is read from the source tree and shown with ``QTextBrowser.setMarkdown``: it
works offline and needs no browser. Screenshots are left out of the viewer (the operator
is looking at the real panel; decoding them would hold the GUI thread). ``PANEL_HEADINGS``
is the one map from a panel to its heading (tests check that each heading exists).
"""

from __future__ import annotations

import re
from pathlib import Path

from PySide6.QtGui import QTextCursor
from PySide6.QtWidgets import QDialog, QTextBrowser, QVBoxLayout, QWidget

import afm_lab

#: The heading of the guide's section for each panel (by the panel's key in the window).
PANEL_HEADINGS = {
    "drive": "Drive",
    "z": "Z control",
    "acquisition": "Acquisition",
    "experiments": "Experiments",
    "studies": "Simulation studies",
    "imaging": "Imaging",
}
#: The guide, relative to the source tree's root.
GUIDE = Path("docs") / "gui.md"
#: The viewer's first size (px); the operator may resize it.
VIEWER_SIZE = (760, 640)

#: A whole line that is an image, and an image inside a line (a table cell): the viewer
#: shows the text only; an image becomes its alt text.
_IMAGE_LINE = re.compile(r"^\s*!\[[^\]]*\]\([^)]*\)\s*$", re.MULTILINE)
_IMAGE = re.compile(r"!\[([^\]]*)\]\([^)]*\)")


def guide_path() -> Path:
    """Where the operator guide is: ``docs/gui.md`` beside the ``afm_lab`` package."""
    return Path(afm_lab.__file__).resolve().parent.parent / GUIDE


def guide_markdown(path: Path | None = None) -> str:
    """The guide's Markdown without its images (a table cell keeps the alt text); a short note when the file is not
    there (an installed copy without the source tree)."""
    p = guide_path() if path is None else path
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        return (f"# The operator GUI\n\nThe guide ({GUIDE}) is not available here: {exc.strerror or exc}. "
                "It is in the afm_lab source repository.\n")
    return _IMAGE.sub(r"\1", _IMAGE_LINE.sub("", text))


def headings(markdown: str) -> list[str]:
    """The ATX headings (``#`` ... ``######``) of ``markdown``, in order (code blocks
    skipped)."""
    out, fenced = [], False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m and not fenced:
            out.append(m.group(1))
    return out


class HelpViewer(QDialog):
    """A non-modal window showing the guide; ``show_section(heading)`` scrolls to it."""

    def __init__(self, parent: QWidget | None = None, path: Path | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("help_viewer")
        self.setWindowTitle("afm_lab help")
        self.setModal(False)
        self.resize(*VIEWER_SIZE)
        self.browser = QTextBrowser(self)
        self.browser.setObjectName("help_text")
        self.browser.setOpenExternalLinks(True)
        self.browser.setMarkdown(guide_markdown(path))
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addWidget(self.browser)
        self.section = ""

    def find_heading(self, heading: str):
        """The document block of ``heading`` (a heading block with that text), or None."""
        block = self.browser.document().begin()
        while block.isValid():
            if block.blockFormat().headingLevel() > 0 and block.text().strip() == heading:
                return block
            block = block.next()
        return None

    def show_section(self, heading: str) -> bool:
        """Show the viewer scrolled so ``heading`` is at the top (the start when it is
        not in the guide); returns whether it was found."""
        self.show()
        self.raise_()
        block = self.find_heading(heading) if heading else None
        cursor = QTextCursor(self.browser.document())
        if block is not None:
            cursor.setPosition(block.position())
        self.browser.setTextCursor(cursor)
        bar = self.browser.verticalScrollBar()
        if block is None:
            bar.setValue(0)
        else:
            top = self.browser.document().documentLayout().blockBoundingRect(block).top()
            bar.setValue(min(bar.maximum(), int(top)))
        self.section = heading if block is not None else ""
        return block is not None

    def heading_at_top(self) -> str:
        """The heading of the section shown at the top of the view ("" before the first)."""
        block = self.browser.cursorForPosition(self.browser.viewport().rect().topLeft()).block()
        while block.isValid():
            if block.blockFormat().headingLevel() > 0:
                return block.text().strip()
            block = block.previous()
        return ""


def about_text(backend_label: str) -> str:
    """The About box: version, backend, Qt and Python, where the guide is."""
    import platform

    from PySide6 import __version__ as pyside_version

    return (f"afm_lab {afm_lab.__version__}\n"
            "Bi-harmonic tapping-mode AFM: drive, Z control, acquisition, experiments, simulation studies.\n\n"
            f"Backend: {backend_label}\nPySide6 {pyside_version}, Python {platform.python_version()}\n"
            f"Guide: {guide_path()} (F1 opens the current panel's section)")


__all__ = ["HelpViewer", "PANEL_HEADINGS", "about_text", "guide_markdown", "guide_path", "headings"]
