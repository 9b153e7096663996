"""Many heads at once: ``facexfer batch``, on a local pool of worker processes or a Dask cluster.

Each head is one task: read the head, run the pipeline, check the result (:func:`facexfer.quality.assess`),
write it to ``OUT/<name>/`` as ``facexfer transfer`` does (atomically), and return a record of it. A
worker loads the generic once, from a path it can read, and keeps it for every head it is given. The
records become ``OUT/report.json`` and ``OUT/report.csv``.

Nothing is lost and nothing is redone: a head that is refused or raises is recorded with its message
and the others go on; a worker that dies (killed, out of memory) has its head tried once more on
another; a head whose record says it was done with the same input bytes, options, generic and facexfer
version is skipped (``force`` redoes it); an interrupted batch keeps the heads it finished and leaves no
partial folder. The workers must see the inputs, the generic and ``OUT`` at the same paths (one machine,
or a shared file system).

Where it runs: ``workers`` processes here (default one per core), or a Dask distributed cluster
(``scheduler``: an address, or ``"local"`` for a :class:`dask.distributed.LocalCluster` started here),
the ``dask`` extra. Each worker runs one head at a time with one BLAS thread, so the heads in flight use
the cores between them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import sys
import textwrap
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from ._checks import counted
from .errors import FacexferError

__all__ = ["Head", "BatchReport", "collect", "run_batch", "REPORT_FIELDS", "STATE"]

#: The batch's own records, inside OUT: one JSON per head, and the folders in flight.
STATE = ".facexfer-batch"
#: Columns of report.csv, in order (report.json has the same and the checks' values in full).
REPORT_FIELDS = ("name", "input", "status", "skipped", "message", "quality", "failed_checks", "attempts", "seconds",
                 "landmarks_low_confidence", "landmarks_reason", "uneven_stretch", "fit_residual", "covered",
                 "eyes_close_L", "eyes_close_R", "jaw_opens", "lips_meet", "flipped", "tolerated", "output_notes",
                 "output", "worker", "peak_memory_mb", "landmarks_check", "fit_check", "covered_check", "unfolded_check")
#: The checks whose name is one of their values' (covered) or says little alone: their column is NAME_check.
_CHECK_COLUMNS = {"landmarks": "landmarks_check", "fit": "fit_check", "covered": "covered_check",
                  "unfolded": "unfolded_check"}
_ENV_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class Head:
    """One head of a batch: where it is, what it is called in ``OUT``, and its own options.

    Attributes
    ----------
    name : str
        Its folder in ``OUT`` (unique in the batch).
    path : Path
    expressions : list of str, optional
        Its expressions (default: the batch's).
    landmarks : list, optional
        Known landmarks (k, 3) in the generic's order: detection is skipped.
    """

    name: str
    path: Path
    expressions: list | None = None
    landmarks: list | None = None
    named: bool = False  # the name a manifest gave: kept as it is


@dataclass
class BatchReport:
    """What a batch did: a record per head (the rows of report.json) and the folder it wrote."""

    out: Path
    records: list = field(default_factory=list)
    interrupted: bool = False

    def count(self, status: str) -> int:
        """How many heads have ``status`` (done, rejected, refused, failed, not run: a stopped batch's)."""
        return sum(r["status"] == status for r in self.records)

    def summary(self) -> str:
        """One line: how many heads, how many of each status, and how many were skipped as done before."""
        parts = [f"{self.count(s)} {s}" for s in ("done", "rejected", "refused", "failed", "not run") if self.count(s)]
        skipped = sum(bool(r.get("skipped")) for r in self.records)
        return (f"{counted(len(self.records), 'head')}: {', '.join(parts)}"
                + (f"; {skipped} skipped (done before, with the same input, options and generic)" if skipped else "")
                + (" (interrupted)" if self.interrupted else ""))


def _mesh_suffix(path: Path) -> bool:
    from .io import GLTF_SUFFIXES, MESH_FORMATS

    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return bool(suffixes) and (suffixes[-1] in MESH_FORMATS or suffixes[-1] in GLTF_SUFFIXES)


def _stem(path: Path) -> str:
    """The name without its mesh suffix (and ``.gz``): head.obj.gz -> head, mr.smith.ply -> mr.smith."""
    name = path.name[:-3] if path.name.lower().endswith(".gz") else path.name
    return Path(name).stem


def collect(inputs, skip=None) -> list[Head]:
    """The heads of ``inputs``: mesh files, folders (every mesh file in them, recursively, by extension),
    and manifests (``.csv`` with a ``path`` column, or ``.json``: a list of objects with ``path``; each
    optionally with ``name``, ``expressions`` (comma-separated in a CSV) and ``landmarks`` (a JSON file of
    landmark name -> [x, y, z], or the list itself in JSON); relative paths are from the manifest's folder).

    Names are the files' stems; heads of one stem are told apart by the folders they are in. ``inputs`` may
    be one path. ``skip``: a folder not looked into (a batch's ``OUT`` inside an input folder: its outputs
    are not heads).

    Raises
    ------
    FacexferError
        An input that does not exist or is of no known kind, a manifest without paths, two heads given
        one name in a manifest, or no heads at all.
    """
    from ._files import MARKER, as_path

    if isinstance(inputs, (str, os.PathLike)):  # one path, not its characters
        inputs = [inputs]
    skip = None if skip is None else Path(skip).resolve()
    heads = []
    for item in inputs:
        p = as_path(item, "a batch input")
        if p.is_dir():
            # a folder facexfer wrote (a result, an earlier batch's head) holds outputs, not heads
            written = {m.parent.resolve() for m in p.rglob(MARKER)}
            found = sorted(q for q in p.rglob("*") if q.is_file() and _mesh_suffix(q)
                           and not any(part.startswith(".") for part in q.relative_to(p).parts)
                           and not (skip is not None and skip in q.resolve().parents)
                           and not written.intersection(q.resolve().parents))
            heads += [Head(_stem(q), q) for q in found]
        elif p.is_file() and p.suffix.lower() in (".csv", ".json") and not _mesh_suffix(p):
            heads += _manifest(p)
        elif p.is_file() and _mesh_suffix(p):
            heads.append(Head(_stem(p), p))
        elif not p.exists():
            raise FacexferError(f"{p}: no such file or folder (a batch input is a mesh file, a folder of them, or "
                                f"a manifest .csv/.json)")
        else:
            raise FacexferError(f"{p}: not a mesh file, a folder or a manifest (.csv or .json)")
    if not heads:
        raise FacexferError(f"no heads found in {', '.join(map(str, inputs))} (mesh files: OBJ, PLY, STL, OFF, glTF, "
                            f"optionally .gz)")
    return _unique(_once(heads))


def _once(heads: list) -> list:
    """Each file once: a file given again (twice on the command line, or in a folder given as well) as the same
    head, with the same options, is one head (it would write one folder twice)."""
    seen, out = set(), []
    for h in heads:
        key = (h.path.resolve(), h.name, json.dumps(h.expressions), json.dumps(h.landmarks, default=str))
        if key not in seen:
            seen.add(key)
            out.append(h)
    return out


#: Names in OUT that are the batch's own, not a head's.
RESERVED = ("rejected", "report.json", "report.csv", "contact_sheet.png", STATE)


def _unique(heads: list) -> list:
    """Names made unique: a stem shared by several files gets its folders' names before it; a name that is
    one of the batch's own files gets ``_head`` after it."""
    for h in heads:
        if h.name in RESERVED or h.name.startswith("."):
            h.name = h.name.lstrip(".") + "_head"
    seen = {}
    for h in heads:
        seen.setdefault(h.name, []).append(h)
    for name, group in seen.items():
        if len(group) < 2:
            continue
        paths = {h.path.resolve() for h in group}
        if len(paths) < len(group) and any(h.name != _stem(h.path) for h in group):
            raise FacexferError(f"two heads are named {name!r}; give each its own name")
        # the folders above each file, the closest first, as far up as tells them apart (never the root: the
        # name is a folder in OUT)
        folders = [h.path.resolve().parent.parts[1:] for h in group]
        for depth in range(1, max(len(f) for f in folders) + 1):
            names = ["__".join(f[max(0, len(f) - depth):] + (name,)) for f in folders]
            if len(set(names)) == len(names):
                break
        else:  # one folder, one stem: head.obj and head.ply, told apart by their format
            names = [f"{name}_{h.path.name[len(_stem(h.path)):].lstrip('.').replace('.', '_').lower()}" for h in group]
        if len(set(names)) < len(names):
            raise FacexferError(f"heads named {name!r} cannot be told apart by their folders "
                                f"({', '.join(str(h.path) for h in group)}); name them in a manifest")
        for h, n in zip(group, names):
            h.name = n
    return heads


#: What a manifest's row (or JSON entry) may hold.
MANIFEST_KEYS = ("path", "name", "expressions", "landmarks")


def _manifest(path: Path) -> list[Head]:
    """The heads a manifest lists; every row's problems are said at once (a missing file, an unknown column, a
    landmarks file that cannot be read, a name given twice), so that a long manifest is mended in one go."""
    base = path.parent
    csv_file = path.suffix.lower() != ".json"
    try:
        text = path.read_text(encoding="utf-8-sig")
        if not csv_file:
            entries = json.loads(text)
            if isinstance(entries, dict):
                entries = entries.get("heads")
            lines = None
        else:
            reader = csv.DictReader(io.StringIO(text))
            entries, lines = [], []
            for row in reader:
                entries.append(row)
                lines.append(reader.line_num)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, csv.Error) as exc:
        raise FacexferError(f"{path}: cannot be read as a manifest ({exc})") from None
    if not isinstance(entries, list) or not entries:
        raise FacexferError(f"{path}: a manifest lists heads: a CSV with a 'path' column, or JSON: a list of "
                            f"{{\"path\": ...}} (or {{\"heads\": [...]}}); found none")
    if csv_file:
        # a column without a name (pandas' index, a trailing comma) holds nothing a head needs
        columns = [c for c in entries[0] if c]
        entries = [{k: v for k, v in e.items() if k or k is None} for e in entries]
        if "path" not in columns:
            raise FacexferError(f"{path}: a CSV manifest has a 'path' column; its columns are "
                                f"{', '.join(repr(c) for c in columns)}")
        unknown = [c for c in columns if c not in MANIFEST_KEYS]
        if unknown:  # an option in a misspelt column would be lost without a word
            raise FacexferError(f"{path}: unknown column{'s' if len(unknown) > 1 else ''} "
                                f"{', '.join(repr(c) for c in unknown)}; a manifest's columns are "
                                f"{', '.join(MANIFEST_KEYS)}")
    heads, names, problems = [], {}, []
    for i, e in enumerate(entries):
        where = f"line {lines[i]}" if csv_file else f"entry {i + 1}"
        if csv_file and None in e:
            problems.append(f"{where}: has {len(e[None])} more cell{'s' if len(e[None]) > 1 else ''} than the header")
            continue
        if not isinstance(e, dict) or not e.get("path"):
            problems.append(f"{where}: has no path")
            continue
        unknown = [k for k in e if k not in MANIFEST_KEYS]
        if unknown:
            problems.append(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} "
                            f"{', '.join(repr(k) for k in unknown)} (a head's are {', '.join(MANIFEST_KEYS)})")
            continue
        p = Path(e["path"]) if Path(e["path"]).is_absolute() else base / e["path"]
        if not p.is_file():
            problems.append(f"{where}: {p} is not a file")
            continue
        expressions = e.get("expressions") or None
        if isinstance(expressions, str):
            expressions = [n.strip() for n in expressions.split(",") if n.strip()]
        landmarks = e.get("landmarks") or None
        if isinstance(landmarks, str):
            lp = Path(landmarks) if Path(landmarks).is_absolute() else base / landmarks
            try:
                landmarks = json.loads(lp.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                problems.append(f"{where}: landmarks {lp} cannot be read ({exc})")
                continue
        if isinstance(landmarks, dict):
            landmarks = {"names": list(landmarks), "positions": list(landmarks.values())}
        name = e.get("name") or _stem(p)
        if not isinstance(name, str) or name in (".", "..") or any(c in name for c in "/\\\0"):
            problems.append(f"{where}: name {name!r} is not a folder name: a head's name is its folder in the "
                            f"batch's output, one name without '/' or '\\' (and not '.' or '..')")
            continue
        if name in names and e.get("name"):
            problems.append(f"{where}: name {name!r} is also {names[name]}'s; give each head its own name")
            continue
        names[name] = where
        heads.append(Head(name, p, expressions, landmarks, named=bool(e.get("name"))))
    if problems:
        shown = problems[:20]
        raise FacexferError(f"{path}: {counted(len(problems), 'row')} to mend before the batch runs:\n  "
                            + "\n  ".join(shown) + (f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""))
    return heads


def _key(head: Head, settings: dict, generic_sha: str) -> str:
    """What decides a head's result: its bytes, its options, the batch's, the generic, facexfer's version."""
    from . import __version__

    from ._files import file_sha256

    facts = {"input": file_sha256(head.path), "expressions": head.expressions, "landmarks": head.landmarks,
             "settings": settings, "generic": generic_sha, "facexfer": __version__}
    return hashlib.sha256(json.dumps(facts, sort_keys=True, default=str).encode()).hexdigest()


# ---- in the worker ----------------------------------------------------------------------------------------

_GENERICS: dict = {}


def _generic(path: str):
    """The generic at ``path``, loaded once per worker process (again if the file changes)."""
    from .generic import GenericModel

    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _GENERICS:
        _GENERICS.clear()
        _GENERICS[key] = GenericModel.load(path)
    return _GENERICS[key]


def _landmark_positions(generic, landmarks):
    import numpy as np

    if landmarks is None:
        return None
    if isinstance(landmarks, dict):  # name -> point, in any order: the generic's order
        by = dict(zip(landmarks["names"], landmarks["positions"]))
        missing = [n for n in generic.landmark_names if n not in by]
        if missing:
            raise FacexferError(f"known landmarks lack {', '.join(missing)}; the generic has "
                                f"{', '.join(generic.landmark_names)}")
        landmarks = [by[n] for n in generic.landmark_names]
    try:
        return np.array(landmarks, dtype=float)
    except (TypeError, ValueError):
        raise FacexferError(f"known landmarks must be [x, y, z] numbers, one point per landmark; got "
                            f"{str(landmarks)[:80]}") from None


def run_head(head: Head, generic_path: str, out: str, settings: dict, key: str) -> dict:
    """One head, start to finish, in whichever process runs it; returns its record (never raises for a bad
    head: a refusal or an error is the record's status and message)."""
    import resource

    from .mesh import MeshError
    from .pipeline import transfer
    from .quality import assess

    out = Path(out)
    state = out / STATE
    claim = state / "running" / f"{head.name}.json"
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename, "started": time.time()}))
    rec = {"name": head.name, "input": str(Path(head.path).resolve()), "key": key, "worker": f"{os.uname().nodename}:{os.getpid()}",
           "started": time.time()}
    start = time.perf_counter()
    try:
        generic = _generic(generic_path)
        result = transfer(generic, head.path, expressions=head.expressions or settings.get("expressions"),
                          landmarks=_landmark_positions(generic, head.landmarks))
        q = assess(result)
        rejected = settings.get("min_quality") is not None and q["score"] < settings["min_quality"]
        folder = out / "rejected" / head.name if rejected else out / head.name
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as said:  # what the outputs leave out: into the report
            warnings.simplefilter("always")
            result.save(folder, format=settings.get("format", "glb"), names=settings.get("names", "ict"),
                        unit=settings.get("unit", "auto"), sparse=settings.get("sparse", False),
                        topology=settings.get("topology", "target"))
        prefix = f"{folder}: "  # the save's notes name the folder first
        output_notes = [str(w.message)[len(prefix):] for w in said if str(w.message).startswith(prefix)]
        timings = {**result.timings, "writing": time.perf_counter() - t0}
        lm = result.landmarks
        tolerated = list(result.tolerated)
        if result.missing_openings:
            tolerated.append(f"closed near {', '.join(result.missing_openings)}")
        rec.update(status="rejected" if rejected else "done",
                   message=_rejection(q["score"], settings["min_quality"], q["failed"]) if rejected else "",
                   quality=q["score"], failed_checks=q["failed"], checks=q["checks"], values=q["values"],
                   timings=timings, landmarks_low_confidence=bool(lm.low_confidence), landmarks_reason=lm.reason or "",
                   tolerated=tolerated, output_notes=output_notes, output=str(folder.relative_to(out)))
    except (FacexferError, MeshError) as exc:
        rec.update(status="refused", message=str(exc))
    except MemoryError:
        rec.update(status="failed", message="out of memory")
    except Exception as exc:  # a bug or an unforeseen input: recorded, the batch goes on
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        rec.update(status="failed", message=f"{type(exc).__name__}: {exc} (at {Path(frame.filename).name}:"
                                              f"{frame.lineno})")
    rec["seconds"] = time.perf_counter() - start
    rec["finished"] = time.time()
    rec["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    _write_record(state, rec)
    claim.unlink(missing_ok=True)
    return rec


def _write_record(state: Path, rec: dict) -> None:
    from ._files import atomic_path

    with atomic_path(state / "heads" / f"{rec['name']}.json") as tmp:
        tmp.write_text(json.dumps(rec, indent=1, default=_plain))


def _plain(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _worker_main(conn, generic_path):  # pragma: no cover - runs in the worker processes
    _generic(generic_path)
    conn.send(("ready", None))
    while True:
        try:
            task = conn.recv()
        except EOFError:  # the parent is gone
            return
        if task is None:
            return
        conn.send(("done", run_head(*task)))


#: What a worker process runs: the parent's import path, then the worker loop on the connection it was given.
#: Ctrl-C is the parent's to handle (it stops the workers), so the worker ignores it from its first line.
_WORKER_CODE = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                "import json, sys; fd, generic_path, sys.path[:] = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])\n"
                "from multiprocessing.connection import Connection\n"
                "from facexfer.batch import _worker_main; _worker_main(Connection(fd), generic_path)\n")


class _Worker:
    """A worker process of the local pool, started as a fresh interpreter that imports facexfer alone.

    Not multiprocessing's spawn: that runs the caller's ``__main__`` again in every worker, so a script that
    calls :func:`run_batch` without an ``if __name__ == "__main__":`` guard would start workers that start
    workers. The process's pidfd (where the system has them) tells the parent it ended, as does the pipe.
    """

    def __init__(self, generic_path: str):
        import multiprocessing as mp
        import subprocess

        self.conn, child = mp.Pipe()
        env = {**os.environ, **{k: "1" for k in _ENV_THREADS}}  # one BLAS thread: the heads in flight share the cores
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", _WORKER_CODE, str(child.fileno()), generic_path,
                                          json.dumps(sys.path)], pass_fds=(child.fileno(),), env=env,
                                         stdin=subprocess.DEVNULL)
        finally:
            child.close()
        self.ready = False
        self.task = None
        try:
            self.sentinel = os.pidfd_open(self.proc.pid)
        except (AttributeError, OSError):  # no pidfds: the pipe's end alone says the worker is gone
            self.sentinel = None

    def waitables(self) -> list:
        return [self.conn] + ([self.sentinel] if self.sentinel is not None else [])

    @property
    def exitcode(self):
        return self.proc.poll()

    def end(self, timeout: float | None = None, kill: bool = False) -> None:
        """Wait for the process to end (at most ``timeout``, then terminate it; at once with ``kill``)."""
        import subprocess

        if kill and self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            self.proc.wait()
        self.conn.close()
        if self.sentinel is not None:
            os.close(self.sentinel)
            self.sentinel = None


