"""The viewer's views: logic on the mock backend, pictures through EGL that show what they claim."""

import numpy as np


def _png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0
import pytest

import facexfer
from facexfer import viewer

pytest.importorskip("polyscope")


@pytest.fixture(scope="module")
def saved(ict_generic, tmp_path_factory):
    g = ict_generic
    target = facexfer.Mesh(g.neutral.V * [1.03, 0.98, 1.0], g.neutral.F)
    r = facexfer.transfer(g, target, expressions=["jawOpen", "eyeBlink_L", "mouthSmile_L"],
                          landmarks=g.landmark_positions(target.V))
    return r, r.save(tmp_path_factory.mktemp("res") / "result")


def test_load_round_trips_the_result(saved):
    r, folder = saved
    rv = viewer.load(folder)
    assert rv.names == ["jawOpen", "eyeBlink_L", "mouthSmile_L"]
    assert np.array_equal(rv.target_V, r.target.V) and np.array_equal(rv.deformed_V, r.deformed.V)
    assert len(rv.steps_V) == len(r.fit.steps) and len(rv.patches) == 20
    # a notebook shows what it is, not its arrays
    assert repr(rv) == (f"ResultView(target: {r.target.n_vertices} vertices, {r.target.n_faces} faces; generic: "
                        f"{r.generic.neutral.n_vertices} vertices; 3 expressions; {len(r.fit.steps)} fit steps)")
    # the displacements are stored as float32: within a millionth of the largest
    tol = 1e-6 * max(np.abs(X - r.target.V).max() for X in r.expressions.values())
    ind, gen = rv.mix([1.0, 0.0, 0.0])
    assert np.allclose(ind, r.expressions["jawOpen"], rtol=0, atol=tol)
    ind, gen = rv.mix([0.5, 0.0, 0.5])  # mixing is linear in the weights
    assert np.allclose(ind - r.target.V, 0.5 * (r.expressions["jawOpen"] - r.target.V)
                       + 0.5 * (r.expressions["mouthSmile_L"] - r.target.V), rtol=0, atol=tol)


def test_result_arrays_hold_float32_displacements_and_older_folders_still_load(saved, tmp_path):
    import shutil

    r, folder = saved
    with np.load(folder / "result.npz") as z:
        stored = {k: z[k] for k in z.files}
    D = stored.pop("displacements")
    assert D.dtype == np.float32 and "expressions" not in stored
    truth = np.stack([r.expressions[n] - r.target.V for n in ["jawOpen", "eyeBlink_L", "mouthSmile_L"]])
    assert np.abs(D - truth).max() <= 1e-6 * np.abs(truth).max()
    # a folder written before: float64 positions under "expressions"
    old = tmp_path / "old"
    shutil.copytree(folder, old)
    np.savez(old / "result.npz", **stored, expressions=truth + r.target.V[None])
    assert np.allclose(viewer.load(old).displacements, truth, rtol=0, atol=1e-12 * np.abs(r.target.V).max())
    assert np.abs(viewer.load(folder).displacements - truth).max() <= 1e-6 * np.abs(truth).max()


def test_chessboard_hand_computed():
    V = np.array([[0.1, 0.1, 0], [1.1, 0.1, 0], [0.1, 1.1, 0], [1.1, 1.1, 5]])
    assert viewer.chessboard(V, np.zeros(3), np.eye(3)[:2], 1.0).tolist() == [0, 1, 1, 0]


def test_not_a_result_folder(tmp_path):
    with pytest.raises(facexfer.FacexferError, match="not a facexfer result folder"):
        viewer.load(tmp_path)


def test_structures_register_on_the_mock_backend(saved):
    import polyscope as ps

    from facexfer.render import init_headless

    _, folder = saved
    rv = viewer.load(folder)
    ps_mod = init_headless("openGL3_egl")
    structures, _, _ = viewer._register(ps_mod, rv)
    assert {"target", "landmarks", "landmarks_first_pass", "fitted", "generic", "generic_landmarks"} <= set(structures)
    ps.remove_all_structures()


