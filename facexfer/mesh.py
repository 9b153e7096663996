"""The triangle mesh type and the one validator every mesh passes at the API boundary."""

from __future__ import annotations

import weakref

from dataclasses import dataclass, field

import numpy as np

from ._checks import counted, is_count
from .errors import MeshError

__all__ = ["Mesh", "validate_mesh", "weld", "merge_identical", "fitting_surface", "edge_counts", "repeated_corners", "boundary_vertices", "face_normals", "vertex_normals",
           "surface_noise", "smoothed_vertex_normals", "surface_problem", "main_part", "NOISY", "NOISY_RINGS"]

#: :func:`surface_noise` above which a mesh counts as noisy (clean heads, scanned or remeshed, read
#: 0.005-0.031; Gaussian vertex noise of 1% of the eye width 0.057-0.087, of 2% 0.107-0.153: averaging
#: the normals paid off at 2%, not at 1%, docs/method.md).
NOISY = 0.1

#: Rings over which :meth:`Mesh.matching_normals` averages the normals of a noisy mesh.
NOISY_RINGS = 2

#: :func:`surface_problem`: a mesh with more than this share of its edges in one face only is a triangle soup
#: (the benchmark's targets, crops and holes included, have at most 0.036; an unwelded export has 1).
SOUP_EDGES = 0.5
#: ... and has at least this many triangles (fewer are far too few for a face, which the landmark stage says).
SOUP_MIN_FACES = 20
#: ... and one whose main part's normals point this far towards its middle (area-weighted cosine with the
#: direction from its area centroid) is inside out: heads, faces and busts read 0.46-0.76, the same wound the
#: other way -0.76, a flat sheet 0.
INSIDE_OUT = -0.2

# A face whose doubled area is below this fraction of the squared bounding-box
# diagonal has no usable normal or cotangent weights.
_ZERO_AREA_RTOL = 1e-14


def _fail(source: str | None, message: str) -> MeshError:
    return MeshError(f"{source}: {message}" if source else message)


def _asarray(X, what: str, source: str | None) -> np.ndarray:
    try:
        return np.asarray(X)
    except (ValueError, TypeError) as exc:  # ragged nested lists
        raise _fail(source, f"{what} could not be read as a rectangular array: {exc}") from None


