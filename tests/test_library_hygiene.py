"""Library hygiene (issue 18): the afm_lab logger's NullHandler, procedure stages logged,
``--log-file`` / ``--log-level`` on the CLI, ``Rig`` and the backends as context managers."""

from __future__ import annotations

import importlib
import logging

import pytest

import afm_lab
from afm_lab.cli.main import main
from afm_lab.errors import NotConnected
from afm_lab.experiments.base import Procedure, ProcedureResult
from afm_lab.instruments.base import Closing, Rig
from afm_lab.config.backends import BACKENDS, factory_path
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run


def test_afm_lab_logger_has_a_null_handler():
    handlers = logging.getLogger("afm_lab").handlers
    assert any(isinstance(h, logging.NullHandler) for h in handlers)
    assert afm_lab.__version__


class _Quick(Procedure):
    name = "quick"

    def execute(self, ctx):
        ctx.report(0.5, "quick: half way")
        return ProcedureResult()


class _Broken(Procedure):
    name = "broken"

    def execute(self, ctx):
        raise RuntimeError("jammed")


def test_procedure_logs_each_stage(tmp_path, caplog):
    rig = build_sim_rig()
    with caplog.at_level(logging.DEBUG, logger="afm_lab.experiments"):
        result = _Quick({"a": 1}).run(rig, run_path=tmp_path / "q.h5")
    assert result.status == "completed"
    messages = [r.getMessage() for r in caplog.records if r.name == "afm_lab.experiments"]
    expected = ["quick: start on the sim rig", "quick: parameters valid", "quick: writing the run file",
                "quick: executing", "quick: half way", "quick: completed in", "quick: run file written"]
    assert len(messages) == len(expected)
    for msg, start in zip(messages, expected):
        assert msg.startswith(start), (msg, start)
    info = [r for r in caplog.records if r.levelno == logging.INFO]
    assert len(info) == 6  # the progress step is DEBUG

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="afm_lab.experiments"), pytest.raises(RuntimeError):
        _Broken({}).run(rig)
    warning = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warning) == 1 and "broken: failed (RuntimeError: jammed); rig made safe" in warning[0].getMessage()
    rig.close()


def test_cli_log_file_and_level(tmp_path, capsys):
    log = tmp_path / "night.log"
    # A procedure refused before it touches an instrument (a cross-field limit, checked
    # when it starts): its start is logged all the same.
    assert main(["--log-file", str(log), "tune", "--span-hz", "300000", "--json"]) == 2
    text = log.read_text(encoding="utf-8")
    assert "INFO afm_lab.cli: afm-lab " in text and "tune --span-hz 300000" in text
    assert "INFO afm_lab.experiments: tune: start on the sim rig" in text
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "span_hz" in err[0]  # INFO goes to the file, not to stderr

    # After the subcommand too, and DEBUG; appended, and the handlers are gone afterwards.
    before = logging.getLogger("afm_lab").handlers[:]
    assert main(["drive", "plan", "--start-hz", "290000", "--stop-hz", "291000", "--step-hz", "100", "--json",
                 "--log-file", str(log), "--log-level", "debug"]) == 0
    assert logging.getLogger("afm_lab").handlers == before
    assert log.read_text(encoding="utf-8").startswith(text)
    assert "drive plan" in log.read_text(encoding="utf-8")[len(text):]

    # Without a file, --log-level INFO shows the log on stderr; stdout stays one JSON object.
    capsys.readouterr()
    assert main(["--log-level", "INFO", "drive", "plan", "--start-hz", "290000", "--stop-hz", "291000",
                 "--step-hz", "100", "--json"]) == 0
    out, err = capsys.readouterr()
    assert out.count("\n") == 1 and "afm-lab: INFO: afm_lab.cli:" in err


def test_cli_log_options_refuse_bad_values(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--log-level", "LOUD", "drive", "plan"])
    assert exc.value.code == 2
    assert main(["--log-file", str(tmp_path / "no" / "such" / "dir.log"), "instruments", "list"]) == 2
    assert "log-file" in capsys.readouterr().err


def test_rig_is_a_context_manager_that_closes_everything():
    with build_sim_rig() as rig:
        assert isinstance(rig, Rig)
        rig.daq.write(rig.z_channel, 0.0)
    with pytest.raises(NotConnected):
        rig.daq.write(rig.z_channel, 0.0)

    # An error in the block propagates (not one from closing) and the rig is closed.
    with pytest.raises(KeyError, match="boom"):
        with build_sim_rig() as rig2:
            raise KeyError("boom")
    with pytest.raises(NotConnected):
        rig2.daq.write(rig2.z_channel, 0.0)


def test_every_backend_is_a_context_manager():
    for backend, instrument in ((b, i) for b, info in BACKENDS.items() for i in info.instruments):
        module, cls_name = factory_path(backend, instrument)
        cls = getattr(importlib.import_module(module), cls_name)
        assert issubclass(cls, Closing), f"{backend} {instrument}: {cls_name}"
        assert "close" in {n for c in cls.__mro__ if c is not Closing for n in vars(c)}, cls_name
    rig = build_sim_rig()
    with rig.daq as daq:
        assert daq is rig.daq
    with pytest.raises(NotConnected):
        rig.daq.write(rig.z_channel, 0.0)
    rig.close()


def test_run_file_of_a_logged_procedure_reads(tmp_path):
    with build_sim_rig() as rig:
        _Quick({}).run(rig, run_path=tmp_path / "q.h5")
    assert open_run(tmp_path / "q.h5").results["procedure"]["status"] == "completed"
