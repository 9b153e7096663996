"""Stage 2: the elastic deformable model. Fit the generic onto the individual; dense correspondence.

The paper's equations (1)-(5): the generic, first aligned to the landmarks by
a similarity, is displaced by ``d`` minimising

    ks * stretch(d) + kb * bend(d) + km * landmarks(d) + kc * closest points(d)

over an annealing schedule that starts stiff and ends close to the surface.
Normal equations ``(ks K + kb L M^-1 L + km B'B + kc C) d = b`` are solved
with CHOLMOD: one symbolic analysis for the whole fit (every term is written
on one fixed sparsity pattern), a numeric refactorisation per step, x, y and z
as three right-hand-side columns.

What makes it robust, and where it departs from the paper (docs/method.md
has the numbers):

- **Units.** Everything is solved in coordinates centred on the landmarks and
  divided by the target's eye width, with area-weighted data terms, so a
  weight means the same in mm, cm or m and at any resolution.
- **Anchored smoothness.** Stretch and bend act on the displacement from the
  aligned generic (not from the previous step), so the generic's own shape is
  what resists, all the way through.
- **Many updates, from very stiff.** The correspondence along the surface is
  decided in the stiff steps and converges slowly there, so the default makes
  20 steps starting a hundred times stiffer than before, with four
  over-relaxed closest-point updates per step on a coarse generic.
- **Symmetric closest points (optional).** Besides each generic vertex pulled
  to its closest target point, sampled target vertices can pull their closest
  point on the fitted model (``kc_back``; off by default: measured no better).
- **Closest points that see the shape (coarse steps).** In the stiff steps a
  vertex's target point is chosen by distance and normal agreement together
  (the exact closest point, or the target vertex nearest in position and
  normal, whichever agrees better), so curved parts (temples, the sides of the
  head) slide less along the surface.
- **Rejection.** A pair is dropped when normals differ by more than 60
  degrees, when it is farther than a distance that tightens over the
  schedule, or when it touches a boundary of either mesh (holes, crops, the
  neck cut). Where the target has no data the generic keeps its smooth shape.
- **Openings onto openings.** The generic's eye and mouth loops are paired with
  the target's boundary edges (where the target has openings there), so the lid
  and lip margins land on the individual's own.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ._checks import is_count, is_positive
from .errors import MeshError
from .generic import GenericModel, landmark_at_vertex
from .geometry import (Similarity, barycentric, closest_on_segments, closest_on_triangles,
                       closest_points, fit_similarity, interpolate, onto_vertex_planes, sample_points)
from .mesh import Mesh, _LastMeshMemo, _unit, boundary_vertices, face_normals, validate_mesh, vertex_normals
from .solver import CholeskySolver, supernodal_pays

__all__ = ["Schedule", "FitResult", "Correspondence", "fit", "release_landmarks", "DeformableModel", "correspond",
           "coarse_generic", "Openings", "openings", "missing_openings", "uneven_stretch", "MAX_UNEVEN_STRETCH"]

_COS_60 = 0.5

#: Dense correspondence: how much a normal disagreement weighs against distance (see :func:`correspond`).
#: A 60 degree difference costs as much as 0.022 w_eye of distance.
NORMAL_WEIGHT = 1e-3

#: The default schedule's weight of normal agreement in choosing the coarse steps' pairs (Schedule).
COARSE_NORMAL_WEIGHT = 0.1

#: Squared normal difference (about 4 degrees) below which the closest point is kept without a search.
_NORMAL_LOOK = (2 * np.sin(np.radians(2.0))) ** 2

#: Openings (eyes, mouth) are the generic's boundary loops shorter than this, in w_eye (the ICT skin's eye
#: loops measure 2.4 and its mouth 3.9; the outer cut around the neck 25).
OPENING_PERIMETER = 8.0
#: Weight of an opening's boundary pairs, as a multiple of a closest-point pair of the same Voronoi area.
OPENING_WEIGHT = 16.0
#: An opening vertex pairs with a target boundary edge only if their directions differ by less than this.
_COS_45 = np.cos(np.radians(45.0))


#: A fit's system of at least this many vertices is factored supernodal where CHOLMOD has a fast BLAS
#: (:func:`facexfer.solver.supernodal_pays`). Inside the pipeline (OpenBLAS, one thread) the full 11,248-vertex ICT
#: skin's 2-ring bending system factors in 46 ms instead of 72. The landmark stage's 2,032-vertex one stays
#: simplicial: its 10 factorisations and 60 solves a head took 68 and 26 ms simplicial, 72 and 35 supernodal
#: (supernodal solves cost more), and the 1,025-vertex coarse model's factors in 2.0 ms instead of 2.5.
SUPERNODAL_FROM = 5000
#: The per-step weights of a :class:`Schedule`.
_WEIGHTS = ("ks", "kb", "km", "kc", "kc_back", "max_distance")
#: A coarse generic needs enough triangles to keep the face's shape (the default uses 2,000).
MIN_COARSE_FACES = 100


@dataclass(frozen=True)
class Schedule:
    """Weights of each annealing step (arrays of equal length).

    Lengths are in units of the target's eye width and the data terms are area
    weighted (see the module docstring), so the numbers do not depend on the
    input's unit or resolution.

    Attributes
    ----------
    ks, kb, km, kc : arrays
        Stretch, bend, landmark and closest-point weights per step.
    kc_back : array
        Weight of the target-to-model closest points (0 turns them off).
    max_distance : array
        Pairs farther apart than this (in w_eye) are dropped.
    iterations : int
        Closest-point updates per step.
    coarse_iterations : int, optional
        Closest-point updates per coarse step (default: ``iterations``).
    relaxation : float
        Over-relaxation of the updates after a step's first (1: none). Below 2, so that a part
        of the model that is already where the update puts it does not oscillate.
    coarse_steps : int
        How many of the first steps run on the generic decimated to ``coarse_faces`` triangles
        (:func:`coarse_generic`); their displacement is carried to the full generic for the rest.
        The early steps are stiff, so a coarse model resolves them as well, at a fraction of the cost.
    coarse_faces : int
        Triangle count of that coarse generic.
    approximate : bool
        Approximate closest points (nearest target vertex and its tangent plane) instead of exact ones.
    coarse_normal_weight : float
        In the coarse steps, choose each vertex's target point by position and normal together,
        ``(distance / w_eye)^2 + coarse_normal_weight * |normal difference|^2`` (see
        :meth:`DeformableModel.forward_pairs`), instead of the plain closest point; 0 turns it off. On a
        curved surface the normals tell along-the-surface positions apart where the distance cannot.
    opening_weight : float
        Weight of the pairs that put the generic's openings (eye and mouth loops) on the target's
        boundary edges, as a multiple of an ordinary pair's (0 turns them off; see :func:`openings`).
    coarse_openings : bool
        Pair the openings in the coarse steps too. The coarse generic's loops have 5-8 vertices, chords
        that cut across the lids, so they do not lie on the generic's boundary: a fit of the generic onto
        itself would no longer be exact, and on the main fit they made the eyes worse (docs/method.md).
    reuse_factor : bool
        Within a step, updates after the first keep its accepted pairs and factorisation (see
        :meth:`DeformableModel.solve_step`).
    """

    ks: tuple
    kb: tuple
    km: tuple
    kc: tuple
    kc_back: tuple
    max_distance: tuple
    iterations: int = 1
    coarse_iterations: int | None = None
    relaxation: float = 1.0
    coarse_steps: int = 0
    coarse_faces: int = 4000
    approximate: bool = False
    coarse_normal_weight: float = 0.0
    opening_weight: float = OPENING_WEIGHT
    coarse_openings: bool = False
    reuse_factor: bool = False

    def __post_init__(self):
        for f in _WEIGHTS:
            values = getattr(self, f)
            if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
                raise ValueError(f"Schedule.{f} must be a sequence, one value per step; got {values!r}")
            try:
                values = tuple(float(v) for v in values)
            except (TypeError, ValueError):
                raise ValueError(f"Schedule.{f} must hold numbers; got {getattr(self, f)!r}") from None
            if not all(np.isfinite(values)) or min(values, default=0.0) < 0:
                raise ValueError(f"Schedule.{f} must be finite and at least 0 at every step; got {values}")
            object.__setattr__(self, f, values)  # frozen: the checked values, as plain floats
        lengths = {len(getattr(self, f)) for f in _WEIGHTS}
        if len(lengths) != 1:
            raise ValueError(f"Schedule arrays must have one length; got lengths {sorted(lengths)}")
        if not len(self.ks):
            raise ValueError("a Schedule needs at least one step; got none")
        if min(self.max_distance) <= 0:
            raise ValueError(f"Schedule.max_distance must be above 0 at every step (w_eye); got {self.max_distance}")
        for f, least in (("iterations", 1), ("coarse_faces", MIN_COARSE_FACES)):
            value = getattr(self, f)
            if not is_count(value, least):
                raise ValueError(f"Schedule.{f} must be an integer of at least {least}; got {value!r}")
        if self.coarse_iterations is not None and not is_count(self.coarse_iterations, 1):
            raise ValueError(f"Schedule.coarse_iterations must be None or an integer of at least 1; got "
                             f"{self.coarse_iterations!r}")
        if not 0 <= self.coarse_steps <= len(self.ks):
            raise ValueError(f"coarse_steps must be between 0 and the {len(self.ks)} steps; got {self.coarse_steps}")
        if not 0 < self.relaxation < 2:
            raise ValueError(f"relaxation must be in (0, 2); got {self.relaxation}")
        if not self.coarse_normal_weight >= 0:
            raise ValueError(f"coarse_normal_weight must be at least 0; got {self.coarse_normal_weight}")
        if not self.opening_weight >= 0:
            raise ValueError(f"opening_weight must be at least 0; got {self.opening_weight}")

    def __len__(self):
        return len(self.ks)

    def tail(self, steps: int) -> "Schedule":
        """The last ``steps`` steps, all at full resolution: to continue a fit from where it ended
        (``fit(..., initial=...)``), as the pipeline's refit after the refinement pass does."""
        if not (is_count(steps, 1) and steps <= len(self)):
            raise ValueError(f"tail needs an integer between 1 and {len(self)} steps; got {steps!r}")
        cut = {f: getattr(self, f)[-steps:] for f in _WEIGHTS}
        return replace(self, **cut, coarse_steps=0)

    @classmethod
    def paper(cls, steps: int = 10) -> "Schedule":
        """The paper's schedule, linear over 10 solves: ks 1 to 1e-3, kb 1e-9 to 1e-12, km 100 to 1000,
        kc 0 to 3000; one-sided closest points, no distance tightening beyond 1 w_eye, no opening pairs."""
        if not is_count(steps, 1):
            raise ValueError(f"Schedule.paper needs an integer number of steps of at least 1; got {steps!r}")
        return cls(ks=tuple(np.linspace(1.0, 1e-3, steps)), kb=tuple(np.linspace(1e-9, 1e-12, steps)),
                   km=tuple(np.linspace(100.0, 1000.0, steps)), kc=tuple(np.linspace(0.0, 3000.0, steps)),
                   kc_back=(0.0,) * steps, max_distance=(1.0,) * steps, opening_weight=0.0)

    @classmethod
    def default(cls) -> "Schedule":
        """facexfer's default, chosen by measurement on the benchmark (docs/method.md): 20 steps,
        bending-dominated and starting very stiff (kb 1000 to 0.1, ks 1 to 0.01, geometric), landmarks
        100 to 1000 and closest points 0 to 3000 (linear), pairs beyond 1 to 0.08 w_eye dropped,
        one-sided exact closest points, the generic's openings paired with the target's boundary edges
        (weight 16, in the last step); the first 19 steps on the generic decimated to 2,000 triangles,
        with four over-relaxed closest-point updates each (one factorisation per step), their pairs
        chosen by position and normal (weight 0.1)."""
        steps = 20
        return cls(ks=tuple(np.geomspace(1.0, 0.01, steps)), kb=tuple(np.geomspace(1000.0, 0.1, steps)),
                   km=tuple(np.linspace(100.0, 1000.0, steps)), kc=tuple(np.linspace(0.0, 3000.0, steps)),
                   kc_back=(0.0,) * steps, max_distance=tuple(np.geomspace(1.0, 0.08, steps)), iterations=1,
                   coarse_iterations=4, relaxation=1.8, coarse_steps=steps - 1, coarse_faces=2000,
                   reuse_factor=True, coarse_normal_weight=COARSE_NORMAL_WEIGHT)


