"""Individuals with known answers: ICT identities turned into realistic targets, ground truth kept.

An individual is the ICT neutral plus a random combination of identity modes,
optionally stretched (a narrower, longer or child-like face), and optionally carried
out of the identity space: a smooth random spatial warp, or a caricature (the eyes,
nose and mouth moved apart). It becomes a
target the way real data does: cropped to a region, remeshed (decimated,
subdivided or re-triangulated), posed in any rotation, translation and unit,
and spoiled with noise, holes and a ragged boundary. Through every step the
module keeps the truth that the metrics need:

- where each generic vertex truly lies on the target (and whether the target covers it);
- the 20 true landmark positions and the individual's eye width ``w_eye``;
- for each expression, where every target vertex should go under the ICT
  model (individual + expression mode, through the same stretch, warp and pose).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from .generic import GenericModel
from .geometry import Similarity, closest_points, rotation_matrix
from .mesh import Mesh, boundary_vertices

__all__ = ["Spec", "Source", "Individual", "Warp", "make_individual", "UNITS"]

#: Target unit -> factor from the ICT model's centimetres.
UNITS = {"mm": 10.0, "cm": 1.0, "m": 0.01}
_FACE_REGION_LAST = 9408  # ICT "face" region: vertices 0-9408


@dataclass(frozen=True)
class Spec:
    """How to make one individual. Lengths are in units of the generic's ``w_eye``.

    Attributes
    ----------
    name : str
    seed : int
        Seeds every random choice (identity weights, axis, holes, noise).
    sigma : float
        Identity weights are drawn from N(0, sigma^2).
    anisotropy : (3,) tuple of float
        Stretch of the individual along x (width), y (height), z (depth).
    warp : float
        Largest displacement over the face (w_eye) of a smooth random spatial warp applied after the
        stretch: Gaussian bumps (radius 1 w_eye) at six random points of the face. 0 for none.
    caricature : float
        Each feature (either eye, the nose, the mouth) moved away from their common centre by this
        fraction of its distance to it, by a Gaussian bump (radius 0.6 w_eye) at the feature; 0 for none.
    region : {"skin", "face"}
        ``"face"`` crops the target to the ICT face region (no head or neck).
    remesh : {"none", "decimate", "subdivide", "retriangulate"}
    vertices : int
        Approximate target vertex count for ``"decimate"`` and ``"retriangulate"``.
    subdivisions : int
        Levels of midpoint subdivision for ``"subdivide"`` (each about x4).
    rotation_deg : float
        Rotation angle about ``rotation_axis`` (random unit axis if None).
    translation : (3,) tuple of float
        In target units.
    unit : {"mm", "cm", "m"}
    noise : float
        Standard deviation of Gaussian vertex noise, in w_eye.
    holes : int
        Number of holes cut away from the landmarks.
    hole_radius : float
        In w_eye.
    ragged : bool
        Chew the boundary: drop random boundary faces, three passes.
    row : str
        Label of the benchmark row the individual belongs to.
    """

    name: str
    seed: int = 0
    sigma: float = 1.0
    anisotropy: tuple = (1.0, 1.0, 1.0)
    warp: float = 0.0
    caricature: float = 0.0
    region: str = "skin"
    remesh: str = "none"
    vertices: int = 5000
    subdivisions: int = 1
    rotation_deg: float = 0.0
    rotation_axis: tuple | None = None
    translation: tuple = (0.0, 0.0, 0.0)
    unit: str = "cm"
    noise: float = 0.0
    holes: int = 0
    hole_radius: float = 0.35
    ragged: bool = False
    row: str = ""

    def __post_init__(self):
        if self.region not in ("skin", "face"):
            raise ValueError(f"Spec.region must be 'skin' or 'face'; got {self.region!r}")
        if self.remesh not in ("none", "decimate", "subdivide", "retriangulate"):
            raise ValueError(f"Spec.remesh must be none, decimate, subdivide or retriangulate; got {self.remesh!r}")
        if self.unit not in UNITS:
            raise ValueError(f"Spec.unit must be one of {', '.join(UNITS)}; got {self.unit!r}")
        if self.warp < 0 or self.caricature <= -1:
            raise ValueError(f"Spec.warp must be at least 0 and Spec.caricature above -1; got warp {self.warp!r}, "
                             f"caricature {self.caricature!r}")

    def with_(self, **changes) -> "Spec":
        """This spec with the fields ``changes`` names changed (a new Spec)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class Warp:
    """A smooth spatial map x -> x + sum_j c_j exp(-|x - p_j|^2 / (2 rho^2)) (ICT frame, centimetres).

    Attributes
    ----------
    centres : (k, 3) ndarray
    coefficients : (k, 3) ndarray
    radius : float
    """

    centres: np.ndarray
    coefficients: np.ndarray
    radius: float

    def __call__(self, X: np.ndarray) -> np.ndarray:
        d2 = ((X[:, None, :] - self.centres[None]) ** 2).sum(axis=2)
        return X + np.exp(-d2 / (2.0 * self.radius ** 2)) @ self.coefficients


