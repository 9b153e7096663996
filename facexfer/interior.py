"""The generic's parts that are not skin (eyeballs, teeth, gums and tongue, the mouth and eye sockets, the
eyes' wet surfaces and lashes), placed for the individual and moved in its expressions.

The fit places the skin; a generic-topology result (:meth:`facexfer.TransferResult.save`) is a complete head
only with the parts inside it. Each part of the generic's :class:`Interior` is

- **rigid** (eyeballs, teeth): one similarity per part (rotation, translation, one uniform scale), the
  least-squares one (Umeyama) taking the generic's skin around the part (:data:`RIGID_REACH` of the part's
  radius from its centre) onto the fitted skin. An eyeball that the fitted lids would then cut into (more than
  the generic's own lids cut into its eyeball, plus :data:`EYE_CLEARANCE` w_eye, in the neutral or any
  expression) is moved back along the view until they do not; teeth are moved back until they are behind the
  fitted lips by at least :data:`LIP_MARGIN` of the generic's own distance behind its lips (in the neutral
  and every expression where the generic's are behind them). In an expression, the part moves by the generic's own motion of it (the best
  rigid motion of the generic's part from its neutral to that expression), carried into the individual's
  frame by the part's similarity: ``S M S^-1``, a rigid motion;
- **soft** (sockets, gums, tongue, lashes): each vertex moves with the skin near it. Its place is the
  aligned generic's plus the fitted skin's offset from the aligned generic, averaged over the
  :data:`SOFT_NEIGHBOURS` nearest skin vertices (inverse squared distance); in an expression, the generic's
  own motion of it (turned and scaled by the alignment) plus the same average of how much the individual's
  skin moves beyond the generic's. Where a soft part meets the skin (the mouth socket at the lips) it
  follows the skin's own vertex there.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from .errors import ModelDataError

__all__ = ["Interior", "PlacedInterior", "complete_layout", "place_interior", "still_parts", "complete_head_checks", "RIGID_REACH",
           "SOFT_NEIGHBOURS", "EYE_CLEARANCE", "LIPS", "LIP_MARGIN"]

#: A rigid part's similarity is fitted to the skin within this many times the part's radius of its centre.
RIGID_REACH = 1.5
#: A soft part's vertex follows this many of the nearest skin vertices.
SOFT_NEIGHBOURS = 8
#: An eyeball is moved back until the fitted lids cut into it by at most the generic's own depth plus this
#: (w_eye).
EYE_CLEARANCE = 0.01
#: The lip landmarks the teeth must stay behind, and the share of the generic's own distance behind them that the
#: individual's teeth keep (in the neutral and every expression where the generic's are behind its lips).
LIPS = ("upper_lip", "lower_lip")
LIP_MARGIN = 0.5


@dataclass(eq=False)
class Interior:
    """A generic's parts beyond its skin: their own vertices, numbered after the skin's.

    Attributes
    ----------
    V : (p, 3) ndarray
        Rest positions (the generic's frame), vertex ``n_skin + i`` of the complete head.
    F : (f, 3) ndarray of int64
        The complete head's faces that are not the skin's (indices into skin + interior vertices: faces
        joining the two, such as the mouth socket's rim at the lips, included).
    part : (p,) ndarray of int64
        Each vertex's part (index into ``names``).
    names : list of str
    rigid : list of bool
        Per part: moved by one similarity (eyeballs, teeth) or with the skin (the rest).
    expressions : dict of str -> (p, 3) ndarray
        Positions in each of the generic's expressions.
    uv, corner_uv : ndarray or None
        Texture coordinates of ``F``'s corners (rows of ``uv``; -1: none).
    """

    V: np.ndarray
    F: np.ndarray
    part: np.ndarray
    names: list
    rigid: list
    expressions: dict = field(default_factory=dict)
    uv: np.ndarray | None = None
    corner_uv: np.ndarray | None = None

    def check(self, n_skin: int, expression_names) -> None:
        """ModelDataError unless the arrays fit a skin of ``n_skin`` vertices and these expressions."""
        p = len(self.V)
        if self.V.ndim != 2 or self.V.shape[1] != 3 or not np.isfinite(self.V).all():
            raise ModelDataError(f"interior V must be finite (p, 3); got shape {self.V.shape}")
        if self.F.ndim != 2 or self.F.shape[1] != 3 or self.F.min(initial=0) < 0 or \
                self.F.max(initial=0) >= n_skin + p:
            raise ModelDataError(f"interior F must be (f, 3) indices into the {n_skin} skin and {p} interior vertices")
        if self.part.shape != (p,) or self.part.min(initial=0) < 0 or self.part.max(initial=0) >= len(self.names):
            raise ModelDataError(f"interior part must give each of its {p} vertices one of its {len(self.names)} parts")
        if len(self.rigid) != len(self.names):
            raise ModelDataError(f"interior rigid must have one flag per part ({len(self.names)}); got {len(self.rigid)}")
        missing = [n for n in expression_names if n not in self.expressions]
        if missing:
            raise ModelDataError(f"the interior lacks the expressions {', '.join(missing[:5])}")
        for n, X in self.expressions.items():
            if np.shape(X) != (p, 3):
                raise ModelDataError(f"interior expression {n!r} must be ({p}, 3); got {np.shape(X)}")

    def vertices(self, name: str) -> np.ndarray:
        """The interior vertices (0-based within the interior) of part ``name``."""
        return np.flatnonzero(self.part == self.names.index(name))


@dataclass
class PlacedInterior:
    """The interior on the individual (the target's frame).

    Attributes
    ----------
    V : (p, 3) ndarray
        Rest positions.
    expressions : dict of str -> (p, 3) ndarray
        Displacements from ``V`` in each expression.
    similarities : dict of str -> Similarity
        Each rigid part's placement (generic frame -> target frame).
    moved_back : dict of str -> float
        How far (w_eye) an eyeball was moved back along the view to clear the fitted lids.
    """

    V: np.ndarray
    expressions: dict
    similarities: dict
    moved_back: dict


def _shepard(query, points, k: int):
    """Inverse-squared-distance weights of the ``k`` nearest ``points`` for each query: (indices, weights)."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(points).query(query, k=k)
    w = 1.0 / np.maximum(d, 1e-12) ** 2
    return idx, w / w.sum(axis=1, keepdims=True)


def complete_layout(generic):
    """The complete head's faces, the skin's then the interior's (indices into the skin's vertices then the
    interior's), and texture coordinates ``(uv, corner_uv)`` with the interior's rows after the skin's (None
    where either has none)."""
    inner = generic.interior
    F = np.vstack([generic.neutral.F, inner.F])
    if generic.uv is None or inner.uv is None:
        return F, None
    uv, corner_uv = generic.uv
    return F, (np.vstack([uv, inner.uv]), np.vstack([corner_uv, np.where(inner.corner_uv >= 0,
                                                                         inner.corner_uv + len(uv), -1)]))


def place_interior(generic, fitted_V, alignment, skin_displacements: dict, w_eye: float,
                   view=None) -> PlacedInterior:
    """The generic's :class:`Interior` placed for the individual (module docstring).

    Parameters
    ----------
    generic : GenericModel
        With ``interior``.
    fitted_V : (n, 3) ndarray
        The fitted skin (generic vertex order, target frame).
    alignment : Similarity
        The fit's generic -> target similarity.
    skin_displacements : dict of str -> (n, 3) ndarray
        The individual's skin motion in each expression (stage 3's, on the fitted generic).
    w_eye : float
        The individual's eye width.
    view : (3,) array_like, optional
        The face's forward direction in the target's frame (default: the alignment's +z).

    Returns
    -------
    PlacedInterior
    """
    from .geometry import fit_similarity

    inner = generic.interior
    gV = generic.neutral.V
    s, R = alignment.s, alignment.R
    view = (R @ [0.0, 0.0, 1.0]) if view is None else np.asarray(view, dtype=np.float64)
    view = view / np.linalg.norm(view)
    offset = fitted_V - alignment.apply(gV)  # how the fitted skin differs from the aligned generic's
    idx, w = _shepard(inner.V, gV, SOFT_NEIGHBOURS)
    V = alignment.apply(inner.V) + np.einsum("pk,pkd->pd", w, offset[idx])
    names = list(skin_displacements)
    # soft: the generic's own motion, turned and scaled, plus the skin's motion beyond the generic's nearby
    D = {n: s * (inner.expressions[n] - inner.V) @ R.T +
         np.einsum("pk,pkd->pd", w, (skin_displacements[n] - s * (generic.expressions[n] - gV) @ R.T)[idx])
         for n in names}
    similarities, moved_back = {}, {}
    for k, (name, rigid) in enumerate(zip(inner.names, inner.rigid)):
        if not rigid:
            continue
        rows = np.flatnonzero(inner.part == k)
        P = inner.V[rows]
        centre = P.mean(axis=0)
        radius = np.linalg.norm(P - centre, axis=1).max()
        near = np.flatnonzero(np.linalg.norm(gV - centre, axis=1) <= RIGID_REACH * radius)
        if len(near) < 3:
            near = np.argsort(np.linalg.norm(gV - centre, axis=1))[:50]
        S = fit_similarity(gV[near], fitted_V[near])
        # the part in each of the generic's expressions as the best rigid motion of it moves it
        moved = {n: fit_similarity(P, inner.expressions[n][rows], scale=False).apply(P) for n in names}
        if name.endswith("teeth") and all(n in generic.landmark_names for n in LIPS):
            S, back = _behind_lips(generic, rows, S, fitted_V, skin_displacements, moved, w_eye, view)
            moved_back[name] = back
        if name.startswith("eyeball"):  # clear of the lids in the neutral and in every expression
            skins = [(fitted_V, None)] + [(fitted_V + skin_displacements[n], n) for n in names]
            S, back = _clear_lids(generic, rows, S, skins, w_eye, view)
            moved_back[name] = back
        similarities[name] = S
        V[rows] = S.apply(P)
        for n in names:  # S M S^-1 of the placed part: the generic's rigid motion, in the individual's frame
            D[n][rows] = S.apply(moved[n]) - V[rows]
    return PlacedInterior(V=V, expressions=D, similarities=similarities, moved_back=moved_back)


def _inside_depth(points, V, F):
    """How deep (>= 0) each point lies inside the closed surface (V, F); 0 outside."""
    import igl

    points = np.asarray(points, dtype=np.float64)
    depth = np.zeros(len(points))
    centre = V.mean(axis=0)
    # only points within the surface's bounding sphere can be inside it: the rest are not asked (the winding
    # number, which takes an eyeball's nested shells, costs per point; its fast form agrees to 1e-4 w_eye here)
    near = np.flatnonzero(np.linalg.norm(points - centre, axis=1) <= np.linalg.norm(V - centre, axis=1).max())
    if len(near):
        S = igl.signed_distance(np.ascontiguousarray(points[near]), np.ascontiguousarray(V, dtype=np.float64),
                                np.ascontiguousarray(F, dtype=np.int64),
                                igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)[0]
        depth[near] = np.maximum(-np.asarray(S), 0.0)
    return depth


def _part_surface(generic, rows):
    """The part's own closed surface: its vertices and the interior faces among them (local indices)."""
    inner, n = generic.interior, generic.neutral.n_vertices
    local = np.full(n + len(inner.V), -1)
    local[n + rows] = np.arange(len(rows))
    faces = local[inner.F]
    return faces[(faces >= 0).all(axis=1)]


#: generic -> {(eyeball's first row, expression name or None): how deep its own skin cuts into it (w_eye)}
_OWN_DEPTHS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _own_depth(generic, rows, around, F, name) -> float:
    """How deep (w_eye) the generic's skin cuts into its own eyeball ``rows`` in expression ``name`` (None: the
    neutral): a fact of the generic, kept for every individual fitted with it."""
    memo = _OWN_DEPTHS.setdefault(generic, {})
    key = (int(rows[0]), name)
    if key not in memo:
        g_skin = generic.neutral.V if name is None else generic.expressions[name]
        g_inner = generic.interior.V if name is None else generic.interior.expressions[name]
        memo[key] = _inside_depth(g_skin[around], g_inner[rows], F).max(initial=0.0) / generic.w_eye
    return memo[key]


def _clear_lids(generic, rows, S, skins, w_eye, view):
    """The eyeball's similarity moved back along ``view`` until, in every one of ``skins`` (the individual's
    fitted skin and the expression's name, None for the neutral), the individual's skin cuts into it no deeper
    than the generic's skin cuts into its own in that expression (plus :data:`EYE_CLEARANCE` w_eye); returns it
    and how far it moved (w_eye)."""
    from .geometry import Similarity

    F = _part_surface(generic, rows)
    P = generic.interior.V[rows]
    centre = P.mean(axis=0)
    radius = np.linalg.norm(P - centre, axis=1).max()
    around = np.flatnonzero(np.linalg.norm(generic.neutral.V - centre, axis=1) <= 2.0 * radius)
    own = [_own_depth(generic, rows, around, F, name) for _, name in skins]
    back = 0.0
    for _ in range(8):
        eye = S.apply(P)
        excess = max(_inside_depth(skin[around], eye, F).max(initial=0.0) / w_eye - o
                     for (skin, _), o in zip(skins, own)) - EYE_CLEARANCE
        if excess <= 0:
            break
        step = excess + 0.25 * EYE_CLEARANCE
        S = Similarity(S.s, S.R, S.t - step * w_eye * view)
        back += step
    return S, back


def _lip_margin(generic, lips_V, teeth, view, w):
    """How far (w_eye) the teeth's front lies in front of the lips' (their landmarks), along ``view``."""
    at = [generic.landmark_names.index(n) for n in LIPS]
    return float((teeth @ view).max() - (generic.landmark_positions(lips_V)[at] @ view).min()) / w


def _behind_lips(generic, rows, S, fitted_V, skin_displacements, moved, w_eye, view):
    """The teeth's similarity moved back along ``view`` until, in the neutral and every expression in which the
    generic's teeth are behind its lips, the individual's are behind the fitted lips by at least
    :data:`LIP_MARGIN` of the generic's distance; returns it and how far it moved (w_eye). ``moved``: the
    generic's part in each expression as its rigid motion moves it."""
    from .geometry import Similarity

    inner, back = generic.interior, 0.0
    cases = [(generic.neutral.V, inner.V, fitted_V, None)] + [
        (generic.expressions[n], inner.expressions[n], fitted_V + D, n) for n, D in skin_displacements.items()]
    z = np.array([0.0, 0.0, 1.0])  # the generic's view
    need = []
    for g_skin, g_inner, skin, n in cases:
        m = _lip_margin(generic, g_skin, g_inner[rows], z, generic.w_eye)
        if m < 0:  # behind the lips in the generic: so they must stay
            need.append((skin, n, LIP_MARGIN * m))
    P = inner.V[rows]
    for _ in range(4):
        excess = -np.inf
        for skin, n, bound in need:
            teeth = S.apply(P if n is None else moved[n])  # the part in this expression, as place_interior moves it
            excess = max(excess, _lip_margin(generic, skin, teeth, view, w_eye) - bound)
        if excess <= 0:
            break
        S = Similarity(S.s, S.R, S.t - excess * w_eye * view)
        back += excess
    return S, back


def still_parts(generic, names, angle: float = 0.1) -> dict:
    """Per rigid part of the generic's interior, the expressions of ``names`` in which the generic does not move it
    (turns it by less than ``angle`` degrees and moves it by less than 0.001 w_eye): said to the user where a
    user expects motion (an eyeball in ``eyeLook*``)."""
    from .geometry import fit_similarity

    inner, out = generic.interior, {}
    for k, (name, rigid) in enumerate(zip(inner.names, inner.rigid)):
        if not rigid:
            continue
        rows = np.flatnonzero(inner.part == k)
        still = []
        for n in names:
            M = fit_similarity(inner.V[rows], inner.expressions[n][rows], scale=False)
            turn = np.degrees(np.arccos(np.clip((np.trace(M.R) - 1) / 2, -1, 1)))
            moved = np.linalg.norm(M.apply(inner.V[rows]) - inner.V[rows], axis=1).max() / generic.w_eye
            if turn < angle and moved < 1e-3:
                still.append(n)
        out[name] = still
    return out


def complete_head_checks(generic, result, placed: PlacedInterior | None = None) -> dict:
    """What a user of the complete head would see wrong, measured on a result (the bench's table, issue #24's
    acceptance): each in the individual's w_eye.

    Returns
    -------
    dict
        ``rigid_residual``: the largest distance of a rigid part, in the neutral or an expression, from the
        best similarity of the generic's part; ``lid_excess``: how much deeper the fitted lids cut into an
        eyeball than the generic's into its own, at the worst of the neutral and every expression;
        ``teeth_behind_lips``: how far the teeth's front lies behind the fitted lips, at the nearest of the
        neutral and ``mouthClose`` (negative: in front of them), and ``teeth_behind_lips_generic`` the
        generic's own; ``jaw_stretch``: the largest ratio of a skin edge in ``jawOpen`` to the same edge in the
        generic's own ``jawOpen`` (scaled); ``moved_back``: how far each eyeball and the teeth were moved
        back.
    """
    from .geometry import fit_similarity

    inner, g = generic.interior, generic
    names = list(result.generic_expressions)
    if placed is None:
        placed = place_interior(g, result.deformed.V, result.fit.alignment,
                                {n: result.generic_expressions[n] for n in names}, result.fit.w_eye)
    w, skin0 = result.fit.w_eye, result.deformed.V
    view = result.fit.alignment.R @ [0.0, 0.0, 1.0]
    cases = [(None, skin0, placed.V, g.neutral.V, inner.V)] + [
        (n, skin0 + result.generic_expressions[n], placed.V + placed.expressions[n], g.expressions[n],
         inner.expressions[n]) for n in names]
    residual, excess, behind, behind_g = 0.0, -np.inf, np.inf, np.inf
    for k, (name, rigid) in enumerate(zip(inner.names, inner.rigid)):
        if not rigid:
            continue
        rows = np.flatnonzero(inner.part == k)
        if name.startswith("eyeball"):
            F = _part_surface(g, rows)
            centre = inner.V[rows].mean(axis=0)
            radius = np.linalg.norm(inner.V[rows] - centre, axis=1).max()
            around = np.flatnonzero(np.linalg.norm(g.neutral.V - centre, axis=1) <= 2.0 * radius)
        for n, skin, X, g_skin, g_inner in cases:
            S = fit_similarity(inner.V[rows], X[rows])
            residual = max(residual, float(np.linalg.norm(S.apply(inner.V[rows]) - X[rows], axis=1).max()) / w)
            if name.startswith("eyeball"):
                own = _inside_depth(g_skin[around], g_inner[rows], F).max(initial=0.0) / g.w_eye
                excess = max(excess, _inside_depth(skin[around], X[rows], F).max(initial=0.0) / w - own)
            if name.endswith("teeth") and n in (None, "mouthClose") and all(x in g.landmark_names for x in LIPS):
                behind = min(behind, -_lip_margin(g, skin, X[rows], view, w))
                behind_g = min(behind_g, -_lip_margin(g, g_skin, g_inner[rows], np.array([0.0, 0.0, 1.0]), g.w_eye))
    out = {"rigid_residual": residual, "lid_excess": excess, "teeth_behind_lips": behind,
           "teeth_behind_lips_generic": behind_g, "moved_back": dict(placed.moved_back)}
    if "jawOpen" in names:
        E = np.vstack([g.neutral.F[:, [0, 1]], g.neutral.F[:, [1, 2]], g.neutral.F[:, [2, 0]]])
        mine = skin0 + result.generic_expressions["jawOpen"]
        own = g.expressions["jawOpen"] * (w / g.w_eye)
        out["jaw_stretch"] = float((np.linalg.norm(mine[E[:, 0]] - mine[E[:, 1]], axis=1) /
                                    np.linalg.norm(own[E[:, 0]] - own[E[:, 1]], axis=1)).max())
    return out