@dataclass
class Correspondence:
    """Where each target vertex lies on the fitted generic.

    Attributes
    ----------
    faces : (n_target,) int64
        Fitted-generic triangle of the closest point.
    bary : (n_target, 3) float64
        Barycentric coordinates in that triangle.
    covered : (n_target,) bool
        False where that point is beyond the bound or fails the 60 degree normal test.
    distance : (n_target,) float64
        Distance to that point, in target units.
    """

    faces: np.ndarray
    bary: np.ndarray
    covered: np.ndarray
    distance: np.ndarray


@dataclass
class FitResult:
    """The fitted generic and how it got there.

    Attributes
    ----------
    mesh : Mesh
        The generic's topology in the target's shape and frame.
    alignment : Similarity
        The landmark similarity that started the fit (generic -> target).
    steps : list of dict
        Per annealing step: ``V`` (n, 3) positions in the target frame and the weights used.
    w_eye : float
        The target's eye width from the landmarks, in target units.
    """

    mesh: Mesh
    alignment: Similarity
    steps: list = field(default_factory=list)
    w_eye: float = 1.0

    def __repr__(self) -> str:  # not every step's positions
        return f"FitResult({self.mesh!r}, {len(self.steps)} steps, w_eye={self.w_eye:.6g})"


@dataclass(frozen=True)
class Openings:
    """The vertices of a mesh's openings (boundary loops shorter than a bound), in loop order.

    Attributes
    ----------
    vertices : (p,) int64
        Every opening vertex.
    prev, next : (p,) int64
        Its neighbours along its loop (for the loop's direction there).
    loop : (p,) int64
        Which opening it belongs to (0, 1, ... in the order the loops were found).
    """

    vertices: np.ndarray
    prev: np.ndarray
    next: np.ndarray
    loop: np.ndarray

    def __len__(self):
        return len(self.vertices)


_NO_OPENINGS = Openings(*(np.zeros(0, dtype=np.int64),) * 4)


def openings(V, F, w_eye: float, max_perimeter: float = OPENING_PERIMETER) -> Openings:
    """The boundary loops of (V, F) shorter than ``max_perimeter`` w_eye: a face's eye and mouth openings.

    The generic's openings are paired with the target's boundary edges during the fit, so that an
    individual's eye and mouth openings (scans and game heads often have them) pull the generic's lid and
    lip margins onto their own, where the expressions move most. The outer cut (neck, crop) is much
    longer and is left out: where a crop ends says nothing about the correspondence.
    """
    import igl

    if not is_positive(w_eye):
        raise ValueError(f"w_eye must be a finite number above 0 (the mesh's eye width); got {w_eye!r}")
    if not is_positive(max_perimeter):
        raise ValueError(f"max_perimeter must be a finite number above 0 (w_eye); got {max_perimeter!r}")
    V, F = validate_mesh(V, F, source="openings(V, F)", defects="allow")
    keep, prev, nxt = [], [], []
    for loop in igl.boundary_loop_all(F) if len(F) else []:
        loop = np.asarray(loop, dtype=np.int64)
        P = V[loop]
        if len(loop) >= 3 and np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1).sum() < max_perimeter * w_eye:
            keep.append(loop)
            prev.append(np.roll(loop, 1))
            nxt.append(np.roll(loop, -1))
    if not keep:
        return _NO_OPENINGS
    return Openings(np.concatenate(keep), np.concatenate(prev), np.concatenate(nxt),
                    np.repeat(np.arange(len(keep)), [len(k) for k in keep]))


def _landmark_matrix(generic: GenericModel) -> sp.csr_matrix:
    k = len(generic.landmark_names)
    cols = generic.neutral.F[generic.landmark_faces]
    return sp.csr_matrix((generic.landmark_bary.ravel(), (np.repeat(np.arange(k), 3), cols.ravel())),
                         shape=(k, generic.neutral.n_vertices))


