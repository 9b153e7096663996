"""A recorded performance played on the individual: a .glb with one animation of its morph-target weights.

The capture's ARKit shapes drive the result's expressions under whichever names the result was written
with (ICT ``eyeBlink_L``, ARKit ``eyeBlinkLeft``, Live Link ``EyeBlinkLeft``). ARKit's ``browInnerUp`` and
``cheekPuff`` drive both ICT halves where the result has only the halves (ARKit's shape is their sum). Weights
are clamped to [0, 1] and sampled at the capture's frames (linear between them), so a dropped frame is
bridged, not invented.

The head's rotation (Live Link's ``HeadYaw``/``HeadPitch``/``HeadRoll``, radians) turns the whole file's scene
about a pivot :data:`PIVOT` ``w_eye`` behind and below the landmarks' centre (about where the skull sits on
the neck), right-handed about the head's own axes: yaw about its up (a positive yaw turns the face to its
left), then pitch about its left-right axis (positive: chin down), then roll about its forward axis
(positive: tilts to its right). Eye rotations need eyeballs, which a result in the individual's own topology
does not have: they are reported as unused.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .capture import Capture, read_capture
from .errors import FacexferError
from .names import ARKIT, arkit_name

__all__ = ["animate", "Animation", "read_animation", "drivers", "PIVOT", "head_rotations", "head_axes", "Playback",
           "pivot_of", "frame_weights"]

#: The head turns about a point this far from the landmarks' centre, in w_eye: behind (along the view) and
#: below (along up); on an adult (w_eye 29 mm) 87 mm behind and 58 mm below, near the top of the neck.
PIVOT = (3.0, 2.0)


def _direct(name: str) -> str | None:
    """The ARKit shape a result's shape is, under any of the three spellings, or None."""
    for a in (name, name[:1].lower() + name[1:]):
        if a in ARKIT:
            return a
    return arkit_name(name)


def drivers(target_names) -> dict:
    """Which capture shape drives each of a result's shapes: result name -> ARKit name (None: nothing).

    A half (``browInnerUp_L``) is driven by its whole ARKit shape only where the result does not have that
    shape itself (a result written with ARKit names has ``browInnerUp``, the sum, and keeps the halves).
    """
    names = list(target_names)
    direct = {n: _direct(n) for n in names}
    whole = {a for a in direct.values() if a}
    out = {}
    for n in names:
        a = direct[n]
        if a is None and n[-2:] in ("_L", "_R") and n[:-2] in ARKIT and n[:-2] not in whole:
            a = n[:-2]
        out[n] = a
    return out


@dataclass
class Animation:
    """What :func:`animate` wrote and what it could not use.

    Attributes
    ----------
    path : Path
        The ``.glb``.
    frames : int
    duration, fps : float
        Seconds, and the frame rate of the keyframes.
    driven : dict of str -> str
        Each of the result's shapes the capture drives, and by which ARKit shape.
    missing : list of str
        The capture's shapes the result has no shape for (``tongueOut`` on an ICT result).
    not_driven : list of str
        The result's shapes no capture shape drives (they keep the file's rest weight: 0, but for a target
        glTF's own morph targets, which keep theirs).
    unknown : list of str
        The capture's columns that are neither ARKit shapes nor rotations.
    unused : list of str
        Rotations the capture has that the result cannot show, each with why.
    clamped : int
        Weights outside [0, 1] clamped (frames times shapes).
    dropped : int
        Frames missing from the recording (bridged by the interpolation between their neighbours).
    head : bool
        The head turns with the capture's head rotation.
    notes : list of str
        What was done to the capture (rest frame, smoothing, resampling, range).
    """

    path: Path
    frames: int
    duration: float
    fps: float
    driven: dict
    missing: list = field(default_factory=list)
    not_driven: list = field(default_factory=list)
    unknown: list = field(default_factory=list)
    unused: list = field(default_factory=list)
    clamped: int = 0
    dropped: int = 0
    head: bool = False
    notes: list = field(default_factory=list)

    def summary(self) -> str:
        """One line for the command's output: what plays, and each thing not used."""
        parts = [f"{self.frames} frame{'' if self.frames == 1 else 's'}, {self.duration:.2f} s at {self.fps:g} fps, "
                 f"{len(self.driven)} shape{'' if len(self.driven) == 1 else 's'} driven"
                 + (", head rotation" if self.head else "")]
        if self.missing:
            parts.append(f"not in the result: {', '.join(self.missing)}")
        if self.not_driven:
            parts.append(f"not driven (kept at their rest weight): {', '.join(self.not_driven)}")
        if self.unknown:
            parts.append(f"unknown capture columns, not used: {', '.join(self.unknown)}")
        parts += self.unused
        if self.clamped:
            parts.append(f"{self.clamped} weights clamped to [0, 1]")
        if self.dropped:
            parts.append(f"{self.dropped} dropped frames bridged")
        parts += self.notes  # what was done to the capture: a guessed rate, frames skipped, smoothing, a cut
        return "; ".join(parts)


