"""The generic face model: a neutral mesh, its expressions and its landmarks, saved as one .npz."""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._files import as_path, atomic_path
from .errors import FacexferError, ModelDataError, ModelFileError
from .io import MESH_FORMATS, read_mesh
from .mesh import Mesh, validate_mesh

__all__ = ["GenericModel", "build_generic", "FORMAT_VERSION", "EYE_CORNERS", "landmark_at_vertex",
           "LANDMARK_SNAP", "MIN_LANDMARK_SPREAD"]

#: Version of the .npz layout written by :meth:`GenericModel.save`.
FORMAT_VERSION = 1
_MARKER = "facexfer_generic_model"

#: The landmarks that define the eye width ``w_eye``: (outer, inner) per eye.
EYE_CORNERS = (("eye_outer_r", "eye_inner_r"), ("eye_inner_l", "eye_outer_l"))
#: An expression may move a vertex at most this many w_eye from the neutral (the ICT model's most: 1.56, jawOpen);
#: beyond, it is taken to be in another unit or frame (an export in mm beside a neutral in cm moves every vertex).
MAX_EXPRESSION_MOTION = 5.0
#: A landmark given as a point must lie within this many w_eye of the neutral's surface (it is snapped onto it).
LANDMARK_SNAP = 0.05
#: The landmarks' spread across their main line, over their spread along it, must be at least this: landmarks on
#: one line (the four eye corners alone read 0.09) leave the face's rotation about it to chance. Measured: the
#: ICT generic with its eye corners alone missed two of four individuals (expression errors 0.43 and 0.78,
#: against 0.11 and 0.16 with all 20 landmarks, which read 0.71); eye corners and nasion read 0.26.
MIN_LANDMARK_SPREAD = 0.2


def landmark_at_vertex(mesh: Mesh, vertex: int) -> tuple[int, np.ndarray]:
    """(face, barycentric) that places a landmark exactly on ``vertex``.

    The face is the lowest-numbered one incident to the vertex; the barycentric
    coordinates are one-hot on the vertex's corner.
    """
    rows, corners = np.nonzero(mesh.F == vertex)
    if len(rows) == 0:
        raise ModelDataError(f"landmark vertex {vertex} belongs to no face of the mesh "
                             f"({mesh.n_vertices} vertices)")
    k = int(np.argmin(rows))
    bary = np.zeros(3)
    bary[corners[k]] = 1.0
    return int(rows[k]), bary


def _on_surface(V, F, faces, bary) -> np.ndarray:
    """Points (k, 3) given as (face, barycentric) on (V, F)."""
    return np.einsum("kc,kcd->kd", bary, V[F[faces]])


def _eye_width(P, index) -> float:
    """Mean eye width (outer to inner corner) of points ``P`` (k, 3), ``index(name)`` giving each one's row."""
    P = np.asarray(P)
    return float(np.mean([np.linalg.norm(P[index(a)] - P[index(b)]) for a, b in EYE_CORNERS]))


def _spread(P) -> float:
    """Second over first singular value of the centred points (k, 3): 0 for points on a line."""
    if len(P) < 3:
        return 0.0
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def check_expression_name(name) -> None:
    """ModelDataError unless ``name`` can name an expression's output file (EXPRESSION.obj beside neutral.obj)."""
    if not isinstance(name, str) or not name:
        raise ModelDataError(f"expression names must be non-empty strings; got {name!r}")
    if name in (".", "..") or any(c in name for c in "/\\") or any(ord(c) < 32 for c in name):
        raise ModelDataError(f"expression name {name!r} cannot be a file name (the outputs write one file per "
                             f"expression, named for it): no path separators, control characters, '.' or '..'")
    if name.lower() == "neutral":
        raise ModelDataError(f"expression name {name!r} is taken: the outputs write the neutral as neutral.obj "
                             f"(an expression equal to the neutral is not needed)")


def _as_expressions(expressions, n: int) -> dict[str, np.ndarray]:
    out, folded = {}, {}
    for name, X in dict(expressions).items():
        check_expression_name(name)
        if name.lower() in folded:
            raise ModelDataError(f"expression names {folded[name.lower()]!r} and {name!r} differ only in case: their "
                                 f"output files would be one on a case-insensitive file system")
        folded[name.lower()] = name
        X = np.array(X, dtype=np.float64)  # a copy: frozen below, and the caller's array stays theirs
        if X.shape != (n, 3):
            raise ModelDataError(f"expression {name!r} must have shape ({n}, 3) like the neutral; got {X.shape}")
        if not np.isfinite(X).all():
            raise ModelDataError(f"expression {name!r} has NaN or inf coordinates")
        X = np.ascontiguousarray(X)
        X.flags.writeable = False
        out[name] = X
    return out