class _Pattern:
    """A fixed sparsity pattern; any term whose entries lie inside it maps onto its data array."""

    def __init__(self, A: sp.csc_matrix):
        A = sp.csc_matrix(A)
        A.sum_duplicates()
        A.sort_indices()
        self.n = A.shape[0]
        self.indptr, self.indices = A.indptr, A.indices
        cols = np.repeat(np.arange(self.n), np.diff(A.indptr))
        self.keys = cols.astype(np.int64) * self.n + A.indices

    def values(self, rows, cols, vals) -> np.ndarray:
        keys = np.asarray(cols, dtype=np.int64) * self.n + np.asarray(rows, dtype=np.int64)
        slot = np.searchsorted(self.keys, keys)
        data = np.zeros(len(self.keys))
        np.add.at(data, slot, vals)
        return data

    def matrix(self, data) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    @staticmethod
    def coo(A):
        A = sp.coo_matrix(A)
        return A.row, A.col, A.data


class _Operators:
    """The generic's fit operators, built once per generic and shared by every fit onto any target.

    The cotangent Laplacian is invariant under a similarity and the Voronoi areas scale with its scale
    squared, so both are computed on the neutral and rescaled per fit; the sparsity pattern (and so
    CHOLMOD's symbolic analysis) is the same for every fit.
    """

    def __init__(self, generic: GenericModel, bending: bool):
        import igl

        V, F = generic.neutral.V, generic.neutral.F
        L = igl.cotmatrix(V, F)
        self.area = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI).diagonal().copy()
        K_stretch = (-L).tocsc()
        K_bend = (L.T @ sp.diags(1.0 / self.area) @ L).tocsc()
        self.B = _landmark_matrix(generic)
        # bending couples 2-rings: a denser pattern, about 7x the factorisation time of the 1-ring one
        n = len(V)
        self.pattern = _Pattern(((abs(K_bend) if bending else 0) + abs(K_stretch) + sp.identity(n)).tocsc())
        self.stretch = self.pattern.values(*_Pattern.coo(K_stretch))
        self.bend = self.pattern.values(*_Pattern.coo(K_bend)) if bending else 0.0
        self.landmark = self.pattern.values(*_Pattern.coo((self.B.T @ self.B).tocsc()))
        self.boundary = boundary_vertices(F, n)
        self.openings = _generic_openings(generic)
        self.solvers = {}  # (backend, mode) -> CholeskySolver, analysed once


_OPERATORS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _generic_openings(generic: GenericModel) -> Openings:
    """The generic's :func:`openings`, found once per generic (the fit's operators and
    :func:`missing_openings` share them)."""
    memo = _OPERATORS.setdefault(generic, {})
    if "deform/openings" not in memo:
        memo["deform/openings"] = openings(generic.neutral.V, generic.neutral.F, generic.w_eye)
    return memo["deform/openings"]


def _operators(generic: GenericModel, bending: bool) -> _Operators:
    ops = _OPERATORS.setdefault(generic, {})
    if bending not in ops:
        ops[bending] = _Operators(generic, bending)
    return ops[bending]


