"""glTF files as production tools write them: quantised (KHR_mesh_quantization), skinned under a transformed
armature with several primitives, a mesh drawn by two nodes, compressed. Each file is built here, byte by byte,
so that what the reader must make of it is known exactly."""

import json
import struct

import numpy as np
import pytest

from facexfer import read_mesh
from facexfer.errors import MeshFileError
from facexfer.gltf import SharedMeshMoves, read_glb

pytest.importorskip("trimesh")


def _sphere(n: int = 12, r: float = 1.0):
    """A closed UV sphere: (V, F)."""
    th, ph = np.meshgrid(np.linspace(0.3, np.pi - 0.3, n), np.linspace(0, 2 * np.pi, n, endpoint=False), indexing="ij")
    V = np.column_stack([np.sin(th).ravel() * np.cos(ph).ravel(), np.cos(th).ravel(),
                         np.sin(th).ravel() * np.sin(ph).ravel()]) * r
    F = []
    for i in range(n - 1):
        for j in range(n):
            a, b, c, d = i * n + j, i * n + (j + 1) % n, (i + 1) * n + j, (i + 1) * n + (j + 1) % n
            F += [[a, c, b], [b, c, d]]
    return V, np.array(F, dtype=np.int64)


class _Glb:
    """A glTF binary built by hand: accessors appended to one buffer, then meshes, nodes and skins."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}], "nodes": [], "meshes": [],
                    "accessors": [], "bufferViews": [], "buffers": [{"byteLength": 0}]}
        self.blob = bytearray()

    def accessor(self, arr, type_, normalized=False, bounds=False) -> int:
        arr = np.ascontiguousarray(arr)
        comp = {np.float32: 5126, np.uint32: 5125, np.int16: 5122, np.uint16: 5123, np.int8: 5120}[arr.dtype.type]
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": arr.nbytes})
        self.blob += arr.tobytes()
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": comp, "count": len(arr), "type": type_}
        if normalized:
            acc["normalized"] = True
        if bounds:
            acc["min"], acc["max"] = np.atleast_1d(arr.min(axis=0)).tolist(), np.atleast_1d(arr.max(axis=0)).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def primitive(self, P, F, normalized=False, **attributes) -> dict:
        attrs = {"POSITION": self.accessor(P, "VEC3", normalized, bounds=True), **attributes}
        return {"attributes": attrs, "indices": self.accessor(np.asarray(F, dtype=np.uint32).ravel(), "SCALAR")}

    def mesh(self, name, *primitives) -> int:
        self.doc["meshes"].append({"name": name, "primitives": list(primitives)})
        return len(self.doc["meshes"]) - 1

    def node(self, root=True, **node) -> int:
        self.doc["nodes"].append(node)
        i = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(i)
        return i

    def bytes(self) -> bytes:
        self.doc["buffers"][0]["byteLength"] = len(self.blob)
        js = json.dumps(self.doc).encode()
        js += b" " * (-len(js) % 4)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        return (struct.pack("<III", 0x46546C67, 2, 28 + len(js) + len(blob)) + struct.pack("<II", len(js), 0x4E4F534A)
                + js + struct.pack("<II", len(blob), 0x004E4942) + blob)


def _quantised(V):
    """Positions as int16 normalised, with the node scale and offset that bring them back (as gltf-transform's
    quantize writes them)."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    q = np.round((V - centre) / half * 32767).astype(np.int16)
    return q, centre, half


