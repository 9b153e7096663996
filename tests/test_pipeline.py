"""The whole job: identities, equivariance, outputs, robustness to topology, inputs left unchanged."""

import json
import re

import numpy as np
import pytest

import facexfer
from facexfer import FacexferError, Mesh, metrics, synth
from facexfer.geometry import Similarity, closest_points, rotation_matrix
from facexfer import gltf
from facexfer.gltf import read_glb
from facexfer._files import MARKER

NAMES = ["jawOpen", "eyeBlink_L", "eyeBlink_R", "mouthSmile_L", "mouthClose"]


@pytest.fixture(scope="module")
def source(ict_dir):
    return synth.Source.from_ict(ict_dir)


def rel(a, b, base):
    return np.linalg.norm(a - b) / np.linalg.norm(b - base)


def test_transfer_onto_the_generic_itself_gives_its_expressions(ict_generic):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, landmarks=g.landmark_positions())
    assert np.abs(r.deformed.V - g.neutral.V).max() <= 1e-9 * np.abs(g.neutral.V).max()
    assert r.missing_openings == []  # it has every opening the generic has
    for name in g.expression_names:
        assert rel(r.expressions[name], g.expressions[name], g.neutral.V) < 1e-6, name
    # what a notebook shows of it: what it is, not its arrays (the dataclass's own repr ran to 24k characters)
    assert repr(r) == (f"TransferResult(Mesh(n_vertices={g.neutral.n_vertices}, n_faces={g.neutral.n_faces}), "
                       f"{len(g.expression_names)} expressions, landmarks confident)")
    assert repr(r.landmarks) == "Landmarks(20 landmarks, residual=0.000 w_eye, low_confidence=False)"
    assert repr(r.fit).startswith("FitResult(Mesh(") and len(repr(r.fit)) < 100


def test_kept_contacts_onto_the_generic_itself_change_nothing(ict_generic):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=NAMES, landmarks=g.landmark_positions(), contacts=True)
    for name in NAMES:
        assert rel(r.expressions[name], g.expressions[name], g.neutral.V) < 1e-6, name


def test_given_landmarks_stay_and_the_fit_is_released_from_them(ict_generic):
    g = ict_generic
    target = Mesh(g.neutral.V * [1.05, 1.0, 1.0], g.neutral.F)
    given = g.landmark_positions(target.V) + 0.03 * g.w_eye * np.array([0.0, 1.0, 0.0])
    r = facexfer.transfer(g, target, expressions=["jawOpen"], landmarks=given)
    assert "fit (released from the landmarks)" in r.timings and "landmarks (refinement pass)" not in r.timings
    assert len(r.fit.steps) == len(facexfer.deform.Schedule.default()) + facexfer.deform.RELEASE_STEPS
    assert r.landmarks is r.landmarks_first_pass
    snapped = closest_points(given, target).points
    assert np.array_equal(r.landmarks.positions, snapped)  # the given landmarks, on the surface, unchanged
    # the released model is the one transferred onto: it no longer holds them exactly
    assert np.abs(g.landmark_positions(r.deformed.V) - snapped).max() > 0.005 * g.w_eye


def test_similar_target_gives_similar_expressions(ict_generic):
    g = ict_generic
    sim = Similarity(10.0, rotation_matrix([0.2, 1.0, -0.3], np.radians(40)), np.array([100.0, 1500.0, -20.0]))
    target = Mesh(sim.apply(g.neutral.V), g.neutral.F)
    r = facexfer.transfer(g, target, expressions=NAMES, landmarks=sim.apply(g.landmark_positions()))
    for name in NAMES:
        assert rel(r.expressions[name], sim.apply(g.expressions[name]), target.V) < 1e-6, name


