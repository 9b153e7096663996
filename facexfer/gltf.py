"""A glTF 2.0 binary (.glb) with one morph target per expression, and a reader for it.

The file holds one mesh, the neutral, with a morph target per expression: position displacements and the
change of the normals (without it an importer lights an expression with the neutral's normals), their
names in ``mesh.extras.targetNames`` (where Blender and three.js read them for their shape-key sliders)
and in each primitive's extras (where other importers look), default weights 0. Where the mesh has an
:class:`~facexfer.appearance.Appearance`, the file carries its texture coordinates (``TEXCOORD_0``), normals,
vertex colours (``COLOR_0``) and materials with their base-colour textures, embedded; a vertex the file
gave two texture coordinates (a UV seam) becomes two glTF vertices with the same motion: its first copy at the
mesh's place and the others after the mesh's vertices, so the file's vertex i is the mesh's vertex i wherever
every vertex is in a face. Positions are
scaled to glTF's unit, metres, by ``scale``. ``sparse`` writes each target's moving vertices only
(sparse accessors). No dependency beyond numpy (Pillow only to convert a texture that is not PNG or JPEG).

glTF input (:func:`read_gltf_mesh`) is read by trimesh; a ``.glb`` target's own file is kept
(:class:`GltfTemplate`) and written again with the expressions as morph targets of its own meshes, its skin,
materials and extensions (a VRM avatar's, which gains a VRM expression per shape) as they were.
"""

from __future__ import annotations

import copy
import json
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from .errors import MeshError, MeshFileError

__all__ = ["write_glb", "read_glb", "glb_bytes", "read_gltf_mesh", "GltfTemplate", "SharedMeshMoves", "SPARSE_NORMAL"]

_FLOAT, _UINT, _USHORT, _UBYTE = 5126, 5125, 5123, 5121
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_DTYPE = {_FLOAT: np.float32, _UINT: np.uint32, _USHORT: np.uint16, _UBYTE: np.uint8}

#: With ``sparse``, a vertex whose normal turns by more than this (the length of the change of its unit
#: normal) is written even where it does not move.
SPARSE_NORMAL = 1e-2


def _pad(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * (-len(b) % 4)


def _pack_glb(doc: dict, binary: bytes) -> bytes:
    """A glTF binary container: the 12-byte header, the JSON chunk, the BIN chunk."""
    return _container_head(_json_chunk(doc), len(binary)) + binary


def _json_chunk(doc: dict) -> bytes:
    return _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")


def _container_head(js: bytes, length: int) -> bytes:
    """A glTF binary container up to its BIN chunk's bytes (of ``length``): the header, the JSON chunk ``js``
    (:func:`_json_chunk`, its length a multiple of 4), the BIN chunk's own header."""
    return (struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + length) + struct.pack("<II", len(js), 0x4E4F534A)
            + js + struct.pack("<II", length, 0x004E4942))


def _unpack_glb(data: bytes) -> tuple[dict, bytes | None, int]:
    """The JSON document and BIN chunk (None where the file has none) of a glTF binary container whose
    header the caller has checked, and the JSON chunk's type."""
    jlen, jtype = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jlen])
    if len(data) < 28 + jlen:
        return doc, None, jtype
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    return doc, (data[28 + jlen:28 + jlen + blen] if btype == 0x004E4942 else None), jtype


#: A mesh whose centre is farther from the origin than this many times its size is written about its centre
#: (its node translated there): float32 holds 7 digits, and 100 sizes off leaves steps of a millionth of it.
FAR_FROM_ORIGIN = 100.0


def _target_accessors(buf, D: np.ndarray, N: np.ndarray | None, count: int, sparse: float | None,
                      moved: np.ndarray | None = None, T: np.ndarray | None = None) -> dict:
    """A morph target's accessors: positions ``D`` and normal changes ``N`` ((count, 3) each, ``N`` None
    where the primitive has no normals; ``T`` the tangents' changes where it has tangents), dense, or with
    ``sparse`` the rows that move by more than it (``moved``: the lengths to compare, default ``D``'s) or whose
    normal turns by more than :data:`SPARSE_NORMAL`, all sharing one index list."""
    if sparse is None:
        t = {"POSITION": buf.accessor(D.astype(np.float32, copy=False), "VEC3", _ARRAY_BUFFER, True)}
        if N is not None:
            t["NORMAL"] = buf.accessor(N.astype(np.float32, copy=False), "VEC3", _ARRAY_BUFFER)
        if T is not None:
            t["TANGENT"] = buf.accessor(T.astype(np.float32, copy=False), "VEC3", _ARRAY_BUFFER)
        return t
    keep = np.linalg.norm(D, axis=1) if moved is None else moved
    keep = keep > sparse
    if N is not None:
        keep |= np.linalg.norm(N, axis=1) > SPARSE_NORMAL
    rows = np.flatnonzero(keep)
    shared = buf.indices(rows)  # one index list for both
    t = {"POSITION": buf.sparse_accessor(shared, D[rows].astype(np.float32), count, True)}
    if N is not None:
        t["NORMAL"] = buf.sparse_accessor(shared, N[rows].astype(np.float32), count)
    if T is not None:
        t["TANGENT"] = buf.sparse_accessor(shared, T[rows].astype(np.float32), count)
    return t


