import numpy as np
import pytest

from facexfer import GenericModel, Mesh, ModelDataError, ModelFileError
from facexfer.generic import landmark_at_vertex

from conftest import grid_mesh

EYES = ["eye_outer_r", "eye_inner_r", "eye_inner_l", "eye_outer_l"]


def small_model(**overrides):
    V, F = grid_mesh(6, 5)
    V[:, 2] = 0.0  # flat, so landmark positions are easy to compute by hand
    mesh = Mesh(V, F)
    # four eye corners on vertices 0, 2, 3, 5 of the first row: x = 0, 0.4, 0.6, 1.0
    placed = [landmark_at_vertex(mesh, v) for v in (0, 2, 3, 5)]
    kwargs = dict(
        neutral=mesh,
        expressions={"smile": V + [0, 0, 0.1], "blink": V * 1.01},
        landmark_names=EYES + ["mid"],
        landmark_faces=[f for f, _ in placed] + [39],  # the last face: off the eyes' line
        landmark_bary=[b for _, b in placed] + [[1 / 3, 1 / 3, 1 / 3]],
        metadata={"source": "test"},
        cache={"patch/eye_outer_r": np.arange(4)},
    )
    kwargs.update(overrides)
    return GenericModel(**kwargs)


def test_landmarks_and_w_eye_hand_computed():
    g = small_model()
    P = g.landmark_positions()
    assert np.allclose(P[:4, 0], [0.0, 0.4, 0.6, 1.0], atol=2e-3)  # grid x jittered by 1e-3
    # w_eye: mean of |outer_r - inner_r| and |inner_l - outer_l|
    expected = np.mean([np.linalg.norm(P[0] - P[1]), np.linalg.norm(P[2] - P[3])])
    assert g.w_eye == pytest.approx(expected) and g.w_eye == pytest.approx(0.4, abs=5e-3)
    V, F = g.neutral.V, g.neutral.F
    assert np.allclose(P[4], V[F[39]].mean(axis=0))  # the centroid landmark
    assert np.allclose(g.landmark_positions(2 * V), 2 * P)


def test_the_callers_arrays_stay_theirs():
    # the model copies what it is given: it does not freeze the caller's arrays, nor change when they do
    V, _ = grid_mesh(6, 5)
    smile = V + [0, 0, 0.1]
    faces = np.array(small_model().landmark_faces)
    g = small_model(expressions={"smile": smile}, landmark_faces=faces)
    before, kept = g.landmark_positions().copy(), smile.copy()
    smile[0] += 1.0
    faces[-1] = 0
    assert not np.shares_memory(g.expressions["smile"], smile) and np.array_equal(g.expressions["smile"], kept)
    assert np.array_equal(g.landmark_positions(), before)
    assert not g.expressions["smile"].flags.writeable and not g.landmark_faces.flags.writeable


def test_defaults():
    g = small_model()
    assert np.array_equal(g.source_index, np.arange(g.neutral.n_vertices))
    assert g.expression_names == ["smile", "blink"]
    assert "w_eye=" in repr(g)
    with pytest.raises(KeyError, match="no landmark 'nose'"):
        g.landmark_index("nose")


def test_save_load_keeps_every_array(tmp_path):
    g = small_model(source_index=np.arange(30) * 7)
    path = g.save(tmp_path / "g.npz")
    h = GenericModel.load(path)
    assert np.array_equal(h.neutral.V, g.neutral.V) and np.array_equal(h.neutral.F, g.neutral.F)
    assert h.expression_names == g.expression_names
    for name in g.expressions:
        assert np.array_equal(h.expressions[name], g.expressions[name])
    assert h.landmark_names == g.landmark_names
    assert np.array_equal(h.landmark_faces, g.landmark_faces)
    assert np.array_equal(h.landmark_bary, g.landmark_bary)
    assert np.array_equal(h.source_index, g.source_index)
    assert h.source_rows()[21] == 3 and 22 not in h.source_rows() and len(h.source_rows()) == 30  # 7 x 3 is row 3
    assert h.metadata == g.metadata
    assert set(h.cache) == {"patch/eye_outer_r"} and np.array_equal(h.cache["patch/eye_outer_r"], np.arange(4))


def test_ict_generic_save_load(ict_generic, tmp_path):
    h = GenericModel.load(ict_generic.save(tmp_path / "ict.npz"))
    assert np.array_equal(h.neutral.V, ict_generic.neutral.V)
    assert np.array_equal(h.neutral.F, ict_generic.neutral.F)
    assert all(np.array_equal(h.expressions[k], v) for k, v in ict_generic.expressions.items())
    assert list(h.expressions) == list(ict_generic.expressions)
    assert h.w_eye == ict_generic.w_eye and h.metadata == ict_generic.metadata


# -- load errors -----------------------------------------------------------

def test_load_missing(tmp_path):
    with pytest.raises(ModelFileError, match=r"g\.npz: no such file"):
        GenericModel.load(tmp_path / "g.npz")
    with pytest.raises(ModelFileError, match=r": not a file"):
        GenericModel.load(tmp_path)


def test_load_not_an_npz(tmp_path):
    path = tmp_path / "g.npz"
    path.write_text("hello")
    with pytest.raises(ModelFileError, match=r"g\.npz: not a readable facexfer model"):
        GenericModel.load(path)


