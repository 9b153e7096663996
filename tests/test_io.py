import dataclasses
import gzip

import numpy as np
import pytest

from facexfer import Mesh, MeshError, MeshFileError, OutputError, read_mesh, write_mesh


@pytest.mark.parametrize("suffix", [".ply", ".off", ".ply.gz", ".off.gz"])
def test_round_trip_is_bit_exact(grid, tmp_path, suffix):
    path = write_mesh(grid, tmp_path / f"m{suffix}")
    back = read_mesh(path)
    assert np.array_equal(back.V, grid.V) and back.V.dtype == np.float64
    assert np.array_equal(back.F, grid.F) and back.F.dtype == np.int64


@pytest.mark.parametrize("suffix", [".stl", ".stl.gz"])
def test_stl_round_trip_keeps_triangles_in_float32(grid, tmp_path, suffix):
    back = read_mesh(write_mesh(grid, tmp_path / f"m{suffix}"))
    # STL has no vertex list: compare the triangles' corner positions
    assert back.n_vertices == grid.n_vertices and back.n_faces == grid.n_faces
    assert np.allclose(back.V[back.F], grid.V[grid.F].astype(np.float32), atol=0, rtol=1e-7)


@pytest.mark.parametrize("suffix", [".obj", ".obj.gz"])
def test_obj_round_trip_keeps_twelve_significant_digits_and_then_every_bit(grid, tmp_path, suffix):
    from facexfer.obj import SIGNIFICANT, format_decimals

    path = write_mesh(grid, tmp_path / f"m{suffix}")
    back = read_mesh(path)
    d = format_decimals(grid.V)
    assert SIGNIFICANT == 12 and d == 11  # the grid's largest coordinate is about 1
    assert np.abs(back.V - grid.V).max() <= 0.5 * 10.0 ** -d * (1 + 1e-9)
    assert np.abs(back.V - grid.V).max() > 0  # the grid's coordinates have more digits than that
    assert np.array_equal(back.F, grid.F) and back.V.dtype == np.float64 and back.F.dtype == np.int64
    # a mesh read from an OBJ is written back as its file was, bit for bit
    again = write_mesh(back, tmp_path / f"again{suffix}")
    unpack = gzip.decompress if suffix.endswith(".gz") else (lambda b: b)
    assert unpack(again.read_bytes()) == unpack(path.read_bytes())


def test_gzip_file_is_really_compressed(grid, tmp_path):
    path = write_mesh(grid, tmp_path / "m.obj.gz")
    assert gzip.decompress(path.read_bytes()).startswith(b"v ")


def test_polygons_are_fan_triangulated(tmp_path):
    path = tmp_path / "poly.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 3 1 0\nv 2 2 0\n"
                    "f 1 2 3 4\nf 2 5 6 7 3\n")
    m = read_mesh(path)
    assert m.F.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 6], [1, 6, 2]]


def test_obj_with_more_texture_coords_than_vertices(tmp_path):
    # as in ICT-FaceKit: f v/vt with a separate vt list of another length
    path = tmp_path / "uv.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvn 0 0 1\n"
                    "f 1/1/1 2/4/1 3/3/1\n")
    m = read_mesh(path)
    assert m.F.tolist() == [[0, 1, 2]] and m.n_vertices == 3


def test_vertex_order_is_kept(tmp_path):
    # vertex 0 is used last: nothing may reorder or drop it
    path = tmp_path / "order.obj"
    path.write_text("v 5 5 5\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 1\nf 2 3 4\nf 3 5 4\nf 5 1 4\n")
    m = read_mesh(path)
    assert m.V[0].tolist() == [5, 5, 5] and m.F.tolist() == [[1, 2, 3], [2, 4, 3], [4, 0, 3]]