def test_detected_pipeline_on_the_generic_is_close(ict_generic):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen"])
    e = metrics.landmark_errors(r.landmarks.positions, g.landmark_positions(), g.w_eye)
    assert np.median(e) < 0.03 and not r.landmarks.low_confidence
    assert rel(r.expressions["jawOpen"], g.expressions["jawOpen"], g.neutral.V) < 0.1
    assert set(r.timings) >= {"landmarks (first pass)", "fit", "landmarks (refinement pass)",
                              "deformation transfer", "interpolation"}  # the same keys whatever was asked
    assert "deformation transfer (1 expressions)" not in r.timings
    twice = facexfer.transfer(g, g.neutral, expressions=["jawOpen", "jawOpen"], landmarks=g.landmark_positions())
    assert list(twice.expressions) == ["jawOpen"]  # a name given twice is one expression, solved once
    # the final model is the refinement pass's continued fit, and the final landmarks lie on it
    assert r.deformed is r.landmarks.refit.mesh and r.landmarks_first_pass.refit is None
    assert np.abs(g.landmark_positions(r.deformed.V) - r.landmarks.positions).max() < 0.01 * g.w_eye
    assert len(r.fit.steps) == len(facexfer.deform.Schedule.default()) + facexfer.landmarks.REFINE_STEPS


@pytest.mark.parametrize("spec", [
    synth.Spec("fewer", seed=21, sigma=0.7, remesh="decimate", vertices=2000),
    synth.Spec("more", seed=22, sigma=0.7, remesh="subdivide", subdivisions=1, unit="mm", rotation_deg=30.0),
])
def test_many_more_or_far_fewer_vertices(source, spec):
    ind = synth.make_individual(spec, source)
    before = ind.target.V.copy()
    r = facexfer.transfer(source.generic, ind.target, expressions=NAMES, landmarks=ind.landmarks)
    assert np.array_equal(ind.target.V, before)  # input unchanged
    for name in NAMES:
        X = r.expressions[name]
        assert X.shape == ind.target.V.shape and np.isfinite(X).all()
        assert metrics.relative_l2(X - ind.target.V, ind.expression_displacement(name)) < 0.35, name
    assert metrics.degenerate_triangles(r.expressions["jawOpen"], ind.target.F) == 0


def test_expressions_do_not_drift_and_eyes_close_and_mouth_opens(source):
    ind = synth.make_individual(synth.Spec("mild", seed=23, sigma=0.7, remesh="retriangulate", vertices=15000), source)
    g = source.generic
    r = facexfer.transfer(g, ind.target, expressions=NAMES, landmarks=ind.landmarks)
    # the back of the head (far from every expression) keeps its place
    still = np.linalg.norm(ind.to_target(np.max([np.linalg.norm(X - g.neutral.V, axis=1)
                                                  for X in g.expressions.values()], axis=0)[:, None]), axis=1) == 0
    assert still.sum() > 100
    for name in NAMES:
        assert np.abs(r.expressions[name][still] - ind.target.V[still]).max() < 1e-3 * ind.w_eye
    from facexfer.bench import _locator, generic_reference
    f = metrics.functional_checks(ind.target.V, lambda n: r.expressions[n], ind.target.F, _locator(ind, g), ind.w_eye)
    ref = generic_reference(g)
    for key in ("eyelid_ratio_L", "eyelid_ratio_R", "jaw_opening"):
        assert abs(f[key] - ref[key]) <= 0.15 * ref[key], (key, f[key], ref[key])


