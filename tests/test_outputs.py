"""The outputs as the tools users load them in see them: a textured game head (quads, UV seams, normals, an
MTL with a texture) comes back with its texture coordinates, normals and texture in every output, the glTF in
metres with ARKit names, passing the Khronos validator, loading in three.js and in Blender."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

import facexfer
from facexfer.gltf import read_glb
from facexfer.names import ARKIT
from tools import assert_valid_glb, blender_import, blender_obj_normals, blender_obj_to_glb, livelink_csv, three_view


@pytest.fixture(scope="module")
def textured_result(ict_generic, textured_head):
    return facexfer.transfer(ict_generic, textured_head)


@pytest.fixture(scope="module")
def saved(textured_result, tmp_path_factory):
    out = tmp_path_factory.mktemp("saved") / "head"
    return textured_result.save(out, names="arkit")


def _lines(path):
    return path.read_bytes().splitlines(True)


def test_obj_outputs_differ_from_the_input_only_in_v_and_vn_lines(saved, textured_head):
    source = _lines(textured_head)
    assert (saved / "neutral.obj").read_bytes() == textured_head.read_bytes()
    objs = sorted(saved.glob("*.obj"))
    assert len(objs) == 51 + 4 + 1  # ARKit's shapes but tongueOut, the four halves, the neutral
    other = [i for i, ln in enumerate(source) if not ln.startswith((b"v ", b"vn "))]
    for path in objs:
        lines = _lines(path)
        assert len(lines) == len(source), path.name
        assert [lines[i] for i in other] == [source[i] for i in other], path.name
        assert all(a.split(b" ", 1)[0] == b.split(b" ", 1)[0] for a, b in zip(lines, source)), path.name  # v, vn
    jaw = _lines(saved / "jawOpen.obj")
    assert sum(a != b for a, b in zip(jaw, source) if a.startswith(b"v ")) > 1000  # the jaw's vertices moved
    assert sum(a != b for a, b in zip(jaw, source) if a.startswith(b"vn ")) > 1000  # and their normals turned
    # the material and its texture are beside them, as the input had them
    for rel in ("head.mtl", "textures/skin.png"):
        assert (saved / rel).read_bytes() == (textured_head.parent / rel).read_bytes()


def test_an_expressions_obj_is_lit_as_the_glb_lights_that_morph_target(saved, textured_result):
    # Blender and three.js light an OBJ by its vn lines: the expression's, as the glTF's base normals plus
    # its morph target's normal change give them, not the neutral's
    r = textured_result
    g = read_glb(saved / "expressions.glb")
    tri = g["indices"].reshape(-1)
    a = r.target.appearance
    for name in ("jawOpen", "eyeBlinkLeft"):
        back = facexfer.read_mesh(saved / f"{name}.obj").appearance
        assert np.array_equal(back.corner_normal, a.corner_normal)
        glb = g["normals"][tri] + g["target_normals"][name][tri]
        glb /= np.linalg.norm(glb, axis=1, keepdims=True)
        obj = back.normals[back.corner_normal].reshape(-1, 3)
        assert np.abs(obj - glb).max() < 1e-4, name  # float32 in the glb
        assert np.abs(obj - a.normals[a.corner_normal].reshape(-1, 3)).max() > 0.1, name  # and they did turn


def test_obj_outputs_read_back_as_the_expressions_with_their_appearance(saved, textured_result):
    r = textured_result
    back = facexfer.read_mesh(saved / "jawOpen.obj")
    assert np.abs(back.V - r.expressions["jawOpen"]).max() <= 1e-11 * np.abs(back.V).max()
    a, b = r.target.appearance, back.appearance
    assert np.array_equal(a.corner_uv, b.corner_uv) and np.array_equal(a.uv, b.uv)
    assert np.array_equal(a.corner_normal, b.corner_normal) and b.texture is not None
    summed = facexfer.read_mesh(saved / "browInnerUp.obj").V - r.target.V
    halves = sum(r.expressions[n] - r.target.V for n in ("browInnerUp_L", "browInnerUp_R"))
    assert np.abs(summed - halves).max() <= 1e-10 * np.abs(r.target.V).max()


def test_what_a_ply_or_stl_output_cannot_hold_of_the_head_is_said(textured_result, tmp_path):
    import meshio

    r = textured_result
    with pytest.warns(UserWarning) as said:
        out = r.save(tmp_path / "ply", format="ply")
    notes = [str(w.message) for w in said]
    assert any("texture coordinates are split at seams" in n for n in notes)  # the head has UV seams
    assert not any("texture image" in n for n in notes)
    # its texture named as MeshLab names one, and beside the PLY: read back, the PLY is textured
    assert b"\ncomment TextureFile textures/skin.png\n" in (out / "jawOpen.ply").read_bytes()[:400]
    assert facexfer.read_mesh(out / "jawOpen.ply").appearance.texture == (out / "textures" / "skin.png").resolve()
    assert not (out / "head.mtl").exists()  # the PLY names its image, not the OBJ's material library
    jaw = meshio.read(out / "jawOpen.ply").point_data  # the turned normals, one per vertex
    want = r.target.with_vertices(r.expressions["jawOpen"]).appearance.normals
    assert np.abs(np.column_stack([jaw[k] for k in ("nx", "ny", "nz")]) - want).max() < 1e-6
    with pytest.warns(UserWarning, match=r"STL holds positions and faces only: the STL outputs leave out its "
                                         r"texture coordinates, normals and materials, which expressions\.glb"):
        r.save(tmp_path / "stl", format="stl")


def test_the_glb_carries_texture_coordinates_normals_and_the_texture(saved, textured_result, textured_head):
    r = textured_result
    g = read_glb(saved / "expressions.glb")
    doc = g["json"]
    assert doc["asset"]["extras"]["facexfer"]["unit"] == "mm"  # the head is in millimetres: found
    a = r.target.appearance
    # every corner of the input is a glTF vertex with its position (in metres) and texture coordinate
    k = len(g["positions"])
    assert r.target.n_vertices < k <= r.target.n_vertices + len(a.uv)  # vertices split at UV seams
    corner_pos = (r.target.V[r.target.F] * 0.001).reshape(-1, 3)
    corner_uv = a.uv[a.corner_uv].reshape(-1, 2) * [1, -1] + [0, 1]  # glTF's v runs down from the top
    tri = g["indices"].reshape(-1)
    assert np.allclose(g["positions"][tri], corner_pos, atol=1e-7)
    assert np.allclose(g["texcoords"][tri], corner_uv, atol=1e-6)
    # the seams' copies after every vertex of the head: the file's vertex i is the head's i (data made per vertex
    # of the OBJ lines up with the glb)
    n = r.target.n_vertices
    assert np.allclose(g["positions"][:n], r.target.V * 0.001, atol=1e-7)
    assert np.allclose(np.linalg.norm(g["normals"], axis=1), 1, atol=1e-6)
    assert np.allclose(g["normals"][tri], (a.normals[a.corner_normal].reshape(-1, 3)
                                            / np.linalg.norm(a.normals[a.corner_normal].reshape(-1, 3), axis=1)[:, None]),
                       atol=1e-5)
    assert g["images"] == [(textured_head.parent / "textures" / "skin.png").read_bytes()]
    material = doc["materials"][doc["meshes"][0]["primitives"][0]["material"]]
    assert material["name"] == "skin" and material["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0}
    # named as the OBJ names them: its object ("o head"), its texture's file (importers name things so)
    assert doc["nodes"][0]["name"] == doc["meshes"][0]["name"] == "head" and doc["images"][0]["name"] == "skin"
    assert doc["meshes"][0]["weights"] == [0.0] * len(g["targets"])
    assert doc["meshes"][0]["primitives"][0]["extras"]["targetNames"] == list(g["targets"])
    # each target: the displacement in metres and the change of the normals
    D = (r.expressions["jawOpen"] - r.target.V) * 0.001
    assert np.allclose(g["targets"]["jawOpen"][tri], D[r.target.F].reshape(-1, 3), atol=1e-8)
    assert np.abs(g["target_normals"]["jawOpen"]).max() > 0.1  # the opened jaw turns normals


def test_vertices_split_at_a_seam_move_as_one(saved):
    g = read_glb(saved / "expressions.glb")
    P = g["positions"]
    _, first, inverse = np.unique(P, axis=0, return_index=True, return_inverse=True)
    split = first[inverse.ravel()] != np.arange(len(P))
    assert split.sum() > 300  # the ICT layout has seams
    for name, D in g["targets"].items():
        assert np.array_equal(D[split], D[first[inverse.ravel()]][split]), name


def test_every_glb_passes_the_khronos_validator(saved, textured_result, tmp_path):
    sparse = textured_result.save(tmp_path / "sparse", format="glb", sparse=True)
    plain = facexfer.transfer(textured_result.generic, facexfer.Mesh(textured_result.target.V, textured_result.target.F),
                              expressions=["jawOpen"], landmarks=textured_result.landmarks.positions)
    untextured = plain.save(tmp_path / "plain", format="glb")
    assert_valid_glb(saved / "expressions.glb", sparse / "expressions.glb", untextured / "expressions.glb")


def test_a_capture_played_on_the_textured_head_keeps_its_texture(saved, tmp_path):
    W = np.random.default_rng(0).uniform(0, 1, (24, 52))
    anim = facexfer.animate(saved, livelink_csv(tmp_path / "take.csv", W, rate=24), tmp_path / "take.glb")
    before, after = read_glb(saved / "expressions.glb"), read_glb(tmp_path / "take.glb")
    assert after["images"] == before["images"] and np.array_equal(after["texcoords"], before["texcoords"])
    assert anim.frames == 24 and "browInnerUp" in anim.driven and anim.missing == ["tongueOut"]
    assert_valid_glb(tmp_path / "take.glb")


def test_sparse_targets_are_smaller_and_within_their_tolerance(saved, textured_result, tmp_path):
    from facexfer.pipeline import SPARSE_TOLERANCE

    out = textured_result.save(tmp_path / "sparse", format="glb", sparse=True, names="arkit")
    dense, sparse = read_glb(saved / "expressions.glb"), read_glb(out / "expressions.glb")
    size = (saved / "expressions.glb").stat().st_size / (out / "expressions.glb").stat().st_size
    assert size >= 2.0, size
    tol = SPARSE_TOLERANCE * textured_result.fit.w_eye * 0.001  # in metres, as the file is
    for name in dense["targets"]:
        err = np.linalg.norm(dense["targets"][name] - sparse["targets"][name], axis=1).max()
        assert err <= tol * (1 + 1e-4), name



def test_a_head_far_from_the_origin_keeps_its_shape_in_the_glb(tmp_path):
    """A georeferenced scan (metres, 4200 km from the origin): float32 positions there are steps of 0.25 m, so
    they are written about the head's centre, which its node's translation puts back."""
    from facexfer.gltf import write_glb

    rng = np.random.default_rng(0)
    V = 0.1 * rng.random((50, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(48)])
    far = V + [5.0e5, 4.2e6, 120.0]
    up = np.zeros_like(V)
    up[:, 1] = 0.01
    doc = read_glb(write_glb(tmp_path / "far.glb", far, F, {"up": up}))
    assert np.abs(doc["positions"] + doc["translation"] - far).max() < 1e-7 and np.allclose(doc["targets"]["up"], up)
    assert np.abs(doc["positions"]).max() < 0.1
    near = read_glb(write_glb(tmp_path / "near.glb", V + 1.0, F, {}))  # a head on a body, a metre up: as it is
    assert "translation" not in near["json"]["nodes"][0] and np.allclose(near["positions"], V + 1.0)
    assert_valid_glb(tmp_path / "far.glb")


def test_a_sparse_target_that_does_not_move_has_no_empty_buffer_view(tmp_path):
    """A primitive that a shape leaves still (a second material's in eyeLookUp): its sparse target has no indices,
    and glTF forbids an empty bufferView (the validator's VALUE_NOT_IN_RANGE)."""
    from facexfer.gltf import write_glb

    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    up = np.zeros_like(V)
    up[3, 2] = 0.25
    path = write_glb(tmp_path / "still.glb", V, F, {"still": np.zeros_like(V), "up": up}, sparse=1e-6)
    doc = read_glb(path)
    assert np.array_equal(doc["targets"]["still"], np.zeros((4, 3))) and np.allclose(doc["targets"]["up"], up)
    assert all(view["byteLength"] > 0 for view in doc["json"]["bufferViews"])
    assert_valid_glb(path)
@pytest.mark.parametrize("sparse", [False, True])
def test_the_glb_is_the_same_made_on_one_thread_or_several(textured_result, tmp_path, monkeypatch, sparse):
    import facexfer.gltf as gltf

    got = {}
    for threads in (1, 3):
        monkeypatch.setattr(gltf, "_threads", lambda: threads)
        for topology in ("target", "generic"):  # a glTF vertex per corner (its seams and normals), and per vertex
            out = textured_result.save(tmp_path / f"{threads}-{topology}", format="glb", sparse=sparse,
                                       topology=topology)
            got[threads, topology] = (out / "expressions.glb").read_bytes()
    assert got[1, "target"] == got[3, "target"] and got[1, "generic"] == got[3, "generic"]


@pytest.mark.parametrize("room", ["kept", "too small"])
def test_a_written_glb_holds_what_glb_bytes_makes_whether_or_not_its_json_fits_the_room(tmp_path, monkeypatch, room):
    import struct

    import facexfer.gltf as gltf

    rng = np.random.default_rng(3)
    V = rng.normal(size=(40, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(38)])
    targets = {f"shape{i}": rng.normal(size=(40, 3)) * 0.01 for i in range(6)}
    if room == "too small":  # the chunk, already written, moves up once to make way for the JSON
        monkeypatch.setattr(gltf, "_json_room", lambda targets, options: 16)
        monkeypatch.setattr(gltf, "_move_up", _small_blocks(gltf._move_up))
    path = gltf.write_glb(tmp_path / "t.glb", V, F, targets, extras={"note": "x" * 50})
    data, want = path.read_bytes(), gltf.glb_bytes(V, F, targets, extras={"note": "x" * 50})
    doc, binary, _ = gltf._unpack_glb(data)
    want_doc, want_binary, _ = gltf._unpack_glb(want)
    assert doc == want_doc and binary == want_binary
    length, (jlen,) = struct.unpack_from("<III", data)[2], struct.unpack_from("<I", data, 12)
    assert length == len(data) and jlen % 4 == 0
    js = data[20:20 + jlen]
    assert js.rstrip(b" ") == json.dumps(want_doc, separators=(",", ":")).encode()  # padded with spaces alone
    if room == "too small":
        assert data == want
    else:
        assert len(data) > len(want)  # the room's spaces


def _small_blocks(move_up):
    """:func:`facexfer.gltf._move_up` in blocks of 64 bytes: a chunk of several blocks moved, the last first."""
    return lambda f, start, length, by: move_up(f, start, length, by, block=64)


def test_morph_targets_are_made_ahead_in_order_and_an_error_is_raised():
    import threading
    import time

    from facexfer.gltf import _in_order

    lock, started = threading.Lock(), [0]

    def slow(x):
        with lock:
            started[0] += 1
        time.sleep(0.01 * (x % 3))  # later items may finish first
        if x == 7:
            raise ValueError("item 7")
        return x * x

    gen = _in_order(slow, list(range(10)), 3)
    assert next(gen) == 0
    time.sleep(0.2)
    assert started[0] == 4  # the first one taken and three ahead, not all ten held at once
    assert [next(gen) for _ in range(6)] == [x * x for x in range(1, 7)]
    with pytest.raises(ValueError, match="item 7"):
        next(gen)
    assert list(_in_order(slow, list(range(5)), 1)) == [0, 1, 4, 9, 16]


def test_arkit_and_livelink_names_against_apples_list(saved, textured_result, tmp_path):
    manifest = json.loads((saved / "names.json").read_text())
    written = list(read_glb(saved / "expressions.glb")["targets"])
    assert [n for n in ARKIT if n not in written] == ["tongueOut"] and manifest["missing"] == ["tongueOut"]
    assert manifest["names"]["browInnerUp"] == ["browInnerUp_L", "browInnerUp_R"]
    live = textured_result.save(tmp_path / "live", format="glb", names="livelink")
    names = list(read_glb(live / "expressions.glb")["targets"])
    pascal = [a[0].upper() + a[1:] for a in ARKIT]
    assert [n for n in pascal if n not in names] == ["TongueOut"] and "EyeBlinkLeft" in names and "JawOpen" in names


def test_the_unit_is_found_or_given(textured_result, tmp_path):
    from facexfer.units import resolve_unit

    out = textured_result.save(tmp_path / "cm", format="glb", unit="cm")
    g = read_glb(out / "expressions.glb")
    assert np.allclose(g["positions"].max(axis=0), textured_result.target.V.max(axis=0) * 0.01, rtol=1e-5)
    assert resolve_unit("auto", 0.03)[0] == "m" and resolve_unit("auto", 1.1)[0] == "in"
    assert resolve_unit("auto", 30.0)[0] == "mm" and resolve_unit("auto", 2.9)[0] == "cm"
    unit, scale, said = resolve_unit("auto", 300.0)  # a giant or a toy: no human unit, written as it is
    assert unit is None and scale == 1.0 and "--unit" in said
    with pytest.raises(facexfer.FacexferError, match=r"unknown unit 'ft'; expected auto or one of m, cm, mm, in"):
        resolve_unit("ft", 1.0)


@pytest.mark.heavy
def test_three_js_lists_the_names_shows_the_texture_and_opens_the_jaw(saved):
    seen = three_view(saved / "expressions.glb", target="jawOpen")
    assert seen["names"] == list(read_glb(saved / "expressions.glb")["targets"])
    assert seen["textured"] and seen["hasUv"] and seen["hasNormal"]
    assert 0.15 < seen["size"][1] < 0.6  # metres: a head and neck, not a building
    rest, jaw = seen["shots"]["rest"].astype(int), seen["shots"]["target"].astype(int)
    face = rest.sum(axis=2) > 30
    assert face.mean() > 0.1  # the head fills the picture
    colours = {tuple(c) for c in (rest[face] // 32).tolist()}
    assert len(colours) > 20  # the checker's colours, not one shaded grey
    changed = np.abs(jaw - rest).sum(axis=2) > 60
    rows = np.flatnonzero(changed.any(axis=1))
    assert changed.sum() > 200 and rows.mean() > np.flatnonzero(face.any(axis=1)).mean()  # the lower face moved


@pytest.mark.heavy
def test_blender_imports_shape_keys_uvs_and_material(saved):
    got = blender_import(saved / "expressions.glb", key="jawOpen")
    g = read_glb(saved / "expressions.glb")
    assert got["meshes"] == 1 and got["shape_keys"] == ["Basis", *g["targets"]]
    assert got["uv_layers"] and got["materials"] == ["skin"] and got["images"]
    D = np.array(got["displacement"])
    assert D.shape == g["targets"]["jawOpen"].shape
    # Blender is Z up: its (x, y, z) is glTF's (x, -z, y)
    want = g["targets"]["jawOpen"][:, [0, 2, 1]] * [1, -1, 1]
    assert np.abs(D - want).max() < 1e-6


@pytest.mark.heavy
def test_blender_lights_an_expressions_obj_with_its_own_turned_normals(saved, textured_result):
    # Blender takes an OBJ's vn lines as custom normals: the neutral's would light the opened jaw as closed
    r = textured_result
    neutral, jaw = (blender_obj_normals(saved / f"{n}.obj") for n in ("neutral", "jawOpen"))
    assert jaw["custom"] and np.array_equal(jaw["vertices"], neutral["vertices"])
    want = r.target.with_vertices(r.expressions["jawOpen"]).appearance.normals  # the head's vn is per vertex
    assert np.degrees(np.arccos(np.clip(np.sum(jaw["normals"] * want[jaw["vertices"]], axis=1), -1, 1))).max() < 0.5
    turned = np.degrees(np.arccos(np.clip(np.sum(jaw["normals"] * neutral["normals"], axis=1), -1, 1)))
    assert (turned > 20).sum() > 1000  # the jaw's corners are lit as the opened jaw


@pytest.mark.heavy
def test_fbx_through_blender_keeps_the_blend_shapes(saved, tmp_path, capsys):
    from facexfer.cli import main

    assert main(["export", str(saved), "--fbx", str(tmp_path / "head.fbx")]) == 0
    assert "[facexfer] writing the FBX (Blender): " in capsys.readouterr().err  # a line per stage, as every command
    glb, fbx = blender_import(saved / "expressions.glb", key="jawOpen"), blender_import(tmp_path / "head.fbx",
                                                                                          key="jawOpen")
    assert fbx["shape_keys"] == glb["shape_keys"] and fbx["uv_layers"] and fbx["materials"] == ["skin"]
    # the same motion, in the FBX's own frame and unit: compare after the best uniform scale
    a, b = np.array(glb["displacement"]), np.array(fbx["displacement"])
    assert a.shape == b.shape
    M = np.array(fbx["matrix_world"])[:3, :3]
    b = b @ M.T  # the object's transform puts the mesh back in the scene's frame
    s = float(np.sum(a * b) / np.sum(b * b))
    assert 0.9 < s < 1.1 and np.abs(a - s * b).max() < 1e-4 * np.abs(a).max() + 1e-7


_FBX_IMAGES = r"""
import json, os, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.fbx(filepath=sys.argv[1])
out = {}
for m in bpy.data.materials:
    images = [n.image for n in (m.node_tree.nodes if m.node_tree else []) if n.type == "TEX_IMAGE" and n.image]
    out[m.name] = [list(i.pixels[:3]) for i in images]
print("FACEXFER-JSON " + json.dumps(out), flush=True)
os._exit(0)
"""


@pytest.mark.heavy
def test_fbx_of_a_head_with_two_textures_keeps_each(tmp_path, monkeypatch):
    """glTF's images come into Blender packed, without file names; the FBX exporter had embedded one of them
    and given every material that one."""
    from facexfer.appearance import Appearance, Material
    from facexfer.bake import _png
    from facexfer.export import export_fbx
    from facexfer.gltf import write_glb
    from tools import bpy_available, require, run_blender

    require(bpy_available(), "Blender as a Python module (pip install bpy)")
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    solid = {name: _png(np.full((8, 8, 3), rgb, dtype=np.uint8)) for name, rgb in (("red", (255, 0, 0)),
                                                                                  ("blue", (0, 0, 255)))}
    look = Appearance(uv=V[:, :2].copy(), corner_uv=F.copy(), face_material=np.array([0, 1]),
                      materials=tuple(Material(name, image=png) for name, png in solid.items()))
    glb = write_glb(tmp_path / "two.glb", V, F, {"up": np.tile([0.0, 0, 0.1], (4, 1))}, appearance=look)
    system = tmp_path / "system-tmp"  # the system's temporary folder, as Blender's process sees it
    system.mkdir()
    monkeypatch.setenv("TMPDIR", str(system))
    export_fbx(glb, tmp_path / "two.fbx")
    assert list(system.iterdir()) == []  # Blender's session folder went with the export's own
    done = run_blender(_FBX_IMAGES, tmp_path / "two.fbx")
    line = next(ln for ln in done.stdout.splitlines() if ln.startswith("FACEXFER-JSON "))
    got = json.loads(line[len("FACEXFER-JSON "):])
    assert np.allclose(got["red"], [[1, 0, 0]]) and np.allclose(got["blue"], [[0, 0, 1]]), got
    assert sorted(p.name for p in tmp_path.iterdir()) == ["system-tmp", "two.fbx", "two.glb"]  # nothing else


@pytest.mark.heavy
def test_fbx_of_an_animation_carries_the_performance(saved, tmp_path):
    # Unity and Unreal take a performance as an FBX's animation: the exporter had been told not to bake any
    from facexfer.animation import read_animation
    from facexfer.export import export_fbx

    rng = np.random.default_rng(3)
    W = rng.uniform(0, 1, (12, 52))
    rotations = np.zeros((12, 9))
    rotations[:, 0] = np.linspace(0.0, 0.4, 12)  # the head turns
    # resampled at 12.5 fps, not a whole rate: Blender's glTF importer and FBX exporter count fps_base the
    # opposite ways, so the take must be baked at a whole rate (12) for every frame to keep its time
    facexfer.animate(saved, livelink_csv(tmp_path / "take.csv", W, rate=30, rotations=rotations), tmp_path / "take.glb",
                     capture_fps=30, fps=12.5)
    got = export_fbx(tmp_path / "take.glb", tmp_path / "take.fbx")
    assert got["fps"] == 12 and got["frames"] == 6  # 11/30 s at 12 fps: frames 0..5, the last past the end
    fbx = blender_import(tmp_path / "take.fbx")
    assert fbx["fps"] == pytest.approx(12)
    keys = next(curves for name, curves in fbx["actions"].items() if name.startswith("Key"))
    want = read_animation(tmp_path / "take.glb")
    weights = next(iter(want["weights"].values()))
    for shape in ("jawOpen", "eyeBlinkLeft", "mouthSmileRight"):  # the saved result has ARKit names
        k = np.array(keys[f'key_blocks["{shape}"].value[0]'])
        t = (k[:, 0] - k[0, 0]) / 12  # each baked frame at its time: the glTF's weight there, between its keys
        assert len(k) == 6 and np.abs(k[:, 1] - np.interp(t, want["times"], weights[shape])).max() < 1e-4, shape
    head = next(curves for name, curves in fbx["actions"].items() if name.startswith("facexfer_head|"))
    turned = [np.ptp(np.array(c)[:, 1]) for path, c in head.items() if path.startswith("rotation")]
    assert max(turned) == pytest.approx(0.4, abs=0.01)  # the yaw, about one axis, to the take's end


def test_export_says_what_it_needs(tmp_path, monkeypatch):
    import facexfer.export as export
    from facexfer import FacexferError

    with pytest.raises(FacexferError, match=r"nothere: not a facexfer result"):
        export.export_fbx(tmp_path / "nothere", tmp_path / "a.fbx")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "expressions.glb").write_bytes(b"glTF")
    with pytest.raises(FacexferError, match=r"a.obj: expected a path ending in .fbx"):
        export.export_fbx(tmp_path / "r", tmp_path / "a.obj")
    monkeypatch.setattr(export, "_bpy_missing", lambda: True)
    with pytest.raises(FacexferError, match=r"pip install 'facexfer\[blender\]'"):
        export.export_fbx(tmp_path / "r", tmp_path / "a.fbx")
    monkeypatch.undo()
    if not export._bpy_missing():
        # a file that is not a glTF binary, refused by name (it was struct's 'unpack_from requires a buffer')
        with pytest.raises(FacexferError, match=r"expressions.glb: not a glTF 2.0 binary \(4 bytes"):
            export.export_fbx(tmp_path / "r", tmp_path / "a.fbx")
        # Blender refuses a glTF it cannot import: said, and nothing written
        doc = b'{"asset":{"version":"2.0"},"meshes":[{"primitives":[{"attributes":{"POSITION":7}}]}],' \
              b'"nodes":[{"mesh":0}],"scenes":[{"nodes":[0]}]}  '
        (tmp_path / "r" / "expressions.glb").write_bytes(
            b"glTF" + (2).to_bytes(4, "little") + (20 + len(doc)).to_bytes(4, "little")
            + len(doc).to_bytes(4, "little") + b"JSON" + doc)
        with pytest.raises(FacexferError, match=r"a.fbx: Blender could not write the FBX"):
            export.export_fbx(tmp_path / "r", tmp_path / "a.fbx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


@pytest.fixture(scope="module")
def glb_head(textured_head, tmp_path_factory):
    """The textured head as a game artist exports it from Blender: a .glb, its vertices split at UV seams."""
    return blender_obj_to_glb(textured_head, tmp_path_factory.mktemp("glb-head") / "head.glb")


@pytest.mark.heavy
def test_a_textured_glb_head_comes_back_textured_in_its_own_vertex_order(ict_generic, glb_head, tmp_path, capsys):
    head = facexfer.read_mesh(glb_head)
    a = head.appearance
    assert a.uv is not None and a.normals is not None and a.materials[0].image is not None
    r = facexfer.transfer(ict_generic, glb_head, expressions=["jawOpen", "eyeBlink_L"], progress=True)
    said = capsys.readouterr().err
    assert re.search(r"\d+ vertices repeat another's position \(split at UV seams", said)
    out = r.save(tmp_path / "out", progress=True)
    said = capsys.readouterr().err
    # Blender wrote the OBJ's millimetre values as metres: said, and the file's own units kept
    assert "its coordinates look like mm" in said and "1000 times too large" in said
    g, given = read_glb(out / "expressions.glb"), read_glb(glb_head)
    assert np.array_equal(g["positions"], given["positions"]) and np.array_equal(g["texcoords"], given["texcoords"])
    assert g["images"] == given["images"] and g["json"]["materials"] == given["json"]["materials"]
    assert list(g["targets"]) == ["jawOpen", "eyeBlink_L"]
    # the copies of a vertex at a seam move as one
    _, first, inverse = np.unique(head.V, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.ravel()]
    assert (rep != np.arange(head.n_vertices)).sum() > 100
    for name in ("jawOpen", "eyeBlink_L"):
        D = r.expressions[name] - head.V
        assert np.array_equal(D, D[rep]) and np.abs(D).max() > 1.0, name
    assert_valid_glb(out / "expressions.glb")
    # its OBJ outputs carry its texture coordinates and normals by corner, and its material with the texture
    back = facexfer.read_mesh(out / "jawOpen.obj").appearance
    assert np.allclose(back.uv[back.corner_uv], a.uv[a.corner_uv], atol=1e-9)
    turned = head.with_vertices(r.expressions["jawOpen"]).appearance  # the normals turned with the jaw
    assert np.allclose(back.normals[back.corner_normal], turned.normals[turned.corner_normal], atol=1e-7)
    assert np.abs(turned.normals - a.normals).max() > 0.1
    assert [m.name for m in back.materials] == [m.name for m in a.materials] and back.texture is not None
    assert back.texture.read_bytes() == a.materials[0].image and np.array_equal(back.face_material, a.face_material)


def test_a_glb_with_morph_targets_of_the_same_names_has_them_replaced_in_place(saved, textured_result, tmp_path):
    # facexfer's own output as a target: its 55 morph targets are kept, the two written again replaced in place
    given = read_glb(saved / "expressions.glb")
    head = facexfer.read_mesh(saved / "expressions.glb")
    assert head.appearance.notes == () and head.template is not None
    r = facexfer.transfer(textured_result.generic, head, expressions=["jawOpen", "mouthClose"],
                          landmarks=textured_result.landmarks.positions * 0.001)
    out = r.save(tmp_path / "out", format="glb", names="arkit")
    got = read_glb(out / "expressions.glb")
    assert list(got["targets"]) == list(given["targets"])  # the same 55 names, in the same order
    assert np.array_equal(got["targets"]["eyeBlinkLeft"], given["targets"]["eyeBlinkLeft"])  # untouched
    moved = np.abs(got["targets"]["jawOpen"] - given["targets"]["jawOpen"]).max()
    assert moved < 0.05 * np.abs(given["targets"]["jawOpen"]).max()  # recomputed: nearly the same motion
    assert_valid_glb(out / "expressions.glb")


def test_what_a_gltf_has_that_is_not_kept_is_said(saved, textured_result, tmp_path, capsys):
    import base64

    # a .gltf (JSON with its buffer as a data URI) is read, but written anew: its morph targets are said lost
    import struct

    data = (saved / "expressions.glb").read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data[28 + jlen:]).decode()
    (tmp_path / "head.gltf").write_text(json.dumps(doc))
    head = facexfer.read_mesh(tmp_path / "head.gltf")
    assert head.template is None
    assert head.appearance.notes == ("head.gltf: its own 55 morph target(s) are not carried into facexfer's glTF",)
    r = facexfer.transfer(textured_result.generic, head, expressions=["jawOpen"],
                          landmarks=textured_result.landmarks.positions * 0.001)
    capsys.readouterr()
    r.save(tmp_path / "out", format="glb", progress=True)
    assert "note: head.gltf: its own 55 morph target(s) are not carried" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="its own 55 morph target"):
        r.save(tmp_path / "quiet", format="glb")


def test_a_glb_whose_mesh_two_nodes_draw_differently_is_written_anew_and_said_why(saved, textured_result, tmp_path):
    """The head's mesh drawn twice (a second node beside it): the copy is a separate part and keeps its place while
    the head moves, which one mesh's morph targets cannot say; facexfer's own glTF is written, and why is said."""
    def twice(doc):
        doc["nodes"].append({**doc["nodes"][0], "name": "copy", "translation": [0.5, 0.0, 0.0]})
        doc["scenes"][0]["nodes"].append(len(doc["nodes"]) - 1)
    (tmp_path / "twice.glb").write_bytes(_with_json(saved / "expressions.glb", twice))
    head = facexfer.read_mesh(tmp_path / "twice.glb")
    assert head.template is not None and head.n_vertices == 2 * len(read_glb(saved / "expressions.glb")["positions"])
    r = facexfer.transfer(textured_result.generic, head, expressions=["jawOpen"],
                          landmarks=textured_result.landmarks.positions * 0.001)
    with pytest.warns(UserWarning, match=r"expressions\.glb is facexfer's own glTF of the mesh, not twice\.glb with "
                                         r"the expressions added: its mesh .* is drawn by several nodes, which move "
                                         r"differently in jawOpen"):
        out = r.save(tmp_path / "out", format="glb")
    written = read_glb(out / "expressions.glb")
    assert len(written["json"]["nodes"]) == 1 and len(written["positions"]) == head.n_vertices
    moved = np.linalg.norm(written["targets"]["jawOpen"], axis=1)
    assert moved.max() > 0.01 and written["json"]["meshes"][0]["extras"]["targetNames"] == ["jawOpen"]


def _with_json(glb: Path, edit) -> bytes:
    """The .glb with its JSON chunk edited by ``edit(doc)`` (a test's own file surgery)."""
    import struct

    data = glb.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + jlen:]
    return struct.pack("<III", 0x46546C67, 2, 20 + len(js) + len(rest)) + struct.pack("<II", len(js), 0x4E4F534A) + js + rest


@pytest.fixture(scope="module")
def rigged_head(textured_head, tmp_path_factory):
    """The textured head skinned to a two-bone armature in Blender, with a morph target of its own, as .glb,
    and the same file as a VRM 0.x avatar (the VRM extension added)."""
    folder = tmp_path_factory.mktemp("rigged")
    glb = blender_obj_to_glb(textured_head, folder / "rigged.glb", rigged=True)

    def vrm(doc):
        doc.setdefault("extensionsUsed", []).append("VRM")
        doc.setdefault("extensions", {})["VRM"] = {
            "specVersion": "0.0", "meta": {"title": "test head"}, "humanoid": {"humanBones": []},
            "blendShapeMaster": {"blendShapeGroups": [{"name": "Neutral", "presetName": "neutral", "binds": [],
                                                       "materialValues": [], "isBinary": False}]}}
    (folder / "avatar.glb").write_bytes(_with_json(glb, vrm))
    return glb, folder / "avatar.glb"


@pytest.mark.heavy
def test_a_rigged_glb_keeps_its_skin_and_morph_targets_and_gains_the_expressions(ict_generic, rigged_head, tmp_path):
    glb, _ = rigged_head
    before = read_glb(glb)
    r = facexfer.transfer(ict_generic, glb, expressions=["jawOpen", "eyeBlink_L"])
    with pytest.warns(UserWarning, match=r"its coordinates look like mm .* 1000 times too large"):
        out = r.save(tmp_path / "out", names="arkit")
    after = read_glb(out / "expressions.glb")
    doc, old = after["json"], before["json"]
    assert doc["skins"] == old["skins"] and doc["nodes"] == old["nodes"] and doc["materials"] == old["materials"]
    prim, was = doc["meshes"][0]["primitives"][0], old["meshes"][0]["primitives"][0]
    assert {k: v for k, v in prim["attributes"].items()} == was["attributes"]  # JOINTS_0, WEIGHTS_0 as they were
    assert doc["meshes"][0]["extras"]["targetNames"] == ["puffy", "eyeBlinkLeft", "jawOpen"]
    assert doc["meshes"][0]["weights"] == [0.0, 0.0, 0.0]
    assert np.array_equal(after["targets"]["puffy"], before["targets"]["puffy"])  # its own morph target, intact
    assert np.array_equal(after["positions"], before["positions"])
    # the expressions in the mesh's own frame: the node Blender placed it by is undone (lengths are kept)
    D = r.expressions["jawOpen"] - r.target.V
    assert np.allclose(np.linalg.norm(after["targets"]["jawOpen"], axis=1), np.linalg.norm(D, axis=1), atol=1e-4)
    assert np.abs(after["target_normals"]["jawOpen"]).max() > 0.1
    # no issue the input did not have (Blender's export puts the skinned mesh under its armature: a warning)
    from tools import validate_glb
    new, orig = validate_glb(out / "expressions.glb", glb)
    assert new["numErrors"] == 0 and {m["code"] for m in new["messages"]} <= {m["code"] for m in orig["messages"]}
    got = blender_import(out / "expressions.glb", key="jawOpen")
    assert got["shape_keys"] == ["Basis", "puffy", "eyeBlinkLeft", "jawOpen"] and got["uv_layers"]
    # as FBX: the head alone, its blend shapes (not the mesh Blender's importer draws the bones with)
    from facexfer.export import export_fbx

    fbx = export_fbx(out, tmp_path / "rigged.fbx")
    assert fbx["meshes"] == 1 and fbx["shape_keys"] == got["shape_keys"]
    assert np.allclose(np.linalg.norm(got["displacement"], axis=1), np.linalg.norm(D, axis=1), atol=1e-4)
    # a capture played on it: the skin, its own target and its units as they were, the head turned above them
    k = 30
    rot = np.zeros((k, 9))
    rot[:, 0] = np.linspace(0, 0.3, k)
    W = np.zeros((k, 52))
    W[:, ARKIT.index("jawOpen")] = np.linspace(0, 1, k)
    anim = facexfer.animate(out, livelink_csv(tmp_path / "take.csv", W, rate=30, rotations=rot), tmp_path / "a.glb")
    assert anim.driven == {"eyeBlinkLeft": "eyeBlinkLeft", "jawOpen": "jawOpen"} and anim.not_driven == ["puffy"]
    played = read_glb(tmp_path / "a.glb")
    assert played["json"]["skins"] == doc["skins"] and np.array_equal(played["positions"], after["positions"])
    new, orig = validate_glb(tmp_path / "a.glb", glb)
    assert new["numErrors"] == 0 and {m["code"] for m in new["messages"]} <= {m["code"] for m in orig["messages"]}


@pytest.mark.heavy
def test_a_vrm_avatar_gains_its_expressions_as_vrm_blend_shape_groups(ict_generic, rigged_head, tmp_path):
    _, avatar = rigged_head
    r = facexfer.transfer(ict_generic, avatar, expressions=["jawOpen", "eyeBlink_L"])
    with pytest.warns(UserWarning, match=r"its coordinates look like mm"):
        out = r.save(tmp_path / "out", names="livelink", format="glb")
    assert (out / "expressions.vrm").read_bytes() == (out / "expressions.glb").read_bytes()
    doc = read_glb(out / "expressions.vrm")["json"]
    groups = doc["extensions"]["VRM"]["blendShapeMaster"]["blendShapeGroups"]
    assert [g["name"] for g in groups] == ["Neutral", "EyeBlinkLeft", "JawOpen"]  # as perfect-sync avatars name them
    assert groups[2]["binds"] == [{"mesh": 0, "index": 2, "weight": 100}]  # after the avatar's own "puffy"
    assert doc["extensions"]["VRM"]["meta"] == {"title": "test head"}
    from tools import validate_glb
    new, orig = validate_glb(out / "expressions.vrm", avatar)
    assert new["numErrors"] == 0 and {m["code"] for m in new["messages"]} <= {m["code"] for m in orig["messages"]}


def test_a_vrm_1_avatar_gains_custom_expressions_bound_to_its_mesh_node(tmp_path):
    from facexfer.gltf import write_glb

    V = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    write_glb(tmp_path / "plain.glb", V, F, {"smile": np.tile([0, 0, 0.01], (4, 1))})

    def vrm1(doc):
        doc.setdefault("extensionsUsed", []).append("VRMC_vrm")
        doc.setdefault("extensions", {})["VRMC_vrm"] = {"specVersion": "1.0", "meta": {"name": "quad"},
                                                        "expressions": {"preset": {"happy": {}}}}
    (tmp_path / "avatar.glb").write_bytes(_with_json(tmp_path / "plain.glb", vrm1))
    mesh = facexfer.read_mesh(tmp_path / "avatar.glb")
    assert mesh.template is not None and mesh.template.is_vrm
    D = np.tile([0, 0.02, 0], (4, 1))
    (tmp_path / "out.vrm").write_bytes(mesh.template.glb(mesh.V, mesh.F, {"jawOpen": D, "smile": 2 * D}))
    got = read_glb(tmp_path / "out.vrm")
    assert list(got["targets"]) == ["smile", "jawOpen"]  # its own first; "smile" replaced in place
    assert np.allclose(got["targets"]["smile"], 2 * D) and np.allclose(got["targets"]["jawOpen"], D)
    custom = got["json"]["extensions"]["VRMC_vrm"]["expressions"]["custom"]
    assert custom["jawOpen"]["morphTargetBinds"] == [{"node": 0, "index": 1, "weight": 1.0}]
    assert custom["smile"]["morphTargetBinds"] == [{"node": 0, "index": 0, "weight": 1.0}]
    assert got["json"]["extensions"]["VRMC_vrm"]["expressions"]["preset"] == {"happy": {}}
    from tools import validate_glb
    report = validate_glb(tmp_path / "out.vrm")[0]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]


