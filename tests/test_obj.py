"""facexfer's own OBJ writer and reader of what meshio drops: the number formatting, the file template, the
appearance (texture coordinates, normals, materials)."""

import io

import numpy as np
import pytest

from facexfer import Mesh, read_mesh, write_mesh
from facexfer.obj import ObjTemplate, face_lines, format_decimals, number_slots, read_appearance, vertex_lines


def _texts(values, decimals):
    table = number_slots(np.asarray(values, dtype=float), decimals).view(np.uint8).reshape(len(values), -1)
    return [bytes(row[row != 0]).decode() for row in table]


def test_numbers_by_hand():
    values = [0.0, -0.0, 1.0, -1.5, 0.1, 123.456, -0.000001, 1e-12, 9.9999999999, 1650.0, -2e-10, 12345.5,
              100000000.25, 10.0]
    assert _texts(values, 6) == [" 0", " 0", " 1", " -1.5", " 0.1", " 123.456", " -0.000001", " 0", " 10",
                                 " 1650", " 0", " 12345.5", " 100000000.25", " 10"]
    assert _texts([0.5, -0.5, 2.5, 1234.5678], 0) == [" 0", " 0", " 2", " 1235"]  # numpy rounds half to even
    assert _texts([0.0001, 0.00016], 4) == [" 0.0001", " 0.0002"]


def _reference(value: float, decimals: int) -> str:
    """The same text made another way: the rounded integer's digits, a point put in, zeros stripped."""
    q = int(np.rint(abs(value) * 10.0 ** decimals))
    s = str(q).rjust(decimals + 1, "0")
    s = s[:len(s) - decimals] + ("." + s[len(s) - decimals:] if decimals else "")
    if decimals:
        s = s.rstrip("0").rstrip(".")
    return " " + ("-" if value < 0 and q > 0 else "") + s


@pytest.mark.parametrize("decimals", range(0, 15))
def test_numbers_match_a_reference_on_random_values(decimals):
    rng = np.random.default_rng(decimals)
    v = rng.standard_normal(3000) * 10.0 ** rng.integers(-4, 6, 3000)
    v = v[np.abs(v) * 10.0 ** decimals < 2 ** 50]
    v = np.concatenate([v, np.round(v, max(decimals - 2, 0)), [0.0, -0.0]])  # trailing zeros and a zero
    assert _texts(v, decimals) == [_reference(x, decimals) for x in v]


def test_vertex_lines_read_back_by_meshio_to_twelve_digits():
    import meshio

    rng = np.random.default_rng(3)
    for scale, offset in ((50.0, 1650.0), (0.05, 0.0), (1e5, 0.0)):  # millimetres far from the origin, metres, big
        V = rng.standard_normal((2000, 3)) * scale + offset
        F = rng.integers(0, len(V), (3000, 3))
        text = vertex_lines(V) + face_lines([F])
        back = meshio.read(io.StringIO(text.decode()), file_format="obj")
        d = format_decimals(V)
        assert np.abs(back.points - V).max() <= 0.5 * 10.0 ** -d * (1 + 1e-6)
        assert 0.5 * 10.0 ** -d <= np.abs(V).max() * 1e-11  # twelve significant digits of the largest
        assert np.array_equal(back.cells[0].data, F)


def test_face_lines_of_mixed_polygons_and_large_indices():
    blocks = [np.array([[0, 1, 2]]), np.array([[9999, 10000, 123456, 7]]), np.array([[0, 1, 2, 3, 4]])]
    assert face_lines(blocks) == b"f 1 2 3\nf 10000 10001 123457 8\nf 1 2 3 4 5\n"


def test_coordinates_beyond_exact_integers_are_written_by_python():
    V = np.array([[1e20, -3.0, 0.5], [0.0, 1.0, 2.0]])
    assert vertex_lines(V) == b"v 1e+20 -3.0 0.5\nv 0.0 1.0 2.0\n"