def test_ict_neutral_reads_and_round_trips(ict_dir, tmp_path):
    m = read_mesh(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj.gz")
    assert m.n_vertices == 26719
    assert m.n_faces == 2 * 25836 + 548  # PROVENANCE: 25,836 quads and 548 triangles
    for suffix in (".obj", ".ply"):
        back = read_mesh(write_mesh(m, tmp_path / f"n{suffix}"))
        assert np.array_equal(back.V, m.V) and np.array_equal(back.F, m.F)


def test_niosh_scans_read_in_millimetres(scans_dir):
    for name in ("NIOSH_medium_20k.stl", "NIOSH_large_20k.stl"):
        m = read_mesh(scans_dir / "niosh" / name)
        assert 9000 < m.n_vertices < 11000 and m.n_faces == 2 * m.n_vertices - 4  # watertight sphere
        assert 150 < np.ptp(m.V[:, 0]) < 250  # head width in mm


# -- errors ---------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(MeshFileError, match=r"nope\.obj: no such file"):
        read_mesh(tmp_path / "nope.obj")


def test_folder_is_not_a_file(tmp_path):
    (tmp_path / "d.obj").mkdir()
    with pytest.raises(MeshFileError, match=r"d\.obj: is a folder, not a mesh file"):
        read_mesh(tmp_path / "d.obj")


def test_a_file_of_another_format_than_its_extension_says_so(tmp_path, grid):
    from facexfer import write_mesh

    # an STL saved as .obj was 'holds no surface faces (cell types found: none)', nothing more
    (tmp_path / "head.obj").write_bytes(write_mesh(grid, tmp_path / "head.stl").read_bytes())
    with pytest.raises(MeshFileError, match=r"head\.obj: holds no surface faces .*; its bytes look like STL: is its "
                                            r"extension wrong\?"):
        read_mesh(tmp_path / "head.obj")
    (tmp_path / "head.ply").write_bytes(write_mesh(grid, tmp_path / "h.obj").read_bytes())
    with pytest.raises(MeshFileError, match=r"its bytes look like OBJ: is its extension wrong\?"):
        read_mesh(tmp_path / "head.ply")


def test_a_pipe_is_refused_not_waited_on(tmp_path):
    import os
    import threading

    fifo = tmp_path / "head.stl"
    os.mkfifo(fifo)
    # a writer that fills the pipe once, as `cat head.stl > pipe` does: it was read, then opened again and waited on
    writer = threading.Thread(target=lambda: fifo.write_bytes(b"solid x\nendsolid x\n"), daemon=True)
    writer.start()
    with pytest.raises(MeshFileError, match=r"head\.stl: is not a regular file \(a pipe or a device\)"):
        read_mesh(fifo)
    with open(fifo, "rb") as f:  # let the writer finish
        f.read()


def test_unreadable_file(tmp_path, monkeypatch):
    path = tmp_path / "locked.obj"
    path.write_text("v 0 0 0\n")

    def deny(self):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(type(path), "read_bytes", deny)
    with pytest.raises(MeshFileError, match=r"locked\.obj: cannot be read \(Permission denied\)"):
        read_mesh(path)


@pytest.mark.parametrize("name, got", [("m.xyz", "'.xyz'"), ("mesh", "no suffix"), ("m.gz", "no suffix")])
def test_unknown_format(tmp_path, name, got):
    with pytest.raises(MeshFileError, match=rf"unknown mesh format \({got}\); expected one of \.obj, \.ply, "
                                            r"\.stl, \.off \(each optionally \.gz\), \.glb, \.gltf, \.vrm$"):
        read_mesh(tmp_path / name)


@pytest.mark.parametrize("name", ["head.fbx", "head.FBX", "head.blend", "head.usdz"])
def test_a_modelling_tools_file_is_answered_with_what_to_export(tmp_path, name):
    with pytest.raises(MeshFileError, match=r"unknown mesh format .*; export the head from its tool as glTF \(\.glb"):
        read_mesh(tmp_path / name)


def test_bad_gzip(tmp_path):
    path = tmp_path / "m.obj.gz"
    path.write_bytes(b"this is not gzip")
    with pytest.raises(MeshFileError, match=r"m\.obj\.gz: not a valid gzip file"):
        read_mesh(path)


def test_malformed_obj(tmp_path):
    path = tmp_path / "bad.obj"
    path.write_text("v 0 0 zero\nf 1 2 3\n")
    with pytest.raises(MeshFileError, match=r"bad\.obj: could not be read as OBJ"):
        read_mesh(path)


def test_malformed_ply(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n\x00")
    with pytest.raises(MeshFileError, match=r"bad\.ply: could not be read as PLY"):
        read_mesh(path)


def test_file_without_faces(tmp_path):
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshFileError, match=r"points\.obj: holds no surface faces"):
        read_mesh(path)


def test_invalid_contents_name_the_file(tmp_path):
    path = tmp_path / "range.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    with pytest.raises(MeshError, match=r"range\.obj: F refers to vertex 3 but the mesh has only 3 vertices"):
        read_mesh(path)


def test_write_needs_a_mesh(tmp_path):
    with pytest.raises(TypeError, match="write_mesh expects a facexfer.Mesh; got ndarray"):
        write_mesh(np.zeros((3, 3)), tmp_path / "x.obj")


def test_write_unknown_format(grid, tmp_path):
    with pytest.raises(MeshFileError, match=r"unknown mesh format \('\.vtk'\); expected one of \.obj, \.ply, \.stl, "
                                            r"\.off \(each optionally \.gz\)$"):
        write_mesh(grid, tmp_path / "x.vtk")
    for name in ("x.glb", "x.gltf"):  # read, but written another way: said which
        with pytest.raises(MeshFileError, match=r"write_mesh writes \.obj, .*TransferResult.save\(folder, "
                                                r"format='glb'\), a mesh alone facexfer.gltf.write_glb"):
            write_mesh(grid, tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_nothing_and_keeps_old_file(grid, tmp_path, monkeypatch):
    import meshio

    import facexfer.io as fio

    path = tmp_path / "out.obj"
    path.write_text("old contents")

    def broken(filename, *args, **kwargs):
        with open(filename, "w") as f:
            f.write("v 0 0")  # half a file, then failure
        raise OSError("disk full")
    monkeypatch.setattr(meshio, "write", broken)
    monkeypatch.setattr(fio.Path, "write_bytes", lambda self, data: broken(self))
    for target in (path, tmp_path / "new.obj", tmp_path / "new.obj.gz", tmp_path / "new.ply.gz", tmp_path / "new.ply"):
        with pytest.raises(OSError, match="disk full"):
            write_mesh(grid, target)
    assert path.read_text() == "old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.obj"]


def test_obj_with_vertex_colours_relative_indices_and_comments(tmp_path):
    # all valid OBJ that meshio alone does not read: x y z then a colour, indices counted back from the
    # last vertex read so far, comments after a vertex or a face
    path = tmp_path / "scan.obj"
    path.write_text("# exported\nv 0 0 0 0.5 0.5 0.5\nv 1 0 0 0.5 0.5 0.5 # colour\nv 0 1 0 1 0 0\n"
                    "f -3 -2 -1 # first\nv 0 0 1 0 0 1\nf 1/1/1 2/2/2 -1/4/4\nf 1 -2 4\n")
    m = read_mesh(path)
    assert m.V.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert m.F.tolist() == [[0, 1, 2], [0, 1, 3], [0, 2, 3]]


@pytest.mark.parametrize("contents, said", [
    (b"", "could not be read as PLY: Expected ply"),  # meshio calls sys.exit here
    (b"ply\nformat ascii 1.0\nelement vertex 3\n", "malformed PLY: its header has no end_header line"),
    (b"OFF\n# nothing else\n", "malformed OFF: no vertex and face counts after its header"),
])
def test_ply_and_off_that_meshio_would_exit_or_hang_on(tmp_path, contents, said):
    suffix = "off" if contents.startswith(b"OFF") else "ply"
    path = tmp_path / f"bad.{suffix}"
    path.write_bytes(contents)
    with pytest.raises(MeshFileError, match=rf"bad\.{suffix}: {said}"):
        read_mesh(path)


def test_truncated_binary_stl(grid, tmp_path):
    path = write_mesh(grid, tmp_path / "g.stl")
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    n = grid.n_faces
    with pytest.raises(MeshFileError, match=rf"g\.stl: malformed binary STL: {n} triangles need {84 + 50 * n} bytes, "
                                            rf"the file has {len(data) - 7}"):
        read_mesh(path)


def test_a_binary_stl_with_bytes_after_its_triangles_is_read_and_a_wrong_count_refused(grid, tmp_path):
    path = write_mesh(grid, tmp_path / "g.stl")
    data = path.read_bytes()
    path.write_bytes(data + b"exporter footer, not a triangle")  # peers read the counted triangles
    m = read_mesh(path)
    assert m.n_faces == grid.n_faces and np.allclose(m.V[m.F], grid.V[grid.F], atol=1e-6)
    # whole triangles past the count: the count or the bytes are wrong, and nothing says which
    path.write_bytes(data + data[-50:])
    with pytest.raises(MeshFileError, match=rf"its header counts {grid.n_faces} triangles, its bytes hold "
                                            rf"{grid.n_faces + 1}"):
        read_mesh(path)


@pytest.mark.parametrize("face", ["f 1 2", "f 3"])
def test_a_face_of_fewer_than_three_corners_is_named(tmp_path, face):
    # a file cut off in its last face line, or an edge written as a face
    path = tmp_path / "short.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" + face + "\n")
    with pytest.raises(MeshFileError, match=r"short\.obj: has 1 face\(s\) of \d corner\(s\) .* every face needs at "
                                            r"least 3"):
        read_mesh(path)