_WARP_BUMPS, _WARP_RADIUS, _CARICATURE_RADIUS = 6, 1.0, 0.6
#: The landmarks whose centroid is each caricatured feature's centre.
_FEATURES = (("eye_outer_r", "eye_inner_r", "upper_lid_r"), ("eye_outer_l", "eye_inner_l", "upper_lid_l"),
             ("nose_tip", "alar_r", "alar_l", "subnasale"),
             ("mouth_corner_r", "mouth_corner_l", "upper_lip", "lower_lip"))


def _random_warp(generic: GenericModel, V: np.ndarray, amplitude: float, rng) -> Warp:
    """Gaussian bumps at random face vertices, scaled so that the largest displacement of a face vertex
    is ``amplitude`` generic w_eye."""
    w, face = generic.w_eye, V[:_FACE_REGION_LAST + 1]
    centres = face[rng.choice(len(face), size=_WARP_BUMPS, replace=False)]
    coefficients = rng.normal(size=(_WARP_BUMPS, 3))
    unit = Warp(centres, coefficients, _WARP_RADIUS * w)
    largest = np.linalg.norm(unit(face) - face, axis=1).max()
    return Warp(centres, coefficients * (amplitude * w / largest), _WARP_RADIUS * w)


def _caricature(generic: GenericModel, V: np.ndarray, factor: float) -> Warp:
    names = generic.landmark_names
    L = generic.landmark_positions(V)
    centres = np.array([L[[names.index(n) for n in feature]].mean(axis=0) for feature in _FEATURES])
    return Warp(centres, factor * (centres - centres.mean(axis=0)), _CARICATURE_RADIUS * generic.w_eye)


@dataclass
class Source:
    """What individuals are made from: a generic (ICT, skin region) and its identity modes (m, n, 3)."""

    generic: GenericModel
    modes: np.ndarray
    _displacements: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_ict(cls, folder=None) -> "Source":
        from . import ict

        folder = ict.locate(folder, identities=True)
        return cls(ict.load_generic(folder, region="skin"), ict.load_identity_modes(folder, region="skin"))

    @property
    def displacements(self) -> np.ndarray:
        """Expression modes of the generic, (E, n, 3), in ``generic.expression_names`` order."""
        if self._displacements is None:
            V = self.generic.neutral.V
            self._displacements = np.stack([X - V for X in self.generic.expressions.values()])
        return self._displacements


@dataclass
class Individual:
    """A target mesh with its ground truth (all in the target's frame and unit).

    Attributes
    ----------
    spec : Spec
    target : Mesh
    w_eye : float
        The individual's true eye width in target units (the metrics' unit).
    landmarks : (k, 3) ndarray
        True landmark positions on the target, in the generic's landmark order.
    covered : (n,) ndarray of bool
        Which generic vertices the target covers.
    generic_positions : (n, 3) ndarray
        True position on the target of every generic vertex (NaN where not covered).
    generic_faces, generic_bary : (n,) and (n, 3) ndarrays
        The same positions as (target face, barycentric); face -1 where not covered.
    pose : Similarity
        From the stretched individual in ICT centimetres to the target frame.
    individual : (n, 3) ndarray
        The stretched individual in the generic's topology, ICT frame (before pose).
    weights : (m,) ndarray
        The identity weights drawn.
    warps : tuple of Warp
        The spatial maps applied after the stretch, in order (empty for an individual of the identity space);
        an expression's truth is the stretched individual + expression mode carried through them.
    """

    spec: Spec
    target: Mesh
    w_eye: float
    landmarks: np.ndarray
    covered: np.ndarray
    generic_positions: np.ndarray
    generic_faces: np.ndarray
    generic_bary: np.ndarray
    pose: Similarity
    individual: np.ndarray
    weights: np.ndarray
    warps: tuple = ()
    _source_map: sp.csr_matrix = field(repr=False, default=None)  # target vertex <- individual vertices
    _source: Source = field(repr=False, default=None)
    _unwarped: np.ndarray = field(repr=False, default=None)  # the stretched individual before the warps

    @property
    def expression_names(self) -> list[str]:
        return self._source.generic.expression_names

    def _displacement(self, name: str) -> np.ndarray:
        """True displacement (n, 3) of the individual's generic-topology vertices under ``name`` (ICT frame)."""
        k = self.expression_names.index(name)
        stretched = self._source.displacements[k] * np.asarray(self.spec.anisotropy)
        if not self.warps:
            return stretched
        X = self._unwarped + stretched
        for warp in self.warps:
            X = warp(X)
        return X - self.individual

    def expression_displacement(self, name: str) -> np.ndarray:
        """True displacement (n_target, 3) of every target vertex under expression ``name``."""
        return self.pose.apply_vectors(self._source_map @ self._displacement(name))

    def expression(self, name: str) -> np.ndarray:
        """True positions (n_target, 3) of the target's vertices under expression ``name``."""
        return self.target.V + self.expression_displacement(name)

    def to_target(self, values) -> np.ndarray:
        """Values (n, d) on the individual's generic-topology vertices, carried to the target's vertices
        by the true correspondence: (n_target, d)."""
        return self._source_map @ np.asarray(values)

    def generic_truth_expression(self, name: str) -> np.ndarray:
        """True positions (n, 3) of the generic's vertices on the individual under ``name`` (target frame)."""
        return self.pose.apply(self.individual + self._displacement(name))