def head_rotations(angles: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation matrices (k, 3, 3) in the result's frame for (k, 3) yaw, pitch, roll about the head's axes.

    ``R`` (3, 3) takes the generic's axes (x the face's left, y up, z forward) into the result's frame; the
    rotation is yaw about up, then pitch about left, then roll about forward (intrinsic), carried by ``R``.
    """
    a = np.asarray(angles, dtype=np.float64)

    def axis(i, t):
        c, s = np.cos(t), np.sin(t)
        m = np.zeros((len(t), 3, 3))
        j, k = [(1, 2), (2, 0), (0, 1)][i]
        m[:, i, i] = 1.0
        m[:, j, j], m[:, j, k], m[:, k, j], m[:, k, k] = c, -s, s, c
        return m

    local = axis(1, a[:, 0]) @ axis(0, a[:, 1]) @ axis(2, a[:, 2])
    return R @ local @ R.T


def _quaternions(M: np.ndarray) -> np.ndarray:
    """(k, 4) unit quaternions (x, y, z, w), glTF's order, of rotation matrices (k, 3, 3), sign-continuous."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(M).as_quat()
    for i in range(1, len(q)):  # the shorter way between neighbours: no flip in the interpolation
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def _source(result):
    """(glb bytes, landmarks.json info, where) of a TransferResult or a saved result folder."""
    from ._files import as_path

    if hasattr(result, "save") and hasattr(result, "expressions"):
        with tempfile.TemporaryDirectory(prefix="facexfer-animate-") as tmp:
            folder = result.save(Path(tmp) / "result", format="glb")
            return (folder / "expressions.glb").read_bytes(), json.loads((folder / "landmarks.json").read_text()), \
                "the result"
    folder = as_path(result, "the result")
    glb, info = folder / "expressions.glb", folder / "landmarks.json"
    if not folder.is_dir() or not glb.is_file() or not info.is_file():
        raise FacexferError(f"{folder}: not a facexfer result (expected a folder that `facexfer transfer` wrote, "
                            f"with expressions.glb and landmarks.json)")
    try:
        data, got = glb.read_bytes(), json.loads(info.read_text())
    except (OSError, ValueError) as exc:
        raise FacexferError(f"{folder}: a damaged facexfer result ({type(exc).__name__}: {exc}); write it again "
                            f"with `facexfer transfer`") from None
    from .gltf import _container_problem

    problem = _container_problem(data) or (None if data[:4] == b"glTF" else "not a glTF binary")
    if problem:  # a file cut short would be copied into an animation that no viewer loads
        raise FacexferError(f"{glb}: a damaged facexfer result ({problem}); write it again with `facexfer transfer`")
    return data, got, str(folder)


def head_axes(view, up) -> np.ndarray:
    """The generic's axes (x the face's left, y up, z forward) in a result's frame, (3, 3) by column, from
    its view and up directions (as ``landmarks.json`` holds them)."""
    view, up = np.asarray(view, dtype=float), np.asarray(up, dtype=float)
    left = np.cross(up, view)
    return np.column_stack([left / np.linalg.norm(left), up / np.linalg.norm(up), view / np.linalg.norm(view)])