@pytest.mark.parametrize("suffix", [".obj", ".off", ".obj.gz"])
def test_a_byte_order_mark_keeps_every_vertex(grid, tmp_path, suffix):
    # Notepad saves UTF-8 with a mark before the first line; meshio would read that line as something else
    plain = write_mesh(grid, tmp_path / f"plain{suffix}")
    data = plain.read_bytes()
    marked = tmp_path / f"marked{suffix}"
    text = gzip.decompress(data) if suffix.endswith(".gz") else data
    if suffix.endswith(".obj") or suffix.endswith(".obj.gz"):
        text = b"".join(ln for ln in text.splitlines(True) if not ln.startswith(b"#"))  # a vertex line first
    text = b"\xef\xbb\xbf" + text
    marked.write_bytes(gzip.compress(text) if suffix.endswith(".gz") else text)
    m, want = read_mesh(marked), read_mesh(plain)
    assert np.array_equal(m.V, want.V) and np.array_equal(m.F, want.F) and m.n_vertices == grid.n_vertices


def test_a_folder_is_said_to_be_one_whatever_its_name(tmp_path):
    (tmp_path / "scans").mkdir()
    with pytest.raises(MeshFileError, match=r"scans: is a folder, not a mesh file"):
        read_mesh(tmp_path / "scans")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".obj.gz", ".off.gz"])
def test_a_files_own_polygons_are_written_back(tmp_path, suffix):
    import meshio

    # two quads, a triangle and a pentagon, interleaved: each run stays where it was
    path = tmp_path / "mixed.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\nv 3 0.5 0\nv 3 2 0\n"
                    "f 1 2 3 4\nf 2 5 6 3\nf 5 7 6\nf 3 6 8 4\n")
    m = read_mesh(path)
    assert [P.shape for P in m.polygons] == [(2, 4), (1, 3), (1, 4)]
    assert np.array_equal(m.F, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [4, 6, 5], [2, 5, 7], [2, 7, 3]])
    moved = m.with_vertices(m.V + 1.0)
    assert moved.polygons is m.polygons
    back = read_mesh(write_mesh(moved, tmp_path / f"out{suffix}"))
    assert np.array_equal(back.V, moved.V) and np.array_equal(back.F, m.F)
    assert all(np.array_equal(a, b) for a, b in zip(back.polygons, m.polygons))
    if suffix == ".ply":
        assert [c.type for c in meshio.read(tmp_path / "out.ply").cells] == ["quad", "triangle", "quad"]
    # STL holds triangles only; a triangle mesh has no polygons to keep
    assert read_mesh(write_mesh(moved, tmp_path / "out.stl")).polygons is None
    assert read_mesh(write_mesh(Mesh(m.V, m.F), tmp_path / "tri.obj")).polygons is None


def test_polygons_must_be_the_triangles(grid):
    quads = np.array([[0, 1, 7, 6]])
    with pytest.raises(MeshError, match=r"polygons: their fans must be the mesh's 40 triangles in order"):
        Mesh(grid.V, grid.F, polygons=(quads,))
    with pytest.raises(MeshError, match=r"polygons: each block must be \(k, c\) vertex indices in \[0, 30\)"):
        Mesh(grid.V, grid.F, polygons=(np.array([[0, 1]]),))
    with pytest.raises(MeshError, match=r"in \[0, 30\)"):
        Mesh(grid.V, grid.F, polygons=(np.array([[0, 1, 99]]),))


def test_a_vertex_of_two_coordinates_is_named_by_its_line(tmp_path):
    path = tmp_path / "flat.obj"
    path.write_text("# a comment\nv 0 0 0\nv 1.0 2.0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshFileError, match=r"flat\.obj: could not be read as OBJ: line 3 is a vertex of fewer than 3 "
                                            r"coordinates \('v 1\.0 2\.0'\); expected 'v x y z'"):
        read_mesh(path)


