"""Separate parts of an individual that are not its face's skin: eyeballs, teeth, brows or lashes modelled
apart, hair bits, floating debris.

A head from a game, a sculpt or a scan cleaned up by hand often carries them as connected parts of their own.
Fitted to, they pull the generic's lids onto the eyeball and its lips onto the teeth; carried as skin, an eyeball
is smeared by the lid closing over it. So, once the first landmark pass has said where the face is, every
connected part that holds no landmark and has a small share of the skin's area (:data:`PART_SHARE`) is left out
of the fit and moves in the expressions as such a part moves:

- a closed part (a watertight shell: an eyeball, a tooth) keeps its place (``"still"``): an eyeball does not
  move when the lid closes over it, and the upper teeth are fixed to the skull. A generic of skin alone says
  nothing of how an eyeball turns, so ``eyeLook*`` do not turn it either (said in the summary);
- a closed part below the mouth and within the jaw's reach (the lower teeth, a tongue) follows the jaw
  rigidly (``"jaw"``) in the expressions that move the jaw (``jaw*``: jawOpen, jawLeft, jawRight,
  jawForward) and keeps its place in the others (a lip or chin shape does not move the teeth): the best
  rigid motion of the fitted generic's skin between the lower lip and the chin (:func:`jaw_region`,
  :func:`jaw_motion`). On the ICT model's own lower teeth this is 7% of their motion off in jawOpen, 17%
  in jawForward and 31% in jawLeft (mean distance over mean motion); the chin alone gave 25%, 32%, 29%;
- an open part (brows, lashes, hair cards, debris) follows the skin nearest it (``"skin"``), as a vertex of
  the skin would.

A larger part without a landmark is skin (the back of a head modelled apart) unless it lies mostly away from
the generic where the first landmark pass placed it (:data:`AWAY`): a body, a pedestal or a stand beside the
head. That is left out of the fit too and keeps its place (``"still"``): fitted to, the generic's neck and
shoulders would be pulled onto it.

The user's mesh is not changed: every vertex keeps its index, and the parts' results are in the outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .mesh import Mesh, connected_parts, face_normals

__all__ = ["Part", "Parts", "separate_parts", "jaw_region", "jaw_motion", "moves_jaw", "PART_SHARE"]

#: A connected part with no landmark on it and less than this share of the skin's area is a part, not skin.
#: An ICT eyeball shell is 1.7-2.6% of the ICT skin's area, a tooth 0.1-0.5%; a separately modelled body or the back of a
#: head is larger than this.
PART_SHARE = 0.1
#: A larger part with no landmark is skin (the back of a head modelled apart) unless less than AWAY_SHARE of its area
#: lies within AWAY w_eye of the generic where the first landmark pass put it: then it is the scene around the head
#: (a body, a pedestal, a stand), left out of the fit and kept in its place.
AWAY, AWAY_SHARE = 1.0, 0.5
#: The generic's landmarks that place the jaw: a closed part whose centre lies between the heights of the mouth
#: corners and the chin and within JAW_REACH w_eye of the chin follows the jaw (the ICT model's back molars are
#: 2.4 w_eye from its chin). A generic without them has no jaw parts.
JAW_LANDMARKS = ("mouth_corner_r", "mouth_corner_l", "lower_lip", "chin")
JAW_REACH = 2.75
#: The generic's vertices within this many w_eye of the point midway between its lower lip and chin landmarks
#: carry the jaw's rigid motion (0.8 gave 8%, 28%, 14%; 1.0 11%, 23%, 16%, on the figures above).
JAW_RADIUS = 0.6


@dataclass
class Part:
    """One separate part of the individual.

    Attributes
    ----------
    vertices : (k,) ndarray of int64
        Its vertices in the individual's mesh as given.
    closed : bool
        A watertight shell (no boundary edge).
    motion : {"still", "jaw", "skin"}
        How it moves in the expressions (module docstring).
    area_share : float
        Its area over the skin's.
    scene : bool
        A large part away from the face (a body, a pedestal, a stand), not a small one beside the skin.
    """

    vertices: np.ndarray
    closed: bool
    motion: str
    area_share: float
    scene: bool = False


@dataclass
class Parts:
    """The skin the stages fit, and the parts left out of it.

    Attributes
    ----------
    skin : Mesh
        The fitting surface's skin alone (its own vertex numbering, ``skin_vertices``).
    skin_vertices : (s,) ndarray of int64
        Each skin vertex's vertex in the fitting surface.
    skin_faces : (f,) ndarray of int64
        Each skin face's face in the fitting surface.
    parts : list of Part
        Vertices in the fitting surface's numbering until :meth:`as_given` maps them to the mesh as given.
    """

    skin: Mesh
    skin_vertices: np.ndarray
    skin_faces: np.ndarray
    parts: list = field(default_factory=list)

    def vertices(self, motion: str) -> np.ndarray:
        """The parts' vertices that move so (``"still"``, ``"jaw"`` or ``"skin"``)."""
        chosen = [p.vertices for p in self.parts if p.motion == motion]
        return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)

    def said(self) -> str:
        """What was found and what each kind does, for a user."""
        scene = sum(p.scene for p in self.parts)
        count = {m: sum(p.motion == m and not p.scene for p in self.parts) for m in ("still", "jaw", "skin")}
        parts = []
        if scene:
            parts.append(f"{scene} large, away from the face (a body, a pedestal, a stand), keep their place")
        if count["still"]:
            parts.append(f"{count['still']} closed (eyeballs, upper teeth) keep their place: eyeLook* do not turn "
                         f"an eyeball, since the generic's skin carries no eye rotation")
        if count["jaw"]:
            parts.append(f"{count['jaw']} closed below the mouth (lower teeth, tongue) follow the jaw rigidly in jaw* "
                         f"expressions and keep their place in the others")
        if count["skin"]:
            parts.append(f"{count['skin']} open (brows, lashes, hair bits, debris) follow the skin nearest them")
        return (f"{len(self.parts)} separate parts beside the skin, left out of the fit: " + "; ".join(parts))

    def as_given(self, copies) -> "Parts":
        """The same parts with their vertices in the mesh as given (``copies``: each given vertex's vertex
        in the fitting surface, or None where they are the same)."""
        if copies is None:
            return self
        parts = []
        for p in self.parts:
            mask = np.zeros(int(copies.max()) + 1, dtype=bool)
            mask[p.vertices] = True
            parts.append(Part(np.flatnonzero(mask[copies]), p.closed, p.motion, p.area_share, p.scene))
        return Parts(self.skin, self.skin_vertices, self.skin_faces, parts)


