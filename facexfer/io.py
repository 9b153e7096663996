"""Mesh files in and out, through meshio: OBJ, PLY, STL, OFF, each optionally gzip-compressed.

Vertex order is kept exactly as in the file (it is the correspondence), with
one exception that the format forces: STL stores every triangle's corners
separately and has no vertex list, so meshio merges bit-identical corners in
order of first appearance. Polygons are triangulated as fans (face order is
kept within each run of equal-sized polygons) for everything facexfer computes,
and kept as ``Mesh.polygons``: a mesh read from a file is written back in its
own polygons (OBJ, PLY, OFF), so a user's quads stay quads.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import os
import re
import tempfile
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._files import as_path, atomic_path
from .errors import MeshError, MeshFileError
from .mesh import Mesh, fan_triangles, validate_mesh

__all__ = ["read_mesh", "write_mesh", "write_meshes", "not_carried", "MESH_FORMATS"]

#: File suffix -> meshio format name.
MESH_FORMATS = {".obj": "obj", ".ply": "ply", ".stl": "stl", ".off": "off"}
#: glTF files, read (not written) as meshes: by trimesh (:func:`facexfer.gltf.read_gltf_mesh`); a VRM avatar is a .glb.
GLTF_SUFFIXES = (".glb", ".gltf", ".vrm")
#: Modelling tools' and interchange scene files facexfer does not read (an unknown-format error says what to export).
_SCENE_FORMATS = (".fbx", ".blend", ".dae", ".usd", ".usda", ".usdc", ".usdz", ".ma", ".mb", ".max", ".c4d", ".3ds",
                  ".ztl", ".abc", ".x3d", ".vrml", ".wrl")
_SURFACE_CELLS = {"triangle", "quad", "polygon"}
_CELL_TYPE = {3: "triangle", 4: "quad"}


def _format_of(path: Path, writing: bool = False) -> tuple[str, bool]:
    """The meshio format for ``path`` and whether it is gzip-compressed (``writing``: what the writers take)."""
    suffixes = [s.lower() for s in path.suffixes]
    compressed = bool(suffixes) and suffixes[-1] == ".gz"
    if compressed:
        suffixes = suffixes[:-1]
    suffix = suffixes[-1] if suffixes else ""
    if suffix not in MESH_FORMATS and writing and suffix in GLTF_SUFFIXES:
        raise MeshFileError(f"{path}: write_mesh writes {', '.join(MESH_FORMATS)} (each optionally .gz); a .glb "
                            f"with the expressions as morph targets is TransferResult.save(folder, format='glb'), "
                            f"a mesh alone facexfer.gltf.write_glb(path, V, F, {{}})")
    if suffix not in MESH_FORMATS:
        known = ", ".join(MESH_FORMATS) + " (each optionally .gz)" + ("" if writing else ", .glb, .gltf, .vrm")
        got = f"'{suffix}'" if suffix else "no suffix"
        scene = suffix in _SCENE_FORMATS and not writing  # a modelling tool's own file: what to export instead
        raise MeshFileError(f"{path}: unknown mesh format ({got}); expected one of {known}"
                            + ("; export the head from its tool as glTF (.glb: its UVs, texture, skin and shape "
                               "keys kept) or OBJ" if scene else ""))
    return MESH_FORMATS[suffix], compressed


def _surface_blocks(cells, source: str) -> list[np.ndarray]:
    """The file's faces, (k, c) int64 blocks of equal size in file order; MeshFileError if it has none or a
    face of fewer than 3 corners."""
    blocks = [np.asarray(b.data, dtype=np.int64) for b in cells if b.type in _SURFACE_CELLS]
    short = [P for P in blocks if P.ndim != 2 or P.shape[1] < 3]
    if short:
        corners = " or ".join(sorted({str(P.shape[-1]) for P in short}))
        raise MeshFileError(f"{source}: has {sum(len(P) for P in short)} face(s) of {corners} corner(s) (a "
                            f"truncated file, or an edge written as a face?); every face needs at least 3")
    if not blocks:
        kinds = ", ".join(sorted({b.type for b in cells})) or "none"
        raise MeshFileError(f"{source}: holds no surface faces (cell types found: {kinds}); "
                            f"expected triangles or polygons")
    return blocks


#: OBJ lines that meshio does not read but the format allows: a vertex with more than three numbers (a colour
#: or a weight after x y z), a face with relative (negative) indices, a comment after a vertex or a face.
_OBJ_NEEDS_CARE = re.compile(r"^v[ \t]+\S+[ \t]+\S+[ \t]+\S+[ \t]+\S|^f[ \t][^\n]*[ \t]-\d|^[vf][ \t][^\n#]*#",
                             re.MULTILINE)


#: A vertex line with fewer than three numbers, which meshio reports as "setting an array element with a sequence".
_OBJ_SHORT_VERTEX = re.compile(r"^v(?:[ \t]+[^\s#]+){0,2}[ \t]*(?:#.*)?$", re.MULTILINE)


def _read_obj_text(text: str):
    import meshio

    # Texture coordinates and normals are not needed, and meshio refuses files
    # whose vt count differs from the v count (ICT-FaceKit's do), so drop them.
    lines = [line for line in text.splitlines(True) if not line.startswith(("vt", "vn"))]
    if _OBJ_NEEDS_CARE.search(text):
        lines = _plain_obj_lines(lines)
    try:
        return meshio.read(io.StringIO("".join(lines)), file_format="obj")
    except Exception:
        short = _OBJ_SHORT_VERTEX.search(text)  # looked for only now: it costs a tenth of a second on a big file
        if not short:
            raise
        line = text.count("\n", 0, short.start()) + 1
        raise ValueError(f"line {line} is a vertex of fewer than 3 coordinates ({short.group(0).strip()!r}); "
                         f"expected 'v x y z'") from None


def _plain_obj_lines(lines) -> list[str]:
    """The same OBJ with x y z only on vertex lines, absolute vertex indices only on face lines, and no
    comments after either (vertex and face order unchanged)."""
    out, n_vertices = [], 0
    for line in lines:
        if line.startswith(("v ", "v\t", "f ", "f\t")):
            parts = line.split("#", 1)[0].split()
            if parts[0] == "v":
                n_vertices += 1
                line = " ".join(parts[:4]) + "\n"
            else:
                idx = [int(t.split("/")[0]) for t in parts[1:]]
                line = "f " + " ".join(str(i if i > 0 else n_vertices + i + 1) for i in idx) + "\n"
        out.append(line)
    return out


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise MeshFileError(f"{path}: no such file")
    if path.is_dir():
        raise MeshFileError(f"{path}: is a folder, not a mesh file")
    if not path.is_file():  # a pipe would be read to its end, then opened again by meshio and wait for ever
        raise MeshFileError(f"{path}: is not a regular file (a pipe or a device); save the mesh to a file")


def _read_raw(path: Path) -> bytes:
    _check_exists(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise MeshFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def _decompress(raw: bytes, path: Path) -> bytes:
    try:
        return gzip.decompress(raw)
    except (OSError, EOFError, zlib.error) as exc:
        raise MeshFileError(f"{path}: not a valid gzip file ({exc})") from None


def _check_header(data: bytes, fmt: str, path: Path) -> None:
    """Raise MeshFileError for the malformed files that meshio would loop forever on (a PLY header without
    its end, an OFF file without counts) or misreport (a truncated binary STL, read as text)."""
    if fmt == "ply" and data.startswith(b"ply") and b"end_header" not in data[:1 << 20]:
        raise MeshFileError(f"{path}: malformed PLY: its header has no end_header line")
    if fmt == "off":
        lines = [ln for ln in data[:1 << 16].splitlines() if ln.strip() and not ln.lstrip().startswith(b"#")]
        if len(lines) < 2:
            raise MeshFileError(f"{path}: malformed OFF: no vertex and face counts after its header")
    if fmt == "stl" and len(data) >= 84 and not _ascii_stl(data):
        n = int.from_bytes(data[80:84], "little")  # binary STL: 80-byte header, count, 50 bytes a triangle
        need = 84 + 50 * n
        if len(data) < need:
            raise MeshFileError(f"{path}: malformed binary STL: {n} triangles need {need} bytes, the file "
                                f"has {len(data)} (truncated?)")
        if len(data) > need and (len(data) - 84) % 50 == 0:  # whole triangles beyond the count: which is right?
            raise MeshFileError(f"{path}: malformed binary STL: its header counts {n} triangles, its bytes hold "
                                f"{(len(data) - 84) // 50}")


def _ascii_stl(data: bytes) -> bool:
    """Whether an STL's bytes begin as an ASCII one: ``solid`` in any case (older CAD exporters write their
    keywords in capitals, which numpy-stl reads)."""
    return data.lstrip()[:5].lower() == b"solid"


def _meshio_read(data: bytes, fmt: str, path: Path, compressed: bool):
    import meshio

    # a UTF-8 mark before a text file's first line (Notepad's): meshio would lose that line (a binary
    # STL's free 80-byte header may start with the same bytes: it is left alone)
    bom = data.startswith(b"\xef\xbb\xbf") and (fmt in ("obj", "off") or data[3:8] in (b"ply\n", b"ply\r")
                                                 or _ascii_stl(data[3:]))
    if bom:
        data = data[3:]
    _check_header(data, fmt, path)
    if fmt == "obj":
        return _read_obj_text(data.decode("utf-8", errors="replace"))
    trailing = fmt == "stl" and len(data) >= 84 and not _ascii_stl(data) and len(data) > 84 + 50 * int.from_bytes(
        data[80:84], "little")
    if trailing:  # bytes after the counted triangles (an exporter's padding or a footer): not part of the mesh
        data = data[:84 + 50 * int.from_bytes(data[80:84], "little")]
    if not compressed and not bom and not trailing:
        return meshio.read(path, file_format=fmt)
    # meshio's binary readers want a real file: unpack (or drop the mark) in a temp folder.
    with tempfile.TemporaryDirectory(prefix="facexfer-") as tmp:
        inner = Path(tmp) / f"mesh.{fmt}"
        inner.write_bytes(data)
        return meshio.read(inner, file_format=fmt)


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh from an OBJ, PLY, STL or OFF file (optionally ``.gz``), or a glTF.

    Parameters
    ----------
    path : str or path-like
        The file. Its suffix chooses the format (``.obj``, ``.ply``, ``.stl``,
        ``.off``, each optionally followed by ``.gz``; ``.glb``, ``.gltf``: read by
        :func:`facexfer.gltf.read_gltf_mesh`, with its appearance).

    Returns
    -------
    Mesh
        ``V`` (n, 3) float64 in the file's vertex order, ``F`` (m, 3) int64 with
        polygons triangulated; ``polygons`` the file's own faces when it has
        others than triangles (else None).

    Raises
    ------
    MeshFileError
        The file is missing, unreadable, of an unknown format, not valid gzip,
        malformed for its format, or holds no surface faces.
    MeshError
        The contents are not a valid triangle mesh (see :func:`validate_mesh`).
    """
    path = as_path(path, "the mesh file's path")
    if path.is_dir():  # said before its name's suffix is
        _check_exists(path)
    if path.suffix.lower() in GLTF_SUFFIXES:
        from .gltf import read_gltf_mesh

        _check_exists(path)
        return read_gltf_mesh(path)
    fmt, compressed = _format_of(path)
    raw = _read_raw(path)
    data = _decompress(raw, path) if compressed else raw
    said = io.StringIO()
    other = {}
    try:
        # meshio prints its complaints, and for some malformed PLY and OFF files calls sys.exit
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said), warnings.catch_warnings():
            # meshio's STL reader guesses binary from a size it computes in 32 bits: an overflow warning on a
            # large ASCII file, which it then reads (or cannot), and the user needs neither
            warnings.simplefilter("ignore", RuntimeWarning)
            m = _meshio_read(data, fmt, path, compressed)
    except MeshFileError:
        raise
    except (Exception, SystemExit) as exc:  # meshio's parsers raise many types; all mean "malformed"
        detail = said.getvalue().split("\n")[0].strip() if isinstance(exc, SystemExit) else exc
        # files common exporters write that meshio does not read: a maintained reader of the format reads them
        m, other = _other_reader(data, fmt) if fmt in ("stl", "ply", "off") else (None, None)
        if m is None:
            raise MeshFileError(f"{path}: could not be read as {fmt.upper()}: {detail or 'malformed'}"
                                f"{_looks_like(data, fmt)}") from None
    try:
        blocks = _surface_blocks(m.cells, str(path))
    except MeshFileError as exc:
        raise MeshFileError(f"{exc}{_looks_like(data, fmt)}") from None
    # a quad (0,1,2,3): (0,1,2), (0,2,3). Degenerate faces and non-manifold edges are read (scans carry them;
    # the pipeline fits around them), and refused where a mesh must be clean (a generic's)
    V, F = validate_mesh(m.points, fan_triangles(blocks), source=str(path), defects="allow")
    # the file's own polygons are kept for writing the results back in them, and an OBJ's text and appearance
    template, appearance = (_obj_extras(data, V, F, path) if fmt == "obj" else
                            _ply_extras(m, data, V, F, path, other.get("face_uv"), blocks, other.get("notes", []))
                            if fmt == "ply" else (None, _noted(other.get("notes"))))
    return Mesh(V, F, polygons=tuple(blocks) if any(P.shape[1] != 3 for P in blocks) else None,
                appearance=appearance, template=template, tolerant=True)


