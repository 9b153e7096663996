"""Accuracy measures. Lengths are in units of the individual's eye width ``w_eye`` (the paper's unit)."""

from __future__ import annotations

import numpy as np

from .geometry import closest_points, interpolate
from .mesh import Mesh, face_normals

__all__ = ["landmark_errors", "correspondence_errors", "summary", "fit_residual", "relative_l2",
           "flipped_triangles", "degenerate_triangles", "gap", "gap_vector", "functional_checks", "FUNCTIONAL_CHECKS",
           "meets", "MEET_SLACK", "THROUGH",
           "smoothness_energies"]

#: The ICT model's vertices below this index make its narrow face area, the part that carries the expressions.
NARROW_FACE_VERTICES = 6706

#: Functional checks on ICT expressions: name -> (expression, ICT vertex a, ICT vertex b, kind).
#: "ratio": gap in the expression over gap in the neutral; "opening": change of the distance, in w_eye;
#: "distance": the distance in the expression, in w_eye.
FUNCTIONAL_CHECKS = {
    "eyelid_ratio_L": ("eyeBlink_L", 4161, 3768, "ratio"),      # upper lid over lower lid, left eye
    "eyelid_ratio_R": ("eyeBlink_R", 1961, 1554, "ratio"),
    "jaw_opening": ("jawOpen", 0, 5518, "opening"),             # upper lip to lower lip
    "lip_distance_mouthClose": ("mouthClose", 0, 5518, "distance"),
    # issue #22's rule: the lid-centre points meet in a blink (the gap, and the gap along the neutral's
    # upper-to-lower-lid direction, negative where the upper lid went through the lower) ...
    "lid_gap_L": ("eyeBlink_L", 4161, 3768, "distance"),
    "lid_gap_R": ("eyeBlink_R", 1961, 1554, "distance"),
    "lid_signed_gap_L": ("eyeBlink_L", 4161, 3768, "signed"),
    "lid_signed_gap_R": ("eyeBlink_R", 1961, 1554, "signed"),
    # ... and the lips in mouthClose on top of jawOpen, as an animator combines them
    "lip_gap_jawOpen_mouthClose": ("jawOpen+mouthClose", 0, 5518, "distance"),
}


def landmark_errors(predicted, true, w_eye: float) -> np.ndarray:
    """Distance of each predicted landmark (k, 3) from the truth (k, 3), in w_eye: (k,)."""
    return np.linalg.norm(np.asarray(predicted) - np.asarray(true), axis=1) / w_eye


def correspondence_errors(fitted_V, true_positions, covered, w_eye: float, vertices=None) -> np.ndarray:
    """Per-vertex distance of a fitted generic (n, 3) from the true positions (n, 3), in w_eye.

    Only vertices that are covered (and in ``vertices``, if given) are returned.
    """
    mask = np.asarray(covered, dtype=bool).copy()
    if vertices is not None:
        sel = np.zeros_like(mask)
        sel[vertices] = True
        mask &= sel
    return np.linalg.norm(np.asarray(fitted_V)[mask] - np.asarray(true_positions)[mask], axis=1) / w_eye


