"""Seeing every stage: one polyscope window, and the same views as headless PNGs.

``facexfer view RESULT_FOLDER`` (or :func:`show`) opens a window with, as toggles:
the generic with its landmarks and their geodesic patches; the target with the
landmarks of both passes; the fitted generic at any annealing step (a slider)
coloured by its distance to the target; the correspondence as the paper's
chessboard (Fig. 6) on generic, fitted generic and target; and the individual's
expressions mixed live with one weight slider each (and a reset button), beside
the generic doing the same. ``facexfer render RESULT_FOLDER -o FOLDER``
(:func:`render`) writes each of these views as a PNG through polyscope's EGL backend.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FacexferError

__all__ = ["ResultView", "load", "show", "render", "render_capture", "playback", "chessboard"]

_SKIN = (0.86, 0.72, 0.64)
_INTERIOR = (0.95, 0.93, 0.85)


@dataclass
class ResultView:
    """The arrays of a saved result (``result.npz`` + ``landmarks.json``) that the views need."""

    target_V: np.ndarray
    target_F: np.ndarray
    generic_V: np.ndarray
    generic_F: np.ndarray
    generic_landmarks: np.ndarray
    generic_displacements: np.ndarray   # (E, n, 3)
    patches: list
    deformed_V: np.ndarray
    steps_V: np.ndarray                 # (S, n, 3)
    corr_faces: np.ndarray
    corr_bary: np.ndarray
    landmarks: np.ndarray
    landmarks_first_pass: np.ndarray
    names: list
    displacements: np.ndarray           # (E, n_target, 3)
    w_eye: float
    w_eye_generic: float
    view: np.ndarray                    # (3,) towards the viewer, in the target frame
    up: np.ndarray
    complete_V: np.ndarray | None = None  # a generic-topology result's complete head: skin then interior
    complete_F: np.ndarray | None = None
    complete_skin_faces: int = 0        # its first faces are the skin's
    complete_displacements: np.ndarray | None = None  # (E, N, 3)
    complete_part: np.ndarray | None = None  # each interior vertex's part, by name in complete_part_names
    complete_part_names: list = field(default_factory=list)

    def __repr__(self) -> str:  # a notebook shows it: what it is, not its arrays
        complete = f", complete head of {len(self.complete_V)} vertices" if self.complete_V is not None else ""
        return (f"ResultView(target: {len(self.target_V)} vertices, {len(self.target_F)} faces; generic: "
                f"{len(self.generic_V)} vertices; {len(self.names)} expressions; {len(self.steps_V)} fit steps{complete})")

    def mix(self, weights) -> tuple[np.ndarray, np.ndarray]:
        """(individual, generic) vertex positions for expression weights (E,)."""
        w = np.asarray(weights, dtype=np.float64)
        return (self.target_V + np.tensordot(w, self.displacements, axes=1),
                self.generic_V + np.tensordot(w, self.generic_displacements, axes=1))

    def mix_complete(self, weights) -> np.ndarray:
        """The complete head's vertex positions for expression weights (E,)."""
        return self.complete_V + np.tensordot(np.asarray(weights, dtype=np.float64), self.complete_displacements, axes=1)


def load(folder) -> ResultView:
    """Read a folder written by :meth:`facexfer.TransferResult.save`."""
    from ._files import as_path

    folder = as_path(folder, "the result folder")
    npz, js = folder / "result.npz", folder / "landmarks.json"
    if not npz.is_file() or not js.is_file():
        raise FacexferError(f"{folder}: not a facexfer result folder (needs result.npz and landmarks.json, "
                            f"as written by `facexfer transfer`)")
    try:
        with np.load(npz, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        info = json.loads(js.read_text())
        return _view(a, info)
    except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile) as exc:
        # EOFError: an empty result.npz (numpy reads no header)
        raise FacexferError(f"{folder}: a damaged facexfer result folder ({type(exc).__name__}: {exc}); write it "
                            f"again with `facexfer transfer`") from None


def _displacements(a: dict) -> np.ndarray:
    """(E, n, 3) float64 expression displacements: float32 displacements as facexfer writes them, or the
    float64 positions of a folder written before (``expressions``)."""
    if "displacements" in a:
        D = a["displacements"]
    else:
        D = a["expressions"] - a["target_V"][None] if len(a["expressions"]) else a["expressions"]
    return D.astype(np.float64) if len(D) else np.zeros((0,) + a["target_V"].shape)