class _TargetIndex:
    """What every fit onto one target needs of it, in the target's own frame: AABB tree, normals, boundary."""

    def __init__(self, target: Mesh):
        import igl

        self.V, self.F = target.V, target.F
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        self.edges = target.edges()
        self.boundary = target.boundary_mask()
        self.vertex_normals = target.matching_normals()  # averaged further on a noisy target
        # a noisy target's 60 degree test of exact closest points: the averaged normals of the face's corners
        self.face_normals = (_unit(self.vertex_normals[self.F].sum(axis=1)) if target.is_noisy()
                             else face_normals(self.V, self.F))
        self._area = self._kd = self._segments = None
        self._kd6 = (None, None)
        self._near_boundary = None

    def nearest_plane(self, P):
        """Approximate closest points: nearest vertex (k-d tree), projected on its tangent plane.

        About ten times cheaper than the exact AABB query and within a fraction of an edge of it:
        what the many closest-point updates of the landmark stage's template fit need.
        Returns (squared distance, nearest vertex, point).
        """
        if self._kd is None:
            from scipy.spatial import cKDTree

            self._kd = cKDTree(self.V)
        _, v = self._kd.query(P)
        C = onto_vertex_planes(P, self.V, self.vertex_normals, v)
        return np.einsum("ij,ij->i", P - C, P - C), v, C

    def nearest_by_normal(self, P, N, scale):
        """Target vertices nearest to points P with unit normals N in position and normal together,
        ``|p - v|^2 + scale^2 |n - n_v|^2``, each point then projected onto its vertex's tangent plane.
        Returns (nearest vertex, point). One k-d tree (6-D) is kept for the last ``scale``."""
        if self._kd6[0] != scale:
            from scipy.spatial import cKDTree

            self._kd6 = (scale, cKDTree(np.hstack([self.V, scale * self.vertex_normals])))
        _, v = self._kd6[1].query(np.hstack([P, scale * N]), eps=0.5)
        return v, onto_vertex_planes(P, self.V, self.vertex_normals, v)

    def boundary_segments(self):
        """The target's boundary edges: (start points, end points, normals, k-d tree of midpoints),
        or None for a closed target."""
        if self._segments is None:
            from scipy.spatial import cKDTree

            edges, counts = self.edges
            E = edges[counts == 1]
            A, B = self.V[E[:, 0]], self.V[E[:, 1]]
            # an edge's normal from both its ends: one end's would depend on which the vertex order lists first
            N = _unit(self.vertex_normals[E[:, 0]] + self.vertex_normals[E[:, 1]])
            self._segments = (A, B, N, cKDTree(0.5 * (A + B))) if len(E) else ()
        return self._segments or None

    @property
    def near_boundary(self):
        """(n,) bool: boundary vertices and the vertices of their triangles."""
        if self._near_boundary is None:
            near = np.zeros(len(self.V), dtype=bool)
            near[self.F[self.boundary[self.F].any(axis=1)].ravel()] = True
            self._near_boundary = near
        return self._near_boundary

    @property
    def area(self):
        import igl

        if self._area is None:
            self._area = igl.massmatrix(self.V, self.F, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
        return self._area


_target_index = _LastMeshMemo(_TargetIndex)  # template fit, fit, refit and snapping share one tree


def coarse_generic(generic: GenericModel, faces: int = 4000) -> tuple[GenericModel, sp.csr_matrix]:
    """The generic decimated to about ``faces`` triangles, and the map that carries it back.

    The neutral is decimated with libigl's ``qslim``, every coarse vertex is projected onto the
    neutral and the nearest free coarse vertex to each landmark is moved onto it (the coarse model's
    landmarks sit on those vertices). Returns the coarse model (no expressions) and a sparse
    (n, n_coarse) matrix ``P``
    whose rows are the barycentric coordinates of each full-resolution vertex's closest point on
    the coarse neutral, so that ``P @ D`` carries a coarse displacement ``D`` to the full generic.
    Computed once per generic and kept in its ``cache`` (saved with it).
    """
    import igl

    key = f"deform/coarse_f{int(faces)}"
    if key + "/V" not in generic.cache:
        V, F = generic.neutral.V, generic.neutral.F
        U, G, *_ = igl.qslim(np.asfortranarray(V), np.asfortranarray(F.astype(np.int32)), int(faces))
        G = np.ascontiguousarray(G, dtype=np.int64)
        # every coarse vertex on the generic's surface, and one exactly at each landmark: then a target
        # that is the generic (or a similarity of it) leaves the coarse steps nothing to do, exactly
        U = closest_points(U, generic.neutral).points
        P = generic.landmark_positions()
        free = np.ones(len(U), dtype=bool)
        at = np.empty(len(P), dtype=np.int64)
        for k in range(len(P)):
            near = np.argsort(np.linalg.norm(U - P[k], axis=1))
            at[k] = near[free[near]][0]
            free[at[k]] = False
            U[at[k]] = P[k]
        coarse = Mesh(U, G)
        hit = closest_points(V, coarse)
        lm = [landmark_at_vertex(coarse, int(v)) for v in at]
        generic.cache.update({key + "/V": coarse.V, key + "/F": coarse.F, key + "/map_faces": hit.faces,
                              key + "/map_bary": hit.bary,
                              key + "/landmark_faces": np.array([f for f, _ in lm], dtype=np.int64),
                              key + "/landmark_bary": np.array([b for _, b in lm])})
    memo = _OPERATORS.setdefault(generic, {})
    if key not in memo:
        c = generic.cache
        coarse = Mesh(c[key + "/V"], c[key + "/F"])
        model = GenericModel(coarse, {}, generic.landmark_names, c[key + "/landmark_faces"],
                             c[key + "/landmark_bary"], metadata={"coarse_of": generic.metadata.get("source", "")})
        n = generic.neutral.n_vertices
        cols = coarse.F[c[key + "/map_faces"]]
        P = sp.csr_matrix((c[key + "/map_bary"].ravel(), (np.repeat(np.arange(n), 3), cols.ravel())),
                          shape=(n, coarse.n_vertices))
        memo[key] = (model, P)
    return memo[key]


class DeformableModel:
    """The generic prepared for fitting onto one target: operators in the target's normalised frame.

    Parameters
    ----------
    generic : GenericModel
    target : Mesh
    landmarks : (k, 3) array_like
        Landmark positions on the target, in the generic's landmark order.
    backend : str
        Solver backend.
    alignment : Similarity, optional
        The generic -> target similarity to start from (default: the landmarks' similarity).
    frame : (origin, w_eye), optional
        The normalised frame (default: landmark centroid, target eye width).
    approximate : bool
        Closest points by nearest vertex and its tangent plane instead of the exact query.
    opening_weight : float
        Weight of the opening pairs (see :class:`Schedule`); 0 leaves the generic's openings unpaired.
    normal_weight : float
        Weight of normal agreement in choosing the closest points (``Schedule.coarse_normal_weight``);
        0 gives plain closest points.
    rest_normals : (n, 3) array_like, optional
        With ``normal_weight``: the unit normal each vertex should find on the target when the model is
        at rest (generic frame; default: the model's own vertex normals). The coarse generic's come from
        the full generic's surface under it.
    """

    def __init__(self, generic: GenericModel, target: Mesh, landmarks=None, backend: str = "auto",
                 max_back_samples: int = 20000, bending: bool = True, alignment: Similarity | None = None,
                 frame: tuple | None = None, approximate: bool = False, opening_weight: float = 0.0,
                 normal_weight: float = 0.0, rest_normals=None):
        self.generic, self.target = generic, target
        if landmarks is not None:
            P = generic.check_landmarks(landmarks)
            self.alignment = fit_similarity(generic.landmark_positions(), P) if alignment is None else alignment
            w_eye = generic.eye_width(P)
        elif alignment is not None:  # no landmarks (the landmark stage's template fit)
            self.alignment = alignment
            P = alignment.apply(generic.landmark_positions())
            w_eye = alignment.s * generic.w_eye
        else:
            raise ValueError("fit needs landmarks or an alignment")
        # normalised frame: landmark centroid at the origin, target eye width = 1
        self.origin, self.w_eye = frame if frame is not None else (P.mean(axis=0), w_eye)
        self.landmarks = (P - self.origin) / self.w_eye
        self.F = generic.neutral.F
        self.V0 = (self.alignment.apply(generic.neutral.V) - self.origin) / self.w_eye
        self.backend = backend
        ops = self.ops = _operators(generic, bending)
        c2 = (self.alignment.s / self.w_eye) ** 2  # the normalised frame's scale of the neutral, squared
        self.area = ops.area * c2
        self.openings = ops.openings if opening_weight > 0 else _NO_OPENINGS
        self.area[self.openings.vertices] *= opening_weight
        self._fixed = (ops.stretch, ops.bend / c2, ops.landmark)
        self.B, self.pattern, self.generic_boundary = ops.B, ops.pattern, ops.boundary
        self.index = _target_index(target)
        self.max_back_samples = max_back_samples
        self._back = None
        self.approximate = approximate
        self.normal_weight = normal_weight
        self._chosen = None  # the pairs by normal: each vertex's chosen target vertex, or -1 (exact point)
        if normal_weight > 0:
            own = vertex_normals(self.V0, self.F)
            rest = own if rest_normals is None else np.asarray(rest_normals, dtype=np.float64) @ self.alignment.R.T
            self._rest_normals = (own, rest)
        self._ok = None

    # -- correspondences -------------------------------------------------
    def forward_pairs(self, X, max_distance, reuse: bool = False):
        """Each model vertex -> closest target point; (valid mask, points), in the normalised frame.

        ``reuse`` (the later updates of a step, which keep its first update's accepted pairs) also keeps
        the kind of point the pairs by normal chose: a vertex's tangent plane or the exact closest point.
        """
        t = self.index
        n_model = vertex_normals(X, self.F)
        P = self.to_target_frame(X)
        if self.normal_weight > 0:
            sqd, ok, C = self._pairs_by_normal(P, n_model, reuse)
        elif self.approximate:
            sqd, v, C = t.nearest_plane(P)
            ok = np.einsum("ij,ij->i", n_model, t.vertex_normals[v]) > _COS_60
            ok &= ~t.boundary[v]
        else:
            sqd, faces, C = t.tree.squared_distance(t.V, t.F, P)
            ok = np.einsum("ij,ij->i", n_model, t.face_normals[faces]) > _COS_60
            ok &= ~t.boundary[t.F[faces]].any(axis=1)
        ok &= np.sqrt(sqd) <= max_distance * self.w_eye
        ok &= ~self.generic_boundary
        if len(self.openings):
            self._opening_pairs(X, n_model, max_distance, ok, C)
        return ok, (C - self.origin) / self.w_eye

    def _pairs_by_normal(self, P, n_model, reuse: bool = False):
        """Target points for P (target frame) chosen by position and normal: (squared distance, normals
        agree and off the boundary, points).

        The normal each vertex looks for is its rest normal turned as its own normal has turned since
        rest. Two candidates: the exact closest point (the target's vertex normals interpolated there)
        and the target vertex nearest in position and normal together, projected onto its tangent
        plane; the one of lower ``(distance / w_eye)^2 + normal_weight * |normal difference|^2`` wins.
        At rest on a target that is the generic the exact point costs nothing, so the fit stays exact.
        The vertex is searched for only where the exact point's normal is more than 4 degrees off and
        away from the target's boundary, and it must not touch a boundary triangle; with ``approximate``
        the vertex candidate alone is used.
        """
        t = self.index
        if reuse and self._chosen is not None:  # the step's first update chose; the points follow the model
            v = self._chosen
            on_plane = v >= 0
            C = onto_vertex_planes(P, t.V, t.vertex_normals, np.maximum(v, 0))
            if not self.approximate and not on_plane.all():
                C[~on_plane] = t.tree.squared_distance(t.V, t.F, P[~on_plane])[2]
            return np.sum((P - C) ** 2, axis=1), np.ones(len(P), dtype=bool), C  # solve_step keeps its pairs
        wanted = _unit(_turn(self._rest_normals[1], self._rest_normals[0], n_model))
        scale2 = self.normal_weight * self.w_eye ** 2
        if self.approximate:  # the vertex candidate alone
            v, C = t.nearest_by_normal(P, wanted, np.sqrt(scale2))
            ok = (np.einsum("ij,ij->i", n_model, t.vertex_normals[v]) > _COS_60) & ~t.near_boundary[v]
            self._chosen = v
            return np.sum((P - C) ** 2, axis=1), ok, C
        sqd, faces, C = t.tree.squared_distance(t.V, t.F, P)
        self._chosen = np.full(len(P), -1)
        N = _unit(interpolate(t.vertex_normals, t.F, faces, _bary(C, t, faces)))
        off_boundary = ~t.boundary[t.F[faces]].any(axis=1)
        cost = sqd + scale2 * np.sum((wanted - N) ** 2, axis=1)
        # only where the normals disagree can a vertex of the target do better than the closest point; a
        # point whose closest point is at a boundary has no data there, and a vertex next to a boundary
        # would extend the target past it (its tangent plane)
        look = np.flatnonzero((cost > sqd + scale2 * _NORMAL_LOOK) & off_boundary)
        if len(look):
            v, Cv = t.nearest_by_normal(P[look], wanted[look], np.sqrt(scale2))
            Nv = t.vertex_normals[v]
            sqd_v = np.sum((P[look] - Cv) ** 2, axis=1)
            better = (sqd_v + scale2 * np.sum((wanted[look] - Nv) ** 2, axis=1) < cost[look]) & ~t.near_boundary[v]
            k = look[better]
            C[k], N[k], sqd[k] = Cv[better], Nv[better], sqd_v[better]
            self._chosen[k] = v[better]
        ok = (np.einsum("ij,ij->i", n_model, N) > _COS_60) & off_boundary
        return sqd, ok, C

    def _opening_pairs(self, X, n_model, max_distance, ok, C):
        """Each opening vertex -> closest point on the target's boundary edges that run the same way as its
        loop (within 45 degrees), where the normals agree (60 degrees), if within ``max_distance``; fills
        ``ok`` and ``C`` (target frame) in place.

        ``C`` gets the point even when the pair is rejected, so that a reused factorisation (which keeps
        the first update's pairs) always pulls an opening onto a boundary.
        """
        seg = self.index.boundary_segments()
        o = self.openings
        if seg is None:
            return
        A, B, NA, kd = seg
        P = self.to_target_frame(X[o.vertices])
        _, cand = kd.query(P, k=min(8, len(A)))
        cand = cand.reshape(len(P), -1)
        Q = closest_on_segments(P[:, None], A[cand], B[cand])
        d = np.linalg.norm(P[:, None] - Q, axis=2)
        direction = _unit((B[cand] - A[cand]).reshape(-1, 3)).reshape(Q.shape)
        along = np.abs(np.einsum("pi,pki->pk", _unit(X[o.next] - X[o.prev]), direction))
        fits = (np.einsum("pi,pki->pk", n_model[o.vertices], NA[cand]) > _COS_60) & (along > _COS_45)
        best = np.argmin(np.where(fits, d, np.inf), axis=1)
        r = np.arange(len(P))
        ok[o.vertices] = fits[r, best] & (d[r, best] <= max_distance * self.w_eye)
        C[o.vertices] = Q[r, best]

    def _back_samples(self):
        """Target samples for the backward term: area-weighted, at most max_back_samples."""
        if self._back is None:
            t = self.index
            idx = np.flatnonzero(~t.boundary)
            idx = idx[sample_points(t.V[idx], self.max_back_samples)]
            area = t.area[idx] * (np.sum(t.area[~t.boundary]) / np.sum(t.area[idx])) / self.w_eye ** 2
            self._back = (idx, area)
        return self._back

    def backward_pairs(self, X, max_distance):
        """Sampled target vertices -> closest point on the model; (valid, faces, bary, target points)."""
        import igl

        idx, _ = self._back_samples()
        Pt = (self.index.V[idx] - self.origin) / self.w_eye
        sqd, faces, C = igl.point_mesh_squared_distance(Pt, X, self.F)
        fn = face_normals(X, self.F)[faces]
        ok = np.einsum("ij,ij->i", fn, self.index.vertex_normals[idx]) > _COS_60
        ok &= np.sqrt(sqd) <= max_distance
        ok &= ~self.generic_boundary[self.F[faces]].any(axis=1)
        return ok, faces, _bary(C, _Tri(X, self.F), faces), Pt

    # -- one solve --------------------------------------------------------
    def solve_step(self, X, ks, kb, km, kc, kc_back, max_distance, refactor: bool = True, exclude=None, stiff=None):
        """One solve from positions X (normalised frame) with these weights; returns the new positions.

        ``refactor=False`` (for repeated closest-point updates at the same weights, without the backward
        term) keeps the previous solve's accepted pairs and factorisation and only moves their closest
        points: one factorisation per annealing step instead of one per update. ``exclude`` (n,) bool
        drops the closest-point pairs of those vertices, and ``stiff`` (pattern data) adds a stretch term
        of its own (both for the fold repair of :func:`fit`).
        """
        n = len(self.V0)
        V0 = self.V0
        reuse = not refactor and kc_back == 0 and self._ok is not None and self.solver is not None
        data = None if reuse else ks * self._fixed[0] + kb * self._fixed[1] + km * self._fixed[2]
        if stiff is not None and not reuse:
            data = data + stiff
        rhs = km * (self.B.T @ (self.landmarks - self.B @ V0))
        if kc > 0:
            ok, C = self.forward_pairs(X, max_distance, reuse=reuse)
            if reuse:
                ok = self._ok
            if exclude is not None:
                ok = ok & ~exclude
            self._ok = ok
            w = kc * self.area * ok
            if not reuse:
                data = data + self.pattern.values(np.arange(n), np.arange(n), w)
            rhs = rhs + w[:, None] * (C - V0)
        if reuse:
            return V0 + self.solver.solve(rhs)
        if kc_back > 0:
            ok, faces, bary, Pt = self.backward_pairs(X, max_distance)
            f, b, p, a = self.F[faces[ok]], bary[ok], Pt[ok], kc_back * self._back_samples()[1][ok]
            rows = np.repeat(f, 3, axis=1).ravel()
            cols = np.tile(f, (1, 3)).ravel()
            vals = (a[:, None, None] * b[:, :, None] * b[:, None, :]).ravel()
            data = data + self.pattern.values(rows, cols, vals)
            # residual sum_c b_c (V0 + d)_c - p  ->  rhs_c += a b_c (p - sum b V0)
            r = p - np.einsum("kc,kcd->kd", b, V0[f])
            contrib = a[:, None, None] * b[:, :, None] * r[:, None, :]
            np.add.at(rhs, f.ravel(), contrib.reshape(-1, 3))
        A = self.pattern.matrix(data)
        solver = self.solver
        if solver is None:
            solver = self.ops.solvers[self._solver_key] = CholeskySolver(A, backend=self.backend, ordering="nesdis",
                                                                         mode=self._solver_key[1])
        else:
            solver.refactor(A, check=False)  # same pattern, symmetric by construction
        return V0 + solver.solve(rhs)

    @property
    def _solver_key(self) -> tuple:
        """(backend, CHOLMOD's factorisation kind) of this model's systems."""
        n = len(self.V0)
        return self.backend, "supernodal" if n >= SUPERNODAL_FROM and supernodal_pays() else "simplicial"

    @property
    def solver(self) -> CholeskySolver | None:
        """The CHOLMOD (or fallback) solver this model factors with (shared by fits of the same generic)."""
        return self.ops.solvers.get(self._solver_key)

    def to_target_frame(self, X) -> np.ndarray:
        return X * self.w_eye + self.origin


class _Tri:
    """Duck-typed (V, F) for geometry.barycentric without re-validating a Mesh every step."""

    def __init__(self, V, F):
        self.V, self.F = V, F


def _check_fit_inputs(generic, target, schedule=None, alignment=None) -> None:
    """TypeError naming the argument that is not what the stages take (before anything deep fails on it)."""
    for name, value, kind in (("generic", generic, GenericModel), ("target", target, Mesh)):
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a facexfer.{kind.__name__}; got {type(value).__name__}"
                            + (" (for arrays V, F: facexfer.Mesh(V, F))" if kind is Mesh else ""))
    problem = target.surface_problem()
    if problem:
        raise MeshError(f"target: {problem}")
    if schedule is not None and not isinstance(schedule, Schedule):
        raise TypeError(f"schedule must be a facexfer.deform.Schedule or None; got {type(schedule).__name__}")
    if alignment is not None and not isinstance(alignment, Similarity):
        raise TypeError(f"alignment must be a facexfer.geometry.Similarity or None; got {type(alignment).__name__}")


