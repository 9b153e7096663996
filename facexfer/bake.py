"""The individual's look on the generic's texture layout: each texel of the generic's UV map takes the
target's colour where the fitted generic lies on the target's surface.

A generic-topology result (:meth:`facexfer.TransferResult.save` with ``topology="generic"``) has the
generic's UVs; a scan's texture is laid out in the scan's own. For each texel centre inside a triangle of the
generic's UV map, the fitted generic gives a point (the triangle's corners, by the texel's barycentric
coordinates); its closest point on the target, where it is near (:data:`BAKE_DISTANCE` w_eye) and their normals
agree (within 60 degrees), gives the colour: the target's texture image at its texture coordinates
(bilinear, repeating as glTF's default sampler does), its material's colour where that has no image, or its
vertex colours. Texels that the target does not cover (a face scan has no back of the head) and the texels
outside the UV islands are filled from their neighbours by pull-push (a mipmap of the known texels, read
back coarse to fine), which also pads the islands' borders so that no seam shows at lower mip levels; the
covered ones are listed (:attr:`Bake.covered`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import barycentric, interpolate
from .mesh import Mesh

__all__ = ["Bake", "bake_texture", "texel_points", "fill_pull_push", "uv_tiles", "udim", "BAKE_SIZE",
           "BAKE_DISTANCE"]

#: Texels per side of the baked texture.
BAKE_SIZE = 1024
#: A texel's point on the fitted generic takes the target's colour only within this distance (w_eye) of it.
BAKE_DISTANCE = 0.05


@dataclass
class Bake:
    """A texture baked onto a UV layout.

    Attributes
    ----------
    image : (S, S, 3) ndarray of uint8
        Row 0 at the top (as image files are); texture coordinate v points up from the bottom row.
    covered : (S, S) ndarray of bool
        Texels whose colour is the target's; every other texel is filled from its neighbours.
    inside : (S, S) ndarray of bool
        Texels whose centre lies in a triangle of the UV layout.
    """

    image: np.ndarray
    covered: np.ndarray
    inside: np.ndarray

    @property
    def covered_share(self) -> float:
        """The share of the texels inside the layout that the target covers."""
        return float(self.covered.sum() / max(self.inside.sum(), 1))

    def png(self) -> bytes:
        """The image as PNG bytes."""
        return _png(self.image)

    def covered_png(self) -> bytes:
        """:attr:`covered` as a PNG: white where the colour is the target's, black elsewhere."""
        return _png(np.where(self.covered, np.uint8(255), np.uint8(0)))


