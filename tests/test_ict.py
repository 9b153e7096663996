import gzip
import json

import numpy as np
import pytest

from facexfer import MeshFileError, ModelDataError, ict


def raw_obj(path):
    """Independent reference parse: vertex rows and polygon rows (0-based) of an OBJ(.gz)."""
    text = (gzip.open(path, "rt") if path.suffix == ".gz" else open(path)).read()
    V = np.array([line.split()[1:4] for line in text.splitlines() if line.startswith("v ")], dtype=float)
    P = [[int(t.split("/")[0]) - 1 for t in line.split()[1:]] for line in text.splitlines()
         if line.startswith("f ")]
    return V, P


@pytest.fixture(scope="module")
def raw_neutral(ict_dir):
    return raw_obj(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj.gz")


def test_skin_region_keeps_ict_order_and_triangulates(ict_generic, raw_neutral):
    V, P = raw_neutral
    g = ict_generic
    assert g.neutral.n_vertices == 11248 and np.array_equal(g.neutral.V, V[:11248])
    assert np.array_equal(g.source_index, np.arange(11248))
    expected_triangles = sum(len(p) - 2 for p in P if max(p) <= 11247)
    assert g.neutral.n_faces == expected_triangles
    assert g.neutral.F.max() == 11247 and len(np.unique(g.neutral.F)) == 11248  # nothing orphaned
    assert g.metadata["region"] == "skin" and "MIT" in g.metadata["license"]


def test_all_53_expressions_in_upstream_order(ict_generic, ict_dir):
    names = json.loads((ict_dir / "FaceXModel" / "vertex_indices.json").read_text())["expressions"]
    assert ict_generic.expression_names == names and len(names) == 53
    for name in ("jawOpen", "eyeBlink_L"):
        V, _ = raw_obj(ict_dir / "FaceXModel" / f"{name}.obj.gz")
        assert np.array_equal(ict_generic.expressions[name], V[:11248])
    # expressions move the face, not the back of the head
    d = np.linalg.norm(ict_generic.expressions["jawOpen"] - ict_generic.neutral.V, axis=1)
    assert d[:6706].max() > 1.0 and np.median(d[9409:]) < 1e-3


def test_landmarks_on_their_ict_vertices(ict_generic, raw_neutral):
    V, _ = raw_neutral
    P = ict_generic.landmark_positions()
    assert ict_generic.landmark_names == [name for name, _ in ict.LANDMARKS] and len(P) == 20
    for (name, vertex), p in zip(ict.LANDMARKS, P):
        assert np.array_equal(p, V[vertex]), name
        side = name[-2:]
        if side == "_r":
            assert p[0] < 0, name  # subject's right is x < 0
        elif side == "_l":
            assert p[0] > 0, name
    # PROVENANCE: eye width (landmark 36 to 39, i.e. ICT vertices 1507 to 1528) is about 2.69 cm
    assert ict_generic.w_eye == pytest.approx(2.69, abs=0.01)


@pytest.mark.parametrize("region, n", [("face", 9409), ("narrow", 6706)])
def test_smaller_regions(ict_dir, region, n):
    g = ict.load_generic(ict_dir, region=region, expressions=["jawOpen"])
    assert g.neutral.n_vertices == n and g.neutral.F.max() == n - 1
    assert g.expressions["jawOpen"].shape == (n, 3) and g.metadata["region"] == region


def test_plain_obj_folder_equals_gz_folder(ict_dir, tmp_path):
    src = ict_dir / "FaceXModel"
    for stem in ("generic_neutral_mesh", "jawOpen", "mouthClose"):
        (tmp_path / f"{stem}.obj").write_bytes(gzip.open(src / f"{stem}.obj.gz").read())
    a = ict.load_generic(tmp_path, expressions=["jawOpen", "mouthClose"])
    b = ict.load_generic(src, expressions=["jawOpen", "mouthClose"])
    assert np.array_equal(a.neutral.V, b.neutral.V) and np.array_equal(a.neutral.F, b.neutral.F)
    assert all(np.array_equal(a.expressions[k], b.expressions[k]) for k in a.expressions)


def test_identity_modes(ict_dir, raw_neutral):
    modes = ict.load_identity_modes(ict_dir, count=2)
    assert modes.shape == (2, 11248, 3)
    V1, _ = raw_obj(ict_dir / "FaceXModel" / "identity001.obj.gz")
    assert np.array_equal(modes[1], V1[:11248] - raw_neutral[0][:11248])


# -- errors ---------------------------------------------------------------

def test_missing_folder(tmp_path):
    with pytest.raises(ModelDataError, match=r"nope: no such folder \(expected an ICT-FaceKit FaceXModel folder\)"):
        ict.load_generic(tmp_path / "nope")


def test_folder_without_neutral(tmp_path):
    with pytest.raises(ModelDataError, match=r"missing generic_neutral_mesh\.obj \(or generic_neutral_mesh\.obj\.gz\)"):
        ict.load_generic(tmp_path)


def test_missing_expression(ict_dir, tmp_path):
    (tmp_path / "generic_neutral_mesh.obj.gz").symlink_to(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj.gz")
    with pytest.raises(ModelDataError, match=r"missing jawOpen\.obj"):
        ict.load_generic(tmp_path, expressions=["jawOpen"])


def test_expression_of_other_size_or_topology(ict_dir, tmp_path):
    src = ict_dir / "FaceXModel"
    neutral = gzip.open(src / "generic_neutral_mesh.obj.gz", "rt").read()
    (tmp_path / "generic_neutral_mesh.obj").write_text(neutral)
    lines = neutral.splitlines(True)
    first_v = next(i for i, line in enumerate(lines) if line.startswith("v "))
    (tmp_path / "short.obj").write_text("".join(lines[:first_v] + lines[first_v + 1:]))
    with pytest.raises(ModelDataError, match=r"short\.obj: has 26718 vertices but generic_neutral_mesh\.obj has 26719"):
        ict.load_generic(tmp_path, expressions=["short"])
    first_f = next(i for i, line in enumerate(lines) if line.startswith("f "))
    swapped = lines[:first_f] + [lines[first_f + 1], lines[first_f]] + lines[first_f + 2:]
    (tmp_path / "swapped.obj").write_text("".join(swapped))
    with pytest.raises(ModelDataError, match=r"swapped\.obj: its faces differ from generic_neutral_mesh\.obj's"):
        ict.load_generic(tmp_path, expressions=["swapped"])
    (tmp_path / "broken.obj").write_text(neutral.replace("v ", "v x ", 1))
    with pytest.raises(MeshFileError, match=r"broken\.obj: could not be read as OBJ"):
        ict.load_generic(tmp_path, expressions=["broken"])
    (tmp_path / "zipped.obj.gz").write_text("not gzip")
    with pytest.raises(MeshFileError, match=r"zipped\.obj\.gz: not a valid gzip file"):
        ict.load_generic(tmp_path, expressions=["zipped"])


def test_unknown_region(ict_dir):
    with pytest.raises(ModelDataError, match="unknown ICT region 'torso'; expected one of skin, face, narrow"):
        ict.load_generic(ict_dir, region="torso")


def test_bad_metadata(ict_dir, tmp_path):
    (tmp_path / "generic_neutral_mesh.obj.gz").symlink_to(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj.gz")
    (tmp_path / "vertex_indices.json").write_text("{}")
    with pytest.raises(ModelDataError, match=r"vertex_indices\.json: not ICT-FaceKit metadata"):
        ict.load_generic(tmp_path)


def test_locate(ict_dir, tmp_path, monkeypatch):
    assert ict.locate(ict_dir) == ict_dir / "FaceXModel"
    with pytest.raises(ModelDataError, match="not a complete ICT-FaceKit FaceXModel folder"):
        ict.locate(tmp_path)
    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))
    assert ict.locate() == ict_dir / "FaceXModel"
    assert ict.locate(identities=True) == ict_dir / "FaceXModel"
    monkeypatch.setenv("FACEXFER_ICT_DIR", str(tmp_path))
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ict, "__file__", str(tmp_path / "pkg" / "facexfer" / "ict.py"))
    with pytest.raises(ModelDataError, match="no local copy of the ICT Face Model found"):
        ict.locate(download=False)