def test_many_obj_files_share_their_face_lines_and_come_out_as_one_at_a_time(grid, tmp_path, monkeypatch):
    import facexfer.io as fio
    import facexfer.obj as fobj

    made = []
    real = fobj.face_lines
    monkeypatch.setattr(fobj, "face_lines", lambda blocks: made.append(1) or real(blocks))
    meshes = [grid.with_vertices(grid.V + k) for k in range(12)]
    paths = fio.write_meshes([(m, tmp_path / "many" / f"{k}.obj") for k, m in enumerate(meshes)])
    assert paths == [tmp_path / "many" / f"{k}.obj" for k in range(len(meshes))]
    assert len(made) == 1  # one topology: its f lines made once
    for k, m in enumerate(meshes):  # the same bytes as one at a time
        assert paths[k].read_bytes() == write_mesh(m, tmp_path / "one" / f"{k}.obj").read_bytes()
    # a failure reaches the caller, named; nothing is written before a bad job is refused
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match=r"file is a file, not a folder"):
        fio.write_meshes([(m, tmp_path / "file" / f"{k}.obj") for k, m in enumerate(meshes)])
    with pytest.raises(TypeError, match="expects a facexfer.Mesh"):
        fio.write_meshes([(meshes[0], tmp_path / "x" / "0.obj"), (grid.V, tmp_path / "x" / "1.obj")])
    assert not (tmp_path / "x").exists()

def test_a_ply_scans_colours_and_texture_coordinates_are_kept(tmp_path):
    import meshio

    from facexfer.gltf import read_glb, write_glb

    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    red = np.array([255, 0, 0, 51], dtype=np.uint8)
    pd = {"red": red, "green": np.zeros(4, np.uint8), "blue": np.full(4, 255, np.uint8),
          "s": np.array([0, 1, 1, 0], np.float32), "t": np.array([0, 0, 1, 1], np.float32),
          "quality": np.arange(4, dtype=np.float32)}
    meshio.write(tmp_path / "scan.ply", meshio.Mesh(V, [("triangle", F)], point_data=pd), binary=True)
    m = read_mesh(tmp_path / "scan.ply")
    assert np.allclose(m.appearance.colors, np.column_stack([red / 255, np.zeros(4), np.ones(4)]))
    assert m.appearance.uv.tolist() == [[0, 0], [1, 0], [1, 1], [0, 1]] and np.array_equal(m.appearance.corner_uv, F)
    # an expression's PLY carries every vertex property the scan had, its OBJ the texture coordinates
    back = meshio.read(write_mesh(m.with_vertices(2 * m.V), tmp_path / "moved.ply"))
    assert np.array_equal(back.points, 2 * V) and all(np.array_equal(back.point_data[k], v) for k, v in pd.items())
    assert write_mesh(m, tmp_path / "scan.obj").read_text().splitlines()[4:] == [
        "vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "f 1/1 2/2 3/3", "f 1/1 3/3 4/4"]
    # and the glTF its colours
    write_glb(tmp_path / "scan.glb", m.V, m.F, {}, appearance=m.appearance)
    doc = read_glb(tmp_path / "scan.glb")["json"]
    assert "COLOR_0" in doc["meshes"][0]["primitives"][0]["attributes"]
    # the colours declared 'uchar', as Blender and scanners write them (meshio reads those as int8: 255 as -1)
    data = (tmp_path / "scan.ply").read_bytes()
    head, body = data.split(b"end_header", 1)
    (tmp_path / "uchar.ply").write_bytes(head.replace(b"property uint8 red", b"property uchar red")
                                         .replace(b"property uint8 green", b"property uchar green")
                                         .replace(b"property uint8 blue", b"property uchar blue") + b"end_header" + body)
    assert b"property uchar red" in (tmp_path / "uchar.ply").read_bytes()
    u = read_mesh(tmp_path / "uchar.ply")
    assert np.allclose(u.appearance.colors, m.appearance.colors) and u.template.point_data["red"].dtype == np.uint8
    again = meshio.read(write_mesh(u.with_vertices(2 * u.V), tmp_path / "uchar_moved.ply"))
    assert np.array_equal(again.point_data["red"], red) and np.array_equal(again.point_data["blue"], pd["blue"])


# ---- files meshio does not read, read by the format's maintained reader (numpy-stl, plyfile) ----------------

def _ascii_stl(V, F, blank_before_end=True):
    """An ASCII STL as trimesh writes one: full-precision numbers, a blank line before endsolid."""
    lines = ["solid mesh"]
    for a, b, c in F:
        n = np.cross(V[b] - V[a], V[c] - V[a])
        n = n / max(np.linalg.norm(n), 1e-300)
        lines += [f"facet normal {n[0]:.17e} {n[1]:.17e} {n[2]:.17e}", "outer loop",
                  *(f"vertex {V[i][0]:.17e} {V[i][1]:.17e} {V[i][2]:.17e}" for i in (a, b, c)), "endloop", "endfacet"]
    return "\n".join(lines) + ("\n\n" if blank_before_end else "\n") + "endsolid mesh\n"


@pytest.mark.parametrize("blank, capitals", [(True, False), (False, False), (False, True)])
def test_an_ascii_stl_as_trimesh_writes_it(grid, tmp_path, blank, capitals):
    path = tmp_path / "head.stl"
    text = _ascii_stl(grid.V, grid.F, blank)
    path.write_text(text.upper() if capitals else text)  # SOLID, FACET NORMAL ...: as older CAD exporters write
    back = read_mesh(path)
    # every triangle, in the file's order, with its corners where the file puts them (merged where they meet)
    assert np.allclose(back.V[back.F], grid.V[grid.F], atol=1e-12) and back.n_vertices == grid.n_vertices
    binary = read_mesh(write_mesh(Mesh(back.V, back.F), tmp_path / "b.stl"))
    assert np.array_equal(binary.F, back.F)  # as a binary STL of the same triangles reads: one vertex order


def _ply(path, V, F, face_fields=(), face_values=None, list_name="vertex_indices", comments=()):
    from plyfile import PlyData, PlyElement

    vert = np.empty(len(V), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    vert["x"], vert["y"], vert["z"] = V.T
    faces = np.empty(len(F), dtype=[(list_name, "i4", (F.shape[1],)), *face_fields])
    faces[list_name] = F
    for k, v in (face_values or {}).items():
        faces[k] = v
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(faces, "face")], text=False,
            comments=list(comments)).write(str(path))
    return path