# ---- in the parent ----------------------------------------------------------------------------------------

def _one_thread():
    """Environment for worker processes: one BLAS thread each (the heads in flight share the cores)."""
    import contextlib

    @contextlib.contextmanager
    def env():
        old = {k: os.environ.get(k) for k in _ENV_THREADS}
        os.environ.update({k: "1" for k in _ENV_THREADS})
        try:
            yield
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return env()


class _Progress:
    """A bar on a terminal (done / failed / left, rate, time left), plain lines otherwise."""

    def __init__(self, total: int, stream=None, enabled: bool = True):
        self.total, self.stream, self.enabled = total, stream or sys.stderr, enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.done = self.failed = 0
        self.start = time.perf_counter()

    def head(self, rec: dict) -> None:
        bad = rec["status"] in ("refused", "failed")
        self.failed += bad
        self.done += not bad
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        finished = self.done + self.failed
        rate = finished / elapsed * 60 if elapsed > 0 else 0.0
        left = self.total - finished
        eta = left / (rate / 60) if rate > 0 else float("nan")
        if self.tty:
            bar = "#" * int(30 * finished / max(self.total, 1))
            self.stream.write(f"\r[{bar:<30}] {self.done} done, {self.failed} failed, {left} left, {rate:.1f}/min, "
                              f"{eta:.0f} s left ")
            if not left:
                self.stream.write("\n")
        else:
            self.stream.write(f"[facexfer] {rec['status']} {rec['name']} ({rec.get('seconds', 0):.1f} s"
                              + (f": {rec['message']}" if rec.get("message") else "") + f"); {finished}/{self.total}, "
                              f"{rate:.1f} heads/min\n")
        self.stream.flush()


