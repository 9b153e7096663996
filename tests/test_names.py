"""Expression names for ARKit apps and Live Link Face."""

import numpy as np
import pytest

from facexfer import FacexferError
from facexfer.names import ARKIT, arkit_name, rename


def test_arkit_has_apples_52_names():
    assert len(ARKIT) == len(set(ARKIT)) == 52
    assert {"eyeBlinkLeft", "jawOpen", "mouthSmileRight", "browInnerUp", "cheekPuff", "tongueOut"} <= set(ARKIT)


def test_ict_left_is_the_faces_own_left_as_arkits_is(ict_generic):
    # ARKit's Left is the face's own left, the +x side in a face looking down +z with +y up (the ICT frame)
    g = ict_generic
    for name, side in (("eyeBlink_L", 1), ("eyeBlink_R", -1), ("mouthSmile_L", 1), ("mouthSmile_R", -1)):
        moved = np.linalg.norm(g.expressions[name] - g.neutral.V, axis=1)
        x = g.neutral.V[moved > 0.5 * moved.max(), 0]
        assert np.sign(np.median(x - np.median(g.neutral.V[:, 0]))) == side, name


def test_ict_names_map_onto_arkit(ict_generic):
    names = ict_generic.expression_names
    shapes, manifest = rename({n: np.full((2, 3), float(i)) for i, n in enumerate(names)}, "arkit")
    assert [n for n in shapes if n in ARKIT] == [a for a in ARKIT if a != "tongueOut"]  # Apple's order
    assert manifest["missing"] == ["tongueOut"]
    assert manifest["not_arkit"] == ["browInnerUp_L", "browInnerUp_R", "cheekPuff_L", "cheekPuff_R"]
    assert manifest["names"]["eyeBlinkLeft"] == ["eyeBlink_L"] and manifest["names"]["jawOpen"] == ["jawOpen"]
    i, j = names.index("browInnerUp_L"), names.index("browInnerUp_R")
    assert np.array_equal(shapes["browInnerUp"], np.full((2, 3), float(i + j)))  # the halves summed
    assert np.array_equal(shapes["browInnerUp_L"], np.full((2, 3), float(i)))  # and kept
    assert arkit_name("noseSneer_R") == "noseSneerRight" and arkit_name("smile") is None


def test_livelink_is_pascal_case_and_ict_is_as_it_was():
    d = {"eyeBlink_L": np.zeros((1, 3)), "jawOpen": np.ones((1, 3)), "smile": np.ones((1, 3))}
    shapes, manifest = rename(d, "livelink")
    assert list(shapes) == ["EyeBlinkLeft", "JawOpen", "smile"] and manifest["not_arkit"] == ["smile"]
    assert "TongueOut" in manifest["missing"] and "EyeBlinkRight" in manifest["missing"]
    same, m = rename(d, "ict")
    assert list(same) == list(d) and m["missing"] == [] and m["names"]["smile"] == ["smile"]


def test_a_second_shape_of_the_same_arkit_name_is_not_summed_in():
    d = {"eyeBlink_L": np.ones((1, 3)), "eyeBlinkLeft": 2 * np.ones((1, 3))}
    shapes, manifest = rename(d, "arkit")
    assert np.array_equal(shapes["eyeBlinkLeft"], np.ones((1, 3))) and manifest["names"]["eyeBlinkLeft"] == ["eyeBlink_L"]
    assert np.array_equal(shapes["eyeBlinkLeft_generic"], 2 * np.ones((1, 3)))
    assert manifest["names"]["eyeBlinkLeft_generic"] == ["eyeBlinkLeft"] and manifest["not_arkit"] == ["eyeBlinkLeft"]


def test_missing_names_what_the_generic_lacks_not_what_was_left_out(ict_generic):
    names = ict_generic.expression_names
    shapes, manifest = rename({"jawOpen": np.zeros((1, 3)), "cheekPuff_L": np.zeros((1, 3))}, "arkit", names)
    assert list(shapes) == ["jawOpen", "cheekPuff_L"] and manifest["missing"] == ["tongueOut"]
    assert manifest["not_arkit"] == ["cheekPuff_L"]  # its other half was not asked for: not summed


def test_an_unknown_scheme_is_refused():
    with pytest.raises(FacexferError, match=r"unknown expression naming 'apple'; expected one of ict, arkit, livelink"):
        rename({}, "apple")


def test_the_naming_summary_counts_the_arkit_shapes_written():
    from facexfer.names import ARKIT
    from facexfer.pipeline import naming_summary

    D = {k: np.zeros((2, 3)) for k in ("jawOpen", "eyeBlink_L", "cheekPuff_L", "cheekPuff_R")}
    every = [*D, "eyeBlink_R", "mouthClose"]  # the generic has more than was asked for
    _, manifest = rename(D, "arkit", generic_names=every)
    said = naming_summary(manifest)
    # jawOpen, eyeBlinkLeft and cheekPuff (the halves summed): 3 written, not 52 less what the generic lacks
    assert said.startswith(f"names: arkit, 3 of ARKit's {len(ARKIT)} shapes"), said
    assert "summed from halves: cheekPuff = cheekPuff_L + cheekPuff_R" in said