def test_a_ply_with_face_colours_keeps_its_vertex_order_and_says_what_is_not_carried(grid, tmp_path):
    path = _ply(tmp_path / "scan.ply", grid.V, grid.F, [("red", "u1"), ("green", "u1"), ("blue", "u1")],
                {"red": 200, "green": 120, "blue": 90})
    back = read_mesh(path)
    assert np.array_equal(back.V, grid.V) and np.array_equal(back.F, grid.F)
    assert "per-face properties (red, green, blue) are not carried" in back.appearance.notes[0]


def test_a_ply_naming_its_face_list_vertex_index_with_quads(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0.5]], dtype=float)
    quads = np.array([[0, 1, 2, 3], [1, 4, 5, 2]])
    back = read_mesh(_ply(tmp_path / "q.ply", V, quads, list_name="vertex_index"))
    assert np.array_equal(back.V, V) and np.array_equal(back.F, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert back.polygons is not None and np.array_equal(back.polygons[0], quads)  # quads stay quads


def test_a_meshlab_textured_ply_keeps_a_texture_coordinate_per_face_corner(grid, tmp_path):
    from PIL import Image

    Image.new("RGB", (8, 8), (200, 100, 50)).save(tmp_path / "skin.png")
    tex = np.random.default_rng(0).uniform(0, 1, (grid.n_faces, 6))
    path = _ply(tmp_path / "textured.ply", grid.V, grid.F, [("texcoord", "f4", (6,))], {"texcoord": tex},
                comments=["TextureFile skin.png"])
    back = read_mesh(path)
    look = back.appearance
    assert np.array_equal(back.V, grid.V) and np.array_equal(back.F, grid.F)
    for j in range(3):
        assert np.allclose(look.uv[look.corner_uv[:, j]], tex[:, 2 * j:2 * j + 2].astype(np.float32))
    assert look.texture is not None and look.texture.name == "skin.png"
    # its PLY outputs name the texture as it did (its face corners' coordinates cannot be vertex properties:
    # said, and in the glTF)
    from facexfer.io import not_carried

    out = write_mesh(back.with_vertices(back.V * 2), tmp_path / "out" / "moved.ply.gz")
    import gzip
    assert b"\ncomment TextureFile skin.png\n" in gzip.decompress(out.read_bytes())[:300]
    assert [n.split(" (")[0] for n in not_carried(back, "ply")] == ["its texture coordinates are split at seams"]


def test_a_ply_whose_texture_comment_names_no_image_has_no_texture(grid, tmp_path):
    """Scanners write ``comment TextureFile none`` for no texture: it named an image 'none' that was missing."""
    path = _ply(tmp_path / "scan.ply", grid.V, grid.F, [("quality", "f4")],
                {"quality": np.ones(grid.n_faces, dtype=np.float32)}, comments=["TextureFile none"])
    look = read_mesh(path).appearance
    assert look is None or not look.materials


def test_an_stl_neither_reader_takes_is_refused_with_meshios_words(tmp_path):
    path = tmp_path / "bad.stl"
    path.write_text("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0\nendloop\nendfacet\nendsolid x\n")
    with pytest.raises(MeshFileError, match=r"bad\.stl: could not be read as STL"):
        read_mesh(path)


# ---- OFF files meshio does not read, read by trimesh's reader ---------------------------------------------

def _off(V, F, keyword="OFF", vertex_extra="", face_extra="", comment=False):
    lines = [keyword, *(["# written by a scanner"] if comment else []), f"{len(V)} {len(F)} 0"]
    lines += [f"{x:.17g} {y:.17g} {z:.17g}{vertex_extra}" for x, y, z in V]
    lines += [f"{len(f)} {' '.join(map(str, f))}{face_extra}" for f in F]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("keyword, vertex_extra, face_extra, comment", [
    ("COFF", " 128 128 128 255", "", False),  # a colour after each vertex
    ("OFF", "", " 255 0 0", True),  # a colour after each face (MeshLab), a comment line
    ("NOFF", " 0 0 1", "", False),  # a normal after each vertex
])
def test_an_off_with_colours_or_normals_keeps_its_vertices_and_faces(grid, tmp_path, keyword, vertex_extra, face_extra,
                                                                     comment):
    path = tmp_path / "scan.off"
    path.write_text(_off(grid.V, grid.F, keyword, vertex_extra, face_extra, comment))
    back = read_mesh(path)
    assert np.array_equal(back.V, grid.V) and np.array_equal(back.F, grid.F)
    where = "vertex" if vertex_extra else "face"
    assert back.appearance.notes == (f"the values after each {where} (colours, normals or texture coordinates) are "
                                     f"not carried into the outputs",)


def test_an_off_of_quads_keeps_them_and_fans_them_as_an_obj_does(tmp_path):
    from trimesh.exchange.off import load_off

    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0.5], [3, 0, 0]], dtype=float)
    faces = [[0, 1, 2, 3], [1, 4, 5, 2], [4, 6, 5]]
    path = tmp_path / "q.off"
    path.write_text(_off(V, faces))
    back = read_mesh(path)
    # the same triangles, in the same order, as the OBJ of these faces gives
    obj = tmp_path / "q.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in V) + "".join(
        "f " + " ".join(str(i + 1) for i in f) + "\n" for f in faces))
    assert np.array_equal(back.V, V) and np.array_equal(back.F, read_mesh(obj).F)
    assert np.array_equal(back.F, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [4, 6, 5]])
    assert [P.tolist() for P in back.polygons] == [faces[:2], faces[2:]]
    assert back.appearance is None  # nothing but positions and faces: nothing left out
    # written back as the file's faces: its lines as given, read by trimesh as the same triangles
    out = write_mesh(back.with_vertices(back.V * 2), tmp_path / "out.off")
    assert out.read_text().splitlines()[-3:] == ["4 0 1 2 3", "4 1 4 5 2", "3 4 6 5"]
    with open(out, "rb") as fh:
        got = load_off(fh)

    def turned(T):  # each triangle from its smallest corner, keeping its winding
        return sorted(tuple(np.roll(t, -int(np.argmin(t)))) for t in np.asarray(T))
    assert np.array_equal(got["vertices"], V * 2) and turned(got["faces"]) == turned(back.F)