def _png(array) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def texel_points(uv, corner_uv, size: int):
    """The texel centres inside the triangles of a UV layout: (rows, cols, triangle, barycentric).

    Parameters
    ----------
    uv : (t, 2) array_like
        Texture coordinates (v up from the image's bottom).
    corner_uv : (m, 3) array_like of int
        Each triangle corner's row of ``uv``; a triangle with a corner of -1 has no place in the layout.
    size : int
        Texels per side.

    Returns
    -------
    rows, cols : (k,) ndarray of int64
        Texel (row 0 at the top).
    triangle : (k,) ndarray of int64
    bary : (k, 3) ndarray of float64
        The texel centre's barycentric coordinates in its triangle's UV corners.
    """
    uv = np.asarray(uv, dtype=np.float64)
    corner_uv = np.asarray(corner_uv, dtype=np.int64)
    tris = np.flatnonzero((corner_uv >= 0).all(axis=1))
    # texel space: x = u * size, y = (1 - v) * size, texel (r, c) centred at (c + 0.5, r + 0.5)
    T = uv[corner_uv[tris]] * [size, -size] + [0.0, size]  # (m, 3, 2)
    lo = np.clip(np.floor(T.min(axis=1) - 0.5).astype(np.int64), 0, size - 1)
    hi = np.clip(np.ceil(T.max(axis=1) - 0.5).astype(np.int64), 0, size - 1)
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    count = nx * ny
    owner = np.repeat(np.arange(len(tris)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cols = lo[owner, 0] + k % nx[owner]
    rows = lo[owner, 1] + k // nx[owner]
    P = np.column_stack([cols + 0.5, rows + 0.5])
    A, B, C = T[owner, 0], T[owner, 1], T[owner, 2]
    e1, e2, p = B - A, C - A, P - A
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = (p[:, 0] * e2[:, 1] - p[:, 1] * e2[:, 0]) / det
        b2 = (e1[:, 0] * p[:, 1] - e1[:, 1] * p[:, 0]) / det
    b0 = 1.0 - b1 - b2
    eps = -1e-9
    inside = np.isfinite(b1) & (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    rows, cols, owner = rows[inside], cols[inside], owner[inside]
    bary = np.column_stack([b0[inside], b1[inside], b2[inside]])
    # a texel on an edge shared by two triangles: the first one keeps it
    _, first = np.unique(rows * size + cols, return_index=True)
    return rows[first], cols[first], tris[owner[first]], bary[first]


def fill_pull_push(values, known):
    """``values`` (S, S, c) with the texels not ``known`` (S, S) filled from their neighbours: the known
    texels' mipmap (weighted by how many are known), read back from the coarsest level to the finest.
    Known texels keep their values."""
    values = np.asarray(values, dtype=np.float64)
    w = np.asarray(known, dtype=np.float64)
    levels = [(values * w[..., None], w)]
    while levels[-1][1].shape[0] > 1:
        cw, ww = levels[-1]
        S = cw.shape[0]
        if S % 2:  # odd sizes: one row and column of nothing, so that 2x2 blocks fit
            cw = np.pad(cw, ((0, 1), (0, 1), (0, 0)))
            ww = np.pad(ww, ((0, 1), (0, 1)))
            S += 1
        cw = cw.reshape(S // 2, 2, S // 2, 2, -1).sum(axis=(1, 3))
        ww = ww.reshape(S // 2, 2, S // 2, 2).sum(axis=(1, 3))
        levels.append((cw, ww))
    cw, ww = levels[-1]
    out = cw / np.maximum(ww, 1e-12)[..., None]
    for cw, ww in reversed(levels[:-1]):
        S = cw.shape[0]
        up = np.repeat(np.repeat(out, 2, axis=0), 2, axis=1)[:S, :S]
        mean = cw / np.maximum(ww, 1e-12)[..., None]
        # where a level knows little, the coarser level's colour fills in
        a = np.clip(ww, 0.0, 1.0)[..., None]
        out = a * mean + (1.0 - a) * up
    out[known] = values[known]
    return out


def _target_colours(target: Mesh, faces, bary, notes: list):
    """The target's colour (k, 3) in 0-1 at points (triangle, barycentric), and where it has one."""
    look = target.appearance
    colours = np.zeros((len(faces), 3))
    have = np.zeros(len(faces), dtype=bool)
    if look is None:
        return colours, have
    if look.uv is not None and look.materials:
        fm = look.face_material if look.face_material is not None else np.zeros(target.n_faces, dtype=np.int64)
        corner = look.corner_uv[faces]
        with_uv = (corner >= 0).all(axis=1)
        for k, mat in enumerate(look.materials):
            rows = np.flatnonzero(fm[faces] == k)
            if not len(rows):
                continue
            image = _material_image(mat, notes)
            if image is None:
                colours[rows] = np.asarray(mat.color[:3], dtype=np.float64)
                have[rows] = True
                continue
            rows = rows[with_uv[rows]]
            t = np.einsum("kc,kcd->kd", bary[rows], look.uv[corner[rows]])
            colours[rows] = _sample(image, t)
            have[rows] = True
        return colours, have
    if look.colors is not None:
        c = np.asarray(look.colors, dtype=np.float64)
        c = c / 255.0 if c.max(initial=0) > 1.0 else c
        return np.clip(interpolate(c, target.F, faces, bary), 0.0, 1.0), np.ones(len(faces), dtype=bool)
    return colours, have


def _material_image(mat, notes: list):
    """A material's texture as (H, W, 3) floats 0-1, or None (no image, or one that cannot be read: said)."""
    import io

    from PIL import Image

    if mat.image is None and (mat.texture is None or not mat.texture.is_file()):
        return None
    try:
        data = mat.image if mat.image is not None else mat.texture.read_bytes()
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64) / 255.0
    except Exception as exc:  # Pillow raises many types for an image it cannot read
        notes.append(f"the texture of material {mat.name!r} could not be read for the bake ({exc}); its colour "
                     f"is used")
        return None


def _sample(image, t):
    """Bilinear samples (k, 3) of ``image`` (H, W, 3; row 0 at the top) at texture coordinates ``t`` (k, 2),
    repeating beyond 0-1."""
    H, W = image.shape[:2]
    x = np.mod(t[:, 0], 1.0) * W - 0.5
    y = (1.0 - np.mod(t[:, 1], 1.0)) * H - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1, y0, y1 = x0 % W, (x0 + 1) % W, y0 % H, (y0 + 1) % H
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1]) +
            fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def has_colour(target: Mesh) -> bool:
    """Whether the target has a colour to bake: texture coordinates with a material, or vertex colours."""
    look = target.appearance
    return look is not None and ((look.uv is not None and bool(look.materials)) or look.colors is not None)


def uv_tiles(uv, corner_uv) -> np.ndarray:
    """Each triangle's UDIM tile ``(u, v)`` (m, 2) of int: the unit square its texture coordinates' centre lies
    in (a layout over several tiles, as the ICT model's, has an image per tile)."""
    uv, corner_uv = np.asarray(uv), np.asarray(corner_uv)
    return np.floor(uv[np.maximum(corner_uv, 0)].mean(axis=1)).astype(np.int64)


def udim(tile) -> int:
    """The UDIM number of tile ``(u, v)``: 1001 for the unit square, 1002 to its right, 1011 above it."""
    return 1001 + int(tile[0]) + 10 * int(tile[1])


def bake_texture(fitted: Mesh, uv, corner_uv, target: Mesh, w_eye: float, size: int = BAKE_SIZE,
                 notes: list | None = None, faces=None, tile=(0, 0)) -> Bake:
    """The target's colour on the UV layout ``(uv, corner_uv)`` of ``fitted`` (module docstring).

    Parameters
    ----------
    fitted : Mesh
        The fitted generic (generic topology, target frame).
    uv, corner_uv : ndarray
        Its texture coordinates (:attr:`facexfer.GenericModel.uv`).
    target : Mesh
        The individual, with a texture or vertex colours (:func:`has_colour`).
    w_eye : float
        The eye width in the target's unit.
    size : int
        Texels per side.
    notes : list, optional
        Gets a sentence for what could not be used (an unreadable image).
    faces : (k,) array_like of int, optional
        Bake these of ``fitted``'s triangles only (default all): one UDIM tile's (:func:`uv_tiles`).
    tile : (2,) int
        Their tile: the texture covers ``tile`` to ``tile + 1`` in u and v.

    Returns
    -------
    Bake
    """
    import igl

    notes = [] if notes is None else notes
    faces = np.arange(fitted.n_faces) if faces is None else np.asarray(faces, dtype=np.int64)
    rows, cols, tri, bary = texel_points(np.asarray(uv, dtype=np.float64) - np.asarray(tile, dtype=np.float64),
                                         np.asarray(corner_uv)[faces], size)
    tri = faces[tri]
    P = np.einsum("kc,kcd->kd", bary, fitted.V[fitted.F[tri]])
    sqd, hit, C = igl.point_mesh_squared_distance(P, target.V, target.F)
    hit = hit.astype(np.int64)
    tb = np.clip(barycentric(C, target, hit), 0, 1)
    tb /= np.maximum(tb.sum(axis=1, keepdims=True), 1e-300)
    n_fit = fitted.vertex_normals()
    n_gen = interpolate(n_fit, fitted.F, tri, bary)
    n_tgt = target.face_normals()[hit]
    agree = np.einsum("ij,ij->i", n_gen, n_tgt) > 0.5 * np.linalg.norm(n_gen, axis=1)
    colours, have = _target_colours(target, hit, tb, notes)
    ok = have & agree & (np.sqrt(sqd) <= BAKE_DISTANCE * w_eye)
    values = np.zeros((size, size, 3))
    known = np.zeros((size, size), dtype=bool)
    inside = np.zeros((size, size), dtype=bool)
    inside[rows, cols] = True
    values[rows[ok], cols[ok]] = colours[ok]
    known[rows[ok], cols[ok]] = True
    if known.any():
        values = fill_pull_push(values, known)
    image = np.clip(np.rint(values * 255.0), 0, 255).astype(np.uint8)
    return Bake(image=image, covered=known, inside=inside)
