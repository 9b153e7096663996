"""Stage 3: deformation transfer (Sumner and Popovic 2004; the paper's eqs. 6-9).

Each generic triangle, with a fourth vertex off its plane, has a frame ``V``;
an expression deforms it to ``V~`` and its deformation gradient is
``S = V~ V^-1``. The fitted generic (the generic in the individual's shape) is
deformed so that its own triangles' gradients match ``S`` in the least-squares
sense. The normal equations depend only on the fitted neutral, so they are
factored once (CHOLMOD) and every expression is one column block of a single
multi-column solve. The source gradients are not formed: they are the generic's
own gradient operator applied to the expression (with its fourth vertices), so
the right-hand side is one sparse product with the expressions' positions. Each
fourth vertex belongs to one triangle, so the normal equations' fourth-vertex
block is diagonal and is eliminated exactly: only the vertices are factored.

Two choices beyond the paper:

- **Frame.** Gradients are compared in the generic's frame: the fitted neutral
  is mapped back by the least-squares similarity onto the generic, the
  transfer is solved there, and the result is mapped forward again. So a
  target in any pose, unit or scale gets the same expressions, rotated and
  scaled (exact equivariance), instead of the source gradients being applied in
  the wrong frame.
- **Translation.** The gradients fix the shape up to a translation. Vertices
  that no expression moves (for the ICT skin generic: about 550 head and neck
  vertices) are held at their fitted positions, which removes the freedom and
  keeps everything far from any expression in place. A generic with no such
  vertex gets its least-moving vertex held instead.

With ``contacts`` (the pipeline's default), the gaps that an expression closes
across an opening (the lids in a blink, the lips where they press) close on the
fitted model to the same fraction as on the generic (:func:`contact_pairs`):
measured as an animator sees it, the lid-centre points meeting in a blink, that
closes most eyes that the plain transfer leaves half open (docs/method.md).
"""

from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ._checks import is_positive
from .geometry import fit_similarity
from .errors import MeshError
from .mesh import edge_counts, validate_mesh
from .solver import CholeskySolver

__all__ = ["DeformationTransfer", "transfer_expressions", "expression_gradients", "transfer_generic_expressions",
           "with_fourth_vertices", "static_vertices", "generic_anchors", "triangle_frames", "contact_pairs",
           "generic_contacts"]


def _frame_edges(V, F):
    """v1, v2 - v1, v3 - v1 and v4 - v1 of every triangle (v4 the paper's fourth vertex, eq. 7), for
    positions V of shape (n, ..., 3): each (m, ..., 3)."""
    v1 = V[F[:, 0]]
    e1, e2 = V[F[:, 1]] - v1, V[F[:, 2]] - v1
    normal = np.cross(e1, e2)
    return v1, e1, e2, normal / np.sqrt(np.linalg.norm(normal, axis=-1, keepdims=True))


def triangle_frames(V, F) -> np.ndarray:
    """Frames (m, 3, 3) with columns v2 - v1, v3 - v1, v4 - v1 (v4 the paper's fourth vertex, eq. 7)."""
    _, e1, e2, e3 = _frame_edges(np.asarray(V), F)
    return np.stack([e1, e2, e3], axis=2)


def with_fourth_vertices(expressions, F) -> np.ndarray:
    """The unknowns' positions of each expression: its n vertices, then each triangle's fourth vertex.

    Parameters
    ----------
    expressions : list of (n, 3) arrays
    F : (m, 3) int array

    Returns
    -------
    (n + m, 3k) ndarray
        Column block ``3i:3i+3`` holds expression i, as :func:`triangle_frames` places its fourth vertices.
    """
    X = np.stack([np.asarray(x, dtype=np.float64) for x in expressions], axis=1)  # (n, k, 3)
    n, k = X.shape[:2]
    # _frame_edges' arithmetic, bit for bit (tested), on one coordinate at a time: contiguous (m, k) gathers
    # and no temporaries of np.cross (a generic's 53 expressions: 0.09 s against 0.22 s, memory warm)
    x, y, z = (np.ascontiguousarray(X[:, :, i]) for i in range(3))
    f0, f1, f2 = F[:, 0], F[:, 1], F[:, 2]
    x0, y0, z0 = x[f0], y[f0], z[f0]
    ax, ay, az = x[f1] - x0, y[f1] - y0, z[f1] - z0
    bx, by, bz = x[f2] - x0, y[f2] - y0, z[f2] - z0
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    root = np.sqrt(np.sqrt(nx * nx + ny * ny + nz * nz))  # the normal over the root of its length
    out = np.empty((n + len(F), k, 3))
    out[:n] = X
    for i, (v, c) in enumerate(((x0, nx), (y0, ny), (z0, nz))):
        out[n:, :, i] = v + c / root
    return out.reshape(n + len(F), -1)


