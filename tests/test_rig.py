"""Rig builders, rig settings (TOML) and ``afm-lab instruments list``."""

from __future__ import annotations

import dataclasses
import json
import tomllib

import pytest

from afm_lab.cli.main import main
from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config import backends as backends_module
from afm_lab.config.settings import (
    InstrumentSettings,
    RigSettings,
    dumps_toml,
    load_rig_settings,
    save_rig_settings,
)
from afm_lab.errors import DriverMissing, InputError, InstrumentError
from afm_lab.instruments.rig import backend_table, build_rig, build_sim_rig
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.instruments.sim_fgen import SimFgen
from afm_lab.instruments.sim_scope import SimScope
from afm_lab.sim.plant.config import VirtualAFMConfig, plant_config_from
from afm_lab.sim.plant.virtual_afm import VirtualAFM


def test_build_sim_rig_shares_one_plant_and_clock():
    rig = build_sim_rig(seed=7)
    assert isinstance(rig.clock, VirtualClock)
    assert isinstance(rig.plant, VirtualAFM)
    assert rig.plant.config.seed == 7
    assert rig.backend == "sim"
    for inst in (rig.generator, rig.digitizer, rig.daq, rig.positioner):
        assert inst.plant is rig.plant
    assert rig.plant.clock is rig.clock
    assert (rig.error_channel, rig.z_channel) == ("ai0", "ao0")
    clock = VirtualClock(5.0)
    cfg = VirtualAFMConfig(drift_nm_per_s=0.1, seed=3)
    rig2 = build_sim_rig(clock=clock, config=cfg)
    assert rig2.clock is clock and rig2.plant.config is cfg and rig2.plant.time_s == 5.0


def test_build_rig_defaults_to_the_virtual_afm_with_plant_overrides():
    settings = RigSettings(seed=4, plant={"drift_nm_per_s": 0.2, "surface": {"kind": "step", "step_height_nm": 5.0}})
    rig = build_rig(settings)
    assert isinstance(rig.generator, SimFgen) and isinstance(rig.digitizer, SimScope)
    assert isinstance(rig.daq, SimDaq) and isinstance(rig.clock, VirtualClock)
    assert rig.plant.config.drift_nm_per_s == 0.2 and rig.plant.config.seed == 4
    assert rig.plant.config.surface.kind == "step"
    gap0 = rig.plant.gap_nm()
    rig.clock.advance(10.0)
    assert rig.plant.gap_nm() == pytest.approx(gap0 - 2.0)
    rig.close()
    wall = build_rig(RigSettings(clock="wall"))
    assert isinstance(wall.clock, WallClock)


def test_demo_plant_switches_imperfections_on():
    cfg = plant_config_from({"demo": True, "drift_nm_per_s": 0.05}, seed=9)
    assert cfg.quantize and cfg.photodiode_noise_v > 0 and cfg.photodiode_bandwidth_hz
    assert cfg.drift_nm_per_s == 0.05 and cfg.seed == 9
    ideal = plant_config_from({})
    assert not ideal.quantize and ideal.photodiode_noise_v == 0 and ideal.drift_nm_per_s == 0
    with pytest.raises(InputError, match="rig.plant.warp"):
        plant_config_from({"warp": 1})
    with pytest.raises(InputError):
        plant_config_from({"drift_nm_per_s": float("nan")})


def test_ni_backend_without_runtime_raises_driver_missing_and_closes_what_was_opened(monkeypatch):
    closed = []
    monkeypatch.setattr(SimDaq, "close", lambda self: closed.append("daq"))
    # The DAQ is built after the generator, so make the generator the simulated one and
    # the digitizer NI: the failure must close the generator again.
    monkeypatch.setattr(SimFgen, "close", lambda self: closed.append("fgen"))
    settings = RigSettings(digitizer=InstrumentSettings("ni"))
    with pytest.raises(DriverMissing) as info:
        build_rig(settings)
    msg = str(info.value)
    assert "NI-SCOPE" in msg and "--backend sim" in msg
    assert closed == ["fgen"]


def test_ni_generator_message_names_its_runtime():
    with pytest.raises(DriverMissing, match="NI-FGEN"):
        build_rig(RigSettings.with_backend("ni"))