def _turned_tangents(tangents: np.ndarray, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The change of ``tangents`` (k, 3) turned as their unit normals turn from ``before`` to ``after`` (k, 3), each
    by the least rotation that does it (so a tangent stays at right angles to its normal, and a vertex whose
    normal does not turn keeps its tangent exactly)."""
    axis = np.cross(before, after)
    c = np.einsum("ij,ij->i", before, after)[:, None]
    # Rodrigues with sin folded into the cross product: t c + (v x t) + v (v . t) / (1 + c)
    turned = (tangents * c + np.cross(axis, tangents)
              + axis * np.einsum("ij,ij->i", axis, tangents)[:, None] / np.maximum(1.0 + c, 1e-12))
    return turned - tangents


def _threads() -> int:
    """Threads that make morph targets: the cores (at most 4), or one where ``OMP_NUM_THREADS=1`` says the
    process shares them (a batch's workers)."""
    if os.environ.get("OMP_NUM_THREADS") == "1":
        return 1
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def _in_order(fn, items: list, threads: int):
    """``fn`` of each item, yielded in order; with ``threads`` > 1, made that many at a time ahead of the
    caller (numpy's gathers and the sparse product let go of the GIL), never more than that held."""
    if threads <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        ahead = deque(pool.submit(fn, x) for x in items[:threads])
        for x in items[threads:]:
            got = ahead.popleft().result()
            ahead.append(pool.submit(fn, x))
            yield got
        while ahead:
            yield ahead.popleft().result()


def _unit(X: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(X, axis=1, keepdims=True)
    out = np.where(length > 0, X / np.maximum(length, 1e-300), 0.0)
    out[length[:, 0] == 0] = (0.0, 0.0, 1.0)  # a vertex in no face, or a file's zero normal: any unit vector
    return out


class _Buffer:
    """The binary chunk and the bufferViews and accessors that point into it."""

    def __init__(self, views=None, accessors=None, offset: int = 0, sink=None):
        """A new buffer, or one that goes on after ``offset`` bytes of a document's own (its ``views`` and
        ``accessors`` lists are appended to); ``sink``: a binary file the bytes are written to as they come
        (``blobs`` then stays empty), for files larger than memory should hold twice."""
        self.blobs, self.offset, self.sink = [], offset, sink
        self.views = [] if views is None else views
        self.accessors = [] if accessors is None else accessors

    def view(self, raw: bytes, target=None) -> int:
        self.views.append({"buffer": 0, "byteOffset": self.offset, "byteLength": len(raw),
                           **({"target": target} if target else {})})
        padded = _pad(raw)
        if self.sink is None:
            self.blobs.append(padded)
        else:
            self.sink.write(padded)
        self.offset += len(padded)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, type_: str, target=None, minmax=False) -> int:
        component = {np.float32: _FLOAT, np.uint32: _UINT}[arr.dtype.type]
        acc = {"bufferView": self.view(np.ascontiguousarray(arr).tobytes(), target), "componentType": component,
               "count": int(arr.shape[0]), "type": type_}
        if minmax:
            acc["min"], acc["max"] = _bounds(arr)
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def indices(self, rows) -> tuple:
        """(bufferView, k) of the increasing uint32 row indices ``rows`` (k,) of a sparse accessor, for one or
        several accessors to share; no view where k is 0 (a bufferView may not be empty)."""
        return (self.view(rows.astype(np.uint32).tobytes()) if len(rows) else None, len(rows))

    def sparse_accessor(self, rows, values: np.ndarray, count: int, minmax=False) -> int:
        """A VEC3 float accessor of ``count`` rows, zero but at ``rows`` ((k,) increasing, or :meth:`indices`
        of them already written), which hold ``values``."""
        view, k = rows if isinstance(rows, tuple) else self.indices(rows)
        acc = {"componentType": _FLOAT, "count": int(count), "type": "VEC3"}
        if k:
            acc["sparse"] = {"count": int(k), "indices": {"bufferView": view, "componentType": _UINT},
                             "values": {"bufferView": self.view(np.ascontiguousarray(values).tobytes())}}
        if minmax:
            full = values if k == count else np.vstack([values, np.zeros((1, 3), np.float32)])
            acc["min"], acc["max"] = _bounds(full)
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _bounds(arr: np.ndarray):
    cols = range(arr.shape[1])  # a column at a time: many times faster than min(axis=0) on (n, 3)
    return [float(arr[:, i].min()) for i in cols], [float(arr[:, i].max()) for i in cols]


def _check(V, F, targets):
    from .mesh import validate_mesh

    V, F = validate_mesh(V, F, source="glTF mesh", defects="allow")  # uint32 would wrap a negative index into a valid-looking one
    if not isinstance(targets, Mapping):
        raise MeshError(f"glTF morph targets must be a dict of name -> (n, 3) displacement; got {type(targets).__name__}")
    for k, D in targets.items():
        D = np.asarray(D)
        if D.shape != V.shape or not np.isfinite(D).all():
            raise MeshError(f"glTF morph target {k!r} must be a finite displacement of shape {V.shape} like the "
                            f"mesh; got shape {D.shape}" + ("" if D.shape != V.shape else " with NaN or inf"))
    return V, F


def _normals_of(F: np.ndarray, n: int):
    """A function of positions (n, 3) -> area-weighted unit vertex normals of triangles ``F``, as
    :func:`facexfer.mesh.vertex_normals` (zero at a vertex in no face), each face's normal summed to its
    corners by one sparse product (for many targets of one mesh)."""
    import scipy.sparse as sp

    m = len(F)
    A = sp.csr_matrix((np.ones(3 * m, dtype=np.float32), (F.T.ravel(), np.tile(np.arange(m), 3))), shape=(n, m))
    f0, f1, f2 = (np.ascontiguousarray(F[:, i]) for i in range(3))
    centre = None

    def normals(X):
        nonlocal centre
        if centre is None:
            centre = X.mean(axis=0)
        # float32 (what the file stores) about the mesh's centre, where it keeps about 7 digits of each edge
        X = (X - centre).astype(np.float32)
        x, y, z = (np.ascontiguousarray(X[:, i]) for i in range(3))  # gathers of one coordinate: fast
        ax, ay, az = x[f1] - x[f0], y[f1] - y[f0], z[f1] - z[f0]
        bx, by, bz = x[f2] - x[f0], y[f2] - y[f0], z[f2] - z[f0]
        N = A @ np.column_stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])
        length = np.sqrt(np.einsum("ij,ij->i", N, N))
        return (N / np.maximum(length, 1e-30)[:, None]).astype(np.float64)

    return normals


def _corners(F: np.ndarray, appearance):
    """The glTF vertices: each a (position vertex, texture coordinate, normal) of some corner; returns the
    position vertex of each (k,), its uv and normal rows (-1: none), and the triangles in them (m, 3)."""
    cu = appearance.corner_uv if appearance is not None else None
    cn = appearance.corner_normal if appearance is not None else None
    if cu is None and cn is None:
        return None
    cols = [F.ravel(), (cu if cu is not None else np.full(F.shape, -1)).ravel() + 1,
            (cn if cn is not None else np.full(F.shape, -1)).ravel() + 1]
    keys, inverse = np.unique(np.column_stack(cols), axis=0, return_inverse=True)
    # each mesh vertex's first copy first, in the mesh's order, then the other copies (a UV seam's): the glTF's
    # vertex i is the mesh's vertex i wherever every vertex is in a face, so per-vertex data made for the mesh
    # lines up with the file
    first = np.r_[True, keys[1:, 0] != keys[:-1, 0]]
    order = np.r_[np.flatnonzero(first), np.flatnonzero(~first)]
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    keys = keys[order]
    return keys[:, 0], keys[:, 1] - 1, keys[:, 2] - 1, rank[inverse.reshape(F.shape)]


def _image(material):
    """(bytes, mime type) of a material's texture image as glTF can embed it; a PNG or JPEG as it is, another
    format converted to PNG if Pillow is installed; None with the reason otherwise."""
    path = material.texture if material.image is None else f"of material {material.name}"
    try:
        data = material.image if material.image is not None else Path(material.texture).read_bytes()
    except OSError as exc:
        return None, f"texture {path} cannot be read ({exc.strerror or exc})"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return (data, "image/png"), None
    if data.startswith(b"\xff\xd8\xff"):
        return (data, "image/jpeg"), None
    try:
        import io

        from PIL import Image
    except ImportError:
        return None, f"texture {path} is neither PNG nor JPEG, and Pillow is not installed to convert it " \
                     f"(pip install pillow)"
    try:
        buf = io.BytesIO()
        Image.open(io.BytesIO(data)).save(buf, format="PNG")
    except Exception as exc:  # Pillow raises many types for an image it cannot read
        return None, f"texture {path} could not be converted to PNG ({exc})"
    return (buf.getvalue(), "image/png"), None


def glb_bytes(V, F, targets: dict, name: str = "facexfer", appearance=None, scale: float = 1.0,
              sparse: float | None = None, extras: dict | None = None, notes: list | None = None,
              upright=None) -> bytes:
    """The .glb file contents (:func:`write_glb` writes them without holding them in memory).

    Parameters
    ----------
    V : (n, 3) array_like of float
        The neutral's vertices.
    F : (m, 3) array_like of int
        Its triangles.
    targets : dict of str -> (n, 3) array_like
        Each morph target's displacement of ``V``.
    name : str
        The mesh's and node's name.
    appearance : facexfer.appearance.Appearance, optional
        Texture coordinates, normals, colours, materials to carry.
    scale : float
        Multiplies positions and displacements: metres per unit of ``V``.
    sparse : float, optional
        Write each target as a sparse accessor of the vertices that move by more than this (in the units of
        ``V``) or whose normal turns by more than :data:`SPARSE_NORMAL`; None: dense.
    extras : dict, optional
        JSON written as ``asset.extras``.
    notes : list, optional
        Appended with what could not be carried (a texture that cannot be embedded).
    upright : (3, 3) array_like, optional
        A rotation that takes ``V``'s axes to glTF's (Y up, the face towards +Z), as a parent node of the
        mesh's: a head of another up axis is shown upright, its vertices as given.
    """
    doc, buf = _glb_document(V, F, targets, name, appearance, scale, sparse, extras, notes, upright=upright)
    return _pack_glb(doc, b"".join(buf.blobs))


def _quaternion(M) -> list:
    """glTF's (x, y, z, w) unit quaternion of a rotation matrix M (3, 3) (Shepperd's method)."""
    M = np.asarray(M, dtype=np.float64)
    t = np.trace(M)
    if t > 0:
        r = np.sqrt(1.0 + t) * 2
        q = [(M[2, 1] - M[1, 2]) / r, (M[0, 2] - M[2, 0]) / r, (M[1, 0] - M[0, 1]) / r, 0.25 * r]
    else:
        i = int(np.argmax(np.diag(M)))
        j, k = (i + 1) % 3, (i + 2) % 3
        r = np.sqrt(1.0 + M[i, i] - M[j, j] - M[k, k]) * 2
        q = [0.0] * 4
        q[i], q[j], q[k], q[3] = 0.25 * r, (M[j, i] + M[i, j]) / r, (M[k, i] + M[i, k]) / r, (M[k, j] - M[j, k]) / r
    q = np.asarray(q) / np.linalg.norm(q)
    return [float(x) for x in q]