def test_a_head_whose_up_is_not_the_files_y_stands_upright_in_the_glb(ict_generic, tmp_path):
    """glTF is Y-up with the face towards +Z: a Z-up head (Blender's STL and PLY) gets a parent node that stands
    it so, its vertices and morph targets as in the file; a Y-up one facing +X or -Z is turned to face +Z; one
    facing +Z, and one tilted off every axis, none; one whose forward is off every axis is said to lie down. A capture's head turn goes inside that node."""
    import warnings

    from facexfer.animation import read_animation
    from facexfer.pipeline import _upright

    turn = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +Y to +Z, +Z to -Y: the generic as a Z-up file has it
    M, said = _upright(turn)
    assert np.allclose(M @ turn, np.eye(3)) and "stands it upright" in said
    M, said = _upright(np.diag([1.0, -1, -1]))  # upside down
    assert np.allclose(M, np.diag([1.0, -1, -1])) and "the file's -Y" in said
    c, s_ = np.cos(np.radians(45)), np.sin(np.radians(45))
    assert _upright(np.eye(3)) == (None, None)
    assert _upright(np.array([[1.0, 0, 0], [0, c, -s_], [0, s_, c]])) == (None, None)  # tilted: the user's pose
    M, said = _upright(turn @ np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]))  # Z-up, looking off every axis
    assert M is None and "lying down" in said
    # upright, looking along +X or -Z (a scan so made): turned to face +Z, glTF's front; a quarter turn is said
    for yaw, facing in ((90, "+X"), (180, "-Z"), (-90, "-X")):
        a = np.radians(yaw)
        Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        M, said = _upright(Ry)
        assert np.allclose(M @ Ry, np.eye(3), atol=1e-12) and f"looks along the file's {facing}" in said
    assert _upright(np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])) == (None, None)  # turned 45 degrees: its pose
    g = ict_generic
    zup = facexfer.Mesh(g.neutral.V @ turn.T, g.neutral.F)
    r = facexfer.transfer(g, zup, expressions=["jawOpen"], landmarks=g.landmark_positions() @ turn.T)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        out = r.save(tmp_path / "zup", format="glb")
    assert any("the face's up is the file's +Z" in str(w.message) for w in seen)
    got = read_glb(out / "expressions.glb")
    doc = got["json"]
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    q = np.array(root["rotation"])  # x, y, z, w
    x, y, z, w = q
    Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert root["children"] == [0] and np.allclose(Rq @ turn, np.eye(3), atol=1e-12)
    scale = doc["asset"]["extras"]["facexfer"]["metres_per_unit"]
    assert np.allclose(got["positions"], zup.V * scale, atol=1e-6)  # the vertices as the file has them
    from tools import validate_glb

    assert validate_glb(out / "expressions.glb")[0]["numErrors"] == 0
    # a head turn: inside the upright node, so it turns about the face's own axes
    take = tmp_path / "take.csv"
    from tools import livelink_csv

    rot = np.zeros((10, 9))
    rot[:, 0] = np.linspace(0, 0.3, 10)
    livelink_csv(take, np.zeros((10, 52)), rate=30, rotations=rot)
    facexfer.animate(out, take, tmp_path / "turn.glb")
    doc2 = read_glb(tmp_path / "turn.glb")["json"]
    up_node = doc2["nodes"][doc2["scenes"][0]["nodes"][0]]
    assert up_node["rotation"] == root["rotation"] and doc2["nodes"][up_node["children"][0]]["name"] == "facexfer_head"
    assert read_animation(tmp_path / "turn.glb")["rotation"]
    assert validate_glb(tmp_path / "turn.glb")[0]["numErrors"] == 0