@pytest.mark.parametrize("faces", [["3 0 1 2", "3 0 2"], ["3 0 1 2", "2 0 2"], ["3 0 1 2"]],
                         ids=["a line cut short", "an edge", "a face missing"])
def test_an_off_whose_faces_neither_reader_takes_is_refused(tmp_path, faces):
    path = tmp_path / "bad.off"
    path.write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n" + "\n".join(f + " 255 0 0" for f in faces) + "\n")
    with pytest.raises(MeshFileError, match=r"bad\.off: could not be read as OFF"):
        read_mesh(path)


def test_an_off_written_by_facexfer_reads_in_meshio_as_the_same_mesh(grid, tmp_path):
    import meshio

    from facexfer.io import write_meshes

    moved = Mesh(grid.V + 0.1, grid.F)
    paths = write_meshes([(grid, tmp_path / "a.off"), (moved, tmp_path / "b.off"), (moved, tmp_path / "c.off.gz")])
    for mesh, path in zip((grid, moved), paths):  # the second file's face lines are the first's, made once
        back = meshio.read(path)
        assert np.array_equal(back.points, mesh.V) and np.array_equal(back.cells_dict["triangle"], mesh.F)
    assert np.array_equal(read_mesh(paths[2]).V, moved.V)
    quads = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float), np.array([[0, 1, 2], [0, 2, 3]]),
                 polygons=(np.array([[0, 1, 2, 3]]),))
    assert write_mesh(quads, tmp_path / "q.off").read_text().splitlines()[-1] == "4 0 1 2 3"  # meshio reads none


# ---- a file's own normals turn with the surface in every expression written ------------------------------