@dataclass(eq=False)
class GenericModel:
    """A generic face: neutral mesh, expressions (same vertex order) and landmarks.

    Parameters
    ----------
    neutral : Mesh
        The neutral face, n vertices.
    expressions : dict of str -> (n, 3) ndarray
        Absolute vertex positions of each expression, in order.
    landmark_names : list of str
        k landmark names; must include the four eye corners of :data:`EYE_CORNERS`.
    landmark_faces : (k,) ndarray of int64
        Triangle of the neutral that holds each landmark.
    landmark_bary : (k, 3) ndarray of float64
        Barycentric coordinates of each landmark in its triangle (rows sum to 1).
    source_index : (n,) ndarray of int64, optional
        Index of each vertex in the model it was cut from (default: identity).
    metadata : dict, optional
        JSON-serialisable facts: source, region, license.
    cache : dict of str -> ndarray, optional
        Precomputed per-landmark data that later stages store with the model
        (for example geodesic neighbourhoods); saved and loaded with it.
    uv : (uv (t, 2), corner_uv (m, 3)), optional
        The neutral's texture coordinates, and each triangle corner's row of them (-1: none). Saved with the
        model; a generic-topology result carries them (:meth:`facexfer.TransferResult.save`).
    interior : facexfer.interior.Interior, optional
        Parts beyond the skin (eyeballs, teeth, mouth), with their own vertices numbered after the skin's;
        the stages fit the skin alone, and a generic-topology result places these for the individual
        (:func:`facexfer.interior.place_interior`). The ICT generic has its own.
    """

    neutral: Mesh
    expressions: dict
    landmark_names: list
    landmark_faces: np.ndarray
    landmark_bary: np.ndarray
    source_index: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    cache: dict = field(default_factory=dict)
    uv: tuple | None = field(default=None, repr=False)
    interior: object = field(default=None, repr=False)

    def __setstate__(self, state):
        # pickle and deepcopy give writeable arrays: the model's own are frozen again, as construction leaves them
        from .mesh import frozen

        self.__dict__.update(state)
        frozen(self.expressions, self.landmark_faces, self.landmark_bary)

    def __post_init__(self):
        if not isinstance(self.neutral, Mesh):
            raise ModelDataError(f"neutral must be a facexfer.Mesh; got {type(self.neutral).__name__}")
        if self.neutral.tolerant:  # a target may carry degenerate faces; the generic's Laplacian cannot
            validate_mesh(self.neutral.V, self.neutral.F, source="the generic's neutral")
        n = self.neutral.n_vertices
        self.expressions = _as_expressions(self.expressions, n)
        self.landmark_names = [str(s) for s in self.landmark_names]
        k = len(self.landmark_names)
        if len(set(self.landmark_names)) != k:
            raise ModelDataError(f"landmark names must be unique; got {self.landmark_names}")
        # copies, frozen: the model's landmarks do not change when the caller's arrays do
        self.landmark_faces = np.array(self.landmark_faces, dtype=np.int64).reshape(-1)
        self.landmark_bary = np.array(self.landmark_bary, dtype=np.float64)
        self.landmark_faces.flags.writeable = self.landmark_bary.flags.writeable = False
        if self.landmark_faces.shape != (k,) or self.landmark_bary.shape != (k, 3):
            raise ModelDataError(f"{k} landmark names need landmark_faces of shape ({k},) and landmark_bary "
                                 f"of shape ({k}, 3); got {self.landmark_faces.shape} and {self.landmark_bary.shape}")
        if k and (self.landmark_faces.min() < 0 or self.landmark_faces.max() >= self.neutral.n_faces):
            raise ModelDataError(f"landmark_faces must index the neutral's {self.neutral.n_faces} faces; "
                                 f"got range {self.landmark_faces.min()}..{self.landmark_faces.max()}")
        if k and (not np.allclose(self.landmark_bary.sum(axis=1), 1.0) or (self.landmark_bary < -1e-9).any()):
            raise ModelDataError("landmark_bary rows must be non-negative and sum to 1")
        missing = [nm for pair in EYE_CORNERS for nm in pair if nm not in self.landmark_names]
        if missing:
            raise ModelDataError(f"the landmarks must include the eye corners that define w_eye; missing: "
                                 f"{', '.join(missing)}")
        spread = _spread(self.landmark_positions())
        if not spread >= MIN_LANDMARK_SPREAD:
            raise ModelDataError(f"the {k} landmarks ({', '.join(self.landmark_names)}) lie nearly on one line (their "
                                 f"spread across it is {spread:.2f} of their spread along it, at least "
                                 f"{MIN_LANDMARK_SPREAD} expected): they cannot fix the face's rotation about it; add "
                                 f"landmarks away from the line between the eyes, such as the nose tip, the mouth "
                                 f"corners and the chin")
        if self.source_index is None:
            self.source_index = np.arange(n, dtype=np.int64)
        self.source_index = np.asarray(self.source_index, dtype=np.int64)
        if self.source_index.shape != (n,):
            raise ModelDataError(f"source_index must have shape ({n},); got {self.source_index.shape}")
        if not isinstance(self.metadata, dict):
            raise ModelDataError(f"metadata must be a dict of JSON-serialisable facts; got {type(self.metadata).__name__}")
        try:
            json.dumps(self.metadata)
        except (TypeError, ValueError) as exc:  # found now, not when the model is saved
            raise ModelDataError(f"metadata must be JSON-serialisable (it is saved with the model): {exc}") from None
        self.metadata = dict(self.metadata)
        self.cache = {str(key): np.asarray(val) for key, val in dict(self.cache).items()}
        if self.uv is not None:
            uv, corner_uv = (np.asarray(a) for a in self.uv)
            if uv.ndim != 2 or uv.shape[1] != 2 or corner_uv.shape != self.neutral.F.shape or \
                    corner_uv.min(initial=0) < -1 or corner_uv.max(initial=-1) >= len(uv):
                raise ModelDataError(f"uv must be (t, 2) texture coordinates and (m, 3) corner indices into them for "
                                     f"the neutral's {self.neutral.n_faces} triangles")
            self.uv = (uv.astype(np.float64), corner_uv.astype(np.int64))
        if self.interior is not None:
            self.interior.check(n, self.expression_names)

    def __repr__(self) -> str:
        return (f"GenericModel(n_vertices={self.neutral.n_vertices}, n_faces={self.neutral.n_faces}, "
                f"expressions={len(self.expressions)}, landmarks={len(self.landmark_names)}, "
                f"w_eye={self.w_eye:.4g})")

    # -- landmarks -------------------------------------------------------
    @property
    def expression_names(self) -> list[str]:
        """The expressions' names, in the model's order."""
        return list(self.expressions)

    def source_rows(self) -> dict:
        """Vertex of the model it was cut from (an ICT vertex) -> this generic's vertex (:attr:`source_index`
        inverted); a source vertex the cut left out is not a key."""
        return {int(v): i for i, v in enumerate(self.source_index.tolist())}

    def landmark_positions(self, V=None) -> np.ndarray:
        """Landmark positions (k, 3) on the neutral, or on ``V`` (n, 3) of the same topology."""
        V = self.neutral.V if V is None else np.asarray(V, dtype=np.float64)
        if V.shape != self.neutral.V.shape:
            raise ValueError(f"landmark_positions: V must be the neutral's {self.neutral.n_vertices} vertices moved, "
                             f"shape {self.neutral.V.shape}; got {V.shape}")
        return _on_surface(V, self.neutral.F, self.landmark_faces, self.landmark_bary)

    def landmark_index(self, name: str) -> int:
        """The position of landmark ``name`` in :attr:`landmark_names` (a KeyError names the known ones)."""
        try:
            return self.landmark_names.index(name)
        except ValueError:
            raise KeyError(f"no landmark {name!r}; landmarks are {', '.join(self.landmark_names)}") from None

    def eye_width(self, P) -> float:
        """Mean eye width (outer to inner corner) of landmark positions ``P`` (k, 3) in this model's order."""
        return _eye_width(P, self.landmark_index)

    def check_landmarks(self, positions) -> np.ndarray:
        """Landmark positions given for a target, as a (k, 3) float64 array in this model's landmark order.

        Raises
        ------
        FacexferError
            Not one finite point per landmark, or the eye corners coincide (no eye width to measure by).
        """
        k = len(self.landmark_names)
        try:
            P = np.asarray(getattr(positions, "positions", positions), dtype=np.float64)
        except (TypeError, ValueError):
            raise FacexferError(f"landmarks must be ({k}, 3) numbers, one point per generic landmark; got "
                                f"{type(positions).__name__} {str(positions)[:60]!r}") from None
        if P.shape != (k, 3):
            raise FacexferError(f"landmarks must have shape ({k}, 3) (one per generic landmark: "
                                f"{', '.join(self.landmark_names)}); got {P.shape}")
        bad = np.flatnonzero(~np.isfinite(P).all(axis=1))
        if len(bad):
            raise FacexferError(f"landmarks must be finite; {len(bad)} are not, first {self.landmark_names[bad[0]]} "
                                f"at {P[bad[0]].tolist()}")
        if not self.eye_width(P) > 0:
            raise FacexferError("landmarks must have distinct eye corners (they define the eye width, facexfer's unit "
                                "of length); " + ", ".join(f"{a} and {b}" for a, b in EYE_CORNERS) + " coincide")
        return P

    @property
    def w_eye(self) -> float:
        """Mean eye width (outer to inner corner) of the neutral: facexfer's unit of length."""
        return self.eye_width(self.landmark_positions())

    @property
    def axes(self) -> np.ndarray:
        """The face's left, up and forward in the model's coordinates, (3, 3) by column (a rotation).

        Left runs from the right eye's corners to the left's; forward is the surface's mean normal within two
        eye widths of the point between the inner corners (brow, nose and cheeks: 0.2 degrees off the ICT
        model's +Z, against 13 within half an eye width, where the nose's bridge tilts), made square to left; up
        completes them. Where each lies within 25 degrees of a coordinate axis they are those axes (the ICT
        model's: +X, +Y, +Z), so a model built Y-up is read exactly so, and one built Z-up is read Z-up.
        """
        if "axes" not in self.cache:
            P = self.landmark_positions()
            at = {n: P[k] for k, n in enumerate(self.landmark_names)}
            (r_out, r_in), (l_in, l_out) = ((at[a], at[b]) for a, b in EYE_CORNERS)
            left = l_in + l_out - r_in - r_out
            left /= np.linalg.norm(left)
            V = self.neutral.V
            near = np.linalg.norm(V - (r_in + l_in) / 2, axis=1) < 2.0 * self.w_eye
            forward = self.neutral.vertex_normals()[near].sum(axis=0) if near.any() else np.zeros(3)
            forward -= (forward @ left) * left
            if not np.linalg.norm(forward) > 0:  # no surface there to say: the coordinates' +Z
                forward = np.array([0.0, 0.0, 1.0]) - left[2] * left
            forward /= np.linalg.norm(forward)
            M = np.column_stack([left, np.cross(forward, left), forward])
            snapped = np.zeros((3, 3))
            for j in range(3):
                k = int(np.argmax(np.abs(M[:, j])))
                snapped[k, j] = np.sign(M[k, j])
            close = np.all(np.abs(M).max(axis=0) >= np.cos(np.radians(25.0))) and np.linalg.det(snapped) > 0.5
            self.cache["axes"] = snapped if close else M
        return np.asarray(self.cache["axes"], dtype=np.float64)

    # -- persistence -----------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to one uncompressed, versioned ``.npz`` (atomically)."""
        path = as_path(path, "the model file's path")
        names = self.expression_names
        n = self.neutral.n_vertices
        stack = np.stack([self.expressions[k] for k in names]) if names else np.zeros((0, n, 3))
        arrays = {
            _MARKER: np.array(FORMAT_VERSION),
            "V": self.neutral.V, "F": self.neutral.F,
            "expression_names": np.array(names, dtype=np.str_),
            "expressions": stack,
            "landmark_names": np.array(self.landmark_names, dtype=np.str_),
            "landmark_faces": self.landmark_faces, "landmark_bary": self.landmark_bary,
            "source_index": self.source_index,
            "metadata": np.array(json.dumps(self.metadata, sort_keys=True)),
        }
        if self.uv is not None:
            arrays["uv"], arrays["corner_uv"] = self.uv
        inner = self.interior
        if inner is not None:
            arrays.update({"interior/V": inner.V, "interior/F": inner.F, "interior/part": inner.part,
                           "interior/names": np.array(inner.names, dtype=np.str_),
                           "interior/rigid": np.array(inner.rigid, dtype=bool),
                           "interior/expressions": np.stack([inner.expressions[k] for k in names])
                           if names else np.zeros((0, len(inner.V), 3))})
            if inner.uv is not None:
                arrays["interior/uv"], arrays["interior/corner_uv"] = inner.uv, inner.corner_uv
        for key, val in self.cache.items():
            arrays["cache/" + key] = val
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "GenericModel":
        """Read a model written by :meth:`save`.

        Raises
        ------
        ModelFileError
            Missing file, not a facexfer model, truncated or corrupt, or a
            format version this facexfer does not read.
        """
        path = as_path(path, "the model file's path")
        if not path.is_file():
            raise ModelFileError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
        if not zipfile.is_zipfile(path):
            raise ModelFileError(f"{path}: not a readable facexfer model (.npz archive truncated, corrupt or of "
                                 f"another kind: it is not a zip archive); build one with `facexfer generic build` or `facexfer ict build`")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {key: z[key] for key in z.files}
        except (zipfile.BadZipFile, EOFError, ValueError, OSError) as exc:
            raise ModelFileError(f"{path}: not a readable facexfer model (.npz archive truncated, corrupt or "
                                 f"of another kind: {exc})") from None
        if _MARKER not in arrays:
            raise ModelFileError(f"{path}: not a facexfer generic model (no '{_MARKER}' entry); "
                                 f"build one with `facexfer generic build` or `facexfer ict build`")
        try:
            version = int(arrays[_MARKER])
        except (TypeError, ValueError):
            raise ModelFileError(f"{path}: damaged file: its '{_MARKER}' entry is not a version number "
                                 f"(got {arrays[_MARKER]!r})") from None
        if version != FORMAT_VERSION:
            age = "older" if version < FORMAT_VERSION else "newer"
            raise ModelFileError(f"{path}: generic-model format version {version} is {age} than the version "
                                 f"this facexfer reads ({FORMAT_VERSION}); rebuild it with `facexfer generic build` or `facexfer ict build`")
        required = ["V", "F", "expression_names", "expressions", "landmark_names", "landmark_faces",
                    "landmark_bary", "source_index", "metadata"]
        absent = [key for key in required if key not in arrays]
        if absent:
            raise ModelFileError(f"{path}: missing entries {', '.join(absent)} (truncated or damaged file)")
        names, stack = arrays["expression_names"], arrays["expressions"]
        if names.ndim != 1 or stack.ndim != 3:
            raise ModelFileError(f"{path}: damaged file: expression_names must be 1-d and expressions 3-d; got "
                                 f"{names.ndim}-d and {stack.ndim}-d")
        names = [str(s) for s in names]
        if stack.shape[0] != len(names):
            raise ModelFileError(f"{path}: {len(names)} expression names but {stack.shape[0]} expression arrays")
        try:
            return cls(
                neutral=Mesh(arrays["V"], arrays["F"]),
                uv=(arrays["uv"], arrays["corner_uv"]) if "uv" in arrays and "corner_uv" in arrays else None,
                expressions=dict(zip(names, stack)),
                landmark_names=[str(s) for s in arrays["landmark_names"]],
                landmark_faces=arrays["landmark_faces"],
                landmark_bary=arrays["landmark_bary"],
                source_index=arrays["source_index"],
                metadata=json.loads(str(arrays["metadata"])),
                cache={key[len("cache/"):]: val for key, val in arrays.items() if key.startswith("cache/")},
                interior=_interior_of(arrays, names),
            )
        except (ModelDataError, ValueError) as exc:
            raise ModelFileError(f"{path}: inconsistent contents: {exc}") from None


