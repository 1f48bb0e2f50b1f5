"""Atomic writes: a failed write leaves nothing behind, the old file survives, temporary files
sit in the target's folder."""

import os
import stat

import numpy as np
import pytest

from jaxfusion.io import atomic as A


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(A.TMP_PREFIX))


def test_atomic_bytes_writes_the_file_with_mode_0644_and_creates_the_folder(tmp_path):
    target = tmp_path / "new" / "folder" / "f.bin"
    assert A.atomic_bytes(target, b"abc") == target
    assert target.read_bytes() == b"abc"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert _leftovers(target.parent) == []


@pytest.mark.parametrize("fsync", [False, True])
def test_a_failure_mid_write_leaves_no_file_and_no_temporary_file(tmp_path, fsync):
    target = tmp_path / "f.json"

    def half(tmp):
        with open(tmp, "wb") as fh:
            fh.write(b"{\"half\":")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        A.atomic_write(target, half, fsync=fsync)
    assert list(tmp_path.iterdir()) == []


def test_the_old_file_survives_a_failed_overwrite(tmp_path):
    target = tmp_path / "f.txt"
    A.atomic_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with A.atomic_path(target) as tmp:
            tmp.write_bytes(b"new, but only half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []
    A.atomic_bytes(target, b"new")
    assert target.read_bytes() == b"new"


def test_the_temporary_file_is_in_the_targets_folder_and_keeps_its_suffix(tmp_path):
    target = tmp_path / "sub" / "state.npz"
    seen = []

    def write(tmp):
        seen.append(tmp)
        assert os.path.dirname(tmp) == str(target.parent)
        assert os.path.basename(tmp).startswith(A.TMP_PREFIX + "state.npz.") and tmp.endswith(".npz")
        assert not target.exists()  # nothing visible under the final name before the rename
        np.savez(tmp, a=np.arange(3))  # np.savez appends ".npz" unless the name ends with it

    A.atomic_write(target, write)
    assert not os.path.exists(seen[0])
    with np.load(target) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert _leftovers(target.parent) == []


def test_atomic_path_with_a_writer_that_replaces_the_temporary_file(tmp_path):
    target = tmp_path / "t.parquet"
    with A.atomic_path(target, fsync=True) as tmp:
        assert tmp.parent == tmp_path and tmp.exists()
        os.remove(tmp)  # some writers delete and recreate their output
        tmp.write_bytes(b"x")
    assert target.read_bytes() == b"x" and _leftovers(tmp_path) == []


def test_pending_file_commits_once_and_discards_cleanly(tmp_path):
    target = tmp_path / "run.rrd"
    target.write_bytes(b"old")
    p = A.PendingFile(target)
    assert p.tmp.parent == tmp_path and p.tmp.exists() and p.tmp.suffix == ".rrd"
    p.tmp.write_bytes(b"recording")
    assert target.read_bytes() == b"old"
    assert p.commit() == target
    assert target.read_bytes() == b"recording" and not p.tmp.exists()
    with pytest.raises(ValueError, match="committed or discarded already"):
        p.commit()
    p.discard()  # a no-op once committed: the target stays
    assert target.read_bytes() == b"recording"

    q = A.PendingFile(target)
    q.tmp.write_bytes(b"abandoned")
    q.discard()
    q.discard()
    assert target.read_bytes() == b"recording" and _leftovers(tmp_path) == []
    with pytest.raises(ValueError, match="committed or discarded already"):
        q.commit()


def test_pending_file_as_a_context_manager(tmp_path):
    target = tmp_path / "m.json"
    with A.PendingFile(target) as p:
        p.tmp.write_text("{}")
    assert target.read_text() == "{}"
    with pytest.raises(KeyError):
        with A.PendingFile(target) as p:
            p.tmp.write_text("{\"broken\"")
            raise KeyError("x")
    assert target.read_text() == "{}" and _leftovers(tmp_path) == []


def test_a_failing_rename_removes_the_temporary_file(tmp_path):
    target = tmp_path / "d"
    target.mkdir()
    (target / "inside").write_bytes(b"")  # a non-empty folder cannot be replaced by a file
    with pytest.raises(OSError):
        A.atomic_bytes(target, b"data")
    assert _leftovers(tmp_path) == [] and (target / "inside").exists()


def test_remove_leftovers_removes_temporary_files_down_to_the_given_depth(tmp_path):
    keep = [tmp_path / "a.npz", tmp_path / "s" / "b.npz", tmp_path / "s" / "t" / "u" / f"{A.TMP_PREFIX}deep"]
    gone = [tmp_path / f"{A.TMP_PREFIX}a.npz.x.npz", tmp_path / "s" / f"{A.TMP_PREFIX}b", tmp_path / "s" / "t" / f"{A.TMP_PREFIX}c"]
    for p in keep + gone:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    assert A.remove_leftovers(tmp_path, depth=3) == sorted(gone)
    assert all(p.exists() for p in keep) and not any(p.exists() for p in gone)


def test_an_unchanged_write_leaves_the_file_untouched_and_a_changed_one_replaces_it(tmp_path):
    f = A.atomic_bytes(tmp_path / "s.json", b"{}")
    st = f.stat()
    assert A.atomic_write_if_changed(f, b"{}") == f
    assert (f.stat().st_ino, f.stat().st_mtime_ns) == (st.st_ino, st.st_mtime_ns)
    A.atomic_write_if_changed(f, b"[]")
    assert f.read_bytes() == b"[]" and f.stat().st_ino != st.st_ino
