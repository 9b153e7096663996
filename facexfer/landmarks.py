"""Stage 1: landmarks on any individual, in any pose and unit (the paper's Algorithm 1, made robust).

1. **Global pre-alignment** (:func:`prealign`). The paper assumes roughly
   aligned models; we do not. The target's scale is guessed from its extent,
   then many rotation (and scale) hypotheses are refined by trimmed,
   normal-compatible similarity ICP of the generic's face onto the target,
   coarse to fine; the lowest trimmed residual wins.
2. **Template fit.** The aligned generic is fitted to the target by the
   deformable model without landmarks (stiff, closest points only), so that
   the generic takes the individual's shape before any landmark is read.
3. **Per-landmark registration** (Algorithm 1, ``patch_icp=True``). Each
   landmark's geodesic patch (libigl ``exact_geodesic``, computed once per
   generic and cached in it) is taken from the fitted model, which looks like
   the target, and registered rigidly to the target by ICP from 9 starts (no
   shift and shifts of r/2 in the view plane); closest points must pass a 60
   degree normal test; the start with the lowest error wins; the landmark is
   moved by that transform and snapped to the target. Measured on the
   benchmark it moved landmarks away from the truth more often than towards
   it, so by default the landmarks are read off the fitted model and the
   patches only measure how well each one sits (``Landmarks.errors``).

Given a model already fitted with landmarks, the same function runs the
refinement pass (the paper's Fig. 5): the fit is continued for two steps
without its landmark term, so that the surface, not the first pass, decides
where the features are, and the landmarks are read off that.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._checks import is_count, is_positive
from .deform import RELEASE_STEPS, FitResult, Schedule, _target_index, fit, release_landmarks
from .errors import FacexferError
from .generic import EYE_CORNERS, GenericModel
from .geometry import Similarity, barycentric, fit_similarity, onto_vertex_planes, rotation_matrix, sample_points
from .mesh import Mesh, _LastMeshMemo, connected_parts, face_normals

__all__ = ["Landmarks", "prealign", "mirror_residual", "detect_landmarks", "patches", "LandmarkError", "DEFAULT_RADIUS"]

_COS_60 = 0.5
#: Fewer target vertices than this cannot hold 20 landmark patches.
MIN_VERTICES = 300
#: A pre-alignment residual above this (w_eye) flags the target as not looking like the generic's face.
MAX_RESIDUAL = 0.15
#: Patch radius in units of the generic's w_eye (the paper: 0.06). Chosen by measurement (docs/method.md).
DEFAULT_RADIUS = 0.5
#: Triangles of the coarse generic the template fit runs on.
TEMPLATE_COARSE_FACES = 4000
#: Annealing steps of the template fit.
TEMPLATE_STEPS = 10
#: The refinement pass continues the fit for this many of the default schedule's last steps, without landmarks.
REFINE_STEPS = RELEASE_STEPS
#: Iterations of the pre-alignment's last ICP, of the generic's face alone (15 left a posed generic's
#: landmarks 4% of w_eye from their place, against under 2% with 30).
FACE_ICP_ITERATIONS = 30
#: At most this many points of each patch take part in its registration (evenly sampled).
PATCH_POINTS = 80
#: The ICPs' k-d queries may return a vertex up to (1 + KD_EPS) times farther than the nearest: the tangent
#: plane there is as good a closest point, and the landmark stage costs a tenth less (87.5% of the landmarks
#: within 8% on 20 individuals either way: one moved out on decimated-0, one in on face-0).
KD_EPS = 1.0


class LandmarkError(FacexferError, ValueError):
    """The target cannot carry the landmarks (not a face, or far too small)."""


@dataclass
class Landmarks:
    """Landmarks found on a target.

    Attributes
    ----------
    names : list of str
    positions : (k, 3) ndarray
        On the target, in its own frame and unit.
    faces : (k,) ndarray of int64
        Target triangle holding each landmark.
    barycentric : (k, 3) ndarray
        Barycentric coordinates in that triangle.
    errors : (k,) ndarray
        Per-landmark registration error (RMS patch distance, in w_eye).
    alignment : Similarity
        Generic -> target similarity found by the pre-alignment.
    residual : float
        Trimmed RMS distance of the pre-alignment, in w_eye.
    low_confidence : bool
        True when the target does not look like the generic's face (see ``reason``); in the pipeline's final
        landmarks also when the fit stretched the generic's face unevenly
        (:data:`facexfer.deform.MAX_UNEVEN_STRETCH`), where the benchmark measures fits less accurate.
    reason : str
    refit : FitResult or None
        The refinement pass only: the continued fit the landmarks were read off (see
        :func:`detect_landmarks`); the pipeline's final fitted model.
    extra : dict
        ``"fitted"``: the model (n_generic, 3) the landmarks were read off (the template fit in the first
        pass), for the viewer.
    """

    names: list
    positions: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray
    errors: np.ndarray
    alignment: Similarity
    residual: float
    low_confidence: bool = False
    reason: str = ""
    refit: FitResult | None = None
    extra: dict = field(default_factory=dict)

    def __repr__(self) -> str:  # what they are, not every array (a notebook shows a result's repr)
        return (f"Landmarks({len(self.names)} landmarks, residual={self.residual:.3f} w_eye, "
                f"low_confidence={self.low_confidence}{', reason=' + repr(self.reason) if self.reason else ''})")

    def as_dict(self) -> dict:
        """The landmarks as JSON takes them (``landmarks.json``): names, positions, faces, barycentric
        coordinates, errors, residual and the low-confidence flag with its reason."""
        return {"names": list(self.names), "positions": self.positions.tolist(), "faces": self.faces.tolist(),
                "barycentric": self.barycentric.tolist(), "errors": self.errors.tolist(),
                "residual": self.residual, "low_confidence": self.low_confidence, "reason": self.reason}


class _Surface:
    """Fast approximate closest points on a mesh: nearest vertex (k-d tree), then its tangent plane.

    Exact closest points (libigl's AABB) cost about 3 microseconds a query; this costs a tenth of that
    and is what ICP needs: the projection onto the nearest vertex's tangent plane is within a fraction
    of an edge length of the surface point. Final snapping uses the exact query.
    """

    def __init__(self, mesh: Mesh, _parts=None):
        from scipy.spatial import cKDTree

        self.mesh = mesh
        if _parts is None:
            _parts = mesh.V, mesh.matching_normals(), mesh.boundary_mask()
        self.V, self.vn, self.boundary = _parts
        self.kd = cKDTree(self.V)

    def coarse(self, count: int) -> "_Surface":
        """The same surface seen through at most ``count`` of its vertices (for coarse ICP stages).

        A k-d query from far off (a bad hypothesis) visits many nodes; a small tree keeps it cheap.
        """
        idx = sample_points(self.V, count, 3)
        return _Surface(self.mesh, (self.V[idx], self.vn[idx], self.boundary[idx]))

    def closest(self, P, bound: float = np.inf):
        """(distance, nearest vertex, closest point on its tangent plane) for points P (k, 3).

        Points with no vertex within ``bound`` get distance inf (and vertex 0): a bounded k-d query
        gives up early, which is what makes bad ICP hypotheses (points far from the mesh) cheap.
        """
        dv, v = self.kd.query(P, distance_upper_bound=bound, eps=KD_EPS)
        far = ~np.isfinite(dv)
        v[far] = 0
        C = onto_vertex_planes(P, self.V, self.vn, v)
        d = np.linalg.norm(P - C, axis=1)
        d[far] = np.inf
        return d, v, C

    def snap(self, P):
        """Exact closest points: (faces, barycentric, points)."""
        # the AABB tree every stage shares for this target
        _, faces, C = _target_index(self.mesh).tree.squared_distance(self.mesh.V, self.mesh.F, np.ascontiguousarray(P))
        bary = np.clip(barycentric(C, self.mesh, faces), 0, 1)
        return faces.astype(np.int64), bary / bary.sum(axis=1, keepdims=True), C


_surface = _LastMeshMemo(_Surface)  # both landmark passes use one k-d tree of the target


def _subsample(n: int, count: int, seed: int = 0) -> np.ndarray:
    """At most ``count`` of ``n`` indices at random, by index: for the generic's own points, whose order is its
    own (the target's are drawn by :func:`facexfer.geometry.sample_points`)."""
    idx = np.arange(n)
    if n > count:
        idx = np.sort(np.random.default_rng(seed).choice(n, count, replace=False))
    return idx


def _icp_similarities(gen: _Surface, g_idx, tgt: _Surface, t_idx, Ts: list, iterations: int, trim: float,
                      tau: float) -> list:
    """Symmetric, trimmed, normal-compatible similarity ICP between generic and target samples.

    Generic points find the target (works when the target has more: neck, shoulders) and target
    points find the generic (works when the target has less: a face crop); each side keeps its
    closest ``trim`` fraction of normal-compatible pairs. ``tau`` is in generic units. All the
    hypotheses ``Ts`` run together (one k-d query per side and iteration); returns a list of
    (error, similarity), error inf for a hypothesis that ran out of pairs.
    """
    P, PN = gen.V[g_idx], gen.vn[g_idx]
    Q, QN = tgt.V[t_idx], tgt.vn[t_idx]
    s = np.array([T.s for T in Ts])
    R = np.stack([T.R for T in Ts])
    t = np.stack([T.t for T in Ts])
    H = len(Ts)
    err = np.full(H, np.inf)
    alive = np.ones(H, dtype=bool)
    for _ in range(iterations):
        h = np.flatnonzero(alive)
        if not len(h):
            break
        sh, Rh, th = s[h], R[h], t[h]
        X = sh[:, None, None] * np.einsum("hij,pj->hpi", Rh, P) + th[:, None, :]           # generic -> target
        d1, v1, C1 = tgt.closest(X.reshape(-1, 3), 2.0 * tau * sh.max())
        d1, v1, C1 = d1.reshape(len(h), -1) / sh[:, None], v1.reshape(len(h), -1), C1.reshape(X.shape)
        ok1 = (np.einsum("hij,pj,hpi->hp", Rh, PN, tgt.vn[v1]) > _COS_60) & (d1 < tau)
        Y = np.einsum("hji,hpj->hpi", Rh, Q[None] - th[:, None, :]) / sh[:, None, None]      # target -> generic
        d2, v2, C2 = gen.closest(Y.reshape(-1, 3), 2.0 * tau)
        d2, v2, C2 = d2.reshape(len(h), -1), v2.reshape(len(h), -1), C2.reshape(Y.shape)
        ok2 = (np.einsum("hji,pj,hpi->hp", Rh, QN, gen.vn[v2]) > _COS_60) & (d2 < tau)
        k1, w1 = _trimmed_rows(d1, ok1, trim)
        k2, w2 = _trimmed_rows(d2, ok2, trim)
        enough = (w1.sum(axis=1) >= 10) & (w2.sum(axis=1) >= 10)
        err[h[~enough]] = np.inf
        alive[h[~enough]] = False
        if not enough.any():
            break
        h, k1, w1, k2, w2 = h[enough], k1[enough], w1[enough], k2[enough], w2[enough]
        X, C1, C2, sh, Rh, th = X[enough], C1[enough], C2[enough], sh[enough], Rh[enough], th[enough]
        r = np.arange(len(h))[:, None]
        e1 = np.where(w1, np.take_along_axis(d1[enough], k1, axis=1), 0.0)
        e2 = np.where(w2, np.take_along_axis(d2[enough], k2, axis=1), 0.0)
        err[h] = np.sqrt(0.5 * ((e1 ** 2).sum(1) / w1.sum(1) + (e2 ** 2).sum(1) / w2.sum(1)))
        # pairs in the target frame: (moved generic point, target point), each side as in the one-at-a-time ICP
        C2t = sh[:, None, None] * np.einsum("hij,hpj->hpi", Rh, C2[r, k2]) + th[:, None, :]
        src = np.concatenate([X[r, k1], C2t], axis=1)
        dst = np.concatenate([C1[r, k1], np.broadcast_to(Q[k2], C2t.shape)], axis=1)
        ds, dR, dt = _similarity_fits(src, dst, np.concatenate([w1, w2], axis=1).astype(np.float64))
        s[h], R[h], t[h] = ds * sh, dR @ Rh, ds[:, None] * np.einsum("hij,hj->hi", dR, th) + dt
    return [(float(e), Similarity(float(s[k]), R[k], t[k])) for k, e in enumerate(err)]


def _trimmed_rows(d, ok, trim):
    """Per row, the indices of the closest ``trim`` fraction of valid pairs, and which of them are valid."""
    count = max(3, int(trim * d.shape[1]))
    order = np.argsort(np.where(ok, d, np.inf), axis=1, kind="stable")[:, :count]
    return order, np.take_along_axis(ok, order, axis=1)


#: The axes of the rotation hypotheses: the coordinate axes and the cube's diagonals, both ways.
_AXES = [np.eye(3)[i] * s for i in range(3) for s in (1, -1)] + [
    np.array([a, b, c]) / np.sqrt(3) for a in (1, -1) for b in (1, -1) for c in (1, -1)]


def _rotations(turn: np.ndarray | None = None) -> list[np.ndarray]:
    """Rotation hypotheses: identity and 40 degrees about 14 axes (covers 45 degrees anywhere), each
    after ``turn`` if given."""
    local = [np.eye(3)] + [rotation_matrix(ax, np.radians(40.0)) for ax in _AXES]
    return local if turn is None else [R @ turn for R in local]


def _quarter_turns() -> list[np.ndarray]:
    """The 23 rotations other than the identity that take the coordinate axes onto themselves (a model
    exported Z-up, facing another axis, or upside down)."""
    import itertools

    turns = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0 and not np.allclose(R, np.eye(3)):
                turns.append(R)
    return turns


#: Pre-alignment scale hypotheses, as multiples of the target's extent over the generic's (bounding-box
#: diagonals): 1 for a target as big as the generic (a head, or the benchmark's face crops, which reach the
#: ears: 0.8 of it), 0.6 for one that is bigger (more neck and shoulders).
PREALIGN_SCALES = (0.6, 1.0)
#: Tried as well only when those leave a residual above :data:`MAX_RESIDUAL`: a face mask that ends in front
#: of the ears has 0.4-0.5 of a head's extent. Tried always, they cost landmarks on two of the benchmark's
#: face crops (docs/method.md).
PREALIGN_SMALL_SCALES = (1 / 0.6, 1 / 0.4)
#: Tried as well only when those leave a residual above :data:`MAX_RESIDUAL`, and kept if the face it finds is more
#: nearly mirror-symmetric (:func:`mirror_residual`): a head much bigger than its features (a strong identity:
#: stronger-2's head is 1.4 times the generic's for the same eye width) lies between the two first guesses, and
#: the trimmed ICP from 0.6 settles on a shrunken generic 2.9 w_eye to one side, at a residual (0.249) hardly above
#: that of the pose from 0.8 (0.245, 0.49 w_eye off): the residual cannot choose, the symmetry can (docs/method.md).
#: Tried always, they move the pose of half the benchmark's individuals.
PREALIGN_MIDDLE_SCALES = (0.8,)

#: Pre-alignment stages: (hypotheses kept after it, sample points, k-d tree vertices (None: all), ICP iterations,
#: trimmed fraction, distance bound in w_eye). Keeping one hypothesis after the second stage instead of two gave
#: the same landmarks on all 34 benchmark individuals and saves a fifth of the landmark stage's time. The last
#: stage's 15 iterations instead of 30 gave 87.2% of the landmarks within 8% against 86.0% on 20 individuals,
#: for a tenth less time (the face ICP that follows converges the pose: :data:`FACE_ICP_ITERATIONS`), and the
#: second stage's 250 points instead of 400 87.5%, for another tenth.
_PREALIGN_STAGES = [(12, 150, 1000, 3, 0.6, 2.0), (1, 250, 3000, 10, 0.7, 1.0), (1, 1000, None, 15, 0.7, 0.5)]
#: A target turned by more than 45 degrees: how many of the quarter turns' searches reach the last stage.
PREALIGN_TURNS_KEPT = 3
#: A pose turned more than this (degrees) from the target's axes was reached by ICP from a hypothesis up to
#: 45 degrees away, and such a long way stops short: on the NIOSH heads turned at random (81-176 degrees) the
#: poses ended up to 0.28 w_eye off, at residuals of 0.07-0.135 against 0.06 unturned. The search is run again
#: around it (:data:`POLISH_TURN_DEG`), which ends them within 0.011 w_eye. Done always, it moved the poses of
#: the benchmark's individuals both ways (6 better, 6 worse by more than 0.01 w_eye), so it is kept to these.
POLISH_BEYOND_DEG = 45.0
#: The re-search's hypotheses: the pose, and the pose turned by this many degrees about 14 axes through the face.
POLISH_TURN_DEG = 20.0
#: ... taken if its mirror residual (:func:`mirror_residual`) is at most this much (w_eye) above the pose's: the
#: turned NIOSH heads' went from 0.003-0.05 to 0.001-0.003; 0.005 is its noise between two right poses.
POLISH_MIRROR = 0.005


def prealign(generic: GenericModel, target: Mesh, _target: _Surface | None = None,
             _generic: _Surface | None = None) -> tuple[Similarity, float]:
    """Similarity that takes the generic onto the target, and its trimmed RMS residual in w_eye.

    Works for any rotation up to 45 degrees (beyond, see below), any translation and unit, and targets
    that are a face only or a head with neck and shoulders: hypotheses of rotation (15), scale
    (:data:`PREALIGN_SCALES`) and placement (2) are refined by symmetric trimmed ICP in rounds of
    successive halving (:data:`_PREALIGN_STAGES`: all of them together, briefly, on small samples and
    small k-d trees, the best ones longer on larger ones); the lowest residual wins, and a last ICP of
    the generic's face alone fixes the pose. If that leaves a residual above :data:`MAX_RESIDUAL`, a scale
    between the first two (:data:`PREALIGN_MIDDLE_SCALES`) is tried, and kept if the face it finds is more nearly
    mirror-symmetric (:func:`mirror_residual`); then the
    scales of a small face mask (:data:`PREALIGN_SMALL_SCALES`) are tried too, and kept if their residual
    is within it; if still above, the search runs again around each of the 23 quarter turns of the axes
    (a head exported Z-up, lying down, facing away: about 3 s more), kept on the same condition. A pose
    turned more than :data:`POLISH_BEYOND_DEG` from the target's axes is searched again around itself
    (:data:`POLISH_TURN_DEG`), kept if its residual is lower and its face as mirror-symmetric
    (:data:`POLISH_MIRROR`). The first guess's size and centre are the target's main part's
    (:meth:`Mesh.main_part`).
    """
    tgt = _target or _Surface(target)
    gen = _generic or _Surface(generic.neutral)
    T, err = _prealign(generic, target, tgt, gen, PREALIGN_SCALES)
    if err > MAX_RESIDUAL:
        T_middle, err_middle = _prealign(generic, target, tgt, gen, PREALIGN_MIDDLE_SCALES)
        if mirror_residual(generic, T_middle, tgt) < mirror_residual(generic, T, tgt):
            T, err = T_middle, err_middle
    if err > MAX_RESIDUAL:
        T_small, err_small = _prealign(generic, target, tgt, gen, PREALIGN_SMALL_SCALES)
        # taken if it makes the target look like a face, or, as the middle scale, if it puts the midplane
        # through the face better: on a strong identity (strong-1, 0.21) a shrunken generic scored lower (0.20)
        # two eye widths from the face, where the midplane lies off it
        if err_small <= MAX_RESIDUAL or mirror_residual(generic, T_small, tgt) < mirror_residual(generic, T, tgt):
            T, err = T_small, err_small
    if err > MAX_RESIDUAL:
        # a target turned by more than 45 degrees (exported Z-up, lying down, upside down): the same search
        # around each quarter turn of the axes, taken only if it makes the target look like a face (on
        # strong-2, 0.228, a turn scored 0.222 two eye widths off)
        T_turn, err_turn = _prealign(generic, target, tgt, gen, PREALIGN_SCALES, _quarter_turns())
        if err_turn <= MAX_RESIDUAL:
            T, err = T_turn, err_turn
    if _turned_by(T.R) > POLISH_BEYOND_DEG:
        T_near, err_near = _polish(generic, T, tgt, gen)
        # a lower residual alone can be a wrong pose (a turn of strong-2 two eye widths off): its face must be
        # as symmetric about the generic's midplane (a pose the middle or small scales took by symmetry stays)
        if err_near < err and mirror_residual(generic, T_near, tgt) <= mirror_residual(generic, T, tgt) + POLISH_MIRROR:
            T, err = T_near, err_near
    return T, err


def _turned_by(R: np.ndarray) -> float:
    """The angle of a rotation, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _polish(generic: GenericModel, T: Similarity, tgt: "_Surface", gen: "_Surface") -> tuple[Similarity, float]:
    """The pre-alignment's later stages again, from ``T`` and ``T`` turned about the face's centre."""
    centre = T.apply(generic.landmark_positions().mean(axis=0))
    turns = [rotation_matrix(ax, np.radians(POLISH_TURN_DEG)) for ax in _AXES]
    hypotheses = [T] + [Similarity(T.s, Q @ T.R, Q @ (T.t - centre) + centre) for Q in turns]
    scored = [(0.0, H) for H in hypotheses]
    for params in _PREALIGN_STAGES[1:]:
        scored = _stage(gen, tgt, [H for _, H in scored], generic.w_eye, *params)
    return _face_pose(generic, gen, tgt, *scored[0])


#: The mirror residual: target points within this many eye widths of the face's midpoint, at most this many of
#: them, the closest share kept.
MIRROR_RADIUS, MIRROR_POINTS, MIRROR_TRIM = 2.5, 2000, 0.8


def mirror_residual(generic: GenericModel, alignment: Similarity, target) -> float:
    """How far the target's face is from its own mirror image across the generic's midplane placed by
    ``alignment`` (trimmed RMS distance in w_eye; a point with no target within one eye width counts as one).

    The midplane halves the eye corners (:data:`facexfer.generic.EYE_CORNERS`): it passes through their centre,
    across the line from the right eye's corners to the left's. A face is nearly symmetric, so a pose that puts
    the midplane through the face reads low whatever the face's shape, and one that puts it to one side reads
    high (stronger-2: 0.006 at its true pose, 0.043 at a pose 0.5 w_eye off, 0.137 at one 2.9 w_eye off).

    Parameters
    ----------
    generic : GenericModel
    alignment : Similarity
        Generic -> target.
    target : Mesh or _Surface

    Returns
    -------
    float
    """
    tgt = target if isinstance(target, _Surface) else _surface(target)
    P = generic.landmark_positions()
    at = {n: P[k] for k, n in enumerate(generic.landmark_names)}
    (r_out, r_in), (l_in, l_out) = ((at[a], at[b]) for a, b in EYE_CORNERS)
    centre = alignment.apply(np.mean([r_out, r_in, l_in, l_out], axis=0))
    across = alignment.R @ (l_in + l_out - r_in - r_out)
    across /= np.linalg.norm(across)
    w = alignment.s * generic.w_eye
    near = np.flatnonzero(np.linalg.norm(tgt.V - centre, axis=1) < MIRROR_RADIUS * w)
    if len(near) == 0:
        return np.inf
    Q = tgt.V[near[sample_points(tgt.V[near], MIRROR_POINTS, 4)]]
    mirrored = Q - 2.0 * ((Q - centre) @ across)[:, None] * across
    d = np.minimum(tgt.closest(mirrored, w)[0], w)
    d = np.sort(d)[:max(1, int(MIRROR_TRIM * len(d)))]
    return float(np.sqrt(np.mean(d ** 2)) / w)


#: :func:`_head_frames`: a part of the scene is tried as the head on its own where it has at least this share of
#: the scene's vertices or area, at most this many of them.
HEAD_PART_SHARE, HEAD_PARTS = 0.05, 3


def _head_frames(target: Mesh) -> list:
    """Where the head may be, as (centre, size: the box diagonal): the scene's main part (:meth:`Mesh.main_part`);
    and where that is several sizable parts (at least :data:`HEAD_PART_SHARE` of its vertices or of its area), each
    of them, the most vertices first (at most :data:`HEAD_PARTS`), on its own: a wall, backdrop or second object
    beside the head, larger than it, had set every hypothesis's centre and scale off the head."""
    mask = target.main_part()
    main = target.V[mask]
    frames = [(main.mean(axis=0), float(np.linalg.norm(np.ptp(main, axis=0))))]
    count, label = connected_parts(target.edges()[0], target.n_vertices)
    if count == 1:
        return frames
    used = np.zeros(target.n_vertices, dtype=bool)
    used[target.F.ravel()] = True
    sizes = np.bincount(label[mask & used], minlength=count)
    inside = mask[target.F[:, 0]]
    area = np.bincount(label[target.F[inside, 0]], minlength=count,
                       weights=np.linalg.norm(face_normals(target.V, target.F[inside], normalize=False), axis=1))
    # sizable by its vertices (a dense scan) or by its area (a wall of a few big triangles)
    sizable = (sizes >= HEAD_PART_SHARE * sizes.sum()) | (area >= HEAD_PART_SHARE * area.sum())
    parts = [k for k in np.argsort(-sizes, kind="stable") if sizable[k]][:HEAD_PARTS]
    if len(parts) < 2:
        return frames
    for k in parts:
        part = target.V[(label == k) & used]
        frames.append((part.mean(axis=0), float(np.linalg.norm(np.ptp(part, axis=0)))))
    return frames


def _prealign(generic: GenericModel, target: Mesh, tgt: _Surface, gen: _Surface, scales,
              turns=(None,)) -> tuple[Similarity, float]:
    gV = generic.neutral.V
    size = np.linalg.norm(np.ptp(gV, axis=0))
    g_centre = gV.mean(axis=0)
    face_centre = generic.landmark_positions().mean(axis=0)
    # one group of hypotheses per turn (rotation, scale, the target's centre as the head's or the face's), from
    # each place the head may be
    groups = [[Similarity(base / size * k, R, t_centre - base / size * k * (R @ anchor))
               for t_centre, base in _head_frames(target)
               for R in _rotations(turn) for k in scales for anchor in (g_centre, face_centre)] for turn in turns]
    w = generic.w_eye
    # successive halving: every hypothesis briefly on small samples and small trees, the best few longer
    # on larger ones (a k-d query from a bad hypothesis, far from the surface, is what costs); with several
    # turns, each turn's group is halved on its own, and the best turns' survivors meet in the last stage
    *early, last = _PREALIGN_STAGES
    scored = [[(0.0, T) for T in group] for group in groups]
    for params in early:
        scored = [_stage(gen, tgt, [T for _, T in group], w, *params) for group in scored]
    scored.sort(key=lambda group: group[0][0])
    scored = _stage(gen, tgt, [T for group in scored[:PREALIGN_TURNS_KEPT] for _, T in group], w, *last)
    return _face_pose(generic, gen, tgt, *scored[0])


def _stage(gen: "_Surface", tgt: "_Surface", hypotheses, w: float, keep, points, tree, iterations, trim, tau):
    """One stage of the successive halving (:data:`_PREALIGN_STAGES`): its best ``keep`` (error, similarity)."""
    g_s, t_s = (gen, tgt) if tree is None else (gen.coarse(tree), tgt.coarse(tree))
    g_idx, t_idx = _subsample(len(g_s.V), points), sample_points(t_s.V, points, 1)
    return sorted(_icp_similarities(g_s, g_idx, t_s, t_idx, hypotheses, iterations, trim, tau * w),
                  key=lambda e: e[0])[:keep]


def _face_pose(generic: GenericModel, gen: "_Surface", tgt: "_Surface", err: float, T: Similarity):
    """Last, the face alone decides (the back of the head says little about where the features are): the pose
    and its residual in w_eye, the worse of the search's and the face's."""
    w = generic.w_eye
    gV = generic.neutral.V
    face = np.flatnonzero(np.linalg.norm(gV - generic.landmark_positions().mean(axis=0), axis=1) < 3.0 * w)
    face = face[_subsample(len(face), 2000, 2)]
    T_face, err_face = _icp_face(gen, face, tgt, T, FACE_ICP_ITERATIONS, 0.8, 0.3 * w)
    return T_face, max(err, err_face) / w if np.isfinite(err_face) else err / w


def _icp_face(gen: _Surface, g_idx, tgt: _Surface, T: Similarity, iterations: int, trim: float, tau: float):
    """One-sided trimmed similarity ICP of generic points (the face) onto the target."""
    P, PN = gen.V[g_idx], gen.vn[g_idx]
    err = np.inf
    for _ in range(iterations):
        X = T.apply(P)
        d, v, C = tgt.closest(X, 2.0 * tau * T.s)
        ok = (np.einsum("ij,ij->i", PN @ T.R.T, tgt.vn[v]) > _COS_60) & (d < tau * T.s) & ~tgt.boundary[v]
        order, valid = _trimmed_rows((d / T.s)[None], ok[None], trim)
        keep = order[0][valid[0]]
        if len(keep) < 10:
            break
        err = float(np.sqrt(np.mean((d[keep] / T.s) ** 2)))
        T = T.then(fit_similarity(X[keep], C[keep]))
    return T, err


# -- geodesic patches ----------------------------------------------------------

def _nearest_vertex(generic: GenericModel, k: int) -> int:
    f = generic.landmark_faces[k]
    return int(generic.neutral.F[f][np.argmax(generic.landmark_bary[k])])


#: The detected eye width over the one the pre-alignment's scale implies must lie within this factor, or the result
#: is low confidence. Measured: 0.88-1.15 on 43 benchmark and held-out individuals, 1.00-1.03 on the NIOSH heads and
#: their face masks; a face cut in half through the nose 0.54-0.69 (one eye's corners land on the other side).
MAX_EYE_RATIO = 1.33
#: The patch radius (w_eye) a landmark's neighbourhood may have: smaller holds too few triangles of a face mesh
#: to register, larger is most of the face (and slow to compute exactly).
MIN_RADIUS, MAX_RADIUS = 0.1, 2.0


def patches(generic: GenericModel, radius: float = DEFAULT_RADIUS) -> list[np.ndarray]:
    """Vertex indices of each landmark's geodesic neighbourhood (radius in w_eye), cached in the generic.

    Exact geodesics (libigl ``exact_geodesic``) are computed on the part of the mesh within the
    same Euclidean radius, which contains the whole geodesic ball, so the result is exact and fast.
    """
    import igl

    key = f"landmarks/patches_r{radius:.4f}"
    if key + "/indices" not in generic.cache:
        V, F = generic.neutral.V, generic.neutral.F
        r = radius * generic.w_eye
        flat, offsets = [], [0]
        for k in range(len(generic.landmark_names)):
            src = _nearest_vertex(generic, k)
            near = np.linalg.norm(V - V[src], axis=1) <= r * 1.01
            # the triangles within the radius, and always the landmark's own: on a coarse generic whose triangles
            # are larger than the patch none may be within it, and libigl would get a source outside its mesh
            faces = np.flatnonzero(near[F].all(axis=1) | (F == src).any(axis=1))
            sub_v = np.unique(F[faces])
            remap = np.full(len(V), -1)
            remap[sub_v] = np.arange(len(sub_v))
            SF = remap[F[faces]]
            d = igl.exact_geodesic(V[sub_v], SF, np.array([remap[src]]), np.array([], dtype=np.int64),
                                   np.arange(len(sub_v)), np.array([], dtype=np.int64))
            idx = sub_v[np.asarray(d) <= r]
            flat.append(idx)
            offsets.append(offsets[-1] + len(idx))
        generic.cache[key + "/indices"] = np.concatenate(flat).astype(np.int64)
        generic.cache[key + "/offsets"] = np.array(offsets, dtype=np.int64)
    flat, off = generic.cache[key + "/indices"], generic.cache[key + "/offsets"]
    return [flat[off[i]:off[i + 1]] for i in range(len(off) - 1)]


def _patch_errors(P, N, R, t, target: _Surface, tau: float) -> np.ndarray:
    """RMS distance to the target of the patch moved by each rigid (R (k,3,3), t (k,3)): (k,).

    Normal-incompatible or boundary pairs count as ``tau``.
    """
    X = np.einsum("kij,pj->kpi", R, P) + t[:, None, :]
    d, v, _ = target.closest(X.reshape(-1, 3))
    d, v = d.reshape(len(R), -1), v.reshape(len(R), -1)
    ok = (np.einsum("kij,pj,kpi->kp", R, N, target.vn[v]) > _COS_60) & ~target.boundary[v]
    return np.sqrt(np.mean(np.where(ok, np.minimum(d, tau), tau) ** 2, axis=1))


def _similarity_fits(X, C, w, scale: bool = True):
    """Batched weighted least-squares similarities (Umeyama) taking X (k,p,3) onto C (k,p,3): (s, R, t)."""
    wsum = w.sum(axis=1)
    mu_x = np.einsum("kp,kpi->ki", w, X) / wsum[:, None]
    mu_c = np.einsum("kp,kpi->ki", w, C) / wsum[:, None]
    A = X - mu_x[:, None]
    cov = np.einsum("kp,kpi,kpj->kij", w, C - mu_c[:, None], A)
    U, S, Vt = np.linalg.svd(cov)
    D = np.ones((len(X), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    D[D == 0] = 1.0
    R = U @ (D[:, :, None] * Vt)
    s = (S * D).sum(axis=1) / np.einsum("kp,kpi,kpi->k", w, A, A) if scale else np.ones(len(X))
    return s, R, mu_c - s[:, None] * np.einsum("kij,kj->ki", R, mu_x)


def _rigid_fits(X, C, w):
    """Batched weighted least-squares rotations and translations taking X (k,p,3) onto C (k,p,3)."""
    _, R, t = _similarity_fits(X, C, w, scale=False)
    return R, t


def _register_patch(P, N, target: _Surface, view: Similarity, shift: float, iterations: int, tau: float,
                    axes=np.eye(3)):
    """Algorithm 1 for one landmark: rigid ICP of patch points P (normals N) from 9 starts.

    The 9 starts (no shift, and shifts of ``shift`` along the view plane's axes) run together, one
    k-d query per iteration for all of them. Returns (error, transform) of the start with the lowest
    final error, and the error of not moving.
    """
    right, up = view.R @ axes[:, 0], view.R @ axes[:, 1]  # the face's left and up, in the target frame
    t = np.array([(dx * right + dy * up) * shift for dx in (-1, 0, 1) for dy in (-1, 0, 1)])
    R = np.repeat(np.eye(3)[None], len(t), axis=0)
    active = np.ones(len(t), dtype=bool)
    for _ in range(iterations):
        X = np.einsum("kij,pj->kpi", R, P) + t[:, None, :]
        d, v, C = target.closest(X.reshape(-1, 3))
        d, v, C = d.reshape(len(t), -1), v.reshape(len(t), -1), C.reshape(X.shape)
        ok = (np.einsum("kij,pj,kpi->kp", R, N, target.vn[v]) > _COS_60) & (d < tau) & ~target.boundary[v]
        active &= ok.sum(axis=1) >= 3  # a start with too few pairs stops where it is
        if not active.any():
            break
        a = np.flatnonzero(active)
        dR, dt = _rigid_fits(X[a], C[a], ok[a].astype(np.float64))
        R[a] = dR @ R[a]
        t[a] = np.einsum("kij,kj->ki", dR, t[a]) + dt
    errors = _patch_errors(P, N, R, t, target, tau)
    k = int(np.argmin(errors))
    still = _patch_errors(P, N, np.eye(3)[None], np.zeros((1, 3)), target, tau)[0]
    return float(errors[k]), Similarity(1.0, R[k], t[k]), float(still)


def detect_landmarks(generic: GenericModel, target: Mesh, fitted=None, *, radius: float = DEFAULT_RADIUS,
                     iterations: int = 8, alignment: Similarity | None = None, patch_icp: bool = False,
                     accept: float = 0.4) -> Landmarks:
    """Find the generic's landmarks on ``target``.

    Parameters
    ----------
    generic : GenericModel
    target : Mesh
    fitted : Mesh or (n, 3) array, optional
        A model already fitted to the target with landmarks (generic topology, target frame), such
        as ``fit(...).mesh``. Given, this is the refinement pass: the fit is continued without its
        landmark term (:data:`REFINE_STEPS` steps), the landmarks are read off it, and the continued fit
        is returned as ``Landmarks.refit``. Otherwise the generic is pre-aligned and template-fitted first.
    radius : float
        Patch radius in w_eye of the generic.
    iterations : int
        ICP iterations per start.
    alignment : Similarity, optional
        Skip the global pre-alignment and use this generic -> target similarity.
    patch_icp : bool
        Move each landmark by its patch registration (Algorithm 1). Off by default: measured on the
        benchmark, the rigid patch ICP moved landmarks away from the truth more often than towards
        it (docs/method.md).
    accept : float
        With ``patch_icp``, a landmark is moved only if that lowers its patch's error to at most
        ``accept`` times the error of not moving it.

    Returns
    -------
    Landmarks
        ``errors`` holds each landmark's patch error (RMS distance of its patch on the model to the
        target, in w_eye; after the registration with ``patch_icp``).

    Raises
    ------
    LandmarkError
        The target is far too small to hold the patches.
    MeshError
        The target is a triangle soup or inside out (:func:`facexfer.mesh.surface_problem`).
    ValueError
        ``fitted`` is not in the generic's vertex count.
    """
    from .deform import _check_fit_inputs

    _check_fit_inputs(generic, target, alignment=alignment)
    if not (is_positive(radius) and MIN_RADIUS <= radius <= MAX_RADIUS):
        raise ValueError(f"radius must be a number of eye widths in [{MIN_RADIUS}, {MAX_RADIUS}] (default "
                         f"{DEFAULT_RADIUS}); got {radius!r}")
    if not is_count(iterations, 1):
        raise ValueError(f"iterations must be an integer of at least 1; got {iterations!r}")
    if not (is_positive(accept) and accept <= 1):
        raise ValueError(f"accept must be a number in (0, 1]; got {accept!r}")
    if target.n_vertices < MIN_VERTICES:
        raise LandmarkError(f"target has only {target.n_vertices} vertices: far too few to hold the landmark "
                            f"patches (at least {MIN_VERTICES} expected; a face scan has thousands)")
    first = fitted is None
    refit = None
    if not first:
        # the fit released from its landmarks (it checks the model's size): 85.0% of the landmarks within 8%
        # of w_eye before, 88.2% after on 20 benchmark individuals (docs/method.md); also the refit
        refit = release_landmarks(generic, target, fitted, REFINE_STEPS)
    tgt = _surface(target)
    residual = 0.0
    if alignment is None:
        alignment, residual = prealign(generic, target, tgt)
    w = alignment.s * generic.w_eye  # the eye width in target units, as far as the alignment knows
    extent = np.linalg.norm(np.ptp(target.V, axis=0))
    if extent < 2.0 * w:
        raise LandmarkError(f"target is far too small to hold the landmark patches: its extent is "
                            f"{extent / w:.2f} eye widths after alignment (a face is about 7)")
    FV = _template_fit(generic, target, alignment) if first else refit.mesh.V
    lm_fitted = generic.landmark_positions(FV)
    positions, errors = lm_fitted.copy(), np.zeros(len(lm_fitted))
    FN = Mesh(FV, generic.neutral.F).vertex_normals()
    tau = 0.5 * radius * w
    for k, idx in enumerate(patches(generic, radius)):
        idx = idx[_subsample(len(idx), PATCH_POINTS, k)]  # a rigid fit needs few points; queries cost
        if patch_icp:
            err, T, err_still = _register_patch(FV[idx], FN[idx], tgt, alignment, 0.5 * radius * w, iterations, tau,
                                                generic.axes)
            if err <= accept * err_still:
                positions[k] = T.apply(lm_fitted[k])
            errors[k] = min(err, err_still) / w
        else:
            errors[k] = _patch_errors(FV[idx], FN[idx], np.eye(3)[None], np.zeros((1, 3)), tgt, tau)[0] / w
    faces, bary, C = tgt.snap(np.array(positions))
    low, reason = False, ""
    if residual > MAX_RESIDUAL:
        low, reason = True, (f"pre-alignment residual {residual:.3f} w_eye (over {MAX_RESIDUAL}): the target does "
                             f"not look like the generic's face, or its pose was not found (a head turned at an odd "
                             f"angle: stand it upright, or give the landmarks); check the landmarks")
    eyes = generic.eye_width(C) / w  # the eye corners found, against the eye width the face's alignment implies
    if not 1 / MAX_EYE_RATIO <= eyes <= MAX_EYE_RATIO:
        low, reason = True, "; ".join(filter(None, [reason, (
            f"the eye corners found are {eyes:.2f} times as far apart as the face's alignment implies (within "
            f"{1 / MAX_EYE_RATIO:.2f}-{MAX_EYE_RATIO:.2f} expected): part of the face may be missing, such as one "
            f"side or the eyes; check the landmarks")]))
    return Landmarks(names=list(generic.landmark_names), positions=C, faces=faces.astype(np.int64), barycentric=bary,
                     errors=np.array(errors), alignment=alignment, residual=residual, low_confidence=low,
                     reason=reason, refit=refit, extra={"fitted": FV})


def _template_fit(generic: GenericModel, target: Mesh, alignment: Similarity) -> np.ndarray:
    """The aligned generic fitted to the target without landmarks: bending-dominated, closest points only.

    Run on the coarse generic (4,000 triangles) with approximate closest points and six
    over-relaxed closest-point updates per step (one factorisation per step), then carried to the
    full generic. Measured on 14 benchmark individuals (docs/method.md), the mean of their median
    landmark errors read off this fit: 3.8% of w_eye, against 5.4% with one update per step; a
    stretch-only schedule was worse (11.5% against 8.4% at one update per step, full resolution).
    Six updates relaxed by 1.4 give the same landmarks as eight plain ones on the 34 benchmark
    individuals (the same share within 8% on each), for a quarter fewer updates. The generic's eye and
    mouth openings are paired with the target's in every step (``coarse_openings``, weight 4): on 16
    development individuals 81.9% of the landmarks within 8% without, 86.6% with (86.0% at weight 16).
    """
    steps = TEMPLATE_STEPS
    kc = tuple(np.linspace(300.0, 3000.0, steps))
    schedule = Schedule(ks=tuple(np.geomspace(0.3, 0.03, steps)), kb=tuple(np.geomspace(1000.0, 3.0, steps)),
                        km=(0.0,) * steps, kc=kc, kc_back=(0.0,) * steps,
                        max_distance=tuple(np.geomspace(0.5, 0.15, steps)), iterations=6, relaxation=1.4,
                        coarse_steps=steps, coarse_faces=TEMPLATE_COARSE_FACES, approximate=True, reuse_factor=True,
                        opening_weight=4.0, coarse_openings=True)
    return fit(generic, target, alignment=alignment, schedule=schedule).mesh.V