def test_generic_is_built_once_and_cached(ict_dir, ict_generic, tmp_path, monkeypatch):
    from facexfer import DownloadError
    from facexfer.generic import FORMAT_VERSION
    from facexfer.landmarks import patches

    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))  # the local copy; never the network
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))

    def no_network(*args, **kwargs):
        raise DownloadError("the test tried to download")
    monkeypatch.setattr(ict, "fetch", no_network)
    cached = ict.generic_cache_path()
    assert cached == tmp_path / "cache" / "ict-facekit" / ict.COMMIT / f"generic-skin-v{FORMAT_VERSION}.npz"
    assert not cached.exists()

    g = ict.generic()
    assert cached.is_file()
    assert np.array_equal(g.neutral.V, ict_generic.neutral.V) and g.expression_names == ict_generic.expression_names
    # precomputed: no target pays for them
    assert any(key.startswith("landmarks/patches") for key in g.cache)
    assert any(key.startswith("deform/coarse") for key in g.cache) and "transfer/anchors" in g.cache
    assert "transfer/contacts/pairs" in g.cache  # the contacts the transfer keeps by default

    # the second call reads the cache and never the FaceXModel folder
    monkeypatch.setattr(ict, "load_generic", lambda *a, **k: pytest.fail("rebuilt instead of reading the cache"))
    h = ict.generic()
    assert np.array_equal(h.neutral.F, g.neutral.F) and h.expression_names == g.expression_names
    assert [p.tolist() for p in patches(h)] == [p.tolist() for p in patches(g)]


