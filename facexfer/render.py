"""Headless pictures of a result through polyscope (EGL with Mesa works without a screen).

Pictures of the ICT model or of results made from it carry its license: the ICT Face Model is
MIT-licensed, Copyright (c) 2020 USC Institute for Creative Technologies.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._files import atomic_folder, check_output_folder

__all__ = ["render_result", "init_headless", "no_layout_file", "DEFAULT_EXPRESSIONS"]

DEFAULT_EXPRESSIONS = ("jawOpen", "eyeBlink_L", "eyeBlink_R", "mouthSmile_L", "mouthSmile_R", "browInnerUp_L",
                       "mouthPucker", "cheekPuff_L")
_SKIN = (0.86, 0.72, 0.64)
_started = False


def no_layout_file() -> None:
    """Stop Dear ImGui saving its window layout to imgui.ini in the working folder at exit (call after
    ``polyscope.init``): the user's folder should not get a stray file (an empty name turns it off)."""
    import polyscope.imgui as gui

    gui.GetIO().IniFilename = ""


#: Polyscope's backends.
BACKENDS = ("openGL3_egl", "openGL_mock", "openGL3_glfw", "auto")


def init_headless(backend: str = "openGL3_egl"):
    """Start polyscope once per process without a window (``openGL_mock`` for logic-only tests), or use it
    as it runs already (started by the caller) if with this backend.

    Raises
    ------
    FacexferError
        ``backend`` is not one of :data:`BACKENDS`, or polyscope runs already with another (it starts once
        per process).
    """
    global _started
    import polyscope as ps

    from .errors import FacexferError

    if backend not in BACKENDS:
        raise FacexferError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if ps.is_initialized():
        running = ps.get_render_engine_backend_name()
        if backend != "auto" and running != backend:
            raise FacexferError(f"polyscope runs already in this process with {running}, and starts once per "
                                f"process: render with backend={running!r}, or in a new process for {backend}")
    else:
        ps.set_allow_headless_backends(True)
        ps.set_program_name("facexfer")
        ps.set_verbosity(0)
        ps.set_use_prefs_file(False)
        ps.init(backend)
        no_layout_file()
    if not _started:
        ps.set_ground_plane_mode("none")
        ps.set_window_size(900, 900)
        _started = True
    return ps


def _camera(ps, centre, view, up, distance):
    ps.look_at_dir(tuple(centre + view * distance), tuple(centre), tuple(up))


def chosen_expressions(expressions, known, default) -> list:
    """The expressions to picture: ``default``'s that are among ``known`` when ``expressions`` is None, else
    the name or names given, each of which must be known (a slip is refused, with the names closest to it)."""
    from .pipeline import _check_expression_names, _name_list

    if expressions is None:
        return [n for n in default if n in known]
    names = _name_list(expressions)
    _check_expression_names(names, list(known), owner="the result")
    return list(dict.fromkeys(names))


def render_result(result, folder, expressions=None, backend: str = "openGL3_egl") -> list[Path]:
    """PNG pictures of the individual: neutral, then each expression, seen from the front.

    Parameters
    ----------
    result : TransferResult
    folder : str or path-like
        Replaced atomically by the pictures.
    expressions : str or list of str, optional
        The expressions to picture (each one of the result's); default :data:`DEFAULT_EXPRESSIONS`, those the
        result has.
    backend : str
        Polyscope's backend.

    Returns
    -------
    list of Path
        The pictures written.
    """
    check_output_folder(folder)  # refused before polyscope starts, not after
    names = ["neutral"] + chosen_expressions(expressions, result.expressions, DEFAULT_EXPRESSIONS)
    ps = init_headless(backend)
    R = result.landmarks.alignment.R
    centre = result.landmarks.positions.mean(axis=0)
    view, up = R @ result.generic.axes[:, 2], R @ result.generic.axes[:, 1]
    distance = 11.0 * result.fit.w_eye
    folder = Path(folder)
    written = []
    with atomic_folder(folder) as tmp:
        ps.remove_all_structures()
        mesh = ps.register_surface_mesh("individual", result.target.V, result.target.F, color=_SKIN,
                                        smooth_shade=True)
        for name in names:
            V = result.target.V if name == "neutral" else result.expressions[name]
            mesh.update_vertex_positions(V)
            _camera(ps, centre, view, up, distance)
            ps.screenshot(str(tmp / f"{name}.png"), transparent_bg=False)
            written.append(folder / f"{name}.png")
        ps.remove_all_structures()
    return written
