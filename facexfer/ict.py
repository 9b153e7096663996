"""The ICT Face Model (ICT-FaceKit, MIT license) as a facexfer generic model.

``load_generic`` reads an original ``FaceXModel`` folder (``.obj`` or
``.obj.gz``), cuts a skin region in the ICT vertex order and attaches the 53
ARKit-style expressions and 20 landmarks. ``fetch`` downloads the files from
the public repository at a pinned commit, checks their SHA-256, resumes partial
downloads and caches them. ``locate`` finds a local copy or fetches one.
``generic`` is all of it in one call: the skin generic, built once and cached.
"""

from __future__ import annotations

import gzip
import hashlib
import http.client
import io
import json
import os
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from . import _ict_manifest
from ._files import beside_checkout
from ._files import file_sha256 as _sha256
from .errors import DownloadError, MeshFileError, ModelDataError
from .generic import GenericModel, landmark_at_vertex
from .io import read_mesh
from .mesh import Mesh
from .progress import as_progress

__all__ = ["generic", "generic_file", "generic_cache_path", "load_generic", "load_identity_modes", "fetch", "locate",
           "default_cache_dir", "REGIONS", "LANDMARKS", "EXPRESSIONS", "COMMIT", "BASE_URL"]

COMMIT = _ict_manifest.COMMIT
BASE_URL = f"https://raw.githubusercontent.com/ICT-VGL/ICT-FaceKit/{COMMIT}/"
LICENSE_NOTE = "ICT Face Model, MIT License, Copyright (c) 2020 USC Institute for Creative Technologies"

#: Region name -> last ICT vertex index it keeps (vertices 0..last, ICT order).
REGIONS = {"skin": 11247, "face": 9408, "narrow": 6705}

#: facexfer's 20 landmarks on the ICT model: (name, ICT vertex). Subject's right is x < 0.
LANDMARKS = (
    ("brow_outer_r", 268), ("brow_inner_r", 1401), ("brow_inner_l", 3615), ("brow_outer_l", 2509),
    ("eye_outer_r", 1507), ("eye_inner_r", 1528), ("eye_inner_l", 3742), ("eye_outer_l", 3721),
    ("upper_lid_r", 1961), ("upper_lid_l", 4161),
    ("nasion", 978), ("nose_tip", 4857), ("alar_r", 1140), ("alar_l", 3360), ("subnasale", 1147),
    ("mouth_corner_r", 5708), ("mouth_corner_l", 6213), ("upper_lip", 0), ("lower_lip", 5518),
    ("chin", 966),
)

NEUTRAL = "generic_neutral_mesh"
EXPRESSIONS = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R",
    "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R",
    "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R",
    "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper",
    "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L",
    "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
)
N_IDENTITIES = 20


# -- reading a FaceXModel folder ------------------------------------------

def _model_folder(folder: str | os.PathLike) -> Path:
    """Accept the FaceXModel folder itself or a folder that contains it."""
    folder = Path(folder)
    if folder.is_file():
        raise ModelDataError(f"{folder}: is a file; expected an ICT-FaceKit FaceXModel folder"
                             + (" (a generic-model .npz is read with facexfer.GenericModel.load)"
                                if folder.suffix.lower() == ".npz" else ""))
    if not folder.is_dir():
        raise ModelDataError(f"{folder}: no such folder (expected an ICT-FaceKit FaceXModel folder)")
    if (folder / "FaceXModel").is_dir():
        folder = folder / "FaceXModel"
    return folder


def _find(folder: Path, stem: str) -> Path:
    for name in (f"{stem}.obj", f"{stem}.obj.gz"):
        if (folder / name).is_file():
            return folder / name
    raise ModelDataError(f"{folder}: missing {stem}.obj (or {stem}.obj.gz); is this an ICT-FaceKit "
                         f"FaceXModel folder? `facexfer ict fetch` downloads one")


def _obj_text(path: Path) -> str:
    raw = path.read_bytes()
    if path.suffix == ".gz":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise MeshFileError(f"{path}: not a valid gzip file ({exc})") from None
    return raw.decode("utf-8", errors="replace")