def test_render_writes_views_that_show_what_they_claim(saved, tmp_path):

    _, folder = saved
    paths = viewer.render(folder, tmp_path / "pics")
    names = [p.stem for p in paths]
    for expected in ("generic_landmarks_patches", "target_landmarks_both_passes", "chessboard_generic",
                     "chessboard_fitted", "chessboard_target", "expression_jawOpen"):
        assert expected in names
    assert any(n.startswith("fit_step_") for n in names)
    images = {p.stem: _png(p) for p in paths}
    for name, im in images.items():
        filled = 1 - np.all(im > 0.98, axis=2).mean()
        assert 0.03 < filled < 0.95, name  # the mesh is in the picture
    # the chessboard shows two colours of cells, the neutral view none
    board = images["chessboard_target"]
    assert np.abs(board - images["target_landmarks_both_passes"]).max() > 0.2
    assert np.abs(images["expression_jawOpen"] - images["expression_eyeBlink_L"]).max(axis=2).mean() > 0.001
    with pytest.raises(facexfer.FacexferError, match="unknown expression 'JawOpen' \\(did you mean 'jawOpen'"):
        viewer.render(folder, tmp_path / "typo", expressions=["JawOpen"])  # was: no expression pictured, no word


def test_the_render_command_says_its_stage(saved, tmp_path, capsys):
    from facexfer.cli import main

    _, folder = saved
    assert main(["render", str(folder), "-o", str(tmp_path / "views")]) == 0
    said = capsys.readouterr()
    assert "[facexfer] rendering the views: " in said.err and f"pictures to {tmp_path / 'views'}" in said.out


def test_window_controls_headless(saved):
    # what the sliders and the reset button do, and real frames of the window's callback (imgui, headless)
    from facexfer.render import init_headless

    r, folder = saved
    rv = viewer.load(folder)
    ps = init_headless("openGL3_egl")  # one backend per process: the one the render tests use
    window = viewer._Window(ps, rv)
    ps.set_user_callback(window.callback)
    ps.frame_tick()  # the callback runs: every slider and the button exist
    tol = 1e-6 * max(np.abs(X - r.target.V).max() for X in r.expressions.values())  # float32 displacements
    window.set_weights([0.0, 1.0, 0.0])
    assert np.allclose(window.individual, r.expressions["eyeBlink_L"], rtol=0, atol=tol)
    window.set_weights([0.5, 0.0, 1.0])
    assert np.allclose(window.individual - r.target.V, 0.5 * (r.expressions["jawOpen"] - r.target.V)
                       + (r.expressions["mouthSmile_L"] - r.target.V), rtol=0, atol=tol)
    assert not np.allclose(window.generic, rv.generic_V)  # the generic beside it does the same
    window.reset()
    assert np.array_equal(window.individual, r.target.V) and not window.weights.any()
    window.set_step(0)
    assert window.step == 0
    ps.frame_tick()
    ps.clear_user_callback()
    ps.remove_all_structures()


def test_render_refuses_to_write_over_the_result_it_renders(saved):
    r, folder = saved
    before = sorted(p.name for p in folder.iterdir())
    for out in (folder, folder.parent):
        with pytest.raises(facexfer.OutputError, match="which this command reads"):
            viewer.render(folder, out, backend="openGL_mock")
    assert sorted(p.name for p in folder.iterdir()) == before


def test_the_interactive_viewer_leaves_no_window_layout_file(saved, tmp_path):
    import subprocess
    import sys

    # the window itself is replaced by a no-op (nothing to click here); the layout file imgui would write
    # at exit is what is checked, in a process of its own
    _, folder = saved
    code = ("import polyscope as ps; ps.show = lambda *a, **k: None; from facexfer import viewer; "
            f"viewer.show({str(folder)!r}, backend='openGL_mock')")
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True, timeout=300, capture_output=True)
    assert list(tmp_path.iterdir()) == []


def test_the_viewer_without_a_display_says_so(saved, tmp_path):
    import os
    import subprocess
    import sys

    # an ssh session, a container: no window can open; it was polyscope's RuntimeError, as a traceback
    _, folder = saved
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([sys.executable, "-m", "facexfer", "view", str(folder)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert "facexfer: error: the viewer opens a window, and none could be opened (" in done.stderr
    assert "`facexfer render RESULT -o PICTURES` writes its views as PNGs" in done.stderr