def test_save_writes_every_output_atomically(ict_generic, tmp_path, monkeypatch):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen", "mouthClose"], landmarks=g.landmark_positions())
    out = r.save(tmp_path / "out")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "expressions.glb", "jawOpen.obj", "landmarks.json",
                                                      "mouthClose.obj", "names.json", "neutral.obj", "result.npz"]
    jaw = facexfer.read_mesh(out / "jawOpen.obj")
    assert np.abs(jaw.V - r.expressions["jawOpen"]).max() <= 1e-11 * np.abs(jaw.V).max()  # twelve digits
    assert np.array_equal(jaw.F, g.neutral.F)
    glb = read_glb(out / "expressions.glb")
    cm = 0.01  # the ICT model is in centimetres (found from its eye width), glTF in metres
    assert np.allclose(glb["positions"], g.neutral.V * cm, rtol=1e-6, atol=1e-8)
    assert np.array_equal(glb["indices"], g.neutral.F)
    assert list(glb["targets"]) == ["jawOpen", "mouthClose"]
    assert np.allclose(glb["targets"]["jawOpen"], (r.expressions["jawOpen"] - g.neutral.V) * cm, rtol=1e-6, atol=1e-8)
    assert glb["json"]["asset"]["extras"]["facexfer"]["unit"] == "cm"
    info = json.loads((out / "landmarks.json").read_text())
    assert info["landmarks"]["names"] == g.landmark_names and len(info["landmarks"]["positions"]) == 20

    monkeypatch.setattr(gltf, "write_glb", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        r.save(tmp_path / "out")  # the old folder survives whole
    with pytest.raises(OSError, match="disk full"):
        r.save(tmp_path / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (tmp_path / "out" / "jawOpen.obj").is_file()


def test_glb_is_valid_gltf(tmp_path):
    from facexfer.gltf import write_glb

    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    path = write_glb(tmp_path / "t.glb", V, np.array([[0, 1, 2]]), {"up": np.array([[0, 0, 1.0]] * 3)})
    data = path.read_bytes()
    assert data[:4] == b"glTF" and len(data) % 4 == 0
    doc = read_glb(path)["json"]
    assert doc["asset"]["version"] == "2.0" and doc["meshes"][0]["extras"]["targetNames"] == ["up"]
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]
    assert acc["min"] == [0, 0, 1] and acc["max"] == [0, 0, 1]  # glTF requires bounds on morph positions


def test_bad_inputs(ict_generic, tmp_path):
    g = ict_generic
    with pytest.raises(FacexferError, match=r"unknown expression 'frown'; the generic has 53: browDown_L, "):
        facexfer.transfer(g, g.neutral, expressions=["frown"])
    # a case or spelling slip is answered with the names it was probably meant as
    with pytest.raises(FacexferError, match=r"unknown expressions 'eyeblink_l' \(did you mean 'eyeBlink_L'\?\), "
                                            r"'jawOpn' \(did you mean 'jawOpen'\?\); the generic has 53"):
        facexfer.transfer(g, g.neutral, expressions=["jawOpen", "eyeblink_l", "jawOpn"])
    # an ARKit or Live Link name is answered with the generic's own (the halves of one ARKit sums)
    with pytest.raises(FacexferError, match=r"'eyeBlinkLeft' \(an ARKit or Live Link name: the generic's is "
                                            r"'eyeBlink_L'; .*'BrowInnerUp' \(an ARKit or Live Link name: the "
                                            r"generic's is 'browInnerUp_L' with 'browInnerUp_R'"):
        facexfer.transfer(g, g.neutral, expressions=["eyeBlinkLeft", "BrowInnerUp"])
    with pytest.raises(FacexferError, match=r"landmarks must have shape \(20, 3\)"):
        facexfer.transfer(g, g.neutral, landmarks=np.zeros((3, 3)))
    with pytest.raises(facexfer.MeshFileError, match="no such file"):
        facexfer.transfer(g, tmp_path / "nobody.obj")
    # several names in one string: said so, not answered with look-alikes
    with pytest.raises(FacexferError, match=r"'jawOpen,eyeBlink_L' \(several names in one: give them as a list"):
        facexfer.transfer(g, g.neutral, expressions=["jawOpen,eyeBlink_L"])
    with pytest.raises(FacexferError, match=r"in Python the ICT generic is facexfer.ict.generic\(\)"):
        facexfer.transfer("ict", g.neutral)
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    with pytest.raises(FacexferError, match="unknown output format 'fbx'"):
        r.save(tmp_path / "x", format="fbx")


def test_an_unwelded_target_is_fitted_welded_and_every_copy_moves_as_one(ict_generic, tmp_path):
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    soup = Mesh(V[F].reshape(-1, 3), np.arange(3 * len(F)).reshape(-1, 3))  # every corner a vertex of its own
    names = ["jawOpen", "eyeBlink_L"]
    got = facexfer.transfer(g, soup, expressions=names, landmarks=g.landmark_positions())
    want = facexfer.transfer(g, g.neutral, expressions=names, landmarks=g.landmark_positions())
    assert got.target is soup and got.correspondence.faces.shape == (soup.n_vertices,)
    for n in names:
        assert got.expressions[n].shape == soup.V.shape
        assert np.abs(got.expressions[n] - want.expressions[n][F].reshape(-1, 3)).max() < 1e-6 * g.w_eye, n
    # a soup that does not weld into a surface (its copies apart) is still refused, by name
    apart = tmp_path / "apart.obj"
    jitter = np.random.default_rng(0).normal(scale=1e-6 * g.w_eye, size=soup.V.shape)
    facexfer.write_mesh(Mesh(soup.V + jitter, soup.F), apart)
    with pytest.raises(facexfer.MeshError, match=rf"^{re.escape(str(apart))}: .* \(an unwelded triangle soup"):
        facexfer.transfer(g, apart)


def test_an_inside_out_target_is_refused_by_name(ict_generic, tmp_path):
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    flipped = Mesh(V, F[:, ::-1])
    with pytest.raises(facexfer.MeshError, match=r"^target: it is inside out"):
        facexfer.transfer(g, flipped)
    # the stages say so too, before a normal test or a solver meets it
    with pytest.raises(facexfer.MeshError, match=r"^target: it is inside out"):
        facexfer.fit(g, flipped, g.landmark_positions())
    with pytest.raises(facexfer.MeshError, match=r"^target: it is inside out"):
        facexfer.detect_landmarks(g, flipped)


def test_save_says_how_long_writing_took(ict_generic, tmp_path, capsys):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    capsys.readouterr()
    r.save(tmp_path / "quiet")
    assert capsys.readouterr().err == ""  # quiet by default
    r.save(tmp_path / "said", progress=True)
    assert re.fullmatch(r"\[facexfer\] writing 2 OBJ files, expressions.glb: \d+\.\d\d s\n"
                        r"\[facexfer\] glTF in metres; the target's unit: cm, from its eye width \(2\.\d\d cm\)\n",
                        capsys.readouterr().err)
    r.save(tmp_path / "glb", format="glb", progress=True)
    assert capsys.readouterr().err.startswith("[facexfer] writing expressions.glb: ")


def test_bad_landmarks_and_arguments_are_named(ict_generic):
    g = ict_generic
    P = g.landmark_positions()
    nan = P.copy()
    nan[3] = np.nan
    same = P.copy()
    same[g.landmark_index("eye_inner_r")] = same[g.landmark_index("eye_outer_r")]
    same[g.landmark_index("eye_inner_l")] = same[g.landmark_index("eye_outer_l")]
    for call in (lambda L: facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=L),
                 lambda L: facexfer.fit(g, g.neutral, L)):
        with pytest.raises(FacexferError, match=rf"landmarks must be finite; 1 are not, first {g.landmark_names[3]}"):
            call(nan)
        with pytest.raises(FacexferError, match="landmarks must have distinct eye corners"):
            call(same)
    with pytest.raises(TypeError, match=r"target must be a facexfer.Mesh or the path of a mesh file; got tuple"):
        facexfer.transfer(g, (g.neutral.V, g.neutral.F))
    with pytest.raises(TypeError, match=r"generic must be a GenericModel or the path of its .npz; got NoneType"):
        facexfer.transfer(None, g.neutral)
    # one name as a string is that expression, not its letters
    r = facexfer.transfer(g, g.neutral, expressions="jawOpen", landmarks=P)
    assert list(r.expressions) == ["jawOpen"]


