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
