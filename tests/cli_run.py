"""Running ``afm-lab`` in-process from a test: exit status, stdout and stderr."""

import json

from afm_lab.cli.main import main


def run_cli(capsys, *argv):
    """``main(argv)`` as the shell would run it: (exit status, stdout, stderr); argparse's
    own usage errors are its SystemExit code."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_json(out: str) -> dict:
    """The one JSON object a ``--json`` command printed (the only non-blank line)."""
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1
    return json.loads(lines[0])