def test_template_keeps_every_other_line_and_what_follows_z():
    text = (b"\xef\xbb\xbf# scan\r\nmtllib a.mtl\r\nv 1 2 3\r\nv 4 5 6 0.5 0.25 1 # coloured\r\nvt 0 0\r\n"
            b"usemtl skin\r\nf 1/1 2/1 -1/1\r\ng second\r\nv 7 8 9\r\nf 1 2 3\r\n")
    V = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9.0]])
    t = ObjTemplate.from_bytes(text, V)
    assert t.runs == ((0, 2), (2, 3))
    assert t.render(V) == text  # the positions it was read with: the file as it was
    moved = t.render(V + 0.5)
    assert moved == (b"\xef\xbb\xbf# scan\r\nmtllib a.mtl\r\nv 1.5 2.5 3.5\r\nv 4.5 5.5 6.5 0.5 0.25 1 # coloured\r\n"
                     b"vt 0 0\r\nusemtl skin\r\nf 1/1 2/1 -1/1\r\ng second\r\nv 7.5 8.5 9.5\r\nf 1 2 3\r\n")
    assert ObjTemplate.from_bytes(text, V[:2]) is None  # another vertex count: no template


def test_appearance_by_corner_with_relative_indices_and_materials(tmp_path):
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "skin.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (tmp_path / "m.mtl").write_text("newmtl skin\nKd 0.5 0.25 1\nmap_Kd -s 1 1 1 tex/skin.png\nnewmtl eye\n")
    text = ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
            "usemtl eye\nf 1/1/1 2/2/1 3/3/1 4/4/1\nusemtl skin\nf -4/-4/-1 -2/-2/-1 -1/-1/-1\n")
    a = read_appearance(text, tmp_path)
    assert a.uv.tolist() == [[0, 0], [1, 0], [1, 1], [0, 1]] and a.normals.tolist() == [[0, 0, 1]]
    assert a.corner_uv.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]  # the quad fanned as F is, then the triangle
    assert a.corner_normal.tolist() == [[0, 0, 0]] * 3
    assert [m.name for m in a.materials] == ["eye", "skin"] and a.face_material.tolist() == [0, 0, 1]
    assert a.materials[1].color == (0.5, 0.25, 1.0) and a.materials[1].texture == (tmp_path / "tex" / "skin.png")
    assert a.texture == tmp_path / "tex" / "skin.png"
    assert [str(rel) for _, rel in a.files] == ["m.mtl", "tex/skin.png"]
    assert read_appearance("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", tmp_path) is None



QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"


def test_names_with_spaces_as_blender_writes_them_and_every_map_the_mtl_names(tmp_path):
    for name in ("my skin.png", "normal map.png", "spec.png"):
        (tmp_path / name).write_bytes(b"\x89PNG\r\n\x1a\n")
    # Blender: `mtllib my head.mtl` for my head.obj, `map_Kd my skin.png`; options before a name with spaces
    (tmp_path / "my head.mtl").write_text("newmtl skin\nmap_Kd -o 0 0 my skin.png\nmap_Bump -bm 1.0 normal map.png\n"
                                          "map_Ks spec.png\nnorm gone.png\n")
    a = read_appearance("mtllib my head.mtl\n" + QUAD + "usemtl skin\nf 1/1 2/2 3/3 4/4\n", tmp_path)
    assert [m.name for m in a.materials] == ["skin"] and a.materials[0].texture == tmp_path / "my skin.png"
    assert [str(rel) for _, rel in a.files] == ["my head.mtl", "my skin.png", "normal map.png", "spec.png"]
    assert a.notes == ("my head.mtl names gone.png, which is not in " + str(tmp_path) + ": not copied",)
    # a Windows path's backslashes, and two libraries on one line (the format's list)
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "eye.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (tmp_path / "a.mtl").write_text("newmtl eye\nmap_Kd tex\\eye.png\n")
    (tmp_path / "b.mtl").write_text("newmtl lash\nKd 0 0 0\n")
    a = read_appearance("mtllib a.mtl b.mtl\n" + QUAD + "usemtl eye\nf 1/1 2/2 3/3\nusemtl lash\nf 1/1 3/3 4/4\n",
                        tmp_path)
    assert [m.name for m in a.materials] == ["eye", "lash"] and a.materials[0].texture == tmp_path / "tex" / "eye.png"
    assert a.notes == ()