def _looks_like(data: bytes, fmt: str) -> str:
    """``; its bytes look like ...`` where a file that its extension's reader cannot read is plainly of another
    format (an STL saved as .obj), else ``""``."""
    head = data[:4096].lstrip()
    kind = ("glb" if data[:4] == b"glTF" else "ply" if head[:3] == b"ply" else
            "off" if head[:3] in (b"OFF", b"COF", b"NOF") else "stl" if head[:5].lower() == b"solid" else
            "stl" if len(data) >= 84 and 84 + 50 * int.from_bytes(data[80:84], "little") == len(data) else
            "obj" if re.search(rb"^v[ \t]", head, re.MULTILINE) else None)
    if kind is None or kind == fmt:
        return ""
    return f"; its bytes look like {'a glTF binary' if kind == 'glb' else kind.upper()}: is its extension wrong?"


#: An OBJ's lines that say it has more than positions and faces.
_OBJ_APPEARANCE = re.compile(rb"^(?:vt|vn|mtllib|usemtl)[ \t]|^v[ \t]+\S+[ \t]+\S+[ \t]+\S+[ \t]+[-+.\d]", re.MULTILINE)


@dataclass(frozen=True, eq=False)
class PlyTemplate:
    """What a PLY's vertices carry beyond x y z (colours, texture coordinates, normals, any other property),
    as meshio read them, written again with every expression's PLY."""

    n_vertices: int
    point_data: dict = field(repr=False)


