"""Parameter grids on a Dask cluster with process workers (pickling and worker imports
exercised), per-task failures that keep the finished results, the worker version check
and the warning when ``--scheduler`` cannot be used (issue 18)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.cli.main import main
from afm_lab.errors import InputError
from afm_lab.sim.physics import parallel, studies
from afm_lab.sim.physics.parallel import TaskFailure, run_grid
from afm_lab.sim.physics.params import CantileverModel

distributed = pytest.importorskip("distributed")

MODEL = CantileverModel()
BETAS = np.arange(0.98, 1.02, 0.01)


def _tasks(xs_values=(0.4, 0.6, 0.8)):
    return [dict(model=MODEL, betas=BETAS, xs_norm=xs) for xs in xs_values]


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as c:
        yield c


def test_process_workers_match_serial_and_import_afm_lab(cluster):
    with distributed.Client(cluster.scheduler_address) as client:
        pids = client.run(lambda: __import__("os").getpid())
        assert len(pids) == 2 and __import__("os").getpid() not in pids.values()  # separate processes
        versions = parallel.check_worker_versions(client, cluster.scheduler_address)
        import afm_lab

        assert set(versions.values()) == {afm_lab.__version__}
    res = run_grid(studies.amplitude_sweep, _tasks(), scheduler=cluster.scheduler_address)
    serial = run_grid(studies.amplitude_sweep, _tasks(), executor="serial")
    assert [r.xs_norm for r in res] == [0.4, 0.6, 0.8]
    for a, b in zip(serial, res):  # the SweepResult dataclasses came back pickled, bit for bit
        assert np.array_equal(a.amplitude, b.amplitude)


def test_a_failing_task_keeps_the_finished_results(cluster):
    tasks = _tasks((0.4, -1.0, 0.6))  # xs < 0 is refused by the study on the worker
    with pytest.raises(InputError) as info:
        run_grid(studies.amplitude_sweep, tasks, scheduler=cluster.scheduler_address)
    err = info.value
    assert [type(r).__name__ if r is not None else None for r in err.results] == ["SweepResult", None, "SweepResult"]
    assert [f.index for f in err.failures] == [1]
    assert "task 1" in err.__notes__[0] and "xs_norm=-1.0" in err.__notes__[0]
    kept = run_grid(studies.amplitude_sweep, tasks, scheduler=cluster.scheduler_address, on_error="keep")
    assert isinstance(kept[1], TaskFailure) and kept[1].message.startswith("InputError")
    assert np.array_equal(kept[2].amplitude, err.results[2].amplitude)


def test_failures_are_reported_per_task_locally_too():
    tasks = _tasks((-1.0, 0.5, -2.0))
    for executor in ("serial", "thread"):
        out = run_grid(studies.amplitude_sweep, tasks, executor=executor, on_error="keep")
        assert [type(r).__name__ for r in out] == ["TaskFailure", "SweepResult", "TaskFailure"]
        assert [f.index for f in out if isinstance(f, TaskFailure)] == [0, 2]
    with pytest.raises(InputError, match="on_error"):
        run_grid(studies.amplitude_sweep, tasks, executor="serial", on_error="ignore")


def test_a_worker_with_another_version_is_refused(cluster, monkeypatch):
    import afm_lab

    monkeypatch.setattr(afm_lab, "__version__", "0.0.0-other")
    with pytest.raises(InputError, match="workers running afm_lab 0.0.0-other"):
        run_grid(studies.amplitude_sweep, _tasks(), scheduler=cluster.scheduler_address)


def test_scheduler_with_a_single_xs_warns(cluster, capsys):
    rc = main(["sweep", "--xs", "0.4", "--beta", "0.98:1.02:0.01", "--scheduler", cluster.scheduler_address,
               "--json", "--quiet"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "--scheduler is not used for a single --xs" in err
