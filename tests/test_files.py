"""afm_lab.files: new names only, atomic writes, one writer per folder."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from afm_lab.errors import InputError, InstrumentBusy
from afm_lab.files import (
    LOCK_NAME,
    FolderBusy,
    FolderLock,
    OutputError,
    check_new_file,
    folder_holder,
    save_npy,
    stale_parts,
    write_atomic,
    write_json,
    write_text,
)


def _hidden(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_new_file_written_and_existing_refused_unless_overwrite(tmp_path):
    p = tmp_path / "a.txt"
    assert write_text(p, "one\n") == p
    with pytest.raises(OutputError, match="does not exist yet.*--overwrite") as info:
        write_text(p, "two\n")
    assert isinstance(info.value, InputError) and info.value.field == "path"
    assert p.read_text() == "one\n"
    write_text(p, "two\n", overwrite=True)
    assert p.read_text() == "two\n"
    assert _hidden(tmp_path) == []


def test_missing_folders_are_created(tmp_path):
    p = tmp_path / "x" / "y" / "a.json"
    write_json(p, {"a": 1})
    assert json.loads(p.read_text()) == {"a": 1}


@pytest.mark.parametrize("make, needs", [
    (lambda d: d, "not a folder"),                                  # the path is a folder
    (lambda d: (d / "f").write_text("") or d / "f" / "x.txt", "folders are folders"),  # under a file
    (lambda d: "", "a file path"),
    (lambda d: 5, "a file path"),
])
def test_unwritable_paths_refused_in_one_line(tmp_path, make, needs):
    with pytest.raises(OutputError, match=needs) as info:
        check_new_file(make(tmp_path), "trace-csv")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("trace-csv=")


def test_proc_path_refused_without_traceback():
    with pytest.raises(OutputError):
        write_text("/proc/afm_lab_test.txt", "x")


def test_a_failing_writer_leaves_nothing_under_any_name(tmp_path):
    p = tmp_path / "a.npy"

    def write(fh):
        fh.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutputError, match="no space left"):
        write_atomic(p, write)
    assert list(tmp_path.iterdir()) == []

    def bad(fh):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_atomic(p, bad)
    assert list(tmp_path.iterdir()) == []


def test_npy_round_trip(tmp_path):
    a = np.linspace(-1, 1, 11)
    save_npy(tmp_path / "w.npy", a)
    assert np.array_equal(np.load(tmp_path / "w.npy"), a)


def test_second_lock_in_the_same_process_is_refused_naming_the_holder(tmp_path):
    with FolderLock(tmp_path / "out", owner="afm-lab demo"):
        assert "afm-lab demo" in folder_holder(tmp_path / "out")
        with pytest.raises(FolderBusy, match=r"afm-lab demo \(pid \d+") as info:
            FolderLock(tmp_path / "out", owner="afm-lab tune", requester="the tune").acquire()
        assert isinstance(info.value, InstrumentBusy)
        assert "the tune cannot start" in str(info.value)
    assert folder_holder(tmp_path / "out") is None
    with FolderLock(tmp_path / "out"):  # free again
        pass


HOLDER = textwrap.dedent("""
    import sys, time
    from afm_lab.files import FolderLock
    lock = FolderLock(sys.argv[1], owner="holder process").acquire()
    print("held", flush=True)
    time.sleep(60)
""")


def test_lock_across_processes_and_released_by_kill_9(tmp_path):
    folder = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(FolderBusy, match="holder process"):
            FolderLock(folder).acquire()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5
        while folder_holder(folder) is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        with FolderLock(folder, owner="me"):  # the OS dropped the dead holder's lock
            assert (folder / LOCK_NAME).exists()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_stale_parts_lists_left_over_temporary_files(tmp_path):
    (tmp_path / ".a.txt.1234abcd.part").write_text("x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".r.h5.deadbeef.part").write_bytes(b"x")
    (tmp_path / "keep.part").write_text("not hidden: not ours")
    names = [p.name for p in stale_parts(tmp_path)]
    assert sorted(names) == [".a.txt.1234abcd.part", ".r.h5.deadbeef.part"]
    with FolderLock(tmp_path / "sub"):  # a folder being written is left alone
        assert [p.name for p in stale_parts(tmp_path)] == [".a.txt.1234abcd.part"]


def test_paths_are_normalized_before_anything_is_created(tmp_path):
    from afm_lab.files import check_output_folder, make_folder

    odd = tmp_path / "a" / "x" / ".." / ".." / "a"
    assert check_output_folder(odd) == tmp_path / "a"
    assert make_folder(odd) == tmp_path / "a"
    assert check_new_file(tmp_path / "a" / "y" / ".." / "f.txt") == tmp_path / "a" / "f.txt"
    with FolderLock(tmp_path / "b" / "z" / ".." / ".." / "b"):
        pass
    assert sorted(p.name for p in tmp_path.rglob("*")) == [".afm_lab.lock", "a", "b"]


def test_names_longer_than_the_file_system_allows_are_refused(tmp_path):
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    with pytest.raises(OutputError, match=r"^f='.*' cannot be written: needs names of at most"):
        check_new_file(tmp_path / ("a" * (name_max + 1)), "f")
    with pytest.raises(OutputError, match="temporary name"):
        check_new_file(tmp_path / ("a" * (name_max - 5)), "f")  # fits, but its .part name would not
    with pytest.raises(OutputError, match="a path shorter than"):
        check_new_file(tmp_path / "/".join(["a" * 200] * 25) / "f", "f")
    with pytest.raises(OutputError, match="names of at most"):
        write_text(tmp_path / ("b" * (name_max + 1)) / "f.txt", "x")
    assert list(tmp_path.iterdir()) == []


def test_hint_and_run_files(tmp_path):
    from afm_lab.files import RUN_FILE_HINT, is_hdf5_file

    taken = tmp_path / "t.txt"
    taken.write_text("x")
    with pytest.raises(OutputError, match="pass --overwrite"):
        check_new_file(taken)
    with pytest.raises(OutputError, match="choose a new name") as info:
        check_new_file(taken, hint=RUN_FILE_HINT)
    assert "--overwrite" not in str(info.value)
    h5 = tmp_path / "r.bin"
    h5.write_bytes(b"\0" * 512 + b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # a user block before the signature
    assert is_hdf5_file(h5) and not is_hdf5_file(taken)
    with pytest.raises(OutputError, match="run files are never overwritten"):
        check_new_file(h5, overwrite=True)
    with pytest.raises(OutputError, match="a file path"):
        check_new_file("")