#: A PLY's vertex normals.
_PLY_NORMAL = ("nx", "ny", "nz")
#: PLY vertex properties that are texture coordinates, by the names exporters use.
_PLY_UV = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))
_PLY_TEXTURE = re.compile(rb"^comment\s+TextureFile\s+(\S.*?)\s*$", re.MULTILINE)


def _other_reader(data: bytes, fmt: str):
    """(a meshio.Mesh, per-face texture coordinates or None) read by the format's maintained reader where
    meshio's cannot: numpy-stl for STL (an ASCII STL as trimesh and others write it), plyfile for PLY (faces
    with more properties than their corners: colours, MeshLab's texture coordinates, a list named
    ``vertex_index``), trimesh for OFF (colours after a vertex or a face, as MeshLab writes them, a COFF or
    NOFF header, faces of four or more corners: triangulated); (None, None) where that reader cannot either."""
    import meshio

    try:
        if fmt == "off":
            from trimesh.exchange.off import load_off

            got = load_off(io.BytesIO(data))
            faces = np.asarray(got["faces"], dtype=np.int64).reshape(-1, 3)
            polygons, extra = _off_lines(data)
            # it passes over a face line it cannot read (an edge, a line cut short): a face dropped is not a reading
            if polygons is None or len(faces) != sum(P.shape[0] * (P.shape[1] - 2) for _, P in polygons):
                return None, None
            notes = [f"the values after each {', '.join(extra)} (colours, normals or texture coordinates) are not "
                     f"carried into the outputs"] if extra else []
            # its faces as the file lists them (trimesh triangulates quads in an order of its own): polygons are
            # kept, and fanned as an OBJ's and a PLY's are
            return meshio.Mesh(np.asarray(got["vertices"], dtype=np.float64), polygons), {"notes": notes}
        if fmt == "stl":
            from stl import mesh as stl_mesh

            body = data[3:] if data.startswith(b"\xef\xbb\xbf") else data
            facets = stl_mesh.Mesh.from_file("mesh.stl", fh=io.BytesIO(body)).vectors.astype(np.float64)
            if not len(facets):  # it passes over what it cannot parse: nothing read is not a reading
                return None, None
            # the facets' corners merged where they coincide, in the order they first appear: as meshio reads a
            # binary STL, so an ASCII and a binary STL of the same triangles give one vertex order
            from .mesh import merge_identical

            points, index = merge_identical(facets.reshape(-1, 3))
            return meshio.Mesh(points, [("triangle", index.reshape(-1, 3))]), {}
        from plyfile import PlyData

        ply = PlyData.read(io.BytesIO(data))
        vertex, face = ply["vertex"], ply["face"]
        points = np.column_stack([vertex[k] for k in ("x", "y", "z")]).astype(np.float64)
        lists = [p.name for p in face.properties if hasattr(p, "len_dtype")]
        corners = next((n for n in ("vertex_indices", "vertex_index") if n in lists), lists[0] if lists else None)
        if corners is None:
            return None, None
        blocks = _runs(list(face[corners]))
        point_data = {p.name: np.asarray(vertex[p.name]) for p in vertex.properties if p.name not in ("x", "y", "z")}
        uv = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in face["texcoord"]] \
            if "texcoord" in lists else None
        per_face = [p.name for p in face.properties if p.name not in (corners, "texcoord")]
        notes = [f"its per-face properties ({', '.join(per_face)}) are not carried into the outputs"] if per_face else []
        return meshio.Mesh(points, blocks, point_data=point_data), {"face_uv": uv, "notes": notes}
    except ImportError:
        return None, None
    except Exception:  # that reader's many kinds of "malformed": the caller says meshio's words
        return None, None