def test_a_target_read_from_a_file_is_named_when_it_cannot_hold_the_landmarks(ict_generic, tmp_path):
    from facexfer import write_mesh
    from facexfer.landmarks import LandmarkError

    tet = Mesh(np.eye(4, 3), np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]))
    path = write_mesh(tet, tmp_path / "tet.obj")
    with pytest.raises(LandmarkError, match=rf"^{re.escape(str(path))}: target has only 4 vertices"):
        facexfer.transfer(ict_generic, path)
    with pytest.raises(LandmarkError, match=r"^target has only 4 vertices"):
        facexfer.transfer(ict_generic, tet)


def test_a_noisy_target_is_said_to_be_noisy_and_still_gets_its_expressions(ict_generic, capsys):
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    edge = np.median(np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1))
    noisy = Mesh(V + 0.15 * edge * np.random.default_rng(5).standard_normal(V.shape), F)
    r = facexfer.transfer(g, noisy, expressions=["jawOpen"], landmarks=g.landmark_positions(), progress=True)
    said = capsys.readouterr().err
    assert "the target is noisy" in said and "averaged over 2 rings" in said
    error = metrics.relative_l2(r.expressions["jawOpen"] - noisy.V, g.expressions["jawOpen"] - V)
    assert error < 0.1, error
    facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions(), progress=True)
    assert "noisy" not in capsys.readouterr().err