def _view(a: dict, info: dict) -> ResultView:
    off = a["patch_offsets"]
    return ResultView(
        target_V=a["target_V"], target_F=a["target_F"], generic_V=a["generic_V"], generic_F=a["generic_F"],
        generic_landmarks=a["generic_landmarks"], generic_displacements=a["generic_displacements"].astype(np.float64),
        patches=[a["patch_indices"][off[i]:off[i + 1]] for i in range(len(off) - 1)],
        deformed_V=a["deformed_V"], steps_V=a["steps_V"], corr_faces=a["corr_faces"], corr_bary=a["corr_bary"],
        landmarks=a["landmarks"], landmarks_first_pass=a["landmarks_first_pass"],
        names=[str(s) for s in a["expression_names"]],
        displacements=_displacements(a),
        w_eye=float(info["w_eye"]), w_eye_generic=float(info["w_eye_generic"]), view=np.asarray(info["view"]),
        up=np.asarray(info["up"]), complete_V=a.get("complete_V"), complete_F=a.get("complete_F"),
        complete_skin_faces=int(a.get("complete_n_skin", 0)), complete_part=a.get("complete_part"),
        complete_part_names=[str(x) for x in a.get("complete_part_names", [])],
        complete_displacements=a["complete_displacements"].astype(np.float64) if "complete_displacements" in a else None)


def chessboard(V, origin, axes, square: float) -> np.ndarray:
    """0/1 per vertex: a chessboard of ``square``-sized cells in the plane of ``axes`` (2, 3) through ``origin``."""
    uv = (np.asarray(V) - origin) @ np.asarray(axes).T / square
    return (np.floor(uv[:, 0]) + np.floor(uv[:, 1])) % 2


def _chessboards(rv: ResultView):
    """The same chessboard on the generic, the fitted generic (by vertex) and the target (by correspondence)."""
    on_generic = chessboard(rv.generic_V, rv.generic_landmarks.mean(axis=0), np.eye(3)[:2], 0.5 * rv.w_eye_generic)
    on_target = np.einsum("kc,kc->k", rv.corr_bary, on_generic[rv.generic_F[rv.corr_faces]])
    return on_generic, on_generic, on_target


def _register(ps, rv: ResultView):
    """Every structure of the window; returns them by name."""
    shift = np.cross(rv.up, rv.view) * 8.0 * rv.w_eye  # the generic stands beside the target
    g_frame = _generic_in_target_frame(rv)
    s = {}
    s["target"] = ps.register_surface_mesh("target", rv.target_V, rv.target_F, color=_SKIN, smooth_shade=True)
    s["landmarks"] = ps.register_point_cloud("landmarks", rv.landmarks, radius=0.004, color=(0.1, 0.4, 0.9))
    s["landmarks_first_pass"] = ps.register_point_cloud("landmarks (first pass)", rv.landmarks_first_pass,
                                                        radius=0.004, color=(0.9, 0.5, 0.1))
    s["fitted"] = ps.register_surface_mesh("fitted generic", rv.deformed_V, rv.generic_F, color=(0.6, 0.75, 0.9),
                                           smooth_shade=True, enabled=False)
    s["generic"] = ps.register_surface_mesh("generic", g_frame(rv.generic_V) - shift, rv.generic_F,
                                            color=(0.8, 0.8, 0.8), smooth_shade=True)
    s["generic_landmarks"] = ps.register_point_cloud("generic landmarks", g_frame(rv.generic_landmarks) - shift,
                                                     radius=0.004, color=(0.1, 0.4, 0.9))
    s["generic"].add_scalar_quantity("landmark patches", _patch_field(rv), cmap="rainbow", enabled=False)
    on_g, on_f, on_t = _chessboards(rv)
    s["generic"].add_scalar_quantity("chessboard", on_g, cmap="blues", enabled=False)
    s["fitted"].add_scalar_quantity("chessboard", on_f, cmap="blues", enabled=False)
    s["target"].add_scalar_quantity("chessboard", on_t, cmap="blues", enabled=False)
    if rv.complete_V is not None:  # beside the target on the other side: the skin, and the parts inside it
        k = rv.complete_skin_faces
        s["complete"] = ps.register_surface_mesh("complete head", rv.complete_V + shift, rv.complete_F[:k],
                                                 color=_SKIN, smooth_shade=True)
        inner, film = rv.complete_F[k:], np.zeros(len(rv.complete_F) - k, dtype=bool)
        if rv.complete_part is not None:  # the eyes' wet films and shadow meshes drawn apart (opaque, they hide the eyes)
            films = [i for i, name in enumerate(rv.complete_part_names) if "surfaces" in name]
            film = np.isin(_complete_parts(rv)[inner], films).all(axis=1)
        s["complete_interior"] = ps.register_surface_mesh("complete head: interior", rv.complete_V + shift,
                                                          inner[~film], color=_INTERIOR, smooth_shade=True)
        if rv.complete_part is not None:
            s["complete_interior"].add_color_quantity("part", _part_colours(rv), enabled=True)
        if film.any():
            s["complete_films"] = ps.register_surface_mesh("complete head: eye films and lashes", rv.complete_V + shift,
                                                           inner[film], color=(0.3, 0.3, 0.3), enabled=False)
    return s, g_frame, shift