def _runs(polygons: list) -> list:
    """meshio cell blocks of faces (each a sequence of its corners' indices, as ints or their text): runs of
    one size, in file order, as (k, c) int64 arrays."""
    blocks, start = [], 0
    for i in range(1, len(polygons) + 1):
        if i == len(polygons) or len(polygons[i]) != len(polygons[start]):
            run = polygons[start:i]
            if isinstance(run[0][0], bytes):  # a file's text: parsed once for the whole run
                run = np.fromstring(b" ".join(b" ".join(t) for t in run), dtype=np.int64, sep=" ").reshape(len(run), -1)
            run = np.array(run, dtype=np.int64)
            blocks.append(("triangle" if run.shape[1] == 3 else "polygon", run))
            start = i
    return blocks


def _noted(notes):
    """An appearance that holds only what a file had that is not carried (None where nothing)."""
    from .appearance import Appearance

    return Appearance(notes=tuple(notes)) if notes else None


def _off_lines(data: bytes) -> tuple[list | None, list]:
    """An OFF file's faces (meshio cell blocks: :func:`_runs`), or None where a face line is
    missing, names fewer than three corners, or is shorter than the corners it names; and which of its lines
    carry values beyond their own ("vertex", "face": colours, normals, texture coordinates)."""
    text = data[3:] if data.startswith(b"\xef\xbb\xbf") else data
    lines = [t for t in (ln.split(b"#", 1)[0].split() for ln in text.splitlines()) if t]
    try:
        start = 1 if lines[0][0].endswith(b"OFF") and len(lines[0]) == 1 else 0  # counts may follow the keyword
        counts = lines[start] if start else lines[0][1:]
        n_vertices, n_faces = int(counts[0]), int(counts[1])
        points = lines[start + 1:start + 1 + n_vertices]
        rows = lines[start + 1 + n_vertices:start + 1 + n_vertices + n_faces]
        sizes = [int(t[0]) for t in rows]
        if len(rows) < n_faces or any(k < 3 or len(t) < k + 1 for k, t in zip(sizes, rows)):
            return None, []
        polygons = _runs([t[1:k + 1] for k, t in zip(sizes, rows)])
    except (IndexError, ValueError):
        return None, []
    extra = [name for name, more in (("vertex", any(len(t) > 3 for t in points)),
                                     ("face", any(len(t) > k + 1 for k, t in zip(sizes, rows)))) if more]
    return polygons, extra


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
              "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4",
              "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_vertex_types(data: bytes) -> dict:
    """The numpy type each scalar property of a PLY's vertex element is declared with, from its header."""
    end = data.find(b"end_header")
    types, inside = {}, False
    for line in data[:end if end >= 0 else 0].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words[:1] == ["element"]:
            inside = words[1:2] == ["vertex"]
        elif inside and len(words) == 3 and words[0] == "property" and words[1] in _PLY_TYPES:
            types[words[2]] = np.dtype(_PLY_TYPES[words[1]])
    return types


