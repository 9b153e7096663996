"""Atomic file and folder writes: a failed write leaves nothing behind, and nothing facexfer did not write
is ever replaced."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from .errors import OutputError

#: The file that marks a folder as one facexfer wrote, listing what it wrote there (so that the folder
#: may be replaced as a whole while it holds nothing else).
MARKER = ".facexfer-output"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _cannot_write(path: Path, exc: OSError) -> OutputError:
    return OutputError(f"{path}: cannot be written ({exc.strerror or exc})")


def _writable_parent(path: Path, probe: bool = True) -> None:
    """Raise OutputError unless ``path``'s folder exists or can be made, and can be written in."""
    parent = path.parent
    existing = next((p for p in (parent, *parent.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise OutputError(f"{path}: cannot be written: {existing} is a file, not a folder")
    if existing is not None and not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot be written: no permission to write in {existing}")
    if probe and existing is not None:  # the permission bits do not tell all (root, read-only mounts, /sys): try
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".facexfer-probe-", dir=existing))
        except OSError as exc:
            raise _cannot_write(path, exc) from None


def check_output_file(path: str | os.PathLike, probe: bool = True) -> Path:
    """Raise OutputError if a file cannot be written at ``path``; to fail before long work, not after.
    ``probe``: also try making a folder where it goes (what the permission bits do not say)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; expected the path of a file to write")
    _writable_parent(path, probe)
    return path


def _manifest(folder: Path) -> set | None:
    """The names facexfer wrote in ``folder``, from its :data:`MARKER`; None if it has no readable one."""
    try:
        return set(json.loads((folder / MARKER).read_text())["written"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _foreign(folder: Path) -> list[str]:
    """The entries of ``folder`` that facexfer did not write: not in its marker's list, nor folders that are
    facexfer's own outputs (such as pictures rendered into a result folder). Everything, without a marker,
    unless it is an output from before the marker."""
    entries = sorted(p.name for p in folder.iterdir())
    written = _manifest(folder)
    if written is None:
        return [] if _written_before_the_marker(entries) else entries
    return [e for e in entries
            if e != MARKER and e not in written and not ((folder / e).is_dir() and not _foreign(folder / e))]


def _written_before_the_marker(entries) -> bool:
    """A result folder (``result.npz`` and ``landmarks.json``) or pictures folder (PNGs, ``neutral.png``
    among them) that an earlier facexfer wrote without :data:`MARKER`."""
    names = set(entries)
    return {"result.npz", "landmarks.json"} <= names or ("neutral.png" in names and
                                                         all(n.endswith(".png") for n in names))


def check_output_folder(path: str | os.PathLike, probe: bool = True) -> Path:
    """Raise OutputError unless ``path`` can be (re)written as a whole: it does not exist, or it is an empty
    folder or holds only what facexfer wrote there, and it does not hold the working folder. Call it before
    long work. ``probe``: also try making a folder beside it (what the permission bits do not say)."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise OutputError(f"{path}: is a symbolic link to nothing; expected a folder to write the results in")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: is a file; expected a folder to write the results in (a new, empty or "
                          f"earlier facexfer output folder)")
    resolved, cwd = path.resolve(), Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise OutputError(f"{path}: is the working folder or holds it; facexfer replaces its output folder as a "
                          f"whole, so give a folder of its own")
    if path.is_dir():
        foreign = _foreign(path)
        if foreign:
            shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
            raise OutputError(f"{path}: exists and holds files facexfer did not write ({len(foreign)}: {shown}); "
                              f"facexfer replaces its output folder as a whole, so give a new or empty folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise OutputError(f"{path}: cannot be written: no permission to write in it")
    _writable_parent(path, probe)
    return path


def check_not_inside(output: str | os.PathLike, *inputs) -> None:
    """Raise OutputError if writing the folder ``output`` as a whole would replace one of ``inputs``."""
    out = Path(output).resolve()
    for item in inputs:
        p = Path(item).resolve()
        if p == out or out in p.parents:
            raise OutputError(f"{output}: holds {item}, which this command reads; facexfer replaces its output "
                              f"folder as a whole, so give another folder")


def _through_link(path: Path) -> Path:
    """Where a write to ``path`` goes: the file or folder a symbolic link points to, so that the link is
    kept and the results land where it leads (replacing the link itself would leave them beside it)."""
    return path.resolve() if path.is_symlink() else path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; move it into place only on success.

    The temporary file keeps the final suffix so that writers which choose a
    format by file name see the right one.
    """
    path = _through_link(check_output_file(path, probe=False))  # writing it is the test
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + "".join(path.suffixes),
                                   dir=path.parent)
    except OSError as exc:
        raise _cannot_write(path, exc) from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise _cannot_write(path, exc) from None
    finally:
        tmp.unlink(missing_ok=True)


def _writer_prefix(path: Path) -> str:
    """The hidden name a temporary folder for ``path`` starts with: the folder's name, this machine and process
    (so that a later run can tell the folders of a writer that was killed from those of one still writing)."""
    return f".{path.name}.{os.uname().nodename}-{os.getpid()}."


def _remove_stale(path: Path) -> None:
    """Remove the temporary folders for ``path`` that a writer on this machine left when it was killed (SIGKILL,
    out of memory: no clean-up ran); a writer still running, or on another machine, keeps its own."""
    import glob

    host = f"{os.uname().nodename}-"
    for tmp in path.parent.glob(glob.escape(f".{path.name}.{host}") + "*"):
        rest = tmp.name[len(f".{path.name}.{host}"):].split(".")
        if len(rest) != 3 or rest[2] not in ("tmp", "old") or not rest[0].isdigit() or not tmp.is_dir():
            continue
        try:
            os.kill(int(rest[0]), 0)
            continue  # its writer is alive
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except OSError:  # alive, another user's
            continue


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike):
    """Yield a temporary folder beside ``path``; it replaces ``path`` only on success.

    An existing folder at ``path`` is replaced as a whole, so readers never see a mix of old and new
    files; it must be empty or hold only what facexfer wrote there (:func:`check_output_folder`: listed in
    its :data:`MARKER`), so that nothing else is ever deleted.
    """
    path = _through_link(check_output_folder(path, probe=False))  # writing it is the test
    _remove_stale(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=_writer_prefix(path), suffix=".tmp", dir=path.parent))
    except OSError as exc:
        raise _cannot_write(path, exc) from None
    old = None
    try:
        yield tmp
        written = sorted(p.name for p in tmp.iterdir())
        (tmp / MARKER).write_text(json.dumps({"written": written, "note": "written by facexfer, which replaces this "
                                              "folder as a whole if nothing else has been put in it"}) + "\n")
        os.chmod(tmp, 0o777 & ~_umask())
        try:
            if path.exists():
                check_output_folder(path, probe=False)  # nothing else has appeared there meanwhile
                old = Path(tempfile.mkdtemp(prefix=_writer_prefix(path), suffix=".old", dir=path.parent))
                os.replace(path, old / path.name)
            os.replace(tmp, path)
        except BaseException as exc:  # an interrupt between the two moves too
            if old is not None and (old / path.name).exists() and not path.exists():
                os.replace(old / path.name, path)  # put the earlier folder back
            if isinstance(exc, OutputError) or not isinstance(exc, OSError):
                raise
            raise _cannot_write(path, exc) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def beside_checkout(name: str, module_file: str) -> list[Path]:
    """``shared/data/NAME`` beside the working folder, then beside the checkout that holds the facexfer
    module ``module_file`` (the caller's ``__file__``)."""
    checkout = Path(module_file).resolve().parents[1]
    return [root.parent / "shared" / "data" / name for root in (Path.cwd(), checkout)]


def as_path(path, what: str = "path") -> Path:
    """``path`` as a Path, or a TypeError naming what it should have been (pathlib's own does not say which)."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{what} must be a str or a path-like object; got {type(path).__name__}")
    return Path(path)


def copy_beside(files, folder: Path) -> list[str]:
    """Copy ``files``, (absolute path, path relative to a mesh file's folder) pairs, into ``folder`` at their
    relative paths, so that a mesh written there finds them as the original did; returns what could not be
    copied (a path outside that folder, or a file that cannot be read), one sentence each."""
    notes = []
    for source, rel in files:
        rel = Path(rel)
        if rel.is_absolute() or ".." in rel.parts:
            notes.append(f"{rel}: not copied beside the outputs (it is outside the mesh's folder; the outputs "
                         f"name it as the mesh did)")
            continue
        try:
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, folder / rel)
        except OSError as exc:
            notes.append(f"{rel}: could not be copied beside the outputs ({exc.strerror or exc})")
    return notes


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex), read a megabyte at a time."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
