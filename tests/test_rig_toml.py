"""Saving rig settings into an operator's rig.toml edits it in place (tomlkit): every
comment, a TOML datetime and an array of tables elsewhere in the file survive, and keys
that are not bare ASCII are quoted so the file still parses."""

import datetime as dt
import tomllib

from afm_lab.config.settings import InstrumentSettings, RigSettings, dumps_toml, load_rig_settings, save_rig_settings

OPERATOR_FILE = '''\
# Rig of lab 3 -- edited by hand, keep these notes.
title = "bi-harmonic AFM" # shown in the report
calibrated = 2026-03-01T09:30:00Z   # last photodiode calibration
service_date = 2026-02-14

[rig] # which instruments
clock = "virtual"   # virtual for dry runs
seed = 0

[rig.generator]
# The PXI-5421 in slot 2.
backend = "sim"
resource = "" # empty: the backend's default

[[operators]]
name = "Ana"
since = 2025-09-01
[[operators]]
name = "Jörg"   # non-ASCII value

[zloop]
period_s = 0.03 # the thesis's loop period
'''


def test_save_keeps_comments_datetime_and_array_of_tables(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(OPERATOR_FILE, encoding="utf-8")
    settings = RigSettings(
        generator=InstrumentSettings("ni", "PXI1Slot2", {"simulate": True}),
        daq=InstrumentSettings("visa", "TCPIP::10.0.0.5::5027::SOCKET"),
        clock="wall", seed=7,
        plant={"drift_nm_per_s": 0.15, "Ångström_note": "non-ASCII key", "surface": {"kind": "step"}},
    )
    save_rig_settings(settings, path)
    text = path.read_text(encoding="utf-8")
    for line in OPERATOR_FILE.splitlines():
        if "#" in line:  # every comment is still there, word for word
            assert line[line.index("#"):] in text, line
    data = tomllib.loads(text)  # still valid TOML
    assert data["calibrated"] == dt.datetime(2026, 3, 1, 9, 30, tzinfo=dt.timezone.utc)
    assert data["service_date"] == dt.date(2026, 2, 14)
    assert data["operators"] == [{"name": "Ana", "since": dt.date(2025, 9, 1)}, {"name": "Jörg"}]
    assert data["zloop"] == {"period_s": 0.03}
    assert '"Ångström_note"' in text  # quoted: a bare key must be ASCII
    assert load_rig_settings(path) == settings
    assert text.index("title =") < text.index("[rig]") < text.index("[[operators]]")  # order kept

    # Saving again with a change: only that value changes.
    settings.seed = 8
    save_rig_settings(settings, path)
    again = path.read_text(encoding="utf-8")
    assert again == text.replace("seed = 7", "seed = 8")

    # Removing the options table and a plant field removes them from the file.
    settings.generator.options = {}
    settings.plant = {"drift_nm_per_s": 0.15}
    save_rig_settings(settings, path)
    assert load_rig_settings(path) == settings
    assert "# The PXI-5421 in slot 2." in path.read_text(encoding="utf-8")


def test_save_into_a_file_with_only_sub_tables_of_rig(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('# header\n[rig.daq] # the DAQ\nbackend = "sim"\n', encoding="utf-8")
    settings = RigSettings(clock="wall", seed=2)
    save_rig_settings(settings, path)
    text = path.read_text(encoding="utf-8")
    assert "# header" in text and "# the DAQ" in text
    assert load_rig_settings(path) == settings


def test_dumps_toml_quotes_non_ascii_keys_and_refuses_what_toml_cannot_hold():
    text = dumps_toml({"plant": {"µ_note": 1.5, "name": "Jörg", "none": None}})
    assert tomllib.loads(text) == {"plant": {"µ_note": 1.5, "name": "Jörg"}}
    import pytest

    from afm_lab.errors import InputError

    with pytest.raises(InputError, match="plant.bad"):
        dumps_toml({"plant": {"bad": object()}})
