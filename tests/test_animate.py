"""A recorded performance played on a result: captures the tests write (Live Link Face CSV, MediaPipe CSV and
JSON) come back as the .glb's animation keyframes exactly, names map under every spelling, what cannot be
used is listed, bad files are refused with their line and column; the file passes the Khronos validator,
plays in three.js and imports into Blender with its action."""

import json

import numpy as np
import pytest

import facexfer
from facexfer.animation import Playback, animate, drivers, head_rotations, read_animation
from facexfer.capture import CaptureError, read_capture
from facexfer.cli import main
from facexfer.names import ARKIT
from tools import assert_valid_glb, blender_import, livelink_csv, three_view

SHAPES = ["jawOpen", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L", "browInnerUp_R", "mouthSmile_L"]


@pytest.fixture(scope="module")
def result(ict_generic):
    g = ict_generic
    target = facexfer.Mesh(g.neutral.V * [1.03, 0.98, 1.0], g.neutral.F)
    return facexfer.transfer(g, target, expressions=SHAPES, landmarks=g.landmark_positions(target.V))


@pytest.fixture(scope="module")
def saved(result, tmp_path_factory):
    root = tmp_path_factory.mktemp("animate")
    return {names: result.save(root / names, format="glb", names=names) for names in ("ict", "arkit", "livelink")}


def _weights(k, seed=0):
    return np.round(np.random.default_rng(seed).uniform(0, 1, (k, 52)), 6)


def test_livelink_weights_come_back_as_keyframes_at_every_frame(saved, tmp_path):
    W = _weights(75)
    cap = livelink_csv(tmp_path / "take.csv", W, extra={"MyOwnShape": np.ones(75)})
    got = animate(saved["ict"], cap, tmp_path / "anim.glb")
    back = read_animation(tmp_path / "anim.glb")
    assert np.allclose(back["times"], np.arange(75) / 60, atol=1e-6)  # 60 fps inferred from the frame numbers
    w = back["weights"]["facexfer"]
    col = {a: W[:, i] for i, a in enumerate(ARKIT)}
    for shape, arkit in {"jawOpen": "jawOpen", "eyeBlink_L": "eyeBlinkLeft", "eyeBlink_R": "eyeBlinkRight",
                         "mouthSmile_L": "mouthSmileLeft", "browInnerUp_L": "browInnerUp",
                         "browInnerUp_R": "browInnerUp"}.items():  # ARKit's browInnerUp moves both ICT halves
        assert np.abs(w[shape] - col[arkit]).max() <= 1e-6, shape
    assert got.frames == 75 and got.fps == 60 and got.driven["browInnerUp_R"] == "browInnerUp"
    assert "tongueOut" in got.missing and "mouthSmileRight" in got.missing and got.not_driven == []
    assert got.unknown == ["MyOwnShape"]
    assert "left eye and right eye rotations not used: the eyes turn with the capture's eyeLook shapes" in got.unused
    assert "MyOwnShape" in got.summary() and "tongueOut" in got.summary()
    assert_valid_glb(tmp_path / "anim.glb")


@pytest.mark.parametrize("scheme", ["arkit", "livelink"])
def test_every_naming_of_the_result_is_driven_and_halves_are_not_driven_twice(saved, tmp_path, scheme):
    W = _weights(20, seed=1)
    got = animate(saved[scheme], livelink_csv(tmp_path / "take.csv", W), tmp_path / "anim.glb")
    w = read_animation(tmp_path / "anim.glb")["weights"]["facexfer"]
    spell = (lambda a: a) if scheme == "arkit" else (lambda a: a[0].upper() + a[1:])
    assert np.abs(w[spell("browInnerUp")] - W[:, ARKIT.index("browInnerUp")]).max() <= 1e-6
    assert np.abs(w[spell("eyeBlinkLeft")] - W[:, ARKIT.index("eyeBlinkLeft")]).max() <= 1e-6
    # the result has browInnerUp (the sum) and keeps the ICT halves: those stay at 0, listed
    assert np.all(w["browInnerUp_L"] == 0) and set(got.not_driven) == {"browInnerUp_L", "browInnerUp_R"}


def test_a_capture_that_drives_nothing_is_refused(saved, tmp_path):
    (tmp_path / "other.csv").write_text("timestamp_ms,_neutral,smirk\n0,0.1,0.2\n40,0.1,0.3\n")
    with pytest.raises(facexfer.FacexferError, match=r"none of the capture's shapes \(smirk\)"):
        animate(saved["ict"], tmp_path / "other.csv", tmp_path / "a.glb")
    assert not (tmp_path / "a.glb").exists()


def test_drivers_hand_cases():
    assert drivers(["eyeBlink_L", "EyeBlinkRight", "jawOpen", "cheekPuff_L", "cheekPuff_R", "myShape"]) == {
        "eyeBlink_L": "eyeBlinkLeft", "EyeBlinkRight": "eyeBlinkRight", "jawOpen": "jawOpen",
        "cheekPuff_L": "cheekPuff", "cheekPuff_R": "cheekPuff", "myShape": None}
    assert drivers(["cheekPuff", "cheekPuff_L"]) == {"cheekPuff": "cheekPuff", "cheekPuff_L": None}


def test_a_rate_guessed_from_less_than_a_second_says_so(tmp_path):
    cap = read_capture(livelink_csv(tmp_path / "take.csv", _weights(30), rate=60))
    assert cap.fps == 30 and "shorter than a second" in cap.notes[0]  # frames 0..29: 30 fps is the smallest fit
    assert repr(cap).startswith(f"Capture({str(tmp_path / 'take.csv')!r}, livelink, 30 frames, 0.97 s at 30 fps, ")
    assert len(repr(cap)) < 200  # what it is, not its thousands of weights
    assert read_capture(tmp_path / "take.csv", fps=60).duration == pytest.approx(29 / 60)
    with pytest.raises(CaptureError, match="rate is above 29 fps"):
        read_capture(tmp_path / "take.csv", fps=25)


def test_timecodes_cross_minutes_and_drop_frame_counts(tmp_path):
    # a take from 10:20:59 on, at 30 fps: the seconds carry into the minute
    cap = read_capture(livelink_csv(tmp_path / "take.csv", _weights(90), rate=30, start=(10, 20, 59)))
    assert np.allclose(cap.times, np.arange(90) / 30, atol=1e-9) and cap.dropped == 0
    # drop-frame (';'): frame numbers 00 and 01 of each minute but every tenth are skipped at 29.97 fps
    rows = ["Timecode,BlendShapeCount,JawOpen", "00:00:59;28,61,0.1", "00:00:59;29,61,0.2", "00:01:00;02,61,0.3",
            "00:01:00;03,61,0.4"]
    (tmp_path / "df.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "df.csv", fps=30)
    assert np.allclose(np.diff(cap.times), 1001 / 30000) and cap.dropped == 0  # no frame is missing
    assert cap.fps == pytest.approx(30000 / 1001) and "drop-frame" in cap.notes[-1]


def test_a_spreadsheets_byte_order_mark_blank_lines_and_one_frame(saved, tmp_path):
    text = "\ufeffTimecode,BlendShapeCount,JawOpen\n\n00:00:00:00.000,61,0.25\n\n00:00:00:01.000,61,0.5\n\n"
    (tmp_path / "take.csv").write_text(text, encoding="utf-8")
    cap = read_capture(tmp_path / "take.csv")
    assert np.allclose(cap.weight("jawOpen"), [0.25, 0.5])
    (tmp_path / "bad.csv").write_text(text.replace(",0.5", ",x"), encoding="utf-8")
    with pytest.raises(CaptureError, match="line 5, column 'JawOpen'"):  # the file's own line number
        read_capture(tmp_path / "bad.csv")
    (tmp_path / "one.csv").write_text("Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,61,0.25\n")
    got = animate(saved["ict"], tmp_path / "one.csv", tmp_path / "one.glb", capture_fps=30)
    assert got.frames == 1 and read_animation(tmp_path / "one.glb")["weights"]["facexfer"]["jawOpen"][0] == 0.25
    assert_valid_glb(tmp_path / "one.glb")


def test_columns_named_twice_and_incomplete_rotations(tmp_path):
    (tmp_path / "twice.csv").write_text("Timecode,BlendShapeCount,JawOpen,jawOpen\n00:00:00:00.000,61,0.1,0.2\n")
    with pytest.raises(CaptureError, match="columns 3 and 4 are both 'jawOpen'"):
        read_capture(tmp_path / "twice.csv")
    frames = [{"timestamp_ms": 0, "blendshapes": {"jawOpen": 0.1, "JawOpen": 0.2}}]
    (tmp_path / "twice.json").write_text(json.dumps(frames))
    with pytest.raises(CaptureError, match="'jawOpen' and 'JawOpen' are both 'jawOpen'"):
        read_capture(tmp_path / "twice.json")
    (tmp_path / "yaw.csv").write_text("Timecode,BlendShapeCount,JawOpen,HeadYaw\n00:00:00:00.000,61,0.1,0.3\n")
    cap = read_capture(tmp_path / "yaw.csv", fps=30)
    assert cap.rotations == {} and cap.unknown == []  # a yaw without pitch and roll: said, not used
    assert "head rotation not used: no HeadPitch or HeadRoll column (it has HeadYaw)" in cap.notes


def test_columns_a_take_does_not_use_may_hold_anything(tmp_path):
    # a notes column, a trailing comma on every line (an empty-named column), an empty cell where nothing is read
    rows = ["Timecode,BlendShapeCount,JawOpen,Notes,HeadX,", "00:00:00:00.000,61,0.1,hello,,",
            "00:00:00:01.000,61,0.2,take 2,0.5,"]
    (tmp_path / "notes.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "notes.csv", fps=30)
    assert np.allclose(cap.weight("jawOpen"), [0.1, 0.2]) and cap.unknown == ["Notes", "HeadX"]
    # what is read must still be a number
    (tmp_path / "blank.csv").write_text("\n".join(rows).replace("61,0.2", "61,") + "\n")
    with pytest.raises(CaptureError, match="line 3, column 'JawOpen': '' is not a finite number"):
        read_capture(tmp_path / "blank.csv", fps=30)


def test_a_time_of_day_timecode_passes_midnight(tmp_path):
    rows = ["Timecode,BlendShapeCount,JawOpen"] + [f"23:59:59:{f:02d}.000,61,0.1" for f in (28, 29)] + [
        f"00:00:00:{f:02d}.000,61,0.2" for f in (0, 1)]
    (tmp_path / "night.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "night.csv", fps=30)
    assert np.allclose(cap.times, np.arange(4) / 30) and cap.dropped == 0
    assert any("passes midnight at line 4" in n for n in cap.notes)
    # any other step back is a row out of place, refused (not read as a day later: hours of dropped frames)
    rows[3] = "00:00:00:00.000,61,0.2"
    rows[1:3] = ["11:00:00:00.000,61,0.1", "11:00:00:01.000,61,0.1"]
    (tmp_path / "back.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(CaptureError, match=r"line 4, column 'Timecode': '00:00:00:00.000' is before the frame before it"):
        read_capture(tmp_path / "back.csv", fps=30)


def test_rest_frame_rotations_are_relative_rotations(tmp_path):
    from scipy.spatial.transform import Rotation

    rot = np.zeros((3, 9))
    rot[:, :3] = [[0.5, 0.2, -0.1], [0.9, -0.3, 0.4], [0.1, 0.1, 0.1]]
    cap = read_capture(livelink_csv(tmp_path / "take.csv", _weights(3), rate=30, rotations=rot))
    rel = cap.prepared(neutral_frame=0).rotations["head"]
    R = Rotation.from_euler("YXZ", rot[:, :3])
    assert np.allclose(rel[0], 0, atol=1e-12)
    assert np.allclose(Rotation.from_euler("YXZ", rel).as_matrix(), (R[0].inv() * R).as_matrix(), atol=1e-12)
    for bad in (-1, 3, 1.5, True):
        with pytest.raises(CaptureError, match="neutral frame must be a frame number from 0 to 2"):
            cap.prepared(neutral_frame=bad)


def test_time_range_past_the_end_and_the_last_frame_kept_when_resampling(tmp_path):
    W = np.zeros((23, 52))
    W[:, 0] = np.linspace(0, 1, 23)
    cap = read_capture(livelink_csv(tmp_path / "take.csv", W, rate=60, start=(0, 0, 0)), fps=60)
    assert cap.prepared(end=10.0).duration == cap.duration  # an end past the last frame: to the last frame
    r = cap.prepared(fps=7)
    assert r.times[-1] == pytest.approx(cap.duration) and r.weight("eyeBlinkLeft")[-1] == pytest.approx(1.0)
    assert np.all(np.diff(r.times) > 0)
    for bad in ({"fps": "x"}, {"start": float("nan")}, {"start": -1.0}, {"start": 0.2, "end": 0.1}):
        with pytest.raises(CaptureError):
            cap.prepared(**bad)


def test_a_file_of_empty_cells_is_refused(tmp_path):
    (tmp_path / "commas.csv").write_text(",,,\n,,\n")
    with pytest.raises(CaptureError, match="has no header"):
        read_capture(tmp_path / "commas.csv")


def test_read_animation_of_a_file_without_one(saved, tmp_path):
    with pytest.raises(facexfer.FacexferError, match="has 0 animations"):
        read_animation(saved["ict"] / "expressions.glb")
    (tmp_path / "cut.glb").write_bytes((saved["ict"] / "expressions.glb").read_bytes()[:100])
    with pytest.raises(facexfer.FacexferError, match="cut.glb"):
        read_animation(tmp_path / "cut.glb")


def test_dropped_frames_are_bridged_not_invented(saved, tmp_path):
    frames = [0, 1, 2, 3, 7, 8, 9]  # 4, 5, 6 dropped
    W = _weights(len(frames), seed=2)
    got = animate(saved["ict"], livelink_csv(tmp_path / "take.csv", W, frames=frames, rate=30),
                  tmp_path / "anim.glb", capture_fps=30)
    back = read_animation(tmp_path / "anim.glb")
    assert np.allclose(back["times"], np.array(frames) / 30, atol=1e-6)
    assert got.dropped == 3 and "3 dropped frames" in got.summary()
    # cut to after the gap, none is missing from what plays
    after = animate(saved["ict"], tmp_path / "take.csv", tmp_path / "after.glb", capture_fps=30, start=7 / 30)
    assert after.frames == 3 and after.dropped == 0
    # what was done to the capture is in the command's line too: a rate guessed from a take under a second
    short = animate(saved["ict"], livelink_csv(tmp_path / "short.csv", W, frames=frames), tmp_path / "short.glb")
    assert short.notes and all(note in short.summary() for note in short.notes)
    assert "shorter than a second" in short.summary()
    # between the keyframes the viewer and renders interpolate linearly, as glTF's LINEAR sampler does (three.js
    # plays the file itself in test_animation_plays_in_three_js)
    play = Playback(read_capture(tmp_path / "take.csv", fps=30), SHAPES, np.eye(3), np.zeros(3), 1.0)
    w, _ = play.at(5 / 30)
    j = ARKIT.index("jawOpen")
    assert w[0] == pytest.approx(W[3, j] + (W[4, j] - W[3, j]) * (5 - 3) / (7 - 3), abs=1e-9)


def test_weights_clamped_and_rest_frame_subtracted(saved, tmp_path):
    W = _weights(10, seed=3)
    j = ARKIT.index("jawOpen")
    W[2, j], W[3, j] = -0.25, 1.5
    path = livelink_csv(tmp_path / "take.csv", W)
    got = animate(saved["ict"], path, tmp_path / "a.glb")
    w = read_animation(tmp_path / "a.glb")["weights"]["facexfer"]["jawOpen"]
    assert w[2] == 0 and w[3] == 1 and got.clamped == 2 + int(np.sum(W[:, ARKIT.index("browInnerUp")] > 1))
    animate(saved["ict"], path, tmp_path / "b.glb", neutral_frame=5)
    w = read_animation(tmp_path / "b.glb")["weights"]["facexfer"]["jawOpen"]
    assert w[5] == 0 and np.allclose(w, np.clip(W[:, j] - W[5, j], 0, 1), atol=1e-6)


def test_smoothing_keeps_a_ramp_and_flattens_a_spike(tmp_path):
    k = 40
    W = np.zeros((k, 52))
    W[:, 0] = np.linspace(0, 1, k)  # a quadratic filter keeps a straight line
    W[20, 1] = 1.0  # one frame's spike
    cap = read_capture(livelink_csv(tmp_path / "take.csv", W)).prepared(smooth=7)
    assert np.allclose(cap.weight("eyeBlinkLeft"), np.linspace(0, 1, k), atol=1e-6)
    assert cap.weight("eyeLookDownLeft").max() < 0.5
    with pytest.raises(CaptureError, match="odd number of frames"):
        read_capture(tmp_path / "take.csv").prepared(smooth=4)


def test_resampling_and_time_range(tmp_path):
    k = 61
    W = np.zeros((k, 52))
    W[:, 0] = np.linspace(0, 1, k)  # 0 to 1 over one second at 60 fps
    cap = read_capture(livelink_csv(tmp_path / "take.csv", W))
    half = cap.prepared(fps=24, start=0.25, end=0.75)
    assert half.times[0] == 0 and half.duration == pytest.approx(0.5, abs=1e-9) and half.fps == 24
    assert np.allclose(half.weight("eyeBlinkLeft"), half.times + 0.25, atol=1e-6)  # the ramp, shifted to start at 0
    with pytest.raises(CaptureError, match="start 2 s is not within the capture's 0-1 s"):
        cap.prepared(start=2.0)
    with pytest.raises(CaptureError, match="time range 0.5-0.25 s"):
        cap.prepared(start=0.5, end=0.25)
    with pytest.raises(CaptureError, match="fps must be a positive number of at most 1000; got 10000000.0"):
        cap.prepared(fps=1e7)  # its keyframes would fill the memory


def test_head_rotation_hand_cases():
    q = np.pi / 2
    M = head_rotations(np.array([[q, 0, 0], [0, q, 0], [0, 0, q]]), np.eye(3))
    left, up, forward = np.eye(3)
    assert np.allclose(M[0] @ forward, left)   # positive yaw turns the face to its left
    assert np.allclose(M[1] @ up, forward)     # positive pitch: the top of the head forward, chin down
    assert np.allclose(M[2] @ left, up)        # positive roll: its left side up, tilted to its right
    R = np.linalg.qr(np.random.default_rng(4).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    turned = head_rotations(np.array([[0.3, -0.2, 0.1]]), R)[0]  # the same rotation in a posed head's frame
    assert np.allclose(turned, R @ head_rotations(np.array([[0.3, -0.2, 0.1]]), np.eye(3))[0] @ R.T)


def test_head_rotation_in_the_file_is_the_playback_pose(saved, tmp_path):
    k = 12
    rot = np.zeros((k, 9))
    rot[:, 0] = np.linspace(0, 0.4, k)  # HeadYaw
    rot[:, 1] = np.linspace(0, -0.2, k)
    livelink_csv(tmp_path / "take.csv", _weights(k, seed=5), rotations=rot)
    got = animate(saved["ict"], tmp_path / "take.csv", tmp_path / "anim.glb")
    back = read_animation(tmp_path / "anim.glb")
    doc = facexfer.gltf.read_glb(tmp_path / "anim.glb")
    root = next(n for n in doc["json"]["nodes"] if n.get("name") == "facexfer_head")
    pivot_node = doc["json"]["nodes"][root["children"][0]]
    assert got.head and np.allclose(root["translation"], -np.array(pivot_node["translation"]))
    from scipy.spatial.transform import Rotation

    from facexfer import viewer

    rv = viewer.load(saved["ict"])
    play = viewer.playback(rv, tmp_path / "take.csv")
    scale = doc["json"]["asset"]["extras"]["facexfer"]["metres_per_unit"]
    for i in (0, 5, k - 1):
        M = Rotation.from_quat(back["rotation"]["facexfer_head"][i]).as_matrix()
        p = np.array(root["translation"])
        in_file = (doc["positions"].astype(np.float64) - p) @ M.T + p  # the node chain T(p) R T(-p)
        w, M_play = play.at(back["times"][i])
        assert np.abs(in_file - play.pose(rv.target_V, M_play) * scale).max() < 1e-5 * np.abs(in_file).max()
    assert_valid_glb(tmp_path / "anim.glb")
    still = animate(saved["ict"], tmp_path / "take.csv", tmp_path / "still.glb", head=False)
    assert read_animation(tmp_path / "still.glb")["rotation"] == {} and not still.head
    assert "head rotation not used, as asked (--no-head, head=False)" in still.unused


def test_mediapipe_json_and_csv(saved, tmp_path):
    names = ["_neutral"] + [a for a in ARKIT if a != "tongueOut"]
    rng = np.random.default_rng(6)
    S = np.round(rng.uniform(0, 1, (8, len(names))), 6)
    frames = [{"timestamp_ms": 40 * i, "blendshapes": [{"index": j, "category_name": n, "score": float(S[i, j])}
                                                       for j, n in enumerate(names)]} for i in range(8)]
    frames[3]["blendshapes"] = [{"categoryName": n, "score": float(S[3, j])} for j, n in enumerate(names)]
    frames[4]["blendshapes"] = {n: float(S[4, j]) for j, n in enumerate(names)}
    frames.insert(6, {"timestamp_ms": 230, "blendshapes": []})  # no face in this frame
    (tmp_path / "mp.json").write_text(json.dumps(frames))
    header = "timestamp_ms," + ",".join(names)
    rows = [f"{40 * i}," + ",".join(f"{x:.6f}" for x in S[i]) for i in range(8)]
    (tmp_path / "mp.csv").write_text("\n".join([header] + rows) + "\n")
    for path in (tmp_path / "mp.json", tmp_path / "mp.csv"):
        cap = read_capture(path)
        assert cap.kind == "mediapipe" and cap.fps == pytest.approx(25) and cap.unknown == []
        assert np.allclose(cap.weight("jawOpen"), S[:, names.index("jawOpen")])
        got = animate(saved["arkit"], path, tmp_path / f"{path.suffix[1:]}.glb")
        w = read_animation(tmp_path / f"{path.suffix[1:]}.glb")["weights"]["facexfer"]
        assert np.abs(w["jawOpen"] - S[:, names.index("jawOpen")]).max() <= 1e-6
        assert set(got.driven) == {"jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "browInnerUp", "mouthSmileLeft"}
        assert len(got.missing) == 51 - 5 and "_neutral" not in got.missing + got.unknown
    assert any("without a face" in n for n in read_capture(tmp_path / "mp.json").notes)
    # a rate for a timecode's count is not used on timestamps: said, and refused where the capture is read already
    for path in (tmp_path / "mp.json", tmp_path / "mp.csv"):
        cap = read_capture(path, fps=30)
        assert cap.fps == pytest.approx(25) and any(n.startswith("fps 30 not used") for n in cap.notes)
    with pytest.raises(facexfer.FacexferError, match="capture_fps is the rate a capture file's timecode counts in"):
        animate(saved["arkit"], read_capture(tmp_path / "mp.json"), tmp_path / "x.glb", capture_fps=30)


BAD = {
    "wrong_header.csv": ("time,a,b\n0,1,2\n", "expected a Live Link Face CSV"),
    "empty.csv": ("", "is empty"),
    "header_only.csv": ("Timecode,BlendShapeCount,JawOpen\n", "no frames"),
    "ragged.csv": ("Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,61,0.1\n00:00:00:01.000,61\n",
                   "line 3 has 2 cells, the header 3"),
    "not_a_number.csv": ("Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,61,0.1\n00:00:00:01.000,61,abc\n",
                         "line 3, column 'JawOpen': 'abc' is not a finite number"),
    "bad_timecode.csv": ("Timecode,BlendShapeCount,JawOpen\n12:00,61,0.1\n", "line 2, column 'Timecode'"),
    "backwards.csv": ("Timecode,BlendShapeCount,JawOpen\n00:00:01:00.000,61,0.1\n00:00:00:05.000,61,0.2\n",
                      "line 3, column 'Timecode'.*before"),
    "mp_nan.csv": ("timestamp_ms,_neutral,jawOpen\n0,0.1,nan\n", "line 2, column 'jawOpen'"),
    "bad.json": ("[{\"timestamp_ms\": 0, \"blendshapes\": {\"jawOpen\": \"high\"}}]", "frame 0, jawOpen"),
    "broken.json": ("[{\"timestamp_ms\": 0,", "not valid JSON"),
    "nobody.json": ("[{\"timestamp_ms\": 0, \"blendshapes\": []}]", "no frame has blendshapes"),
    "no_frames.json": ("{\"foo\": 1}", "got an object without 'frames' \\(its keys: 'foo'\\)"),
    "number_frames.json": ("{\"frames\": 5}", "got 'frames' holding a number \\(5\\)"),
    "empty_frames.json": ("{\"frames\": []}", "got 'frames' holding an empty list"),
    # a capture on a 0-100 scale (clamped, every shape would play fully); frame 1 at 1/24 s (the rate guessed)
    "percent.csv": ("Timecode,BlendShapeCount,JawOpen,EyeBlinkLeft\n00:00:00:00.000,61,0,40\n00:00:00:01.000,61,95,"
                    "100\n", "weights reach 100 \\('eyeBlinkLeft' at 0.042 s; 75% of them above 1\\).*divide its values by 100"),
    "semicolons.csv": ("Timecode;BlendShapeCount;JawOpen\n00:00:00:00.000;61;0.1\n", "separated by semicolons"),
    "tabs.csv": ("Timecode\tBlendShapeCount\tJawOpen\n00:00:00:00.000\t61\t0.1\n", "separated by tabs"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_capture_files_are_refused_with_where(tmp_path, name):
    text, message = BAD[name]
    (tmp_path / name).write_text(text)
    with pytest.raises(CaptureError, match=message) as err:
        read_capture(tmp_path / name)
    assert name in str(err.value)


def test_capture_that_is_not_a_file(tmp_path):
    with pytest.raises(CaptureError, match="cannot be read"):
        read_capture(tmp_path / "missing.csv")
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(CaptureError, match="not a text file"):
        read_capture(tmp_path / "b.csv")


def test_cli_animate_and_its_errors(saved, tmp_path, capsys):
    path = livelink_csv(tmp_path / "take.csv", _weights(30, seed=7))
    out = tmp_path / "anim.glb"
    assert main(["animate", str(saved["ict"]), str(path), "-o", str(out), "--smooth", "--neutral-frame", "0",
                 "--fps", "30"]) == 0
    said = capsys.readouterr()
    assert "wrote" in said.out and "tongueOut" in said.out and "reading the capture" in said.err
    assert read_animation(out)["times"][1] == pytest.approx(1 / 30, abs=1e-6)
    (tmp_path / "bad.csv").write_text("nope\n1\n")
    assert main(["animate", str(saved["ict"]), str(tmp_path / "bad.csv"), "-o", str(tmp_path / "x.glb")]) == 1
    assert "header starts 'nope'" in capsys.readouterr().err and not (tmp_path / "x.glb").exists()
    assert main(["animate", str(tmp_path), str(path), "-o", str(tmp_path / "x.glb")]) == 1
    assert "not a facexfer result" in capsys.readouterr().err
    assert main(["animate", str(saved["ict"]), str(path), "-o", str(tmp_path / "x.gltf")]) == 1
    assert main(["render", str(saved["ict"]), "-o", str(tmp_path / "views"), "--smooth"]) == 1
    assert "--smooth is an option of a capture" in capsys.readouterr().err and not (tmp_path / "views").exists()


def test_animate_a_result_in_memory_leaves_it_unchanged(result, tmp_path):
    before = {k: v.copy() for k, v in result.expressions.items()}
    got = animate(result, livelink_csv(tmp_path / "take.csv", _weights(5)), tmp_path / "a.glb")
    assert got.frames == 5 and set(got.driven) == set(SHAPES)
    assert all(np.array_equal(before[k], result.expressions[k]) for k in before)


def test_viewer_plays_a_capture(saved, tmp_path):
    from facexfer import viewer
    from facexfer.render import init_headless

    W = _weights(30, seed=8)
    path = livelink_csv(tmp_path / "take.csv", W, rate=30)
    rv = viewer.load(saved["ict"])
    ps = init_headless("openGL3_egl")  # one backend per process: the one the render tests use
    ps.remove_all_structures()
    window = viewer._Window(ps, rv, viewer.playback(rv, path))
    ps.set_user_callback(window.callback)
    ps.frame_tick()  # the callback runs: the play button and the time slider exist
    window.set_time(10 / 30)
    j = ARKIT.index("jawOpen")
    assert window.weights[rv.names.index("jawOpen")] == pytest.approx(W[10, j], abs=1e-9)
    assert np.allclose(window.individual, rv.mix(window.weights)[0])  # no head rotation in this capture
    window.toggle()
    assert window.playing
    window._clock -= 100.0  # as if 100 s went by: it stops at the end
    window.tick()
    assert not window.playing and window.time == pytest.approx(29 / 30)
    ps.frame_tick()
    ps.clear_user_callback()
    ps.remove_all_structures()


def test_render_a_frame_strip_and_a_video(saved, tmp_path, capsys):
    pytest.importorskip("PIL")
    from PIL import Image

    from facexfer import viewer

    W = np.zeros((31, 52))
    W[:, ARKIT.index("jawOpen")] = np.linspace(0, 1, 31)
    path = livelink_csv(tmp_path / "take.csv", W, rate=30)
    strip = viewer.render_capture(saved["ict"], path, tmp_path / "strip.png", frames=4, size=128)
    img = np.asarray(Image.open(strip).convert("RGB"), dtype=float)
    assert img.shape == (128 + 22, 4 * 128, 3)
    cells = [img[:128, i * 128:(i + 1) * 128] for i in range(4)]
    assert all(c.std() > 5 for c in cells)  # a face in each, not a blank cell
    assert np.abs(cells[3] - cells[0]).mean() > np.abs(cells[1] - cells[0]).mean() > 0  # the jaw opens
    with pytest.raises(facexfer.FacexferError, match=r"\.png \(a frame strip\) or a \.mp4"):
        viewer.render_capture(saved["ict"], path, tmp_path / "x.gif")
    # a strip of more frames than the capture has, or than a picture holds, is refused before any drawing
    with pytest.raises(facexfer.FacexferError, match=r"frames 32: the capture has 31; a strip shows at most those"):
        viewer.render_capture(saved["ict"], path, tmp_path / "many.png", frames=32)
    with pytest.raises(facexfer.FacexferError, match=r"frames 500: a strip holds at most 64 \(500 would make a "
                                                     r"picture 160000 pixels wide\)"):
        viewer.render_capture(saved["ict"], path, tmp_path / "many.png", frames=500)
    from facexfer.cli import main

    assert main(["render", str(saved["ict"]), "-o", str(tmp_path / "views.png")]) == 1
    assert "without --capture, render writes the viewer's views, a picture each, into a folder" in capsys.readouterr().err
    assert not (tmp_path / "many.png").exists() and not (tmp_path / "views.png").exists()
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    # frames 10 to 14 dropped: the video still lasts the take's second, a frame every 1/30 s
    kept = [i for i in range(31) if not 10 <= i < 15]
    livelink_csv(tmp_path / "gaps.csv", W[kept], frames=kept, rate=30)
    video = viewer.render_capture(saved["ict"], tmp_path / "gaps.csv", tmp_path / "take.mp4", size=128,
                                  capture_fps=30)
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8) for f in reader]
    assert len(frames) == 31 and meta["fps"] == pytest.approx(30) and meta["size"] == (128, 128)


@pytest.mark.heavy
def test_animation_plays_in_three_js(saved, tmp_path):
    W = np.zeros((91, 52))
    W[:, ARKIT.index("jawOpen")] = np.minimum(np.arange(91) / 60, 1)  # the jaw opens over the first second
    livelink_csv(tmp_path / "take.csv", W)
    animate(saved["ict"], tmp_path / "take.csv", tmp_path / "anim.glb")
    got = three_view(tmp_path / "anim.glb", times=[0, 0.5, 1])
    clip = got["animations"][0]
    assert clip["name"] == "take" and clip["duration"] == pytest.approx(1.5, abs=1e-3)
    jaw = got["names"].index("jawOpen")
    assert got["at"]["0"][jaw] == 0 and got["at"]["0.5"][jaw] == pytest.approx(0.5, abs=1e-3)
    assert got["at"]["1"][jaw] == pytest.approx(1.0, abs=1e-6)
    rest, moved = got["shots"]["t=0"].astype(float), got["shots"]["t=1"].astype(float)
    assert np.abs(moved - rest).mean() > 1.0  # the picture changes where the jaw moves
    lower = np.abs(moved - rest)[128:].mean() > np.abs(moved - rest)[:96].mean()
    assert lower


@pytest.mark.heavy
def test_animation_imports_into_blender_with_its_action(saved, tmp_path):
    k = 24
    W = _weights(k, seed=9)
    rot = np.zeros((k, 9))
    rot[:, 0] = np.linspace(0, 0.3, k)
    livelink_csv(tmp_path / "take.csv", W, rate=24, rotations=rot)
    animate(saved["ict"], tmp_path / "take.csv", tmp_path / "anim.glb", capture_fps=24)
    got = blender_import(tmp_path / "anim.glb")
    keys = {name: pts for action in got["actions"].values() for name, pts in action.items()}
    jaw = keys['key_blocks["jawOpen"].value[0]']
    assert len(jaw) == k
    assert np.allclose([v for _, v in jaw], W[:, ARKIT.index("jawOpen")], atol=1e-5)
    frames = np.array([f for f, _ in jaw])
    assert np.allclose(np.diff(frames), got["fps"] / 24, atol=1e-3)  # one keyframe per capture frame
    assert any(name.startswith("rotation_quaternion") for name in keys)  # the head's turn, on its own object


def test_a_damaged_result_its_own_file_as_output_and_a_bad_rate_are_refused(saved, tmp_path):
    """A result whose expressions.glb is cut short or empty is refused (it was copied into an animation no viewer
    loads, with exit 0, or raised struct's and json's errors); so is writing over the result's own glb, and a
    capture rate that is not a positive number."""
    import shutil

    take = livelink_csv(tmp_path / "take.csv", _weights(40), rate=30)
    whole = (saved["ict"] / "expressions.glb").read_bytes()
    for name, data, message in (("cut", whole[:40000], f"truncated: its header says {len(whole)} bytes"),
                                ("empty", b"", "the file is empty"), ("header", whole[:12], "a .glb header is 12 bytes"),
                                ("json", whole[:8] + (1000).to_bytes(4, "little") + whole[12:1000],
                                 "its first chunk is not a JSON chunk within the file")):
        folder = tmp_path / name
        shutil.copytree(saved["ict"], folder)
        (folder / "expressions.glb").write_bytes(data)
        with pytest.raises(facexfer.FacexferError, match=f"expressions.glb: a damaged facexfer result \\({message}"):
            animate(folder, take, tmp_path / f"{name}.glb")
        assert not (tmp_path / f"{name}.glb").exists()
    own = tmp_path / "own"
    shutil.copytree(saved["ict"], own)
    with pytest.raises(facexfer.FacexferError, match="is the result's own expressions.glb, which the animation is made"):
        animate(own, take, own / "expressions.glb")
    assert (own / "expressions.glb").read_bytes() == whole
    for bad in ("60", 0, -60, float("nan"), True):
        with pytest.raises(CaptureError, match=r"fps \(the capture's frame rate\) must be a positive number"):
            animate(saved["ict"], take, tmp_path / "rate.glb", capture_fps=bad)


def test_frames_faster_than_the_timecode_and_whole_millisecond_stamps(tmp_path):
    # a 60 fps take on a 30 fps timecode: frame numbers 0..29, each twice (.000 and .500)
    W = _weights(120, seed=9)
    rows = ["Timecode,BlendShapeCount," + ",".join(a[:1].upper() + a[1:] for a in ARKIT)]
    rows += [f"00:00:{i // 60:02d}:{(i // 2) % 30:02d}.{500 * (i % 2):03d},52," + ",".join(f"{x:.6f}" for x in W[i])
             for i in range(120)]
    (tmp_path / "take.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "take.csv")
    assert cap.fps == 60 and cap.dropped == 0 and np.allclose(np.diff(cap.times), 1 / 60)
    assert any("60 fps, on a timecode counting at 30" in n for n in cap.notes)
    # a 30 fps video's stamps rounded to whole milliseconds (0, 33, 67, 100, ...): 30 fps, not 1000/33
    names = ["_neutral", "jawOpen"]
    rows = ["timestamp_ms," + ",".join(names)] + [f"{round(i * 1000 / 30)},0.5,{i / 90:.4f}" for i in range(90)]
    (tmp_path / "mp.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "mp.csv")
    assert cap.fps == pytest.approx(30, abs=0.01) and cap.dropped == 0
    # steps with no regular middle (an even count, the middle two far apart): the median stands, not 0 fps
    (tmp_path / "odd.csv").write_text("timestamp_ms,jawOpen\n" + "".join(f"{t},0.5\n" for t in (0, 10, 20, 70, 120)))
    assert read_capture(tmp_path / "odd.csv").fps == pytest.approx(1000 / 30)
    # a frame missing from it is still one dropped frame, the rate unchanged
    del rows[41]
    (tmp_path / "gap.csv").write_text("\n".join(rows) + "\n")
    cap = read_capture(tmp_path / "gap.csv")
    assert cap.fps == pytest.approx(30, abs=0.01) and cap.dropped == 1