def _as_vertices(V, source: str | None) -> np.ndarray:
    arr = _asarray(V, "V", source)
    if arr.dtype.kind not in "fiu":  # rejects bool, complex, object, strings
        raise _fail(source, f"V must be a real numeric array of shape (n, 3); got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _fail(source, f"V must have shape (n, 3); got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _as_faces(F, source: str | None) -> np.ndarray:
    arr = _asarray(F, "F", source)
    if arr.dtype.kind not in "iu":
        raise _fail(source, f"F must be an integer array of shape (m, 3); got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _fail(source, f"F must have shape (m, 3) (triangles); got shape {arr.shape}")
    if arr.dtype.kind == "u" and arr.size and arr.max() > np.iinfo(np.int64).max:  # would wrap to negative
        f = int(np.argmax((arr > np.iinfo(np.int64).max).any(axis=1)))
        raise _fail(source, f"F refers to vertex {int(arr.max())}, beyond any mesh's vertices (indices must be "
                            f"0 or more and less than the vertex count); first at face {f}: {arr[f].tolist()}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _check_indices(V: np.ndarray, F: np.ndarray, source: str | None) -> None:
    if F.min() < 0:
        f = int(np.argmax((F < 0).any(axis=1)))
        raise _fail(source, f"F has negative vertex indices; first at face {f}: {F[f].tolist()}")
    if F.max() >= len(V):
        f = int(np.argmax((F >= len(V)).any(axis=1)))
        raise _fail(source, f"F refers to vertex {int(F.max())} but the mesh has only {len(V)} vertices "
                            f"(indices must be in 0..{len(V) - 1}); first at face {f}: {F[f].tolist()}")


def _degenerate(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masks (m,) of the faces that repeat a vertex, and of those with zero area (to :data:`_ZERO_AREA_RTOL`
    of the bounding box's squared diagonal)."""
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    double_area = np.linalg.norm(face_normals(V, F, normalize=False), axis=1)
    return repeated, double_area <= _ZERO_AREA_RTOL * float(np.sum((V.max(axis=0) - V.min(axis=0)) ** 2))


def _check_degenerate(V: np.ndarray, F: np.ndarray, source: str | None, hint: str = "") -> None:
    repeated, zero = _degenerate(V, F)
    if repeated.any():
        f = int(np.argmax(repeated))
        raise _fail(source, f"{counted(int(repeated.sum()), 'degenerate face repeats', 'degenerate faces repeat')} a vertex; "
                            f"first at face {f}: {F[f].tolist()}{hint}")
    if zero.any():
        f = int(np.argmax(zero))
        raise _fail(source, f"{counted(int(zero.sum()), 'degenerate face has', 'degenerate faces have')} zero area (collinear or coincident "
                            f"corners); first at face {f}: {F[f].tolist()}{hint}")


def edge_counts(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (e, 2) of triangles ``F`` (sorted pairs) and how many faces share each."""
    F = np.asarray(F, dtype=np.int64)
    a = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    b = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(hi.max()) + 1 if len(hi) else 1
    keys, counts = np.unique(lo * n + hi, return_counts=True)  # 1-D keys: much faster than unique(axis=0)
    return np.column_stack([keys // n, keys % n]), counts


def boundary_vertices(F: np.ndarray, n: int, edges=None) -> np.ndarray:
    """Mask (n,) of vertices on an edge that only one face has; ``edges``: :func:`edge_counts` of F, if known."""
    edges, counts = edge_counts(F) if edges is None else edges
    mask = np.zeros(n, dtype=bool)
    mask[edges[counts == 1].ravel()] = True
    return mask


def repeated_corners(F: np.ndarray, n: int) -> np.ndarray:
    """(m,) bool: faces whose corners (in any order) an earlier face of F has; ``n`` vertices."""
    S = np.sort(F, axis=1)
    # one integer per corner set where it fits in 64 bits (much faster than unique rows)
    _, first = (np.unique((S[:, 0] * n + S[:, 1]) * n + S[:, 2], return_index=True) if n < 2_000_000 else
                np.unique(S, axis=0, return_index=True))
    twice = np.ones(len(F), dtype=bool)
    twice[first] = False
    return twice


def _check_manifold_edges(F: np.ndarray, source: str | None, hint: str = "") -> None:
    uniq, counts = edge_counts(F)
    bad = counts > 2
    if bad.any():
        e = uniq[np.argmax(bad)]
        twice = int(repeated_corners(F, int(F.max()) + 1).sum())  # a face given again makes its edges so
        raise _fail(source, f"{counted(int(bad.sum()), 'non-manifold edge is', 'non-manifold edges are')} shared by more than two faces"
                            + (f" ({counted(twice, 'face repeats', 'faces repeat')} another face's corners)" if twice else "")
                            + f"; first: edge ({int(e[0])}, {int(e[1])}) in {int(counts[bad][0])} faces{hint}")


def _unit(X: np.ndarray) -> np.ndarray:
    """Rows of X (k, 3) scaled to unit length; zero rows stay zero."""
    return X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-300)


def face_normals(V, F, normalize: bool = True) -> np.ndarray:
    """Normals (m, 3) of triangles F of vertices V, right-handed; unnormalised ones are 2 x area long."""
    V = np.asarray(V)
    F = np.asarray(F)
    # a coordinate and a corner at a time: gathers of one column, three times as fast as np.cross on the
    # rows, and the same products in the same order (bit for bit np.cross's)
    x, y, z = (np.ascontiguousarray(V[:, i]) for i in range(3))
    f0, f1, f2 = (np.ascontiguousarray(F[:, i]) for i in range(3))
    x0, y0, z0 = x[f0], y[f0], z[f0]
    ax, ay, az = x[f1] - x0, y[f1] - y0, z[f1] - z0
    bx, by, bz = x[f2] - x0, y[f2] - y0, z[f2] - z0
    n = np.empty((len(F), 3), dtype=np.result_type(V.dtype, np.float32))
    n[:, 0] = ay * bz - az * by
    n[:, 1] = az * bx - ax * bz
    n[:, 2] = ax * by - ay * bx
    return _unit(n) if normalize else n


def _area_normals(V, F) -> np.ndarray:
    """Each vertex's sum of its faces' normals, 2 x area long (n, 3)."""
    fn = face_normals(V, F, normalize=False)
    corners = np.asarray(F).T.ravel()  # each face's normal goes to its three corners (bincount: no np.add.at)
    return np.stack([np.bincount(corners, weights=np.tile(fn[:, c], 3), minlength=len(V)) for c in range(3)], axis=1)


def vertex_normals(V, F) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3); zero for vertices in no face."""
    return _unit(_area_normals(V, F))


def _adjacency(F, n: int):
    """Vertex adjacency (n, n), CSR: for each edge of triangles F, how many triangles have it (1 on
    the boundary, 2 inside)."""
    import scipy.sparse as sp

    F = np.asarray(F, dtype=np.int64)
    i = np.concatenate([F[:, 0], F[:, 1], F[:, 2], F[:, 1], F[:, 2], F[:, 0]])
    j = np.concatenate([F[:, 1], F[:, 2], F[:, 0], F[:, 0], F[:, 1], F[:, 2]])
    return sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))  # duplicates summed: the counts


def surface_noise(V, F) -> float:
    """How rough a mesh is at its own resolution, as a fraction of its median edge length.

    Each vertex's height above the mean of its neighbours, along its normal, measures the surface's
    curvature plus its noise. Curvature changes little from one vertex to the next, noise does not,
    so what is left after subtracting the neighbours' mean height is the noise: the median of its
    size over the vertices at least two rings from the boundary reads about ``sigma / edge`` for
    Gaussian vertex noise of standard deviation ``sigma``. It is in edge lengths because that is what
    sets how far the noise turns the normals.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions.
    F : (m, 3) array_like of int
        Triangles (any corner order: the reading does not depend on it).

    Returns
    -------
    float
        The roughness in median edge lengths; 0 when no vertex is two rings from the boundary.
    """
    return _surface_noise(*validate_mesh(V, F, source="surface_noise(V, F)", defects="allow"))


def _surface_noise(V, F) -> float:
    n = len(V)
    A = _adjacency(F, n)
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    inner = np.diff(A.indptr) > 0
    inner[rows[A.data == 1]] = False  # on a boundary edge
    A.data[:] = 1.0
    inner &= (A @ (~inner).astype(float)) == 0  # the boundary's neighbours have one-sided rings
    if not inner.any():
        return 0.0
    degree = np.maximum(np.diff(A.indptr), 1).astype(float)
    height = np.einsum("ij,ij->i", V - (A @ V) / degree[:, None], vertex_normals(V, F))
    rough = np.abs(height - (A @ height) / degree)[inner]
    edge = float(np.median(np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2)))  # inner edges twice
    return float(np.median(rough) / edge) if edge > 0 else 0.0


def surface_problem(V, F) -> str | None:
    """Why (V, F) cannot be a face to fit, or None: its triangles share no vertices, or it is inside out.

    Both pass as valid triangle meshes, and both would give wrong results, not errors: every vertex of a
    triangle soup is on a boundary, where the fit takes no closest points, and every normal test fails on
    a mesh wound inside out. Neither is repaired here (welding would change the vertex order).

    Parameters
    ----------
    V : (n, 3) array_like of float
    F : (m, 3) array_like of int

    Returns
    -------
    str or None
        The problem, said for a user (what is wrong and how to mend it).
    """
    V, F = validate_mesh(V, F, source="surface_problem(V, F)", defects="allow")
    E, counts = edge_counts(F)
    return _surface_problem(V, F, counts, _main_part(V, F, E))


def connected_parts(E: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    """(count, label (n,)) of the connected parts of ``n`` vertices joined by edges ``E`` (e, 2); a vertex in no
    edge is a part of its own."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    return connected_components(sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)), directed=False)


def main_part(V, F, edges=None) -> np.ndarray:
    """Mask (n,) of the vertices that make a scene's face: its largest connected part (by area) and the
    parts near it (eyes, teeth, a torso: within that part's bounding-box diagonal of its box), not a
    stray object far off (a marker, a pedestal left apart) nor an unreferenced vertex.

    Parameters
    ----------
    V : (n, 3) array_like of float
    F : (m, 3) array_like of int
    edges : (e, 2) int array, optional
        :func:`edge_counts` of F, if known.

    Returns
    -------
    (n,) ndarray of bool
    """
    V, F = validate_mesh(V, F, source="main_part(V, F)", defects="allow")
    if edges is not None:
        edges = np.asarray(edges)
        if edges.ndim != 2 or edges.shape[1] != 2 or not np.issubdtype(edges.dtype, np.integer) or \
                (len(edges) and (edges.min() < 0 or edges.max() >= len(V))):
            raise MeshError(f"main_part: edges must be (e, 2) integer vertex indices in 0..{len(V) - 1} "
                            f"(edge_counts(F)[0]); got {edges.dtype} of shape {edges.shape}")
    return _main_part(V, F, edges)


def _main_part(V, F, edges=None) -> np.ndarray:
    E = edge_counts(F)[0] if edges is None else edges
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    count, label = connected_parts(E, len(V))
    if count == 1 or not len(F):
        return used
    area = np.bincount(label[F[:, 0]], weights=np.linalg.norm(face_normals(V, F, normalize=False), axis=1),
                       minlength=count)
    big = label == np.argmax(area)
    lo, hi = V[big].min(axis=0), V[big].max(axis=0)
    gap = np.linalg.norm(np.maximum(lo - V, 0) + np.maximum(V - hi, 0), axis=1)
    near = np.bincount(label, weights=(gap <= np.linalg.norm(hi - lo)).astype(float), minlength=count) > 0
    return used & near[label]


def _surface_problem(V, F, counts, part=None) -> str | None:
    if not len(F):
        return None
    lone = int((counts == 1).sum())
    # a handful of triangles (a single one) is too small to be a face before it is a soup: said further on
    if lone > SOUP_EDGES * len(counts) and len(F) >= SOUP_MIN_FACES:
        return (f"{lone} of its {len(counts)} edges belong to one triangle only: its triangles do not share "
                f"vertices (an unwelded triangle soup, as some exporters write); weld the vertices (merge "
                f"by distance) and export again")
    # outward means away from the area centroid: a face, a head, a bust all point that way; read on the
    # scene's main part, since a floor or a backdrop left in it faces the other way
    F = F[part[F].all(axis=1)] if part is not None else F
    a = face_normals(V, F, normalize=False)  # twice the area long
    centre = V[F].mean(axis=1)
    area = np.linalg.norm(a, axis=1)
    offset = centre - (centre * area[:, None]).sum(axis=0) / max(area.sum(), 1e-300)
    outward = np.einsum("ij,ij->i", a, offset).sum() / max((area * np.linalg.norm(offset, axis=1)).sum(), 1e-300)
    if outward < INSIDE_OUT:
        return ("it is inside out: its faces are wound so that their normals point inwards, towards its "
                "middle; reverse the faces' winding (flip the normals) and export again")
    return None


def smoothed_vertex_normals(V, F, rings: int) -> np.ndarray:
    """Vertex normals averaged over ``rings`` rings of neighbours.

    The area-weighted face normals at each vertex are summed, then summed again over each vertex's
    1-ring (itself included) ``rings`` times, and normalised.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions.
    F : (m, 3) array_like of int
        Triangles.
    rings : int
        At least 0; 0 gives :func:`vertex_normals`.

    Returns
    -------
    (n, 3) ndarray of float64
        Unit normals; zero for vertices in no face.
    """
    import scipy.sparse as sp

    if not is_count(rings, 0):
        raise ValueError(f"rings must be an integer of at least 0; got {rings!r}")
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    vn = _area_normals(V, F)
    if rings > 0:
        A = _adjacency(F, len(V))
        A.data[:] = 1.0
        A = A + sp.identity(len(V), format="csr")
        for _ in range(rings):
            vn = A @ vn
    return _unit(vn)


def fan_triangles(polygons) -> np.ndarray:
    """The triangles (m, 3) of polygon blocks (each (k, c), c >= 3) as fans ``(0, i, i + 1)``, in order."""
    out = [np.stack([P[:, [0, i, i + 1]] for i in range(1, P.shape[1] - 1)], axis=1).reshape(-1, 3)
           for P in polygons]
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def _check_polygons(polygons, F: np.ndarray, n: int) -> tuple:
    blocks = []
    for P in polygons:
        P = np.array(P, dtype=np.int64)  # a copy, frozen below
        if P.ndim != 2 or P.shape[1] < 3 or (P.size and (P.min() < 0 or P.max() >= n)):
            raise MeshError(f"polygons: each block must be (k, c) vertex indices in [0, {n}) with c >= 3; got "
                            f"shape {P.shape}")
        P.flags.writeable = False
        blocks.append(P)
    fans = fan_triangles(blocks)
    if not np.array_equal(fans, F):
        raise MeshError(f"polygons: their fans must be the mesh's {len(F)} triangles in order; they give "
                        f"{len(fans)} other ones")
    return tuple(blocks)


def validate_mesh(V, F, source: str | None = None, defects: str = "refuse", _hint: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Check a triangle mesh and convert it to facexfer's dtypes.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions. Integer or float32 input is converted to float64.
    F : (m, 3) array_like of int
        Triangles as vertex indices into ``V``. Converted to int64.
    source : str, optional
        Name of the input (a file path or argument name), prefixed to messages.
    defects : {"refuse", "allow"}
        ``allow``: degenerate faces and non-manifold edges pass (what real scans carry: a target read from a
        file is fitted without them, :func:`fitting_surface`); ``refuse`` (default): they are errors.

    Returns
    -------
    V : (n, 3) ndarray of float64, C-contiguous
    F : (m, 3) ndarray of int64, C-contiguous

    Raises
    ------
    MeshError
        With a message naming the problem: wrong shape or dtype, no vertices,
        no faces, non-finite coordinates, negative or out-of-range indices,
        degenerate faces (a repeated vertex or zero area), non-manifold edges.
        Nothing is repaired: vertex order is the correspondence.
    """
    V = _as_vertices(V, source)
    F = _as_faces(F, source)
    if len(V) == 0:
        raise _fail(source, "mesh has no vertices (V has shape (0, 3))")
    if len(F) == 0:
        raise _fail(source, "mesh has no faces (F has shape (0, 3)); facexfer needs a triangle surface")
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        v = int(np.argmin(finite))
        raise _fail(source, f"V has {counted(int((~finite).sum()), 'vertex', 'vertices')} with NaN or inf coordinates; "
                            f"first at vertex {v}: {V[v].tolist()}")
    _check_indices(V, F, source)
    if defects == "refuse":
        _check_degenerate(V, F, source, _hint)
        _check_manifold_edges(F, source, _hint)
    elif defects != "allow":
        raise ValueError(f"defects must be 'refuse' or 'allow'; got {defects!r}")
    return V, F


def frozen(*values):
    """Make every array in ``values`` (or in their dicts, lists and tuples) read-only; returns nothing."""
    for value in values:
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
        elif isinstance(value, dict):
            frozen(*value.values())
        elif isinstance(value, (list, tuple)):
            frozen(*value)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A validated triangle mesh.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions (stored as float64, read-only).
    F : (m, 3) array_like of int
        Triangle vertex indices (stored as int64, read-only).
    polygons : sequence of (k_i, c_i) int arrays, optional
        The faces as a file had them (quads, larger polygons), in blocks of equal size, whose fans
        ``(0, i, i + 1)`` are ``F`` in order. :func:`facexfer.read_mesh` keeps them when a file has
        faces other than triangles, and :func:`facexfer.write_mesh` writes them back (OBJ, PLY, OFF), so
        a user's quads stay quads. Everything else works on ``F``.
    appearance : facexfer.appearance.Appearance, optional
        Texture coordinates, normals, colours and materials (read from the file), written with every
        expression (OBJ, glTF).
    tolerant : bool
        Let degenerate faces and non-manifold edges be (a scan as it was read, whose results keep every face
        of the file); the stages fit its :func:`fitting_surface`. Default False: they are refused.
    template : optional
        The file the mesh was read from, for writing the results back in it: an OBJ's
        (:class:`facexfer.obj.ObjTemplate`: each OBJ output is that file with new ``v`` lines), a PLY's
        vertex properties (:class:`facexfer.io.PlyTemplate`), a ``.glb`` (:class:`facexfer.gltf.GltfTemplate`:
        the glTF output is that file with the expressions as its morph targets). Each has ``n_vertices``.

    Notes
    -----
    The arrays are copied and frozen, so a ``Mesh`` never changes after
    construction and derived quantities can be cached on it. Use
    :meth:`with_vertices` for the same topology with new positions.
    """

    V: np.ndarray
    F: np.ndarray
    polygons: tuple | None = field(default=None, repr=False, compare=False)
    appearance: object = field(default=None, repr=False, compare=False)
    template: object = field(default=None, repr=False, compare=False)
    tolerant: bool = field(default=False, repr=False, compare=False)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        V, F = validate_mesh(self.V, self.F, defects="allow" if self.tolerant else "refuse",
                             _hint="; Mesh(V, F, tolerant=True) takes them (as facexfer.read_mesh takes a scan's)")
        # a copy unless validation made one: an array it returned as given, or a view of the caller's (of an
        # ndarray subclass, as trimesh's vertices are) would change with the caller's
        V = V.copy() if V is self.V or not V.flags.owndata else V
        F = F.copy() if F is self.F or not F.flags.owndata else F
        V.flags.writeable = False
        F.flags.writeable = False
        object.__setattr__(self, "V", V)
        object.__setattr__(self, "F", F)
        if self.polygons is not None:
            object.__setattr__(self, "polygons", _check_polygons(self.polygons, F, len(V)))
        if self.appearance is not None:
            self.appearance.check(len(V), len(F))
        if self.template is not None and self.template.n_vertices != len(V):
            raise MeshError(f"template: written for {self.template.n_vertices} vertices; the mesh has {len(V)}")

    def __repr__(self) -> str:
        return f"Mesh(n_vertices={self.n_vertices}, n_faces={self.n_faces})"

    def __setstate__(self, state):
        # pickle and deepcopy give writeable arrays: frozen again, as construction leaves them (its cache holds
        # what was derived from them, so they must not change)
        self.__dict__.update(state)
        frozen(self.V, self.F, self._cache)

    @property
    def n_vertices(self) -> int:
        """How many vertices (rows of ``V``)."""
        return int(self.V.shape[0])

    @property
    def n_faces(self) -> int:
        """How many triangles (rows of ``F``)."""
        return int(self.F.shape[0])

    def with_vertices(self, V) -> "Mesh":
        """The same triangles (and polygons, appearance, template) with new vertex positions ((n, 3), same
        n); the faces are shared, not checked again. A file's own normals (``appearance.normals``) are
        turned as the surface turns (:meth:`facexfer.appearance.Appearance.turned`), so that an
        expression's OBJ or PLY is not lit with the neutral's normals."""
        V = _as_vertices(V, "with_vertices")
        if V.shape != self.V.shape:
            raise MeshError(f"with_vertices: V must have shape {self.V.shape} like the mesh; got {V.shape}")
        if not np.isfinite(V).all():
            raise MeshError(f"with_vertices: V has {counted(int((~np.isfinite(V).all(axis=1)).sum()), 'vertex', 'vertices')} with NaN "
                            f"or inf coordinates")
        V = V.copy()
        V.flags.writeable = False
        appearance = self.appearance
        if appearance is not None and appearance.normals is not None and not np.array_equal(V, self.V):
            appearance = appearance.turned(self.F, self.vertex_normals(), vertex_normals(V, self.F))
        out = object.__new__(Mesh)
        for name, value in (("V", V), ("F", self.F), ("polygons", self.polygons), ("appearance", appearance),
                            ("template", self.template), ("tolerant", self.tolerant), ("_cache", {})):
            object.__setattr__(out, name, value)
        return out

    def face_normals(self) -> np.ndarray:
        """Unit normal of each face, (m, 3), right-handed in the vertex order."""
        if "face_normals" not in self._cache:
            n = face_normals(self.V, self.F)
            n.flags.writeable = False
            self._cache["face_normals"] = n
        return self._cache["face_normals"]

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, (n, 3); zero for unreferenced vertices."""
        if "vertex_normals" not in self._cache:
            vn = vertex_normals(self.V, self.F)
            vn.flags.writeable = False
            self._cache["vertex_normals"] = vn
        return self._cache["vertex_normals"]

    def surface_noise(self) -> float:
        """:func:`surface_noise` of this mesh (cached)."""
        if "surface_noise" not in self._cache:
            self._cache["surface_noise"] = _surface_noise(self.V, self.F)
        return self._cache["surface_noise"]

    def surface_problem(self) -> str | None:
        """:func:`surface_problem` of this mesh (cached)."""
        if "surface_problem" not in self._cache:
            self._cache["surface_problem"] = _surface_problem(self.V, self.F, self.edges()[1], self.main_part())
        return self._cache["surface_problem"]

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`edge_counts` of this mesh: edges (e, 2) and how many faces share each (cached)."""
        if "edges" not in self._cache:
            E, counts = edge_counts(self.F)
            E.flags.writeable = counts.flags.writeable = False
            self._cache["edges"] = (E, counts)
        return self._cache["edges"]

    def main_part(self) -> np.ndarray:
        """:func:`main_part` of this mesh, (n,) bool (cached)."""
        if "main_part" not in self._cache:
            mask = _main_part(self.V, self.F, self.edges()[0])
            mask.flags.writeable = False
            self._cache["main_part"] = mask
        return self._cache["main_part"]

    def boundary_mask(self) -> np.ndarray:
        """:func:`boundary_vertices` of this mesh, (n,) bool (cached)."""
        if "boundary" not in self._cache:
            mask = boundary_vertices(self.F, self.n_vertices, self.edges())
            mask.flags.writeable = False
            self._cache["boundary"] = mask
        return self._cache["boundary"]

    def is_noisy(self) -> bool:
        """Whether :meth:`surface_noise` is above :data:`NOISY`."""
        return self.surface_noise() > NOISY

    def matching_normals(self) -> np.ndarray:
        """The normals the fit compares with, (n, 3): :meth:`vertex_normals`, or on a noisy mesh
        (:meth:`surface_noise` above :data:`NOISY`) the normals averaged over :data:`NOISY_RINGS`
        rings, so that the noise does not turn them (cached)."""
        if "matching_normals" not in self._cache:
            vn = smoothed_vertex_normals(self.V, self.F, NOISY_RINGS) if self.is_noisy() else self.vertex_normals()
            vn.flags.writeable = False
            self._cache["matching_normals"] = vn
        return self._cache["matching_normals"]

    def bounding_box_diagonal(self) -> float:
        """Length of the axis-aligned bounding box diagonal."""
        return float(np.linalg.norm(self.V.max(axis=0) - self.V.min(axis=0)))


def merge_identical(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) at one position merged (equal coordinates, so -0.0 and 0.0 are one): (the distinct points,
    in the order of their first copy; each point's row in them)."""
    P = np.asarray(P)
    if len(P) == 0:
        return P.copy(), np.zeros(0, dtype=np.int64)
    # sorted by x, y, z (stable: a group's first row is its first copy), equal neighbours grouped: the groups
    # of np.unique(axis=0) (-0.0 and 0.0 one position), in half its time (640k points: 0.33 s against 0.64)
    order = np.lexsort((P[:, 2], P[:, 1], P[:, 0]))
    S = P[order]
    starts = np.ones(len(P), dtype=bool)
    starts[1:] = (S[1:] != S[:-1]).any(axis=1)
    first = order[starts]  # each group's first copy, in sorted order
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    index = np.empty(len(P), dtype=np.int64)
    index[order] = rank[np.cumsum(starts) - 1]
    return P[np.sort(first)], index


def weld(mesh: "Mesh") -> tuple["Mesh", np.ndarray | None]:
    """The surface a mesh describes, its vertices at one position merged, for the stages to fit.

    A glTF or an OBJ exported with its vertices split at UV seams, or an unwelded triangle soup, repeats a
    vertex where the surface goes on; fitted as it is, the surface would have cracks there. Vertices at
    one position (:func:`merge_identical`) are merged (the first of each in the mesh's order stands for them, in that
    order); the faces stay as they are, in their order. Nothing of the mesh itself changes: its results
    are carried back to every copy (``welded`` index below), so each copy moves as one.

    Returns
    -------
    welded : Mesh
        The merged mesh (the mesh itself where nothing repeats, or where merging would make a face
        degenerate or an edge non-manifold: then it is fitted as it is).
    index : (n,) ndarray of int64 or None
        Each vertex's vertex in ``welded``; None where nothing was merged.
    """
    points, index = merge_identical(mesh.V)
    if len(points) == mesh.n_vertices:
        return mesh, None
    try:
        welded = Mesh(points, index[mesh.F], tolerant=mesh.tolerant)
    except MeshError:  # a face between copies of one vertex, or an edge that would join more than two faces
        return mesh, None
    return welded, index


def fitting_surface(mesh: "Mesh") -> tuple["Mesh", np.ndarray | None, list]:
    """The surface the stages fit for a mesh as a user gave it, and what was tolerated to make it.

    Vertices at one position are merged (:func:`weld`); faces that repeat a vertex or have no area, and
    faces that repeat an earlier face's corners, are left out; each connected patch is wound one way, the
    way most of its area is (a few faces wound the other way, as exports and scan repairs leave them);
    non-manifold edges stay. The mesh itself is not changed: its results are carried back to every vertex
    it has (``index``), in its order, with all its faces.

    Returns
    -------
    surface : Mesh
        The vertices of the welded mesh with the faces kept (tolerant of non-manifold edges).
    index : (n,) ndarray of int64 or None
        Each vertex's vertex in ``surface`` (:func:`weld`); None where nothing was merged.
    tolerated : list of str
        Each thing done, said for a user; empty for a clean mesh.
    """
    import igl

    if not isinstance(mesh, Mesh):
        raise TypeError(f"fitting_surface: mesh must be a facexfer.Mesh; got {type(mesh).__name__} (for arrays V, F: "
                        f"facexfer.Mesh(V, F, tolerant=True))")
    welded, index = weld(mesh)
    tolerated = []
    if index is not None:
        tolerated.append(f"{counted(mesh.n_vertices - welded.n_vertices, 'vertex repeats', 'vertices repeat')} another's position (split at UV "
                         f"seams, or an unwelded export): fitted as one, each copy moves with it")
    V, F = welded.V, welded.F
    repeated, zero = _degenerate(V, F)
    zero &= ~repeated
    n = len(V)
    twice = repeated_corners(F, n) & ~(repeated | zero)
    keep = ~(repeated | zero | twice)
    for count, one, many, what in ((repeated.sum(), "repeats", "repeat", "a vertex"),
                                   (zero.sum(), "has", "have", "no area (collinear corners)"),
                                   (twice.sum(), "repeats", "repeat", "another face's corners (a duplicated face)")):
        if count:
            tolerated.append(f"{counted(int(count), 'face ' + one, 'faces ' + many)} {what}: left out of the fit, "
                             f"kept in the outputs")
    if not keep.any():
        return welded, index, tolerated  # nothing to fit: the stages refuse it with their reason
    F = np.ascontiguousarray(F[keep])
    directed = np.concatenate([F[:, 0] * n + F[:, 1], F[:, 1] * n + F[:, 2], F[:, 2] * n + F[:, 0]])
    directed.sort()  # numpy's unique (hashed) takes 4.8 s on a million-face scan's edges, the sort 0.07 s
    if not (directed[1:] == directed[:-1]).any():  # no edge run twice the same way: wound one way throughout
        oriented, patch = F, None
    else:
        oriented, patch = igl.bfs_orient(F)
    against = ~_same_winding(oriented, F)
    if against.any():
        # bfs_orient winds each patch as its first face is: keep the winding most of each patch's area has
        a = np.linalg.norm(face_normals(V, F, normalize=False), axis=1)
        share = np.bincount(patch, weights=a * against, minlength=patch.max() + 1)
        total = np.bincount(patch, weights=a, minlength=patch.max() + 1)
        turn = (share > 0.5 * total)[patch]
        oriented = np.where(turn[:, None], oriented[:, ::-1], oriented)
        against = ~_same_winding(oriented, F)
    if against.any():
        tolerated.append(f"{counted(int(against.sum()), 'face is', 'faces are')} wound against their neighbours: fitted turned, kept "
                         f"as they are in the outputs")
        F = np.ascontiguousarray(oriented)
    counts = edge_counts(F)[1]
    if (counts > 2).any():
        tolerated.append(f"{counted(int((counts > 2).sum()), 'non-manifold edge')} (shared by more than two faces): fitted "
                         f"as they are")
    unused = int((np.bincount(F.ravel(), minlength=len(V)) == 0).sum())  # unreferenced, or in faces left out
    if unused:
        tolerated.append(f"{counted(unused, 'vertex is', 'vertices are')} in no face that is fitted: each moves with the surface nearest it")
    if keep.all() and not against.any():
        return welded, index, tolerated
    return Mesh(V, F, tolerant=True), index, tolerated


def _same_winding(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per face: triangles A and B (same corners) go round the same way."""
    return np.all(np.roll(A, 1, axis=1) == B, axis=1) | np.all(np.roll(A, 2, axis=1) == B, axis=1) | \
        np.all(A == B, axis=1)


class _LastMeshMemo:
    """``build(mesh)``, kept for the most recent mesh (by identity, held weakly).

    The pipeline's stages query one target many times (both landmark passes, the template fit, the fit
    and the refit); their search trees are built once this way, without keeping old targets alive.
    """

    def __init__(self, build):
        self.build, self._ref, self._value = build, None, None

    def __call__(self, mesh):
        if self._ref is None or self._ref() is not mesh:
            self._value, self._ref = self.build(mesh), weakref.ref(mesh)
        return self._value