def _local(tasks, workers: int, generic_path: str, on_record) -> None:
    """Run ``tasks`` on ``workers`` processes of our own; a task whose worker dies is tried once more on a
    new worker, then recorded as failed."""
    from multiprocessing.connection import wait

    queue = list(tasks)
    attempts = {t[0].name: 0 for t in queue}
    pool: list[_Worker] = []

    for _ in range(min(workers, len(queue))):
        pool.append(_Worker(generic_path))
    unborn = 0  # workers that died before they were ready: the generic or facexfer cannot load there
    try:
        while queue or any(w.task is not None for w in pool):
            for w in pool:  # hand idle, ready workers a head
                if w.ready and w.task is None and queue:
                    w.task = queue.pop(0)
                    attempts[w.task[0].name] += 1
                    try:
                        w.conn.send(w.task)
                    except OSError:  # it died since: seen below
                        pass
            ready = set(wait([x for w in pool for x in w.waitables()]))
            for w in list(pool):
                task = w.task
                if w.conn in ready:
                    try:
                        kind, rec = w.conn.recv()
                    except (EOFError, OSError):
                        kind, rec = "died", None
                    if kind == "ready":
                        w.ready = True
                        continue
                    if kind == "done":
                        rec["attempts"] = attempts[task[0].name]
                        on_record(rec)
                        w.task = None
                        continue
                elif w.sentinel not in ready:
                    continue
                w.end(timeout=10)  # it has gone (its pipe or its pidfd says so): its exit code
                pool.remove(w)
                if not w.ready:
                    unborn += 1
                    if unborn >= 3:
                        raise FacexferError(f"the batch's worker processes exit as they start (exit code "
                                            f"{w.exitcode}): {generic_path} or facexfer cannot be loaded there")
                if task is not None:
                    head = task[0]
                    if attempts[head.name] < 2:
                        queue.insert(0, task)  # once more, on another worker
                    else:
                        on_record(_died(head, task, attempts[head.name], w.exitcode))
                if queue or any(x.task is not None for x in pool) or task is not None:
                    pool.append(_Worker(generic_path))
    except BaseException:  # Ctrl-C, SIGTERM, or our own error: the heads in flight are stopped, not finished
        for w in pool:
            w.end(kill=True)
        raise
    for w in pool:  # all done: the idle workers are told to end
        try:
            w.conn.send(None)
        except OSError:
            pass
    for w in pool:
        w.end(timeout=10)