def _swapped(g, *pairs):
    P = g.landmark_positions().copy()
    for a, b in pairs:
        i, j = g.landmark_names.index(a), g.landmark_names.index(b)
        P[[i, j]] = P[[j, i]]
    return P


@pytest.mark.parametrize("landmarks, message", [
    # all of them reversed: no similarity puts the generic's near them, so none is where another belongs
    (lambda g: g.landmark_positions()[::-1], r"not in the generic's arrangement: 2\.\d\d w_eye apart \(RMS\) after the "
                                             r"best similarity, at most 0\.5 expected; check their order"),
    (lambda g: g.landmark_positions() + np.random.default_rng(1).normal(0, 0.6 * g.w_eye, (20, 3)),
     r"not in the generic's arrangement: 0\.7\d w_eye apart \(RMS\)"),
    (lambda g: g.landmark_positions() + [0.0, 0.0, 3.0 * g.w_eye], r"the given landmark \w+ lies 3\.0\d w_eye from the "
                                                                 r"target's surface .*20 of 20 are that far"),
    (lambda g: "abc", r"landmarks must be \(20, 3\) numbers, one point per generic landmark; got str"),
], ids=["reversed", "scattered", "off the surface", "text"])
def test_given_landmarks_that_cannot_be_right_are_refused(ict_generic, landmarks, message):
    g = ict_generic
    with pytest.raises(FacexferError, match=message):
        facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=landmarks(g))


@pytest.mark.parametrize("pairs", [
    [("upper_lip", "lower_lip")], [("chin", "lower_lip")], [("alar_l", "alar_r")], [("nose_tip", "subnasale")],
    [("brow_outer_r", "eye_outer_r"), ("brow_inner_r", "eye_inner_r"), ("brow_inner_l", "eye_inner_l"),
     ("brow_outer_l", "eye_outer_l")],
    [("eye_outer_r", "eye_inner_r"), ("eye_outer_l", "eye_inner_l")],
], ids=["lips", "chin and lower lip", "alae", "nose tip and subnasale", "brows and eye corners", "eye corners"])
def test_given_landmarks_out_of_order_are_refused_naming_the_swap(ict_generic, pairs):
    """Each of these had passed the arrangement check (a brows-for-eye-corners swap doubles the given eye width
    it was measured in) and given wrong mouths or lids with no word."""
    g = ict_generic
    a, b = pairs[0]
    with pytest.raises(FacexferError, match=rf"look out of order: .*({a} and {b}|{b} and {a}) are swapped"):
        facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=_swapped(g, *pairs))