def _interior_of(arrays: dict, names: list):
    """The :class:`facexfer.interior.Interior` a saved model holds, or None."""
    from .interior import Interior

    if "interior/V" not in arrays:
        return None
    stack = arrays["interior/expressions"]
    if stack.shape[0] != len(names):
        raise ModelDataError(f"{len(names)} expressions but {stack.shape[0]} interior expression arrays")
    return Interior(V=arrays["interior/V"], F=arrays["interior/F"], part=arrays["interior/part"],
                    names=[str(x) for x in arrays["interior/names"]], rigid=[bool(x) for x in arrays["interior/rigid"]],
                    expressions=dict(zip(names, stack)), uv=arrays.get("interior/uv"),
                    corner_uv=arrays.get("interior/corner_uv"))


# -- a generic model from the user's own meshes ------------------------------------------------------------


def build_generic(neutral, expressions, landmarks, metadata=None) -> GenericModel:
    """A generic model from a neutral mesh, its expression meshes and its landmarks.

    Parameters
    ----------
    neutral : Mesh or path
        The neutral face (any mesh file :func:`facexfer.read_mesh` reads). Its texture coordinates, where every
        corner has one, are the model's (``--topology generic`` outputs carry them).
    expressions : folder, list of paths, or dict of str -> Mesh, path or (n, 3) array
        The expressions: the neutral's mesh moved, the same vertices in the same order (vertex order
        is the correspondence). A folder gives every mesh file in it, each named for its file
        (``jawOpen.obj`` is ``jawOpen``), in name order; a list of files is taken in its order. The
        neutral's own file is left out of either (``--expressions faces/*.obj`` may include it).
    landmarks : dict of str -> int or (3,) point, or path of a JSON file holding one
        Each landmark as a vertex index of the neutral, or as a point near its surface (within
        :data:`LANDMARK_SNAP` w_eye), which is snapped onto it. Must include the four eye corners of
        :data:`EYE_CORNERS`, which define the unit of length; facexfer's landmark stage uses all of
        them (the ICT model's 20 are listed in ``facexfer.ict.LANDMARKS``).
    metadata : dict, optional
        JSON-serialisable facts to keep with the model (source, units, license).

    Returns
    -------
    GenericModel
        Save it with :meth:`GenericModel.save`; ``facexfer generic build`` also precomputes what every
        transfer needs of it (:func:`facexfer.pipeline.precompute`).

    Raises
    ------
    ModelDataError
        An expression is not the neutral's mesh moved (vertex count or faces differ), two expressions
        share a name, no expression is found, or a landmark is not a vertex or a point on the surface.
    MeshFileError, MeshError
        A mesh file cannot be read.
    """
    neutral_path = Path(neutral) if isinstance(neutral, (str, os.PathLike)) else None
    neutral_source = str(neutral_path) if neutral_path else "the neutral mesh"
    if neutral_path:
        neutral = read_mesh(neutral_path)
        validate_mesh(neutral.V, neutral.F, source=neutral_source)  # a generic is clean: no degenerate faces
    elif not isinstance(neutral, Mesh):
        raise ModelDataError(f"neutral must be a facexfer.Mesh or the path of a mesh file; got "
                             f"{type(neutral).__name__}")
    _check_surface(neutral, neutral_source)
    found = _expression_sources(expressions, neutral_path)
    exprs = {name: _expression_positions(name, src, neutral, neutral_source) for name, src in found}
    names, faces, bary = _place_landmarks(landmarks, neutral)
    if metadata is not None and not isinstance(metadata, dict):
        raise ModelDataError(f"metadata must be a dict; got {type(metadata).__name__}")
    info = {"source": "facexfer.build_generic", "neutral": neutral_source}
    info.update(metadata or {})
    look = neutral.appearance  # the neutral's texture coordinates: the generic-topology outputs carry them
    uv = (look.uv, np.maximum(look.corner_uv, 0)) if look is not None and look.uv is not None and \
        look.corner_uv is not None and (look.corner_uv >= 0).all() else None
    model = GenericModel(neutral=neutral, expressions=exprs, landmark_names=names, landmark_faces=faces,
                         landmark_bary=bary, metadata=info, uv=uv)
    w = model.w_eye
    for name, X in model.expressions.items():  # in another unit or frame than the neutral: not a face's motion
        most = float(np.linalg.norm(X - neutral.V, axis=1).max()) / w
        if most > MAX_EXPRESSION_MOTION:
            raise ModelDataError(f"expression {name!r} moves a vertex {most:.3g} w_eye from the neutral (at most "
                                 f"{MAX_EXPRESSION_MOTION:g} expected; the ICT model's most is 1.56, in jawOpen): "
                                 f"is it in another unit or frame than the neutral?")
    return model