def _glb_document(V, F, targets, name="facexfer", appearance=None, scale=1.0, sparse=None, extras=None, notes=None,
                  sink=None, upright=None):
    """The glTF document of :func:`glb_bytes` and its buffer (its bytes in ``blobs``, or written to ``sink``)."""
    V, F = _check(V, F, targets)
    notes = [] if notes is None else notes
    corners = _corners(F, appearance)
    if corners is None:
        src, uv_rows, n_rows, tris = np.arange(len(V)), None, None, F
    else:
        src, uv_rows, n_rows, tris = corners
    vertex_normals = _normals_of(F, len(V))
    base_n = vertex_normals(V)
    normals = base_n[src]
    if n_rows is not None and (n_rows >= 0).any():
        own = n_rows >= 0
        normals[own] = appearance.normals[n_rows[own]]
    normals = _unit(normals)
    buf = _Buffer(sink=sink)
    lo, hi = V.min(axis=0), V.max(axis=0)
    # float32 positions of a head far from the origin (a georeferenced scan) would be steps of centimetres:
    # they are written about its centre, the centre a translation of its node
    offset = (lo + hi) / 2 if np.abs(lo + hi).max() / 2 > FAR_FROM_ORIGIN * np.linalg.norm(hi - lo) else None
    P = V[src] if offset is None else V[src] - offset
    attributes = {"POSITION": buf.accessor((P * scale).astype(np.float32), "VEC3", _ARRAY_BUFFER, True),
                  "NORMAL": buf.accessor(normals.astype(np.float32), "VEC3", _ARRAY_BUFFER)}
    if uv_rows is not None and (uv_rows >= 0).any():
        uv = np.where(uv_rows[:, None] >= 0, appearance.uv[np.maximum(uv_rows, 0)], 0.0)
        uv[:, 1] = 1.0 - uv[:, 1]  # OBJ's v points up from the image's lower left, glTF's down from its top left
        attributes["TEXCOORD_0"] = buf.accessor(uv.astype(np.float32), "VEC2", _ARRAY_BUFFER)
    if appearance is not None and appearance.colors is not None:
        colors = np.asarray(appearance.colors, dtype=np.float64)
        if colors.max(initial=0) > 1.0:  # 0-255 values
            colors = colors / 255.0
        attributes["COLOR_0"] = buf.accessor(np.clip(colors[src], 0, 1).astype(np.float32), "VEC3", _ARRAY_BUFFER)
    identity = corners is None  # one glTF vertex per mesh vertex: no gathers

    def morph(key):
        """A target's displacement and normal change in the glTF's vertices (float32 for a dense one) and, for
        a sparse one, the motion in the mesh's units (compared before the scale to metres)."""
        D = np.asarray(targets[key], dtype=np.float64)
        dn = vertex_normals(V + D) - base_n
        if not identity:
            D, dn = D[src], dn[src]
        if sparse is None:
            return (D * scale).astype(np.float32), dn.astype(np.float32), None
        return D * scale, dn, np.linalg.norm(D, axis=1)

    morphs = [_target_accessors(buf, D, dn, len(src), sparse, moved)
              for D, dn, moved in _in_order(morph, list(targets), _threads())]
    doc_materials, images, textures, embedded = [], [], [], {}
    groups = [(None, np.arange(len(tris)))]
    if appearance is not None and appearance.materials and appearance.face_material is not None:
        fm = appearance.face_material
        groups = [(k, np.flatnonzero(fm == k)) for k in range(-1, len(appearance.materials))]
        groups = [(k, rows) for k, rows in groups if len(rows)]
        for mat in appearance.materials:
            pbr = {"baseColorFactor": [*map(float, mat.color[:3]), 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}
            if mat.texture is not None or mat.image is not None:
                image, why = _image(mat)
                if image is None:
                    notes.append(why)
                elif image[0] in embedded:  # one atlas of several materials: embedded once
                    pbr["baseColorTexture"] = {"index": embedded[image[0]]}
                else:
                    images.append({"bufferView": buf.view(image[0]), "mimeType": image[1],
                                   # the file's name, which importers name the image by (Blender: not
                                   # Image_0); an embedded one's, its material's
                                   "name": Path(mat.texture).stem if mat.texture is not None else mat.name})
                    textures.append({"source": len(images) - 1, "sampler": 0})
                    embedded[image[0]] = len(textures) - 1
                    pbr["baseColorTexture"] = {"index": len(textures) - 1}
            doc_materials.append({"name": mat.name, "pbrMetallicRoughness": pbr,
                                  **({"doubleSided": True} if mat.double_sided else {})})
    names = list(targets)
    primitives = []
    for k, rows in groups:
        prim = {"attributes": attributes, "indices": buf.accessor(tris[rows].reshape(-1).astype(np.uint32), "SCALAR",
                                                                   _ELEMENT_ARRAY_BUFFER), "mode": 4}
        if k is not None and k >= 0:
            prim["material"] = int(k)
        if names:
            prim["targets"] = morphs
            prim["extras"] = {"targetNames": names}
        primitives.append(prim)
    mesh = {"name": name, "primitives": primitives}
    if names:
        mesh["weights"] = [0.0] * len(names)
        mesh["extras"] = {"targetNames": names}
    asset = {"version": "2.0", "generator": "facexfer"}
    if extras:
        asset["extras"] = extras
    nodes, roots = [{"mesh": 0, "name": name,
                     **({"translation": (offset * scale).tolist()} if offset is not None else {})}], [0]
    if upright is not None:  # a parent that stands a head of another up axis upright in glTF's (+Y); the
        # vertices and morph targets stay in the file's axes, as every other output has them
        nodes.append({"name": f"{name} upright", "rotation": _quaternion(upright), "children": [0],
                      "extras": {"facexfer": "upright"}})
        roots = [1]
    doc = {"asset": asset, "scene": 0, "scenes": [{"nodes": roots}], "nodes": nodes,
           "meshes": [mesh], "accessors": buf.accessors, "bufferViews": buf.views,
           "buffers": [{"byteLength": buf.offset}]}
    if doc_materials:
        doc["materials"] = doc_materials
    if images:
        doc.update(images=images, textures=textures, samplers=[{"magFilter": 9729, "minFilter": 9987,
                                                                   "wrapS": 10497, "wrapT": 10497}])
    return doc, buf


def write_glb(path, V, F, targets: dict, name: str = "facexfer", **options):
    """Write :func:`glb_bytes` (``options`` as there) to ``path`` atomically. The binary chunk is written in
    its place as it is made, after room kept for the JSON that describes it (known only at the end, then
    padded with spaces to fill the room): a large mesh's targets are neither held in memory nor written
    twice. A JSON longer than the room moves the chunk up once, in the file."""
    from ._files import atomic_path

    room = _json_room(targets, options)
    with atomic_path(path) as tmp, open(tmp, "w+b") as f:
        start = _HEAD + room
        f.seek(start)
        doc, _ = _glb_document(V, F, targets, name, sink=f, **options)
        length = f.tell() - start
        js = _json_chunk(doc)
        if len(js) > room:
            _move_up(f, start, length, len(js) - room)
        f.seek(0)
        f.write(_container_head(js.ljust(room, b" "), length))  # the room's spaces after the JSON
    return path


#: Bytes of a glb before its JSON (the header and the JSON chunk's own) and after it (the BIN chunk's).
_HEAD = 12 + 8 + 8


def _json_room(targets, options) -> int:
    """Bytes that :func:`write_glb` keeps for the JSON: its accessors and views (a dense target's about 300
    bytes, a sparse one's 500), each primitive's list of targets and their names (a primitive per material),
    the extras, with a third more and 4 KB for the rest."""
    names = sum(len(json.dumps(str(k))) for k in targets)
    extras = len(json.dumps(options.get("extras") or {}, default=str))
    appearance = options.get("appearance")
    primitives = 1 + len(getattr(appearance, "materials", None) or ())
    per_target = 500 if options.get("sparse") is not None else 300
    need = len(targets) * per_target + primitives * (40 * len(targets) + names) + names + extras
    room = 4096 + need * 4 // 3
    return room + -room % 4  # a JSON chunk's length is a multiple of 4


def _move_up(f, start: int, length: int, by: int, block: int = 1 << 24) -> None:
    """The ``length`` bytes at ``start`` of ``f`` moved ``by`` bytes on, a ``block`` at a time, the last first
    (so that none is overwritten before it moved)."""
    end = start + length
    while end > start:
        n = min(block, end - start)
        end -= n
        f.seek(end)
        data = f.read(n)
        f.seek(end + by)
        f.write(data)


def read_glb(path) -> dict:
    """Read a .glb written by facexfer (or any glTF binary whose first mesh has float positions).

    Returns
    -------
    dict
        ``positions`` (k, 3) float32 (the first primitive's, in its node's frame), ``translation`` (3,) float64
        (that node's: facexfer's for a head far from the origin, see :data:`FAR_FROM_ORIGIN`), ``indices`` (m, 3)
        (every primitive's, in order), ``targets`` {name: (k, 3) float32 displacement}, ``target_normals`` {name: (k, 3)} (where
        the file has them), ``normals`` and ``texcoords`` (or None), ``images`` (list of bytes), ``json``.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise MeshFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        return _parse_glb(data, path)
    except MeshFileError:
        raise
    except (struct.error, ValueError, KeyError, IndexError, TypeError) as exc:  # truncated or not what it says
        raise MeshFileError(f"{path}: not a readable glTF binary with one mesh and its morph targets "
                            f"({type(exc).__name__}: {exc})") from None


def _check_glb(data: bytes, path) -> None:
    """A glTF 2.0 binary's header, or a MeshFileError naming the file."""
    if len(data) < 20:  # not even a header and a chunk's: struct's own error said nothing of the file
        raise MeshFileError(f"{path}: not a glTF 2.0 binary ({len(data)} bytes; a .glb's header and first chunk "
                            f"take 20)")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or length != len(data):
        raise MeshFileError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version}, length {length})")