def _frame_of(info: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """The result's head frame: R (generic axes into the result's), the landmarks' centre, w_eye."""
    return (head_axes(info["view"], info["up"]), np.asarray(info["landmarks"]["positions"], dtype=float).mean(axis=0),
            float(info["w_eye"]))


def animate(result, capture, path, neutral_frame: int | None = None, smooth: int | None = None,
            fps: float | None = None, start: float | None = None, end: float | None = None,
            capture_fps: float | None = None, head: bool = True, name: str | None = None,
            progress=False) -> Animation:
    """Write the individual playing a recorded performance as a ``.glb`` with one animation.

    Parameters
    ----------
    result : TransferResult or str or path-like
        A result, or a folder that ``facexfer transfer`` wrote (its ``expressions.glb``, in either of its
        forms: facexfer's own, or the target's own glTF with the expressions added, is what plays).
    capture : Capture or str or path-like
        A :class:`~facexfer.capture.Capture` or a file :func:`~facexfer.capture.read_capture` reads.
    path : str or path-like
        The ``.glb`` to write (atomically).
    neutral_frame, smooth, fps, start, end
        As :meth:`Capture.prepared`: a rest frame subtracted, a Savitzky-Golay window (frames), a resampling
        rate, a time range in seconds.
    capture_fps : float, optional
        The rate a Live Link Face timecode counts in, where it cannot be inferred.
    head : bool
        Turn the head with the capture's head rotation, where it has one.
    name : str, optional
        The animation's name (default: the capture file's stem).
    progress : bool or Progress

    Returns
    -------
    Animation
    """
    from ._files import as_path, atomic_path, check_output_file
    from .gltf import _Buffer, _pack_glb, _unpack_glb
    from .progress import as_progress

    prog = as_progress(progress)
    path = check_output_file(as_path(path, "the animation file"))
    if path.suffix.lower() != ".glb":
        raise FacexferError(f"{path}: expected a path ending in .glb")
    if not (hasattr(result, "save") and hasattr(result, "expressions")):
        src = as_path(result, "the result")
        if path.resolve() in ((src / "expressions.glb").resolve(), (src / "expressions.vrm").resolve()):
            raise FacexferError(f"{path}: is the result's own {path.name}, which the animation is made from; give "
                                f"another path")
    if isinstance(capture, Capture) and capture_fps is not None:
        raise FacexferError("capture_fps is the rate a capture file's timecode counts in, for reading it; this "
                            "capture is read already (read_capture(path, fps=...) gives its rate)")
    with prog.stage("reading the capture"):
        cap = capture if isinstance(capture, Capture) else read_capture(capture, fps=capture_fps)
        cap = cap.prepared(neutral_frame=neutral_frame, smooth=smooth, fps=fps, start=start, end=end)
    data, info, where = _source(result)
    doc, binary, _ = _unpack_glb(data)
    binary = binary or b""
    buf = _Buffer(doc.setdefault("bufferViews", []), doc.setdefault("accessors", []), len(binary) + (-len(binary) % 4))
    k = len(cap.times)
    stored = cap.times.astype(np.float32)
    if (np.diff(stored) <= 0).any():  # glTF's keyframe times are float32 and must increase
        i = int(np.flatnonzero(np.diff(stored) <= 0)[0])
        raise FacexferError(f"{cap.source}: frames at {cap.times[i]:.9g} and {cap.times[i + 1]:.9g} s are too close to "
                            f"be told apart as glTF keyframe times (float32); resample it (fps)")
    times = buf.accessor(stored[:, None], "SCALAR", minmax=True)
    samplers, channels, driven, clamped, shapes = [], [], {}, {}, []
    for node_index, node in enumerate(doc.get("nodes", [])):
        mesh = doc["meshes"][node["mesh"]] if "mesh" in node else None
        if mesh is None or not mesh["primitives"][0].get("targets"):
            continue
        names = _target_names(mesh)
        if not names:
            continue
        count = len(mesh["primitives"][0]["targets"])  # the weights a keyframe holds: one per target
        default = np.zeros(count)
        default[:len(mesh.get("weights", []))] = mesh.get("weights", [])[:count]
        W = np.tile(default, (k, 1))  # a target nothing drives keeps the mesh's own weight (0 in facexfer's)
        named = names[:count]
        W[:, :len(named)], got = frame_weights(cap, named, rest=default[:len(named)])
        driven.update(got)
        for a in set(got.values()):
            w = cap.weight(a)
            clamped[a] = int(np.count_nonzero((w < 0) | (w > 1)))
        shapes += names
        samplers.append({"input": times, "output": buf.accessor(W.astype(np.float32).reshape(-1, 1), "SCALAR"),
                         "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node_index, "path": "weights"}})
    if not channels:
        raise FacexferError(f"{where}: its glTF has no mesh with named morph targets to animate")
    used = set(driven.values())
    unused = []
    turned = head and "head" in cap.rotations
    scenes = doc.get("scenes") or []
    scene = scenes[doc.get("scene", 0)] if scenes else None
    if turned and (scene is None or any(set(scene["nodes"]) & set(other.get("nodes", []))
                                        for other in scenes if other is not scene)):
        turned = False  # the turn is a parent of the scene's roots; roots another scene shares cannot have one
        unused.append("head rotation not used: the glTF's scene is missing, or shares its nodes with another scene")
    if not driven and not turned:  # an animation that moves nothing is not what was asked for
        raise FacexferError(f"{cap.source}: none of the capture's shapes ({', '.join(cap.names + cap.unknown) or 'none'})"
                            f" is one of the result's ({', '.join(dict.fromkeys(shapes))}); expected ARKit names "
                            f"(eyeBlinkLeft, EyeBlinkLeft) on a result with ICT, ARKit or Live Link names")
    if turned:
        R, centre, w_eye = _frame_of(info)
        scale = float(doc.get("asset", {}).get("extras", {}).get("facexfer", {}).get("metres_per_unit", 1.0))
        pivot = pivot_of(centre, R, w_eye) * scale
        q = _quaternions(head_rotations(cap.rotations["head"], R))
        nodes = doc["nodes"]
        # the turn is in the result's frame: inside the node that stands a head of another up axis upright
        roots = scene["nodes"]
        holder = nodes[roots[0]] if len(roots) == 1 and nodes[roots[0]].get("extras", {}).get("facexfer") == "upright" \
            else None
        inner = holder["children"] if holder is not None else roots
        nodes.append({"name": "facexfer_head", "translation": pivot.tolist(), "children": [len(nodes) + 1]})
        nodes.append({"name": "facexfer_head_pivot", "translation": (-pivot).tolist(), "children": inner})
        if holder is not None:
            holder["children"] = [len(nodes) - 2]
        else:
            scene["nodes"] = [len(nodes) - 2]
        samplers.append({"input": times, "output": buf.accessor(q.astype(np.float32), "VEC4"),
                         "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": len(nodes) - 2, "path": "rotation"}})
    elif "head" in cap.rotations and not head:
        unused.append("head rotation not used, as asked (--no-head, head=False)")
    eyes = [eye.replace("_", " ") for eye in ("left_eye", "right_eye") if eye in cap.rotations]
    if eyes:  # the eyes turn by the eyeLook shapes, which the capture drives too; not by a second, separate turn
        unused.append(f"{' and '.join(eyes)} rotation{'s' if len(eyes) > 1 else ''} not used: the eyes turn with "
                      f"the capture's eyeLook shapes")
    anim_name = name or Path(cap.source).stem
    rate = cap.fps if fps is None else float(fps)
    # the frame rate, for a tool that bakes it (facexfer export: the FBX's frames); the times may be uneven
    doc.setdefault("animations", []).append({"name": anim_name, "samplers": samplers, "channels": channels,
                                             "extras": {"facexfer": {"fps": rate}}})
    if doc.get("buffers"):
        doc["buffers"][0]["byteLength"] = buf.offset  # the BIN chunk's buffer; its other keys kept
    else:
        doc["buffers"] = [{"byteLength": buf.offset}]
    blob = binary + b"\x00" * (-len(binary) % 4) + b"".join(buf.blobs)
    with prog.stage(f"writing {path.name} ({k} frames)"), atomic_path(path) as tmp:
        tmp.write_bytes(_pack_glb(doc, blob))
    missing = [a for a in cap.names if a not in used]
    report = Animation(path, k, cap.duration, rate, driven, missing,
                       [n for n in dict.fromkeys(shapes) if n not in driven], list(cap.unknown), unused,
                       sum(clamped.values()), cap.dropped, bool(turned), list(cap.notes))
    return report


def _target_names(mesh: dict) -> list | None:
    """A glTF mesh's morph target names, where the file gives them (the mesh's extras, else its first
    primitive's: where Blender, three.js and others look)."""
    return mesh.get("extras", {}).get("targetNames") or mesh["primitives"][0].get("extras", {}).get("targetNames")


def read_animation(path, index: int = 0) -> dict:
    """An animation of a ``.glb``: ``times`` (k,), ``weights`` {node name: {shape: (k,)}} and ``rotation``
    {node name: (k, 4) quaternions x, y, z, w}, as the file stores them (for checking what plays).

    Raises
    ------
    FacexferError
        The file cannot be read, is not a glTF binary, has no animation ``index``, or its animation is not
        one of morph-target weights and rotations with named targets.
    """
    import struct

    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FacexferError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        return _read_animation(data, path, index)
    except FacexferError:
        raise
    except (struct.error, ValueError, KeyError, IndexError, TypeError) as exc:
        raise FacexferError(f"{path}: not a glTF binary with a readable animation {index} ({type(exc).__name__}: "
                            f"{exc})") from None


def _read_animation(data: bytes, path, index: int) -> dict:
    from .gltf import _parse_glb, _unpack_glb

    parsed = _parse_glb(data, path)
    doc = parsed["json"]
    anims = doc.get("animations", [])
    if not 0 <= index < len(anims):
        raise FacexferError(f"{path}: has {len(anims)} animations; no animation {index}")
    _, binary, _ = _unpack_glb(data)

    def scalars(i):
        from .gltf import _DTYPE, _WIDTH

        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        width = _WIDTH[acc["type"]]
        arr = np.frombuffer(binary, dtype=_DTYPE[acc["componentType"]], count=acc["count"] * width,
                            offset=view.get("byteOffset", 0) + acc.get("byteOffset", 0))
        return arr.reshape(acc["count"], width) if width > 1 else arr

    anim = anims[index]
    out = {"name": anim.get("name"), "times": None, "weights": {}, "rotation": {}}
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        t = scalars(s["input"]).astype(np.float64)
        out["times"] = t if out["times"] is None else out["times"]
        node = doc["nodes"][ch["target"]["node"]]
        label = node.get("name", str(ch["target"]["node"]))
        if ch["target"]["path"] == "weights":
            mesh = doc["meshes"][node["mesh"]]
            names = _target_names(mesh)
            W = scalars(s["output"]).reshape(len(t), len(mesh["primitives"][0]["targets"])).astype(np.float64)
            out["weights"][label] = {n: W[:, j] for j, n in enumerate(names)}
        elif ch["target"]["path"] == "rotation":
            out["rotation"][label] = scalars(s["output"]).astype(np.float64)
    return out


def frame_weights(capture: Capture, names, rest=None) -> tuple[np.ndarray, dict]:
    """(k, len(names)) clamped weights of a result's shapes ``names`` per frame of ``capture`` (by position: a
    file may name two targets alike), ``rest`` (default 0) where nothing drives one, and which capture shape
    drives each."""
    W = np.tile(np.zeros(len(names)) if rest is None else np.asarray(rest, dtype=float), (len(capture.times), 1))
    driven, by = {}, drivers(names)
    for j, n in enumerate(names):
        a = by[n]
        if a is not None and a in capture.names:
            W[:, j] = np.clip(capture.weight(a), 0.0, 1.0)
            driven[n] = a
    return W, driven


def pivot_of(centre: np.ndarray, R: np.ndarray, w_eye: float) -> np.ndarray:
    """The head's rotation centre in the result's frame, from the landmarks' ``centre`` (see :data:`PIVOT`)."""
    return np.asarray(centre) - PIVOT[0] * w_eye * R[:, 2] - PIVOT[1] * w_eye * R[:, 1]



class Playback:
    """A capture sampled for a result's shapes at any time, as the ``.glb`` plays it: linear between frames,
    weights clamped to [0, 1], the head turned about :func:`pivot_of` (for the viewer and the renders).

    Parameters
    ----------
    capture : Capture
        Prepared (:meth:`Capture.prepared`) as it should play.
    names : list of str
        The result's shapes, in the order of the weights :meth:`at` returns.
    R : (3, 3) ndarray
        The generic's axes in the result's frame (see :func:`head_rotations`).
    centre : (3,) ndarray
        The landmarks' centre.
    w_eye : float
    head : bool
        Turn the head where the capture has a head rotation.
    """

    def __init__(self, capture: Capture, names, R, centre, w_eye: float, head: bool = True):
        self.capture = capture
        self.weights, self.driven = frame_weights(capture, list(names))
        self.times = capture.times
        self.pivot = pivot_of(centre, R, w_eye)
        self.rotations = head_rotations(capture.rotations["head"], R) if head and "head" in capture.rotations else None

    @property
    def duration(self) -> float:
        return self.capture.duration

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """(weights (E,), head rotation (3, 3) or None) at ``t`` seconds (held before the first frame and
        after the last)."""
        t = float(np.clip(t, self.times[0], self.times[-1]))
        i = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1))
        j = min(i + 1, len(self.times) - 1)
        u = 0.0 if j == i else (t - self.times[i]) / (self.times[j] - self.times[i])
        w = (1 - u) * self.weights[i] + u * self.weights[j]
        if self.rotations is None:
            return w, None
        q = _quaternions(self.rotations[[i, j]])  # as glTF interpolates rotations: along the arc (slerp)
        from scipy.spatial.transform import Rotation, Slerp

        M = Slerp([0.0, 1.0], Rotation.from_quat(q))([u]).as_matrix()[0]
        return w, M

    def pose(self, V: np.ndarray, M: np.ndarray | None) -> np.ndarray:
        """Vertices ``V`` (n, 3) turned by head rotation ``M`` about the pivot."""
        return V if M is None else (V - self.pivot) @ M.T + self.pivot
