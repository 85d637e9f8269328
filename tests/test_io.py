"""Atomic writes (afford._io)."""

from __future__ import annotations

import pytest

from afford._io import atomic_open, remove_stale_temps


@pytest.mark.parametrize("mode", ["a", "ab", "at"])
def test_atomic_open_refuses_append_which_would_drop_the_old_content(tmp_path, mode):
    path = tmp_path / "log.txt"
    path.write_text("first line\n")
    with pytest.raises(ValueError, match="writes a whole new file"):
        with atomic_open(path, mode) as f:
            f.write(b"second line\n" if "b" in mode else "second line\n")
    assert path.read_text() == "first line\n"  # an append through a fresh temporary file would drop this
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.txt"]


def test_atomic_open_writes_text_and_binary(tmp_path):
    with atomic_open(tmp_path / "a.txt", "w", encoding="utf-8") as f:
        f.write("ok\n")
    with atomic_open(tmp_path / "b.bin", "xb") as f:
        f.write(b"\x00\x01")
    assert (tmp_path / "a.txt").read_text() == "ok\n" and (tmp_path / "b.bin").read_bytes() == b"\x00\x01"


@pytest.mark.parametrize("durable", [True, False])
def test_a_durable_write_syncs_the_file_and_then_its_folder(tmp_path, monkeypatch, durable):
    """A rename survives an OS crash only once the folder's entry is synced too (after the file's data)."""
    import os
    import stat

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)) or real_fsync(fd))
    with atomic_open(tmp_path / "a.json", "w", durable=durable) as f:
        f.write("{}\n")
    assert synced == ([False, True] if durable else [])
    assert (tmp_path / "a.json").read_text() == "{}\n"


def test_remove_stale_temps_removes_the_named_writes_temporaries_only(tmp_path):
    # what a SIGKILL in the middle of atomic_path's write leaves (an exception removes its own)
    for name in (".last.pt.k1ll3d.tmp", ".labels[1].csv.x1y2z3.tmp", ".notes.txt.mine.tmp", "last.pt"):
        (tmp_path / name).write_bytes(b"x")
    remove_stale_temps(tmp_path, ("last.pt", "labels[1].csv"))  # a glob character in a name is taken as is
    assert sorted(p.name for p in tmp_path.iterdir()) == [".notes.txt.mine.tmp", "last.pt"]
    remove_stale_temps(tmp_path)  # a folder only afford writes: every one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    remove_stale_temps(tmp_path / "missing", ("x",))  # nothing there yet: nothing to do