def _mesh_stem(path: Path) -> str | None:
    """The expression name a mesh file gives (its name without the mesh suffixes), or None if not a mesh."""
    name = path.name
    if name.lower().endswith(".gz"):
        name = name[:-3]
    suffix = Path(name).suffix.lower()
    return name[: -len(suffix)] if suffix in (*MESH_FORMATS, ".glb", ".gltf") and len(name) > len(suffix) else None


def _expression_sources(expressions, neutral_path: Path | None) -> list:
    """(name, source) pairs from a folder, a list of files, or a dict; the neutral's own file left out."""
    skip = neutral_path.resolve() if neutral_path else None
    if isinstance(expressions, dict):
        pairs = list(expressions.items())
    elif isinstance(expressions, (str, os.PathLike)) and Path(expressions).is_dir():
        folder = Path(expressions)
        # hidden files are not expressions: macOS's ._jawOpen.obj beside jawOpen.obj, an editor's .swap
        pairs = sorted((_mesh_stem(p), p) for p in folder.iterdir()
                       if p.is_file() and not p.name.startswith(".") and _mesh_stem(p) and p.resolve() != skip)
        if not pairs:
            raise ModelDataError(f"{folder}: no expression meshes in it (expected .obj, .ply, .stl, .off, .glb or "
                                 f".gltf files, .obj to .off optionally .gz, one per expression and named for it)")
    elif isinstance(expressions, (str, os.PathLike)) and not Path(expressions).is_file():
        raise ModelDataError(f"{expressions}: no such folder or file (expressions: a folder of mesh files, a list "
                             f"of them, or a dict of name -> mesh)")
    elif expressions is None or isinstance(expressions, np.ndarray) or not (
            hasattr(expressions, "__iter__") or isinstance(expressions, os.PathLike)):
        raise ModelDataError(f"expressions must be a folder of mesh files, a list of them, or a dict of name -> "
                             f"mesh, path or (n, 3) array; got {type(expressions).__name__}")
    else:
        pairs = []
        for p in [expressions] if isinstance(expressions, (str, os.PathLike)) else expressions:  # one file alone
            if isinstance(p, (str, os.PathLike)) and skip is not None and Path(p).resolve() == skip:
                continue  # the neutral's own file, as a shell pattern over its folder gives it: not an expression
            if not isinstance(p, (str, os.PathLike)):
                raise ModelDataError(f"a list of expressions must hold mesh file paths (named for their files); got "
                                     f"{type(p).__name__} (for arrays, give a dict of name -> array)")
            stem = _mesh_stem(Path(p))
            if not Path(p).is_file():
                raise ModelDataError(f"{p}: no such {'file' if stem else 'folder or file'} (expressions: a folder of "
                                     f"mesh files, a list of them, or a dict of name -> mesh)")
            if stem is None:
                raise ModelDataError(f"{p}: not a mesh file name (expected .obj, .ply, .stl, .off, .glb or .gltf); "
                                     f"the expression is named for its file")
            pairs.append((stem, Path(p)))
        if not pairs:
            raise ModelDataError("no expressions given (a folder of mesh files, a list of them, or a dict)")
    seen = {}
    for name, src in pairs:
        if name in seen:
            raise ModelDataError(f"two expressions named {name!r}: {seen[name]} and {src} (one file per expression)")
        seen[name] = src
    return pairs