def static_vertices(neutral_V, expressions, tol: float) -> np.ndarray:
    """Indices of vertices that no expression moves by more than ``tol``."""
    moved = np.zeros(len(neutral_V))
    for X in expressions:
        moved = np.maximum(moved, np.linalg.norm(np.asarray(X) - neutral_V, axis=1))
    return np.flatnonzero(moved <= tol)


def generic_anchors(generic) -> np.ndarray:
    """The generic's vertices that no expression moves (within 1e-6 w_eye): held fixed by the transfer."""
    key = "transfer/anchors"
    if key not in generic.cache:
        generic.cache[key] = static_vertices(generic.neutral.V, generic.expressions.values(), 1e-6 * generic.w_eye)
    return generic.cache[key]


#: Contact pairs: an expression must move a vertex by MOVING w_eye; its partner lies within REACH w_eye in the
#: neutral; the pair closes to at most CLOSING of its neutral distance and by at least CLOSES_BY w_eye; the
#: edge path between the two is more than DETOUR times the straight line (they face each other across an
#: opening or a fold); at most KEEP well-spread pairs per expression.
CONTACT_MOVING, CONTACT_REACH, CONTACT_CLOSING, CONTACT_CLOSES_BY, CONTACT_DETOUR, CONTACT_KEEP = \
    0.05, 0.6, 0.35, 0.15, 2.0, 64