def test_a_swap_among_misplaced_landmarks_is_still_refused_and_misplacement_alone_is_not(ict_generic):
    """Each landmark 0.15 w_eye off per axis at random (as far off as the worst individuals' arrangement): judged
    on all landmarks, the others' misplacement hid a swap of the lips; judged on the swapped ones, it does not."""
    from facexfer.pipeline import _given_landmarks

    g = ict_generic
    rng = np.random.default_rng(7)
    for _ in range(10):
        P = closest_points(g.landmark_positions() + rng.normal(0, 0.15 * g.w_eye, (20, 3)), g.neutral).points
        _given_landmarks(g, g.neutral, P)  # accepted
        i, j = g.landmark_names.index("upper_lip"), g.landmark_names.index("lower_lip")
        P[[i, j]] = P[[j, i]]
        with pytest.raises(FacexferError, match=r"upper_lip and lower_lip are swapped"):
            _given_landmarks(g, g.neutral, P)


def test_a_head_whose_eyes_did_not_scan_is_flagged_not_given_a_confident_blink(ict_generic):
    """A photogrammetry scan whose eyes did not reconstruct: holes wider than the eye openings. Its lids were fitted
    onto the holes' rims and its eye width read 8-21% off, and the result said nothing was wrong."""
    from facexfer.deform import bare_eyes

    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    names, P = g.landmark_names, g.landmark_positions()
    keep = np.ones(len(F), dtype=bool)
    for side in "lr":
        middle = P[[names.index(f"eye_outer_{side}"), names.index(f"eye_inner_{side}")]].mean(axis=0)
        keep &= np.linalg.norm(V[F].mean(axis=1) - middle, axis=1) > 0.6 * g.w_eye
    holed = Mesh(V, F[keep])  # the vertices kept, unused ones too: the order is the correspondence
    r = facexfer.transfer(g, holed, expressions=["eyeBlink_L"])
    assert r.landmarks.low_confidence
    assert re.search(r"the target has no surface around the right eye \(\d\d% of the generic's lids there lie off it\) "
                     r"and the left eye", r.landmarks.reason), r.landmarks.reason
    assert set(bare_eyes(g, r.fit.mesh, holed, r.fit.w_eye)) == {"upper_lid_r", "upper_lid_l"}
    # the whole head: its lids on its surface
    assert bare_eyes(g, g.neutral, g.neutral, g.w_eye) == {}


def test_a_fit_from_misplaced_given_landmarks_is_flagged(ict_generic):
    """Given landmarks were trusted: a fit they stretched unevenly was never judged (the detected ones' is)."""
    from facexfer.geometry import closest_points

    g = ict_generic
    P = g.landmark_positions().copy()
    for k in ("mouth_corner_r", "mouth_corner_l", "upper_lip", "lower_lip", "chin"):  # the mouth put on the chin
        P[g.landmark_names.index(k), 1] -= 0.6 * g.w_eye
    P = closest_points(P, g.neutral).points
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=P)
    assert r.uneven_stretch > 0.12 and r.landmarks.low_confidence
    assert "landmarks misplaced or in another order than the generic's" in r.landmarks.reason
    right = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    assert not right.landmarks.low_confidence


@pytest.mark.parametrize("expressions, message", [
    (5, r"expressions must be None \(all\), a name, or a list of names; got int"),
    ([5], r"expressions must be names \(strings\); got 5 \(int\)"),
    (["jawOpen", None], r"expressions must be names \(strings\); got None"),
])
def test_expressions_of_the_wrong_kind_are_named(ict_generic, expressions, message):
    g = ict_generic
    with pytest.raises(FacexferError, match=message):
        facexfer.transfer(g, g.neutral, expressions=expressions)


def test_save_checks_its_format_and_the_names_it_makes_files_of(ict_generic, tmp_path):
    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    with pytest.raises(FacexferError, match=r"format must be a string such as 'obj' or 'glb'; got NoneType"):
        r.save(tmp_path / "a", format=None)
    r.expressions["../escape"] = r.expressions["jawOpen"]  # a name that would leave the folder
    with pytest.raises(FacexferError, match=r"expression name '../escape' cannot be a file name"):
        r.save(tmp_path / "b")
    assert not (tmp_path / "escape.obj").exists() and not (tmp_path / "b").exists()