def _expression_positions(name, src, neutral: Mesh, neutral_source: str) -> np.ndarray:
    """One expression's (n, 3) positions, checked to be the neutral's mesh moved."""
    where = f"expression {name!r}" + (f" ({src})" if isinstance(src, (str, os.PathLike)) else "")
    if isinstance(src, (str, os.PathLike)):
        src = read_mesh(src)
    if isinstance(src, Mesh):
        if src.n_vertices != neutral.n_vertices:
            raise ModelDataError(f"{where}: {src.n_vertices} vertices, but {neutral_source} has "
                                 f"{neutral.n_vertices}: an expression must be the neutral's mesh moved, the same "
                                 f"vertices in the same order")
        if src.F.shape != neutral.F.shape or not np.array_equal(src.F, neutral.F):
            k = (int(np.flatnonzero((src.F != neutral.F).any(axis=1))[0]) if src.F.shape == neutral.F.shape
                 else None)
            detail = (f"face {k} is {src.F[k].tolist()} against {neutral.F[k].tolist()}" if k is not None else
                      f"{src.n_faces} faces against {neutral.n_faces}")
            raise ModelDataError(f"{where}: its faces differ from those of {neutral_source} ({detail}): an "
                                 f"expression must be the neutral's mesh moved, with the same faces")
        return src.V
    return src  # an array: GenericModel checks its shape and values


