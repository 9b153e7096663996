"""What a face mesh looks like beyond its shape: texture coordinates, normals, vertex colours, materials.

Read from the user's file (:func:`facexfer.read_mesh`) and carried by every expression, so that the outputs
are the asset the user brought, moved: an OBJ keeps its ``vt``/``vn`` lines and ``f v/vt/vn`` corners, and
the glTF carries ``TEXCOORD_0``, the normals, the colours and the base-colour texture. A vertex split at a
UV seam is one position vertex with two texture corners, so both sides move as one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Appearance", "Material"]


@dataclass(frozen=True)
class Material:
    """A material: its name, base colour (linear RGB, each 0 to 1) and base-colour texture image: a file
    (an absolute path) or, as a glTF embeds it, the image file's bytes (``image``); None if it has none.
    ``double_sided``: drawn from both sides (a glTF material's ``doubleSided``)."""

    name: str
    color: tuple = (1.0, 1.0, 1.0)
    texture: Path | None = None
    image: bytes | None = field(default=None, repr=False)
    double_sided: bool = False


@dataclass(frozen=True, eq=False)
class Appearance:
    """Surface attributes of a mesh, by corner where a file gives them by corner.

    Attributes
    ----------
    uv : (t, 2) ndarray of float64 or None
        Texture coordinates, OBJ's convention (v up, origin at the image's lower left).
    corner_uv : (m, 3) ndarray of int64 or None
        Each triangle corner's row of ``uv``, aligned with the mesh's ``F``; -1 where a corner has none.
    normals : (k, 3) ndarray of float64 or None
        Normals as the file has them.
    corner_normal : (m, 3) ndarray of int64 or None
        Each triangle corner's row of ``normals``; -1 where a corner has none.
    colors : (n, 3) ndarray of float64 or None
        A colour per vertex, each channel 0 to 1.
    materials : tuple of Material
        The materials the faces use.
    face_material : (m,) ndarray of int64 or None
        Each triangle's index into ``materials`` (-1: none).
    files : tuple of (Path, Path)
        Files the mesh's own file refers to (an OBJ's ``mtllib`` and the images its materials name), as
        (absolute path, path relative to the mesh file's folder), to copy beside an output that names them.
    notes : tuple of str
        What the file had that is not kept (a glTF's skin, its own morph targets), one sentence each.
    """

    uv: np.ndarray | None = None
    corner_uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    corner_normal: np.ndarray | None = None
    colors: np.ndarray | None = None
    materials: tuple = ()
    face_material: np.ndarray | None = None
    files: tuple = ()
    notes: tuple = ()
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def check(self, n_vertices: int, n_faces: int, source: str | None = None) -> None:
        """Raise MeshError unless the arrays fit a mesh of ``n_vertices`` and ``n_faces`` triangles."""
        from .errors import MeshError

        def fail(what):
            raise MeshError(f"{source + ': ' if source else ''}appearance: {what}")

        for name, table, corners, width in (("uv", self.uv, self.corner_uv, 2),
                                            ("normals", self.normals, self.corner_normal, 3)):
            if (table is None) != (corners is None):
                fail(f"{name} and corner_{'uv' if name == 'uv' else 'normal'} go together; got one of them")
            if table is None:
                continue
            if table.ndim != 2 or table.shape[1] != width or not np.isfinite(table).all():
                fail(f"{name} must be a finite ({'t' if width == 2 else 'k'}, {width}) array; got shape "
                     f"{table.shape}")
            if corners.shape != (n_faces, 3) or corners.min(initial=0) < -1 or corners.max(initial=-1) >= len(table):
                fail(f"corner indices into {name} must be ({n_faces}, 3) in -1..{len(table) - 1}; got shape "
                     f"{corners.shape}")
        if self.colors is not None and self.colors.shape != (n_vertices, 3):
            fail(f"colors must be ({n_vertices}, 3), one per vertex; got {self.colors.shape}")
        if self.face_material is not None and (self.face_material.shape != (n_faces,) or
                                               self.face_material.max(initial=-1) >= len(self.materials)):
            fail(f"face_material must be ({n_faces},) indices into the {len(self.materials)} materials")

    def turned(self, F: np.ndarray, before: np.ndarray, after: np.ndarray) -> "Appearance":
        """This appearance with its normals turned as the surface turned from ``before`` to ``after``.

        Each normal (made unit) gains the mean change of the surface's own unit vertex normals at the
        corners that use it, and is made unit again: as a glTF morph target's normals add to the base
        ones, so an expression's file is lit as the glTF shows it, and a file's own normals (hard
        edges, custom shading) keep their difference from the surface's. A normal no corner uses is kept.

        Parameters
        ----------
        F : (m, 3) int array
            The mesh's triangles (``corner_normal`` is aligned with them).
        before, after : (n, 3) arrays
            The surface's unit vertex normals where these normals were given, and where they go.

        Returns
        -------
        Appearance
            A copy with new ``normals`` (everything else shared); this one where it has no normals.
        """
        if self.normals is None:
            return self
        from dataclasses import replace

        mean, used = self._corner_mean(F, len(before))
        N = self.normals / np.maximum(np.linalg.norm(self.normals, axis=1, keepdims=True), 1e-300)
        N = N + mean @ (np.asarray(after) - np.asarray(before))
        length = np.linalg.norm(N, axis=1, keepdims=True)
        # a normal turned right round (or a file's zero normal): nothing to turn it by, so it is kept
        N = np.where((length > 1e-9) & used[:, None], N / np.maximum(length, 1e-300), self.normals)
        turned = replace(self, normals=N)
        object.__setattr__(turned, "_cache", self._cache)  # what hangs on the corners, not on the normals
        return turned

    def by_corners(self, key: str, F, n: int, make):
        """``make()``, made once for a mesh's triangles ``F`` (n vertices) and kept with this appearance and
        the copies :meth:`turned` makes of it: what depends on the corners alone (texture coordinates and
        colours by vertex, how normals average), the same for every expression of the mesh."""
        got = self._cache.get(key)
        if got is None or got[0] is not F or got[1] != n:
            got = self._cache[key] = (F, n, make())
        return got[2]

    def _corner_mean(self, F, n: int):
        """(k, n) sparse: each normal row's mean over the vertices of the corners that use it, and whether
        any corner uses it (:meth:`by_corners`: every expression turns by the same)."""
        import scipy.sparse as sp

        def make():
            corners = self.corner_normal.ravel()
            keep = corners >= 0
            rows, vertices, k = corners[keep], np.asarray(F).ravel()[keep], len(self.normals)
            count = np.bincount(rows, minlength=k)
            return sp.csr_matrix((1.0 / count[rows], (rows, vertices)), shape=(k, n)), count > 0
        return self.by_corners("corner_mean", F, n, make)

    @property
    def texture(self) -> Path | None:
        """The first material's texture image that exists, or None."""
        return next((m.texture for m in self.materials if m.texture is not None and m.texture.is_file()), None)

    def has_texture(self) -> bool:
        """Whether a material has a texture image (a file that exists, or embedded bytes)."""
        return any(m.image is not None or (m.texture is not None and m.texture.is_file()) for m in self.materials)