def fit(generic: GenericModel, target: Mesh, landmarks=None, schedule: Schedule | None = None,
        backend: str = "auto", alignment: Similarity | None = None, initial=None) -> FitResult:
    """Fit the generic onto the target (the paper's elastic deformable model).

    Parameters
    ----------
    generic : GenericModel
    target : Mesh
    landmarks : (k, 3) array_like or Landmarks
        Landmarks on the target in the generic's landmark order (detected or known). The fit starts
        from the similarity that takes the generic's landmarks onto these.
    alignment : Similarity, optional
        Start from this generic -> target similarity instead (with ``landmarks=None`` and ``km = 0``:
        a landmark-free fit, used by the landmark stage).
    schedule : Schedule, optional
        Annealing weights; default :meth:`Schedule.default`. :meth:`Schedule.paper` gives the paper's.
    backend : str
        The factorisation's, as for :class:`facexfer.CholeskySolver` ("auto": CHOLMOD when installed).
    initial : (n, 3) array_like, optional
        Start the closest-point updates from these positions (target frame, generic vertex order)
        instead of the aligned generic, e.g. a previous fit with :meth:`Schedule.tail`. The
        smoothness terms stay anchored to the aligned generic. Needs a schedule without coarse steps.

    Returns
    -------
    FitResult
        ``mesh`` in the generic's vertex order, the target's shape and frame; ``steps`` with each
        annealing step's positions (full resolution, also for coarse steps) and weights.

    Raises
    ------
    MeshError
        The target is a triangle soup or inside out (:func:`facexfer.mesh.surface_problem`).
    """
    _check_fit_inputs(generic, target, schedule, alignment)
    schedule = Schedule.default() if schedule is None else schedule
    bending = any(k > 0 for k in schedule.kb)
    model = DeformableModel(generic, target, landmarks, backend=backend, bending=bending, alignment=alignment,
                            approximate=schedule.approximate, opening_weight=schedule.opening_weight)
    weights = [{name: float(getattr(schedule, name)[k]) for name in _WEIGHTS} for k in range(len(schedule))]
    steps = []
    X = model.V0
    if initial is not None:
        if schedule.coarse_steps:
            raise ValueError("fit from initial positions needs a schedule without coarse steps (Schedule.tail)")
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape != X.shape:
            raise ValueError(f"initial positions must have the generic's shape {X.shape}; got {initial.shape}")
        if not np.isfinite(initial).all():
            raise ValueError(f"initial positions must be finite; {int((~np.isfinite(initial).all(axis=1)).sum())} "
                             f"vertices are NaN or inf")
        X = (initial - model.origin) / model.w_eye
    if schedule.coarse_steps:
        # the first, stiff steps on the coarse generic, in the same frame and from the same similarity
        cg, P = coarse_generic(generic, schedule.coarse_faces)
        cm = DeformableModel(cg, target, landmarks, backend=backend, bending=bending, alignment=model.alignment,
                             frame=(model.origin, model.w_eye), approximate=schedule.approximate,
                             opening_weight=schedule.opening_weight if schedule.coarse_openings else 0.0,
                             normal_weight=schedule.coarse_normal_weight,
                             rest_normals=_normals_under(cg, generic) if schedule.coarse_normal_weight else None)
        Xc = cm.V0
        iterations = schedule.iterations if schedule.coarse_iterations is None else schedule.coarse_iterations
        for w in weights[:schedule.coarse_steps]:
            Xc = _updates(cm, Xc, w, iterations, schedule)
            X = model.V0 + P @ (Xc - cm.V0)
            steps.append({"V": model.to_target_frame(X), **w, "coarse": True})
    for w in weights[schedule.coarse_steps:]:
        X = _updates(model, X, w, schedule.iterations, schedule)
        steps.append({"V": model.to_target_frame(X), **w, "coarse": False})
    X = _repair_folds(model, X, weights[-1])
    steps[-1]["V"] = model.to_target_frame(X)
    return FitResult(mesh=Mesh(model.to_target_frame(X), generic.neutral.F), alignment=model.alignment,
                     steps=steps, w_eye=model.w_eye)