def _died(head: Head, task, attempts: int, exitcode) -> dict:
    how = f"signal {-exitcode}" if exitcode is not None and exitcode < 0 else f"exit code {exitcode}"
    return {"name": head.name, "input": str(Path(head.path).resolve()), "key": task[4], "status": "failed", "attempts": attempts,
            "message": f"its worker died twice ({how}): killed, or out of memory"}


def _dask(tasks, scheduler: str, workers: int, on_record) -> None:
    """Run ``tasks`` on a Dask distributed cluster (an address, or "local" for a LocalCluster here)."""
    try:
        import dask
        from dask.distributed import Client, LocalCluster, as_completed
        from distributed.scheduler import KilledWorker
    except ImportError:
        raise FacexferError("--scheduler runs the batch on Dask distributed, which is not installed: "
                            "pip install 'facexfer[dask]'") from None
    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):  # a head whose worker dies: once more
        if scheduler == "local":
            # the workers' statistical profiler (it samples each task's stack every 10 ms, for a dashboard that
            # is off here) costs a head about 6% in a worker: 12 heads, 4 alternated runs (docs/cli.md)
            with _one_thread(), dask.config.set({"distributed.worker.profile.enabled": False}):
                try:
                    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None)
                except Exception as exc:  # Dask's workers did not start: say what it said, and the usual cause
                    raise FacexferError(f"--scheduler local: Dask's LocalCluster did not start its workers "
                                        f"({type(exc).__name__}: {exc})"
                                        + (f"; if your script calls run_batch at its top level, {_GUARD}"
                                           if _script_main() else "")) from None
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=10)
            except (OSError, TimeoutError) as exc:
                raise FacexferError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({exc})") from None
            except ValueError as exc:  # not an address Dask reads ('bogus': no port)
                raise FacexferError(f"--scheduler {scheduler}: not a scheduler address ({exc}); expected "
                                    f"tcp://HOST:PORT, or local") from None
    try:
        futures = {client.submit(run_head, *t, key=f"facexfer-{t[0].name}-{t[4][:12]}", pure=False): t for t in tasks}
        for fut in as_completed(futures):
            task = futures[fut]
            try:
                rec = fut.result()
                rec.setdefault("attempts", 1)
            except KilledWorker:
                rec = _died(task[0], task, 2, None)
                rec["message"] = "its worker died twice: killed, or out of memory"
            except Exception as exc:  # the task could not run there (a worker without facexfer, say)
                rec = {"name": task[0].name, "input": str(Path(task[0].path).resolve()), "key": task[4], "status": "failed",
                       "attempts": 1, "message": f"the cluster could not run it: {type(exc).__name__}: {exc}"}
            on_record(rec)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