def _target(doc_bytes, mesh: int, prim: int, name: str):
    """A morph target's positions (k, 3) in the primitive's own frame, read back from the file."""
    from facexfer.gltf import _unpack_glb

    doc, binary, _ = _unpack_glb(doc_bytes)
    m = doc["meshes"][mesh]
    k = m["extras"]["targetNames"].index(name)
    acc = doc["accessors"][m["primitives"][prim]["targets"][k]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    return np.frombuffer(binary, dtype=np.float32, count=acc["count"] * 3,
                         offset=view.get("byteOffset", 0) + acc.get("byteOffset", 0)).reshape(-1, 3)


def test_a_quantised_glb_is_read_at_its_true_positions_and_its_expressions_written_in_its_own_frame(tmp_path):
    V, F = _sphere()
    V = V * 0.1 + [0.02, 1.6, 0.0]  # a head-sized sphere, standing on a floor, in metres
    uv = np.column_stack([(V[:, 0] - V[:, 0].min()) / np.ptp(V[:, 0]), (V[:, 1] - V[:, 1].min()) / np.ptp(V[:, 1])])
    g = _Glb()
    q, centre, half = _quantised(V)
    N = (V - V.mean(axis=0)) / np.linalg.norm(V - V.mean(axis=0), axis=1, keepdims=True)
    prim = g.primitive(q, F, normalized=True,
                       TEXCOORD_0=g.accessor(np.round(uv * 65535).astype(np.uint16), "VEC2", normalized=True),
                       NORMAL=g.accessor(np.round(N * 127).astype(np.int8), "VEC3", normalized=True))
    prim["material"] = 0
    g.doc["materials"] = [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.5, 1.0]}}]
    g.node(mesh=g.mesh("head", prim), translation=centre.tolist(), scale=[half] * 3)
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    path = tmp_path / "quantised.glb"
    path.write_bytes(g.bytes())
    m = read_mesh(path)
    # trimesh gives the integers; glTF means them divided by 32767: within the quantisation step of the truth
    assert np.abs(m.V - V).max() < 2 * half / 32767
    # (texture coordinates as OBJ has them, v up: glTF's v runs down the image)
    assert np.abs(m.appearance.uv - np.column_stack([uv[:, 0], 1 - uv[:, 1]])).max() < 2 / 65535
    # an expression written into the file: in the primitive's normalised frame, the node's scale undone
    D = np.zeros_like(V)
    D[:, 1] = 0.01 * (V[:, 1] > 1.6)
    out = m.template.glb(m.V, m.F, {"up": D})
    assert np.allclose(_target(out, 0, 0, "up") * half, D, atol=1e-7)
    # on the old reading (raw integers as metres) the target was 32767 / half times too large
    assert np.abs(_target(out, 0, 0, "up")).max() < 1.0
    # the file's normals read as unit vectors, and the normals' change in the primitive's frame as in the scene's
    # (a uniform scale keeps angles): it had been scaled by the node's scale, and the expressions lit as the neutral
    assert np.allclose(np.linalg.norm(m.appearance.normals, axis=1), 1.0)
    _same_normal_change(out, m, {"up": D}, [(0, 0, slice(None))])


def _same_normal_change(out: bytes, m, targets: dict, prims):
    """Each primitive's written normal change has the lengths of the scene's (its frame a rotation and a uniform
    scale of the scene's)."""
    from facexfer.gltf import _normals_of, _unpack_glb

    normals = _normals_of(m.F, m.n_vertices)
    doc, binary, _ = _unpack_glb(out)
    for name, D in targets.items():
        world = np.linalg.norm(normals(m.V + D) - normals(m.V), axis=1)
        assert world.max() > 0.01  # the expression turns the normals
        for mesh, prim, rows in prims:
            meshd = doc["meshes"][mesh]
            t = meshd["primitives"][prim]["targets"][meshd["extras"]["targetNames"].index(name)]
            acc = doc["accessors"][t["NORMAL"]]
            view = doc["bufferViews"][acc["bufferView"]]
            local = np.frombuffer(binary, dtype=np.float32, count=acc["count"] * 3,
                                  offset=view.get("byteOffset", 0) + acc.get("byteOffset", 0)).reshape(-1, 3)
            assert np.allclose(np.linalg.norm(local, axis=1), world[rows], atol=1e-5)