def summary(errors, within: float = 0.08) -> dict:
    """mean, median, p95, max and the fraction of errors at most ``within``."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan"),
                "within": float("nan"), "n": 0}
    return {"mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "max": float(e.max()), "within": float(np.mean(e <= within)), "n": int(e.size)}


def fit_residual(fitted: Mesh, target: Mesh, w_eye: float, vertices=None) -> float:
    """Mean distance from the fitted vertices (or ``vertices`` of them) to the target surface, in w_eye."""
    P = fitted.V if vertices is None else fitted.V[vertices]
    return float(closest_points(P, target).distance.mean() / w_eye)


def relative_l2(predicted_displacement, true_displacement) -> float:
    """||predicted - true|| / ||true|| over all vertices (Frobenius)."""
    den = np.linalg.norm(true_displacement)
    return float(np.linalg.norm(np.asarray(predicted_displacement) - true_displacement) / den) if den > 0 \
        else float("nan")


def flipped_triangles(mesh: Mesh, reference: Mesh) -> int:
    """Faces whose normal points against the same face of ``reference`` (same topology)."""
    return int(np.sum(np.einsum("ij,ij->i", _raw_normals(mesh.V, mesh.F), _raw_normals(reference.V, reference.F)) < 0))


def degenerate_triangles(V, F, rtol: float = 1e-12) -> int:
    """Faces of (V, F) whose doubled area is at most ``rtol`` times the squared bounding-box diagonal."""
    V = np.asarray(V)
    area = np.linalg.norm(_raw_normals(V, F), axis=1)
    return int(np.sum(area <= rtol * np.sum(np.ptp(V, axis=0) ** 2)))


def smoothness_energies(V, F, displacement, vertices=None) -> tuple[float, float]:
    """The fit's stretch and bend energies of a displacement of the mesh (V, F), summed over ``vertices``.

    Stretch is ``d . (-L d)`` and bend ``|L d|^2 / area`` per vertex (L the cotangent Laplacian, area
    the Voronoi area of (V, F)): the terms :func:`facexfer.fit` weighs with ``ks`` and ``kb``, here
    unweighted, so that two displacements (the fit's and the true correspondence's) can be compared.

    Parameters
    ----------
    V : (n, 3) array
        The rest positions the energies are measured on (the generic's neutral).
    F : (m, 3) int array
    displacement : (n, 3) array
        In the units the comparison wants (the benchmark: w_eye).
    vertices : (k,) int array, optional
        Sum over these vertices only (default: all).

    Returns
    -------
    stretch, bend : float
    """
    import igl

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    d = np.asarray(displacement, dtype=np.float64)
    L = igl.cotmatrix(V, F)
    area = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    Ld = L @ d
    keep = slice(None) if vertices is None else np.asarray(vertices)
    stretch = np.sum(-(d * Ld)[keep])
    bend = np.sum((Ld * Ld / area[:, None])[keep])
    return float(stretch), float(bend)


def _raw_normals(V, F):
    return face_normals(V, F, normalize=False)


def gap(positions, F, a, b) -> float:
    """Distance between two surface points ``a`` and ``b``, each (face, barycentric) on (positions, F)."""
    return float(np.linalg.norm(gap_vector(positions, F, a, b)))


def gap_vector(positions, F, a, b) -> np.ndarray:
    """``a - b`` (3,) for two surface points, each (face, barycentric) on (positions, F)."""
    pa = interpolate(positions, F, np.array([a[0]]), np.asarray([a[1]]))[0]
    pb = interpolate(positions, F, np.array([b[0]]), np.asarray([b[1]]))[0]
    return pa - pb


def functional_checks(neutral, expression, F, locate, w_eye: float, checks=FUNCTIONAL_CHECKS) -> dict:
    """The animator's checks (eyes close, jaw opens, lips meet) on any mesh.

    Parameters
    ----------
    neutral : (n, 3) array
        Neutral vertex positions.
    expression : callable
        ``expression(name) -> (n, 3)`` positions of that expression. A check's expression "a+b" is the
        two combined (their displacements added).
    F : (m, 3) array
        Triangles of the mesh.
    locate : callable
        ``locate(ict_vertex) -> (face, barycentric)`` on this mesh, or None where the mesh does not
        carry that point (the check is then skipped).
    w_eye : float
        The individual's eye width.
    checks : dict
        name -> (expression, ICT vertex a, ICT vertex b, kind), the kinds as in :data:`FUNCTIONAL_CHECKS`
        (its default), and "signed": the expression's gap along the neutral's direction from b to a, in w_eye.

    Returns
    -------
    dict of str -> float
        For each check in ``checks`` that can be measured.
    """
    neutral = np.asarray(neutral)

    def positions(name):
        parts = name.split("+")
        return expression(parts[0]) + sum(expression(p) - neutral for p in parts[1:])

    out = {}
    for key, (name, va, vb, kind) in checks.items():
        a, b = locate(va), locate(vb)
        if a is None or b is None:
            continue
        v_expr, v_neutral = gap_vector(positions(name), F, a, b), gap_vector(neutral, F, a, b)
        g_expr, g_neutral = np.linalg.norm(v_expr), np.linalg.norm(v_neutral)
        out[key] = float(g_expr / g_neutral if kind == "ratio" else
                         (g_expr - g_neutral) / w_eye if kind == "opening" else
                         v_expr @ v_neutral / g_neutral / w_eye if kind == "signed" else g_expr / w_eye)
    return out


#: Issue #22's rule for "the lids meet" and "the lips meet", in w_eye: the gap at most the generic's own
#: + MEET_SLACK, and the lids' signed gap at least -THROUGH (the upper lid not through the lower).
MEET_SLACK, THROUGH = 0.02, 0.01


def meets(found: dict, reference: dict) -> dict:
    """Issue #22's yes/no checks from :func:`functional_checks` figures and the generic's own (``reference``):
    ``eyes_close_L``, ``eyes_close_R`` and ``lips_meet``, each only where measured."""
    out = {}
    for side in ("L", "R"):
        gap, signed = found.get(f"lid_gap_{side}"), found.get(f"lid_signed_gap_{side}")
        if gap is not None and signed is not None:
            out[f"eyes_close_{side}"] = bool(gap <= reference[f"lid_gap_{side}"] + MEET_SLACK and signed >= -THROUGH)
    lips = found.get("lip_gap_jawOpen_mouthClose")
    if lips is not None:
        out["lips_meet"] = bool(lips <= reference["lip_gap_jawOpen_mouthClose"] + MEET_SLACK)
    return out