def _split_obj(text: str) -> tuple[str, int]:
    """The vertex lines of an OBJ, and a fingerprint of its face lines."""
    vertices, faces = [], []
    for line in text.splitlines(True):
        if line.startswith("v "):
            vertices.append(line)
        elif line.startswith("f "):
            faces.append(line.split(maxsplit=1)[1])
    return "".join(vertices), hash("".join(faces))


class _ShapeReader:
    """Reads shapes (expressions, identities) that must share the neutral's topology.

    A shape file needs only its vertex lines parsed; its face lines are compared
    with the neutral's by fingerprint, so a file of another topology is refused.
    """

    def __init__(self, folder: Path):
        self.folder = folder
        self.neutral_path = _find(folder, NEUTRAL)
        text = _obj_text(self.neutral_path)
        self.neutral = read_mesh(self.neutral_path)
        self._faces = _split_obj(text)[1]

    def positions(self, stem: str) -> np.ndarray:
        import meshio

        path = _find(self.folder, stem)
        vertex_text, faces = _split_obj(_obj_text(path))
        try:
            points = meshio.read(io.StringIO(vertex_text), file_format="obj").points
        except Exception as exc:  # meshio's parser errors: malformed vertex lines
            raise MeshFileError(f"{path}: could not be read as OBJ: {exc}") from None
        if points.shape != self.neutral.V.shape:
            raise ModelDataError(f"{path}: has {len(points)} vertices but {self.neutral_path.name} has "
                                 f"{self.neutral.n_vertices}; every ICT shape must share the neutral's vertices")
        if faces != self._faces:
            raise ModelDataError(f"{path}: its faces differ from {self.neutral_path.name}'s; every ICT shape "
                                 f"must share the neutral's topology")
        if not np.isfinite(points).all():
            raise ModelDataError(f"{path}: has NaN or inf coordinates")
        return np.asarray(points, dtype=np.float64)


def _cut(mesh: Mesh, region: str) -> tuple[Mesh, np.ndarray]:
    if region not in REGIONS:
        raise ModelDataError(f"unknown ICT region {region!r}; expected one of {', '.join(REGIONS)}")
    last = REGIONS[region]
    keep = (mesh.F <= last).all(axis=1)
    return Mesh(mesh.V[: last + 1], mesh.F[keep]), np.arange(last + 1, dtype=np.int64)


def _texcoords(mesh: Mesh, faces):
    """The texture coordinates of ``mesh``'s triangles ``faces`` (bool mask), as (uv, corner_uv) with only the
    rows they use, or None where a corner has none."""
    look = mesh.appearance
    if look is None or look.uv is None:
        return None
    corners = look.corner_uv[faces]
    used, rows = np.unique(corners, return_inverse=True)
    return (look.uv[used], rows.reshape(corners.shape)) if used.min() >= 0 else None


def _expression_names(folder: Path) -> list[str]:
    meta = folder / "vertex_indices.json"
    if meta.is_file():
        try:
            names = json.loads(meta.read_text())["expressions"]
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelDataError(f"{meta}: not ICT-FaceKit metadata (no 'expressions' list: {exc})") from None
        return [str(s) for s in names]
    return list(EXPRESSIONS)