def _skinned_two_primitives(tmp_path):
    """A mesh of two primitives (face and scalp) skinned to one joint under an armature turned -90 degrees about X
    and scaled 0.01 (how FBX rigs arrive); its vertices in centimetres."""
    V, F = _sphere()
    V = V * 10.0  # cm
    half = len(F) // 2
    used_a, used_b = np.unique(F[:half]), np.unique(F[half:])
    g = _Glb()
    prims = []
    for used, faces in ((used_a, F[:half]), (used_b, F[half:])):
        remap = np.full(len(V), -1)
        remap[used] = np.arange(len(used))
        prims.append(g.primitive(V[used].astype(np.float32), remap[faces],
                                 NORMAL=g.accessor((V[used] / 10.0).astype(np.float32), "VEC3"),
                                 JOINTS_0=g.accessor(np.zeros((len(used), 4), dtype=np.uint16), "VEC4"),
                                 WEIGHTS_0=g.accessor(np.tile(np.float32([1, 0, 0, 0]), (len(used), 1)), "VEC4")))
    A = np.diag([0.01, 0.01, 0.01, 1.0])
    A[:3, :3] = 0.01 * np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    joint_world = A @ np.array([[1, 0, 0, 0], [0, 1, 0, 5.0], [0, 0, 1, 0], [0, 0, 0, 1]])
    ibm = np.linalg.inv(joint_world) @ A  # at rest, the joint's world times its inverse bind matrix is A
    ibm_acc = g.accessor(ibm.T.astype(np.float32).reshape(1, 16), "MAT4")
    mesh = g.mesh("HeadGeo", *prims)
    joint = g.node(root=False, name="neck", translation=[0, 5.0, 0])
    skinned = g.node(root=False, name="HeadGeo", mesh=mesh, skin=0)
    g.node(name="Armature", rotation=[np.sin(-np.pi / 4), 0, 0, np.cos(-np.pi / 4)], scale=[0.01] * 3,  # -90 about X
           children=[joint, skinned])
    g.doc["skins"] = [{"joints": [joint], "inverseBindMatrices": ibm_acc}]
    path = tmp_path / "skinned.glb"
    path.write_bytes(g.bytes())
    return path, V, (used_a, used_b), A


def test_a_skinned_mesh_of_two_primitives_is_placed_where_its_skin_draws_it(tmp_path):
    """Both primitives are drawn by the skin, not by their node (the second was once placed by the armature's
    transform, as trimesh gives it, and so stayed behind when the first moved)."""
    path, V, (used_a, used_b), A = _skinned_two_primitives(tmp_path)
    m = read_mesh(path)
    world = V @ A[:3, :3].T + A[:3, 3]  # where the skin draws it: metres, turned upright
    assert np.allclose(m.V, np.vstack([world[used_a], world[used_b]]), atol=1e-6)
    # an expression in world metres goes back into the primitives' own centimetres, both of them
    D = np.tile([0.0, 0.0, 0.01], (m.n_vertices, 1))  # 1 cm forward, in the scene
    out = m.template.glb(m.V, m.F, {"fwd": D})
    local = D[0] @ np.linalg.inv(A[:3, :3]).T
    for prim, count in ((0, len(used_a)), (1, len(used_b))):
        assert np.allclose(_target(out, 0, prim, "fwd"), np.tile(local, (count, 1)), atol=1e-5)
    # a squash turns the normals: their change in the primitives' centimetres as in the scene's metres
    squash = np.zeros_like(m.V)
    squash[:, 1] = -0.3 * (m.V[:, 1] - m.V[:, 1].mean())
    out = m.template.glb(m.V, m.F, {"squash": squash})
    _same_normal_change(out, m, {"squash": squash}, [(0, 0, slice(0, len(used_a))), (0, 1, slice(len(used_a), None))])
    assert np.allclose(np.linalg.norm(m.appearance.normals, axis=1), 1.0)  # read in the scene's frame, unit


