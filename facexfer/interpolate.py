"""Stage 4: expression displacements of the fitted generic, carried onto the individual's own mesh.

Each target vertex is parameterised on the fitted generic (normal-compatible
closest point: triangle and barycentric, :func:`facexfer.deform.correspond`;
the plain closest point where no normal-compatible one is near) and takes the
displacement interpolated there, scaled by a weight that is 1 on the generic's
surface and falls smoothly to 0 with the distance from it. So target parts the
generic does not cover (back of the head, shoulders, hair) stay still, and the
C1 falloff between joins them without a seam or a tear; isolated vertices that
failed the normal test inside the face (lid margins, lip corners) still move.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._checks import counted
from .deform import Correspondence

__all__ = ["coverage_weights", "interpolate_displacements"]


def coverage_weights(distance, near: float, far: float) -> np.ndarray:
    """Per target vertex: 1 within ``near`` of the fitted generic, 0 beyond ``far``, C1 smoothstep between."""
    if not (np.isfinite(near) and np.isfinite(far) and 0 <= near < far):
        raise ValueError(f"coverage weights need 0 <= near < far, both finite; got near={near!r}, far={far!r}")
    distance = np.asarray(distance, dtype=np.float64)
    if not np.isfinite(distance).all() or (distance < 0).any():
        raise ValueError("distance must be finite and at least 0 at every vertex")
    t = np.clip((distance - near) / (far - near), 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def interpolate_displacements(displacements: dict, F, correspondence: Correspondence, weights=None) -> dict:
    """Each displacement field on the fitted generic, read at the target's vertices.

    Parameters
    ----------
    displacements : dict of str -> (n, 3) array_like
        Per fitted-generic vertex.
    F : (m, 3) array_like of int
        The generic's triangles (what ``correspondence.faces`` index).
    correspondence : Correspondence
        Where each target vertex lies on the fitted generic (:func:`facexfer.deform.correspond`).
    weights : (n_target,) array_like, optional
        Factor per target vertex (default 1): :func:`coverage_weights` fades to 0 where the generic does
        not cover the target.

    Returns
    -------
    dict of str -> (n_target, 3) ndarray of float64
        In the target's vertex order.
    """
    c = correspondence
    if not isinstance(c, Correspondence):
        raise TypeError(f"correspondence must be a facexfer.deform.Correspondence (from correspond); got "
                        f"{type(c).__name__}")
    if not isinstance(displacements, dict):
        raise TypeError(f"displacements must be a dict of name -> (n, 3) array; got {type(displacements).__name__}")
    w = np.ones(len(c.faces)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(c.faces),):
        raise ValueError(f"weights must have one value per target vertex, shape ({len(c.faces)},); got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError(f"weights must be finite numbers (a factor per target vertex); got "
                         f"{int((~np.isfinite(w)).sum())} NaN or inf, first at vertex {int(np.argmin(np.isfinite(w)))}")
    if not displacements:
        return {}
    names = list(displacements)
    fields = {k: np.asarray(displacements[k], dtype=np.float64) for k in names}
    first = fields[names[0]]
    if first.ndim != 2 or first.shape[1] != 3:
        raise ValueError(f"displacements must be (n, 3) arrays on the fitted generic's vertices; {names[0]!r} has shape "
                         f"{first.shape}")
    n = len(first)
    wrong = [k for k in names if fields[k].shape != (n, 3)]
    if wrong:
        raise ValueError(f"displacements must all have the shape of {names[0]!r}, ({n}, 3); {wrong[0]!r} has shape "
                         f"{fields[wrong[0]].shape}")
    bad = [k for k in names if not np.isfinite(fields[k]).all()]
    if bad:
        raise ValueError(f"displacements must be finite; {bad[0]!r} has NaN or inf entries")
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"F must be the fitted generic's (m, 3) triangles, of integers; got shape {F.shape}, "
                         f"{F.dtype}")
    if len(F) and F.max() >= n:  # the fields' length and F's vertices disagree: say both, not blame F alone
        raise ValueError(f"F indexes {int(F.max()) + 1} vertices, the displacements have {n} rows (one per fitted "
                         f"generic vertex expected)")
    if (len(F) and F.min() < 0) or (len(c.faces) and (c.faces.min() < 0 or c.faces.max() >= len(F))):
        raise ValueError(f"F must be the fitted generic's triangles that the correspondence's faces index "
                         f"({int(c.faces.max()) + 1 if len(c.faces) else 0} needed, no negative index); got "
                         f"{counted(len(F), 'triangle')}")
    # one sparse (n_target, n) map, weights folded in, applied to every field at once
    W = sp.csr_matrix(((c.bary * w[:, None]).ravel(), (np.repeat(np.arange(len(c.faces)), 3),
                                                       F[c.faces].ravel())), shape=(len(c.faces), n))
    moved = W @ np.concatenate([fields[k] for k in names], axis=1)
    return {k: moved[:, 3 * i:3 * i + 3] for i, k in enumerate(names)}