def load_generic(folder: str | os.PathLike, region: str = "skin", expressions=None,
                 progress=False, interior: bool = True) -> GenericModel:
    """Build the facexfer generic model from an ICT-FaceKit ``FaceXModel`` folder.

    Parameters
    ----------
    folder : str or path-like
        The ``FaceXModel`` folder (or a folder containing it), with ``.obj`` or
        ``.obj.gz`` files as upstream.
    region : {"skin", "face", "narrow"}
        ``"skin"``: face plus head and neck (ICT vertices 0-11247); ``"face"``:
        0-9408; ``"narrow"``: the narrow face area 0-6705. Vertex order is the
        ICT order, so ``source_index`` is ``arange(n)``.
    expressions : list of str, optional
        Expression names to attach (default: all 53, in upstream order).
    progress : bool or Progress
        Print a line per stage.
    interior : bool
        With the skin region, the model's parts beyond it (:data:`INTERIOR_PARTS`: eyeballs, teeth, gums
        and tongue, mouth and eye sockets, the eyes' wet surfaces and lashes) as ``GenericModel.interior``.

    Returns
    -------
    GenericModel
        Triangulated neutral, expressions cut to the region, 20 landmarks
        placed on their ICT vertices, metadata with source and license.
    """
    prog = as_progress(progress)
    folder = _model_folder(folder)
    with prog.stage("read ICT neutral"):
        reader = _ShapeReader(folder)
        neutral, source_index = _cut(reader.neutral, region)
    names = _expression_names(folder) if expressions is None else list(expressions)
    with prog.stage(f"read {len(names)} ICT expressions"):
        full = {name: reader.positions(name) for name in names}
        exprs = {name: X[source_index] for name, X in full.items()}
    placed = [landmark_at_vertex(neutral, v) for _, v in LANDMARKS]
    inner = _interior(reader.neutral, full, len(source_index)) if region == "skin" and interior else None
    uv = _texcoords(reader.neutral, (reader.neutral.F <= REGIONS[region]).all(axis=1))  # its own texture layout
    return GenericModel(
        neutral=neutral,
        expressions=exprs,
        landmark_names=[name for name, _ in LANDMARKS],
        landmark_faces=np.array([f for f, _ in placed], dtype=np.int64),
        landmark_bary=np.array([b for _, b in placed]),
        source_index=source_index,
        metadata={"source": "ICT-FaceKit FaceXModel", "commit": COMMIT, "region": region, "units": "cm",
                  "license": LICENSE_NOTE, "landmark_source_vertices": [v for _, v in LANDMARKS]},
        uv=uv,
        interior=inner,
    )


#: The ICT model's parts beyond the skin (PROVENANCE.md's vertex ranges, inclusive), and which move rigidly. The
#: teeth are split into the upper and the lower row (the lower from vertex 19247), the eyeballs by side (+x is
#: the face's left: its eye_outer_l landmark), each eyeball its two shells.
INTERIOR_PARTS = (("mouth_socket", 11248, 13293, False), ("eye_sockets", 13294, 14061, False),
                  ("gums_and_tongue", 14062, 17038, False), ("upper_teeth", 17039, 19246, True),
                  ("lower_teeth", 19247, 21450, True), ("eyeball_l", 21451, 23020, True),
                  ("eyeball_r", 23021, 24590, True), ("eye_surfaces_and_lashes", 24591, 26718, False))


def _interior(full: Mesh, expressions: dict, n_skin: int):
    """The :class:`facexfer.interior.Interior` of the ICT neutral ``full`` beyond its first ``n_skin``
    vertices: every face not of the skin alone, each part's vertices, its texture coordinates."""
    from .interior import Interior

    part = np.full(full.n_vertices - n_skin, -1)
    for k, (_, first, last, _) in enumerate(INTERIOR_PARTS):
        part[first - n_skin:last + 1 - n_skin] = k
    if (part < 0).any():
        raise ModelDataError(f"the ICT neutral has {full.n_vertices} vertices; its parts (PROVENANCE.md) end at "
                             f"{INTERIOR_PARTS[-1][2]}")
    keep = ~(full.F < n_skin).all(axis=1)
    uv, corner_uv = _texcoords(full, keep) or (None, None)
    return Interior(V=full.V[n_skin:], F=full.F[keep], part=part, names=[p[0] for p in INTERIOR_PARTS],
                    rigid=[p[3] for p in INTERIOR_PARTS],
                    expressions={n: X[n_skin:] for n, X in expressions.items()}, uv=uv, corner_uv=corner_uv)