def contact_pairs(neutral_V, F, expression_V, w_eye: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex pairs that an expression brings together across an opening or a fold, and how far.

    Each vertex the expression moves is paired with the vertex it comes closest to relative to their
    neutral distance; a pair is kept if it closes far enough (see the ``CONTACT_*`` constants) and the
    surface between its ends is much longer than the gap (so it faces across an opening or a fold).

    Parameters
    ----------
    neutral_V, expression_V : (n, 3) arrays
        The generic's neutral and one of its expressions.
    F : (m, 3) int array
    w_eye : float
        The generic's eye width.

    Returns
    -------
    pairs : (p, 2) int64
    ratios : (p,) float64
        Gap in the expression over gap in the neutral, per pair.
    """
    V, F = validate_mesh(neutral_V, F, source="neutral_V, F")
    X = np.asarray(expression_V, dtype=np.float64)
    if X.shape != V.shape or not np.isfinite(X).all():
        raise MeshError(f"expression_V must be finite positions of the neutral's shape {V.shape}; got shape {X.shape}"
                        + (" with NaN or inf" if X.shape == V.shape else ""))
    if not is_positive(w_eye):
        raise ValueError(f"w_eye must be a finite number above 0 (the generic's eye width); got {w_eye!r}")
    return _contact_pairs(V, X, w_eye, _edge_graph(V, F))


def _edge_graph(V, F) -> sp.csr_matrix:
    """The mesh's edges as a symmetric sparse graph weighted by their lengths."""
    E = edge_counts(F)[0]
    length = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    return sp.csr_matrix((np.r_[length, length], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                         shape=(len(V), len(V)))


def _contact_pairs(V, X, w_eye: float, graph: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    from scipy.sparse.csgraph import dijkstra

    none = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    moving = np.flatnonzero(np.linalg.norm(X - V, axis=1) > CONTACT_MOVING * w_eye)
    if len(moving) == 0:
        return none
    near = cKDTree(X).query_ball_point(X[moving], CONTACT_CLOSING * CONTACT_REACH * w_eye)
    I = np.repeat(moving, [len(b) for b in near])
    J = np.concatenate([np.asarray(b, dtype=np.int64) for b in near])
    d0 = np.linalg.norm(V[I] - V[J], axis=1)
    keep = (d0 > 0.05 * w_eye) & (d0 <= CONTACT_REACH * w_eye)
    I, J, d0 = I[keep], J[keep], d0[keep]
    ratio = np.linalg.norm(X[I] - X[J], axis=1) / d0
    # each moving vertex with the partner it closes on most
    order = np.lexsort((ratio, I))
    I, J, d0, ratio = I[order], J[order], d0[order], ratio[order]
    first = np.r_[True, I[1:] != I[:-1]]
    keep = first & (ratio <= CONTACT_CLOSING) & (d0 * (1 - ratio) >= CONTACT_CLOSES_BY * w_eye)
    I, J, d0, ratio = I[keep], J[keep], d0[keep], ratio[keep]
    if len(I) == 0:
        return none
    spread = _spread(0.5 * (V[I] + V[J]), ratio, 4 * CONTACT_KEEP)
    I, J, d0, ratio = I[spread], J[spread], d0[spread], ratio[spread]
    sources, row = np.unique(I, return_inverse=True)
    path = dijkstra(graph, indices=sources, limit=CONTACT_DETOUR * CONTACT_REACH * w_eye)[row, J]
    keep = path > CONTACT_DETOUR * d0
    I, J, ratio = I[keep], J[keep], ratio[keep]
    _, unique = np.unique(np.sort(np.c_[I, J], axis=1), axis=0, return_index=True)
    unique.sort()
    I, J, ratio = I[unique], J[unique], ratio[unique]
    if len(I) == 0:
        return none
    spread = _spread(0.5 * (V[I] + V[J]), ratio, CONTACT_KEEP)
    return np.c_[I[spread], J[spread]].astype(np.int64), ratio[spread]


def _spread(points, ratio, keep: int) -> np.ndarray:
    """Farthest-point sample of ``points`` (at most ``keep``), starting from the smallest ratio."""
    chosen = [int(np.argmin(ratio))]
    gap = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < min(keep, len(points)):
        k = int(np.argmax(gap))
        if gap[k] <= 0:
            break
        chosen.append(k)
        gap = np.minimum(gap, np.linalg.norm(points - points[k], axis=1))
    return np.array(chosen)


def generic_contacts(generic) -> dict:
    """name -> (pairs, ratios) of :func:`contact_pairs` for every expression of ``generic`` that has some.

    Kept in ``generic.cache`` (and so in its model file once saved).
    """
    key = "transfer/contacts/"
    if key + "offsets" not in generic.cache:
        names = generic.expression_names
        graph = _edge_graph(generic.neutral.V, generic.neutral.F)  # the neutral's, shared by every expression
        found = [_contact_pairs(generic.neutral.V, generic.expressions[n], generic.w_eye, graph) for n in names]
        generic.cache[key + "pairs"] = np.concatenate([p for p, _ in found]).reshape(-1, 2)
        generic.cache[key + "ratios"] = np.concatenate([r for _, r in found])
        generic.cache[key + "offsets"] = np.cumsum([0] + [len(r) for _, r in found])
        generic.cache[key + "names"] = np.array(names, dtype=np.str_)
    pairs, ratios = generic.cache[key + "pairs"], generic.cache[key + "ratios"]
    off = generic.cache[key + "offsets"]
    return {str(n): (pairs[a:b], ratios[a:b]) for n, a, b in zip(generic.cache[key + "names"], off[:-1], off[1:])
            if b > a}


def _gradient_operator(F: np.ndarray, frames: np.ndarray, n: int) -> sp.csr_matrix:
    """A (3m, n + m): row 3j + r gives column r of T_j = X_j E_j^-1 from the unknown positions.

    Unknowns are the n vertices, then one fourth vertex per triangle (index n + j).
    """
    m = len(F)
    Q = np.linalg.inv(frames)                      # (m, 3, 3): E_j^-1
    corners = np.column_stack([F[:, 1], F[:, 2], n + np.arange(m)])   # v2, v3, v4
    rows = np.repeat(np.arange(3 * m).reshape(m, 3), 4, axis=1)      # (m, 3*4)
    # T_j[:, r] = sum_c X_j[:, c] Q_j[c, r], X_j[:, c] = x_{c+1} - x_1
    coef_other = np.transpose(Q, (0, 2, 1))        # (m, r, c) = Q[c, r]
    coef_first = -coef_other.sum(axis=2)           # (m, r)
    cols = np.concatenate([np.repeat(F[:, 0:1], 3, axis=1)[:, :, None],
                           np.repeat(corners[:, None, :], 3, axis=1)], axis=2)  # (m, r, 4)
    vals = np.concatenate([coef_first[:, :, None], coef_other], axis=2)         # (m, r, 4)
    return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, n + m))


def _checked_inputs(generic_V, F, fitted_V, anchors):
    """The transfer's inputs as float64 / int64 arrays, or a MeshError naming the one that is wrong: each triangle
    needs a frame on both meshes (no zero-area triangles), and the fitted neutral is the generic's vertices moved."""
    V, F = validate_mesh(generic_V, F, source="generic_V, F (the generic's neutral)")
    X = np.asarray(fitted_V, dtype=np.float64)
    if X.shape != V.shape:
        raise MeshError(f"fitted_V: must have the generic's shape {V.shape} (the generic's vertices moved onto the "
                        f"individual); got shape {X.shape}")
    X, _ = validate_mesh(X, F, source="fitted_V (the fitted neutral, with the generic's triangles)")
    if anchors is not None:
        anchors = np.asarray(anchors).reshape(-1)
        if len(anchors) and (not np.issubdtype(anchors.dtype, np.integer) or anchors.min() < 0
                             or anchors.max() >= len(V)):
            raise MeshError(f"anchors: must be vertex indices in 0..{len(V) - 1}; got {anchors.dtype} values in "
                            f"[{anchors.min()}, {anchors.max()}]")
        anchors = anchors.astype(np.int64)
        if len(np.unique(anchors)) >= len(V):
            raise MeshError(f"anchors: all {len(V)} vertices are anchored, so nothing is left to transfer; anchor "
                            f"the vertices no expression moves (facexfer.transfer.static_vertices)")
    return V, F, X, anchors


class DeformationTransfer:
    """Factor the transfer system for one fitted neutral; transfer any number of expressions.

    Parameters
    ----------
    generic_V : (n, 3) array
        The generic's neutral vertex positions.
    F : (m, 3) int array
        The generic's triangles (shared by the fitted model).
    fitted_V : (n, 3) array
        The fitted neutral: the generic deformed onto the individual, in the target's frame.
    anchors : (a,) int array, optional
        Vertices held at their fitted positions. Without any, the solution's translation is chosen per
        expression: the tenth of the vertices that the generic's expression moves least move on average as they
        do on the generic (from :meth:`transfer` and :meth:`transfer_positions`; :meth:`transfer_gradients`,
        which has no positions, holds vertex 0).
    backend : str
        Solver backend (see :class:`facexfer.CholeskySolver`).
    w_eye : float, optional
        The generic's eye width; needed only to keep contacts (:meth:`keep_contacts` corrects within
        one eye width of them).

    Attributes
    ----------
    frame : Similarity
        Maps the generic's frame onto the fitted neutral's (the best similarity).
    solver : CholeskySolver
        The factored normal equations on the free vertices (the fourth vertices eliminated exactly).
    """

    def __init__(self, generic_V, F, fitted_V, anchors=None, backend: str = "auto", w_eye: float | None = None):
        self.generic_V, self.F, fitted_V, anchors = _checked_inputs(generic_V, F, fitted_V, anchors)
        if w_eye is not None and not is_positive(w_eye):
            raise ValueError(f"w_eye must be None or a finite number above 0 (the generic's eye width); got {w_eye!r}")
        self.w_eye = None if w_eye is None else float(w_eye)
        n, m = len(self.generic_V), len(self.F)
        self.frame = fit_similarity(self.generic_V, fitted_V)
        self.rest = self.frame.inverse().apply(fitted_V)  # the fitted neutral in the generic's frame
        # without anchors the system still needs one fixed vertex; the translation is then set per expression
        self._placed = anchors is None or len(anchors) == 0
        anchors = np.array([0]) if self._placed else np.unique(anchors)
        self.anchors = anchors
        self._source_inv = self._H = None
        frames = triangle_frames(self.rest, self.F)
        # weight each triangle by its area so the result does not depend on the tessellation
        area = 0.5 * np.linalg.norm(np.cross(frames[:, :, 0], frames[:, :, 1]), axis=1)
        self._w = np.repeat(np.sqrt(area / area.mean()), 3)
        A = sp.diags(self._w) @ _gradient_operator(self.F, frames, n)
        free = np.ones(n + m, dtype=bool)
        free[anchors] = False
        self._free = np.flatnonzero(free)
        self._A_free = A[:, self._free].tocsc()
        self._A_fixed = A[:, anchors].tocsc()
        K = (self._A_free.T @ self._A_free).tocsc()  # all free unknowns
        # A fourth vertex belongs to one triangle, so its block of K is diagonal: the fourth vertices are
        # eliminated exactly (Schur complement) and only the free vertices, a third of the unknowns, are factored.
        nv = int(np.searchsorted(self._free, n))
        self._nv = nv
        Kvf = K[:nv, nv:]
        kff = K[nv:, nv:].diagonal()
        # [I, -Kvf Kff^-1]: takes a right-hand side of all free unknowns to the reduced system's
        self._reduce = sp.hstack([sp.identity(nv, format="csr"), -(Kvf @ sp.diags(1.0 / kff))]).tocsr()
        # the reduced system (keep_contacts solves on its rows and columns near the contacts)
        self._reduced = (K[:nv, :nv] + self._reduce[:, nv:] @ Kvf.T.tocsr()).tocsc()
        self.solver = CholeskySolver(self._reduced, backend=backend)
        fixed = self.rest[anchors]  # anchors stay where the fitted neutral has them
        self._b_reduced = self._reduce @ (self._A_free.T @ (self._A_fixed @ fixed))
        self._G = None

    def source_gradients(self, expression_V) -> np.ndarray:
        """S_j = V~_j V_j^-1 for every generic triangle: (m, 3, 3)."""
        if self._source_inv is None:
            self._source_inv = np.linalg.inv(triangle_frames(self.generic_V, self.F))
        return triangle_frames(expression_V, self.F) @ self._source_inv

    def transfer(self, expressions, contacts=None) -> list[np.ndarray]:
        """Transfer generic expressions (list of (n, 3) positions); returns fitted-model positions (n, 3) each.

        All expressions are solved together as one multi-column right-hand side. ``contacts``, one entry
        per expression (None or ``(pairs, ratios)`` as :func:`contact_pairs` gives), closes each pair's gap
        to that fraction of its gap on the fitted neutral (:meth:`keep_contacts`).
        """
        if isinstance(expressions, dict) or isinstance(expressions, np.ndarray) and expressions.ndim == 2:
            raise ValueError(f"expressions must be a list of (n, 3) position arrays, one per expression; got "
                             f"{type(expressions).__name__}" + (" (pass list(d.values()))" if isinstance(expressions, dict)
                                                                else " (wrap one expression in a list)"))
        try:
            expressions = [np.asarray(X, dtype=np.float64) for X in expressions]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"expressions must be (n, 3) arrays of numbers: {exc}") from None
        if not expressions:
            return []
        n = len(self.generic_V)
        wrong = [(i, X.shape) for i, X in enumerate(expressions) if X.shape != (n, 3)]
        if wrong:
            raise ValueError(f"expressions must be ({n}, 3) positions of the generic's vertices; expression "
                             f"{wrong[0][0]} has shape {wrong[0][1]}")
        bad = [i for i, X in enumerate(expressions) if not np.isfinite(X).all()]
        if bad:
            raise ValueError(f"expressions must be finite; expression {bad[0]} has NaN or inf positions")
        return self.transfer_positions(with_fourth_vertices(expressions, self.F), contacts)

    def transfer_positions(self, positions, contacts=None, source_operator=None) -> list[np.ndarray]:
        """Like :meth:`transfer`, from the expressions' positions with their fourth vertices ((n + m, 3k), see
        :func:`with_fourth_vertices`). Their gradients are the generic's gradient operator applied to them, so
        the right-hand side is one sparse product: the gradients themselves are never formed.
        ``source_operator``: that operator ((3m, n + m) sparse; built here if not given), for a caller that keeps
        it with the generic, as :func:`transfer_generic_expressions` does."""
        positions = np.asarray(positions, dtype=np.float64)
        rows = len(self.generic_V) + len(self.F)
        if positions.ndim != 2 or positions.shape[0] != rows or positions.shape[1] % 3:
            raise ValueError(f"positions must be ({rows}, 3k): the generic's vertices and one fourth vertex per "
                             f"triangle, three columns per expression; got shape {positions.shape}")
        if self._H is None:
            A = source_operator if source_operator is not None else \
                _gradient_operator(self.F, triangle_frames(self.generic_V, self.F), len(self.generic_V))
            self._H = (self._reduce @ (self._gradient_rows() @ A)).tocsr()  # the reduced system's rows
        return self._finish(self._H @ positions, contacts, positions if self._placed else None)

    def transfer_gradients(self, gradients, contacts=None) -> list[np.ndarray]:
        """Like :meth:`transfer`, from the source deformation gradients (list of (m, 3, 3), see
        :meth:`source_gradients` and :func:`expression_gradients`), which depend only on the generic."""
        gradients = list(gradients)
        if not gradients:
            return []
        rhs = self._gradient_rows() @ np.concatenate([_columns(S) for S in gradients], axis=1)
        return self._finish(self._reduce @ rhs, contacts)

    def keep_contacts(self, x, pairs, ratios) -> np.ndarray:
        """Correct one solution (the generic's frame: (n, 3) vertices, or (n + m, 3) with the fourth
        vertices, which are then left as they are) so each pair's gap is ``ratios`` times its gap on the
        fitted neutral, keeping the plain solution's direction.

        The correction is the least change in the transfer's own energy that meets the pairs exactly,
        solved on the unknowns within 1 w_eye of them (held at zero beyond): the lids or lips around
        a contact follow it, the rest of the face does not move. The fourth vertices there are eliminated
        exactly, as in the main system: the local system is the factored one's rows and columns of the
        free vertices within reach (every triangle a fourth vertex couples to them touches them).
        """
        given = np.asarray(pairs)
        if given.size and not np.issubdtype(given.dtype, np.integer):
            raise ValueError(f"contact pairs must be integer vertex indices (as contact_pairs gives); got {given.dtype}")
        pairs = given.astype(np.int64).reshape(-1, 2)
        ratios = np.asarray(ratios, dtype=np.float64)
        n = len(self.generic_V)
        if len(pairs) == 0:
            return x
        if not np.isfinite(ratios).all() or (ratios < 0).any():
            raise ValueError("contact ratios must be finite numbers of at least 0 (each pair's gap over its rest gap)")
        if pairs.min() < 0 or pairs.max() >= n or len(ratios) != len(pairs):
            raise ValueError(f"contact pairs must index the generic's {n} vertices, one ratio each; got "
                             f"{len(pairs)} pairs in [{pairs.min()}, {pairs.max()}] and {len(ratios)} ratios")
        if self.w_eye is None:
            raise ValueError("keeping contacts needs the generic's eye width: DeformationTransfer(..., w_eye=...)")
        w_eye = self.w_eye
        # the free vertices within w_eye of a pair's end (one query of the few ends' tree), as rows of the
        # reduced system (the free vertices come first among the free unknowns)
        near, _ = cKDTree(self.generic_V[np.unique(pairs)]).query(self.generic_V[self._free[:self._nv]],
                                                                  distance_upper_bound=w_eye)
        rows = np.flatnonzero(np.isfinite(near))
        local = np.full(n, -1, dtype=np.int64)
        local[self._free[rows]] = np.arange(len(rows))
        i, j = pairs[:, 0], pairs[:, 1]
        q = len(pairs)
        at, vals = np.r_[local[i], local[j]], np.r_[np.ones(q), -np.ones(q)]
        inside = at >= 0  # an anchored end does not move
        C = np.zeros((len(rows), q))
        np.add.at(C, (at[inside], np.r_[np.arange(q), np.arange(q)][inside]), vals[inside])
        S = self._reduced[rows][:, rows]
        Z = CholeskySolver(S.tocsc(), backend=self.solver.backend).solve(C)
        CZ = C.T @ Z
        CZ += 1e-9 * np.trace(CZ) / q * np.eye(q)  # pairs that share vertices in a cycle stay solvable
        gap = x[i] - x[j]
        rest = self.rest[i] - self.rest[j]
        length = np.linalg.norm(gap, axis=1, keepdims=True)
        direction = np.where(length > 1e-12 * w_eye, gap / np.maximum(length, 1e-300),
                             rest / np.linalg.norm(rest, axis=1, keepdims=True))
        wanted = direction * (ratios * np.linalg.norm(rest, axis=1))[:, None]
        out = np.array(x, dtype=np.float64, copy=True)
        out[self._free[rows]] -= Z @ np.linalg.solve(CZ, gap - wanted)
        return out

    def _gradient_rows(self) -> sp.csr_matrix:
        """G, with G @ (source gradients in column layout, see :func:`_columns`) the normal equations' right side."""
        if self._G is None:
            self._G = (self._A_free.T @ sp.diags(self._w)).tocsr()
        return self._G

    def _finish(self, rhs, contacts=None, positions=None) -> list[np.ndarray]:
        """Solve the reduced system for the free vertices of every expression and place them.

        ``rhs``: the reduced right-hand side (free vertices, 3k), the anchors' part not yet taken. The
        fourth vertices are never needed: the contacts' correction eliminates them too. ``positions``: the
        generic's expressions ((n + m, 3k)), to place each solution without anchors (see the class).
        """
        n, nv = len(self.generic_V), self._nv
        k = rhs.shape[1] // 3
        contacts = [None] * k if contacts is None else list(contacts)
        if len(contacts) != k:
            raise ValueError(f"contacts must have one entry per expression ({k}); got {len(contacts)}")
        rhs.reshape(nv, k, 3)[:] -= self._b_reduced[:, None, :]
        solution = self.solver.solve(rhs)
        vertices = self._free[:nv]
        out = []
        for j in range(k):
            x = np.empty((n, 3))
            x[vertices] = solution[:, 3 * j:3 * j + 3]
            x[self.anchors] = self.rest[self.anchors]
            if positions is not None:  # its translation: where the generic barely moves, as the generic moves
                d = positions[:n, 3 * j:3 * j + 3] - self.generic_V
                motion = np.einsum("ij,ij->i", d, d)
                still = motion <= np.partition(motion, (n - 1) // 10)[(n - 1) // 10]
                x += (d[still] - (x[still] - self.rest[still])).mean(axis=0)
            if contacts[j] is not None:
                x = self.keep_contacts(x, *contacts[j])
            out.append(self.frame.apply(x))
        return out



def _columns(S) -> np.ndarray:
    """Gradients (m, 3, 3) as the right-hand-side block (3m, 3): row 3j + r holds column r of S_j."""
    return np.transpose(S, (0, 2, 1)).reshape(-1, 3)


#: What depends only on a generic (gradients, its gradient operator, its expressions' positions), held with it.
_PER_GENERIC: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def expression_gradients(generic, names) -> list[np.ndarray]:
    """Source deformation gradients (m, 3, 3) of the named expressions of ``generic``, from its neutral.

    They depend only on the generic, so they are computed once per generic (and kept in memory
    with it) and reused for every individual.
    """
    memo = _PER_GENERIC.setdefault(generic, {})
    missing = [n for n in names if n not in memo]
    if missing:
        inv = np.linalg.inv(triangle_frames(generic.neutral.V, generic.neutral.F))
        for n in missing:
            memo[n] = triangle_frames(generic.expressions[n], generic.neutral.F) @ inv
    return [memo[n] for n in names]


def transfer_generic_expressions(dt: DeformationTransfer, generic, names, contacts: bool = False) -> list[np.ndarray]:
    """``dt.transfer`` of the named expressions of ``generic``, from what depends only on the generic.

    The generic's gradient operator and the expressions' positions with their fourth vertices (for the
    last set of names asked for: what the pipeline asks for every individual) are kept in memory with the
    generic. ``contacts``: keep the contacts of :func:`generic_contacts`.
    """
    names = list(names)
    if not names:
        return []
    found = generic_contacts(generic) if contacts else {}
    memo = _PER_GENERIC.setdefault(generic, {})
    if "operator" not in memo:
        V, F = generic.neutral.V, generic.neutral.F
        memo["operator"] = _gradient_operator(F, triangle_frames(V, F), len(V))
    key = ("positions", tuple(names))
    if key not in memo:
        memo.pop(memo.get("last_positions"), None)
        memo[key] = with_fourth_vertices([generic.expressions[n] for n in names], generic.neutral.F)
        memo["last_positions"] = key
    return dt.transfer_positions(memo[key], [found.get(n) for n in names], source_operator=memo["operator"])


def transfer_expressions(generic_V, F, fitted_V, expressions, anchors=None) -> list[np.ndarray]:
    """One-off deformation transfer; see :class:`DeformationTransfer`."""
    return DeformationTransfer(generic_V, F, fitted_V, anchors=anchors).transfer(expressions)
