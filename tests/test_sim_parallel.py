"""Parameter grids through concurrent.futures and a Dask LocalCluster (issue 2)."""

import threading

import numpy as np
import pytest

from afm_lab.errors import Cancelled, InputError
from afm_lab.sim.physics import studies
from afm_lab.sim.physics.parallel import run_grid
from afm_lab.sim.physics.params import CantileverModel

MODEL = CantileverModel()
BETAS = np.arange(0.98, 1.02, 0.004)


def _tasks():
    return [dict(model=MODEL, betas=BETAS, xs_norm=xs, B=b) for b in (0.0, 2.0) for xs in (0.4, 0.6)]


def test_process_pool_matches_serial_in_order():
    serial = run_grid(studies.amplitude_sweep, _tasks(), executor="serial")
    seen = []
    procs = run_grid(studies.amplitude_sweep, _tasks(), executor="process", max_workers=2,
                     progress=lambda f, s: seen.append(f))
    assert [(r.xs_norm, r.B) for r in procs] == [(0.4, 0.0), (0.6, 0.0), (0.4, 2.0), (0.6, 2.0)]
    for a, b in zip(serial, procs):
        assert np.array_equal(a.amplitude, b.amplitude)
    assert seen[-1] == 1.0 and len(seen) == 4


def test_amplitude_sweeps_threads():
    res = studies.amplitude_sweeps(MODEL, BETAS, [0.4, 0.6], executor="thread", max_workers=2)
    one = studies.amplitude_sweep(MODEL, BETAS, 0.6)
    assert np.array_equal(res[1].amplitude, one.amplitude)


def test_dask_local_cluster():
    import distributed

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        res = run_grid(studies.amplitude_sweep, _tasks()[:2], scheduler=cluster.scheduler_address)
        # The CLI path: afm-lab sweep --scheduler ADDRESS with several xs.
        from afm_lab.cli.main import main

        rc = main(["sweep", "--xs", "0.4,0.6", "--beta", "0.98:1.02:0.004", "--scheduler",
                   cluster.scheduler_address, "--json", "--quiet"])
        assert rc == 0
    serial = run_grid(studies.amplitude_sweep, _tasks()[:2], executor="serial")
    for a, b in zip(serial, res):
        assert np.array_equal(a.amplitude, b.amplitude)


def test_cancel_and_bad_executor():
    ev = threading.Event()
    ev.set()
    with pytest.raises(Cancelled):
        run_grid(studies.amplitude_sweep, _tasks(), executor="thread", cancel=ev)
    with pytest.raises(InputError):
        run_grid(studies.amplitude_sweep, _tasks(), executor="gpu")
    assert run_grid(studies.amplitude_sweep, [], executor="serial") == []


def test_task_error_is_raised():
    with pytest.raises(InputError):
        run_grid(studies.amplitude_sweep, [dict(model=MODEL, betas=[1.0], xs_norm=-1.0)], executor="thread")


def test_sweep_grid_order_and_validation():
    res = studies.sweep_grid(MODEL, BETAS, [0.4, 0.6], [0.0, 2.0], ["forward", "reverse"], executor="thread")
    assert [(r.B, r.direction, r.xs_norm) for r in res][:3] == [(0.0, "forward", 0.4), (0.0, "forward", 0.6),
                                                               (0.0, "reverse", 0.4)]
    assert len(res) == 8
    with pytest.raises(InputError):
        studies.sweep_grid(MODEL, BETAS, [0.4], [100.0])
    with pytest.raises(InputError):
        studies.sweep_grid(MODEL, BETAS, [0.4], directions=["sideways"])