def _ply_extras(m, data: bytes, V: np.ndarray, F: np.ndarray, path: Path, face_uv=None, blocks=None, notes=()):
    """A PLY's :class:`PlyTemplate` and :class:`~facexfer.appearance.Appearance` (texture coordinates,
    normals and colours per vertex, or MeshLab's texture coordinates per face corner ``face_uv``, a
    ``TextureFile`` comment's image); None where it has none."""
    from .appearance import Appearance, Material

    pd = {k: np.asarray(v) for k, v in m.point_data.items() if np.asarray(v).shape[:1] == (len(V),)}
    declared = _ply_vertex_types(data)
    for k, v in pd.items():  # meshio 5.3 reads a binary PLY's uchar as int8: colours over 127 turned negative
        want = declared.get(k)
        if want is not None and v.dtype != want and v.dtype.itemsize == want.itemsize and v.dtype.kind in "iu" \
                and want.kind in "iu":
            pd[k] = v.view(want.newbyteorder("="))
    if not pd and face_uv is None and not notes:
        return None, None
    uv = next((np.column_stack([pd[a], pd[b]]).astype(np.float64) for a, b in _PLY_UV if a in pd and b in pd), None)
    corner_uv = F.copy() if uv is not None else None
    if uv is None and face_uv is not None and all(len(t) == len(P) for t, P in
                                                  zip(face_uv, (p for b in blocks for p in b))):
        # a texture coordinate per face corner (MeshLab): the corners of each face's fan triangles
        uv = np.concatenate(face_uv)
        offsets = np.cumsum([0] + [len(t) for t in face_uv])[:-1]
        sizes = np.array([len(t) for t in face_uv])
        fan = [(o, o + i, o + i + 1) for o, k in zip(offsets, sizes) for i in range(1, k - 1)]
        corner_uv = np.array(fan, dtype=np.int64)
    normals = np.column_stack([pd[k] for k in _PLY_NORMAL]).astype(np.float64) \
        if all(k in pd for k in _PLY_NORMAL) else None
    colors = None
    if all(k in pd for k in ("red", "green", "blue")):
        colors = np.column_stack([pd[k] for k in ("red", "green", "blue")]).astype(np.float64)
        if any(pd[k].dtype.kind in "iu" for k in ("red", "green", "blue")):
            colors /= 255.0
    header = data[:data.find(b"end_header")]
    found = _PLY_TEXTURE.search(header)
    materials, files = (), ()
    if found and found.group(1).strip().lower() in (b"none", b"null", b"-"):  # a scanner's way of naming no image
        found = None
    if found:
        name = found.group(1).decode("utf-8", errors="replace")
        image = (path.parent / name).resolve()
        materials = (Material(Path(name).stem, (1.0, 1.0, 1.0), image),)
        files = ((image, Path(name)),) if image.is_file() else ()
    appearance = None
    if uv is not None or normals is not None or colors is not None or notes:
        appearance = Appearance(uv=uv, corner_uv=corner_uv, normals=normals, notes=tuple(notes),
                                corner_normal=F.copy() if normals is not None else None, colors=colors,
                                materials=materials, face_material=np.zeros(len(F), np.int64) if materials else None,
                                files=files)
    return (PlyTemplate(len(V), pd) if pd else None), appearance