def test_a_material_library_that_is_not_there_is_said(tmp_path):
    a = read_appearance("mtllib nothere.mtl\n" + QUAD + "usemtl skin\nf 1/1 2/2 3/3 4/4\n", tmp_path)
    assert a.materials == () and len(a.notes) == 1
    assert a.notes[0].startswith(f"the material library nothere.mtl that the OBJ names is not in {tmp_path}")

def test_a_textured_obj_is_read_with_its_appearance_and_written_back_as_it_was(tmp_path):
    path = tmp_path / "t.obj"
    text = "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\nvt 0 0\nvt 1 1\nf 1/1 2/2 3/2 4/1\n"
    path.write_text(text)
    m = read_mesh(path)
    assert m.appearance.colors.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]
    assert m.appearance.corner_uv.tolist() == [[0, 1, 1], [0, 1, 0]]
    assert write_mesh(m, tmp_path / "back.obj").read_text() == text
    moved = write_mesh(m.with_vertices(m.V * 2), tmp_path / "moved.obj").read_text().splitlines()
    assert moved[:2] == ["v 0 0 0 1 0 0", "v 2 0 0 0 1 0"] and moved[4:] == text.splitlines()[4:]


def test_a_mesh_made_in_python_is_written_with_v_and_f_lines(tmp_path):
    m = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.25]]), np.array([[0, 1, 2]]))
    assert write_mesh(m, tmp_path / "a.obj").read_bytes() == b"v 0 0 0\nv 1 0 0\nv 0 1 0.25\nf 1 2 3\n"


def test_an_appearance_that_cannot_be_read_is_left_out_with_a_warning(tmp_path):
    path = tmp_path / "odd.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt zero one\nf 1/1 2/1 3/1\n")
    with pytest.warns(UserWarning, match=r"odd.obj: its texture coordinates, normals or materials are left out"):
        m = read_mesh(path)
    assert m.appearance is None and m.n_faces == 1 and m.template is not None


def test_materials_of_a_mesh_not_read_from_an_obj_are_written_with_usemtl_runs_and_an_mtl():
    from facexfer.appearance import Appearance, Material
    from facexfer.obj import faces_text_of, material_files

    F = np.array([[0, 1, 2], [0, 2, 3], [1, 2, 3], [0, 1, 3]])
    png = b"\x89PNG\r\n\x1a\nfake"
    a = Appearance(uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), corner_uv=F.copy(),
                   materials=(Material("skin tone", (0.5, 0.25, 1.0), None, png), Material("eye")),
                   face_material=np.array([0, 0, 1, 0]))
    text = faces_text_of((F,), a).decode().splitlines()
    assert text[0] == "mtllib materials.mtl" and text[1:5] == ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    assert text[5:] == ["usemtl skin_tone", "f 1/1 2/2 3/3", "f 1/1 3/3 4/4", "usemtl eye", "f 2/2 3/3 4/4",
                        "usemtl skin_tone", "f 1/1 2/2 4/4"]
    files = material_files(a)
    assert files["textures/skin_tone.png"] == png
    assert files["materials.mtl"].decode().splitlines() == ["newmtl skin_tone", "Kd 0.5 0.25 1",
                                                            "map_Kd textures/skin_tone.png", "", "newmtl eye",
                                                            "Kd 1 1 1"]
    # a glTF's material names are anything: the images' files stay in textures/, one each
    hostile = Appearance(uv=a.uv, corner_uv=F.copy(), face_material=np.array([0, 1, 2, 2]),
                         materials=tuple(Material(n, image=png) for n in ("Body/Skin", "../../../up", "..")))
    paths = [p for p in material_files(hostile) if p != "materials.mtl"]
    assert paths == ["textures/Body_Skin.png", "textures/_.._.._up.png", "textures/material2.png"]