def glb_document(data: bytes, path) -> dict:
    """The JSON document of a glTF 2.0 binary, or a MeshFileError naming the file."""
    _check_glb(data, path)
    try:
        return _unpack_glb(data)[0]
    except (struct.error, ValueError) as exc:
        raise MeshFileError(f"{path}: a glTF binary whose JSON chunk cannot be read ({exc})") from None


def _parse_glb(data: bytes, path) -> dict:
    _check_glb(data, path)
    doc, binary, jtype = _unpack_glb(data)
    if jtype != 0x4E4F534A or binary is None:
        raise MeshFileError(f"{path}: chunks are not JSON then BIN")

    def view_bytes(i):
        view = doc["bufferViews"][i]
        return binary[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]

    def accessor(i):
        acc = doc["accessors"][i]
        dtype, width = _DTYPE[acc["componentType"]], _WIDTH[acc["type"]]
        if "bufferView" in acc:
            arr = np.frombuffer(view_bytes(acc["bufferView"]), dtype=dtype, count=acc["count"] * width,
                                offset=acc.get("byteOffset", 0)).copy()
        else:
            arr = np.zeros(acc["count"] * width, dtype=dtype)
        arr = arr.reshape(acc["count"], width) if width > 1 else arr
        sp = acc.get("sparse")
        if sp:
            rows = np.frombuffer(view_bytes(sp["indices"]["bufferView"]), dtype=_DTYPE[sp["indices"]["componentType"]],
                                 count=sp["count"], offset=sp["indices"].get("byteOffset", 0))
            vals = np.frombuffer(view_bytes(sp["values"]["bufferView"]), dtype=dtype, count=sp["count"] * width,
                                 offset=sp["values"].get("byteOffset", 0))
            arr[rows] = vals.reshape(sp["count"], width) if width > 1 else vals
        return arr

    mesh = doc["meshes"][0]
    prims = mesh["primitives"]
    attrs = prims[0]["attributes"]
    names = mesh.get("extras", {}).get("targetNames", [])
    targets = prims[0].get("targets", [])
    node = next((nd for nd in doc.get("nodes", []) if nd.get("mesh") == 0), {})
    return {"positions": accessor(attrs["POSITION"]), "translation": np.array(node.get("translation", [0.0] * 3)),
            "indices": np.concatenate([accessor(p["indices"]).reshape(-1, 3) for p in prims]),
            "targets": {n: accessor(t["POSITION"]) for n, t in zip(names, targets)},
            "target_normals": {n: accessor(t["NORMAL"]) for n, t in zip(names, targets) if "NORMAL" in t},
            "normals": accessor(attrs["NORMAL"]) if "NORMAL" in attrs else None,
            "texcoords": accessor(attrs["TEXCOORD_0"]) if "TEXCOORD_0" in attrs else None,
            "images": [view_bytes(im["bufferView"]) for im in doc.get("images", []) if "bufferView" in im],
            "json": doc}


#: The largest value of each integer component type (byte, unsigned byte, short, unsigned short): a
#: ``normalized`` accessor's integers are that fraction of 1 (KHR_mesh_quantization stores positions so).
_INT_MAX = {5120: 127, 5121: 255, 5122: 32767, 5123: 65535}
#: Compressions of a glTF's meshes that its reader must decode (trimesh decodes Draco with DracoPy installed).
_COMPRESSIONS = {"KHR_draco_mesh_compression": "Draco", "EXT_meshopt_compression": "meshopt"}


def _names(listed) -> set:
    """The extension names a document lists (strings only: anything else in the list is no extension)."""
    return {x for x in listed if isinstance(x, str)} if isinstance(listed, list) else set()


def _compression_problem(doc: dict) -> str | None:
    """Why the glTF's compressed meshes cannot be read here (None if they can): meshopt, which trimesh does
    not decode, or Draco without DracoPy. A file that only uses an extension carries uncompressed data beside
    it (each spec requires that fallback), which trimesh reads: refused only where the extension is required,
    or a Draco primitive has no positions of its own."""
    required = _names(doc.get("extensionsRequired"))
    how = ("decompress it first, e.g. with glTF Transform (npx @gltf-transform/cli copy IN.glb OUT.glb), or "
           "export it again without compression")
    if "EXT_meshopt_compression" in required:
        return f"its buffers are meshopt-compressed (EXT_meshopt_compression), which facexfer's reader does not decode: {how}"
    accessors = doc.get("accessors") if isinstance(doc.get("accessors"), list) else []

    def no_fallback(p):
        try:
            return "bufferView" not in accessors[p["attributes"]["POSITION"]]
        except (KeyError, IndexError, TypeError):
            return True
    draco = "KHR_draco_mesh_compression" in required or any(
        isinstance(p, dict) and "KHR_draco_mesh_compression" in (p.get("extensions") or {}) and no_fallback(p)
        for m in doc.get("meshes") or [] if isinstance(m, dict) for p in m.get("primitives") or [])
    if draco:
        try:
            import DracoPy  # noqa: F401  (trimesh decodes Draco with it)
        except ImportError:
            return (f"its meshes are Draco-compressed (KHR_draco_mesh_compression), decoded with DracoPy, which is "
                    f"not installed: pip install DracoPy, or {how}")
    return None