def _obj_extras(data: bytes, V: np.ndarray, F: np.ndarray, path: Path):
    """An OBJ's :class:`~facexfer.obj.ObjTemplate` and :class:`~facexfer.appearance.Appearance` (None where it
    has none, or where they do not match what meshio read: a warning says so)."""
    import warnings

    from .obj import ObjTemplate, read_appearance

    template = ObjTemplate.from_bytes(data, V)
    if template is None:
        warnings.warn(f"{path}: its vertex lines could not be matched with the {len(V)} vertices read; OBJ "
                      f"outputs are written anew, without its other lines", stacklevel=3)
    appearance = None
    if _OBJ_APPEARANCE.search(data):
        try:
            appearance = read_appearance(data.decode("utf-8", errors="replace").lstrip("\ufeff"), path.parent)
            if appearance is not None:
                appearance.check(len(V), len(F))
        except (MeshError, ValueError, IndexError) as exc:  # a line this reader cannot place: the mesh still is
            warnings.warn(f"{path}: its texture coordinates, normals or materials are left out ({exc})",
                          stacklevel=3)
            appearance = None
    if template is not None and appearance is not None and appearance.normals is not None:
        from dataclasses import replace

        template = replace(template, normals=appearance.normals)  # the file's own: written as its lines were
    return template, appearance


def write_mesh(mesh: Mesh, path: str | os.PathLike, faces_text: bytes | None = None) -> Path:
    """Write a mesh atomically; the suffix chooses the format.

    Parameters
    ----------
    mesh : Mesh
    path : str or path-like
        ``.obj``, ``.ply`` (binary), ``.stl`` (binary) or ``.off``, optionally followed by ``.gz``. An OBJ
        is written by facexfer (:mod:`facexfer.obj`): a mesh read from an OBJ as that file with new ``v``
        lines (its ``vt``, ``f v/vt/vn``, materials and every other line unchanged; its ``vn`` lines too,
        unless the mesh's normals were turned for new positions, :meth:`Mesh.with_vertices`), else ``v``
        (``vn``, ``vt``) and ``f`` lines; coordinates to :data:`facexfer.obj.SIGNIFICANT` significant digits
        of the largest one (the original text where the positions are the file's own). An OFF is written by
        facexfer too, ``V`` to every bit. PLY and STL are written by meshio: PLY keeps ``V`` bit for bit and
        a PLY's own vertex properties (of a mesh read from another format: its vertex colours, normals and
        texture coordinates where each vertex has one, and the name of its texture image); STL stores
        float32. STL holds triangles, OBJ, PLY and OFF ``mesh.polygons`` where it has them (quads stay
        quads). :func:`not_carried` says what a format leaves out.
    faces_text : bytes, optional
        The face lines of this mesh's faces in the file's format (OBJ: :func:`facexfer.obj.face_lines`;
        OFF: :func:`_off_faces`), when many meshes of one topology are written: made once.

    Returns
    -------
    Path
        The path written. On failure nothing is left at ``path``.
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(f"write_mesh expects a facexfer.Mesh; got {type(mesh).__name__}")
    path = as_path(path, "the mesh file's path")
    fmt, compressed = _format_of(path, writing=True)
    with atomic_path(path) as tmp:
        if fmt in ("obj", "off"):
            data = _obj_file(mesh, faces_text) if fmt == "obj" else _off_file(mesh, faces_text)
            tmp.write_bytes(gzip.compress(data, mtime=0) if compressed else data)
        else:
            _meshio_write(mesh, tmp, fmt, compressed)
    return path


def _off_faces(blocks) -> bytes:
    """An OFF file's face lines for faces ``blocks`` ((k, c) arrays, in order: :func:`_blocks`)."""
    lines = []
    for P in blocks:
        line = f"{P.shape[1]}" + " {}" * P.shape[1] + "\n"
        lines.extend(line.format(*f) for f in P.tolist())
    return "".join(lines).encode()


def _off_file(mesh: Mesh, faces_text: bytes | None = None) -> bytes:
    """The OFF file of ``mesh``: its vertices to every bit (the shortest text that reads back as the same
    float64) and its faces (the file's own polygons where it has them); ``faces_text`` its face lines
    (:func:`_off_faces`) when made once for many. Written by facexfer rather than meshio, whose writer holds
    triangles only and formats each number as a numpy scalar (a 10k-vertex head's 54 files: 5.3 s with
    meshio's writer, 2.7 s with this one)."""
    blocks = _blocks(mesh, "off")
    head = f"OFF\n{mesh.n_vertices} {sum(len(P) for P in blocks)} 0\n".encode()
    points = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in mesh.V.tolist()).encode()
    return head + points + (_off_faces(blocks) if faces_text is None else faces_text)


def _blocks(mesh: Mesh, fmt: str) -> tuple:
    """The faces to write: the file's own polygons where the format holds them (OBJ, PLY, OFF; STL has no
    others), else the triangles."""
    return mesh.polygons if mesh.polygons is not None and fmt in ("obj", "ply", "off") else (mesh.F,)


def _obj_file(mesh: Mesh, faces_text: bytes | None) -> bytes:
    from .obj import obj_bytes

    if _has_obj_template(mesh):
        return mesh.template.render(mesh.V, _turned_normals(mesh, mesh.template.n_normals))
    return obj_bytes(mesh.V, _blocks(mesh, "obj"), faces_text, mesh.appearance)