def test_a_quad_targets_expressions_come_back_in_its_quads(ict_generic, tmp_path):
    g = ict_generic
    # the ICT skin as the quads its triangles were fanned from: (a, b, c), (a, c, d) is the quad (a, b, c, d)
    F, faces, i = g.neutral.F, [], 0
    while i < len(F):
        if i + 1 < len(F) and F[i, 0] == F[i + 1, 0] and F[i, 2] == F[i + 1, 1]:
            faces.append([F[i, 0], F[i, 1], F[i, 2], F[i + 1, 2]])
            i += 2
        else:
            faces.append(list(F[i]))
            i += 1
    runs = [[faces[0]]]
    for f in faces[1:]:
        (runs[-1].append(f) if len(f) == len(runs[-1][-1]) else runs.append([f]))
    quads = Mesh(g.neutral.V, F, polygons=tuple(np.array(r) for r in runs))
    assert sum(len(r) for r in runs if len(r[0]) == 4) > 0.9 * len(F) / 2
    r = facexfer.transfer(g, quads, expressions=["jawOpen"], landmarks=g.landmark_positions())
    out = r.save(tmp_path / "out")
    jaw = facexfer.read_mesh(out / "jawOpen.obj")
    assert np.abs(jaw.V - r.expressions["jawOpen"]).max() <= 1e-11 * np.abs(jaw.V).max() and np.array_equal(jaw.F, F)
    assert len(jaw.polygons) == len(runs) and all(np.array_equal(a, b) for a, b in zip(jaw.polygons, quads.polygons))
    off = facexfer.read_mesh(r.save(tmp_path / "off", format="off") / "jawOpen.off")  # OFF holds them too
    assert np.array_equal(off.V, r.expressions["jawOpen"]) and np.array_equal(off.F, F)
    assert all(np.array_equal(a, b) for a, b in zip(off.polygons, quads.polygons))


def test_a_fit_stretched_unevenly_is_flagged_low_confidence_and_an_ordinary_one_is_not(source, capsys):
    from facexfer.deform import MAX_UNEVEN_STRETCH
    from facexfer.bench import suite

    specs = {s.name: s for s in suite()}
    # moderate-1 misses issue #22's bar (its eyes do not close, 5.2% mean correspondence); mild-0 meets it
    strong = synth.make_individual(specs["moderate-1"], source)
    r = facexfer.transfer(source.generic, strong.target, expressions=["jawOpen"], progress=True)
    assert not r.landmarks_first_pass.low_confidence  # the pre-alignment alone would not have said so
    assert r.landmarks.low_confidence and "stretched the generic's face unevenly" in r.landmarks.reason
    said = capsys.readouterr().err  # on a line of its own as the run goes, not only in a summary
    assert f"low confidence: {r.landmarks.reason}" in said
    from facexfer import quality
    q = quality.assess(r)
    assert q["values"]["uneven_stretch"] > MAX_UNEVEN_STRETCH and "landmarks" in q["failed"]
    mild = synth.make_individual(specs["mild-0"], source)
    r = facexfer.transfer(source.generic, mild.target, expressions=["jawOpen"], progress=True)
    assert not r.landmarks.low_confidence and r.landmarks.reason == ""
    assert "low confidence" not in capsys.readouterr().err
    assert quality.assess(r)["values"]["uneven_stretch"] < 0.5 * MAX_UNEVEN_STRETCH