def load_identity_modes(folder: str | os.PathLike, region: str = "skin", count: int = N_IDENTITIES) -> np.ndarray:
    """The first ``count`` ICT identity modes cut to ``region``: (count, n, 3), file minus neutral."""
    folder = _model_folder(folder)
    reader = _ShapeReader(folder)
    _, source_index = _cut(reader.neutral, region)
    base = reader.neutral.V[source_index]
    return np.stack([reader.positions(f"identity{i:03d}")[source_index] - base for i in range(count)])


# -- downloading ------------------------------------------------------------

def default_cache_dir() -> Path:
    """``$FACEXFER_CACHE``, else ``$XDG_CACHE_HOME/facexfer``, else ``~/.cache/facexfer``."""
    if os.environ.get("FACEXFER_CACHE"):
        return Path(os.environ["FACEXFER_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "facexfer"


def _manifest(identities: bool) -> dict[str, tuple[int, str]]:
    return {path: entry for path, entry in _ict_manifest.FILES.items()
            if identities or not Path(path).name.startswith("identity")}


def _download(url: str, part: Path, size: int, timeout: float) -> None:
    """Fetch ``url`` into ``part``, resuming from the bytes already there."""
    have = part.stat().st_size if part.exists() else 0
    if have >= size:  # a complete (or overlong) part: start over rather than trust it
        part.unlink()
        have = 0
    try:
        request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    except ValueError as exc:  # not a URL urllib can parse (http://[::1 without its bracket)
        raise DownloadError(f"{url}: not a URL that can be fetched ({exc}); check --base-url") from None
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            resumed = response.status == 206
            _check_answer(url, response, size, have if resumed else 0)
            try:
                out = open(part, "ab" if resumed else "wb")
            except OSError as exc:
                raise _unwritable(part, exc) from None
            with out:
                for block in iter(lambda: response.read(1 << 20), b""):
                    try:
                        out.write(block)
                    except OSError as exc:
                        raise _unwritable(part, exc) from None
    except urllib.error.HTTPError as exc:
        if exc.code == 416:  # the range asked for is past the server's file: the part is not of this file
            part.unlink(missing_ok=True)
            raise DownloadError(f"{url}: server answered HTTP 416 to resuming at byte {have}; the partial file "
                                f"is deleted, run again to download it whole") from None
        raise DownloadError(f"{url}: server answered HTTP {exc.code} {exc.reason}") from None
    except DownloadError:
        raise
    except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
        reason = getattr(exc, "reason", None) or exc
        raise DownloadError(f"{url}: download failed ({reason}); run again to resume") from None
    got = part.stat().st_size
    if got < size:  # the server closed the connection early
        raise DownloadError(f"{url}: download failed (connection closed after {got} of {size} bytes); "
                            f"run again to resume")


def _unwritable(part: Path, exc: OSError) -> DownloadError:
    """The file being downloaded cannot be written here: not the network's failure, so running again would not
    help (a full disk, no permission)."""
    return DownloadError(f"{part}: cannot be written ({exc.strerror or exc})")


def _check_answer(url: str, response, size: int, start: int) -> None:
    """Refuse an answer that is not the file from byte ``start`` (a login or error page served with 200)."""
    length = response.headers.get("Content-Length")
    if length is not None and length.isdigit() and int(length) != size - start:
        kind = response.headers.get("Content-Type", "of no stated type")
        raise DownloadError(f"{url}: the server answered with {int(length)} bytes ({kind}) where {size - start} "
                            f"bytes of the file were expected; not the file: check --base-url (or the proxy)")


def fetch(dest: str | os.PathLike | None = None, *, identities: bool = True, base_url: str | None = None,
          progress=False, timeout: float = 60.0) -> Path:
    """Download the ICT Face Model files facexfer uses, at the pinned commit.

    Parameters
    ----------
    dest : str or path-like, optional
        Folder that receives ``FaceXModel/`` and ``LICENSE`` (default:
        ``default_cache_dir() / "ict-facekit" / COMMIT``).
    identities : bool
        Also fetch the 20 identity modes (used by ``facexfer.synth`` and the benchmark).
    base_url : str, optional
        Where the repository's files are served (default: :data:`BASE_URL`).
    progress : bool or Progress
        Print a line per file.
    timeout : float
        Seconds to wait on a stalled connection.

    Returns
    -------
    Path
        The ``FaceXModel`` folder, ready for :func:`load_generic`.

    Notes
    -----
    A file already present with the right SHA-256 is not fetched again. An
    interrupted file is kept as ``NAME.part`` and resumed with an HTTP range
    request next time. A file whose checksum does not match is deleted and
    reported by name.
    """
    prog = as_progress(progress)
    dest = Path(dest) if dest is not None else default_cache_dir() / "ict-facekit" / COMMIT
    base_url = (base_url or BASE_URL).rstrip("/") + "/"
    files = _manifest(identities)
    for i, (rel, (size, digest)) in enumerate(files.items(), 1):
        target = dest / rel
        if target.is_file() and target.stat().st_size == size and _sha256(target) == digest:
            continue
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DownloadError(f"{target.parent}: cannot be made to download into ({exc.strerror or exc})") from None
        part = target.with_name(target.name + ".part")
        prog.say(f"fetch {i}/{len(files)} {rel} ({size / 1e6:.1f} MB)")
        _download(base_url + rel, part, size, timeout)
        got = part.stat().st_size
        if got != size or _sha256(part) != digest:
            part.unlink(missing_ok=True)
            raise DownloadError(f"{base_url + rel}: downloaded {got} bytes that do not match the pinned "
                                f"checksum (expected {size} bytes, sha256 {digest[:12]}...); deleted it")
        os.replace(part, target)
    return dest / "FaceXModel"


def _is_complete(folder: Path, identities: bool) -> bool:
    stems = [NEUTRAL, *EXPRESSIONS] + ([f"identity{i:03d}" for i in range(N_IDENTITIES)] if identities else [])
    return all((folder / f"{s}.obj").is_file() or (folder / f"{s}.obj.gz").is_file() for s in stems)


def local_copies() -> list[Path]:
    """Where a local FaceXModel folder is looked for, in order.

    ``$FACEXFER_ICT_DIR``; ``shared/data/ict-facekit`` beside the working folder
    or beside facexfer's own checkout; the download cache.
    """
    places = []
    if os.environ.get("FACEXFER_ICT_DIR"):
        places.append(Path(os.environ["FACEXFER_ICT_DIR"]))
    places += beside_checkout("ict-facekit", __file__)
    places.append(default_cache_dir() / "ict-facekit" / COMMIT)
    return places


def locate(ict_dir: str | os.PathLike | None = None, *, identities: bool = False, download: bool = True,
           progress=False) -> Path:
    """The FaceXModel folder to use: ``ict_dir``, else a local copy, else a fresh download.

    Parameters
    ----------
    ict_dir : str or path-like, optional
        A FaceXModel folder (or the folder holding one) to use as it is.
    identities : bool
        Require the 20 identity modes too (the ground-truth individuals need them).
    download : bool
        When no local copy exists, download one (:func:`fetch`); otherwise raise.
    progress : bool or Progress
        Print a line per downloaded file.

    Returns
    -------
    Path
        The FaceXModel folder (the neutral, the 53 expressions, and with ``identities`` the modes).

    Raises
    ------
    ModelDataError
        ``ict_dir`` is given but is not a complete FaceXModel folder, or no
        local copy exists and ``download`` is False.
    """
    if ict_dir is not None:
        folder = _model_folder(ict_dir)
        if not _is_complete(folder, identities):
            raise ModelDataError(f"{folder}: not a complete ICT-FaceKit FaceXModel folder "
                                 f"(needs {NEUTRAL} and the 53 expressions"
                                 f"{' and 20 identities' if identities else ''})")
        return folder
    for place in local_copies():
        if place.is_dir():
            folder = _model_folder(place)
            if _is_complete(folder, identities):
                return folder
    if not download:
        raise ModelDataError("no local copy of the ICT Face Model found (looked in: "
                             + ", ".join(str(p) for p in local_copies()) + "); run `facexfer ict fetch`")
    return fetch(identities=identities, progress=progress)


# -- the ready-to-use generic ------------------------------------------------

def generic_cache_path() -> Path:
    """Where :func:`generic` caches the skin generic: ``default_cache_dir()/ict-facekit/COMMIT/generic-skin-vN.npz``."""
    from .generic import FORMAT_VERSION

    return default_cache_dir() / "ict-facekit" / COMMIT / f"generic-skin-v{FORMAT_VERSION}.npz"


def _folder_cache_path(folder: Path) -> Path:
    """Where :func:`generic` caches the generic built from a folder given by name: one folder per place,
    the file named for the size and time of every file the build reads, so a changed file builds it again."""
    import hashlib

    from .generic import FORMAT_VERSION

    place = hashlib.sha256(str(folder.resolve()).encode()).hexdigest()[:24]
    files = [_find(folder, stem) for stem in (NEUTRAL, *_expression_names(folder))]
    meta = folder / "vertex_indices.json"  # it names the expressions and their order
    key = hashlib.sha256()
    for path in files + ([meta] if meta.is_file() else []):
        st = path.stat()
        key.update(f"|{path.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return (default_cache_dir() / "ict-facekit" / "folders" / place /
            f"generic-skin-v{FORMAT_VERSION}-{key.hexdigest()[:16]}.npz")


def _save_cache(model: GenericModel, cached: Path, prog, replace_others: bool) -> None:
    """Cache a built generic; a cache that cannot be written costs the next run the build, not this one its
    result. ``replace_others``: remove the other caches beside it (earlier builds of the same folder)."""
    try:
        model.save(cached)
    except OSError as exc:  # OutputError included: a read-only or full cache folder
        prog.say(f"not cached: {exc}")
        return
    for old in cached.parent.glob("generic-skin-*.npz") if replace_others else ():
        if old != cached:
            old.unlink(missing_ok=True)


def generic_file(ict_dir: str | os.PathLike | None = None, *, progress=False) -> Path:
    """The file :func:`generic` caches the ICT generic in (built first if it is not there): what a batch's
    workers load."""
    generic(ict_dir, progress=progress)
    return generic_cache_path() if ict_dir is None else _folder_cache_path(locate(ict_dir))


def generic(ict_dir: str | os.PathLike | None = None, *, identities: bool = False, progress=False) -> GenericModel:
    """The ICT skin generic, landmark patches precomputed, ready for :func:`facexfer.transfer`.

    Parameters
    ----------
    ict_dir : str or path-like, optional
        A FaceXModel folder to build from, built once and cached per folder (again when a file the
        build reads, an expression or ``vertex_indices.json``, changes size or time). Default: the
        copy :func:`locate` finds (a local copy, else a download), built once and cached at
        :func:`generic_cache_path`. Later calls load the cache (well under a second, against about
        5 s to build).
    identities : bool
        When a folder has to be located, require (or download) the identity modes too.
    progress : bool or Progress
        Print a line per stage.

    Returns
    -------
    GenericModel
        Skin region, 53 expressions, 20 landmarks; its ``cache`` holds what
        :func:`facexfer.pipeline.precompute` stores.
    """
    from .errors import FacexferError
    from .pipeline import precompute

    prog = as_progress(progress)
    folder = None if ict_dir is None else locate(ict_dir, identities=identities, progress=prog)
    cached = generic_cache_path() if folder is None else _folder_cache_path(folder)
    if cached.is_file():
        try:
            model = GenericModel.load(cached)
        except FacexferError:
            pass  # unreadable or of another format: rebuild it below
        else:
            if model.uv is not None and model.interior is not None:  # (an older cache lacks them: built again)
                if precompute(model):  # cached by an older facexfer: add what this one precomputes
                    _save_cache(model, cached, prog, replace_others=folder is not None)
                return model
    folder = folder or locate(ict_dir, identities=identities, progress=prog)
    model = load_generic(folder, progress=prog)
    with prog.stage("precomputing (landmark patches, coarse generic)"):
        precompute(model)
    _save_cache(model, cached, prog, replace_others=folder is not None)
    return model
