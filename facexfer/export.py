"""Other engines' formats, through Blender's own importers and exporters (``bpy``, the ``blender`` extra).

FBX (Unity, Unreal, Maya, Character Creator) is written by Blender's FBX exporter from the result's glTF, as
a user would do it in Blender: import ``expressions.glb``, export FBX with its shape keys as blend shapes.
Blender runs in a process of its own (``bpy`` is a whole Blender and keeps state), so a failure there
cannot take the caller down.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ._files import as_path, atomic_path, check_output_file
from .errors import FacexferError

__all__ = ["export_fbx"]

_SCRIPT = r"""
import json, math, os, sys
import bpy
source, target, name, work, fps = sys.argv[1:6]
bpy.ops.wm.read_factory_settings(use_empty=True)
fps = float(fps)
if fps > 0:
    # the importer puts the glTF's keyframe seconds on the scene's frames (at fps * fps_base, the exporter reads
    # them back at fps / fps_base): a whole rate and fps_base 1 keep every key at its time; a rate such as
    # 29.97 is baked at the nearest whole one
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), 1.0
bpy.ops.import_scene.gltf(filepath=source)
# the importer draws a skin's bones with a mesh of its own (an icosphere): not the head's, not exported
shapes = {b.custom_shape for o in bpy.context.scene.objects if o.type == "ARMATURE" for b in o.pose.bones
          if b.custom_shape is not None}
for o in shapes:
    bpy.data.objects.remove(o, do_unlink=True)
# the glTF's images are packed without a file name; FBX's exporter tells its textures apart by their files
# (one file name for all: every material showed the first image), so each is given a file of its own
used = set()
for image in bpy.data.images:
    if image.packed_file is not None and not image.filepath:
        ext = ".jpg" if image.file_format == "JPEG" else ".png"
        stem = bpy.path.clean_name(image.name) or "image"
        file = stem + ext
        while file in used:
            file = f"{stem}_{len(used)}{ext}"
        used.add(file)
        with open(os.path.join(work, file), "wb") as f:
            f.write(image.packed_file.data)
        image.filepath = os.path.join(work, file)
meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
keys = [k.name for o in meshes if o.data.shape_keys for k in o.data.shape_keys.key_blocks]
# FBX's shape keys as blend shapes; the mesh in its glTF frame, scaled as the importing engine expects
# written under the FBX's own name: the exporter names the textures' folder after it
written = os.path.join(work, name)
frames = None
ends = [a.frame_range for a in bpy.data.actions]
if fps > 0 and ends:  # an animation (facexfer animate): baked at every frame of the scene's rate
    # from the frame at or before the first key to the one at or after the last: the whole take is baked
    first, last = math.floor(min(e[0] for e in ends) + 1e-6), math.ceil(max(e[1] for e in ends) - 1e-6)
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = first, last
    frames = last - first + 1
fps = fps if ends else 0.0
bpy.ops.export_scene.fbx(filepath=written, use_selection=False, object_types={"MESH", "ARMATURE", "EMPTY"},
                         use_mesh_modifiers=False, bake_anim=fps > 0, bake_anim_use_all_actions=False,
                         bake_anim_use_nla_strips=False, bake_anim_step=1.0, bake_anim_simplify_factor=0.0,
                         path_mode="COPY", embed_textures=True, add_leaf_bones=False)