_GUARD = ("put the call under `if __name__ == \"__main__\":` (multiprocessing's spawn, with which Dask starts "
          "its workers, runs the calling script again in each worker)")


def _not_while_a_worker_starts() -> None:
    """A batch asked for while multiprocessing starts this process (it runs the parent's script again: a
    Dask worker of a script without a ``__main__`` guard) would start workers of its own: say so instead."""
    import multiprocessing as mp

    if getattr(mp.current_process(), "_inheriting", False):
        raise FacexferError(f"run_batch was called while this process was being started as a worker: {_GUARD}")


def _script_main() -> bool:
    """Whether ``__main__`` is a script file, which multiprocessing's spawn runs again in each worker."""
    main = sys.modules.get("__main__")
    return getattr(main, "__spec__", None) is None and getattr(main, "__file__", None) is not None


def _check_out(out: Path) -> None:
    """``OUT`` is new, empty, or a batch's own (it holds :data:`STATE`)."""
    if out.exists() and not out.is_dir():
        raise FacexferError(f"-o {out}: is a file; give a folder for the batch")
    if out.is_dir() and any(out.iterdir()) and not (out / STATE).is_dir():
        raise FacexferError(f"-o {out}: holds files a facexfer batch did not write; give a new or empty folder, or "
                            f"an earlier batch's")
    from ._files import _writable_parent

    _writable_parent(out / "report.json")  # a read-only folder or mount: said now, by name


def _clean_in_flight(out: Path, names) -> None:
    """Remove what a head in flight left when its worker was stopped: its temporary folders, its record half
    written (a worker stopped inside :func:`_write_record`) and its claim."""
    import glob
    import shutil

    for name in names:
        pattern = glob.escape(f".{name}.")  # a head's name may hold [ or *
        for parent in (out, out / "rejected"):
            for tmp in parent.glob(pattern + "*.tmp"):
                shutil.rmtree(tmp, ignore_errors=True)
        for tmp in (out / STATE / "heads").glob(pattern + "json.*.tmp.json"):
            tmp.unlink(missing_ok=True)
        (out / STATE / "running" / f"{name}.json").unlink(missing_ok=True)