def _node_matrix(node: dict) -> np.ndarray:
    """A node's local transform (4x4): its ``matrix`` (column-major), or translation, rotation, scale."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    M = np.eye(4)
    M[:3, :3] = R * np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)
    M[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return M


def _world_matrices(doc: dict) -> dict:
    """Each node's transform to the scene (4x4), through its parents (walked from the roots down, so a deep
    hierarchy needs no recursion; a node in a cycle keeps its own transform)."""
    nodes = doc.get("nodes", [])
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", []) if isinstance(c, int)}
    local = [_node_matrix(n) for n in nodes]
    worlds = {i: local[i] for i in range(len(nodes)) if i not in parent}
    todo = list(worlds)
    while todo:
        i = todo.pop()
        for c in nodes[i].get("children", []):
            if isinstance(c, int) and 0 <= c < len(nodes) and c not in worlds:
                worlds[c] = worlds[i] @ local[c]
                todo.append(c)
    for i in range(len(nodes)):
        worlds.setdefault(i, local[i])
    return worlds


def _scene_nodes(doc: dict) -> set:
    """The nodes the default scene draws (its roots and their descendants); every node where it names none."""
    nodes = doc.get("nodes", [])
    scenes = doc.get("scenes")
    try:
        roots = list(scenes[doc.get("scene", 0)]["nodes"])
    except (TypeError, KeyError, IndexError):
        return set(range(len(nodes)))
    seen, todo = set(), [r for r in roots if isinstance(r, int) and 0 <= r < len(nodes)]
    while todo:
        i = todo.pop()
        if i not in seen:
            seen.add(i)
            todo += [c for c in nodes[i].get("children", []) if isinstance(c, int) and 0 <= c < len(nodes)]
    return seen


def _buffers(doc: dict, binary: bytes | None, path: Path) -> list:
    """The bytes of each of the document's buffers (a .glb's own, a data URI, a file beside a .gltf), None where
    one cannot be had."""
    import base64

    out = []
    for b in doc.get("buffers", []):
        uri = b.get("uri") if isinstance(b, dict) else None
        try:
            if uri is None:
                out.append(binary)
            elif uri.startswith("data:"):
                out.append(base64.b64decode(uri.split(",", 1)[1]))
            else:
                out.append((path.parent / unquote(uri)).read_bytes())
        except (OSError, ValueError, IndexError, AttributeError):
            out.append(None)
    return out


#: Accessor component types as numpy reads them (little-endian, as glTF stores them).
_COMPONENTS = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}


def _accessor_values(doc: dict, buffers: list, i: int) -> np.ndarray | None:
    """An accessor's values ((count, width) float64, its bufferView's stride honoured, a ``normalized`` integer
    one divided by its type's largest); None where its bytes are not at hand (sparse, no bufferView)."""
    try:
        acc = doc["accessors"][i]
        if "bufferView" not in acc or acc.get("sparse"):
            return None
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
        dtype = np.dtype(_COMPONENTS[acc["componentType"]])
        view = doc["bufferViews"][acc["bufferView"]]
        data = buffers[view.get("buffer", 0)]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        row = dtype.itemsize * width
        stride = view.get("byteStride") or row
        count = acc["count"]
        rows = np.lib.stride_tricks.as_strided(
            np.frombuffer(data, dtype=np.uint8, count=stride * (count - 1) + row, offset=start),
            shape=(count, row), strides=(stride, 1))
        values = np.ascontiguousarray(rows).view(dtype).reshape(count, width).astype(np.float64)
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return _normalised(acc, values)


def _normalised(acc: dict, values: np.ndarray) -> np.ndarray:
    """An accessor's values as glTF means them: a ``normalized`` integer one's divided by its type's largest
    (signed ones at least -1); others unchanged."""
    top = _INT_MAX.get(acc.get("componentType"))
    return np.maximum(values / top, -1.0) if acc.get("normalized") and top else values


def _skin_matrix(doc: dict, buffers: list, skin, worlds: dict) -> np.ndarray | None:
    """Where a skin draws its mesh in the file's default pose: each joint's world transform times its inverse
    bind matrix, the one matrix they all give (4x4); None where they differ (the rig is posed) or cannot be
    read. Usually the identity; a rig quantised by KHR_mesh_quantization has its scale there."""
    try:
        s = doc["skins"][skin]
        joints = [int(j) for j in s["joints"]]
        ibm = (_accessor_values(doc, buffers, s["inverseBindMatrices"]) if "inverseBindMatrices" in s
               else np.tile(np.eye(4).ravel(), (len(joints), 1)))
        if ibm is None or ibm.shape[1] != 16 or len(ibm) < len(joints) or not joints:
            return None
        ibm = ibm[:len(joints)].reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
        G = np.array([worlds[j] for j in joints])
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    Ms = G @ ibm
    # float32 products: the tolerance relative to the size of what is multiplied
    scale = max(np.abs(G).max(), 1e-12) * max(np.abs(ibm).max(), 1e-12)
    return Ms[0] if np.abs(Ms - Ms[0]).max() <= 1e-5 * scale else None


def _geometry_primitives(doc: dict, scene) -> dict:
    """trimesh's geometry name -> (mesh, primitive) of the document. trimesh keeps the document's order of
    meshes and their primitives; the pairing is kept only where every geometry's vertex count is its
    primitive's POSITION count (else {}: the callers then match by vertex count and bounds)."""
    prims = [(mi, pi, p) for mi, m in enumerate(doc.get("meshes", []) or [])
             for pi, p in enumerate(m.get("primitives", []) or []) if isinstance(p, dict)]
    geoms = list(scene.geometry.items())
    if len(prims) != len(geoms):
        return {}
    out = {}
    for (name, g), (mi, pi, p) in zip(geoms, prims):
        try:
            count = doc["accessors"][p["attributes"]["POSITION"]]["count"]
        except (KeyError, IndexError, TypeError):
            return {}
        if len(getattr(g, "vertices", ())) != count:
            return {}
        out[name] = (mi, pi)
    return out


def _bounds_match(doc: dict, local: np.ndarray, exclude=()) -> tuple | None:
    """The first triangle primitive (mesh, primitive) not in ``exclude`` whose POSITION accessor has the
    vertex count and bounds of ``local`` (the positions as trimesh read them), or None."""
    for mi, m in enumerate(doc.get("meshes", [])):
        for pi, p in enumerate(m.get("primitives", [])):
            try:
                acc = doc["accessors"][p["attributes"]["POSITION"]]
            except (KeyError, IndexError, TypeError):
                continue
            if (p.get("mode", 4) == 4 and (mi, pi) not in exclude and acc["count"] == len(local) and "min" in acc
                    and "max" in acc and np.allclose(local.min(axis=0), acc["min"], rtol=1e-6, atol=1e-7)
                    and np.allclose(local.max(axis=0), acc["max"], rtol=1e-6, atol=1e-7)):
                return mi, pi
    return None


def _dequantised(doc: dict, prim: dict, key: str, values: np.ndarray) -> np.ndarray:
    """An attribute as trimesh read it (the file's integers, as floats) as glTF means it: a ``normalized``
    integer accessor's values divided by its type's largest (:func:`_normalised`)."""
    try:
        acc = doc["accessors"][prim["attributes"][key]]
    except (KeyError, IndexError, TypeError):
        return values
    return _normalised(acc, values)


def _texcoords(doc: dict, buffers, prim: dict, uv: np.ndarray) -> np.ndarray:
    """Texture coordinates as trimesh read them (v turned, 1 - v) as glTF means them: a ``normalized`` integer
    accessor is read again from the file (trimesh turned its integers in their own type) and divided by its
    type's largest. ``buffers``: a function giving the document's buffers (:func:`_buffers`)."""
    try:
        acc = doc["accessors"][prim["attributes"]["TEXCOORD_0"]]
    except (KeyError, IndexError, TypeError):
        return uv
    if not acc.get("normalized") or acc.get("componentType") not in _INT_MAX:
        return uv
    values = _accessor_values(doc, buffers(), prim["attributes"]["TEXCOORD_0"])
    if values is None or values.shape != uv.shape:
        return uv
    return np.column_stack([values[:, 0], 1.0 - values[:, 1]])


