"""Output safety: atomic writes that never replace what facexfer did not write."""

import os

import pytest

from facexfer import OutputError
from facexfer._files import (MARKER, atomic_folder, atomic_path, check_not_inside, check_output_file,
                             check_output_folder)


def _write(folder, name="a.txt"):
    with atomic_folder(folder) as tmp:
        (tmp / name).write_text("x")


def test_a_folder_facexfer_wrote_is_replaced_whole_and_marked(tmp_path):
    out = tmp_path / "out"
    _write(out, "first.txt")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "first.txt"]
    _write(out, "second.txt")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "second.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary or old folder left


def test_what_a_killed_writer_left_is_removed_by_the_next_write_and_nothing_else(tmp_path):
    """A writer killed mid-write (SIGKILL: no clean-up runs) leaves its hidden temporary folder; the next write
    of the same folder removes it. A writer still running, one on another machine, and other files stay."""
    import subprocess
    import sys

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a process id that has ended
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        host = os.uname().nodename
        left = {f".out.{host}-{gone.pid}.k1ll3d00.tmp": "stale", f".out.{host}-{gone.pid}.k1ll3d01.old": "stale",
                f".out.{host}-{alive.pid}.runn1ng0.tmp": "kept", f".out.other-host-{gone.pid}.elsewh3r.tmp": "kept",
                ".out.mine.tmp": "kept", f".outer.{host}-{gone.pid}.n0tth1s0.tmp": "kept"}
        for name in left:
            (tmp_path / name).mkdir()
            (tmp_path / name / "jawOpen.obj").write_text("half")
        _write(tmp_path / "out")
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["out"] + [n for n, v in left.items() if v == "kept"])
        # the writer's own temporary folder is named so (this machine, this process)
        with atomic_folder(tmp_path / "new") as tmp:
            assert tmp.name.startswith(f".new.{host}-{os.getpid()}.") and tmp.name.endswith(".tmp")
    finally:
        alive.kill()
        alive.wait()


def test_an_empty_folder_and_earlier_outputs_without_the_marker_are_replaced(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "result").mkdir()
    for name in ("result.npz", "landmarks.json", "jawOpen.obj"):
        (tmp_path / "result" / name).write_text("x")
    (tmp_path / "pictures").mkdir()
    for name in ("neutral.png", "jawOpen.png"):
        (tmp_path / "pictures" / name).write_text("x")
    for name in ("empty", "result", "pictures"):
        _write(tmp_path / name)
        assert sorted(p.name for p in (tmp_path / name).iterdir()) == [MARKER, "a.txt"]


def test_a_folder_with_other_files_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "scans"
    out.mkdir()
    (out / "head.obj").write_text("v 0 0 0")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "me.png").write_text("x")  # PNGs, but not a pictures folder facexfer wrote
    for folder in (out, tmp_path / "photos"):
        with pytest.raises(OutputError, match=r"exists and holds files facexfer did not write \(1: (head\.obj|me\.png)\)"):
            with atomic_folder(folder):
                raise AssertionError("the body must not run")
    assert (out / "head.obj").read_text() == "v 0 0 0"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos", "scans"]


def test_a_file_or_the_working_folder_is_refused_as_an_output_folder(tmp_path, monkeypatch):
    (tmp_path / "f.txt").write_text("keep")
    with pytest.raises(OutputError, match=r"f\.txt: is a file; expected a folder"):
        check_output_folder(tmp_path / "f.txt")
    with pytest.raises(OutputError, match=r"cannot be written: .*f\.txt is a file, not a folder"):
        check_output_folder(tmp_path / "f.txt" / "out")
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    for path in (".", tmp_path):
        with pytest.raises(OutputError, match="is the working folder or holds it"):
            check_output_folder(path)
    assert (tmp_path / "f.txt").read_text() == "keep"


def test_output_files_are_checked_before_the_work(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match=r"d: is a folder; expected the path of a file"):
        check_output_file(tmp_path / "d")
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match=r"f is a file, not a folder"):
        with atomic_path(tmp_path / "f" / "g.npz"):
            raise AssertionError("the body must not run")
    assert check_output_file(tmp_path / "new" / "g.npz") == tmp_path / "new" / "g.npz"


def test_an_output_must_not_hold_what_the_command_reads(tmp_path):
    check_not_inside(tmp_path / "out", tmp_path / "head.obj")
    for inside in (tmp_path / "out", tmp_path / "out" / "head.obj", tmp_path / "out" / "a" / "b"):
        with pytest.raises(OutputError, match="which this command reads"):
            check_not_inside(tmp_path / "out", inside)


def test_a_failed_move_into_place_is_an_output_error_and_keeps_the_old_folder(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _write(out, "old.txt")
    real = os.replace

    def failing(src, dst):
        if str(src).endswith(".tmp"):
            raise OSError(28, "No space left on device")
        return real(src, dst)
    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(OutputError, match=r"out: cannot be written \(No space left on device\)"):
        _write(out, "new.txt")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_what_is_put_in_an_output_folder_afterwards_keeps_it_from_being_replaced(tmp_path):
    out = tmp_path / "out"
    _write(out, "result.txt")
    _write(out / "views", "front.png")  # facexfer's own output inside it, as `render RES -o RES/views` makes
    _write(out, "again.txt")  # still only facexfer's: replaced
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "again.txt"]
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"holds files facexfer did not write \(1: notes\.txt\)"):
        _write(out)
    assert (out / "notes.txt").read_text() == "mine"


def test_a_dangling_link_is_refused(tmp_path):
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    with pytest.raises(OutputError, match="is a symbolic link to nothing"):
        check_output_folder(tmp_path / "link")


def test_a_linked_output_folder_or_file_is_written_where_the_link_leads(tmp_path):
    (tmp_path / "disk").mkdir()
    (tmp_path / "out").symlink_to(tmp_path / "disk")
    _write(tmp_path / "out", "first.txt")
    _write(tmp_path / "out", "second.txt")  # replaced as a whole, still through the link
    assert (tmp_path / "out").is_symlink() and (tmp_path / "out").resolve() == (tmp_path / "disk").resolve()
    assert sorted(p.name for p in (tmp_path / "disk").iterdir()) == [MARKER, "second.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disk", "out"]  # no temporary or old folder left
    (tmp_path / "disk" / "mine.txt").write_text("mine")  # the folder it leads to is guarded as any other
    with pytest.raises(OutputError, match=r"holds files facexfer did not write \(1: mine\.txt\)"):
        _write(tmp_path / "out")
    (tmp_path / "real.txt").write_text("old")
    (tmp_path / "file.txt").symlink_to(tmp_path / "real.txt")
    with atomic_path(tmp_path / "file.txt") as tmp:
        tmp.write_text("new")
    assert (tmp_path / "file.txt").is_symlink() and (tmp_path / "real.txt").read_text() == "new"


def test_a_place_that_refuses_writes_despite_its_permissions_is_found_before_the_work(tmp_path, monkeypatch):
    import errno
    import tempfile

    # root passes every permission check; a read-only mount or /sys still refuses: the check tries
    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    for check in (check_output_folder, check_output_file):
        with pytest.raises(OutputError, match=r"out: cannot be written \(Read-only file system\)"):
            check(tmp_path / "out")
    monkeypatch.undo()
    check_output_folder(tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # the probe leaves nothing