def run_batch(generic, inputs, out, workers: int | None = None, scheduler: str | None = None, force: bool = False,
              min_quality: float | None = None, format: str = "glb", names: str = "ict", unit: str = "auto",
              sparse: bool = False, expressions=None, progress=False, topology: str = "target") -> BatchReport:
    """Run the pipeline on every head of ``inputs``; see this module's doc.

    Parameters
    ----------
    generic : str or path-like
        A generic-model ``.npz`` the workers can read (``facexfer batch ict`` builds the ICT one and passes
        its cache's path).
    inputs : list
        Files, folders and manifests (:func:`collect`).
    out : str or path-like
        ``OUT``: new, empty, or an earlier batch's.
    workers : int, optional
        Processes here, or a LocalCluster's workers (default: one per core); 0 runs each head in this
        process, one after another.
    scheduler : str, optional
        A Dask scheduler's address (``tcp://host:8786``) or ``"local"``. A LocalCluster's workers are
        started by Dask with multiprocessing's spawn, which runs the calling script again in each, so a
        script that asks for one calls ``run_batch`` under ``if __name__ == "__main__":``; the local
        pool's workers import facexfer alone and need no guard.
    force : bool
        Redo heads already done.
    min_quality : float, optional
        Heads whose :func:`facexfer.quality.assess` score is below it are ``rejected``: written to
        ``OUT/rejected/<name>/``, apart from the accepted.
    format, names, unit, sparse, topology
        As :meth:`facexfer.TransferResult.save`.
    expressions : list of str, optional
        Every head's expressions (a manifest's own override them); default all.
    progress : bool
        A bar on a terminal, a line per head otherwise.

    Returns
    -------
    BatchReport
    """
    from ._files import as_path

    _not_while_a_worker_starts()
    out = as_path(out, "the batch output folder").absolute()
    generic_path = str(as_path(generic, "the generic model").resolve())
    if not Path(generic_path).is_file():
        raise FacexferError(f"{generic}: no such generic model file (.npz)"
                            + ("; in Python the ICT generic's file is facexfer.ict.generic_file() (the command line's "
                               "'ict')" if str(generic) == "ict" else ""))
    from .pipeline import check_save_options

    check_save_options(format, names, unit, topology)  # before the first head, not after every head's fit
    if min_quality is not None and not 0 <= min_quality <= 1:
        raise FacexferError(f"min_quality is a share of checks passed, from 0 to 1; got {min_quality!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise FacexferError(f"workers must be a whole number, 0 or more; got {workers!r}")
    _check_out(out)
    from .generic import GenericModel

    model = GenericModel.load(generic_path)  # refused here, by name, rather than by every worker
    if expressions is not None:  # a slip in the batch's option is said once, not as every head refused
        from .pipeline import _check_expression_names, _name_list

        _check_expression_names(_name_list(expressions), model.expression_names)
    del model  # the workers load their own (in this process too, with workers=0)
    heads = _as_before(collect(inputs, skip=out), out)
    for h in heads:
        if out == h.path.resolve() or out in h.path.resolve().parents:
            raise FacexferError(f"-o {out}: holds the input {h.path}; give a folder apart from the inputs")
    settings = {"format": format, "names": names, "unit": unit, "sparse": bool(sparse), "expressions": expressions,
                "min_quality": min_quality, "topology": topology}
    # the gate decides where a result goes, not what it is: a head done before is gated again, not redone
    decides = {k: v for k, v in settings.items() if k != "min_quality"}
    from ._files import file_sha256

    generic_sha = file_sha256(generic_path)
    created = not out.exists()  # removed again if the run fails before any head has a record
    (out / STATE / "heads").mkdir(parents=True, exist_ok=True)
    lock = _lock(out)  # before anything in OUT is touched: another run's heads in flight are not cleaned away
    records, tasks = {}, []
    try:  # let go if this fails (an input that cannot be read, Ctrl-C while hashing): the run below lets go itself
        _clean_in_flight(out, [h.name for h in heads])  # what an earlier, stopped run left
        for h in heads:
            key = _key(h, decides, generic_sha)
            old = _read_record(out, h.name)
            if not force and old and old.get("key") == key and old.get("status") in ("done", "rejected", "refused") \
                    and (old["status"] == "refused" or _complete(out / old.get("output", h.name))):
                records[h.name] = {**_gated(out, old, min_quality), "skipped": True}
                continue
            tasks.append((h, generic_path, str(out), settings, key))
    except BaseException:
        lock.unlink(missing_ok=True)
        raise
    bar = _Progress(len(tasks), enabled=bool(progress))
    report = BatchReport(out)

    def on_record(rec):
        rec["skipped"] = False
        records[rec["name"]] = rec
        _one_place(out, rec)
        _write_record(out / STATE, rec)
        bar.head(rec)

    workers = (os.cpu_count() or 1) if workers is None else workers
    started = time.time()
    ran = False
    try:
        if not tasks:
            pass
        elif scheduler is not None:
            _dask(tasks, scheduler, max(workers, 1), on_record)
        elif workers == 0:
            for t in tasks:
                rec = run_head(*t)
                rec["attempts"] = 1
                on_record(rec)
        else:
            _local(tasks, workers, generic_path, on_record)
        ran = True
    except KeyboardInterrupt as exc:
        report.interrupted = ran = True
        stopped = exc  # Ctrl-C, or the command line's SIGTERM (a KeyboardInterrupt of its own): raised again as it was
    finally:
        for t in tasks:  # a head its worker finished as the run was stopped: its record and folder are written
            rec = None if t[0].name in records else _read_record(out, t[0].name)
            if rec is not None and rec.get("key") == t[4] and rec.get("status") in ("done", "rejected") and \
                    rec.get("started", 0) >= started:
                records[t[0].name] = {**rec, "skipped": False}
        # a head stopped, or whose worker died, leaves nothing (a done head's own worker cleared its claim)
        _clean_in_flight(out, [t[0].name for t in tasks if records.get(t[0].name, {}).get("status")
                               not in ("done", "rejected")])
        # stopped: every head the run did not finish is in the report too, as not run, so that a script reading it
        # sees the batch was cut short (and a second run does them)
        report.records = [records[h.name] if h.name in records else
                          {"name": h.name, "input": str(h.path.resolve()), "status": "not run", "skipped": False,
                           "message": "the batch was stopped before this head finished"}
                          for h in heads if h.name in records or report.interrupted]
        lock.unlink(missing_ok=True)
        if not ran and created and not report.records:  # failed before any head (a scheduler not there): no trace
            import shutil

            shutil.rmtree(out, ignore_errors=True)
        else:
            _write_reports(out, report.records)
    if report.interrupted:
        raise stopped
    return report


def _lock(out: Path) -> Path:
    """``OUT``'s lock, taken for this run: two batches writing one ``OUT`` at once would each do every head and
    replace each other's folders. A lock whose process is gone (killed) is taken over."""
    lock = out / STATE / "lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                held = json.loads(lock.read_text())
                pid, host = int(held["pid"]), held["host"]
            except (OSError, ValueError, KeyError, TypeError):
                pid, host = None, None
            if host == os.uname().nodename and pid not in (None, os.getpid()) and _alive(pid):
                raise FacexferError(f"-o {out}: another facexfer batch (pid {pid}) is writing there; wait for it to "
                                    f"end, or give another folder (if no batch runs there, remove {lock})") from None
            if host not in (None, os.uname().nodename):  # its process cannot be seen from here
                raise FacexferError(f"-o {out}: a facexfer batch on {host} (pid {pid}) is writing there; wait for "
                                    f"it to end (if it was stopped, or ran in a container now gone, remove "
                                    f"{lock})") from None
            lock.unlink(missing_ok=True)  # its run is gone
            continue
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "host": os.uname().nodename, "started": time.time()}, f)
        return lock
    raise FacexferError(f"-o {out}: its lock {lock} could not be taken")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _as_before(heads: list, out: Path) -> list:
    """Names as an earlier run over ``out`` gave them: a file keeps the name its record has (a data set grown
    folder by folder, where a stem shared later would rename it, and redo it), and a file does not take the
    name of another file's earlier result (it would replace it): it gets its folder's name before its own."""
    earlier = {}
    for rec_path in (out / STATE / "heads").glob("*.json") if (out / STATE / "heads").is_dir() else ():
        try:
            rec = json.loads(rec_path.read_text())
            given = Path(rec["input"])
            if not given.is_absolute() and not given.exists():  # an older record's path, from where it ran: unknown
                continue
            earlier[rec["name"]] = str(given.resolve())
        except (OSError, ValueError, KeyError, TypeError):
            continue
    if not earlier:
        return heads
    by_input = {v: k for k, v in earlier.items()}
    taken = {h.name for h in heads}
    for h in heads:
        before = by_input.get(str(h.path.resolve()))
        if not h.named and before and before != h.name and before not in taken:
            taken.discard(h.name)
            h.name = before
            taken.add(before)
    for h in heads:
        mine = str(h.path.resolve())
        if h.named or earlier.get(h.name, mine) == mine:
            continue
        options = [f"{h.path.resolve().parent.name}__{h.name}"] + [f"{h.name}_{k}" for k in range(2, 1000)]
        new = next(n for n in options if n not in taken and earlier.get(n, mine) == mine)
        taken.discard(h.name)
        h.name = new
        taken.add(new)
    return heads