def _turned_normals(mesh: Mesh, rows: int):
    """The normals to write in place of the file's own (``rows`` of them): the appearance's, where
    :meth:`Mesh.with_vertices` turned them for new positions; None where they are the file's."""
    a, own = mesh.appearance, mesh.template.normals
    if a is None or a.normals is None or len(a.normals) != rows or a.normals is own or \
            (own is not None and np.array_equal(a.normals, own)):
        return None
    return a.normals


def _meshio_write(mesh: Mesh, tmp: Path, fmt: str, compressed: bool) -> None:
    """A binary PLY or STL through meshio (OBJ and OFF are written by facexfer)."""
    import meshio

    blocks = _blocks(mesh, fmt)
    if fmt == "ply" and mesh.n_vertices < 2**31:
        blocks = [P.astype(np.int32) for P in blocks]  # PLY has no 64-bit integers; meshio would cast with a warning
    # a PLY's own vertex properties (colours, texture coordinates) go back into every PLY written of it
    point_data = None
    if fmt == "ply" and isinstance(mesh.template, PlyTemplate):
        point_data = mesh.template.point_data
        if all(k in point_data for k in _PLY_NORMAL):
            point_data = _ply_normals(point_data, mesh.appearance)
    elif fmt == "ply" and mesh.appearance is not None:  # a head read from another format: what PLY can hold
        point_data = _appearance_point_data(mesh) or None
    if point_data:  # a big-endian PLY's own properties: meshio's writer knows native types only
        point_data = {k: v.astype(v.dtype.newbyteorder("="), copy=False) if isinstance(v, np.ndarray) else v
                      for k, v in point_data.items()}
    m = meshio.Mesh(points=mesh.V, cells=[(_CELL_TYPE.get(P.shape[1], "polygon"), P) for P in blocks],
                    point_data=point_data)
    texture = _ply_texture(mesh) if fmt == "ply" else None
    if not compressed and texture is None:
        meshio.write(tmp, m, file_format=fmt, binary=True)
        return
    buf_path = tmp.with_name(tmp.name[: -len(".gz")]) if compressed else tmp
    try:
        meshio.write(buf_path, m, file_format=fmt, binary=True)
        data = buf_path.read_bytes()
        if texture is not None:  # MeshLab's comment naming the texture image, which meshio does not write
            at = data.index(b"\n", data.index(b"\nformat ") + 1) + 1
            data = data[:at] + b"comment TextureFile " + texture.encode() + b"\n" + data[at:]
        tmp.write_bytes(gzip.compress(data, mtime=0) if compressed else data)
    finally:
        if compressed:
            buf_path.unlink(missing_ok=True)


def _ply_texture(mesh: Mesh) -> str | None:
    """The texture image a PLY of ``mesh`` names (MeshLab's ``comment TextureFile``): its one material's image,
    where it is a file copied beside the outputs (``appearance.files``); None otherwise."""
    a = mesh.appearance
    if a is None or len(a.materials) != 1 or a.materials[0].texture is None:
        return None
    rel = next((r for source, r in a.files if Path(source) == Path(a.materials[0].texture)), None)
    return None if rel is None else Path(rel).as_posix()


def _per_vertex(table, corners, F: np.ndarray, n: int):
    """(n, c) values of ``table`` at each vertex where every corner of it has the same one (``corners``: each
    triangle corner's row, -1 none), and whether every vertex in a face has one: (values, True), else
    (None, False)."""
    if table is None or (corners < 0).any():
        return None, False
    at = table[corners].reshape(-1, table.shape[1])
    vertex = F.ravel()
    first = np.full(n, -1, dtype=np.int64)
    first[vertex[::-1]] = np.arange(len(vertex))[::-1]  # each vertex's first corner
    values = np.zeros((n, table.shape[1]))
    used = first >= 0
    values[used] = at[first[used]]
    return (values, True) if np.array_equal(at, values[vertex]) else (None, False)


def _appearance_point_data(mesh: Mesh) -> dict:
    """The vertex properties a PLY of a mesh not read from a PLY carries of its appearance: ``red green blue``
    (uchar), ``nx ny nz`` (each vertex's corners' normals averaged) and ``s t`` where each vertex has one
    texture coordinate (:func:`not_carried` says what it cannot hold)."""
    a, F, n = mesh.appearance, mesh.F, mesh.n_vertices
    out = dict(_ply_still_properties(mesh))
    if a.normals is not None:
        corners = a.corner_normal.ravel()
        keep = corners >= 0
        summed = np.column_stack([np.bincount(F.ravel()[keep], a.normals[corners[keep]][:, i], minlength=n)
                                  for i in range(3)])
        length = np.linalg.norm(summed, axis=1, keepdims=True)
        N = np.where(length > 0, summed / np.maximum(length, 1e-300), 0.0).astype(np.float32)
        out.update({k: N[:, i] for i, k in enumerate(_PLY_NORMAL)})
    return out


