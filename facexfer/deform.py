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
- **Symmetric closest points.** Besides each generic vertex pulled to its
  closest target point, sampled target vertices pull their closest point on
  the fitted model; features of the target (nose, lips) then draw the
  generic's features instead of only pushing it along the normal.
- **Rejection.** A pair is dropped when normals differ by more than 60
  degrees, when it is farther than a distance that tightens over the
  schedule, or when it touches a boundary of either mesh (holes, crops, the
  neck cut). Where the target has no data the generic keeps its smooth shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .generic import GenericModel
from .geometry import Similarity, SurfacePoints, barycentric, fit_similarity
from .mesh import Mesh, boundary_vertices, face_normals, vertex_normals
from .solver import CholeskySolver

__all__ = ["Schedule", "FitResult", "Correspondence", "fit", "DeformableModel", "correspond"]

_COS_60 = 0.5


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
    """

    ks: tuple
    kb: tuple
    km: tuple
    kc: tuple
    kc_back: tuple
    max_distance: tuple
    iterations: int = 1

    def __post_init__(self):
        lengths = {len(getattr(self, f)) for f in ("ks", "kb", "km", "kc", "kc_back", "max_distance")}
        if len(lengths) != 1:
            raise ValueError(f"Schedule arrays must have one length; got lengths {sorted(lengths)}")

    def __len__(self):
        return len(self.ks)

    @classmethod
    def paper(cls, steps: int = 10) -> "Schedule":
        """The paper's schedule, linear over 10 solves: ks 1 to 1e-3, kb 1e-9 to 1e-12, km 100 to 1000,
        kc 0 to 3000; one-sided closest points, no distance tightening beyond 1 w_eye."""
        return cls(ks=tuple(np.linspace(1.0, 1e-3, steps)), kb=tuple(np.linspace(1e-9, 1e-12, steps)),
                   km=tuple(np.linspace(100.0, 1000.0, steps)), kc=tuple(np.linspace(0.0, 3000.0, steps)),
                   kc_back=(0.0,) * steps, max_distance=(1.0,) * steps)

    @classmethod
    def default(cls) -> "Schedule":
        """facexfer's default, chosen by measurement on the benchmark (docs/method.md): bending-dominated
        (kb 10 to 0.1, ks 1 to 0.01, geometric), landmarks 100 to 1000 and closest points 0 to 3000 (linear),
        pairs beyond 0.5 to 0.08 w_eye dropped, one-sided closest points."""
        steps = 10
        return cls(ks=tuple(np.geomspace(1.0, 0.01, steps)), kb=tuple(np.geomspace(10.0, 0.1, steps)),
                   km=tuple(np.linspace(100.0, 1000.0, steps)), kc=tuple(np.linspace(0.0, 3000.0, steps)),
                   kc_back=(0.0,) * steps, max_distance=tuple(np.geomspace(0.5, 0.08, steps)), iterations=1)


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


class DeformableModel:
    """The generic prepared for fitting onto one target: operators, pattern and symbolic factor.

    Parameters
    ----------
    generic : GenericModel
    target : Mesh
    landmarks : (k, 3) array_like
        Landmark positions on the target, in the generic's landmark order.
    backend : str
        Solver backend.
    """

    def __init__(self, generic: GenericModel, target: Mesh, landmarks=None, backend: str = "auto",
                 max_back_samples: int = 20000, bending: bool = True, alignment: Similarity | None = None):
        import igl

        self.generic, self.target = generic, target
        if landmarks is not None:
            P = np.asarray(getattr(landmarks, "positions", landmarks), dtype=np.float64)
            self.alignment = fit_similarity(generic.landmark_positions(), P) if alignment is None else alignment
            self.w_eye = generic.eye_width(P)
        elif alignment is not None:  # no landmarks (the landmark stage's template fit)
            self.alignment = alignment
            P = alignment.apply(generic.landmark_positions())
            self.w_eye = alignment.s * generic.w_eye
        else:
            raise ValueError("fit needs landmarks or an alignment")
        # normalised frame: landmark centroid at the origin, target eye width = 1
        self.origin = P.mean(axis=0)
        self.landmarks = (P - self.origin) / self.w_eye
        F = generic.neutral.F
        self.F = F
        self.V0 = (self.alignment.apply(generic.neutral.V) - self.origin) / self.w_eye
        self.T = (target.V - self.origin) / self.w_eye
        self.TF = target.F
        n = len(self.V0)

        L = igl.cotmatrix(self.V0, F)
        M = igl.massmatrix(self.V0, F, igl.MASSMATRIX_TYPE_VORONOI)
        self.area = M.diagonal().copy()
        self.K_stretch = (-L).tocsc()
        self.K_bend = (L.T @ sp.diags(1.0 / self.area) @ L).tocsc()
        self.B = _landmark_matrix(generic)
        # bending couples 2-rings: a denser pattern, about 7x the factorisation time of the 1-ring one
        pattern = ((abs(self.K_bend) if bending else 0) + abs(self.K_stretch) + sp.identity(n)).tocsc()
        self.pattern = _Pattern(pattern)
        self._fixed = [self.pattern.values(*_Pattern.coo(K)) if K is not None else 0.0
                       for K in (self.K_stretch, self.K_bend if bending else None, (self.B.T @ self.B).tocsc())]
        self.solver = None
        self.backend = backend

        self.tree = igl.AABB()
        self.tree.init(self.T, self.TF)
        self.target_boundary = boundary_vertices(self.TF, len(self.T))
        self.generic_boundary = boundary_vertices(F, n)
        self.target_normals = face_normals(self.T, self.TF)
        # target samples for the backward term (area-weighted, at most max_back_samples)
        tarea = igl.massmatrix(self.T, self.TF, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
        idx = np.flatnonzero(~self.target_boundary)
        if len(idx) > max_back_samples:
            idx = idx[np.random.default_rng(0).choice(len(idx), max_back_samples, replace=False)]
            idx.sort()
        self.back_idx = idx
        self.back_area = tarea[idx] * (np.sum(tarea[~self.target_boundary]) / np.sum(tarea[idx]))
        self.target_vnormals = vertex_normals(self.T, self.TF)

    # -- correspondences -------------------------------------------------
    def forward_pairs(self, X, max_distance):
        """Each model vertex -> closest target point; (valid mask, points)."""
        sqd, faces, C = self.tree.squared_distance(self.T, self.TF, X)
        n_model = vertex_normals(X, self.F)
        ok = np.einsum("ij,ij->i", n_model, self.target_normals[faces]) > _COS_60
        ok &= np.sqrt(sqd) <= max_distance
        ok &= ~self.target_boundary[self.TF[faces]].any(axis=1)
        ok &= ~self.generic_boundary
        return ok, C

    def backward_pairs(self, X, max_distance):
        """Sampled target vertices -> closest point on the model; (valid, faces, bary, target points)."""
        import igl

        Pt = self.T[self.back_idx]
        sqd, faces, C = igl.point_mesh_squared_distance(Pt, X, self.F)
        fn = face_normals(X, self.F)[faces]
        ok = np.einsum("ij,ij->i", fn, self.target_vnormals[self.back_idx]) > _COS_60
        ok &= np.sqrt(sqd) <= max_distance
        ok &= ~self.generic_boundary[self.F[faces]].any(axis=1)
        bary = np.clip(barycentric(C, _Tri(X, self.F), faces), 0, 1)
        bary /= bary.sum(axis=1, keepdims=True)
        return ok, faces, bary, Pt

    # -- one solve --------------------------------------------------------
    def solve_step(self, X, ks, kb, km, kc, kc_back, max_distance):
        n = len(self.V0)
        V0 = self.V0
        data = ks * self._fixed[0] + kb * self._fixed[1] + km * self._fixed[2]
        rhs = km * (self.B.T @ (self.landmarks - self.B @ V0))
        if kc > 0:
            ok, C = self.forward_pairs(X, max_distance)
            w = kc * self.area * ok
            data = data + self.pattern.values(np.arange(n), np.arange(n), w)
            rhs = rhs + w[:, None] * (C - V0)
        if kc_back > 0:
            ok, faces, bary, Pt = self.backward_pairs(X, max_distance)
            f, b, p, a = self.F[faces[ok]], bary[ok], Pt[ok], kc_back * self.back_area[ok]
            rows = np.repeat(f, 3, axis=1).ravel()
            cols = np.tile(f, (1, 3)).ravel()
            vals = (a[:, None, None] * b[:, :, None] * b[:, None, :]).ravel()
            data = data + self.pattern.values(rows, cols, vals)
            # residual sum_c b_c (V0 + d)_c - p  ->  rhs_c += a b_c (p - sum b V0)
            r = p - np.einsum("kc,kcd->kd", b, V0[f])
            contrib = a[:, None, None] * b[:, :, None] * r[:, None, :]
            np.add.at(rhs, f.ravel(), contrib.reshape(-1, 3))
        A = self.pattern.matrix(data)
        if self.solver is None:
            self.solver = CholeskySolver(A, backend=self.backend, ordering="nesdis")
        else:
            self.solver.refactor(A, check=False)  # same pattern, symmetric by construction
        return V0 + self.solver.solve(rhs)

    def to_target_frame(self, X) -> np.ndarray:
        return X * self.w_eye + self.origin


class _Tri:
    """Duck-typed (V, F) for geometry.barycentric without re-validating a Mesh every step."""

    def __init__(self, V, F):
        self.V, self.F = V, F


def fit(generic: GenericModel, target: Mesh, landmarks=None, schedule: Schedule | None = None,
        backend: str = "auto", alignment: Similarity | None = None) -> FitResult:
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

    Returns
    -------
    FitResult
        ``mesh`` in the generic's vertex order, the target's shape and frame; ``steps`` with each
        annealing step's positions and weights.
    """
    schedule = schedule or Schedule.default()
    model = DeformableModel(generic, target, landmarks, backend=backend, bending=any(k > 0 for k in schedule.kb),
                            alignment=alignment)
    X = model.V0
    steps = []
    for k in range(len(schedule)):
        w = {name: float(getattr(schedule, name)[k]) for name in ("ks", "kb", "km", "kc", "kc_back", "max_distance")}
        for _ in range(schedule.iterations):
            X = model.solve_step(X, **w)
        steps.append({"V": model.to_target_frame(X), **w})
    return FitResult(mesh=Mesh(model.to_target_frame(X), generic.neutral.F), alignment=model.alignment,
                     steps=steps, w_eye=model.w_eye)


def correspond(fitted: Mesh, target: Mesh, w_eye: float, max_distance: float = 0.25) -> Correspondence:
    """Each target vertex on the fitted generic.

    A vertex is covered when its closest point on the fitted generic is within ``max_distance`` w_eye
    and the normals there differ by less than 60 degrees. ``faces`` and ``bary`` give that point; for
    uncovered vertices they give the plain closest point, and ``distance`` its distance (target units),
    so that stage 4 can fade displacements out with the distance.
    """
    import igl

    sqd, faces, C = igl.point_mesh_squared_distance(target.V, fitted.V, fitted.F)
    dist = np.sqrt(np.maximum(sqd, 0))
    bary = np.clip(barycentric(C, fitted, faces), 0, 1)
    bary /= bary.sum(axis=1, keepdims=True)
    ok = np.einsum("ij,ij->i", fitted.face_normals()[faces], target.vertex_normals()) > _COS_60
    ok &= dist <= max_distance * w_eye
    return Correspondence(faces.astype(np.int64), bary, ok, dist)