os.replace(written, target)
print("FACEXFER-JSON " + json.dumps({"meshes": len(meshes), "shape_keys": keys, "frames": frames}), flush=True)
os._exit(0)  # bpy 4.2 can crash tearing itself down at exit, after the work is done
"""


def _bpy_missing() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("bpy") is None
    except (ImportError, ValueError):
        return True


def _blender_env(work: str) -> dict:
    """The environment for Blender's process: its session folder (blender_XXXXXX) in ``work``. Blender
    removes that folder only as it shuts down, which the script skips, so in the system's temporary folder
    every export left one behind."""
    return dict(os.environ, TMPDIR=work, TEMP=work, TMP=work)


def export_fbx(result, path, timeout: float = 600.0) -> dict:
    """Write a result's expressions as an FBX with one blend shape per expression, through Blender.

    Parameters
    ----------
    result : str or path-like
        A folder written by :meth:`facexfer.TransferResult.save` (its ``expressions.glb`` is read), or a
        ``.glb``; one that :func:`facexfer.animate` wrote has its performance (the blend shapes' weights, the
        head's turn) baked into the FBX at every frame of its own rate.
    path : str or path-like
        The ``.fbx`` to write (atomically); textures are embedded.
    timeout : float
        Seconds Blender may take.

    Returns
    -------
    dict
        ``meshes`` (how many mesh objects) and ``shape_keys`` (their names, the basis first) as Blender saw
        them; ``frames`` and ``fps``, the animation baked (None without one) at the nearest whole frame rate to
        the take's (29.97 is baked at 30, each key at its own time).

    Raises
    ------
    FacexferError
        ``bpy`` is not installed (``pip install facexfer[blender]``), the source is not a result, or
        Blender failed (its last words quoted).
    """
    source = as_path(result, "the result")
    glb = source / "expressions.glb" if source.is_dir() else source
    if not glb.is_file() or glb.suffix.lower() != ".glb":
        raise FacexferError(f"{source}: not a facexfer result (expected a folder that `facexfer transfer` wrote, "
                            f"with expressions.glb, or a .glb)")
    path = check_output_file(as_path(path, "the FBX file"))
    if path.suffix.lower() != ".fbx":
        raise FacexferError(f"{path}: expected a path ending in .fbx")
    if _bpy_missing():
        raise FacexferError("FBX is written by Blender's exporter, and Blender as a Python module is not "
                            "installed: pip install 'facexfer[blender]' (bpy, Python 3.11)")
    fps = _animation_rate(glb)
    with atomic_path(path) as tmp, tempfile.TemporaryDirectory(prefix=f".{path.name}.", suffix=".tmp",
                                                                dir=path.parent) as work:
        # Blender writes there, under the FBX's own name (its exporter names the textures' folder after it), with
        # the glTF's images as files
        try:
            done = subprocess.run([sys.executable, "-c", _SCRIPT, str(glb.resolve()), str(tmp), path.name, work,
                                   repr(fps or 0.0)],
                                  capture_output=True, text=True, timeout=timeout, env=_blender_env(work))
        except subprocess.TimeoutExpired:
            raise FacexferError(f"{path}: Blender did not finish the FBX within {timeout:.0f} s") from None
        line = next((ln for ln in done.stdout.splitlines() if ln.startswith("FACEXFER-JSON ")), None)
        if done.returncode != 0 or line is None or tmp.stat().st_size == 0:
            said = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise FacexferError(f"{path}: Blender could not write the FBX from {glb} ({said})")
    got = json.loads(line[len("FACEXFER-JSON "):])
    got["fps"] = max(1, round(fps)) if fps and got["frames"] else None  # the whole rate it is baked at
    return got


def _animation_rate(glb: Path) -> float | None:
    """The frame rate of a ``.glb``'s first animation (as ``facexfer animate`` says it, else from its keys' median
    spacing), or None."""
    from .animation import read_animation
    from .gltf import glb_document

    try:
        data = glb.read_bytes()
    except OSError as exc:
        raise FacexferError(f"{glb}: cannot be read ({exc.strerror or exc})") from None
    doc = glb_document(data, glb)  # a file that is not a glTF binary is refused here, by name
    animations = doc.get("animations") or []
    if not animations:
        return None
    # facexfer animate's (the last it added, after an avatar's own), else the first
    ours = [k for k, a in enumerate(animations) if "facexfer" in (a.get("extras") or {})]
    index = ours[-1] if ours else 0
    said = (animations[index].get("extras") or {}).get("facexfer", {}).get("fps")
    if isinstance(said, (int, float)) and said > 0:
        return float(said)
    times = read_animation(glb, index)["times"]
    if times is None or len(times) < 2:
        return None
    return float(1.0 / np.median(np.diff(times)))
