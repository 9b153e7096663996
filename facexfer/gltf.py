"""A glTF 2.0 binary (.glb) with one morph target per expression, and a reader for it.

The file holds one mesh: the neutral (float32 positions, uint32 indices) and one
morph target per expression (float32 position displacements), their names in
``mesh.extras.targetNames``, which is where Blender and three.js read the
names for their shape-key sliders. No dependency beyond numpy.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from .errors import MeshError, MeshFileError

__all__ = ["write_glb", "read_glb"]

_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def _pad(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * (-len(b) % 4)


def glb_bytes(V, F, targets: dict, name: str = "facexfer") -> bytes:
    """The .glb file contents for neutral (V, F) and morph targets {name: (n, 3) displacement}."""
    from .mesh import validate_mesh

    V, F = validate_mesh(V, F, source="glTF mesh")  # uint32 would wrap a negative index into a valid-looking one
    if not isinstance(targets, dict):
        raise MeshError(f"glTF morph targets must be a dict of name -> (n, 3) displacement; got {type(targets).__name__}")
    for k, D in targets.items():
        D = np.asarray(D)
        if D.shape != V.shape or not np.isfinite(D).all():
            raise MeshError(f"glTF morph target {k!r} must be a finite displacement of shape {V.shape} like the "
                            f"mesh; got shape {D.shape}" + ("" if D.shape != V.shape else " with NaN or inf"))
    V = np.ascontiguousarray(V, dtype=np.float32)
    F = np.ascontiguousarray(F, dtype=np.uint32)
    blobs, views, accessors = [], [], []
    offset = 0

    def add(arr, target, type_, component, minmax):
        nonlocal offset
        raw = arr.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), **({"target": target} if target else {})})
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": int(arr.shape[0]), "type": type_}
        if minmax:
            acc["min"] = arr.min(axis=0).astype(float).tolist()
            acc["max"] = arr.max(axis=0).astype(float).tolist()
        accessors.append(acc)
        blobs.append(_pad(raw))
        offset += len(blobs[-1])
        return len(accessors) - 1

    pos = add(V, _ARRAY_BUFFER, "VEC3", _FLOAT, True)
    idx = add(F.reshape(-1), _ELEMENT_ARRAY_BUFFER, "SCALAR", _UINT, False)
    names = list(targets)
    morphs = [{"POSITION": add(np.ascontiguousarray(targets[k], dtype=np.float32), _ARRAY_BUFFER, "VEC3", _FLOAT, True)}
              for k in names]
    primitive = {"attributes": {"POSITION": pos}, "indices": idx, "mode": 4}
    mesh = {"name": name, "primitives": [primitive]}
    if names:
        primitive["targets"] = morphs
        mesh["weights"] = [0.0] * len(names)
        mesh["extras"] = {"targetNames": names}
    doc = {"asset": {"version": "2.0", "generator": "facexfer"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "name": name}], "meshes": [mesh], "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": offset}]}
    js = _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    binary = b"".join(blobs)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(binary), 0x004E4942) + binary)


def write_glb(path, V, F, targets: dict, name: str = "facexfer"):
    """Write :func:`glb_bytes` to ``path`` atomically."""
    from ._files import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(glb_bytes(V, F, targets, name))
    return path


def read_glb(path) -> dict:
    """Read a .glb written by facexfer (or any single-mesh glTF with float positions and morph targets).

    Returns
    -------
    dict
        ``positions`` (n, 3) float32, ``indices`` (m, 3), ``targets`` {name: (n, 3) float32},
        ``json`` (the glTF document).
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


def _parse_glb(data: bytes, path) -> dict:
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or length != len(data):
        raise MeshFileError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version}, length {length})")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    if jtype != 0x4E4F534A or btype != 0x004E4942:
        raise MeshFileError(f"{path}: chunks are not JSON then BIN")
    binary = data[28 + jlen:28 + jlen + blen]

    def accessor(i):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        dtype = {_FLOAT: np.float32, _UINT: np.uint32}[acc["componentType"]]
        width = {"SCALAR": 1, "VEC3": 3}[acc["type"]]
        arr = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width,
                            offset=view["byteOffset"] + acc.get("byteOffset", 0))
        return arr.reshape(acc["count"], width) if width > 1 else arr

    mesh = doc["meshes"][0]
    prim = mesh["primitives"][0]
    names = mesh.get("extras", {}).get("targetNames", [])
    return {"positions": accessor(prim["attributes"]["POSITION"]), "indices": accessor(prim["indices"]).reshape(-1, 3),
            "targets": {n: accessor(t["POSITION"]) for n, t in zip(names, prim.get("targets", []))}, "json": doc}