def test_a_mesh_drawn_by_two_nodes_keeps_its_file_and_gains_no_targets_where_it_does_not_move(tmp_path):
    V, F = _sphere()
    g = _Glb()
    head = g.mesh("head", g.primitive((V * 0.1).astype(np.float32), F))
    eye = g.mesh("eye", g.primitive((V * 0.01).astype(np.float32), F))
    g.node(name="head", mesh=head)
    g.node(name="eye_l", mesh=eye, translation=[0.03, 0.0, 0.1])
    g.node(name="eye_r", mesh=eye, translation=[-0.03, 0.0, 0.1])
    path = tmp_path / "instanced.glb"
    path.write_bytes(g.bytes())
    m = read_mesh(path)
    assert m.template is not None and m.n_vertices == 3 * len(V)  # the eye twice, where each node puts it
    blocks = {(mi, round(float(m.V[o:o + c, 0].mean()), 3)): slice(o, o + c) for o, c, mi, _, _ in m.template.parts}
    assert sorted(blocks) == [(0, 0.0), (1, -0.03), (1, 0.03)]
    head, left, right = blocks[(0, 0.0)], blocks[(1, 0.03)], blocks[(1, -0.03)]
    D = np.zeros_like(m.V)
    D[head, 1] = 0.005  # the head moves, the eyes keep their place
    out = m.template.glb(m.V, m.F, {"up": D})
    doc = read_glb_bytes(out)
    assert [len(mesh["primitives"][0].get("targets", [])) for mesh in doc["meshes"]] == [1, 0]
    assert [n.get("name") for n in doc["nodes"]] == ["head", "eye_l", "eye_r"]
    # the two eyes moving differently cannot be one mesh's morph target: said, for the writer to write its own
    D[left, 0] = 0.001
    with pytest.raises(SharedMeshMoves, match=r"its mesh 'eye' is drawn by several nodes, which move differently in up"):
        m.template.glb(m.V, m.F, {"up": D})
    # moving alike (the same in each node's frame), one target serves both
    D[right, 0] = 0.001
    assert len(read_glb_bytes(m.template.glb(m.V, m.F, {"up": D}))["meshes"][1]["primitives"][0]["targets"]) == 1


def test_a_files_own_animation_of_its_morph_weights_drives_its_own_shapes_and_no_new_one(tmp_path):
    """A head with two morph targets of its own (one named as an expression) and an animation of their weights:
    the expressions replace the same-named target and add one; each keyframe gains a 0 for the new target, the
    node's own weights too (left as they were, the old values drove the new shape and the validator refused it)."""
    from facexfer.gltf import _accessor_values, _unpack_glb
    from tools import assert_valid_glb

    V, F = _sphere()
    V = (V * 0.1).astype(np.float32)
    g = _Glb()
    prim = g.primitive(V, F)
    own = {"smirk": np.tile([0.0, 0.001, 0.0], (len(V), 1)), "jawOpen": np.tile([0.0, -0.002, 0.0], (len(V), 1))}
    prim["targets"] = [{"POSITION": g.accessor(D.astype(np.float32), "VEC3", bounds=True)} for D in own.values()]
    mesh = g.mesh("head", prim)
    g.doc["meshes"][mesh]["extras"] = {"targetNames": list(own)}
    node = g.node(name="head", mesh=mesh, weights=[0.25, 0.5])
    keys = np.array([[0.0, 0.0], [1.0, 0.5], [0.2, 1.0]], dtype=np.float32)  # 3 keyframes of the 2 targets
    g.doc["animations"] = [{"name": "talk", "channels": [{"sampler": 0, "target": {"node": node, "path": "weights"}}],
                            "samplers": [{"input": g.accessor(np.array([0.0, 1.0, 2.0], dtype=np.float32), "SCALAR",
                                                              bounds=True),
                                          "output": g.accessor(keys.ravel(), "SCALAR")}]}]
    path = tmp_path / "animated.glb"
    path.write_bytes(g.bytes())
    assert_valid_glb(path)
    m = read_mesh(path)
    D = np.zeros_like(m.V)
    D[:, 1] = -0.01
    out = tmp_path / "out.glb"
    out.write_bytes(m.template.glb(m.V, m.F, {"jawOpen": D, "eyeBlink_L": 0.5 * D}))
    assert_valid_glb(out)
    doc, binary, _ = _unpack_glb(out.read_bytes())
    assert doc["meshes"][0]["extras"]["targetNames"] == ["smirk", "jawOpen", "eyeBlink_L"]
    assert doc["nodes"][0]["weights"] == [0.25, 0.5, 0.0]
    played = _accessor_values(doc, [binary], doc["animations"][0]["samplers"][0]["output"]).reshape(-1, 3)
    assert np.array_equal(played, np.column_stack([keys, np.zeros(3)]))
    # one sampler driving two nodes that draw the mesh: widened once, both channels play it
    g.node(name="twin", mesh=mesh, translation=[0.5, 0.0, 0.0])
    g.doc["animations"][0]["channels"].append({"sampler": 0, "target": {"node": 1, "path": "weights"}})
    path.write_bytes(g.bytes())
    m = read_mesh(path)
    out.write_bytes(m.template.glb(m.V, m.F, {"jawOpen": np.zeros_like(m.V) + [0.0, -0.01, 0.0]}))
    assert_valid_glb(out)