def separate_parts(surface: Mesh, landmark_faces, landmarks, up, w_eye: float, landmark_names,
                   generic_points=None) -> Parts | None:
    """The parts of ``surface`` that are not skin (module docstring), or None when there are none.

    Parameters
    ----------
    surface : Mesh
        The fitting surface (:func:`facexfer.mesh.fitting_surface`).
    landmark_faces : (k,) array_like of int
        The first landmark pass's faces on ``surface``: the parts holding them are skin.
    landmarks : (k, 3) array_like
        Their positions (the jaw's are used: :data:`JAW_LANDMARKS`).
    up : (3,) array_like
        The face's up direction in the target's frame.
    w_eye : float
        The eye width, in the target's unit.
    landmark_names : list of str
        The generic's landmark names.
    generic_points : (p, 3) array_like, optional
        The generic's vertices where the first landmark pass put it (target frame): a large part without a
        landmark that lies mostly away from them is the scene (:data:`AWAY`); without them every large part
        is skin.
    """
    V, F = surface.V, surface.F
    E, counts = surface.edges()
    n_parts, label = connected_parts(E, len(V))
    if n_parts == 1:
        return None
    face_label = label[F[:, 0]]
    face_area = np.linalg.norm(face_normals(V, F, normalize=False), axis=1) / 2
    area = np.bincount(face_label, weights=face_area, minlength=n_parts)
    holds = np.zeros(n_parts, dtype=bool)
    holds[face_label[np.asarray(landmark_faces)]] = True
    # a landmark that slipped onto an eyeball does not make it skin: skin parts are the large ones holding some
    skin = holds & (area >= PART_SHARE * area[holds].max())
    large = ~skin & (area >= PART_SHARE * area[skin].sum())
    scene = np.zeros(n_parts, dtype=bool)
    if generic_points is not None and large.any():
        scene = _away(V, F, face_label, face_area, large, generic_points, w_eye)
    skin |= large & ~scene
    used = np.zeros(n_parts, dtype=bool)
    used[face_label] = True
    candidates = np.flatnonzero(used & ~skin)
    if not len(candidates):
        return None
    open_vertex = np.zeros(len(V), dtype=bool)
    open_vertex[E[counts == 1].ravel()] = True
    jaw = _jaw_test(np.asarray(landmarks, dtype=np.float64), landmark_names, np.asarray(up, dtype=np.float64), w_eye)
    parts = []
    for k in candidates:
        idx = np.flatnonzero(label == k)
        closed = not open_vertex[idx].any()
        motion = "still" if scene[k] else \
            ("jaw" if jaw is not None and jaw(V[idx].mean(axis=0)) else "still") if closed else "skin"
        parts.append(Part(idx.astype(np.int64), closed, motion, float(area[k] / area[skin].sum()), bool(scene[k])))
    keep_faces = np.flatnonzero(skin[face_label])
    used = np.zeros(len(V), dtype=bool)  # a mask, not numpy's unique: 0.008 s against 0.45 s on a big scan
    used[F[keep_faces]] = True
    keep_vertices = np.flatnonzero(used)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[keep_vertices] = np.arange(len(keep_vertices))
    return Parts(Mesh(V[keep_vertices], remap[F[keep_faces]], tolerant=True), keep_vertices, keep_faces, parts)