def read_gltf_mesh(path):
    """A glTF (``.glb``, or ``.gltf`` with its buffers) as a :class:`~facexfer.Mesh` with its appearance.

    Read by trimesh (the ``gltf`` extra), a maintained reader: every triangle primitive of every mesh node
    of the default scene, placed by its node's transform (a skinned mesh where its skin draws it in the file's
    default pose, every primitive of it alike), in the file's order, its vertices in the file's order (a glTF
    vertex split at a UV seam stays two vertices; the pipeline welds them for the fit). Quantised positions
    and texture coordinates (``KHR_mesh_quantization``'s normalised integers, which trimesh gives as they are)
    are read as glTF means them. A ``.vrm`` is the ``.glb`` it is.
    Texture coordinates, the file's normals, vertex colours and each primitive's material (base colour and
    its texture image, embedded) are kept. A ``.glb`` with one binary buffer is kept whole as the mesh's
    ``template`` (:class:`GltfTemplate`), so its outputs are that file with the expressions added; for
    another (a ``.gltf``), ``notes`` of the appearance says that its skins and own morph targets are lost.

    Raises
    ------
    MeshFileError
        trimesh is missing, or the file is not a glTF it can read, or holds no triangles, or its meshes are
        compressed in a way it cannot decode (meshopt; Draco without DracoPy): the message says how to
        decompress them.
    """
    from .appearance import Appearance, Material
    from .mesh import Mesh, validate_mesh

    path = Path(path)
    try:
        import trimesh
    except ImportError:
        raise MeshFileError(f"{path}: glTF input is read with trimesh, which is not installed: "
                            f"pip install 'facexfer[gltf]'") from None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    problem = _container_problem(data)
    if problem:  # said in glTF's terms, before trimesh says it in its own (an IndexError, a missing model.gltf)
        raise MeshFileError(f"{path}: could not be read as glTF: {problem}")
    try:
        doc, binary = _gltf_json(data)
    except (struct.error, ValueError) as exc:
        raise MeshFileError(f"{path}: could not be read as glTF ({type(exc).__name__}: {exc})") from None
    problem = _compression_problem(doc)
    if problem:  # else trimesh fails inside (meshopt) or reads placeholder zeros (Draco without its decoder)
        raise MeshFileError(f"{path}: {problem}")
    try:
        import io

        # a .glb from the bytes read once (also kept to write it again); a .gltf by path, for its buffer files
        source = (io.BytesIO(data), "glb") if data[:4] == b"glTF" else (path, None)
        scene = trimesh.load(source[0], file_type=source[1], force="scene", process=False, maintain_order=True)
        worlds = _world_matrices(doc)
    except Exception as exc:  # trimesh's loaders raise many types; all mean "not a glTF it can read"
        raise MeshFileError(f"{path}: could not be read as glTF ({type(exc).__name__}: {exc})") from None
    Vs, Fs, uvs, normals, colours, materials, face_mat = [], [], [], [], [], [], []
    originals = _original_images(doc, binary, path)
    offset = 0
    # the file's own normals, where every primitive has them (trimesh computes them where it has none)
    has_normals = all("NORMAL" in p.get("attributes", {}) for m in doc.get("meshes", []) for p in m.get("primitives", []))
    pieces = []  # (vertex offset, count, the transform that placed it, its local vertices, (mesh, primitive))
    nodes, meshes = doc.get("nodes", []), doc.get("meshes", [])
    drawers = {}  # mesh index -> the nodes of the default scene that draw it
    in_scene = _scene_nodes(doc)
    for i, nd in enumerate(nodes):
        if i in in_scene and isinstance(nd, dict) and isinstance(nd.get("mesh"), int) and 0 <= nd["mesh"] < len(meshes):
            drawers.setdefault(nd["mesh"], []).append(nd)
    # a skinned mesh is drawn where its joints put it, and glTF ignores its node's transform (and its parents'):
    # in the file's default pose, by the joints' transforms and inverse bind matrices (where they agree; at rest
    # where its vertices are, unless quantised), else where its vertices are
    read = []

    def buffers():  # read once, where a skin or quantised texture coordinates need them
        if not read:
            read.append(_buffers(doc, binary, path))
        return read[0]
    skinned = {}
    for mi, nds in drawers.items():
        if all("skin" in nd for nd in nds):
            skins = {nd["skin"] for nd in nds if isinstance(nd["skin"], int)}
            M = _skin_matrix(doc, buffers(), next(iter(skins)), worlds) if len(skins) == 1 else None
            skinned[mi] = np.eye(4) if M is None else M
    by_name = _geometry_primitives(doc, scene)
    taken = {}  # (mesh, primitive) -> times matched by bounds (at most as often as nodes draw the mesh)
    for node in scene.graph.nodes_geometry:
        T, name = scene.graph[node]
        g = scene.geometry[name]
        if not hasattr(g, "faces") or len(g.faces) == 0:
            continue
        raw = np.asarray(g.vertices, dtype=np.float64)
        src = by_name.get(name)
        if src is None:
            full = {k for k, c in taken.items() if c >= len(drawers.get(k[0], ()))}
            src = _bounds_match(doc, raw, full)
            if src is not None:
                taken[src] = taken.get(src, 0) + 1
        prim = meshes[src[0]]["primitives"][src[1]] if src is not None else {}
        local = _dequantised(doc, prim, "POSITION", raw)  # trimesh reads a quantised file's integers as they are
        if src is not None and src[0] in skinned:
            T = skinned[src[0]]
        V = trimesh.transform_points(local, T)
        n = len(V)
        pieces.append((offset, n, np.asarray(T, dtype=np.float64), raw, src))
        Vs.append(V)
        Fs.append(np.asarray(g.faces, dtype=np.int64) + offset)
        visual = g.visual
        uv = getattr(visual, "uv", None)
        if uv is not None and len(uv) == n:
            uv = np.asarray(uv, dtype=np.float64)
            uv = _texcoords(doc, buffers, prim, uv)
        uvs.append(uv if uv is not None and len(uv) == n else np.full((n, 2), np.nan))
        R = np.asarray(T)[:3, :3]  # normals go by the inverse transpose: as rows, times the inverse
        if has_normals:  # unit again: a node's scale (a centimetre rig's, a quantised file's) scales them
            N = np.asarray(g.vertex_normals, dtype=np.float64) @ np.linalg.inv(R)
            normals.append(N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300))
        else:
            normals.append(np.full((n, 3), np.nan))
        colours.append(np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
                       if getattr(visual, "kind", None) == "vertex" else np.full((n, 3), np.nan))
        face_mat.append(np.full(len(g.faces), len(materials)))
        materials.append(_material(getattr(visual, "material", None), name, Material, originals))
        offset += n
    if not Vs:
        raise MeshFileError(f"{path}: holds no triangle meshes")
    V, F = validate_mesh(np.vstack(Vs), np.vstack(Fs), source=str(path), defects="allow")
    uv, nor, col = np.vstack(uvs), np.vstack(normals), np.vstack(colours)
    known_uv, known_n = ~np.isnan(uv).any(axis=1), ~np.isnan(nor).any(axis=1)
    appearance = Appearance(
        uv=np.nan_to_num(uv) if known_uv.any() else None,
        corner_uv=np.where(known_uv[F], F, -1) if known_uv.any() else None,
        normals=np.where(known_n[:, None], nor, (0.0, 0.0, 1.0)) if known_n.any() else None,
        corner_normal=np.where(known_n[F], F, -1) if known_n.any() else None,
        colors=col if not np.isnan(col).any() else None,
        materials=tuple(materials), face_material=np.concatenate(face_mat),
        notes=())
    template = GltfTemplate.of(doc, binary, pieces, len(V), name=path.name)
    notes = []
    if template is None:
        if binary is not None:  # a .glb rebuilt: said why, then what it loses
            notes.append(f"{path.name}: expressions.glb is facexfer's own glTF of the mesh, not this file with the "
                         f"expressions added: {GltfTemplate.problem(doc, binary, pieces, len(V))}")
        notes += _not_carried(doc, path)
    if _texture_transforms(doc):
        notes.append(f"{path.name}: its textures are placed by a texture transform (KHR_texture_transform), which "
                     + ("facexfer's glTF does not carry either" if template is None else "the file written back keeps")
                     + ": the OBJ and PLY outputs and a baked texture place them by the raw texture coordinates")
    if notes:
        appearance = replace(appearance, notes=tuple(notes))
    return Mesh(V, F, appearance=appearance, template=template, tolerant=True)


def _base_color_image(doc: dict, material) -> dict | None:
    """The image entry (``images[i]``) a material's base-colour texture shows; None where it has none."""
    try:
        image = doc["images"][doc["textures"][material["pbrMetallicRoughness"]["baseColorTexture"]["index"]]["source"]]
    except (KeyError, IndexError, TypeError):
        return None
    return image if isinstance(image, dict) else None