def test_a_normal_mapped_primitive_gets_tangent_changes_that_keep_its_tangents_at_right_angles(tmp_path):
    """A primitive with TANGENT (a normal map's frame): each expression's target turns the tangents as the normals
    turn (glTF morph targets may carry TANGENT); without them the tangents leaned 0.3 into the turned normals. The
    sphere's triangles wind inwards, its normals face out (as a mirroring node leaves them): the changes are the
    file's normals' (they were taken for normals facing the winding, and turned them the wrong way)."""
    from facexfer.gltf import _accessor_values, _unpack_glb
    from tools import assert_valid_glb

    V, F = _sphere(16)
    N = V / np.linalg.norm(V, axis=1, keepdims=True)
    T = np.cross([0.0, 1.0, 0.0], N)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    g = _Glb()
    prim = g.primitive((0.1 * V).astype(np.float32), F, NORMAL=g.accessor(N.astype(np.float32), "VEC3"),
                       TANGENT=g.accessor(np.column_stack([T, np.ones(len(T))]).astype(np.float32), "VEC4"))
    g.node(name="head", mesh=g.mesh("head", prim))
    path = tmp_path / "mapped.glb"
    path.write_bytes(g.bytes())
    m = read_mesh(path)
    top = m.V[:, 1] > 0.03  # the upper part turns 25 degrees about z, the rest stays
    a = np.radians(25)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    D = np.zeros_like(m.V)
    D[top] = m.V[top] @ R.T - m.V[top]
    out = tmp_path / "out.glb"
    out.write_bytes(m.template.glb(m.V, m.F, {"tilt": D}))
    assert_valid_glb(out)
    doc, binary, _ = _unpack_glb(out.read_bytes())
    p = doc["meshes"][0]["primitives"][0]
    dN, dT = (_accessor_values(doc, [binary], p["targets"][0][k]) for k in ("NORMAL", "TANGENT"))
    n2, t2 = N + dN, T + dT
    n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
    inner = top & (m.V[:, 1] > 0.05)  # away from the seam, where the faces bend
    assert np.abs(np.einsum("ij,ij->i", n2, T)[inner]).max() > 0.2  # the old tangents lean into the turned normals
    assert np.abs(np.einsum("ij,ij->i", n2, t2)).max() < 0.05 and np.allclose(np.linalg.norm(t2, axis=1), 1, atol=1e-5)
    still = m.V[:, 1] < -0.03  # where nothing turns, the tangents are kept (to rounding)
    assert np.abs(dT[still]).max() < 1e-7


def read_glb_bytes(data: bytes) -> dict:
    from facexfer.gltf import glb_document

    return glb_document(data, "test")