# -- steps -------------------------------------------------------------------

def _identity(source: Source, spec: Spec, rng) -> tuple[np.ndarray, np.ndarray]:
    weights = rng.normal(0.0, spec.sigma, size=len(source.modes)) if spec.sigma > 0 else np.zeros(len(source.modes))
    V = source.generic.neutral.V + np.tensordot(weights, source.modes, axes=1)
    if tuple(spec.anisotropy) == (1.0, 1.0, 1.0):
        return V, weights  # untouched, so the ground truth equals the ICT composition bit for bit
    centre = source.generic.landmark_positions(V).mean(axis=0)
    return centre + (V - centre) * np.asarray(spec.anisotropy, dtype=np.float64), weights


def _remesh(V: np.ndarray, F: np.ndarray, spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    import igl

    if spec.remesh == "none":
        return V, F
    if spec.remesh == "subdivide":
        return igl.upsample(V, F, spec.subdivisions)
    # a closed-ish mesh has about 2 faces per vertex; re-triangulating decimates to a quarter of the
    # wanted vertices, then subdivides once (x4), so the result has new, irregular connectivity
    faces = 2 * spec.vertices if spec.remesh == "decimate" else spec.vertices // 2
    U, G, *_ = igl.qslim(np.asfortranarray(V), np.asfortranarray(F.astype(np.int32)), int(faces))
    U, G = np.ascontiguousarray(U), np.ascontiguousarray(G, dtype=np.int64)
    if spec.remesh == "retriangulate":
        U, G = igl.upsample(U, G, 1)
    return U, G


def _source_map(Vt: np.ndarray, individual: Mesh, identical: bool) -> sp.csr_matrix:
    """Sparse (n_target, n) barycentric map from individual vertices to target vertices."""
    n_t, n = len(Vt), individual.n_vertices
    if identical:  # no remeshing: each target vertex is its own source, exactly
        return sp.identity(n, format="csr")
    hit = closest_points(Vt, individual)
    rows = np.repeat(np.arange(n_t), 3)
    return sp.csr_matrix((hit.bary.ravel(), (rows, individual.F[hit.faces].ravel())), shape=(n_t, n))


def _keep_faces(F: np.ndarray, keep: np.ndarray):
    """Faces ``F[keep]`` with unreferenced vertices dropped; returns (F', kept vertex indices)."""
    F = F[keep]
    used = np.unique(F)
    remap = np.full(F.max() + 1, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return remap[F], used


def _face_region_faces(F_t: np.ndarray, W: sp.csr_matrix, n_face_region: int) -> np.ndarray:
    """Target faces all of whose vertices sit on the ICT face region."""
    on_face = np.asarray(W[:, :n_face_region].sum(axis=1)).ravel() > 1 - 1e-9
    return on_face[F_t].all(axis=1)


def _holes(Vt, F_t, landmarks, spec, w_eye, rng) -> np.ndarray:
    """Keep-mask of faces after cutting ``spec.holes`` round holes away from every landmark."""
    keep = np.ones(len(F_t), dtype=bool)
    r = spec.hole_radius * w_eye
    d_lm = np.min(np.linalg.norm(Vt[:, None, :] - landmarks[None], axis=2), axis=1)
    candidates = np.flatnonzero(d_lm > 2.5 * r)
    centres = Vt[rng.choice(candidates, size=spec.holes, replace=False)] if spec.holes else np.zeros((0, 3))
    for c in centres:
        near = np.linalg.norm(Vt - c, axis=1) < r
        keep &= ~near[F_t].any(axis=1)
    return keep


def _ragged(F_t: np.ndarray, keep: np.ndarray, rng, protect: np.ndarray) -> np.ndarray:
    """Drop random faces on the boundary (three passes), never faces touching protected vertices."""
    keep = keep.copy()
    for _ in range(3):
        F = F_t[keep]
        on_boundary = boundary_vertices(F, len(protect))[F].any(axis=1)
        drop = on_boundary & (rng.random(len(F)) < 0.5) & ~protect[F].any(axis=1)
        idx = np.flatnonzero(keep)
        keep[idx[drop]] = False
    return keep


def make_individual(spec: Spec, source: Source) -> Individual:
    """Make the target and ground truth that ``spec`` describes (deterministic for a spec).

    Parameters
    ----------
    spec : Spec
        The identity (seed, sigma, anisotropy), the region, the remeshing, the pose and unit, and the
        damage (noise, holes, a ragged crop).
    source : Source
        The generic and its identity modes.

    Returns
    -------
    Individual
        The target (its own topology, pose and unit) and the ground truth: where each generic vertex
        lies on it, its true landmarks, and its expressions by the ICT model's linear composition.
    """
    # one stream per variation, so that adding noise does not move the holes (and so on)
    rng = np.random.default_rng(spec.seed)
    stream = {k: np.random.default_rng([spec.seed, i]) for i, k in enumerate(("axis", "noise", "holes", "ragged"), 1)}
    generic = source.generic
    F = generic.neutral.F
    V_ind, weights = _identity(source, spec, rng)
    unwarped, warps = V_ind, []
    if spec.warp > 0:
        warps.append(_random_warp(generic, V_ind, spec.warp, np.random.default_rng([spec.seed, 5])))
    if spec.caricature != 0:
        warps.append(_caricature(generic, V_ind, spec.caricature))
    for warp in warps:
        V_ind = warp(V_ind)
    individual = Mesh(V_ind, F)

    # topology: a new mesh of the same surface; remember where each target vertex came from
    Vt, F_t = _remesh(V_ind, F, spec)
    W = _source_map(Vt, individual, identical=spec.remesh == "none")
    keep = np.ones(len(F_t), dtype=bool)
    if spec.region == "face":
        keep &= _face_region_faces(F_t, W, _FACE_REGION_LAST + 1)

    # pose and unit
    axis = spec.rotation_axis if spec.rotation_axis is not None else stream["axis"].normal(size=3)
    pose = Similarity(UNITS[spec.unit], rotation_matrix(axis, np.radians(spec.rotation_deg)),
                      np.asarray(spec.translation, dtype=np.float64))
    Vt = pose.apply(Vt)
    true_landmarks = pose.apply(generic.landmark_positions(V_ind))
    scale = pose.s * generic.eye_width(generic.landmark_positions(V_ind))  # individual's w_eye, target units

    # defects: holes and raggedness are chosen on the clean surface, so noise does not move them
    region = keep.copy()
    if spec.holes:
        keep &= _holes(Vt, F_t, true_landmarks, spec, scale, stream["holes"])
    if spec.ragged:
        near_landmark = np.min(np.linalg.norm(Vt[:, None] - true_landmarks[None], axis=2), axis=1) < 0.5 * scale
        keep = _ragged(F_t, keep, stream["ragged"], near_landmark)
    if spec.noise > 0:
        Vt = Vt + stream["noise"].normal(0.0, spec.noise * scale, size=Vt.shape)
    intact = Mesh(Vt, F_t[region])  # before holes and raggedness: what coverage is judged against

    F_final, used = _keep_faces(F_t, keep)
    target = Mesh(Vt[used], F_final)
    W = W[used]

    # where the generic's vertices truly are on the target, and which of them it covers
    P_true = pose.apply(V_ind)
    on_target = closest_points(P_true, target)
    on_intact = closest_points(P_true, intact)
    covered = on_target.distance <= on_intact.distance + 1e-3 * scale
    if spec.region == "face":
        covered &= np.arange(len(P_true)) <= _FACE_REGION_LAST
    positions = np.where(covered[:, None], on_target.points, np.nan)
    faces = np.where(covered, on_target.faces, -1)
    bary = np.where(covered[:, None], on_target.bary, np.nan)
    lm = closest_points(true_landmarks, target).points

    return Individual(spec=spec, target=target, w_eye=generic.eye_width(lm), landmarks=lm,
                      covered=covered, generic_positions=positions, generic_faces=faces, generic_bary=bary,
                      pose=pose, individual=V_ind, weights=weights, warps=tuple(warps), _source_map=W.tocsr(),
                      _source=source, _unwarped=unwarped)

