"""Provenance: git commit and dirty state of a temporary repository, package versions,
and what run files record."""

import json
import shutil
import subprocess

import h5py
import numpy as np
import pytest

import afm_lab
from afm_lab import provenance as prov
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, open_run

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="git not installed")


def _git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


@pytest.fixture
def repo(tmp_path):
    r = tmp_path / "repo"
    r.mkdir()
    _git(r, "init", "-q")
    _git(r, "config", "user.email", "t@example.org")
    _git(r, "config", "user.name", "t")
    (r / "a.txt").write_text("one\n")
    _git(r, "add", "a.txt")
    _git(r, "commit", "-qm", "first")
    prov.git_state.cache_clear()
    prov._provenance.cache_clear()
    yield r
    prov.git_state.cache_clear()
    prov._provenance.cache_clear()


def test_commit_and_dirty_follow_the_repository_state(repo):
    head = _git(repo, "rev-parse", "HEAD")
    assert prov.git_state(repo) == {"commit": head, "dirty": False}
    (repo / "untracked.txt").write_text("x")  # untracked files do not make it dirty
    prov.git_state.cache_clear()
    assert prov.git_state(repo) == {"commit": head, "dirty": False}
    (repo / "a.txt").write_text("two\n")
    prov.git_state.cache_clear()
    assert prov.git_state(repo) == {"commit": head, "dirty": True}
    _git(repo, "commit", "-qam", "second")
    prov.git_state.cache_clear()
    new_head = _git(repo, "rev-parse", "HEAD")
    assert new_head != head and prov.git_state(repo) == {"commit": new_head, "dirty": False}
    _git(repo, "rm", "-q", "--cached", "a.txt")  # a staged change counts too
    prov.git_state.cache_clear()
    assert prov.git_state(repo)["dirty"] is True


def test_not_a_checkout_gives_none(tmp_path, repo):
    plain = tmp_path / "plain"
    plain.mkdir()
    assert prov.git_state(plain) == {"commit": None, "dirty": None}
    sub = repo / "pkg"  # inside some other repository, but not its top: not our checkout
    sub.mkdir()
    assert prov.git_state(sub) == {"commit": None, "dirty": None}


def test_cached_per_process(repo):
    first = prov.git_state(repo)
    (repo / "a.txt").write_text("changed\n")
    assert prov.git_state(repo) == first  # the state the process started with


def test_package_versions_and_provenance_keys():
    v = prov.package_versions(("numpy", "h5py", "surely-not-installed-pkg"))
    assert v["numpy"] == np.__version__ and v["h5py"] == h5py.__version__
    assert v["surely-not-installed-pkg"] is None
    p = prov.provenance()
    assert p["software_version"] == afm_lab.__version__
    assert set(p["packages"]) == set(prov.PACKAGES)
    assert p["python"].count(".") == 2
    json.dumps(p)  # JSON-able as it is


def test_run_file_records_the_state_of_the_source_tree(repo, tmp_path, monkeypatch):
    """Point afm_lab's source root at the temporary repository: the run file carries that
    repository's commit and dirty flag, in the root attributes and provenance_json."""
    monkeypatch.setattr(prov, "SOURCE_ROOT", repo.resolve())
    (repo / "a.txt").write_text("modified\n")
    head = _git(repo, "rev-parse", "HEAD")
    rec = Record(volts=np.zeros(8), sample_rate_hz=1e6)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("r", rec)
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f.attrs["git_commit"] == head and bool(f.attrs["git_dirty"]) is True
        assert f.attrs["software_version"] == afm_lab.__version__
        assert f["provenance"].attrs["numpy_version"] == np.__version__
        assert f["provenance"].attrs["h5py_version"] == h5py.__version__
    data = open_run(tmp_path / "r.h5")
    assert data.provenance["git_commit"] == head and data.provenance["git_dirty"] is True
    assert data.provenance["packages"]["scipy"] is not None
    assert data.summary()["provenance"]["git_commit"] == head


def test_run_file_without_a_checkout(tmp_path, monkeypatch):
    plain = tmp_path / "site-packages"
    plain.mkdir()
    prov.git_state.cache_clear()
    prov._provenance.cache_clear()
    monkeypatch.setattr(prov, "SOURCE_ROOT", plain)
    try:
        with RunWriter(tmp_path / "r.h5") as run:
            run.add_result("x", {"a": 1})
        with h5py.File(tmp_path / "r.h5", "r") as f:
            assert f.attrs["git_commit"] == "" and "git_dirty" not in f.attrs
        assert open_run(tmp_path / "r.h5").provenance["git_commit"] is None
    finally:
        prov.git_state.cache_clear()
        prov._provenance.cache_clear()
