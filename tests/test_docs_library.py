"""docs/library.md: its python code blocks run, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "library.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_library_examples_run(tmp_path, monkeypatch, capsys):
    import logging

    blocks = python_blocks(DOC.read_text(encoding="utf-8"))
    assert len(blocks) >= 4
    monkeypatch.chdir(tmp_path)
    logger = logging.getLogger("afm_lab")
    level, root_handlers = logger.level, list(logging.getLogger().handlers)
    namespace: dict = {"__name__": "library_md"}
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"{DOC.name}[block {i}]", "exec"), namespace)
    finally:  # the logging block configures the process: undo it
        logger.setLevel(level)
        for h in logging.getLogger().handlers:
            if h not in root_handlers:
                logging.getLogger().removeHandler(h)
    out = capsys.readouterr().out
    assert "completed: f0 =" in out
    assert (tmp_path / "tune.h5").is_file()


def test_import_afm_lab_is_light():
    import subprocess
    import sys

    code = ("import sys, afm_lab; heavy = [m for m in ('numpy', 'numba', 'h5py', 'matplotlib', 'scipy') "
            "if m in sys.modules]; print(heavy); print(afm_lab.Tune.__name__, afm_lab.open_run.__name__)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=str(DOC.parents[1]))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["[]", "Tune open_run"]


def test_unknown_attribute_is_an_attribute_error():
    import pytest

    import afm_lab

    with pytest.raises(AttributeError):
        afm_lab.no_such_name
    assert {"open_run", "build_rig", "Tune", "Series", "run_demo"} <= set(dir(afm_lab))