@pytest.mark.parametrize("extension, said", [
    ("EXT_meshopt_compression", r"meshopt-compressed \(EXT_meshopt_compression\).*gltf-transform/cli copy"),
    ("KHR_draco_mesh_compression", r"Draco-compressed \(KHR_draco_mesh_compression\).*pip install DracoPy"),
])
def test_a_compressed_glb_is_refused_with_how_to_decompress_it(tmp_path, extension, said):
    if extension == "KHR_draco_mesh_compression":
        try:
            import DracoPy  # noqa: F401
            pytest.skip("DracoPy is installed: trimesh decodes Draco")
        except ImportError:
            pass
    V, F = _sphere()
    g = _Glb()
    g.node(mesh=g.mesh("head", g.primitive(V.astype(np.float32), F)))
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = [extension]
    path = tmp_path / "compressed.glb"
    path.write_bytes(g.bytes())
    with pytest.raises(MeshFileError, match=said):
        read_mesh(path)


def test_a_glb_that_only_uses_a_compression_with_its_fallback_data_is_read(tmp_path):
    """An extension in extensionsUsed alone leaves uncompressed data beside it (the specs require it), which
    the reader reads: it was refused."""
    V, F = _sphere()
    g = _Glb()
    g.node(mesh=g.mesh("head", g.primitive(V.astype(np.float32), F)))
    g.doc["extensionsUsed"] = ["KHR_draco_mesh_compression", "EXT_meshopt_compression", {"not": "a name"}]
    path = tmp_path / "fallback.glb"
    path.write_bytes(g.bytes())
    assert np.allclose(read_mesh(path).V, V, atol=1e-6)


def _odd(kind: str) -> bytes:
    """A small skinned glb with one thing odd about it."""
    V, F = _sphere()
    g = _Glb()
    mesh = g.mesh("head", g.primitive(V.astype(np.float32), F))
    joint = g.node(root=False, name="joint")
    g.node(name="root", children=[joint])
    g.node(mesh=mesh, skin=0)
    g.doc["skins"] = [{"joints": [joint], "inverseBindMatrices": g.accessor(np.eye(4, dtype=np.float32).reshape(1, 16),
                                                                              "MAT4")}]
    if kind == "skin as a list":
        g.doc["nodes"][-1]["skin"] = [0]
    elif kind == "bind matrices of another type":
        g.doc["skins"][0]["inverseBindMatrices"] = g.accessor(np.zeros((1, 4), dtype=np.float32), "VEC4")
    elif kind == "a deep hierarchy":
        chain = [g.node(root=False, name=f"n{k}") for k in range(1100)]
        for a, b in zip(chain[::-1], chain[-2::-1]):  # each listed after the node it is the parent of
            g.doc["nodes"][a].setdefault("children", []).append(b)
        g.doc["nodes"][chain[0]].setdefault("children", []).append(len(g.doc["nodes"]) - 1 - len(chain))
    return g.bytes()


@pytest.mark.parametrize("kind", ["skin as a list", "bind matrices of another type", "a deep hierarchy"])
def test_an_odd_glb_is_read_or_refused_by_name_never_a_traceback(tmp_path, kind):
    path = tmp_path / "odd.glb"
    path.write_bytes(_odd(kind))
    try:
        m = read_mesh(path)
    except MeshFileError as exc:
        assert "odd.glb" in str(exc) and kind != "a deep hierarchy"  # read before the skins were looked at
    else:
        assert m.n_vertices == len(_sphere()[0])


def test_a_vrm_file_is_read_as_the_glb_it_is(tmp_path):
    V, F = _sphere()
    g = _Glb()
    g.node(mesh=g.mesh("face", g.primitive(V.astype(np.float32), F)))
    (tmp_path / "avatar.vrm").write_bytes(g.bytes())
    m = read_mesh(tmp_path / "avatar.vrm")
    assert np.allclose(m.V, V, atol=1e-6) and m.template is not None
    assert read_glb(tmp_path / "avatar.vrm")["positions"].shape == V.shape