def _place_landmarks(landmarks, neutral: Mesh) -> tuple[list, np.ndarray, np.ndarray]:
    """Landmark names and (face, barycentric) on the neutral, from vertices or points near its surface."""
    source = "landmarks"
    if isinstance(landmarks, (str, os.PathLike)):
        source = str(landmarks)
        try:
            landmarks = json.loads(Path(landmarks).read_text())
        except FileNotFoundError:
            raise ModelDataError(f"{source}: no such file (landmarks: a JSON object of name -> vertex index "
                                 f"or [x, y, z])") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelDataError(f"{source}: not readable as JSON ({exc})") from None
    if not isinstance(landmarks, dict) or not len(landmarks):
        raise ModelDataError(f"{source}: expected an object of landmark name -> vertex index or [x, y, z]; got "
                             f"{type(landmarks).__name__}" + ("" if len(landmarks) else " (empty)")
                             + (" (landmark positions need their names: {name: [x, y, z], ...})"
                                if isinstance(landmarks, (list, tuple, np.ndarray)) and len(landmarks) else ""))
    missing = [nm for pair in EYE_CORNERS for nm in pair if nm not in landmarks]
    if missing:
        raise ModelDataError(f"{source}: missing the eye corners {', '.join(missing)} (the four eye corners "
                             f"define w_eye, facexfer's unit of length)")
    n = neutral.n_vertices
    names, faces, bary, points = [], [], [], {}
    for name, value in landmarks.items():
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if not 0 <= value < n:
                raise ModelDataError(f"{source}: landmark {name!r} is vertex {value}, outside the neutral's "
                                     f"{n} vertices (0 to {n - 1})")
            f, b = landmark_at_vertex(neutral, int(value))
            faces.append(f)
            bary.append(b)
        else:
            try:
                point = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                point = None
            if point is None or point.shape != (3,) or not np.isfinite(point).all():
                raise ModelDataError(f"{source}: landmark {name!r} is {value!r}; expected a vertex index of the "
                                     f"neutral or a finite point [x, y, z]")
            points[len(names)] = point
            faces.append(-1)
            bary.append(np.zeros(3))
        names.append(str(name))
    hit = None
    if points:
        from .geometry import closest_points

        idx = sorted(points)
        hit = closest_points(np.array([points[i] for i in idx]), neutral)
        for j, i in enumerate(idx):
            faces[i], bary[i] = int(hit.faces[j]), hit.bary[j]
    placed = _on_surface(neutral.V, neutral.F, np.asarray(faces), np.asarray(bary))
    w = _eye_width(placed, names.index)
    if not w > 0:
        raise ModelDataError(f"{source}: the eye corners coincide ({', '.join(a + ' and ' + b for a, b in EYE_CORNERS)}"
                             f"): they define w_eye, facexfer's unit of length")
    if hit is not None:
        far = [(names[i], hit.distance[j]) for j, i in enumerate(idx) if not hit.distance[j] <= LANDMARK_SNAP * w]
        if far:
            name, d = max(far, key=lambda t: t[1])
            raise ModelDataError(f"{source}: landmark {name!r} lies {d / w:.3g} w_eye from the neutral's surface "
                                 f"(at most {LANDMARK_SNAP} expected: a landmark is a point on the face; is it in the "
                                 f"neutral's frame and unit?)" + (f"; {len(far)} landmarks are that far" if len(far) > 1
                                                                  else ""))
    from scipy.spatial import cKDTree

    same = sorted(cKDTree(placed).query_pairs(1e-6 * w))
    if same:  # a landmark given twice (a copied index): its patch and its partner's would be one
        i, j = same[0]
        raise ModelDataError(f"{source}: landmarks {names[i]!r} and {names[j]!r} are at the same place on the neutral"
                             + (f" ({len(same)} pairs are)" if len(same) > 1 else "") + "; each landmark is a point of "
                             "its own")
    return names, np.array(faces, dtype=np.int64), np.array(bary, dtype=np.float64)


def _check_surface(neutral: Mesh, source: str) -> None:
    """A generic's neutral must be one clean surface: what a scan may carry (split vertices, faces wound the
    other way, separate parts) the generic's own correspondence cannot, since its vertices are the
    expressions' correspondence and every part of it is fitted as skin."""
    from .mesh import connected_parts, fitting_surface

    said = [t.split(":")[0] for t in fitting_surface(neutral)[2]]  # what a scan's fit would tolerate
    # the parts of the faces' vertices (an unused vertex is said above)
    count = len(np.unique(connected_parts(neutral.edges()[0], neutral.n_vertices)[1][np.unique(neutral.F)]))
    if count > 1:
        said.append(f"it is {count} separate parts (eyeballs, teeth, lashes?)")
    if said:
        raise ModelDataError(f"{source}: a generic's neutral must be one clean surface, its skin: {'; '.join(said)}. "
                             f"Weld it and keep the skin alone (Blender: Merge by Distance, Recalculate Outside, "
                             f"Separate by Loose Parts); facexfer ict build does this for the ICT model")

