"""The package's text stays true to the repository and imports first-party code plainly.

* No docstring or comment cites a document that is not in the repository (``DESIGN.md``,
  ``COMMON.md``; the architecture lives in ``docs/architecture.md``).
* No docstring or comment cites an issue number (issues are not in the repository; say
  the fact instead).
* Every test file the package names (``tests/test_x.py``) exists.
* First-party modules are imported with ``import`` statements: no
  ``importlib.import_module("afm_lab....")`` (literal or f-string) and no
  ``"afm_lab.module:Class"`` strings, except in the backend registry
  (``config/backends.py`` names each backend class) and the rig builder
  (``instruments/rig.py`` imports a backend only when it is used).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import afm_lab

PACKAGE = Path(afm_lab.__file__).parent
REPO = PACKAGE.parent
#: Documents the package once cited that the repository does not hold.
MISSING_DOCS = ("DESIGN.md", "COMMON.md")
#: The one module that may import first-party modules by name (its backend table).
IMPORT_BY_NAME_ALLOWED = {"afm_lab/instruments/rig.py", "afm_lab/config/backends.py"}
_TEST_FILE = re.compile(r"\b(?:tests/)?(test_\w+\.py)\b")
_ISSUE_NUMBER = re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE)
_MODULE_CLASS = re.compile(r"^afm_lab(\.\w+)+:\w+$")


def _sources() -> list[tuple[str, str]]:
    """(path relative to the repository, text) of every Python file in the package."""
    return [(p.relative_to(REPO).as_posix(), p.read_text(encoding="utf-8")) for p in sorted(PACKAGE.rglob("*.py"))]


def test_no_reference_to_documents_not_in_the_repository():
    bad = [f"{path}:{n}: {line.strip()}" for path, text in _sources()
           for n, line in enumerate(text.splitlines(), 1) if any(doc in line for doc in MISSING_DOCS)]
    assert not bad, "cite docs/architecture.md (or say the fact) instead of:\n" + "\n".join(bad)


def test_no_issue_numbers():
    bad = [f"{path}:{n}: {line.strip()}" for path, text in _sources()
           for n, line in enumerate(text.splitlines(), 1) if _ISSUE_NUMBER.search(line)]
    assert not bad, "\n".join(bad)


def test_every_named_test_file_exists():
    bad = []
    for path, text in _sources():
        for n, line in enumerate(text.splitlines(), 1):
            for name in _TEST_FILE.findall(line):
                if not (REPO / "tests" / name).is_file():
                    bad.append(f"{path}:{n} names tests/{name}, which does not exist")
    assert not bad, "\n".join(bad)


def _first_party_string(node: ast.expr) -> bool:
    """True for a literal or f-string whose text starts with ``afm_lab.``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value.startswith("afm_lab.")
    if isinstance(node, ast.JoinedStr) and node.values:
        head = node.values[0]
        return isinstance(head, ast.Constant) and str(head.value).startswith("afm_lab.")
    return False


def _import_by_name_violations(path: str, text: str) -> list[str]:
    bad = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__") and _first_party_string(node.args[0]):
                bad.append(f"{path}:{node.lineno} imports a first-party module by name")
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_CLASS.match(node.value):
            bad.append(f"{path}:{node.lineno} names a class as {node.value!r}")
    return bad


def test_first_party_code_is_imported_plainly():
    bad = []
    for path, text in _sources():
        if path not in IMPORT_BY_NAME_ALLOWED:
            bad += _import_by_name_violations(path, text)
    assert not bad, "use import statements and the objects themselves:\n" + "\n".join(bad)


def test_the_import_check_sees_both_forms():
    """The check above finds what it is meant to find (so a pass means something)."""
    src = ('import importlib\n'
           'importlib.import_module("afm_lab.ui.z_panel")\n'
           'importlib.import_module(f"afm_lab.cli.{name}")\n'
           'PANELS = (("z", "afm_lab.ui.z_panel:ZPanel"),)\n'
           'importlib.import_module("numpy")\n'
           'log = "afm_lab.ui"\n')
    assert len(_import_by_name_violations("x.py", src)) == 3