def _complete(folder: Path) -> bool:
    """Whether ``folder`` holds every file facexfer wrote there (a head whose outputs were deleted is redone)."""
    from ._files import _manifest as written

    names = written(folder) if folder.is_dir() else None
    return names is not None and all((folder / n).exists() for n in names)


def _gated(out: Path, rec: dict, min_quality: float | None) -> dict:
    """A head done before, gated by this run's ``min_quality``: moved between ``OUT/<name>`` and
    ``OUT/rejected/<name>`` where the verdict changes (its result is not made again), its record written."""
    if rec.get("status") not in ("done", "rejected") or rec.get("quality") is None:
        return rec
    rejected = min_quality is not None and rec["quality"] < min_quality
    if rejected == (rec["status"] == "rejected"):
        return rec
    import shutil

    folder = out / "rejected" / rec["name"] if rejected else out / rec["name"]
    if folder.exists() and not _removed(folder):  # an older result there: replaced, if facexfer's alone
        return {**rec, "message": f"this run's --min-quality would {'reject' if rejected else 'accept'} it, but "
                                  f"{folder.relative_to(out)} holds files facexfer did not write: kept in "
                                  f"{rec['output']}"}
    folder.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(out / rec["output"]), str(folder))
    rec = {**rec, "status": "rejected" if rejected else "done", "output": str(folder.relative_to(out)),
           "message": _rejection(rec["quality"], min_quality, rec.get("failed_checks") or []) if rejected else ""}
    _write_record(out / STATE, rec)
    return rec


def _rejection(quality: float, min_quality: float, failed) -> str:
    """A rejected head's message."""
    return f"quality {quality:.2f} below {min_quality:g}: failed {', '.join(failed)}"


def _removed(folder: Path) -> bool:
    """Remove ``folder`` if facexfer wrote everything in it; whether it did (a folder with a user's files in it is
    left as it is)."""
    import shutil

    from ._files import check_output_folder
    from .errors import OutputError

    try:
        check_output_folder(folder, probe=False)
    except OutputError:
        return False
    shutil.rmtree(folder)
    return True


def _one_place(out: Path, rec: dict) -> None:
    """A head redone as rejected (or accepted) leaves no earlier output in the other place, nor one of a
    head now refused or failed (only folders facexfer wrote are removed)."""
    for folder in (out / rec["name"], out / "rejected" / rec["name"]):
        if folder.is_dir() and str(folder.relative_to(out)) != rec.get("output"):
            _removed(folder)