#: A fit is released from its landmarks for this many of the default schedule's last steps.
RELEASE_STEPS = 2


def release_landmarks(generic: GenericModel, target: Mesh, fitted, steps: int = RELEASE_STEPS) -> FitResult:
    """A fit with landmarks, continued without its landmark term: the surface alone decides the end.

    The landmark term pins the generic's landmark points to the given ones, and around them the fitted
    surface bends to meet both the pins and the target. Released for the default schedule's last
    ``steps`` steps (four over-relaxed closest-point updates each, one factorisation a step), the
    surface moves them to where its own shape says the features are. The landmark stage's refinement
    pass reads its landmarks off this fit, and the pipeline releases every fit, with detected or given
    landmarks (docs/method.md has the measurements).

    Parameters
    ----------
    generic : GenericModel
    target : Mesh
    fitted : Mesh, FitResult or (n, 3) array
        The fitted generic (generic vertex order, target frame), e.g. ``fit(...).mesh``.
    steps : int
        How many of the default schedule's last steps to continue for.

    Returns
    -------
    FitResult
        The continued fit; its ``steps`` are the continuation's only.
    """
    _check_fit_inputs(generic, target)
    V = getattr(getattr(fitted, "mesh", fitted), "V", fitted)
    V = np.asarray(V, dtype=np.float64)
    if V.shape != generic.neutral.V.shape:
        raise ValueError(f"fitted model must have the generic's {generic.neutral.n_vertices} vertices, shape "
                         f"{generic.neutral.V.shape}; got shape {V.shape}")
    tail = Schedule.default().tail(steps)
    tail = replace(tail, km=(0.0,) * steps, iterations=4)
    # the landmarks read off the fit itself only set the frame; with km = 0 they pull nothing
    return fit(generic, target, generic.landmark_positions(V), schedule=tail, initial=V)


#: Fold repair: rounds at most (each only while folds remain), and how many rings around a folded triangle lose
#: their closest-point pairs a round. NIOSH large written as OBJ at 6 decimals (5e-7 mm off) kept 9 folds under its
#: nostrils after 6 rounds of the refinement's fit (the file as STL: none) and needed 7 to 12.
REPAIR_ROUNDS, REPAIR_RINGS = 12, 2
#: Fold repair: stretch weight of the repaired region's own triangles (the default's last step has 0.01).
REPAIR_STIFFNESS = 100.0


def _repair_folds(model: DeformableModel, X, w) -> np.ndarray:
    """The last step solved again, the region around triangles that folded over made stiff and unpaired.

    A fold is a triangle whose normal turned against the aligned generic's: the surface pulled its
    vertices across each other. That happens around the ears of a strong identity fitted from poor
    landmarks, and where the generic has a cavity the target has not (the ICT skin's nostrils on a scan
    whose nostrils are filled in): the rim is pulled onto the target and the cavity between is squeezed
    inside out. Dropping the region's closest-point pairs is not enough there, since the soft last step
    still passes the rim's squeeze on to the cavity; so the region's own triangles also get a stiff
    stretch term (``REPAIR_STIFFNESS``), and it follows its surroundings nearly as a whole. The region
    grows by ``REPAIR_RINGS`` rings a round while folds remain.
    """
    F = model.F
    n0 = face_normals(model.V0, F, normalize=False)
    drop = np.zeros(len(X), dtype=bool)
    for _ in range(REPAIR_ROUNDS):
        folded = np.einsum("ij,ij->i", face_normals(X, F, normalize=False), n0) < 0
        if not folded.any():
            break
        grow = np.zeros(len(X), dtype=bool)
        grow[F[folded].ravel()] = True
        for _ in range(REPAIR_RINGS):
            grow[F[grow[F].any(axis=1)].ravel()] = True
        drop |= grow
        X = model.solve_step(X, **w, exclude=drop, stiff=REPAIR_STIFFNESS * _region_stretch(model, drop))
    return X


def _region_stretch(model: DeformableModel, region) -> np.ndarray:
    """Pattern data of the stretch energy (cotangent Dirichlet) of the triangles with all corners in
    ``region``: a sum of the triangles' own positive semi-definite terms, so it only adds stiffness."""
    import igl

    faces = model.F[region[model.F].all(axis=1)]
    if len(faces) == 0:
        return np.zeros(len(model.pattern.keys))
    K = (-igl.cotmatrix(model.V0, faces)).tocoo()
    return model.pattern.values(K.row, K.col, K.data)


def _normals_under(coarse: GenericModel, generic: GenericModel) -> np.ndarray:
    """The full generic's unit normal (vertex normals, interpolated) under each coarse vertex."""
    key = f"deform/normals_under_{coarse.neutral.n_vertices}"
    memo = _OPERATORS.setdefault(generic, {})
    if key not in memo:
        hit = closest_points(coarse.neutral.V, generic.neutral)
        memo[key] = _unit(interpolate(generic.neutral.vertex_normals(), generic.neutral.F, hit.faces, hit.bary))
    return memo[key]


def _updates(model: DeformableModel, X, w, iterations: int, schedule: Schedule) -> np.ndarray:
    """One annealing step: ``iterations`` closest-point updates at weights ``w``, over-relaxed after the
    first. Each update moves the model only part of the way the surface asks along it (the stiff early
    steps most), so going further reaches the same place in fewer updates."""
    for i in range(iterations):
        X_new = model.solve_step(X, **w, refactor=i == 0 or not schedule.reuse_factor)
        X = X_new if i == 0 else X + schedule.relaxation * (X_new - X)
    return X


