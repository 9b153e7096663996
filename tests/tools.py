"""The real tools users load facexfer's files in, driven from the tests: the Khronos glTF validator (npm),
three.js in headless Chromium (Debian's package), and Blender (the ``bpy`` wheel).

``./run.sh test`` installs them. Without one, its tests are skipped locally and fail on CI (``CI`` set).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

JS = Path(__file__).resolve().parent / "js"


def require(ok: bool, what: str) -> None:
    if ok:
        return
    message = f"{what} is not installed here (./run.sh test installs it)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def validate_glb(*paths) -> list[dict]:
    """The Khronos glTF validator's report (numErrors, numWarnings, messages ...) for each file."""
    require(shutil.which("node") is not None and (JS / "node_modules" / "gltf-validator").is_dir(),
            "the Khronos glTF validator (node and tests/js/node_modules)")
    out = subprocess.run(["node", str(JS / "validate.mjs"), *map(str, paths)], capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout)


def assert_valid_glb(*paths) -> None:
    """0 errors and 0 warnings from the Khronos validator on every file."""
    for report in validate_glb(*paths):
        assert report["numErrors"] == 0 and report["numWarnings"] == 0, (report["path"], report["messages"][:5])


def chromium() -> str | None:
    return next((p for p in ("/usr/bin/chromium", shutil.which("chromium") or "") if p and Path(p).exists()), None)


def three_view(glb: Path, target: str | None = None, view=(0.0, 0.0, 1.0), timeout: float = 120.0,
               times=None) -> dict:
    """Load ``glb`` with three.js's GLTFLoader in headless Chromium, render it at rest and with morph target
    ``target`` at 1; returns the morph target names, whether a texture and uvs are used, and the pictures
    (``rest``, ``target``) as (256, 256, 3) uint8 arrays. ``times``: also play its first animation with an
    AnimationMixer and picture it at each (``t=1.0`` ...); ``at`` holds the morph weights there,
    ``animations`` each clip's name, duration and tracks."""
    from PIL import Image

    browser = chromium()
    require(browser is not None and (JS / "node_modules" / "three").is_dir(),
            "headless Chromium (Debian's chromium) and three.js (tests/js/node_modules)")
    got = {}
    done = threading.Event()
    with tempfile.TemporaryDirectory(prefix="facexfer-three-") as tmp:
        root = Path(tmp)
        os.symlink(JS / "node_modules", root / "node_modules")
        shutil.copy(JS / "view.html", root / "view.html")
        shutil.copy(glb, root / "model.glb")

        class Handler(SimpleHTTPRequestHandler):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, directory=str(root), **kwargs)

            def log_message(self, *args):
                pass

            def do_POST(self):
                got.update(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
                self.send_response(204)
                self.end_headers()
                done.set()

        server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        query = f"file=model.glb&view={','.join(map(str, view))}" + (f"&target={target}" if target else "") \
            + (f"&times={','.join(map(str, times))}" if times else "")
        url = f"http://127.0.0.1:{server.server_address[1]}/view.html?{query}"
        profile = root / "profile"
        proc = subprocess.Popen([browser, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
                                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                                 f"--user-data-dir={profile}", "--remote-debugging-port=0", url],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            finished = done.wait(timeout)
        finally:
            proc.kill()
            proc.wait()
            server.shutdown()
            server.server_close()
    assert finished, f"three.js did not report on {glb} within {timeout} s"
    assert "error" not in got, got.get("error")
    got["shots"] = {k: np.asarray(Image.open(io.BytesIO(base64.b64decode(v.split(",", 1)[1]))).convert("RGB"))
                    for k, v in got["shots"].items()}
    return got


def bpy_available() -> bool:
    try:
        import importlib.util

        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):
        return False


_BLENDER_SCRIPT = r"""
import json, os, sys
import bpy
import numpy as np
bpy.ops.wm.read_factory_settings(use_empty=True)
if sys.argv[1].lower().endswith(".fbx"):
    bpy.ops.import_scene.fbx(filepath=sys.argv[1])
else:
    bpy.ops.import_scene.gltf(filepath=sys.argv[1])
objs = [o for o in bpy.context.scene.objects if o.type == "MESH"]
o = objs[0]
me = o.data
keys = me.shape_keys.key_blocks if me.shape_keys else []
n = len(me.vertices)
def co(block):
    a = np.zeros(n * 3)
    block.data.foreach_get("co", a)
    return a.reshape(n, 3)
basis = co(keys[0]) if len(keys) else None
wanted = sys.argv[2] if len(sys.argv) > 2 else None
out = {"meshes": len(objs), "vertices": n, "shape_keys": [k.name for k in keys],
       "uv_layers": [u.name for u in me.uv_layers], "materials": [m.name for m in me.materials if m],
       "images": [i.name for i in bpy.data.images],
       "matrix_world": [list(r) for r in o.matrix_world]}
if wanted and wanted in keys:
    out["displacement"] = (co(keys[wanted]) - basis).tolist()
    out["basis"] = basis.tolist()
def curves(action):  # Blender 4.2: an action's F-curves; each its keyframes (frame, value)
    return {f"{c.data_path}[{c.array_index}]": [list(k.co) for k in c.keyframe_points] for c in action.fcurves}
out["actions"] = {a.name: curves(a) for a in bpy.data.actions}
out["fps"] = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
print("FACEXFER-JSON " + json.dumps(out), flush=True)
os._exit(0)  # bpy 4.2 can crash tearing itself down at exit
"""


def run_blender(script: str, *args) -> subprocess.CompletedProcess:
    """Run a ``bpy`` script in a fresh process, its Blender session folder in a temporary folder of its own
    (the scripts end with ``os._exit``, and Blender removes that folder only as it shuts down)."""
    from facexfer.export import _blender_env

    with tempfile.TemporaryDirectory() as work:
        return subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True,
                              timeout=600, env=_blender_env(work))