@pytest.mark.heavy
def test_a_skinned_mesh_is_read_where_its_joints_draw_it_not_moved_by_its_nodes(rigged_head, tmp_path):
    """glTF draws a skinned mesh by its joints and ignores the transform of its own node: that node moved 150 units
    (or scaled 0.01, as rigs from FBX are) does not move the head that is read. Its armature, the joints' parent,
    moves the joints and so the head, as three.js draws it: the head read moves with it."""
    from facexfer.gltf import _world_matrices

    glb, _ = rigged_head
    base = facexfer.read_mesh(glb)
    doc = read_glb(glb)["json"]
    skinned = [i for i, n in enumerate(doc["nodes"]) if "skin" in n]
    parents = [i for i, n in enumerate(doc["nodes"]) if set(n.get("children", [])) & set(skinned)]
    joints = {j for n in skinned for j in doc["skins"][doc["nodes"][n]["skin"]]["joints"]}
    assert skinned and parents, "the fixture's head is skinned, under its armature"

    def moving(nodes):
        def edit(d):
            for i in nodes:
                d["nodes"][i]["translation"] = [0.0, -150.0, 0.0]
                d["nodes"][i]["scale"] = [0.01, 0.01, 0.01]
                d["nodes"][i].pop("matrix", None)
        return edit

    (tmp_path / "moved.glb").write_bytes(_with_json(glb, moving(skinned)))
    got = facexfer.read_mesh(tmp_path / "moved.glb")
    assert np.allclose(got.V, base.V) and np.array_equal(got.F, base.F)
    # the armature moved: the joints with it (a joint's world transform changes by the armature's change)
    (tmp_path / "rig.glb").write_bytes(_with_json(glb, moving(parents)))
    after = read_glb(tmp_path / "rig.glb")["json"]
    j = next(iter(joints))
    change = _world_matrices(after)[j] @ np.linalg.inv(_world_matrices(doc)[j])
    rig = facexfer.read_mesh(tmp_path / "rig.glb")
    assert np.allclose(rig.V, base.V @ change[:3, :3].T + change[:3, 3], atol=1e-6 * np.abs(base.V).max())
    moved = moving(skinned + parents)
    # a mesh node without a skin is still placed by its node (as glTF draws it)
    def unskinned(d):
        moved(d)
        for i in skinned:
            d["nodes"][i].pop("skin")
    (tmp_path / "plain.glb").write_bytes(_with_json(glb, unskinned))
    assert not np.allclose(facexfer.read_mesh(tmp_path / "plain.glb").V, base.V)