def test_missing_backend_module_is_a_clear_instrument_error(monkeypatch):
    visa = backends_module.BACKENDS["visa"]
    factories = {**visa.factories, "generator": "afm_lab.instruments.no_such_backend:VisaAwg"}
    monkeypatch.setitem(backends_module.BACKENDS, "visa", dataclasses.replace(visa, factories=factories))
    with pytest.raises(InstrumentError, match="not part of this installation.*--backend sim"):
        build_rig(RigSettings(generator=InstrumentSettings("visa")))


def test_settings_validation_names_the_field():
    with pytest.raises(InputError, match="rig.daq.backend"):
        RigSettings(daq=InstrumentSettings("gpib"))
    with pytest.raises(InputError, match="rig.generator.backend"):
        RigSettings(generator=InstrumentSettings("gpib"))
    with pytest.raises(InputError, match="rig.clock"):
        RigSettings(clock="sundial")
    with pytest.raises(InputError):
        RigSettings.with_backend("usb")
    visa = RigSettings.with_backend("visa")
    assert (visa.generator.backend, visa.digitizer.backend, visa.daq.backend) == ("visa", "visa", "visa")
    assert visa.generator.resource_for("generator").startswith("TCPIP::127.0.0.1")
    assert visa.daq.resource_for("daq") == "TCPIP::127.0.0.1::5027::SOCKET"  # serve-sim's DAQ


def test_toml_round_trip_keeps_other_tables(tmp_path):
    path = tmp_path / "afm.toml"
    path.write_text('[zloop]\nperiod_s = 0.03\nname = "pi"\n', encoding="utf-8")
    settings = RigSettings(
        generator=InstrumentSettings("ni", "PXI1Slot2", {"simulate": True}),
        digitizer=InstrumentSettings("visa", 'TCPIP::10.0.0.5::5025::SOCKET'),
        daq=InstrumentSettings("sim"),
        clock="wall",
        seed=11,
        plant={"drift_nm_per_s": 0.15, "quantize": True, "photodiode_bandwidth_hz": 5e6,
               "surface": {"kind": "step", "step_x_nm": 10.0}},
    )
    save_rig_settings(settings, path)
    assert load_rig_settings(path) == settings
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    assert data["zloop"] == {"period_s": 0.03, "name": "pi"}
    assert not (tmp_path / "afm.toml.tmp").exists()


def test_toml_errors_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="existing TOML file"):
        load_rig_settings(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\n", encoding="utf-8")
    with pytest.raises(InputError, match="valid TOML"):
        load_rig_settings(bad)
    bad.write_text('[rig]\nbackend = "sim"\n', encoding="utf-8")
    with pytest.raises(InputError, match="rig.backend"):
        load_rig_settings(bad)
    bad.write_text('[rig.generator]\nbackend = "sim"\nslot = 2\n', encoding="utf-8")
    with pytest.raises(InputError, match="rig.generator.slot"):
        load_rig_settings(bad)


def test_dumps_toml_quotes_and_nests():
    text = dumps_toml({"a": {"s": 'say "hi"\\n', "b": True, "x": [1, 2.5], "none": None,
                             "sub": {"k": -1}}, "top": 3})
    assert tomllib.loads(text) == {"top": 3, "a": {"s": 'say "hi"\\n', "b": True, "x": [1, 2.5], "sub": {"k": -1}}}


def test_backend_table_lists_every_backend_without_opening_anything():
    rows = backend_table()
    pairs = {(r["backend"], r["instrument"]) for r in rows}
    assert {("sim", "generator"), ("ni", "generator"), ("ni", "digitizer"), ("ni", "daq"),
            ("visa", "generator"), ("visa", "digitizer")} <= pairs
    by = {(r["backend"], r["instrument"]): r for r in rows}
    assert by[("sim", "daq")]["runtime_present"] is True
    for inst in ("generator", "digitizer", "daq"):
        row = by[("ni", inst)]
        assert row["importable"] is True  # the module is there; the NI runtime is not
        assert row["runtime_present"] is False
    assert by[("ni", "generator")]["module"] == "afm_lab.instruments.ni_fgen"


def test_cli_instruments_list_json(capsys):
    assert main(["instruments", "list", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    doc = json.loads(out)
    assert set(doc) == {"backends"}
    keys = {"backend", "instrument", "module", "class", "runtime", "importable", "runtime_present", "detail"}
    assert all(set(row) == keys for row in doc["backends"])
    assert {r["backend"] for r in doc["backends"]} == set(backends_module.BACKEND_NAMES)
    assert main(["instruments", "list"]) == 0
    assert "NI-DAQmx" in capsys.readouterr().out
