"""Headless pictures through polyscope's EGL backend show the mesh and change with the expression."""

import numpy as np


def _png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0
import pytest

import facexfer


def test_render_shows_the_face_and_its_expression(ict_generic, tmp_path):
    pytest.importorskip("polyscope")
    from facexfer.render import render_result

    g = ict_generic
    r = facexfer.transfer(g, g.neutral, expressions=["jawOpen", "eyeBlink_L"], landmarks=g.landmark_positions())
    paths = render_result(r, tmp_path / "pics", expressions=["jawOpen", "eyeBlink_L"])
    assert [p.name for p in paths] == ["neutral.png", "jawOpen.png", "eyeBlink_L.png"]
    images = [_png(p) for p in paths]
    for im in images:
        background = np.all(im > 0.98, axis=2)
        assert 0.05 < 1 - background.mean() < 0.9  # a mesh fills part of the picture, not all, not none
    changed = np.abs(images[0] - images[1]).max(axis=2) > 0.1
    assert changed.mean() > 0.002  # the open mouth shows
    # one name alone is that expression, not its letters; a name the result does not have is refused, not skipped
    assert [p.name for p in render_result(r, tmp_path / "one", expressions="jawOpen")] == ["neutral.png", "jawOpen.png"]
    with pytest.raises(facexfer.FacexferError, match="unknown expression 'jawopen' \\(did you mean 'jawOpen'\\?\\); the "
                                                     "result has 2: jawOpen, eyeBlink_L$"):
        render_result(r, tmp_path / "typo", expressions=["jawopen"])
    assert not (tmp_path / "typo").exists()


def test_pictures_leave_no_window_layout_file_in_the_working_folder(tmp_path):
    pytest.importorskip("polyscope")
    import subprocess
    import sys

    # imgui would write imgui.ini when the process ends, so the pictures are taken in a process of their own
    code = ("import numpy as np; from facexfer.render import init_headless; ps = init_headless(); "
            "ps.register_surface_mesh('m', np.eye(3), np.array([[0, 1, 2]])); ps.screenshot('shot.png', False)")
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True, timeout=300)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.png"]


def test_a_refused_picture_folder_is_refused_before_polyscope_starts(tmp_path, monkeypatch):
    from facexfer import OutputError, render

    (tmp_path / "pics").mkdir()
    (tmp_path / "pics" / "mine.txt").write_text("mine")
    monkeypatch.setattr(render, "init_headless", lambda *a: pytest.fail("polyscope started"))
    with pytest.raises(OutputError, match="holds files facexfer did not write"):
        render.render_result(None, tmp_path / "pics")


def test_polyscope_started_by_the_caller_is_used_or_said(tmp_path):
    pytest.importorskip("polyscope")
    import subprocess
    import sys

    from facexfer.render import init_headless

    with pytest.raises(facexfer.FacexferError, match="backend must be one of openGL3_egl, .*; got 'nope'"):
        init_headless("nope")
    # polyscope starts once per process: a caller's own start (here the mock) is used, and another backend is
    # refused by name, where it was polyscope's "re-initializing with different backend is not supported"
    code = ("import polyscope as ps; ps.set_allow_headless_backends(True); ps.init('openGL_mock'); "
            "from facexfer import FacexferError; from facexfer.render import init_headless\n"
            "assert init_headless('openGL_mock') is ps\n"
            "try:\n    init_headless()\nexcept FacexferError as e:\n    print('SAID', e)")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "SAID polyscope runs already in this process with openGL_mock, and starts once per process: render " \
           "with backend='openGL_mock', or in a new process for openGL3_egl" in done.stdout