def _away(V, F, face_label, face_area, asked, generic_points, w_eye) -> np.ndarray:
    """(n_parts,) bool: the ``asked`` parts with less than AWAY_SHARE of their area within AWAY w_eye of
    ``generic_points`` (only their faces are queried)."""
    from scipy.spatial import cKDTree

    faces = np.flatnonzero(asked[face_label])
    area = face_area[faces]
    near = cKDTree(np.asarray(generic_points, dtype=np.float64)).query(V[F[faces]].mean(axis=1),
                                                                       distance_upper_bound=AWAY * w_eye)[0]
    total = np.bincount(face_label[faces], weights=area, minlength=len(asked))
    close = np.bincount(face_label[faces], weights=area * np.isfinite(near), minlength=len(asked))
    return asked & (close < AWAY_SHARE * np.maximum(total, 1e-300))


def _jaw_test(P, names, up, w_eye):
    """A test of a point: below the mouth corners, above the chin and within the jaw's reach of it; None
    without the jaw's landmarks."""
    if not all(n in names for n in JAW_LANDMARKS):
        return None
    r, l, _, chin = (P[list(names).index(n)] for n in JAW_LANDMARKS)
    up = up / np.linalg.norm(up)
    mouth = 0.5 * (r + l)
    return lambda c: (float(up @ (c - mouth)) < 0 < float(up @ (c - chin)) and
                      np.linalg.norm(c - chin) <= JAW_REACH * w_eye)


def jaw_region(generic) -> np.ndarray:
    """The generic's vertices whose motion is the jaw's: within :data:`JAW_RADIUS` w_eye of the point midway
    between its lower lip and chin landmarks (empty for a generic without them)."""
    if not all(n in generic.landmark_names for n in ("lower_lip", "chin")):
        return np.zeros(0, dtype=np.int64)
    P = generic.landmark_positions()
    mid = 0.5 * (P[generic.landmark_names.index("lower_lip")] + P[generic.landmark_names.index("chin")])
    return np.flatnonzero(np.linalg.norm(generic.neutral.V - mid, axis=1) <= JAW_RADIUS * generic.w_eye)


def moves_jaw(name: str) -> bool:
    """An expression that moves the jaw, by the ARKit naming that the ICT model, Live Link and facexfer share."""
    return name.lower().startswith("jaw")


def jaw_motion(fitted_V, displacement, region):
    """The best rigid motion (R, t) taking the fitted generic's ``region`` onto it displaced:
    ``x -> R x + t`` in the target's frame."""
    from .geometry import fit_similarity

    T = fit_similarity(fitted_V[region], fitted_V[region] + displacement[region], scale=False)
    return T.R, T.t