#: The complete head's parts, coloured by what their name says they are (the rest grey).
_PART_COLOURS = (("teeth", (0.96, 0.94, 0.86)), ("eyeball", (0.97, 0.97, 0.97)), ("gums", (0.78, 0.38, 0.40)),
                 ("tongue", (0.78, 0.38, 0.40)), ("socket", (0.45, 0.16, 0.18)))


def _complete_parts(rv: ResultView) -> np.ndarray:
    """Each vertex of the complete head's part (index into ``complete_part_names``; -1: the skin)."""
    n = len(rv.complete_V) - len(rv.complete_part)
    return np.concatenate([np.full(n, -1), rv.complete_part])


def _part_colours(rv: ResultView) -> np.ndarray:
    """A colour per vertex of the complete head: the skin's, then each interior part's (:data:`_PART_COLOURS`)."""
    colours = np.tile(_SKIN, (len(rv.complete_V), 1))
    part = _complete_parts(rv)
    for k, name in enumerate(rv.complete_part_names):
        colours[part == k] = next((c for key, c in _PART_COLOURS if key in name), (0.35, 0.35, 0.35))
    return colours


def _move_complete(structures: dict, X) -> None:
    """The complete head's structures (skin, interior, eye films) moved to positions ``X``."""
    for name in ("complete", "complete_interior", "complete_films"):
        if name in structures:
            structures[name].update_vertex_positions(X)


def _generic_in_target_frame(rv: ResultView):
    """The similarity that puts the generic where the fitted generic is (for side-by-side views)."""
    from .geometry import fit_similarity

    sim = fit_similarity(rv.generic_V, rv.deformed_V)
    return sim.apply


def _residual(rv: ResultView, V) -> np.ndarray:
    import igl

    d, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(V), rv.target_V, rv.target_F)
    return np.sqrt(d) / rv.w_eye


def _look(ps, rv: ResultView, centre, distance=11.0):
    ps.look_at_dir(tuple(centre + rv.view * distance * rv.w_eye), tuple(centre), tuple(rv.up))


def _front_picture(ps, rv: ResultView, size: int):
    """The head as it is now, from the front at the renders' distance, as a (size, size) Pillow image."""
    from PIL import Image

    _look(ps, rv, rv.landmarks.mean(axis=0))
    rgb = np.asarray(ps.screenshot_to_buffer(False))[..., :3]
    return Image.fromarray(np.ascontiguousarray(rgb)).resize((size, size), Image.LANCZOS)


def playback(rv: ResultView, capture, head: bool = True, capture_fps: float | None = None, **prepare):
    """A :class:`facexfer.animation.Playback` of ``capture`` (a Capture or its file, read with
    ``capture_fps``; ``prepare`` as :meth:`Capture.prepared`) on the result's expressions."""
    from .animation import Playback, head_axes
    from .capture import Capture, read_capture

    cap = capture if isinstance(capture, Capture) else read_capture(capture, fps=capture_fps)
    return Playback(cap.prepared(**prepare), rv.names, head_axes(rv.view, rv.up), rv.landmarks.mean(axis=0), rv.w_eye,
                    head=head)


