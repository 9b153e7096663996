"""Bad input to the smaller public functions gets a facexfer error naming it, not a traceback from numpy or struct.

Each case was found by probing the API with bad input (a reviewer's list); the larger stages test theirs beside
their own tests.
"""

import numpy as np
import pytest

from facexfer import CholeskySolver, FacexferError, Mesh, MeshError, MeshFileError, SolverError, solve_spd
from facexfer.deform import Correspondence
from facexfer.gltf import read_glb, write_glb
from facexfer.interpolate import coverage_weights, interpolate_displacements

from conftest import grid_mesh


def laplacian_like(n=5):
    import scipy.sparse as sp

    return sp.diags([-np.ones(n - 1), 3 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csc")


def test_glb_writer_refuses_what_it_would_write_corrupt(tmp_path):
    V, F = grid_mesh(4, 3)
    with pytest.raises(MeshError, match=r"glTF mesh: F has negative vertex indices"):
        write_glb(tmp_path / "a.glb", V, F - 1, {})  # uint32 would have wrapped -1 into a valid-looking index
    with pytest.raises(MeshError, match=r"glTF morph target 'up' must be a finite displacement of shape \(12, 3\) "
                                        r"like the mesh; got shape \(11, 3\)"):
        write_glb(tmp_path / "a.glb", V, F, {"up": V[:-1]})
    with pytest.raises(MeshError, match=r"glTF morph target 'up' .* with NaN or inf"):
        write_glb(tmp_path / "a.glb", V, F, {"up": V * np.nan})
    with pytest.raises(MeshError, match=r"glTF morph targets must be a dict of name -> \(n, 3\) displacement; got list"):
        write_glb(tmp_path / "a.glb", V, F, [V])
    assert not (tmp_path / "a.glb").exists()
    # and what it writes reads back exactly (float32)
    write_glb(tmp_path / "b.glb", V, F, {"up": V * 0.5})
    got = read_glb(tmp_path / "b.glb")
    assert np.array_equal(got["indices"], F) and np.allclose(got["targets"]["up"], (V * 0.5).astype(np.float32))


def test_glb_reader_names_the_file_it_cannot_read(tmp_path):
    with pytest.raises(MeshFileError, match=r"missing.glb: cannot be read"):
        read_glb(tmp_path / "missing.glb")
    (tmp_path / "empty.glb").write_bytes(b"")
    with pytest.raises(MeshFileError, match=r"empty.glb: not a glTF 2.0 binary \(0 bytes; a .glb's header and first "
                                            r"chunk take 20\)"):
        read_glb(tmp_path / "empty.glb")
    V, F = grid_mesh(4, 3)
    write_glb(tmp_path / "c.glb", V, F, {"up": V})
    data = bytearray((tmp_path / "c.glb").read_bytes())
    data[20:24] = b"{{{{"  # the JSON chunk broken
    (tmp_path / "c.glb").write_bytes(bytes(data))
    with pytest.raises(MeshFileError, match=r"c.glb: not a readable glTF binary .*JSONDecodeError"):
        read_glb(tmp_path / "c.glb")
    (tmp_path / "d.glb").write_bytes(b"glTF" + bytes(20))
    with pytest.raises(MeshFileError, match=r"d.glb: not a glTF 2.0 binary"):
        read_glb(tmp_path / "d.glb")


def test_a_gltf_head_that_cannot_be_read_is_said_in_gltf_terms(tmp_path):
    """An input glTF that is empty, truncated or not JSON: the reason in the format's terms, not trimesh's
    (an IndexError, or 'model.gltf' not found for a file that is there)."""
    pytest.importorskip("trimesh")
    import facexfer

    V, F = grid_mesh(4, 3)
    write_glb(tmp_path / "good.glb", V, F, {})
    good = (tmp_path / "good.glb").read_bytes()
    cases = {"empty.glb": (b"", "the file is empty"),
             "header.glb": (good[:12], "a .glb header is 12 bytes and its JSON chunk's 8 more; the file has 12 bytes"),
             "cut.glb": (good[:-8], f"truncated: its header says {len(good)} bytes, the file has {len(good) - 8}"),
             "v1.glb": (good[:4] + (1).to_bytes(4, "little") + good[8:], "a glTF 1 binary; facexfer reads glTF 2.0"),
             "broken.gltf": (b"not json", "a .gltf is JSON, and this is not valid JSON"),
             "other.gltf": (b'{"meshes": []}', "its JSON has no 'asset'")}
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(MeshFileError, match=f"{name}: could not be read as glTF: {message}"):
            facexfer.read_mesh(tmp_path / name)
    assert len(facexfer.read_mesh(tmp_path / "good.glb").F) == len(F)  # the checks pass a good file


def test_coverage_weights_check_their_band():
    with pytest.raises(ValueError, match=r"coverage weights need 0 <= near < far, both finite; got near=1.0, far=0.5"):
        coverage_weights(np.zeros(3), 1.0, 0.5)
    with pytest.raises(ValueError, match=r"distance must be finite and at least 0"):
        coverage_weights(np.array([0.0, np.nan]), 0.1, 0.5)
    assert np.allclose(coverage_weights(np.array([0.0, 0.1, 0.3, 0.5, 1.0]), 0.1, 0.5), [1, 1, 0.5, 0, 0])


def test_interpolation_checks_its_inputs():
    V, F = grid_mesh(4, 3)
    c = Correspondence(faces=np.array([0, 1]), bary=np.full((2, 3), 1 / 3), covered=np.ones(2, bool),
                       distance=np.zeros(2))
    D = {"up": np.ones_like(V)}
    got = interpolate_displacements(D, F, c)
    assert np.allclose(got["up"], 1.0)  # barycentric rows sum to 1: a constant field stays constant
    for call, error, message in [
        (lambda: interpolate_displacements(D, F, None), TypeError, r"correspondence must be a facexfer.deform"),
        (lambda: interpolate_displacements([V], F, c), TypeError, r"displacements must be a dict"),
        (lambda: interpolate_displacements(D, F, c, weights=np.ones(3)), ValueError,
         r"weights must have one value per target vertex, shape \(2,\); got \(3,\)"),
        (lambda: interpolate_displacements({"up": V, "down": V[:-1]}, F, c), ValueError,
         r"displacements must all have the shape of 'up', \(12, 3\); 'down' has shape \(11, 3\)"),
        (lambda: interpolate_displacements({"up": V[:, :2]}, F, c), ValueError,
         r"displacements must be \(n, 3\) arrays on the fitted generic's vertices; 'up' has shape \(12, 2\)"),
        (lambda: interpolate_displacements(D, F + 100, c), ValueError,
         r"F indexes 112 vertices, the displacements have 12 rows \(one per fitted generic vertex expected\)"),
        (lambda: interpolate_displacements({"up": V[:5]}, F, c), ValueError, r"F indexes 12 vertices, the "
         r"displacements have 5 rows"),  # the fields' fault as much as F's: both said
        (lambda: interpolate_displacements(D, F.astype(float), c), ValueError, r"F must be .* of integers; got "
         r"shape \(12, 3\), float64"),
        (lambda: interpolate_displacements(D, F[:1], c), ValueError, r"that the correspondence's faces index \(2 "
         r"needed, no negative index\); got 1 triangle$"),
        (lambda: interpolate_displacements({"up": np.full_like(V, np.nan)}, F, c), ValueError,
         r"displacements must be finite; 'up' has NaN or inf entries"),
        (lambda: interpolate_displacements(D, F, c, weights=np.array([1.0, np.nan])), ValueError,
         r"weights must be finite numbers \(a factor per target vertex\); got 1 NaN or inf, first at vertex 1"),
    ]:
        with pytest.raises(error, match=message):
            call()


def test_the_solver_checks_its_options_and_numbers():
    A = laplacian_like()
    with pytest.raises(SolverError, match=r"ordering must be one of default, natural, amd, metis, nesdis, colamd, "
                                          r"best; got 'xyz'"):
        CholeskySolver(A, ordering="xyz")
    with pytest.raises(SolverError, match=r"mode must be 'simplicial', 'supernodal' or 'auto'; got 'xyz'"):
        CholeskySolver(A, mode="xyz")
    with pytest.raises(SolverError, match=r"A must be real; got complex128 entries"):
        CholeskySolver(A * (1 + 1j))
    with pytest.raises(SolverError, match=r"right-hand side must be real"):
        solve_spd(A, np.ones(5) * 1j)
    with pytest.raises(SolverError, match=r"right-hand side must be an array of numbers; got str"):
        solve_spd(A, "abc")
    s = CholeskySolver(A)
    x = s.refactor(A.tocoo(), check=False).solve(np.ones(5))  # not CSC: converted, not an AttributeError
    assert np.allclose(A @ x, 1.0)


def test_a_damaged_result_folder_is_named(tmp_path):
    from facexfer.viewer import load

    (tmp_path / "result.npz").write_bytes(b"not a zip")
    (tmp_path / "landmarks.json").write_text("{}")
    with pytest.raises(FacexferError, match=r"a damaged facexfer result folder"):
        load(tmp_path)
    np.savez(tmp_path / "result.npz", target_V=np.zeros((3, 3)))
    with pytest.raises(FacexferError, match=r"a damaged facexfer result folder \(KeyError"):
        load(tmp_path)
    (tmp_path / "result.npz").write_bytes(b"")  # emptied (a disk that filled): numpy's EOFError was let through
    with pytest.raises(FacexferError, match=r"a damaged facexfer result folder \(EOFError"):
        load(tmp_path)


def test_a_path_of_the_wrong_kind_is_named(tmp_path):
    from facexfer import GenericModel, read_mesh, write_mesh
    from facexfer.viewer import load

    V, F = grid_mesh(4, 3)
    for call, what in [(lambda: read_mesh(None), "the mesh file's path"), (lambda: write_mesh(Mesh(V, F), 5),
                                                                            "the mesh file's path"),
                       (lambda: GenericModel.load(None), "the model file's path"),
                       (lambda: load(3.0), "the result folder")]:
        with pytest.raises(TypeError, match=f"{what} must be a str or a path-like object; got"):
            call()


def test_mesh_helpers_and_their_arguments():
    """The (V, F) helpers of facexfer.mesh check their arrays as Mesh does; the w_eye of the fit's helpers is
    checked where it is given (a negative one found no openings, silently)."""
    from facexfer.deform import correspond, openings
    from facexfer.mesh import fitting_surface, main_part, surface_noise, surface_problem
    from facexfer.units import resolve_unit

    V, F = grid_mesh(6, 5)
    assert surface_noise(V.tolist(), F.astype(np.int32)) == surface_noise(V, F)  # what validate_mesh takes
    assert main_part(V, F).all() and surface_problem(V, F) is None
    for call, error, message in [
        (lambda: surface_noise(V, F + 1), MeshError, r"surface_noise\(V, F\): F refers to vertex 30 but the mesh has only 30 vertices"),
        (lambda: surface_noise(V.T, F), MeshError, r"surface_noise\(V, F\): V must have shape \(n, 3\)"),
        (lambda: surface_noise(V, F.astype(float)), MeshError,
         r"surface_noise\(V, F\): F must be an integer array of shape \(m, 3\); got dtype float64"),
        (lambda: surface_problem(V, F + 1), MeshError, r"surface_problem\(V, F\): F refers to vertex 30 but the mesh has only 30 vertices"),
        (lambda: main_part(V, F + 1), MeshError, r"main_part\(V, F\): F refers to vertex 30 but the mesh has only 30 vertices"),
        (lambda: main_part(V, F, edges=F), MeshError, r"main_part: edges must be \(e, 2\) integer vertex indices"),
        (lambda: fitting_surface((V, F)), TypeError, r"fitting_surface: mesh must be a facexfer.Mesh; got tuple"),
        (lambda: openings(V, F, -1.0), ValueError, r"w_eye must be a finite number above 0 \(the mesh's eye width\); "
         r"got -1.0"),
        (lambda: openings(V, F, "x"), ValueError, r"w_eye must be a finite number above 0"),
        (lambda: openings(V, F + 1, 1.0), MeshError, r"openings\(V, F\): F refers to vertex 30 but the mesh has only 30 vertices"),
        (lambda: correspond(Mesh(V, F), Mesh(V, F), 1.0, normal_weight="a"), ValueError,
         r"normal_weight must be a finite number of at least 0; got 'a'"),
        (lambda: correspond(Mesh(V, F), Mesh(V, F), 1.0, normal_weight=True), ValueError, r"got True"),
        (lambda: resolve_unit("auto", -1.0), ValueError, r"w_eye must be a finite number above 0 \(the fitted eye "
         r"width, in the mesh's units\); got -1.0"),
    ]:
        with pytest.raises(error, match=message):
            call()
    # a list of vertices is a mesh like any other: the grid's one loop (about 4 units round) is an opening when
    # shorter than max_perimeter w_eye
    assert len(openings(V.tolist(), F, 0.1)) == 0 and len(openings(V.tolist(), F, 0.1, max_perimeter=50.0)) == 18


def test_fit_helpers_take_a_fit_result_and_check_their_arguments(ict_generic):
    from types import SimpleNamespace

    from facexfer.deform import missing_openings, uneven_stretch

    g = ict_generic
    moved = Mesh(g.neutral.V * [1.05, 1.0, 0.97], g.neutral.F)
    # a FitResult (its .mesh), a Mesh and the bare positions are one fitted generic
    assert uneven_stretch(g, SimpleNamespace(mesh=moved)) == uneven_stretch(g, moved) == uneven_stretch(g, moved.V)
    assert missing_openings(g, SimpleNamespace(mesh=g.neutral), g.neutral, g.w_eye) == []
    for call, error, message in [
        (lambda: missing_openings(g, g.neutral.V[:50], g.neutral, g.w_eye), ValueError,
         r"missing_openings: fitted must be the fitted generic, \(11248, 3\); got shape \(50, 3\)"),
        (lambda: missing_openings(g, g.neutral, (g.neutral.V, g.neutral.F), g.w_eye), TypeError,
         r"missing_openings: target must be a facexfer.Mesh; got tuple"),
        (lambda: missing_openings(g, g.neutral, g.neutral, -1.0), ValueError, r"w_eye must be a finite number above 0"),
        (lambda: g.landmark_positions(g.neutral.V[:100]), ValueError,
         r"landmark_positions: V must be the neutral's 11248 vertices moved, shape \(11248, 3\); got \(100, 3\)"),
    ]:
        with pytest.raises(error, match=message):
            call()


def test_deformation_transfer_checks_its_eye_width_and_contacts():
    from facexfer.transfer import DeformationTransfer

    V, F = grid_mesh(6, 5)
    for bad in (-1.0, 0.0, float("nan"), "x", True):
        with pytest.raises(ValueError, match=r"w_eye must be None or a finite number above 0 \(the generic's eye "
                                             r"width\); got "):
            DeformationTransfer(V, F, V, w_eye=bad)
    dt = DeformationTransfer(V, F, V, w_eye=0.2)
    pairs, ratios = np.array([[0, 29]]), np.array([0.5])
    x = dt.rest.copy()
    assert np.linalg.norm(dt.keep_contacts(x, pairs, ratios)[0] - dt.keep_contacts(x, pairs, ratios)[29]) == \
        pytest.approx(0.5 * np.linalg.norm(V[0] - V[29]))
    with pytest.raises(ValueError, match=r"contact pairs must be integer vertex indices \(as contact_pairs gives\); "
                                         r"got float64"):
        dt.keep_contacts(x, pairs + 0.7, ratios)  # truncated to the same pairs, before
    with pytest.raises(ValueError, match=r"contact ratios must be finite numbers of at least 0"):
        dt.keep_contacts(x, pairs, np.array([np.nan]))


def test_frozen_arrays_stay_frozen_through_pickle_and_deepcopy(ict_generic):
    """A Mesh caches what it derives from its arrays, so they must not change: pickle and deepcopy gave writeable
    ones (a process pool's, a saved notebook's), whose cached normals then went stale."""
    import copy
    import pickle

    V, F = grid_mesh(6, 5)
    m = Mesh(V, F)
    m.vertex_normals(), m.edges()
    for again in (pickle.loads(pickle.dumps(m)), copy.deepcopy(m)):
        assert np.array_equal(again.V, m.V) and np.array_equal(again.vertex_normals(), m.vertex_normals())
        for array in (again.V, again.F, again.vertex_normals(), *again.edges()):
            with pytest.raises(ValueError, match="read-only"):
                array[0] = 0
    g = copy.deepcopy(ict_generic)
    for array in (g.neutral.V, g.expressions["jawOpen"], g.landmark_faces, g.landmark_bary):
        assert not array.flags.writeable
