"""The safety bar from the states that matter at the microscope, operated through the
widgets on the virtual AFM (virtual clock): Esc while an approach runs ends it cancelled
and puts the rig in its configured safe state; WITHDRAW from engaged (the approach ran
to engagement and handed over to its Z loop) leaves the tip out of contact, as the
plant's ground truth (``VirtualAFM.gap_nm``, ``orbit()["min_gap_nm"]``) tells."""

from __future__ import annotations

import pytest
from PySide6.QtCore import Qt

from afm_lab.clock import VirtualClock
from afm_lab.ui.main_window import PANELS, MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.zcontrol import z_command_limits_v

#: Every panel but the studies (they use no instrument).
RIG_PANELS = tuple(p for p in PANELS if p[0] != "studies")


@pytest.fixture
def window(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    assert session.connected, session.message
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=RIG_PANELS)
    qtbot.addWidget(w)
    w.show()
    yield w
    w.close()


def click(qtbot, button) -> None:
    assert button.isVisible() and button.isEnabled(), button.text()
    qtbot.mouseClick(button, Qt.LeftButton)


def _retracted_v(rig) -> float:
    return max(z_command_limits_v()[0], rig.daq.output_range_v(rig.z_channel)[0])


def _start_approach(qtbot, w):
    exp = w.show_panel("experiments")
    exp.choice.setCurrentIndex(exp.choice.findData("approach"))
    exp.validators["approach"].revalidate()
    click(qtbot, exp.start_button)
    assert exp.job is not None
    return exp


@pytest.mark.parametrize("safe_state", ["withdraw", "hold"])
def test_esc_stops_a_running_approach_and_the_rig_ends_in_its_safe_state(qtbot, window, safe_state):
    w = window
    rig = w.session.rig
    rig.safe_state = safe_state
    exp = _start_approach(qtbot, w)
    # well under way: the drive playing, Z the approach's and extending towards the sample
    qtbot.waitUntil(lambda: rig.ownership.holder_of("positioner") == "the approach"
                    and rig.generator.playback().running and rig.z_output_v() > _retracted_v(rig) + 0.05,
                    timeout=60000)
    assert exp.job.is_running()
    w.activateWindow()
    qtbot.keyClick(w, Qt.Key_Escape)  # the STOP shortcut
    qtbot.waitUntil(lambda: w.safety.last_stop is not None, timeout=5000)
    assert not rig.generator.playback().running  # the drive off at once
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=60000)
    assert exp.result is not None and exp.result.status == "cancelled", (exp.job.state, exp.job.error)
    assert not exp.result.engaged and w.session.zloop is None  # no loop handed over
    qtbot.waitUntil(lambda: w.safety.withdraw_job is None or not w.safety.withdraw_job.is_running(),
                    timeout=60000)
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=10000)
    assert not rig.generator.playback().running and not rig.plant.generating
    if safe_state == "withdraw":
        assert w.safety.last_withdraw is not None
        assert rig.z_output_v() == pytest.approx(_retracted_v(rig))
        assert rig.plant.gap_nm() > 0
        assert "withdrawn: Z output" in w.safety.state_label.text()
    else:
        assert w.safety.last_withdraw is None
        assert "safe state: hold" in w.safety.state_label.text()
        held_v = rig.z_output_v()
        rig.clock.sleep(1.0)  # nothing moves Z afterwards
        assert rig.z_output_v() == pytest.approx(held_v, abs=1e-9)


def test_withdraw_from_engaged_leaves_the_tip_out_of_contact(qtbot, window):
    w = window
    rig = w.session.rig
    plant = rig.plant
    exp = _start_approach(qtbot, w)
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=180000)
    assert exp.job.state == "succeeded" and exp.result.status == "completed" and exp.result.engaged
    loop = w.session.zloop
    assert loop is not None and loop.running  # the approach's loop holds the amplitude
    # engaged: tapping, the tip reaching the surface once per cycle
    free_nm = plant.free_amplitude_nm
    assert free_nm > 0 and 0 < plant.gap_nm() < free_nm
    assert plant.orbit()["min_gap_nm"] <= 0.0
    w.safety.refresh()

    click(qtbot, w.safety.withdraw_button)
    job = w.safety.withdraw_job
    assert job is not None
    qtbot.waitUntil(lambda: not job.is_running(), timeout=60000)
    res = w.safety.last_withdraw
    assert res is not None and not loop.running
    assert rig.z_output_v() == pytest.approx(_retracted_v(rig))
    # out of contact: the rest position far above the surface, no part of the orbit touching it
    assert plant.gap_nm() > free_nm + 1000.0
    assert plant.orbit()["min_gap_nm"] > 0.0
    assert not rig.generator.playback().running  # WITHDRAW leaves the drive off
    text = w.safety.state_label.text()
    assert text.startswith("WITHDRAW: withdrawn: Z output") and f"{res.coarse_steps} coarse steps" in text
