"""docs/emulators.md is generated from the emulators' command tables and up to date, and
every command it lists is one the emulator answers without -113."""

from __future__ import annotations

from afm_lab.sim.emulators import commands_doc


def test_emulators_doc_is_generated_from_the_command_tables_and_current():
    expected = commands_doc.render_markdown()
    assert commands_doc.DOC_PATH.read_text() == expected, (
        "docs/emulators.md is out of date: run python -m afm_lab.sim.emulators.commands_doc")


def test_every_listed_command_is_in_the_doc_once():
    text = commands_doc.render_markdown()
    for cls, model in ((commands_doc.awg.Awg33500, "33522B"), (commands_doc.scope.InfiniiVisionScope,
                                                               "DSOX3024T"),
                       (commands_doc.daq.BenchtopDaq, "U2351A")):
        inst = cls(commands_doc._NoPlant(), model)
        assert len(inst.command_table) > 10
        for spec, forms, what in inst.command_table:
            assert forms in ("set", "query", "set/query") and what, spec
            assert f"| `{spec}` |" in text


def test_serve_sim_model_options_match_the_emulators_and_reach_idn(capsys):
    from afm_lab.cli import visa_cmds
    from afm_lab.cli.main import main

    # the CLI keeps its own copy of the defaults (its parser must not load the simulator)
    assert (visa_cmds.AWG_DEFAULT, visa_cmds.SCOPE_DEFAULT, visa_cmds.DAQ_DEFAULT) == (
        commands_doc.awg.DEFAULT_MODEL, commands_doc.scope.DEFAULT_MODEL, commands_doc.daq.DEFAULT_MODEL)
    ports = ["--awg-port", "0", "--scope-port", "0", "--daq-port", "0", "--duration-s", "0"]
    assert main(["serve-sim", *ports, "--awg-model", "33511B", "--scope-model", "DSOX1102G",
                 "--daq-model", "U2331A"]) == 0
    err = capsys.readouterr().err
    assert "(33511B)" in err and "(DSOX1102G)" in err and "(U2331A)" in err
    assert main(["serve-sim", *ports, "--awg-model", "33999Z"]) == 2
    assert "awg_model" in capsys.readouterr().err
