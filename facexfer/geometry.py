"""Small geometric building blocks shared by the stages: closest points, barycentrics, similarities."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh

__all__ = ["Similarity", "fit_similarity", "rotation_matrix", "sample_points", "closest_points", "closest_on_segments",
           "closest_on_triangles", "barycentric", "interpolate", "SurfacePoints"]


@dataclass(frozen=True)
class Similarity:
    """x -> s R x + t, with R a rotation (det +1) and s > 0.

    Attributes
    ----------
    s : float
    R : (3, 3) ndarray
    t : (3,) ndarray
    """

    s: float
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, X) -> np.ndarray:
        """Transform points (…, 3)."""
        return self.s * np.asarray(X) @ self.R.T + self.t

    def apply_vectors(self, X) -> np.ndarray:
        """Transform displacements (…, 3): scaled and rotated, not translated."""
        return self.s * np.asarray(X) @ self.R.T

    def inverse(self) -> "Similarity":
        Rt = self.R.T
        return Similarity(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def then(self, other: "Similarity") -> "Similarity":
        """The transform that applies ``self`` first, then ``other``."""
        return Similarity(other.s * self.s, other.R @ self.R, other.s * (other.R @ self.t) + other.t)

    def as_matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M


def rotation_matrix(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def fit_similarity(src, dst, weights=None, scale: bool = True) -> Similarity:
    """Least-squares similarity (Umeyama 1991) taking points ``src`` (k, 3) onto ``dst`` (k, 3).

    Parameters
    ----------
    src, dst : (k, 3) array_like
        Corresponding points, k >= 3 not collinear.
    weights : (k,) array_like, optional
        Non-negative weight per pair.
    scale : bool
        Estimate the scale; if False, s = 1 (rigid).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    A = src - mu_s
    B = dst - mu_d
    cov = (B * w[:, None]).T @ A
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (w @ (A * A).sum(axis=1))) if scale else 1.0
    return Similarity(s, R, mu_d - s * (R @ mu_s))


def sample_points(P, count: int, seed: int = 0) -> np.ndarray:
    """Indices (increasing) of at most ``count`` of the points ``P`` (k, 3), drawn at random (``seed``) from the
    points in the order of their coordinates: the same points whatever order a file lists them in (an STL
    export reorders a mesh's vertices)."""
    P = np.asarray(P)
    n = len(P)
    if n <= count:
        return np.arange(n)
    ordered = np.lexsort((P[:, 2], P[:, 1], P[:, 0]))
    return np.sort(ordered[np.random.default_rng(seed).choice(n, count, replace=False)])


def barycentric(P, mesh: Mesh, faces) -> np.ndarray:
    """Barycentric coordinates (k, 3) of points ``P`` (k, 3) in the given faces (k,) of ``mesh``.

    Points off the plane of their face are projected onto it first.
    """
    P = np.asarray(P, dtype=np.float64)
    T = mesh.V[mesh.F[np.asarray(faces)]]
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    v0, v1, v2 = b - a, c - a, P - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denom = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    return np.column_stack([1.0 - v - w, v, w])


def onto_vertex_planes(P, V, normals, v) -> np.ndarray:
    """Points P (k, 3) projected onto the tangent planes of vertices ``v`` (k,) of V with unit ``normals``.

    With ``v`` the nearest vertices (a k-d tree query), this is the cheap approximate closest point
    that ICP-style loops use: within a fraction of an edge of the exact point-to-triangle one.
    """
    n = normals[v]
    return P - np.einsum("ij,ij->i", P - V[v], n)[:, None] * n


def closest_on_segments(P, A, B) -> np.ndarray:
    """Closest points to P on segments (A, B), broadcasting over leading axes (arrays (..., 3))."""
    ab = B - A
    t = np.einsum("...i,...i->...", P - A, ab) / np.maximum(np.einsum("...i,...i->...", ab, ab), 1e-300)
    return A + np.clip(t, 0.0, 1.0)[..., None] * ab


def closest_on_triangles(P, A, B, C) -> np.ndarray:
    """Closest points to P on triangles (A, B, C), row by row (arrays of matching shape (..., 3)).

    The projection onto the plane when it falls inside the triangle, else the closest point on one of
    its edges (a degenerate triangle falls back to its edges).
    """
    def sq(x):
        return np.einsum("...i,...i->...", x, x)

    best = closest_on_segments(P, A, B)
    for a, b in ((B, C), (C, A)):
        q = closest_on_segments(P, a, b)
        best = np.where((sq(P - q) < sq(P - best))[..., None], q, best)
    e0, e1, w = B - A, C - A, P - A
    d00, d01, d11 = sq(e0), np.einsum("...i,...i->...", e0, e1), sq(e1)
    d20, d21 = np.einsum("...i,...i->...", w, e0), np.einsum("...i,...i->...", w, e1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-12 * np.maximum(d00 * d11, 1e-300)
    den = np.where(ok, den, 1.0)
    v, t = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    inside = ok & (v >= 0) & (t >= 0) & (v + t <= 1)
    return np.where(inside[..., None], A + v[..., None] * e0 + t[..., None] * e1, best)


def interpolate(values, F, faces, bary) -> np.ndarray:
    """Values (n, d) at vertices, interpolated at (face, barycentric) points: (k, d)."""
    values = np.asarray(values)
    return np.einsum("kc,kcd->kd", bary, values[np.asarray(F)[faces]])


@dataclass(frozen=True)
class SurfacePoints:
    """Points on a mesh surface given as (face, barycentric), with their positions and distances."""

    faces: np.ndarray      # (k,) int64
    bary: np.ndarray       # (k, 3) float64
    points: np.ndarray     # (k, 3) float64
    distance: np.ndarray   # (k,) float64, from the query point


def closest_points(P, mesh: Mesh) -> SurfacePoints:
    """Closest point on ``mesh`` to each query point ``P`` (k, 3), via libigl's AABB tree."""
    import igl

    P = np.ascontiguousarray(P, dtype=np.float64)
    sqd, faces, C = igl.point_mesh_squared_distance(P, mesh.V, mesh.F)
    bary = np.clip(barycentric(C, mesh, faces), 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return SurfacePoints(faces.astype(np.int64), bary, C, np.sqrt(np.maximum(sqd, 0.0)))
