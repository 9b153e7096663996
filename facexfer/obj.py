"""Wavefront OBJ beyond what meshio keeps: the file's own text as a template, its surface attributes, and a
fast writer.

meshio reads an OBJ's positions and faces (``facexfer.io``), but drops what a textured head carries
(texture coordinates, normals, per-corner indices, materials) and writes one line at a time in Python.
Here:

- :class:`ObjTemplate`: the file's text with its vertex lines cut out, so that an expression is the same
  file with new ``v`` lines, and new ``vn`` lines where its normals turned with the surface: every ``vt``,
  ``f v/vt/vn``, ``mtllib``, ``usemtl``, group and comment line is kept byte for byte, and so is what
  follows x y z on a vertex line (a colour).
- :func:`read_appearance`: texture coordinates, normals and each triangle corner's indices into them
  (aligned with the mesh's fan-triangulated ``F``), vertex colours, and the materials of the ``mtllib``
  files (colour and texture image), for the glTF.
- :func:`obj_bytes`: a mesh as OBJ text, formatted by numpy a column of digits at a time (about 40 times
  meshio's speed), the faces' text made once for every expression of one mesh.

Coordinates are written with :data:`SIGNIFICANT` significant digits of the largest coordinate's size
(fixed decimals), an error of at most half a unit in that digit: for a head in millimetres 5e-10 mm.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .appearance import Appearance, Material

__all__ = ["ObjTemplate", "read_appearance", "obj_bytes", "faces_text_of", "material_files", "vertex_lines",
           "face_lines", "corner_face_lines", "format_decimals", "SIGNIFICANT", "MTL_NAME"]

#: Significant digits, of the largest coordinate's magnitude, that written coordinates keep.
SIGNIFICANT = 12
#: Decimals of a unit normal's components in ``vn`` lines: a glTF's float32 holds no more.
NORMAL_DECIMALS = 7



def _slots(entries) -> np.ndarray:
    """Byte strings of at most 4 bytes as uint32 slots, padded with 0 bytes (removed when the text is joined)."""
    out = np.zeros((len(entries), 4), dtype=np.uint8)
    for i, e in enumerate(entries):
        out[i, :len(e)] = np.frombuffer(e, dtype=np.uint8)
    return out.view("<u4").ravel()


# Four digits r, at index r + 10000 * k: k = 0 all four, 1 without leading zeros ('' for 0), 2 the same but '0'.
_INT = _slots([f"{r:04d}".encode() for r in range(10000)] + [str(r).encode() if r else b"" for r in range(10000)]
              + [str(r).encode() for r in range(10000)])
# w fraction digits r, at index r + 10**w * last: trailing zeros dropped where no nonzero digit follows.
_FRAC = {w: _slots([f"{r:0{w}d}".encode() for r in range(10 ** w)]
                   + [f"{r:0{w}d}".rstrip("0").encode() for r in range(10 ** w)]) for w in (1, 2, 3, 4)}
_SIGN, _POINT = _slots([b" ", b" -"]), _slots([b"", b"."])
_V, _F, _NEWLINE, _SLASH = _slots([b"v", b"f", b"\n", b"/"])


def format_decimals(X) -> int:
    """The number of decimals that gives the values ``X`` :data:`SIGNIFICANT` significant digits of their
    largest magnitude (0 to 18)."""
    top = float(np.max(np.abs(X))) if np.size(X) else 0.0
    if top == 0.0:
        return 0
    return int(np.clip(SIGNIFICANT - 1 - np.floor(np.log10(top)), 0, 18))


def _groups(top: int) -> int:
    """How many groups of four digits the integers up to ``top`` need."""
    return max(1, -(-len(str(int(top))) // 4))


def _put_integers(Q: np.ndarray, out: np.ndarray, col: int, groups: int) -> None:
    """Non-negative integers ``Q`` (N,) as decimal text in ``out[:, col:col + groups]``, four digits a slot."""
    parts, rest = [], Q
    for _ in range(groups - 1):
        rest, r = np.divmod(rest, 10000)
        parts.append(r)
    parts.append(rest)
    parts.reverse()  # most significant first
    if groups == 1:
        out[:, col] = _INT[rest + 20000]
        return
    higher_zero = np.ones(len(Q), dtype=bool)  # no digit yet: leading zeros are dropped
    for j, r in enumerate(parts):
        out[:, col + j] = _INT[r + 10000 * np.where(higher_zero, 2 if j == groups - 1 else 1, 0)]
        higher_zero &= r == 0


def number_slots(X, decimals: int) -> np.ndarray:
    """Each value of ``X`` as `` [-]digits[.digits]`` (a space first) with at most ``decimals`` decimals,
    trailing zeros and a bare point dropped: (N, k) uint32 slots of 4 bytes, 0 bytes where shorter."""
    X = np.asarray(X, dtype=np.float64).ravel()
    q = np.rint(np.abs(X) * 10.0 ** decimals).astype(np.int64)
    whole, frac = np.divmod(q, 10 ** decimals)
    groups = _groups(whole.max()) if len(X) else 1
    widths = [4] * (decimals // 4) + ([decimals % 4] if decimals % 4 else [])
    out = np.empty((len(X), 2 + groups + len(widths)), dtype=np.uint32)
    out[:, 0] = _SIGN[((X < 0) & (q > 0)).view(np.uint8)]  # no minus on a value written as 0
    _put_integers(whole, out, 1, groups)
    out[:, 1 + groups] = _POINT[(frac > 0).view(np.uint8)]
    rest, last = frac, np.ones(len(X), dtype=bool)
    for j in range(len(widths) - 1, -1, -1):  # least significant first, to know which zeros trail
        w = widths[j]
        rest, r = np.divmod(rest, 10 ** w)
        out[:, 2 + groups + j] = _FRAC[w][r + 10 ** w * last]
        last &= r == 0
    return out


def _join(table: np.ndarray) -> bytes:
    """The text of a table of slots, row by row, without its 0 bytes."""
    return table.tobytes().translate(None, b"\0")


def vertex_lines(V, decimals: int | None = None, newline: bytes = b"\n") -> bytes:
    """``v x y z`` lines of (n, 3) ``V`` (``decimals``: default :func:`format_decimals` of ``V``)."""
    V = np.asarray(V, dtype=np.float64)
    if len(V) == 0:
        return b""
    d = format_decimals(V) if decimals is None else decimals
    if float(np.max(np.abs(V))) * 10.0 ** d >= 2.0 ** 52:  # beyond exact integers: Python's own formatting
        return b"".join(b"v %r %r %r" % tuple(p) + newline for p in V.tolist())
    cols = number_slots(V, d).reshape(len(V), -1)
    table = np.empty((len(V), cols.shape[1] + 2), dtype=np.uint32)
    table[:, 0] = _V
    table[:, 1:-1] = cols
    table[:, -1] = _slots([newline])[0]
    return _join(table)


def face_lines(blocks) -> bytes:
    """``f a b c ...`` lines (1-based indices) of face blocks, each (k, c) vertex indices, in order."""
    out = []
    for P in blocks:
        P = np.asarray(P, dtype=np.int64)
        if len(P) == 0:
            continue
        groups = _groups(P.max() + 1)
        table = np.empty((len(P), P.shape[1], groups + 1), dtype=np.uint32)
        table[:, :, 0] = _SIGN[0]
        flat = table.reshape(-1, groups + 1)
        _put_integers(P.ravel() + 1, flat, 1, groups)
        rows = np.empty((len(P), P.shape[1] * (groups + 1) + 2), dtype=np.uint32)
        rows[:, 0] = _F
        rows[:, 1:-1] = table.reshape(len(P), -1)
        rows[:, -1] = _NEWLINE
        out.append(_join(rows))
    return b"".join(out)


def _index_slots(Q: np.ndarray, present: np.ndarray, groups: int) -> np.ndarray:
    """(N, groups) slots of 1-based indices ``Q + 1``, blank where not ``present``."""
    out = np.empty((len(Q), groups), dtype=np.uint32)
    _put_integers(np.where(present, Q, 0) + 1, out, 0, groups)
    out[~present] = 0
    return out


def corner_face_lines(F: np.ndarray, corner_uv=None, corner_normal=None) -> bytes:
    """``f v/t/n ...`` lines of triangles ``F`` with each corner's texture coordinate and normal row
    ((m, 3) each, -1 where a corner has none: ``v//n``, ``v/t`` or ``v``)."""
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    if m == 0:
        return b""
    cu = np.full(F.shape, -1) if corner_uv is None else np.asarray(corner_uv, dtype=np.int64)
    cn = np.full(F.shape, -1) if corner_normal is None else np.asarray(corner_normal, dtype=np.int64)
    top = max(int(F.max()), int(cu.max()), int(cn.max())) + 1
    g = _groups(top)
    parts = []
    for k in range(3):
        v, t, n = F[:, k], cu[:, k], cn[:, k]
        parts += [np.full((m, 1), _SIGN[0], dtype=np.uint32), _index_slots(v, np.ones(m, dtype=bool), g),
                  np.where(((t >= 0) | (n >= 0))[:, None], _SLASH, 0).astype(np.uint32), _index_slots(t, t >= 0, g),
                  np.where((n >= 0)[:, None], _SLASH, 0).astype(np.uint32), _index_slots(n, n >= 0, g)]
    rows = np.concatenate([np.full((m, 1), _F, dtype=np.uint32), *parts,
                           np.full((m, 1), _NEWLINE, dtype=np.uint32)], axis=1)
    return _join(rows)


def _float_lines(key: bytes, X, decimals: int | None = None) -> bytes:
    """``key a b ...`` lines of the rows of ``X`` (``decimals``: default :func:`format_decimals` of ``X``)."""
    X = np.asarray(X, dtype=np.float64)
    if len(X) == 0:
        return b""
    cols = number_slots(X, format_decimals(X) if decimals is None else decimals).reshape(len(X), -1)
    table = np.concatenate([np.full((len(X), 1), _slots([key])[0], dtype=np.uint32), cols,
                            np.full((len(X), 1), _NEWLINE, dtype=np.uint32)], axis=1)
    return _join(table)


def appearance_text(appearance) -> tuple[bytes, tuple] | None:
    """The ``vt`` lines of a triangle mesh's appearance, and its corners' rows into its texture coordinates
    and normals, ``(lines, (corner_uv, corner_normal))``; None where it has neither.
    The ``vn`` lines are not among them: they change with every expression (:func:`obj_bytes`)."""
    if appearance is None or (appearance.corner_uv is None and appearance.corner_normal is None):
        return None
    head = b""
    if appearance.uv is not None:
        head += _float_lines(b"vt", appearance.uv)
    return head, (appearance.corner_uv, appearance.corner_normal)


def _has_corners(blocks) -> bool:
    """Whether faces ``blocks`` are a triangle mesh's ``F`` alone, the faces an appearance's corners are of."""
    return len(blocks) == 1 and blocks[0].shape[1] == 3


def obj_bytes(V, blocks, faces_text: bytes | None = None, appearance=None) -> bytes:
    """An OBJ file's bytes: ``v`` lines of ``V`` and ``f`` lines of the face ``blocks`` (or their text,
    ``faces_text``, made once for many files: :func:`faces_text_of`). With an ``appearance`` by corner
    (a triangle mesh's: ``blocks`` is its ``F`` alone), ``vt`` and ``vn`` lines and ``f v/t/n`` corners;
    the ``vn`` lines, this mesh's own normals, after the ``v`` lines."""
    if faces_text is None:
        faces_text = faces_text_of(blocks, appearance)
    normals = b""
    if appearance is not None and appearance.normals is not None and _has_corners(blocks):
        normals = _float_lines(b"vn", appearance.normals, NORMAL_DECIMALS)
    return vertex_lines(V) + normals + faces_text


def faces_text_of(blocks, appearance=None) -> bytes:
    """Everything of an OBJ after its ``v`` and ``vn`` lines: the faces, and the appearance's lines where it
    has any (``vt``, ``f v/t/n``, and ``usemtl`` before each run of faces of one material, the materials in
    :data:`MTL_NAME`, :func:`material_files`): what the expressions of one mesh share."""
    triangles = _has_corners(blocks)
    extra = appearance_text(appearance) if triangles else None
    if extra is None:
        return face_lines(blocks)
    head, (cu, cn) = extra
    F = blocks[0]
    fm = appearance.face_material if appearance.materials and appearance.face_material is not None else None
    if fm is None:
        return head + corner_face_lines(F, cu, cn)
    out = [b"mtllib " + MTL_NAME.encode() + b"\n", head]
    starts = np.flatnonzero(np.diff(fm, prepend=fm[0] - 1))  # where the material changes, in face order
    for a, b in zip(starts, [*starts[1:], len(F)]):
        k = int(fm[a])
        out.append(b"usemtl " + (_material_names(appearance)[k] if k >= 0 else "none").encode() + b"\n")
        out.append(corner_face_lines(F[a:b], None if cu is None else cu[a:b], None if cn is None else cn[a:b]))
    return b"".join(out)


#: The material library facexfer writes beside OBJ outputs of a mesh that was not read from an OBJ.
MTL_NAME = "materials.mtl"


def _material_names(appearance) -> list:
    """Each material's name as an OBJ line can hold it (no spaces), made distinct."""
    names = []
    for i, m in enumerate(appearance.materials):
        name = "_".join((m.name or f"material{i}").split()) or f"material{i}"
        names.append(name if name not in names else f"{name}_{i}")
    return names


def material_files(appearance, images: dict | None = None) -> dict:
    """The files OBJ outputs of this appearance refer to (:func:`faces_text_of`): :data:`MTL_NAME` and each
    material's texture image, as {relative path: bytes}; empty where it has no materials. ``images``: a
    material's image at a path of its own (material name -> relative path; by default ``textures/NAME``)."""
    if appearance is None or not appearance.materials or appearance.face_material is None:
        return {}
    files, lines, stems = {}, [], []
    for i, (name, m) in enumerate(zip(_material_names(appearance), appearance.materials)):
        # the image's file name from the material's: no folder of its own, nothing above the outputs' folder
        stem = re.sub(r'[\\/:*?"<>|\x00-\x1f]', "_", name).lstrip(".") or f"material{i}"
        stem = stem if stem not in stems else f"{stem}_{i}"
        stems.append(stem)
        lines += [f"newmtl {name}", "Kd " + " ".join(f"{c:.6g}" for c in m.color[:3])]
        image = m.image
        if image is None and m.texture is not None and m.texture.is_file():
            image = m.texture.read_bytes()
        if image is not None:
            suffix = ".jpg" if image.startswith(b"\xff\xd8\xff") else Path(m.texture).suffix if m.texture else ".png"
            rel = (images or {}).get(m.name) or f"textures/{stem}{suffix or '.png'}"
            files[rel] = image
            lines.append(f"map_Kd {rel}")
        lines.append("")
    files[MTL_NAME] = "\n".join(lines).encode()
    return files


# ---------------------------------------------------------------------------------------------- template

_VERTEX_LINE = re.compile(rb"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)([^\r\n]*)(\r?\n|$)", re.MULTILINE)
_NORMAL_LINE = re.compile(rb"^vn[ \t][^\r\n]*(?:\r?\n|$)", re.MULTILINE)


@dataclass(frozen=True, eq=False)
class ObjTemplate:
    """An OBJ file's text with its vertex lines cut out (and its normal lines found).

    ``chunks[i]`` comes before the vertex run ``runs[i]`` (a range of vertex indices); ``chunks[-1]`` ends
    the file. ``tails``: what followed x y z on each vertex line, line ending included, or None when every
    line ended in ``newline`` alone. ``original``: the file's bytes, written as they are for the neutral.
    ``normal_runs``: the runs of ``vn`` lines, ``(chunk, start, end, first, last)`` each (their bytes
    ``chunks[chunk][start:end]``, normal rows ``first`` to ``last``), in file order; ``normals`` the
    normals read from them (:func:`read_appearance`), where they were.
    """

    chunks: tuple
    runs: tuple
    tails: tuple | None
    newline: bytes
    original: bytes = field(repr=False)
    V: np.ndarray = field(repr=False)
    normal_runs: tuple = ()
    normals: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_bytes(cls, data: bytes, V: np.ndarray) -> "ObjTemplate | None":
        """The template of OBJ ``data`` whose vertices, read by meshio, are ``V``; None if its vertex lines
        are not those (one of fewer than three numbers, a count that differs)."""
        bom = b"\xef\xbb\xbf" if data.startswith(b"\xef\xbb\xbf") else b""
        body = data[len(bom):]
        chunks, runs, tails = [], [], []
        pos, start, count = 0, None, 0
        for m in _VERTEX_LINE.finditer(body):
            if start is None or m.start() != pos:  # a new run of vertex lines
                if start is not None:
                    runs.append((start, count))
                chunks.append(body[pos:m.start()])
                start = count
            tails.append(m.group(4) + m.group(5))
            pos = m.end()
            count += 1
        if start is not None:
            runs.append((start, count))
        chunks.append(body[pos:])
        if count != len(V) or not runs:
            return None
        chunks[0] = bom + chunks[0]
        newline = b"\r\n" if tails[0].endswith(b"\r\n") else b"\n"
        plain = all(t == newline for t in tails)  # the usual file: nothing after z, one kind of line ending
        normal_runs, n_normals = [], 0
        for i, chunk in enumerate(chunks):
            for m in _NORMAL_LINE.finditer(chunk):
                if normal_runs and normal_runs[-1][0] == i and normal_runs[-1][2] == m.start():
                    normal_runs[-1][2] = m.end()
                    normal_runs[-1][4] += 1
                else:
                    normal_runs.append([i, m.start(), m.end(), n_normals, n_normals + 1])
                n_normals += 1
        return cls(chunks=tuple(chunks), runs=tuple(runs), tails=None if plain else tuple(tails),
                   newline=newline, original=data, V=V, normal_runs=tuple(map(tuple, normal_runs)))

    @property
    def n_vertices(self) -> int:
        return len(self.V)

    @property
    def n_normals(self) -> int:
        """How many ``vn`` lines the file has."""
        return self.normal_runs[-1][4] if self.normal_runs else 0

    def render(self, V, normals=None) -> bytes:
        """The file with the vertex positions ``V`` (n, 3), and its ``vn`` lines made from ``normals``
        ((:attr:`n_normals`, 3); None: the file's own lines)."""
        V = np.asarray(V)
        if normals is not None and len(normals) != self.n_normals:
            raise ValueError(f"the template has {self.n_normals} normal lines; got {len(normals)} normals")
        if (V is self.V or np.array_equal(V, self.V)) and normals is None:
            return self.original
        d = format_decimals(V)
        chunks = [[c] for c in self.chunks] if normals is None else self._with_normals(normals)
        out = []
        for pieces, (a, b) in zip(chunks, self.runs):
            out.extend(pieces)
            if self.tails is None:
                out.append(vertex_lines(V[a:b], d, self.newline))
            else:
                lines = vertex_lines(V[a:b], d, b"\n").split(b"\n")
                out.append(b"".join(line + tail for line, tail in zip(lines, self.tails[a:b])))
        out.extend(chunks[-1])
        return b"".join(out)

    def _with_normals(self, normals) -> list:
        """Each chunk as its pieces, its ``vn`` runs made from ``normals`` (joined once, with the rest)."""
        runs = {}
        for i, start, end, first, last in self.normal_runs:
            runs.setdefault(i, []).append((start, end, first, last))
        out = []
        for i, chunk in enumerate(self.chunks):
            pieces, at = [], 0
            for start, end, first, last in runs.get(i, ()):
                text = _float_lines(b"vn", normals[first:last], NORMAL_DECIMALS)
                if self.newline != b"\n":
                    text = text.replace(b"\n", self.newline)
                pieces += [chunk[at:start], text]
                at = end
            out.append(pieces + [chunk[at:]] if pieces else [chunk])
        return out


# ---------------------------------------------------------------------------------------------- attributes

def _floats(lines: list, width: int) -> np.ndarray:
    """(len(lines), width) floats from the first ``width`` numbers after each line's keyword."""
    rows = [ln.split()[1:width + 1] for ln in lines]
    rows = [r + ["0"] * (width - len(r)) for r in rows]  # "vt u" alone: v = 0
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def _corners(line: str, counts: tuple) -> list:
    """A face line's corners as [v, t, n] rows, 0-based, -1 where absent; a relative (negative) index counts
    back from ``counts``, the vertices, texture coordinates and normals read so far."""
    rows = []
    for tok in line.split("#", 1)[0].split()[1:]:
        parts = tok.split("/")
        row = []
        for i, count in enumerate(counts):
            k = int(parts[i]) if i < len(parts) and parts[i] else 0
            row.append(k - 1 if k > 0 else count + k if k < 0 else -1)
        rows.append(row)
    return rows


def _fan(faces: list, column: int) -> np.ndarray:
    """Triangle-corner indices (m, 3) of one column of the faces' corners, fanned as ``F`` is."""
    tri = [(f[0][column], f[i][column], f[i + 1][column]) for f in faces for i in range(1, len(f) - 1)]
    return np.array(tri, dtype=np.int64).reshape(-1, 3)


#: MTL statements that name a file besides ``map_Kd``, the base colour's image: copied with it, not read.
_OTHER_MAPS = ("map_ka", "map_ks", "map_ns", "map_d", "map_bump", "bump", "disp", "decal", "refl", "norm", "map_pr",
               "map_pm", "map_ps", "map_ke")
#: MTL map options that take a word, not numbers.
_WORD_OPTIONS = ("-imfchan", "-type", "-blendu", "-blendv", "-clamp", "-cc")


def _map_file(rest: str, folder: Path) -> Path:
    """The file a map statement names, against ``folder``. The name follows the options and may hold spaces,
    as Blender writes it (``map_Kd my skin.png``); of the line's readings, the longest that names a file wins,
    else the one after the options. A Windows path's backslashes are read as separators too."""
    tokens = rest.split()
    for name in (" ".join(tokens[i:]) for i in range(len(tokens))):
        for candidate in dict.fromkeys((name, name.replace("\\", "/"))):
            if (folder / candidate).is_file():
                return (folder / candidate).resolve()
    i, last = 0, len(tokens) - 1  # the name is at least the last word
    while i < last and tokens[i].startswith("-"):  # an option, then its value: one word, or numbers
        i += 1
        if tokens[i - 1].lower() in _WORD_OPTIONS:
            i += i < last
        else:
            while i < last and _is_number(tokens[i]):
                i += 1
    return (folder / " ".join(tokens[i:]).replace("\\", "/")).resolve()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_mtl(path: Path) -> tuple[dict, list]:
    """Materials of an MTL file, name -> Material (image paths resolved against its folder), and the other
    files it names (bump, normal, specular maps...: absolute paths), to copy with it."""
    out, others, name, color, texture = {}, [], None, (1.0, 1.0, 1.0), None

    def close():
        if name is not None:
            out[name] = Material(name, color, texture)

    for raw in path.read_text(errors="replace").splitlines():
        parts = raw.strip().split(None, 1)
        if not parts:
            continue
        key, rest = parts[0], parts[1].strip() if len(parts) > 1 else ""
        if key == "newmtl":
            close()
            name, color, texture = rest, (1.0, 1.0, 1.0), None
        elif key == "Kd":
            try:
                color = tuple(float(x) for x in rest.split()[:3])
            except ValueError:
                pass
        elif key == "map_Kd" and rest:
            texture = _map_file(rest, path.parent)
        elif key.lower() in _OTHER_MAPS and rest:
            others.append(_map_file(rest, path.parent))
    close()
    return out, others


def _mtl_libraries(rest: str, folder: Path) -> list:
    """The files an ``mtllib`` line names: the whole rest of the line where that is a file (Blender writes
    ``mtllib my head.mtl``), else each of its words (the format's list of libraries)."""
    rest = rest.split("#", 1)[0].strip()
    return [rest] if rest and (folder / rest).is_file() else rest.split()


def read_appearance(text: str, folder: Path | None) -> Appearance | None:
    """The :class:`~facexfer.appearance.Appearance` of OBJ ``text`` (``folder``: where its ``mtllib`` paths start); None if it has
    no texture coordinates, normals, colours or materials."""
    vt, vn, faces, colors, libs, uses = [], [], [], [], [], []
    has_extra = False
    for ln in text.splitlines():
        head = ln[:7]
        if head.startswith("vt"):
            vt.append(ln)
        elif head.startswith("vn"):
            vn.append(ln)
        elif head.startswith(("f ", "f\t")):
            faces.append(_corners(ln, (len(colors), len(vt), len(vn))))
        elif head.startswith(("v ", "v\t")):
            parts = ln.split("#", 1)[0].split()
            colors.append(parts[4:7])
            has_extra |= len(parts) > 4
        elif head.startswith("usemtl"):
            uses.append((len(faces), ln.split(None, 1)[1].strip() if len(ln.split()) > 1 else ""))
        elif head.startswith("mtllib") and head[6:7] in (" ", "\t"):
            libs.append(ln[7:])
    if not (vt or vn or has_extra or libs):
        return None
    uv = _floats(vt, 2) if vt else None
    normals = _floats(vn, 3) if vn else None
    corner_uv = _fan(faces, 1) if vt else None
    corner_normal = _fan(faces, 2) if vn else None
    for arr, count in ((corner_uv, len(vt)), (corner_normal, len(vn))):
        if arr is not None and arr.size and arr.max() >= count:
            arr[arr >= count] = -1  # an index past the list: no attribute there, as a viewer would show it
    col = None
    if has_extra and all(len(c) == 3 for c in colors):
        try:
            col = np.array(colors, dtype=np.float64)
        except ValueError:
            col = None
    materials, face_material, files, notes, others = (), None, [], [], []
    if libs and folder is not None:
        found = {}
        for lib in (name for line in libs for name in _mtl_libraries(line, folder)):
            p = (folder / lib)
            if p.is_file():
                files.append((p.resolve(), Path(lib)))
                got, more = _read_mtl(p)
                found.update(got)
                others += [(f, p.name) for f in more]
            else:
                notes.append(f"the material library {lib} that the OBJ names is not in {folder}: the outputs have no "
                             f"materials from it")
        order, index = [], {}
        per_face = np.full(len(faces), -1, dtype=np.int64)
        for i, (start, name) in enumerate(uses):
            stop = uses[i + 1][0] if i + 1 < len(uses) else len(faces)
            if name in found and name not in index:
                index[name] = len(order)
                order.append(found[name])
            per_face[start:stop] = index.get(name, -1)
        counts = np.array([max(len(f) - 2, 0) for f in faces], dtype=np.int64)
        face_material = np.repeat(per_face, counts)
        materials = tuple(order)
        for image, lib in [(m.texture, None) for m in materials if m.texture is not None] + others:
            if not image.is_file():
                if lib is not None:  # a missing base-colour image is said where the glTF is written
                    notes.append(f"{lib} names {image.name}, which is not in {image.parent}: not copied")
                continue
            try:
                files.append((image, Path(os.path.relpath(image, folder))))
            except ValueError:  # another drive
                continue
    return Appearance(uv=uv, normals=normals, corner_uv=corner_uv, corner_normal=corner_normal, colors=col,
                      materials=materials, face_material=face_material, files=tuple(dict.fromkeys(files)),
                      notes=tuple(notes))