class _Window:
    """The interactive window's state and what each control does (the polyscope callback reads the gui)."""

    def __init__(self, ps, rv: ResultView, play=None):
        self.ps, self.rv = ps, rv
        self.structures, self.g_frame, self.shift = _register(ps, rv)
        self.step = len(rv.steps_V) - 1
        self.weights = np.zeros(len(rv.names))
        self.individual, self.generic = rv.target_V, rv.generic_V
        self.structures["fitted"].add_scalar_quantity("distance to target (w_eye)", _residual(rv, rv.deformed_V))
        self.play, self.time, self.playing, self._clock = play, 0.0, False, None

    def set_time(self, t: float) -> None:
        """Show the capture's frame at ``t`` seconds: its weights on the sliders, the head turned."""
        self.time = float(np.clip(t, 0.0, self.play.duration))
        w, M = self.play.at(self.time)
        self.set_weights(w)
        self.individual = self.play.pose(self.individual, M)
        self.structures["target"].update_vertex_positions(self.individual)

    def toggle(self) -> None:
        """Play or pause the capture (from the start again once it has ended)."""
        import time

        self.playing = not self.playing
        self._clock = time.perf_counter() if self.playing else None
        if self.playing and self.time >= self.play.duration:
            self.set_time(0.0)

    def tick(self) -> None:
        """Move the capture on by the wall-clock time since the last frame drawn, while playing."""
        import time

        if not self.playing:
            return
        now = time.perf_counter()
        t = self.time + now - self._clock
        self._clock = now
        self.set_time(t)
        if t >= self.play.duration:
            self.playing = False

    def set_step(self, k: int) -> None:
        """Show the fitted generic after annealing step ``k``, coloured by its distance to the target."""
        self.step = int(k)
        V = self.rv.steps_V[self.step]
        self.structures["fitted"].update_vertex_positions(V)
        self.structures["fitted"].add_scalar_quantity("distance to target (w_eye)", _residual(self.rv, V),
                                                      enabled=True)

    def set_weights(self, weights) -> None:
        """Mix the expressions with these weights, on the individual and on the generic beside it."""
        self.weights = np.asarray(weights, dtype=np.float64).copy()
        self.individual, self.generic = self.rv.mix(self.weights)
        self.structures["target"].update_vertex_positions(self.individual)
        self.structures["generic"].update_vertex_positions(self.g_frame(self.generic) - self.shift)
        if self.rv.complete_V is not None:
            _move_complete(self.structures, self.rv.mix_complete(self.weights) + self.shift)

    def reset(self) -> None:
        self.set_weights(np.zeros(len(self.rv.names)))

    def callback(self) -> None:
        import polyscope.imgui as gui

        changed, step = gui.SliderInt("fit step", self.step, 0, len(self.rv.steps_V) - 1)
        if changed:
            self.set_step(step)
        if gui.Button("reset expressions"):
            self.reset()
        if self.play is not None:
            if gui.Button("pause" if self.playing else "play"):
                self.toggle()
            gui.SameLine()
            changed, t = gui.SliderFloat("time (s)", self.time, 0.0, self.play.duration)
            if changed:
                self.playing = False
                self.set_time(t)
            self.tick()
        weights, moved = self.weights.copy(), False
        for k, name in enumerate(self.rv.names):
            c, weights[k] = gui.SliderFloat(name, float(weights[k]), 0.0, 1.0)
            moved |= c
        if moved:
            self.playing = False  # a slider moved by hand: the capture pauses, the head as it was
            self.set_weights(weights)


def show(result, backend: str | None = None, capture=None,
         **prepare):  # pragma: no cover - opens a window until closed
    """Open the viewer on a :class:`TransferResult` or a saved result folder; with ``capture`` (a
    :class:`~facexfer.capture.Capture` or its file, ``prepare`` as :meth:`Capture.prepared`), play and pause
    it and scrub a time slider."""
    import polyscope as ps

    from .render import no_layout_file

    rv = load(result) if not hasattr(result, "save") else _from_result(result)
    play = playback(rv, capture, **prepare) if capture is not None else None
    ps.set_use_prefs_file(False)  # no .polyscope.ini (window position) in the working folder either
    try:
        if ps.is_initialized():  # started already in this process (a notebook's pictures): its window is used
            pass
        elif backend:
            ps.set_allow_headless_backends(True)
            ps.init(backend)
        else:
            ps.init()
    except RuntimeError as exc:  # no display (an ssh session, a container): polyscope's first words, and the way out
        said = str(exc).replace("[polyscope]", "").replace("[EXCEPTION]", "").strip().split(".")[0]
        raise FacexferError(f"the viewer opens a window, and none could be opened ({said}); without a display, "
                            f"`facexfer render RESULT -o PICTURES` writes its views as PNGs") from None
    no_layout_file()
    ps.set_ground_plane_mode("none")
    window = _Window(ps, rv, play)
    ps.set_user_callback(window.callback)
    _look(ps, rv, rv.landmarks.mean(axis=0), 16.0)
    ps.show()