def test_load_truncated(tmp_path):
    path = small_model().save(tmp_path / "g.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelFileError, match=r"g\.npz: not a readable facexfer model \(.npz archive truncated"):
        GenericModel.load(path)


def test_load_other_npz(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.arange(3))
    with pytest.raises(ModelFileError, match=r"not a facexfer generic model \(no 'facexfer_generic_model' entry\)"):
        GenericModel.load(path)


def _rewrite(path, drop=(), **replace):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    arrays.update(replace)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("version, age", [(0, "older"), (99, "newer")])
def test_load_other_version(tmp_path, version, age):
    path = small_model().save(tmp_path / "g.npz")
    _rewrite(path, facexfer_generic_model=np.array(version))
    with pytest.raises(ModelFileError, match=rf"format version {version} is {age} than the version this "
                                             r"facexfer reads \(1\); rebuild it"):
        GenericModel.load(path)


def test_load_missing_entries(tmp_path):
    path = small_model().save(tmp_path / "g.npz")
    _rewrite(path, drop=("landmark_bary", "F"))
    with pytest.raises(ModelFileError, match=r"missing entries F, landmark_bary \(truncated or damaged file\)"):
        GenericModel.load(path)


def test_load_inconsistent(tmp_path):
    path = small_model().save(tmp_path / "g.npz")
    _rewrite(path, expression_names=np.array(["only_one"]))
    with pytest.raises(ModelFileError, match="1 expression names but 2 expression arrays"):
        GenericModel.load(path)
    path = small_model().save(tmp_path / "h.npz")
    _rewrite(path, landmark_faces=np.array([0, 0, 0, 0, 10**6]))
    with pytest.raises(ModelFileError, match="inconsistent contents: landmark_faces must index"):
        GenericModel.load(path)


def test_failed_save_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(np, "savez", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        small_model().save(tmp_path / "g.npz")
    assert list(tmp_path.iterdir()) == []


# -- construction errors ---------------------------------------------------

@pytest.mark.parametrize("overrides, message", [
    (dict(neutral=np.zeros((3, 3))), "neutral must be a facexfer.Mesh; got ndarray"),
    (dict(expressions={"smile": np.zeros((4, 3))}), r"expression 'smile' must have shape \(30, 3\)"),
    (dict(expressions={"smile": np.full((30, 3), np.nan)}), "expression 'smile' has NaN or inf"),
    (dict(expressions={"": np.zeros((30, 3))}), "expression names must be non-empty strings"),
    (dict(expressions={"../smile": np.zeros((30, 3))}), r"expression name '../smile' cannot be a file name"),
    (dict(expressions={"a\\b": np.zeros((30, 3))}), r"cannot be a file name .*no path separators"),
    (dict(expressions={"..": np.zeros((30, 3))}), r"expression name '\.\.' cannot be a file name"),
    (dict(expressions={"tab\there": np.zeros((30, 3))}), r"cannot be a file name .*control characters"),
    (dict(expressions={"Neutral": np.zeros((30, 3))}), r"expression name 'Neutral' is taken: the outputs write the "
                                                       r"neutral as neutral.obj"),
    (dict(expressions={"jawOpen": np.zeros((30, 3)), "jawopen": np.zeros((30, 3))}),
     r"expression names 'jawOpen' and 'jawopen' differ only in case"),
    (dict(landmark_names=EYES + ["eye_outer_r"]), "landmark names must be unique"),
    (dict(landmark_bary=np.ones((4, 3)) / 3), r"need landmark_faces of shape \(5,\) and landmark_bary of shape"),
    (dict(landmark_faces=[0, 0, 0, 0, 99]), r"landmark_faces must index the neutral's 40 faces; got range 0\.\.99"),
    (dict(landmark_bary=[[1, 0, 0]] * 4 + [[0.5, 0.5, 0.5]]), "rows must be non-negative and sum to 1"),
    (dict(landmark_names=["a", "b", "c", "d", "e"]),
     "must include the eye corners that define w_eye; missing: eye_outer_r, eye_inner_r, eye_inner_l, eye_outer_l"),
    (dict(source_index=np.arange(3)), r"source_index must have shape \(30,\); got \(3,\)"),
])
def test_construction_errors(overrides, message):
    with pytest.raises(ModelDataError, match=message):
        small_model(**overrides)


def test_landmarks_on_one_line_are_refused():
    # the fifth landmark next to the eye corners' line (the centroid of face 0): the face could turn about it
    g = small_model()
    with pytest.raises(ModelDataError, match=r"the 5 landmarks \(eye_outer_r, .*, mid\) lie nearly on one line "
                                             r"\(their spread across it is 0\.\d\d of their spread along it, at "
                                             r"least 0\.2 expected\)"):
        small_model(landmark_faces=list(g.landmark_faces[:4]) + [0])


def test_landmark_at_unused_vertex():
    V, F = grid_mesh(3, 3)
    mesh = Mesh(np.vstack([V, [[5, 5, 5]]]), F)
    with pytest.raises(ModelDataError, match="landmark vertex 9 belongs to no face"):
        landmark_at_vertex(mesh, 9)


@pytest.mark.parametrize("entries, message", [
    ({"facexfer_generic_model": np.array("one")}, r"its 'facexfer_generic_model' entry is not a version number"),
    ({"expression_names": np.array("jawOpen")}, r"expression_names must be 1-d and expressions 3-d; got 0-d and 3-d"),
])
def test_load_damaged_entries(tmp_path, entries, message):
    path = small_model().save(tmp_path / "g.npz")
    _rewrite(path, **entries)
    with pytest.raises(ModelFileError, match=message):
        GenericModel.load(path)