def test_an_unsteady_fit_is_flagged_where_stretch_and_landmark_moves_are_both_near_their_bounds(source):
    """stronger-own-0 misses issue #22's bar on every count, yet its stretch alone (0.116) is under the bound: with
    the refinement pass's landmark moves, it is flagged; a hand case each side of the bound."""
    from dataclasses import replace as with_
    from facexfer.bench import suite
    from facexfer.deform import MAX_UNEVEN_STRETCH
    from facexfer.pipeline import LANDMARKS_MOVED, UNSTEADY, _judge_fit

    specs = {s.name: s for s in suite()}
    hard = synth.make_individual(specs["stronger-own-0"], source)
    r = facexfer.transfer(source.generic, hard.target, expressions=["jawOpen"])
    assert r.uneven_stretch <= MAX_UNEVEN_STRETCH
    assert r.landmarks.low_confidence and "the fit is not held by the surface" in r.landmarks.reason
    found = with_(r.landmarks, low_confidence=False, reason="")
    spread = 0.8 * MAX_UNEVEN_STRETCH
    below, above = ((UNSTEADY - 0.8 + d) * LANDMARKS_MOVED for d in (-0.01, 0.01))
    assert not _judge_fit(spread, found, moved=below).low_confidence
    assert _judge_fit(spread, found, moved=above).low_confidence
    assert not _judge_fit(spread, found, moved=None).low_confidence  # given landmarks: no refinement pass
    assert "spreads by" in _judge_fit(1.01 * MAX_UNEVEN_STRETCH, found, moved=0.0).reason  # the stretch alone


def test_the_result_does_not_depend_on_the_order_of_the_vertices(source):
    """Vertex order is the correspondence, not information about the face: the same head listed in another order
    (an STL export reorders it) gives the same landmarks and expressions (the samples of the landmark stage, and
    an open boundary's edge normals, had depended on it: a w_eye 4.8% apart)."""
    ind = synth.make_individual(synth.Spec("order", seed=5003, sigma=0.7, remesh="retriangulate", vertices=6000,
                                           unit="cm"), source)
    m = ind.target
    assert m.boundary_mask().any()  # the eyes and mouth open: the openings' pairs take part
    p = np.random.default_rng(3).permutation(m.n_vertices)
    inverse = np.empty_like(p)
    inverse[p] = np.arange(len(p))
    names = ["jawOpen", "eyeBlink_L"]
    a = facexfer.transfer(source.generic, m, expressions=names)
    b = facexfer.transfer(source.generic, Mesh(m.V[p], inverse[m.F]), expressions=names)
    # the same to rounding (sums in another order), against 0.03-0.13 w_eye apart before
    assert np.abs(a.landmarks.positions - b.landmarks.positions).max() < 1e-4 * a.fit.w_eye
    assert abs(a.fit.w_eye - b.fit.w_eye) < 1e-4 * a.fit.w_eye
    for name in names:
        assert np.abs(a.expressions[name][p] - b.expressions[name]).max() < 1e-4 * a.fit.w_eye, name


def test_transfer_is_the_pipeline_and_stage_3s_module(ict_generic, tmp_path):
    """``facexfer.transfer`` runs the pipeline and is the module ``import facexfer.transfer`` gives."""
    import importlib
    import inspect
    import pickle
    import subprocess
    import sys

    from facexfer import pipeline

    module = importlib.import_module("facexfer.transfer")
    assert facexfer.transfer is module and module.DeformationTransfer.__module__ == "facexfer.transfer"
    assert inspect.signature(facexfer.transfer) == inspect.signature(pipeline.transfer)
    assert "pipeline" in facexfer.transfer.__doc__.splitlines()[0]
    g = ict_generic
    called = facexfer.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    direct = pipeline.transfer(g, g.neutral, expressions=["jawOpen"], landmarks=g.landmark_positions())
    np.testing.assert_array_equal(called.expressions["jawOpen"], direct.expressions["jawOpen"])
    assert pickle.loads(pickle.dumps(facexfer.transfer)) is facexfer.transfer
    # in a fresh process, importing the submodule first (before anything else of the package)
    code = ("import facexfer.transfer as t, facexfer; "
            "print(callable(t), t is facexfer.transfer, t.contact_pairs.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True", "contact_pairs"]
    # with docstrings stripped (python -OO, a frozen build) the package still imports
    out = subprocess.run([sys.executable, "-OO", "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True", "contact_pairs"]