def _bary(P, mesh, faces):
    b = np.clip(barycentric(P, mesh, faces), 0, 1)
    return b / np.maximum(b.sum(axis=1, keepdims=True), 1e-300)


def _turn(r, a, b):
    """Unit vectors r (k, 3) turned by the least rotation that takes unit a onto unit b (rows)."""
    axis = np.cross(a, b)
    c = np.einsum("ij,ij->i", a, b)[:, None]
    return r * c + np.cross(axis, r) + axis * np.einsum("ij,ij->i", axis, r)[:, None] / np.maximum(1 + c, 1e-12)


#: An opening of the generic counts as present on the target when an opening of the target (a boundary loop
#: shorter than OPENING_PERIMETER w_eye) has its centre within this fraction of the fitted loop's diameter
#: (perimeter over pi) of the fitted loop's centre. On 43 benchmark and held-out individuals the farthest
#: reads 0.17 (a ragged crop's mouth), the eyes 0.03-0.14; a closed scan has no such loop.
OPENING_REACH = 0.5


def _fitted_vertices(fitted):
    """The positions of a fitted generic given as a FitResult, a Mesh or an (n, 3) array."""
    fitted = getattr(fitted, "mesh", fitted)
    return getattr(fitted, "V", fitted)


def missing_openings(generic: GenericModel, fitted, target: Mesh, w_eye: float) -> list:
    """The generic's openings (eye and mouth loops, see :func:`openings`) that the target does not have:
    it is closed there (a scanned eye, lips that meet), so an expression that opens it stretches the
    target's surface across the opening (facexfer keeps the target's topology and does not cut it).

    Parameters
    ----------
    generic : GenericModel
    fitted : (n, 3) array, Mesh or FitResult
        The fitted generic (generic vertex order, target frame).
    target : Mesh
    w_eye : float
        The target's eye width (target units).

    Returns
    -------
    list of str
        Each missing opening named by the generic landmark nearest its loop's centre, in loop order.
    """
    if not isinstance(target, Mesh):
        raise TypeError(f"missing_openings: target must be a facexfer.Mesh; got {type(target).__name__}")
    V = np.asarray(_fitted_vertices(fitted), dtype=np.float64)
    if V.shape != generic.neutral.V.shape:
        raise ValueError(f"missing_openings: fitted must be the fitted generic, {generic.neutral.V.shape}; got "
                         f"shape {V.shape}")
    if not is_positive(w_eye):
        raise ValueError(f"w_eye must be a finite number above 0 (the target's eye width); got {w_eye!r}")
    mine = _generic_openings(generic)
    # a closed target (a scan) has no loop to look for: 0.5 s of boundary_loop_all on a million faces
    theirs = openings(target.V, target.F, w_eye) if target.boundary_mask().any() else _NO_OPENINGS
    centres = np.array([target.V[theirs.vertices[theirs.loop == j]].mean(axis=0)
                        for j in range(theirs.loop.max() + 1 if len(theirs) else 0)]).reshape(-1, 3)
    P = generic.landmark_positions()
    missing = []
    for k in range(mine.loop.max() + 1 if len(mine) else 0):
        loop = mine.vertices[mine.loop == k]
        X = V[loop]
        diameter = np.linalg.norm(X - np.roll(X, -1, axis=0), axis=1).sum() / np.pi
        if not (np.linalg.norm(centres - X.mean(axis=0), axis=1) <= OPENING_REACH * diameter).any():
            centre = generic.neutral.V[loop].mean(axis=0)
            missing.append(generic.landmark_names[int(np.argmin(np.linalg.norm(P - centre, axis=1)))])
    return missing


#: :func:`bare_eyes`: the generic's lids, its vertices within this (w_eye, at rest) of an eye opening's loop ...
LID_RING = 0.25
#: ... are bare where they lie farther than this (w_eye) from the target ...
BARE_DISTANCE = 0.05
#: ... and an eye is bare when more than this share of its lids is. Measured on the lids of a synthetic head with
#: its eyes cut out to a radius R (w_eye) about each eye's centre: R 0.3 0.02-0.03, 0.35 0.06, 0.4 0.16-0.22, 0.45
#: 0.25 (its blinks 4 times as far off the truth as the whole head's), 0.6 0.43-0.50; on a NIOSH head at 0.35 and
#: 0.6, 0.14-0.20 and 0.58-0.62; the benchmark's individuals with holes, crops, noise, decimation and a strong
#: identity, and the NIOSH heads plain, in a bust, with glasses or as a phone scan, 0.06 at most.
BARE_SHARE = 0.2


def bare_eyes(generic: GenericModel, fitted, target: Mesh, w_eye: float) -> dict:
    """The eyes around which the target has no surface: a hole where a scan's eyes did not reconstruct, wider
    than the generic's eye opening, so its lids (and the eye corners) are fitted onto the hole's rim or across
    it. {landmark name of the eye (its upper lid where the generic has one): the share of its lids that are
    bare}, for the eyes over :data:`BARE_SHARE`.

    An eye is the generic's opening loop (:func:`openings`) nearest the middle of its corners (``eye_outer_*``,
    ``eye_inner_*``); its lids are the generic's vertices within :data:`LID_RING` of the loop, and a lid vertex is
    bare where the fitted one lies farther than :data:`BARE_DISTANCE` from the target.
    """
    V = np.asarray(_fitted_vertices(fitted), dtype=np.float64)
    eyes = _generic_lids(generic)
    if not eyes:
        return {}
    rows = np.concatenate([lids for _, lids in eyes])
    # the target's AABB tree, which the fit built already
    sqd = _target_index(target).tree.squared_distance(target.V, target.F, np.ascontiguousarray(V[rows]))[0]
    bare = np.sqrt(sqd) > BARE_DISTANCE * w_eye
    out, at = {}, 0
    for name, lids in eyes:
        share = float(np.mean(bare[at:at + len(lids)]))
        at += len(lids)
        if share > BARE_SHARE:
            out[name] = share
    return out


def _generic_lids(generic: GenericModel) -> list:
    """[(the eye's landmark name, its lid vertices)] for :func:`bare_eyes`, found once per generic."""
    memo = _OPERATORS.setdefault(generic, {})
    if "deform/lids" in memo:
        return memo["deform/lids"]
    from scipy.spatial import cKDTree

    mine = _generic_openings(generic)
    names, P, rest = generic.landmark_names, generic.landmark_positions(), generic.neutral.V
    eyes = []
    if len(mine):
        centres = np.array([rest[mine.vertices[mine.loop == k]].mean(axis=0) for k in range(mine.loop.max() + 1)])
        for side in ("r", "l"):
            corners = [f"eye_outer_{side}", f"eye_inner_{side}"]
            if not all(c in names for c in corners):
                continue
            middle = P[[names.index(c) for c in corners]].mean(axis=0)
            k = int(np.argmin(np.linalg.norm(centres - middle, axis=1)))
            if np.linalg.norm(centres[k] - middle) > OPENING_REACH * generic.w_eye:
                continue  # no opening at this eye (a generic closed there)
            near, _ = cKDTree(rest[mine.vertices[mine.loop == k]]).query(rest)
            lids = np.flatnonzero((near <= LID_RING * generic.w_eye) & (near > 0))
            if len(lids):
                eyes.append((f"upper_lid_{side}" if f"upper_lid_{side}" in names else corners[0], lids))
    memo["deform/lids"] = eyes
    return eyes


#: How far around the landmarks (w_eye on the generic) :func:`uneven_stretch` looks: the face the landmarks
#: and the animator's checks are about, not the scalp or neck a fit may stretch freely.
STRETCH_REACH = 1.0
#: The side (w_eye on the generic) of the cubes whose triangles :func:`uneven_stretch` takes together: a noisy
#: scan's small wrinkles, which the fit follows triangle by triangle, do not count. On NIOSH large with noise
#: of 1% of w_eye, triangle by triangle reads 0.247 (0.114 without the noise), cubes of 0.5 read 0.096 (0.059).
STRETCH_CELL = 0.5
#: A fitted vertex farther than this (w_eye) from the target has no data to be stretched by: left out.
STRETCH_ON = 0.05
#: An :func:`uneven_stretch` above this flags the result low confidence. Chosen on 48 development individuals
#: (the benchmark suite's kinds with other seeds), just above the highest that met issue #22's bar (landmarks
#: median 5%, 80% within 8% of w_eye; correspondence 6% mean, 15% p95; expression error at most 1.5 times its
#: row's median), 0.113; with the pre-alignment residual it flags 6 of the 10 that missed the bar and none of
#: the 38 that met it. Its catches and false alarms on the benchmark are in docs/benchmarks.md.
MAX_UNEVEN_STRETCH = 0.12


