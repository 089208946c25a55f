"""The approach's loop gains: kp and ki both or neither, and the controller they describe
built in ``validate``, so the CLI and the GUI refuse it before anything moves."""

from __future__ import annotations

import pytest

from afm_lab.cli.main import main
from afm_lab.errors import InputError
from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.zaxis import make_zloop, pi_controller
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.zcontrol import default_pi_gains


@pytest.fixture
def rig():
    r = build_sim_rig()
    yield r
    r.close()


@pytest.mark.parametrize("gains, missing", [({"kp": 0.05}, "ki"), ({"ki": 0.04}, "kp"), ({"kp": 0.0}, "ki")])
def test_one_gain_without_the_other_is_refused_naming_the_missing_one(rig, gains, missing):
    with pytest.raises(InputError) as err:
        Approach(ApproachParams(**gains)).validate(rig)
    assert err.value.field == missing
    given = next(iter(gains))
    assert given in err.value.limit  # "a value too when kp is given"
    assert not rig.generator.is_running()


def test_gains_the_loop_would_refuse_are_refused_in_validate(rig):
    with pytest.raises(InputError) as err:
        Approach(ApproachParams(kp=0.0, ki=0.0)).validate(rig)
    assert err.value.field == "ki"
    # a filter the parameter's limit allows but the controller does not
    with pytest.raises(InputError) as err:
        Approach(ApproachParams(filter_tau_s=5000.0)).validate(rig)
    assert err.value.field == "filter_tau_s"


def test_both_gains_or_neither_build_the_controller(rig):
    Approach(ApproachParams(kp=0.05, ki=0.04)).validate(rig)
    Approach(ApproachParams()).validate(rig)
    c = pi_controller(0.05, 0.04)
    assert (c.kp, c.ki) == (0.05, 0.04)
    # neither: the chain's PI for the filter given (as the Z panel's default)
    c = pi_controller(None, None, 0.05)
    assert (c.kp, c.ki) == pytest.approx(default_pi_gains(filter_tau_s=0.05))
    assert c.filter_tau_s == 0.05


def test_make_zloop_refuses_a_lone_gain(rig):
    with pytest.raises(InputError, match="ki"):
        make_zloop(rig, 0.0, 0.5, kp=0.05)


def test_cli_refuses_a_lone_kp_in_one_line_with_status_2(capsys):
    status = main(["approach", "--kp", "0.05"])
    err = capsys.readouterr().err
    assert status == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "ki" in err and "kp" in err and "Traceback" not in err


def test_cli_help_says_a_lone_gain_is_refused(capsys):
    with pytest.raises(SystemExit):
        main(["approach", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "Kp without Ki is refused" in out and "also when Ki is empty" not in out


@pytest.mark.parametrize("gains, missing", [(["--kp", "0.05"], "ki"), (["--ki", "0.5"], "kp")])
def test_zloop_cli_refuses_a_lone_gain_like_the_approach(capsys, gains, missing):
    status = main(["zloop", "--duration-s", "1", *gains])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert "a value too when" in err and f"{missing}" in err and "Traceback" not in err, err
