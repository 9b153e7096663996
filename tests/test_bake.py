"""The target's look baked onto the generic's texture layout: a hand-computed rasterisation, the fill, the
generic's own texture onto itself, and an individual whose colour is a known function of the generic's
surface."""

import json

import numpy as np
import pytest

import facexfer
from facexfer import synth
from facexfer.appearance import Appearance, Material
from facexfer.bake import bake_texture, fill_pull_push, texel_points

from conftest import checker_png
from tools import blender_import


def test_texel_points_of_a_half_square():
    """The triangle (0,0), (1,0), (0,1) of UV space on 4 x 4 texels: the texel centres with u + v <= 1, which
    are the 10 with column <= row (row 0 at the top), each at its barycentric coordinates."""
    rows, cols, tri, bary = texel_points([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [[0, 1, 2]], 4)
    assert sorted(zip(rows.tolist(), cols.tolist())) == [(r, c) for r in range(4) for c in range(4) if c <= r]
    assert (tri == 0).all() and np.allclose(bary.sum(axis=1), 1.0)
    u, v = (cols + 0.5) / 4, 1.0 - (rows + 0.5) / 4
    assert np.allclose(bary[:, 1], u) and np.allclose(bary[:, 2], v)
    # a triangle with a corner of no texture coordinate has no texels
    assert len(texel_points([[0.0, 0.0], [1.0, 0.0]], [[0, 1, -1]], 4)[0]) == 0


def test_the_fill_keeps_what_is_known_and_spreads_it():
    rng = np.random.default_rng(0)
    values = rng.random((16, 16, 3))
    known = rng.random((16, 16)) < 0.1
    out = fill_pull_push(values, known)
    assert np.array_equal(out[known], values[known]) and np.isfinite(out).all()
    assert out.min() >= values[known].min() - 1e-12 and out.max() <= values[known].max() + 1e-12  # a mean of them
    flat = fill_pull_push(np.where(known[..., None], 0.25, 0.0), known)
    assert np.allclose(flat, 0.25)  # one colour known: that colour everywhere


@pytest.mark.parametrize("size", [256, 512])
def test_the_generics_own_texture_onto_itself_is_the_same_image(ict_generic, tmp_path, size):
    from PIL import Image

    g = ict_generic
    path = checker_png(tmp_path / "checker.png", size=size)
    look = Appearance(uv=g.uv[0], corner_uv=g.uv[1], materials=(Material("skin", texture=path),),
                      face_material=np.zeros(g.neutral.n_faces, dtype=np.int64))
    bake = bake_texture(g.neutral, g.uv[0], g.uv[1], facexfer.Mesh(g.neutral.V, g.neutral.F, appearance=look),
                        g.w_eye, size=size)
    src = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    mse = np.mean((bake.image[bake.covered].astype(float) - src[bake.covered]) ** 2)
    assert 10 * np.log10(255.0 ** 2 / max(mse, 1e-12)) >= 35.0
    assert bake.covered_share > 0.99 and (bake.covered <= bake.inside).all()


def test_a_known_colour_on_an_individual_is_baked_where_it_belongs(ict_dir):
    """The individual's vertex colours are a linear ramp of the generic's rest position (by the true
    correspondence); each covered texel's colour is the ramp at the generic's rest point of that texel."""
    source = synth.Source.from_ict(ict_dir)
    g = source.generic
    ind = synth.make_individual(synth.Spec("bake", seed=7, sigma=1.0, remesh="retriangulate", vertices=15000,
                                           unit="mm"), source)
    lo, hi = g.neutral.V.min(axis=0), g.neutral.V.max(axis=0)

    def ramp(X):
        return (X - lo) / (hi - lo)

    colours = np.clip(ind.to_target(ramp(g.neutral.V)), 0.0, 1.0)
    target = facexfer.Mesh(ind.target.V, ind.target.F, appearance=Appearance(colors=colours))
    r = facexfer.transfer(g, target, expressions=["jawOpen"])
    bake = bake_texture(r.deformed, g.uv[0], g.uv[1], target, r.fit.w_eye, size=512)
    rows, cols, tri, bary = texel_points(g.uv[0], g.uv[1], 512)
    rest = np.einsum("kc,kcd->kd", bary, g.neutral.V[g.neutral.F[tri]])
    ok = bake.covered[rows, cols]
    err = np.abs(bake.image[rows, cols].astype(float) / 255.0 - ramp(rest)).max(axis=1)[ok]
    assert ok.mean() > 0.6 and np.quantile(err, 0.95) <= 0.02


@pytest.fixture(scope="module")
def baked_head(ict_generic, textured_head, tmp_path_factory):
    head = facexfer.read_mesh(textured_head)
    r = facexfer.transfer(ict_generic, head, expressions=["jawOpen", "eyeBlink_L"])
    out = tmp_path_factory.mktemp("baked") / "out"
    r.save(out, topology="generic")
    return out


def test_the_generic_topology_carries_the_baked_texture(baked_head):
    """The ICT layout spans two UDIM tiles for the skin (the face, the head and neck): an image each, each the
    image of its own material; the interior's faces are untextured."""
    from PIL import Image

    from facexfer.gltf import read_glb

    out = baked_head
    for tile in (1001, 1002):
        assert Image.open(out / f"texture_{tile}.png").size == (1024, 1024)
        covered = np.asarray(Image.open(out / f"texture_covered_{tile}.png"))
        assert covered.any() and not covered.all()  # outside the islands: filled, not covered
    said = json.loads((out / "landmarks.json").read_text())["texture"]
    assert 0.9 < said["covered_share"] <= 1.0 and said["images"] == ["texture_1001.png", "texture_1002.png"]
    mtl = (out / "materials.mtl").read_text()
    assert "map_Kd texture_1001.png" in mtl and "map_Kd texture_1002.png" in mtl and "newmtl interior" in mtl
    look = facexfer.read_mesh(out / "neutral.obj").appearance
    assert [m.name for m in look.materials] == ["skin_1001", "skin_1002", "interior"]
    assert len(read_glb(out / "expressions.glb")["images"]) == 2


def test_a_head_without_colour_gets_no_texture(ict_generic, tmp_path):
    g = ict_generic
    r = facexfer.transfer(g, facexfer.Mesh(g.neutral.V * 10.0, g.neutral.F), expressions=["jawOpen"])
    r.save(tmp_path / "plain", topology="generic", format="glb")
    assert not (tmp_path / "plain" / "texture.png").exists()
    assert "texture" not in json.loads((tmp_path / "plain" / "landmarks.json").read_text())


@pytest.mark.heavy
def test_blender_shows_the_baked_texture(baked_head):
    got = blender_import(baked_head / "expressions.glb", key="jawOpen")
    assert got["uv_layers"] and got["materials"] == ["skin_1001", "skin_1002", "interior"] and len(got["images"]) == 2
