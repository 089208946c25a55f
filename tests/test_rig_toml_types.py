"""A rig TOML file with a value of the wrong type (a number where a table or string
belongs, a string for a number, a number for a flag) is refused with one InputError
naming the key, through ``load_rig_settings`` / ``build_rig`` and through the CLI
(``afm-lab rig check --config`` exits 2 with one line, no traceback)."""

from __future__ import annotations

import pytest

from afm_lab.cli.main import main
from afm_lab.config.settings import RigSettings, load_rig_settings
from afm_lab.errors import InputError
from afm_lab.instruments.rig import build_rig

#: (TOML text, the key the error names); refused when the file is read.
BAD_SETTINGS = [
    ("[rig.generator]\noptions = 5\n", "rig.generator.options"),
    ('[rig.generator]\noptions = "x"\n', "rig.generator.options"),
    ("[rig.digitizer]\nresource = 5\n", "rig.digitizer.resource"),
    ("[rig.daq]\nbackend = 5\n", "rig.daq.backend"),
    ("[rig]\nplant = 5\n", "rig.plant"),
    ('[rig]\nplant = "x"\n', "rig.plant"),
    ("[rig]\ngenerator = 5\n", "rig.generator"),
]
#: Plant values of the wrong type; refused when the rig (its virtual AFM) is built.
BAD_PLANT = [
    ('drift_nm_per_s = "x"', "rig.plant.drift_nm_per_s"),
    ("quantize = 1", "rig.plant.quantize"),
    ("tail_periods = 2.5", "rig.plant.tail_periods"),
    ("seed = true", "rig.plant.seed"),
    ('photodiode_bandwidth_hz = "5 MHz"', "rig.plant.photodiode_bandwidth_hz"),
    ('demo = "yes"', "rig.plant.demo"),
    ("surface = 5", "rig.plant.surface"),
    ("surface = { kind = 5 }", "rig.plant.surface.kind"),
    ('surface = { height_nm = "x" }', "rig.plant.surface.height_nm"),
    ("model = { force_model = 1 }", "rig.plant.model.force_model"),
    ('model = { q = "high" }', "rig.plant.model.q"),
]


def _write(tmp_path, text: str):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("text, key", BAD_SETTINGS)
def test_wrong_typed_rig_keys_raise_input_error_naming_the_key(tmp_path, text, key):
    with pytest.raises(InputError) as info:
        load_rig_settings(_write(tmp_path, text))
    assert info.value.field == key
    assert len(str(info.value).splitlines()) == 1


@pytest.mark.parametrize("line, key", BAD_PLANT)
def test_wrong_typed_plant_fields_raise_input_error_naming_the_field(tmp_path, line, key):
    settings = load_rig_settings(_write(tmp_path, f"[rig.plant]\n{line}\n"))
    with pytest.raises(InputError) as info:
        build_rig(settings)
    assert info.value.field == key
    assert len(str(info.value).splitlines()) == 1


def test_numbers_of_either_kind_and_a_height_map_list_are_accepted(tmp_path):
    text = ("[rig.plant]\ndrift_nm_per_s = 1\nq = 50\nquantize = true\ntail_periods = 2\n"
            "surface = { kind = 'map', height_map_nm = [[0.0, 1.0], [1.0, 2.0]] }\n"
            "[rig.generator]\noptions = {}\n")
    rig = build_rig(load_rig_settings(_write(tmp_path, text)))
    try:
        cfg = rig.plant.config
        assert (cfg.drift_nm_per_s, cfg.q, cfg.quantize, cfg.surface.kind) == (1, 50, True, "map")
    finally:
        rig.close()


def test_settings_built_in_code_refuse_wrong_types_too():
    with pytest.raises(InputError) as info:
        RigSettings(plant=5)  # type: ignore[arg-type]
    assert info.value.field == "rig.plant"


@pytest.mark.parametrize("text, key", BAD_SETTINGS + [(f"[rig.plant]\n{line}\n", key) for line, key in BAD_PLANT])
def test_rig_check_with_a_wrong_typed_config_exits_2_with_one_line(tmp_path, capsys, text, key):
    assert main(["rig", "check", "--config", str(_write(tmp_path, text)), "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and key in err and "Traceback" not in err