def _turn(V, degrees=90.0):
    """V turned about z through its centre, and the rotation."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    centre = V.mean(axis=0)
    return (V - centre) @ R.T + centre, R


@pytest.mark.parametrize("suffix", [".obj", ".ply", "ply->.obj"])
def test_a_files_normals_turn_with_the_mesh_in_its_outputs(grid, tmp_path, suffix):
    from facexfer.mesh import vertex_normals

    V, F = grid.V, grid.F
    N = vertex_normals(V, F)
    src = tmp_path / ("head.ply" if suffix.startswith("ply") else f"head{suffix}")
    if src.suffix == ".obj":  # a normal per vertex, as exporters write them: f v//n
        src.write_text("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()) + "".join(
            f"vn {x!r} {y!r} {z!r}\n" for x, y, z in N.tolist()) + "".join(
            f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}\n" for a, b, c in F))
    else:
        _ply(src, V, F)
        from plyfile import PlyData, PlyElement

        vert = np.empty(len(V), dtype=[(k, "f8") for k in ("x", "y", "z", "nx", "ny", "nz")])
        for k, col in zip(("x", "y", "z", "nx", "ny", "nz"), np.c_[V, N].T):
            vert[k] = col
        ply = PlyData.read(str(src))
        PlyData([PlyElement.describe(vert, "vertex"), ply["face"]], text=False).write(str(src))
    head = read_mesh(src)
    assert np.allclose(head.appearance.normals, N, atol=1e-12)
    turned, R = _turn(V)
    out_suffix = ".obj" if suffix.endswith(".obj") else suffix
    moved = head.with_vertices(turned)
    # the surface turned rigidly: every normal turns with it (the file's normals are its own, so exactly)
    assert np.allclose(moved.appearance.normals, N @ R.T, atol=1e-12)
    assert head.with_vertices(V).appearance is head.appearance  # the neutral's are the file's
    back = read_mesh(write_mesh(moved, tmp_path / f"moved{out_suffix}"))
    assert np.allclose(back.appearance.normals[back.appearance.corner_normal],
                       (N @ R.T)[F], atol=1e-7)  # vn lines to 7 decimals (obj.NORMAL_DECIMALS)
    neutral = write_mesh(head.with_vertices(V), tmp_path / f"neutral{out_suffix}")
    if suffix == ".obj":  # the neutral is the file as it was, its own vn lines included
        assert neutral.read_bytes() == src.read_bytes()
    assert np.allclose(read_mesh(neutral).appearance.normals[read_mesh(neutral).appearance.corner_normal], N[F],
                       atol=1e-7)


def test_normals_turn_by_the_surfaces_own_change_and_keep_their_difference():
    from facexfer.appearance import Appearance

    F = np.array([[0, 1, 2], [0, 2, 3]])
    before = np.array([[0, 0, 1.0]] * 4)  # the surface's own unit vertex normals, then turned:
    after = np.array([[0, 0, 1.0], [0, 0, 1], [0, 0.6, 0.8], [1, 0, 0]])  # vertex 2 a little, vertex 3 to x
    # row 0 on vertex 3's corner alone (a file's normal of length 2); row 1 on every other corner (two of
    # them vertex 2's); row 2 on none
    a = Appearance(normals=np.array([[0, 0, 2.0], [0, 0, 1], [0, 1, 0]]),
                   corner_normal=np.array([[1, 1, 1], [1, 1, 0]]))
    t = a.turned(F, before, after)
    assert np.allclose(t.normals[0], [1, 0, 0])  # (0, 0, 1) + (1, 0, -1)
    mean = 2 * np.array([0, 0.6, -0.2]) / 5  # vertex 2's change over row 1's five corners
    assert np.allclose(t.normals[1], (np.array([0, 0, 1]) + mean) / np.linalg.norm(np.array([0, 0, 1]) + mean))
    assert np.array_equal(t.normals[2], [0, 1, 0])  # no corner: kept
    assert t.corner_normal is a.corner_normal and a.normals[0, 2] == 2.0  # the rest shared, the original kept
    # a file's normal tilted from the surface's keeps its tilt: it turns by the surface's change
    tilt = np.array([0.0, np.sin(0.3), np.cos(0.3)])
    b = Appearance(normals=np.array([tilt, [0, 0, 1.0]]), corner_normal=np.array([[1, 1, 1], [1, 1, 0]]))
    want = tilt + [1, 0, -1]
    assert np.allclose(b.turned(F, before, after).normals[0], want / np.linalg.norm(want))
    plain = Appearance(uv=np.zeros((1, 2)), corner_uv=np.zeros((2, 3), np.int64))
    assert plain.turned(F, before, after) is plain  # no normals: nothing to turn


def test_a_ply_of_an_obj_head_carries_its_colours_normals_and_texture_coordinates(grid, tmp_path):
    import meshio

    from facexfer.io import not_carried

    V, F = grid.V, grid.F
    uv = V[:, :2] * 0.5 + 0.25
    rgb = np.round(np.random.default_rng(1).random((len(V), 3)) * 255) / 255
    src = tmp_path / "head.obj"  # a texture coordinate and a normal per vertex, and a colour after x y z
    from facexfer.mesh import vertex_normals

    N = vertex_normals(V, F)
    src.write_text("".join(f"v {x!r} {y!r} {z!r} {r!r} {g!r} {b!r}\n" for (x, y, z), (r, g, b) in
                           zip(V.tolist(), rgb.tolist())) + "".join(f"vt {u!r} {v!r}\n" for u, v in uv.tolist()) +
                   "".join(f"vn {x!r} {y!r} {z!r}\n" for x, y, z in N.tolist()) +
                   "".join(f"f {a + 1}/{a + 1}/{a + 1} {b + 1}/{b + 1}/{b + 1} {c + 1}/{c + 1}/{c + 1}\n"
                           for a, b, c in F.tolist()))
    head = read_mesh(src)
    assert not_carried(head, "ply") == [] and not_carried(head, "obj") == []
    out = write_mesh(head, tmp_path / "head.ply")
    props = meshio.read(out).point_data
    assert props["red"].dtype == np.uint8 and np.array_equal(props["red"], np.round(rgb[:, 0] * 255))
    back = read_mesh(out).appearance
    assert np.allclose(back.uv[back.corner_uv], uv[F], atol=1e-7)  # float32
    assert np.allclose(back.normals[back.corner_normal], N[F], atol=1e-7)
    assert np.allclose(back.colors, rgb, atol=1e-12)
    # what a format cannot hold is said: STL and OFF hold positions and faces; a PLY's vertices one uv each
    assert not_carried(head, "stl") == ["STL holds positions and faces only: the STL outputs leave out its texture "
                                        "coordinates, normals and vertex colours, which expressions.glb carries"]
    seams = tmp_path / "seams.obj"  # vertex 0's corners in two texture coordinates
    text = src.read_text().replace("f 1/1/1 ", "f 1/2/1 ", 1)
    seams.write_text(text)
    split = read_mesh(seams)
    assert [n.startswith("its texture coordinates are split at seams") for n in not_carried(split, "ply")] == [True]
    assert "s" not in meshio.read(write_mesh(split, tmp_path / "seams.ply")).point_data


def test_write_meshes_makes_a_mesh_when_its_file_is_written(grid, tmp_path):
    from facexfer.io import write_meshes

    made = []

    def later(k):
        def make():
            made.append(k)
            return grid.with_vertices(grid.V + k)
        return make
    paths = write_meshes([(grid, tmp_path / "a.obj"), (later(1.0), tmp_path / "b.obj"),
                          (later(2.0), tmp_path / "c.off")])
    assert made == [1.0, 2.0] and np.array_equal(read_mesh(paths[2]).V, grid.V + 2.0)
    with pytest.raises(TypeError, match=r"the function for .*d\.obj returned a str, not a facexfer\.Mesh"):
        write_meshes([(lambda: "no mesh", tmp_path / "d.obj")])
    with pytest.raises(TypeError, match=r"write_mesh expects a facexfer\.Mesh; got int"):
        write_meshes([(grid, tmp_path / "e.obj"), (3, tmp_path / "f.obj")])
    assert not (tmp_path / "e.obj").exists()  # refused before any file is written


def _gltf_quad(folder, material: dict, images: list):
    """A .gltf of one quad with texture coordinates, its buffer a file beside it, ``material`` its one material."""
    import base64
    import json

    P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    T = P[:, :2].copy()
    idx = np.array([0, 1, 2, 0, 2, 3], dtype=np.uint32)
    blob = P.tobytes() + T.tobytes() + idx.tobytes()
    (folder / "quad.bin").write_bytes(blob)
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "buffers": [{"uri": "quad.bin", "byteLength": len(blob)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48}, {"buffer": 0, "byteOffset": 48,
                           "byteLength": 32}, {"buffer": 0, "byteOffset": 80, "byteLength": 24}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0],
                          "max": [1, 1, 0]}, {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
                         {"bufferView": 2, "componentType": 5125, "count": 6, "type": "SCALAR"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
           "materials": [material], "textures": [{"source": i} for i in range(len(images))],
           "images": [{"uri": uri} for uri in images]}
    if not images:
        del doc["textures"], doc["images"]
    png = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAIAAACQd1PeAAAADElEQVR4nGP4z8AAAAMBAQDJ/pLvAAAAAElFTkSuQmCC")
    for uri in images[1:]:
        (folder / uri).write_bytes(png)  # the first image is the one left out
    path = folder / "quad.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_what_a_gltf_written_anew_leaves_out_is_said(tmp_path):
    """A .gltf is written anew: its normal maps and texture transforms are not carried, and a base-colour image that
    is not beside it leaves its material untextured; each is said. doubleSided is carried."""
    material = {"name": "skin", "doubleSided": True, "normalTexture": {"index": 1},
                "pbrMetallicRoughness": {"baseColorTexture": {"index": 0, "extensions": {"KHR_texture_transform": {
                    "scale": [2, 2]}}}}}
    m = read_mesh(_gltf_quad(tmp_path, material, ["gone.png", "normal.png"]))
    notes = m.appearance.notes
    assert any("the image gone.png of its material 'skin' is not in" in n for n in notes), notes
    assert any("its materials' normal maps are not carried" in n for n in notes), notes
    assert any("texture transform (KHR_texture_transform), which facexfer's glTF does not carry either" in n
               for n in notes), notes
    assert m.appearance.materials[0].double_sided
    from facexfer.gltf import read_glb, write_glb

    out = write_glb(tmp_path / "quad.glb", m.V, m.F, {}, appearance=m.appearance)
    assert read_glb(out)["json"]["materials"][0]["doubleSided"] is True
    plain = read_mesh(_gltf_quad(tmp_path, {"name": "plain"}, []))
    assert plain.appearance.notes == () and not plain.appearance.materials[0].double_sided


def test_a_gltfs_jpeg_is_kept_as_it_is_and_a_shared_image_embedded_once(tmp_path):
    """trimesh gives a glTF's images decoded: re-encoded as PNG a JPEG grew ten times. And one atlas used by two
    materials was embedded twice."""
    import io as _io

    from PIL import Image

    from facexfer.appearance import Material
    from facexfer.gltf import read_glb, write_glb

    buf = _io.BytesIO()
    Image.fromarray((np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8)).save(buf, format="JPEG")
    jpeg = buf.getvalue()
    material = {"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}
    path = _gltf_quad(tmp_path, material, ["unused.png", "skin.jpg"])
    import json

    doc = json.loads(path.read_text())
    doc["textures"] = [{"source": 1}]
    path.write_text(json.dumps(doc))
    (tmp_path / "skin.jpg").write_bytes(jpeg)
    m = read_mesh(path)
    assert m.appearance.materials[0].image == jpeg
    look = dataclasses.replace(m.appearance, materials=(m.appearance.materials[0], Material("eye", image=jpeg)),
                               face_material=np.array([0, 1]))
    out = read_glb(write_glb(tmp_path / "two.glb", m.V, m.F, {}, appearance=look))
    assert out["images"] == [jpeg] and out["json"]["images"][0]["mimeType"] == "image/jpeg"
    assert out["json"]["images"][0]["name"] == "skin"  # an embedded image named by its material (not Image_0)
    assert [mat["pbrMetallicRoughness"]["baseColorTexture"]["index"] for mat in out["json"]["materials"]] == [0, 0]


def test_a_big_endian_ply_with_scanner_properties_is_written_back_as_ply(grid, tmp_path):
    """A scanner's big-endian binary PLY (normals, colour, quality): its properties are read big-endian, and
    meshio's PLY writer, which knows native types only, had failed on them after the whole fit."""
    import meshio

    V, F = grid.V, grid.F
    rng = np.random.default_rng(0)
    quality = rng.random(len(V)).astype(">f4")
    red = rng.integers(0, 256, len(V)).astype(np.uint8)
    header = (f"ply\nformat binary_big_endian 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
              f"property float z\nproperty uchar red\nproperty float quality\nelement face {len(F)}\n"
              f"property list uchar int vertex_indices\nend_header\n").encode()
    rows = np.zeros(len(V), dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1"), ("quality", ">f4")])
    rows["x"], rows["y"], rows["z"], rows["red"], rows["quality"] = V[:, 0], V[:, 1], V[:, 2], red, quality
    faces = np.zeros(len(F), dtype=[("n", "u1"), ("v", ">i4", 3)])
    faces["n"], faces["v"] = 3, F
    (tmp_path / "scan.ply").write_bytes(header + rows.tobytes() + faces.tobytes())
    head = read_mesh(tmp_path / "scan.ply")
    assert np.allclose(head.V, V.astype(np.float32))
    out = write_mesh(head.with_vertices(head.V + 1.0), tmp_path / "moved.ply")
    back = meshio.read(out)
    assert np.allclose(back.points, head.V + 1.0)
    assert np.array_equal(back.point_data["quality"], quality.astype(np.float32))
    assert np.array_equal(back.point_data["red"], red)
