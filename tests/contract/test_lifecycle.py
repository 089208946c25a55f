"""Close: any number of times; afterwards every other method raises ``NotConnected``;
every backend is a context manager (closes on exit, also when the block raises)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.errors import NotConnected
from afm_lab.instruments import selfcheck

#: instrument attribute of the rig -> the calls every one of them must refuse once closed.
CALLS = {
    "generator": {
        "max_sample_rate_hz": lambda g: g.max_sample_rate_hz(),
        "memory_samples": lambda g: g.memory_samples(),
        "waveform_quantum_samples": lambda g: g.waveform_quantum_samples(),
        "min_waveform_samples": lambda g: g.min_waveform_samples(),
        "output_limit_v": lambda g: g.output_limit_v(),
        "configure": lambda g: g.configure(1e6, 0.1),
        "sample_rate_hz": lambda g: g.sample_rate_hz(),
        "gain_v": lambda g: g.gain_v(),
        "write_waveform": lambda g: g.write_waveform("wfa", np.zeros(1000), info={}),
        "delete_waveform": lambda g: g.delete_waveform("wfa"),
        "waveform_names": lambda g: g.waveform_names(),
        "write_script": lambda g: g.write_script(selfcheck.probe_script("wfa")),
        "initiate": lambda g: g.initiate(None),
        "abort": lambda g: g.abort(),
        "send_script_trigger": lambda g: g.send_script_trigger(0),
        "playing": lambda g: g.playing(),
        "playback": lambda g: g.playback(),
        "is_running": lambda g: g.is_running(),
    },
    "digitizer": {
        "max_sample_rate_hz": lambda d: d.max_sample_rate_hz(),
        "max_record_samples": lambda d: d.max_record_samples(),
        "vertical_ranges_vpp": lambda d: d.vertical_ranges_vpp(),
        "configure_vertical": lambda d: d.configure_vertical(d_range(d), 0.0, "0"),
        "configure_horizontal": lambda d: d.configure_horizontal(1e6, 100),
        "configure_trigger": lambda d: d.configure_trigger("immediate"),
        "initiate": lambda d: d.initiate(),
        "send_software_trigger": lambda d: d.send_software_trigger(),
        "acquisition_status": lambda d: d.acquisition_status(),
        "fetch": lambda d: d.fetch(0, 10, timeout_s=1.0),
        "record_info": lambda d: d.record_info(),
        "abort": lambda d: d.abort(),
    },
    "daq": {
        "input_channels": lambda a: a.input_channels(),
        "output_channels": lambda a: a.output_channels(),
        "input_range_v": lambda a: a.input_range_v("ai0"),
        "output_range_v": lambda a: a.output_range_v("ao0"),
        "read": lambda a: a.read("ai0"),
        "write": lambda a: a.write("ao0", 0.0),
        "output_v": lambda a: a.output_v("ao0"),
    },
}

#: A call that needs the session on each instrument (the with-block tests use it; the
#: test above covers every method).
SESSION_CALL = {"generator": "configure", "digitizer": "configure_horizontal", "daq": "read"}


def d_range(d) -> float:
    try:
        return max(d.vertical_ranges_vpp())
    except NotConnected:
        return 4.0


@pytest.mark.parametrize("instrument", sorted(CALLS))
def test_close_twice_is_harmless_and_every_method_then_raises_not_connected(bench, instrument):
    inst = getattr(bench.rig, instrument)
    inst.close()
    inst.close()
    not_refused = []
    for name, call in CALLS[instrument].items():
        try:
            call(inst)
        except NotConnected:
            continue
        except Exception as exc:  # noqa: BLE001 - collected: the message lists every method
            not_refused.append(f"{name}: {type(exc).__name__}: {exc}")
        else:
            not_refused.append(f"{name}: no error")
    assert not not_refused, f"{instrument} after close:\n" + "\n".join(not_refused)


@pytest.mark.parametrize("instrument", sorted(CALLS))
def test_a_with_block_closes_the_instrument_also_when_it_raises(bench, instrument):
    inst = getattr(bench.rig, instrument)
    with pytest.raises(RuntimeError, match="the block's own error"):
        with inst as entered:
            assert entered is inst
            raise RuntimeError("the block's own error")
    with pytest.raises(NotConnected):
        CALLS[instrument][SESSION_CALL[instrument]](inst)
    inst.close()


def test_a_with_block_on_the_rig_closes_every_instrument(bench):
    with bench.rig as rig:
        pass
    for instrument, calls in CALLS.items():
        with pytest.raises(NotConnected):
            calls[SESSION_CALL[instrument]](getattr(rig, instrument))
    rig.close()