def _ply_still_properties(mesh: Mesh) -> dict:
    """The vertex properties of :func:`_appearance_point_data` that no expression changes: ``red green blue``
    and, where each vertex has one texture coordinate, ``s t`` (made once for a mesh's expressions)."""
    a, F, n = mesh.appearance, mesh.F, mesh.n_vertices

    def make():
        out = {}
        if a.colors is not None:
            rgb = np.clip(np.round(a.colors * 255.0), 0, 255).astype(np.uint8)
            out.update({k: rgb[:, i] for i, k in enumerate(("red", "green", "blue"))})
        uv, ok = _per_vertex(a.uv, a.corner_uv, F, n) if a.uv is not None else (None, False)
        if ok:
            out.update({"s": uv[:, 0].astype(np.float32), "t": uv[:, 1].astype(np.float32)})
        return out
    return a.by_corners("ply_vertex_properties", F, n, make)


def not_carried(mesh: Mesh, fmt: str) -> list:
    """What of ``mesh``'s appearance mesh files of format ``fmt`` (obj, ply, stl, off) leave out, one sentence
    each (the glTF carries it all); empty where nothing."""
    a = mesh.appearance
    if a is None or fmt == "obj":
        return []
    has = [name for name, there in (("texture coordinates", a.uv is not None), ("normals", a.normals is not None),
                                    ("vertex colours", a.colors is not None), ("materials", bool(a.materials)))
           if there]
    if not has:
        return []
    if fmt in ("stl", "off"):
        listed = has[0] if len(has) == 1 else f"{', '.join(has[:-1])} and {has[-1]}"
        return [f"{fmt.upper()} holds positions and faces only: the {fmt.upper()} outputs leave out its {listed}, "
                f"which expressions.glb carries"]
    notes = []
    own = mesh.template.point_data if isinstance(mesh.template, PlyTemplate) else None
    carried = (any(u in own and v in own for u, v in _PLY_UV) if own is not None else
               "s" in _ply_still_properties(mesh) if a.uv is not None else True)
    if a.uv is not None and not carried:
        notes.append("its texture coordinates are split at seams (a vertex with two or more), which a PLY's "
                     "vertex properties cannot hold: the PLY outputs leave them out, expressions.glb carries them")
    if a.materials and _ply_texture(mesh) is None:
        notes.append("the PLY outputs do not name its material or texture image (a PLY names one image file, "
                     "beside it); expressions.glb carries them")
    return notes


def _ply_normals(point_data: dict, appearance) -> dict:
    """A PLY's vertex properties with its normals (``nx``, ``ny``, ``nz``, one per vertex) the appearance's,
    where :meth:`Mesh.with_vertices` turned them for new positions; else as the file had them."""
    own = np.column_stack([point_data[k] for k in _PLY_NORMAL])
    N = None if appearance is None else appearance.normals
    if N is None or N.shape != own.shape or np.array_equal(N, own.astype(np.float64)):
        return point_data
    return {**point_data, **{k: N[:, i].astype(point_data[k].dtype) for i, k in enumerate(_PLY_NORMAL)}}


def _has_obj_template(mesh: Mesh) -> bool:
    from .obj import ObjTemplate

    return isinstance(mesh.template, ObjTemplate)


def write_meshes(jobs) -> list[Path]:
    """:func:`write_mesh` for each ``(mesh, path)``, in one process; the face lines of OBJ and OFF files whose
    meshes share their faces (the expressions of one individual) are made once.

    Parameters
    ----------
    jobs : iterable of (Mesh, str or path-like)
        A job's mesh may also be a function of no arguments that returns it, called when its file is
        written: the expressions of a large scan are then made one at a time, not all held at once.

    Returns
    -------
    list of Path
        The paths written, in the jobs' order.
    """
    from .obj import faces_text_of

    jobs = [(mesh, as_path(path, "the mesh file's path")) for mesh, path in jobs]
    for mesh, _ in jobs:  # refused before any file is written
        if not (isinstance(mesh, Mesh) or callable(mesh)):
            raise TypeError(f"write_mesh expects a facexfer.Mesh; got {type(mesh).__name__}")
    faces = {}  # id of a shared F -> its f lines
    out = []
    for mesh, path in jobs:
        if not isinstance(mesh, Mesh):
            mesh = mesh()
            if not isinstance(mesh, Mesh):
                raise TypeError(f"write_meshes: the function for {path} returned a {type(mesh).__name__}, "
                                f"not a facexfer.Mesh")
        text = None
        fmt = _format_of(path, writing=True)[0]
        if fmt == "obj" and not _has_obj_template(mesh):
            a = mesh.appearance  # an expression's has its own normals, the rest shared with the neutral's
            key = ("obj", id(mesh.F), id(mesh.polygons)) + (() if a is None else tuple(
                id(x) for x in (a.uv, a.corner_uv, a.corner_normal, a.materials, a.face_material)))
            if key not in faces:
                faces[key] = (faces_text_of(_blocks(mesh, "obj"), a), mesh)  # kept: its ids stay its own
            text = faces[key][0]
        elif fmt == "off":
            key = ("off", id(mesh.F), id(mesh.polygons))
            if key not in faces:
                faces[key] = (_off_faces(_blocks(mesh, "off")), mesh)
            text = faces[key][0]
        out.append(write_mesh(mesh, path, text))
    return out