def _read_record(out: Path, name: str) -> dict | None:
    try:
        return json.loads((out / STATE / "heads" / f"{name}.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _row(rec: dict) -> dict:
    checks, values = rec.get("checks") or {}, rec.get("values") or {}
    row = {k: rec.get(k, "") for k in REPORT_FIELDS}
    row.update({"skipped": bool(rec.get("skipped")),
                "failed_checks": " ".join(rec.get("failed_checks") or []),
                "tolerated": "; ".join(rec.get("tolerated") or []),
                "output_notes": "; ".join(rec.get("output_notes") or []),
                "uneven_stretch": values.get("uneven_stretch", ""),
                "fit_residual": values.get("fit_residual", ""), "covered": values.get("covered", ""),
                "flipped": values.get("flipped", ""),
                **{k: ("" if checks.get(k) is None else checks[k]) for k in ("eyes_close_L", "eyes_close_R",
                                                                             "jaw_opens", "lips_meet")},
                **{col: ("" if checks.get(k) is None else checks[k]) for k, col in _CHECK_COLUMNS.items()}})
    return row


def _stage_column(stage: str) -> str:
    """report.csv's column of a stage's seconds: "landmarks (first pass)" -> "seconds_landmarks_first_pass"."""
    import re

    return "seconds_" + re.sub(r"[^a-z0-9]+", "_", stage.lower()).strip("_")


def _write_reports(out: Path, records: list) -> None:
    from ._files import atomic_path

    with atomic_path(out / "report.json") as tmp:
        tmp.write_text(json.dumps(records, indent=1, default=_plain))
    # each stage's seconds a column of its own, after the whole head's (the stages the heads had, in order)
    stages = list(dict.fromkeys(k for rec in records for k in (rec.get("timings") or {})))
    columns = {k: _stage_column(k) for k in stages}
    fields = list(REPORT_FIELDS)
    at = fields.index("seconds") + 1
    fields[at:at] = list(columns.values())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for rec in records:
        row = _row(rec)
        timings = rec.get("timings") or {}
        row.update({col: timings.get(k, "") for k, col in columns.items()})
        w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_path(out / "report.csv") as tmp:
        tmp.write_text(buf.getvalue())


def read_report(out) -> list:
    """The records of a batch's ``OUT/report.json``."""
    from ._files import as_path

    out = as_path(out, "the batch folder")
    try:
        records = json.loads((out / "report.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FacexferError(f"{out}: not a facexfer batch folder with a readable report.json ({exc}); run "
                            f"`facexfer batch` into it") from None
    if not isinstance(records, list):
        raise FacexferError(f"{out}/report.json: not a batch report (expected a list of heads)")
    bad = next((i for i, r in enumerate(records) if not isinstance(r, dict) or not {"name", "status"} <= set(r)), None)
    if bad is not None:  # an edited or foreign file: said, not a KeyError from the table
        raise FacexferError(f"{out}/report.json: head {bad + 1} is not a batch record (expected an object with its "
                            f"name and status)")
    return records


def summary_table(records: list) -> str:
    """The batch at a glance: a line per head (status, quality, seconds, what failed), then the counts."""
    rows = [("head", "status", "quality", "seconds", "notes")]
    for r in records:
        row = _row(r)
        q = r.get("quality")
        notes = row["message"] or row["failed_checks"] and f"failed: {row['failed_checks']}" or ""
        rows.append((r["name"], row["status"] + (" (before)" if row["skipped"] else ""), "" if q is None else
                     f"{q:.2f}", f"{r.get('seconds', 0):.1f}", notes[:90]))
    widths = [max(len(str(row[i])) for row in rows) for i in range(4)]
    lines = ["  ".join(str(c).ljust(widths[i]) if i < 4 else str(c) for i, c in enumerate(row)).rstrip()
             for row in rows]
    counts = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return "\n".join(lines + ["", ", ".join(f"{v} {k}" for k, v in counts.items()) + f" of {counted(len(records), 'head')}"])


SHEET_EXPRESSIONS = ("neutral", "jawOpen", "eyeBlink_L")


def sheet_path(out, path=None) -> Path:
    """Where a batch's contact sheet goes (default ``OUT/contact_sheet.png``), refused unless a ``.png`` file."""
    from ._files import as_path

    path = Path(out) / "contact_sheet.png" if path is None else as_path(path, "the contact sheet")
    if path.suffix.lower() != ".png" or path.is_dir():  # it is written as a PNG: a .jpg would hold PNG bytes
        raise FacexferError(f"{path}: the contact sheet is a PNG file; give a path ending in .png")
    return path


def _clipped(text: str, width: int = 80) -> str:
    """A caption within ``width`` characters: whole words where they fit, else the start of a long name."""
    if len(text) <= width:
        return text
    short = textwrap.shorten(text, width, placeholder=" ...")
    return short if len(short) > width // 2 else text[:width - 3] + "..."


def _caption_font():
    """DejaVu Sans where the system has it (every accented name drawn), else Pillow's own font (which has not)."""
    from PIL import ImageFont

    try:
        return ImageFont.truetype("DejaVuSans.ttf", 12)
    except OSError:
        return ImageFont.load_default()


def contact_sheet(out, path=None, size: int = 200, backend: str = "openGL3_egl", limit: int | None = None) -> Path:
    """One PNG for looking over a batch: a row per head, its neutral, ``jawOpen`` and ``eyeBlink_L`` from
    the front, captioned with its name and status (a head without a result: its cells grey, its message).

    Written atomically to ``path`` (default ``OUT/contact_sheet.png``); ``limit``: the first heads only.
    Needs Pillow and polyscope.
    """
    import numpy as np

    from ._files import as_path, atomic_path
    from .render import init_headless
    from .viewer import _SKIN, _front_picture, load

    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise FacexferError("the contact sheet is composed with Pillow: pip install pillow") from None
    out = as_path(out, "the batch folder")
    path = sheet_path(out, path)
    records = read_report(out)[:limit]
    if not records:
        raise FacexferError(f"{out}: the batch has no heads")
    caption = 34
    sheet = Image.new("RGB", (size * len(SHEET_EXPRESSIONS), (size + caption) * len(records)), "white")
    draw = ImageDraw.Draw(sheet)
    font = _caption_font()
    ps = init_headless(backend)
    try:
        for row, rec in enumerate(records):
            y = row * (size + caption)
            folder = out / rec["output"] if rec.get("output") else None
            status = _row(rec)["status"]
            if folder is not None and (folder / "result.npz").is_file():
                rv = load(folder)
                ps.remove_all_structures()
                mesh = ps.register_surface_mesh("head", rv.target_V, rv.target_F, color=_SKIN, smooth_shade=True)
                for col, name in enumerate(SHEET_EXPRESSIONS):
                    w = np.array([1.0 if n == name else 0.0 for n in rv.names])
                    mesh.update_vertex_positions(rv.mix(w)[0])
                    sheet.paste(_front_picture(ps, rv, size), (col * size, y))
                    draw.text((col * size + 4, y + 4), name if name in rv.names or name == "neutral" else
                              f"{name}: none", fill="black", font=font)
                text = f"{rec['name']}: {status}" + (f", quality {rec['quality']:.2f}" if rec.get("quality") is not None
                                                       else "")
            else:
                draw.rectangle([0, y, size * len(SHEET_EXPRESSIONS) - 1, y + size - 1], fill=(200, 200, 200))
                text = f"{rec['name']}: {status}"
                why = rec.get("message") or (f"its result is not in {rec['output']}" if rec.get("output") else "")
                # the message in whole words, over a few lines of the grey cell
                for k, line in enumerate(textwrap.wrap(why, width=max(30, size * len(SHEET_EXPRESSIONS) // 8), max_lines=6,
                                                       placeholder=" ...")):
                    draw.text((6, y + size // 4 + 16 * k), line, fill="black", font=font)
            draw.text((6, y + size + 4), _clipped(text), fill="black", font=font)
            if rec.get("failed_checks"):
                draw.text((6, y + size + 18), _clipped("failed: " + ", ".join(rec["failed_checks"])), fill=(160, 0, 0),
                          font=font)
    finally:
        ps.remove_all_structures()
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")
    return path