def test_generic_rebuilds_a_bad_cache_and_caches_an_explicit_folder_apart(ict_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    cached = ict.generic_cache_path()
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"not an npz")
    g = ict.generic(progress=True)
    assert g.neutral.n_vertices == 11248 and cached.stat().st_size > 1000  # rebuilt and rewritten
    err = capsys.readouterr().err
    assert "read 53 ICT expressions" in err and "precomputing (landmark patches, coarse generic)" in err
    cached.unlink()
    assert ict.generic(ict_dir).neutral.n_vertices == 11248 and not cached.exists()
    assert ict._folder_cache_path(ict._model_folder(ict_dir)).is_file()  # the folder's own cache


def test_generic_upgrades_a_cache_from_an_older_facexfer(ict_generic, tmp_path, monkeypatch):
    from facexfer import GenericModel

    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(ict, "load_generic", lambda *a, **k: pytest.fail("rebuilt instead of reading the cache"))
    old = GenericModel(ict_generic.neutral, ict_generic.expressions, ict_generic.landmark_names,
                       ict_generic.landmark_faces, ict_generic.landmark_bary, uv=ict_generic.uv,
                       interior=ict_generic.interior)  # nothing precomputed
    old.save(ict.generic_cache_path())
    g = ict.generic()
    assert any(key.startswith("deform/coarse") for key in g.cache)
    assert set(GenericModel.load(ict.generic_cache_path()).cache) == set(g.cache)  # and saved


def test_generic_rebuilds_a_cache_without_texture_coordinates_or_interior(ict_dir, ict_generic, tmp_path,
                                                                          monkeypatch):
    from facexfer import GenericModel

    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    GenericModel(ict_generic.neutral, ict_generic.expressions, ict_generic.landmark_names, ict_generic.landmark_faces,
                 ict_generic.landmark_bary).save(ict.generic_cache_path())  # as facexfer wrote it before both
    g = ict.generic()
    assert g.uv is not None and g.interior is not None
    back = GenericModel.load(ict.generic_cache_path())
    assert back.uv is not None and back.interior is not None  # and saved


def test_a_folder_given_by_name_is_built_once_and_cached(ict_dir, tmp_path, monkeypatch):
    from facexfer.ict import EXPRESSIONS, NEUTRAL, _find, _folder_cache_path

    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    src = ict._model_folder(ict_dir)
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    for stem in (NEUTRAL, *EXPRESSIONS):  # links to the shared files, one of them a copy we may touch
        path = _find(src, stem)
        (folder / path.name).symlink_to(path)
    first = ict.generic(folder)
    cached = _folder_cache_path(folder)
    assert cached.is_file() and cached.is_relative_to(tmp_path / "cache")
    monkeypatch.setattr(ict, "load_generic", lambda *a, **k: pytest.fail("built again"))
    again = ict.generic(folder)  # loaded from the cache
    assert np.array_equal(again.neutral.V, first.neutral.V) and again.expression_names == first.expression_names
    assert set(again.cache) == set(first.cache)  # with what was precomputed
    mouth = _find(folder, "jawOpen")
    mouth.unlink()
    mouth.write_bytes(_find(src, "jawOpen").read_bytes())  # same contents, a new file: built again
    assert _folder_cache_path(folder) != cached
    monkeypatch.undo()
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    built = []
    monkeypatch.setattr(ict, "load_generic", lambda *a, **k: built.append(a) or first)
    ict.generic(folder)
    assert len(built) == 1 and _folder_cache_path(folder).is_file()
    assert not cached.exists()  # the earlier cache of this folder is gone, not left to pile up