_NEAR_LANDMARKS = weakref.WeakKeyDictionary()  # generic -> its vertices within STRETCH_REACH of a landmark


def _near_landmarks(generic: GenericModel) -> np.ndarray:
    if generic not in _NEAR_LANDMARKS:
        V0 = generic.neutral.V
        near = np.zeros(len(V0), dtype=bool)
        for p in generic.landmark_positions():  # one landmark at a time: no (n, k, 3) array for a large generic
            near |= np.linalg.norm(V0 - p, axis=1) <= STRETCH_REACH * generic.w_eye
        _NEAR_LANDMARKS[generic] = near
    return _NEAR_LANDMARKS[generic]


def uneven_stretch(generic: GenericModel, fitted, target: Mesh | None = None, w_eye: float | None = None) -> float:
    """How unevenly the fit stretched the generic's face: the standard deviation of the log area change, from
    the generic (scaled by the best similarity) to the fit, of the generic's face taken in cubes of
    :data:`STRETCH_CELL` w_eye, over the triangles within :data:`STRETCH_REACH` w_eye of a landmark.

    A uniform scale, turn or move gives 0; a fit that had to bend the generic far from its own shape, or that
    slid along the target, gives more. On the benchmark its rank correlation with the fit's mean
    correspondence error is about 0.8 (the pre-alignment residual's 0.7).

    Parameters
    ----------
    generic : GenericModel
    fitted : (n, 3) array, Mesh or FitResult
        The fitted generic (generic vertex order, any frame).
    target, w_eye : Mesh and float, optional
        The target it was fitted to and its eye width: fitted vertices farther than :data:`STRETCH_ON` w_eye
        from it (where it has no data: a face mask's edge, a hole) are left out.

    Returns
    -------
    float
    """
    V0, F0 = generic.neutral.V, generic.neutral.F
    X = np.asarray(_fitted_vertices(fitted), dtype=np.float64)
    if X.shape != V0.shape or not np.isfinite(X).all():
        raise ValueError(f"uneven_stretch: fitted must be the generic's {len(V0)} vertices, (n, 3) and finite; got "
                         f"shape {X.shape}{'' if X.shape != V0.shape else ' with non-finite values'}")
    if target is not None and not (isinstance(target, Mesh) and is_positive(w_eye)):
        raise ValueError(f"uneven_stretch: a target needs a Mesh and its eye width w_eye > 0; got "
                         f"{type(target).__name__} and w_eye={w_eye!r}")
    near = _near_landmarks(generic).copy()
    if target is not None:  # the target's tree the fit built (the pipeline's last target), or a new one
        rows = np.flatnonzero(near)
        t = _target_index(target)
        near[rows[t.tree.squared_distance(t.V, t.F, X[rows])[0] > (STRETCH_ON * w_eye) ** 2]] = False
    F = F0[near[F0].all(axis=1)]
    if len(F) < 2:
        return 0.0
    s = fit_similarity(V0[near], X[near]).s

    def areas(V):
        return np.linalg.norm(face_normals(V, F, normalize=False), axis=1)
    cell = np.floor(V0[F].mean(axis=1) / (STRETCH_CELL * generic.w_eye)).astype(np.int64)
    cell -= cell.min(axis=0)
    span = cell.max(axis=0) + 1  # one integer per cube: faster than unique rows
    group = np.unique((cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2], return_inverse=True)[1]
    before, after = np.bincount(group, areas(V0)) * s ** 2, np.bincount(group, areas(X))
    ok = (before > 0) & (after > 0)
    return float(np.std(np.log(after[ok] / before[ok])))


def correspond(fitted: Mesh, target: Mesh, w_eye: float, max_distance: float = 0.25,
               normal_weight: float | None = None) -> Correspondence:
    """Each target vertex on the fitted generic.

    The point chosen minimises ``(distance / w_eye)^2 + normal_weight * (1 - cos)``, ``cos`` between the
    target vertex's normal and the fitted generic's normal there (its vertex normals, interpolated);
    ``normal_weight`` defaults to :data:`NORMAL_WEIGHT`, and 0 gives the plain closest point. Where the
    lips meet, the nearest fitted surface is as often the other lip, a few thousandths of ``w_eye``
    closer, and most mouth expressions move the lips apart: the normals tell them apart. Only target
    vertices whose closest point's normal differs by more than 14 degrees search further (among the 24
    fitted triangles with the nearest centroids), so a target on the fitted surface keeps its own point.

    A vertex is covered when its point is within ``max_distance`` w_eye and the normals there differ
    by less than 60 degrees. ``faces`` and ``bary`` give the point for every vertex, covered or not,
    and ``distance`` its distance (target units), so that stage 4 can fade displacements out with it.

    Parameters
    ----------
    fitted : Mesh
        The fitted generic (generic topology, target frame), such as ``fit(...).mesh``.
    target : Mesh
        The individual.
    w_eye : float
        The eye width in target units (``FitResult.w_eye``).
    max_distance : float
        Coverage bound, in w_eye.
    normal_weight : float, optional
        Weight of the normal term (default :data:`NORMAL_WEIGHT`; 0: the plain closest point).

    Returns
    -------
    Correspondence
        ``faces`` (n_target,), ``bary`` (n_target, 3), ``covered`` (n_target,), ``distance`` (n_target,).
    """
    import igl
    from scipy.spatial import cKDTree

    for name, value in (("fitted", fitted), ("target", target)):
        if not isinstance(value, Mesh):
            raise TypeError(f"{name} must be a facexfer.Mesh; got {type(value).__name__}")
    for name, value in (("w_eye", w_eye), ("max_distance", max_distance)):
        if not is_positive(value):
            raise ValueError(f"{name} must be a finite number above 0; got {value!r}")
    if normal_weight is not None and not (normal_weight == 0 or is_positive(normal_weight)):
        raise ValueError(f"normal_weight must be a finite number of at least 0; got {normal_weight!r}")
    beta = NORMAL_WEIGHT if normal_weight is None else normal_weight
    sqd, faces, C = igl.point_mesh_squared_distance(target.V, fitted.V, fitted.F)
    faces = faces.astype(np.int64)
    vn, tn = fitted.vertex_normals(), target.matching_normals()
    bary = _bary(C, fitted, faces)
    cos = np.einsum("ij,ij->i", _unit(interpolate(vn, fitted.F, faces, bary)), tn)
    redo = np.flatnonzero(cos < np.cos(np.radians(14.0))) if beta > 0 else np.zeros(0, dtype=np.int64)
    if len(redo):
        F, V = fitted.F, fitted.V
        _, near = cKDTree(V[F].mean(axis=1)).query(target.V[redo], k=min(24, len(F)))
        cand = np.concatenate([faces[redo, None], near.reshape(len(redo), -1)], axis=1)
        P = target.V[redo][:, None, :]
        Q = closest_on_triangles(P, V[F[cand, 0]], V[F[cand, 1]], V[F[cand, 2]])
        d2 = np.einsum("kci,kci->kc", P - Q, P - Q)
        bq = _bary(Q.reshape(-1, 3), fitted, cand.ravel())
        nq = _unit(interpolate(vn, F, cand.ravel(), bq)).reshape(Q.shape)
        c = np.einsum("kci,ki->kc", nq, tn[redo])
        best = np.argmin(d2 / w_eye ** 2 + beta * (1 - c), axis=1)
        k = np.arange(len(redo))
        faces[redo], sqd[redo], cos[redo] = cand[k, best], d2[k, best], c[k, best]
        bary[redo] = bq.reshape(len(redo), -1, 3)[k, best]
    dist = np.sqrt(np.maximum(sqd, 0))
    ok = (cos > _COS_60) & (dist <= max_distance * w_eye)
    return Correspondence(faces, bary, ok, dist)