def _from_result(result) -> ResultView:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:  # with the complete head, where the generic has an interior
        result.save(Path(tmp) / "r", format="glb",
                    topology="both" if getattr(result.generic, "interior", None) is not None else "target")
        return load(Path(tmp) / "r")


#: The expressions :func:`render` pictures by default (those of them the result has).
RENDERED = ("jawOpen", "eyeBlink_L", "mouthSmile_L")


def render(folder, out, backend: str = "openGL3_egl", expressions=None) -> list:
    """Write every view of a saved result as a PNG into ``out`` (replaced atomically); returns the paths.

    ``expressions``: a name or names among the result's (as it was saved: ICT, ARKit or Live Link names),
    default :data:`RENDERED`, those the result has.
    """
    from ._files import atomic_folder, check_not_inside, check_output_folder
    from .render import chosen_expressions, init_headless

    check_not_inside(out, folder)
    check_output_folder(out)  # refused before the result is read and polyscope starts
    rv = load(folder)
    expressions = chosen_expressions(expressions, rv.names, RENDERED)
    ps = init_headless(backend)
    out = Path(out)
    written = []
    with atomic_folder(out) as tmp:
        ps.remove_all_structures()
        s, g_frame, shift = _register(ps, rv)
        centre = rv.landmarks.mean(axis=0)
        names = list(s)

        boards = dict(zip(("generic", "fitted", "target"), _chessboards(rv)))

        def only(*keep, quantity=None):
            for name in names:
                s[name].set_enabled(name in keep)
            for name in keep:
                if quantity:
                    s[name].add_scalar_quantity("chessboard", boards[name], cmap="blues", enabled=True)

        def shot(name, look_at, distance=11.0):
            _look(ps, rv, look_at, distance)
            ps.screenshot(str(tmp / f"{name}.png"), transparent_bg=False)
            written.append(out / f"{name}.png")

        only("generic", "generic_landmarks")
        s["generic"].add_scalar_quantity("landmark patches", _patch_field(rv), cmap="rainbow", enabled=True)
        shot("generic_landmarks_patches", centre - shift)
        only("target", "landmarks", "landmarks_first_pass")
        shot("target_landmarks_both_passes", centre)
        only("fitted")
        for k in sorted({0, len(rv.steps_V) // 2, len(rv.steps_V) - 1}):
            V = rv.steps_V[k]
            s["fitted"].update_vertex_positions(V)
            s["fitted"].add_scalar_quantity("distance to target (w_eye)", _residual(rv, V), enabled=True,
                                            vminmax=(0.0, 0.1))
            shot(f"fit_step_{k:02d}_residual", centre)
        s["fitted"].update_vertex_positions(rv.deformed_V)
        for name, look_at in (("generic", centre - shift), ("fitted", centre), ("target", centre)):
            only(name, quantity="chessboard")
            shot(f"chessboard_{name}", look_at)
        only("target", "generic")
        s["target"].remove_all_quantities()  # plain skin for the expressions
        s["generic"].remove_all_quantities()
        for name in expressions:
            w = np.array([1.0 if n == name else 0.0 for n in rv.names])
            ind, gen = rv.mix(w)
            s["target"].update_vertex_positions(ind)
            s["generic"].update_vertex_positions(g_frame(gen) - shift)
            shot(f"expression_{name}", centre - 0.5 * shift, distance=18.0)
        if rv.complete_V is not None:  # the complete head of a generic-topology result, in every expression
            only("complete", "complete_interior")
            for name in ["neutral"] + expressions:
                _move_complete(s, rv.mix_complete(np.array([1.0 if n == name else 0.0 for n in rv.names])) + shift)
                shot(f"complete_head_{name}", centre + shift)
            s["complete"].set_transparency(0.35)  # the parts inside, seen through the skin
            _move_complete(s, rv.complete_V + shift)
            ps.set_transparency_mode("simple")
            shot("complete_head_parts", centre + shift)
            ps.set_transparency_mode("none")
        ps.remove_all_structures()
    return written


def _patch_field(rv: ResultView) -> np.ndarray:
    patch = np.zeros(len(rv.generic_V))
    for k, idx in enumerate(rv.patches):
        patch[idx] = k + 1
    return patch


#: The most frames a capture's strip holds (each ``size`` pixels wide).
STRIP_MOST = 64


def render_capture(folder, capture, out, frames: int = 8, size: int = 320, backend: str = "openGL3_egl",
                   head: bool = True, **prepare) -> Path:
    """A capture played on a saved result, headless: a frame strip (``out`` ending in ``.png``: ``frames``
    frames evenly spaced in time, each captioned with its time) or a video (``.mp4``: a frame every 1/fps s
    at the capture's rate, through imageio-ffmpeg). ``prepare`` as :func:`playback`; written atomically.

    Raises
    ------
    FacexferError
        ``out`` is neither .png nor .mp4, or what writes it (Pillow, imageio-ffmpeg) is not installed.
    """
    from ._files import as_path, atomic_path, check_not_inside, check_output_file
    from .render import init_headless

    out = check_output_file(as_path(out, "the picture or video"))
    check_not_inside(out, folder)
    kind = out.suffix.lower()
    if kind not in (".png", ".mp4"):
        raise FacexferError(f"{out}: expected a .png (a frame strip) or a .mp4 (a video)")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise FacexferError(f"frames must be a positive whole number; got {frames!r}")
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise FacexferError("pictures of a capture are composed with Pillow: pip install pillow") from None
    if kind == ".mp4":
        try:
            import imageio_ffmpeg
        except ImportError:
            raise FacexferError("an MP4 is written through imageio-ffmpeg: pip install 'facexfer[video]' "
                                "(or write a .png frame strip)") from None
    if kind == ".png" and frames > STRIP_MOST:
        raise FacexferError(f"frames {frames}: a strip holds at most {STRIP_MOST} ({frames} would make a picture "
                            f"{frames * size} pixels wide); every frame of a capture is an .mp4")
    rv = load(folder)
    play = playback(rv, capture, head=head, **prepare)
    if kind == ".png" and frames > len(play.capture.times):
        raise FacexferError(f"frames {frames}: the capture has {len(play.capture.times)}; a strip shows at most "
                            f"those")
    rate = play.capture.fps if play.capture.fps > 0 else 30.0
    # a strip: evenly spaced in time; a video: every 1/rate s, so it plays at the capture's speed across
    # dropped frames and uneven timestamps
    times = (np.linspace(0.0, play.duration, frames) if kind == ".png" else
             np.arange(0.0, play.duration + 0.5 / rate, 1.0 / rate))
    ps = init_headless(backend)
    ps.remove_all_structures()
    mesh = ps.register_surface_mesh("individual", rv.target_V, rv.target_F, color=_SKIN, smooth_shade=True)

    def picture(t):
        w, M = play.at(t)
        mesh.update_vertex_positions(play.pose(rv.mix(w)[0], M))
        return _front_picture(ps, rv, size)

    try:
        with atomic_path(out) as tmp:
            if kind == ".png":
                strip = Image.new("RGB", (size * frames, size + 22), "white")
                draw = ImageDraw.Draw(strip)
                for i, t in enumerate(times):
                    strip.paste(picture(t), (i * size, 0))
                    draw.text((i * size + 6, size + 5), f"{t:.2f} s", fill="black")
                strip.save(tmp)
            else:
                side = size - size % 2  # H.264 wants even sides
                writer = imageio_ffmpeg.write_frames(str(tmp), (side, side), fps=rate, macro_block_size=1,
                                                     quality=7)
                writer.send(None)
                for t in times:
                    writer.send(np.ascontiguousarray(np.asarray(picture(t).resize((side, side)))))
                writer.close()
    finally:
        ps.remove_all_structures()
    return out