def blender_import(glb: Path, key: str | None = None) -> dict:
    """Import ``glb`` (or an ``.fbx``) with Blender's own importer (``bpy``, in a fresh process): its mesh
    objects, shape keys, UV layers, materials and images, the displacement of shape key ``key`` from the
    basis (Blender's coordinates: Z up), and every action's F-curves with their keyframes (``actions``) at the
    scene's frame rate (``fps``)."""
    require(bpy_available(), "Blender as a Python module (pip install bpy)")
    out = run_blender(_BLENDER_SCRIPT, glb, key or "")
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("FACEXFER-JSON ")), None)
    assert line is not None, f"Blender did not import {glb}: {out.stderr[-2000:]}"
    return json.loads(line[len("FACEXFER-JSON "):])


_BLENDER_EXPORT = r"""
import os, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.obj_import(filepath=sys.argv[1])
if sys.argv[3] == "rigged":  # a neck bone and a head bone, the head skinned to them, one morph target of its own
    head = [o for o in bpy.context.scene.objects if o.type == "MESH"][0]
    size = max(head.dimensions)
    bpy.ops.object.armature_add(location=(0, 0, 0))
    rig = bpy.context.object
    bpy.ops.object.mode_set(mode="EDIT")
    bone = rig.data.edit_bones[0]
    bone.head, bone.tail = (0, 0, -0.6 * size), (0, 0, 0)
    tip = rig.data.edit_bones.new("head")
    tip.head, tip.tail, tip.parent = (0, 0, 0), (0, 0, 0.6 * size), bone
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.object.select_all(action="DESELECT")
    head.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.parent_set(type="ARMATURE_AUTO")
    head.shape_key_add(name="Basis")
    own = head.shape_key_add(name="puffy")
    for v in own.data:
        v.co = v.co * 1.01
bpy.ops.export_scene.gltf(filepath=sys.argv[2], export_format="GLB", export_yup=True)
print("FACEXFER-DONE", flush=True)
os._exit(0)
"""


_BLENDER_OBJ_NORMALS = r"""
import json, os, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.obj_import(filepath=sys.argv[1], forward_axis="Y", up_axis="Z")  # the file's own axes
me = [o for o in bpy.context.scene.objects if o.type == "MESH"][0].data
out = {"custom": me.has_custom_normals, "vertices": [l.vertex_index for l in me.loops],
       "normals": [list(c.vector) for c in me.corner_normals]}
print("FACEXFER-JSON " + json.dumps(out), flush=True)
os._exit(0)
"""


def blender_obj_normals(obj: Path) -> dict:
    """Import an OBJ with Blender's own importer (in its own axes) and return how Blender lights it: whether it
    took the file's normals as custom normals (``custom``), and each face corner's vertex and normal."""
    require(bpy_available(), "Blender as a Python module (pip install bpy)")
    out = run_blender(_BLENDER_OBJ_NORMALS, obj)
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("FACEXFER-JSON ")), None)
    assert line is not None, f"Blender did not import {obj}: {out.stderr[-2000:]}"
    got = json.loads(line[len("FACEXFER-JSON "):])
    return {"custom": got["custom"], "vertices": np.array(got["vertices"]), "normals": np.array(got["normals"])}


def blender_obj_to_glb(obj: Path, glb: Path, rigged: bool = False) -> Path:
    """Export an OBJ (with its MTL and texture) as a .glb with Blender, as a game artist would; ``rigged``:
    skinned to a two-bone armature, with a morph target of its own."""
    require(bpy_available(), "Blender as a Python module (pip install bpy)")
    out = run_blender(_BLENDER_EXPORT, obj, glb, "rigged" if rigged else "plain")
    assert "FACEXFER-DONE" in out.stdout and glb.is_file(), out.stderr[-2000:]
    return glb


def livelink_csv(path, weights, frames=None, rate=60, extra=None, rotations=None, start=(10, 20, 30)):
    """A Live Link Face CSV: ``weights`` (k, 52) in ARKit's order, at timecode frames ``frames`` (default
    0..k-1) counted at ``rate``; ``extra`` {column: values}; ``rotations`` (k, 9) for the rotation columns."""
    k = len(weights)
    frames = range(k) if frames is None else frames
    from facexfer.capture import ROTATIONS
    from facexfer.names import ARKIT

    rot_names = [c for cols in ROTATIONS.values() for c in cols]
    rotations = np.zeros((k, 9)) if rotations is None else rotations
    extra = extra or {}
    lines = [",".join(["Timecode", "BlendShapeCount", *(a[0].upper() + a[1:] for a in ARKIT), *rot_names, *extra])]
    for i, f in enumerate(frames):
        sec, ff = divmod(f, rate)
        h, rest = divmod(start[0] * 3600 + start[1] * 60 + start[2] + sec, 3600)
        cells = [f"{h:02d}:{rest // 60:02d}:{rest % 60:02d}:{ff:02d}.000", "61", *(f"{x:.6f}" for x in weights[i]),
                 *(f"{x:.6f}" for x in rotations[i]), *(f"{v[i]:.6f}" for v in extra.values())]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")
    return path