def _original_images(doc: dict, binary: bytes | None, path: Path) -> dict:
    """The base-colour image of each material the document names, as the file holds it (a JPEG stays a
    JPEG: trimesh gives it decoded), by material name: from the .glb's binary chunk or a file beside a
    .gltf; a material whose image is elsewhere is left out."""
    out = {}
    views = doc.get("bufferViews", [])
    for m in doc.get("materials", []):
        image = _base_color_image(doc, m)
        if image is None:
            continue
        try:
            if "bufferView" in image and binary is not None and views[image["bufferView"]].get("buffer", 0) == 0:
                view = views[image["bufferView"]]
                data = binary[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]
            elif isinstance(image.get("uri"), str) and not image["uri"].startswith("data:"):
                data = (path.parent / unquote(image["uri"])).read_bytes()
            else:
                continue
        except (KeyError, IndexError, TypeError, OSError):
            continue
        if isinstance(m.get("name"), str) and data.startswith((b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")):
            out.setdefault(m["name"], data)
    return out


def _material(material, name, Material, originals=None):
    """A facexfer Material of a trimesh material (PBR or simple): its base colour and texture image bytes
    (``originals``: by material name, the file's own, kept rather than trimesh's decoded image re-encoded)."""
    import io

    if material is None:
        return Material(name)
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        factor = getattr(material, "diffuse", None)
    color = tuple(float(c) / 255.0 for c in np.asarray(factor).ravel()[:3]) if factor is not None else (1.0, 1.0, 1.0)
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    data = None
    own = (originals or {}).get(getattr(material, "name", None))
    if image is not None and own is not None:
        data = own
    elif image is not None:
        buf = io.BytesIO()
        image.save(buf, format="PNG")
        data = buf.getvalue()
    return Material(getattr(material, "name", None) or name, color, None, data,
                    double_sided=bool(getattr(material, "doubleSided", False)))


def _container_problem(data: bytes) -> str | None:
    """What is wrong with a .glb's container or a .gltf's JSON, in the format's terms; None if nothing is."""
    if not data:
        return "the file is empty"
    if data[:4] == b"glTF":
        if len(data) < 20:
            return f"a .glb header is 12 bytes and its JSON chunk's 8 more; the file has {len(data)} bytes"
        version, length, jlen, jtype = struct.unpack_from("<IIII", data, 4)
        if version != 2:
            return f"a glTF {version} binary; facexfer reads glTF 2.0"
        if length > len(data):
            return f"truncated: its header says {length} bytes, the file has {len(data)}"
        if jtype != 0x4E4F534A or 20 + jlen > len(data):
            return "its first chunk is not a JSON chunk within the file"
        text = data[20:20 + jlen]
    else:
        text = data
    try:
        doc = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"{'its JSON chunk' if data[:4] == b'glTF' else 'a .gltf is JSON, and this'} is not valid JSON ({exc})"
    if not isinstance(doc, dict) or "asset" not in doc:
        return "its JSON has no 'asset' (every glTF says its version there): not a glTF document"
    return None


def _gltf_json(data: bytes) -> tuple[dict, bytes | None]:
    """The glTF document of a .glb or .gltf's bytes (for what trimesh does not say: skins, morph targets,
    normals, and to write a .glb again), and a .glb's BIN chunk (None for a .gltf)."""
    if data[:4] == b"glTF":
        doc, binary, _ = _unpack_glb(data)
        return doc, binary
    return json.loads(data), None


def _not_carried(doc: dict, path: Path) -> list:
    """What of a .gltf (written anew, not kept whole) facexfer's glTF leaves out, one sentence each."""
    skins = len(doc.get("skins", []))
    # a mesh's morph targets are its primitives' (each primitive has them all)
    targets = sum(max((len(p.get("targets", [])) for p in m.get("primitives", [])), default=0)
                  for m in doc.get("meshes", []))
    notes = []
    if skins:
        notes.append(f"{path.name}: its {skins} skin(s) (the rig) are not carried into facexfer's glTF")
    if targets:
        notes.append(f"{path.name}: its own {targets} morph target(s) are not carried into facexfer's glTF")
    materials = [m for m in doc.get("materials", []) if isinstance(m, dict)]
    maps = sorted({key[:-len("Texture")] for m in materials for key in m
                   if key in ("normalTexture", "occlusionTexture", "emissiveTexture")} |
                  {"metallic-roughness" for m in materials if "metallicRoughnessTexture" in m.get("pbrMetallicRoughness", {})})
    if maps:
        notes.append(f"{path.name}: its materials' {', '.join(maps)} maps are not carried into facexfer's glTF (each "
                     f"material's base colour and its texture are)")
    for m in materials:
        uri = (_base_color_image(doc, m) or {}).get("uri")
        if isinstance(uri, str) and not uri.startswith("data:") and not (path.parent / unquote(uri)).is_file():
            notes.append(f"{path.name}: the image {uri} of its material {m.get('name', '')!r} is not in "
                         f"{path.parent}: that material has no texture in the outputs")
    return notes


def _texture_transforms(doc: dict) -> bool:
    """Whether any texture of the document is placed by KHR_texture_transform."""
    def has(x):
        if isinstance(x, dict):
            return "KHR_texture_transform" in x.get("extensions", {}) or any(has(v) for v in x.values())
        return isinstance(x, list) and any(has(v) for v in x)
    return has(doc.get("materials", []))


@dataclass(frozen=True, eq=False)
class GltfTemplate:
    """A .glb as it was read, to write the expressions into as morph targets of its own meshes: its skin,
    its own morph targets, nodes, materials and extensions (a VRM avatar's) stay as they are.

    ``parts``: for each primitive the mesh's vertices came from, (vertex offset, count, mesh index,
    primitive index, the 3x3 linear part of the transform that placed it). A primitive is known by trimesh's
    order of the file's meshes and primitives, else by its vertex count and the bounds of its positions (glTF
    requires them). A mesh that several nodes draw (an instanced eyeball) is a part per node: one set of morph
    targets serves them all where they move alike (:class:`SharedMeshMoves` where not).
    """

    doc: dict = field(repr=False)
    binary: bytes = field(repr=False)
    parts: tuple
    n_vertices: int
    name: str = ""  # the file's name, for what is said of it

    @property
    def is_vrm(self) -> bool:
        """Whether the file is a VRM avatar (0.x or 1.0)."""
        return bool({"VRM", "VRMC_vrm"} & set(self.doc.get("extensions", {})))

    @classmethod
    def of(cls, doc: dict, binary: bytes | None, pieces: list, n_vertices: int, name: str = "") -> "GltfTemplate | None":
        """The template of a .glb (``binary``: its BIN chunk) whose vertices trimesh read as ``pieces`` (offset,
        count, transform, local vertices, (mesh, primitive) or None); None for a .gltf (no ``binary``), a glb with
        more than its one binary buffer, or a piece whose primitive is not known (:meth:`problem`)."""
        if cls.problem(doc, binary, pieces, n_vertices):
            return None
        parts = tuple((offset, count, *src, T[:3, :3]) for offset, count, T, _, src in pieces)
        return cls(doc=doc, binary=binary, parts=parts, n_vertices=n_vertices, name=name)

    @staticmethod
    def problem(doc: dict, binary: bytes | None, pieces: list, n_vertices: int) -> str | None:
        """Why a glTF read as ``pieces`` cannot be written again with the expressions added (None if it can)."""
        if binary is None:
            return "a .gltf is written anew as a .glb"
        if len(doc.get("buffers", [])) != 1 or "uri" in doc["buffers"][0]:
            return "its data is in more than its one binary buffer"
        if any(src is None for *_, src in pieces) or sum(p[1] for p in pieces) != n_vertices:
            return "not every mesh the reader decoded could be found among its own primitives (a compressed file?)"
        return None

    def glb(self, V, F, targets: dict, sparse: float | None = None) -> bytes:
        """The file with ``targets`` ({name: (n, 3) displacement of the mesh's vertices ``V``, triangles
        ``F``}) appended as morph targets of the primitives the vertices came from (positions, normals and tangents
        where the primitive has them, in each primitive's own frame), named in each mesh's and primitive's
        extras, weights 0; a VRM's expressions (0.x blend shape groups, 1.0 custom expressions) gain one
        per target. ``sparse``: as :func:`glb_bytes`."""
        doc = copy.deepcopy(self.doc)
        buf = _Buffer(doc.setdefault("bufferViews", []), doc.setdefault("accessors", []), len(_pad(self.binary)))
        names = list(targets)
        normals_of = _normals_of(np.asarray(F), len(V))
        base = normals_of(np.asarray(V, dtype=np.float64))
        deltas = {k: (np.asarray(D, dtype=np.float64), normals_of(V + np.asarray(D)) - base) for k, D in targets.items()}
        local = self._local_deltas(deltas, base)  # (mesh, primitive) -> {name: (D, N, moved, rest)}, own frame
        # a mesh none of whose vertices moves in any expression (an eyeball kept in place, a body) gains nothing
        moving = {mi for (mi, _), by in local.items() if any(np.any(D) or np.any(N) for D, N, _, _ in by.values())}
        index = {}  # mesh index -> {name: its target's index}: a name the mesh has already is replaced, in place
        counts = {}  # mesh index -> (targets it had, targets it has): its weights are widened to match
        for mi in dict.fromkeys(p[2] for p in self.parts if p[2] in moving):
            mesh = doc["meshes"][mi]
            had = len(mesh["primitives"][0].get("targets", []))
            old = list((mesh.get("extras") or {}).get("targetNames") or [])[:had]
            old += [f"target{i}" for i in range(len(old), had)]
            final = old + [n for n in names if n not in old]
            index[mi] = {n: final.index(n) for n in names}
            counts[mi] = (had, len(final))
            mesh.setdefault("extras", {})["targetNames"] = final
            mesh["weights"] = (list(mesh.get("weights") or []) + [0.0] * had)[:had] + [0.0] * (len(final) - had)
        for (mi, pi), by in local.items():
            if mi not in index:
                continue
            prim = doc["meshes"][mi]["primitives"][pi]
            own = prim.setdefault("targets", [])
            count = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
            with_normals = "NORMAL" in prim["attributes"]
            # a normal-mapped primitive's tangents turn with its normals (else shading breaks where the face moves)
            tangents = (_accessor_values(self.doc, [self.binary], prim["attributes"]["TANGENT"])
                        if "TANGENT" in prim["attributes"] else None)
            if tangents is not None and tangents.shape != (count, 4):
                tangents = None
            # normals that face against the triangles' winding (a mirroring node reverses it, some exporters
            # write them so): the changes are taken for the file's own normals (the rest normals are every
            # expression's: decided once)
            own_normals = (_accessor_values(self.doc, [self.binary], prim["attributes"]["NORMAL"])
                           if with_normals else None)
            rest = by[names[0]][3]
            sign = -1.0 if (own_normals is not None and own_normals.shape == rest.shape
                            and np.einsum("ij,ij->", own_normals, rest) < 0) else 1.0
            rest = sign * rest
            for key in names:
                D, N, moved, _ = by[key]
                N = sign * N
                T = None if tangents is None else _turned_tangents(tangents[:, :3], rest, rest + N)
                t = _target_accessors(buf, D, N if with_normals else None, count, sparse, moved, T)
                k = index[mi][key]
                if k < len(own):
                    own[k] = t
                else:
                    own.append(t)
        for mi in index:
            mesh = doc["meshes"][mi]
            total = len(mesh["extras"]["targetNames"])
            for prim in mesh["primitives"]:  # every primitive of a mesh has as many targets: zero ones
                while len(prim.setdefault("targets", [])) < total:
                    count = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
                    doc["accessors"].append({"componentType": _FLOAT, "count": count, "type": "VEC3",
                                             "min": [0.0] * 3, "max": [0.0] * 3})
                    prim["targets"].append({"POSITION": len(doc["accessors"]) - 1})
                prim.setdefault("extras", {})["targetNames"] = list(mesh["extras"]["targetNames"])
        _vrm_expressions(doc, index, names)
        _widen_weights(doc, buf, self.binary, counts)
        binary = _pad(self.binary) + b"".join(buf.blobs)
        doc["buffers"][0]["byteLength"] = len(binary)
        return _pack_glb(doc, binary)

    def _local_deltas(self, deltas: dict, base: np.ndarray) -> dict:
        """Each primitive's motion in its own frame, {(mesh, primitive): {name: (D, N, moved, rest)}}, from ``deltas``
        ({name: (displacement, normal change)} of the mesh's vertices, ``base`` their unit normals): the normal
        change between unit normals in that frame (``rest`` the unit normals there), ``moved`` the motion's
        lengths in the mesh's (for a sparse file's threshold). A primitive drawn by several nodes must move alike under each (:class:`SharedMeshMoves`
        if not)."""
        out = {}
        for offset, count, mi, pi, M in self.parts:
            inv = np.linalg.inv(M)
            rows = slice(offset, offset + count)
            # a normal goes by the inverse transpose: as rows, times M; unit again in the primitive's frame
            nb = _unit(base[rows] @ M)
            mine = {k: (D[rows] @ inv.T, _unit((base[rows] + N[rows]) @ M) - nb, np.linalg.norm(D[rows], axis=1), nb)
                    for k, (D, N) in deltas.items()}
            if (mi, pi) not in out:
                out[(mi, pi)] = mine
                continue
            for k, (D, _, _, _) in mine.items():
                first = out[(mi, pi)][k][0]
                if np.abs(D - first).max(initial=0.0) > 1e-6 * max(np.abs(first).max(initial=0.0), np.abs(D).max(initial=0.0)) + 1e-12:
                    mesh = self.doc["meshes"][mi].get("name") or f"mesh {mi}"
                    raise SharedMeshMoves(f"its mesh {mesh!r} is drawn by several nodes, which move differently in "
                                          f"{k} (a glTF mesh has one set of morph targets for all that draw it)")
        return out


class SharedMeshMoves(MeshError):
    """The target's own glTF cannot carry the expressions: a mesh that several nodes draw would need a different
    motion under each, or an animation of a mesh's morph weights cannot be read to be widened (the pipeline writes
    its own glTF then, and says why)."""


def _widen_weights(doc: dict, buf: "_Buffer", binary: bytes, counts: dict) -> None:
    """The morph weights of the file's nodes and animations for meshes that gained targets (``counts``: mesh ->
    (targets it had, targets it has)): a node's own ``weights`` and each keyframe of an animation of them get a 0
    for every new target, so the file's own animation plays its own shapes and no other (a weights sampler's
    output holds one value per target and keyframe: left as it was, it would drive the new shapes and fail the
    validator)."""
    nodes = {i: counts[n["mesh"]] for i, n in enumerate(doc.get("nodes", [])) if n.get("mesh") in counts}
    for i, (had, total) in nodes.items():
        node = doc["nodes"][i]
        if "weights" in node:
            node["weights"] = (list(node["weights"]) + [0.0] * had)[:had] + [0.0] * (total - had)
    widened = {}  # (output accessor, had, total) -> its widened accessor: samplers may share one
    for a, animation in enumerate(doc.get("animations", [])):
        done = set()  # the samplers widened already (one may drive the weights of several nodes of the mesh)
        for channel in animation.get("channels", []):
            target = channel.get("target", {})
            if target.get("path") != "weights" or target.get("node") not in nodes or channel["sampler"] in done:
                continue
            done.add(channel["sampler"])
            had, total = nodes[target["node"]]
            sampler = animation["samplers"][channel["sampler"]]
            key = (sampler["output"], had, total)
            if key not in widened:
                values = _accessor_values(doc, [binary], sampler["output"])
                if values is None or had == 0 or values.size % had:
                    raise SharedMeshMoves(f"its animation {animation.get('name') or a!r} drives the morph weights of "
                                          f"node {doc['nodes'][target['node']].get('name') or target['node']!r} from "
                                          f"an accessor that cannot be widened for the new targets")
                rows = values.reshape(-1, had)
                out = np.zeros((len(rows), total), dtype=np.float32)
                out[:, :had] = rows
                widened[key] = buf.accessor(out.reshape(-1), "SCALAR")
            sampler["output"] = widened[key]


def _vrm_expressions(doc: dict, index: dict, names: list) -> None:
    """A VRM avatar's expressions for the new morph targets (``index``: mesh -> {name: target index}): VRM
    0.x blend shape groups (named by the shape, as "perfect sync" avatars name them), VRM 1.0 custom
    expressions; a group or expression of that name already there is left as it is."""
    ext = doc.get("extensions", {})
    if "VRM" in ext:
        groups = ext["VRM"].setdefault("blendShapeMaster", {}).setdefault("blendShapeGroups", [])
        taken = {g.get("name") for g in groups}
        for name in names:
            if name not in taken:
                groups.append({"name": name, "presetName": "unknown", "isBinary": False, "materialValues": [],
                               "binds": [{"mesh": mi, "index": at[name], "weight": 100} for mi, at in index.items()]})
    if "VRMC_vrm" in ext:
        custom = ext["VRMC_vrm"].setdefault("expressions", {}).setdefault("custom", {})
        nodes = [(i, n["mesh"]) for i, n in enumerate(doc.get("nodes", [])) if n.get("mesh") in index]
        for name in names:
            custom.setdefault(name, {"isBinary": False, "overrideBlink": "none", "overrideLookAt": "none",
                                     "overrideMouth": "none",
                                     "morphTargetBinds": [{"node": i, "index": index[mi][name], "weight": 1.0}
                                                          for i, mi in nodes]})
