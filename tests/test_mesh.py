import numpy as np
import pytest

import facexfer
from facexfer import Mesh, MeshError, validate_mesh

from conftest import grid_mesh

TRI_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
TRI_F = np.array([[0, 1, 2]])


def test_converts_dtypes_once_and_copies():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.int32)
    F = np.array([[0, 1, 2]], dtype=np.int32)
    m = Mesh(V, F)
    assert m.V.dtype == np.float64 and m.F.dtype == np.int64
    assert m.V.flags.c_contiguous and m.F.flags.c_contiguous
    V[0, 0] = 7  # the mesh owns its arrays
    assert m.V[0, 0] == 0


def test_arrays_are_frozen_and_input_left_writable():
    V = TRI_V.copy()
    m = Mesh(V, TRI_F)
    assert V.flags.writeable
    with pytest.raises(ValueError):
        m.V[0, 0] = 1.0


def test_a_view_of_the_callers_array_is_copied_too():
    # trimesh's vertices are an ndarray subclass: np.asarray of one is a view, which changed with it
    class Tracked(np.ndarray):
        pass

    V, F = TRI_V.copy().view(Tracked), TRI_F.copy().view(Tracked)
    m = Mesh(V, F)
    V -= 1.0
    F[0] = [2, 1, 0]
    assert np.array_equal(m.V, TRI_V) and np.array_equal(m.F, TRI_F)


def test_fortran_order_input_becomes_c_order():
    m = Mesh(np.asfortranarray(TRI_V), np.asfortranarray(TRI_F))
    assert m.V.flags.c_contiguous and np.array_equal(m.V, TRI_V)


def test_face_and_vertex_normals_hand_computed():
    m = Mesh(TRI_V, TRI_F)
    assert np.allclose(m.face_normals(), [[0, 0, 1]])
    assert np.allclose(m.vertex_normals(), [[0, 0, 1]] * 3)
    flipped = Mesh(TRI_V, TRI_F[:, ::-1])
    assert np.allclose(flipped.face_normals(), [[0, 0, -1]])


def test_with_vertices_keeps_faces_and_checks_shape():
    m = Mesh(TRI_V, TRI_F)
    m2 = m.with_vertices(2 * TRI_V)
    assert np.array_equal(m2.F, m.F) and np.array_equal(m2.V, 2 * TRI_V)
    with pytest.raises(MeshError, match=r"with_vertices: V must have shape \(3, 3\)"):
        m.with_vertices(TRI_V[:2])


def test_bounding_box_diagonal():
    assert Mesh(TRI_V, TRI_F).bounding_box_diagonal() == pytest.approx(np.sqrt(2))


@pytest.mark.parametrize("V, F, message", [
    (TRI_V.astype(complex), TRI_F, r"V must be a real numeric array of shape \(n, 3\); got dtype complex128"),
    (np.array([["a", "b", "c"]] * 3), TRI_F, r"V must be a real numeric array .* got dtype <U1"),
    (TRI_V.astype(bool), TRI_F, r"got dtype bool"),
    (TRI_V[:, :2], TRI_F, r"V must have shape \(n, 3\); got shape \(3, 2\)"),
    ([[0, 0, 0], [1, 0], [0, 1, 0]], TRI_F, r"V could not be read as a rectangular array"),
    (TRI_V, TRI_F.astype(float), r"F must be an integer array of shape \(m, 3\); got dtype float64"),
    (TRI_V, np.array([[0, 1, 2, 0]]), r"F must have shape \(m, 3\) \(triangles\); got shape \(1, 4\)"),
    (np.zeros((0, 3)), TRI_F, r"mesh has no vertices"),
    (TRI_V, np.zeros((0, 3), dtype=int), r"mesh has no faces"),
    (np.array([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]]), TRI_F,
     r"V has 1 vertex with NaN or inf coordinates; first at vertex 1"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]]), TRI_F, r"NaN or inf coordinates; first at vertex 2"),
    (TRI_V, np.array([[0, -1, 2]]), r"F has negative vertex indices; first at face 0: \[0, -1, 2\]"),
    (TRI_V, np.array([[0, 1, 3]]), r"F refers to vertex 3 but the mesh has only 3 vertices"),
    (TRI_V, np.array([[0, 1, 2**64 - 1]], dtype=np.uint64),  # not reported as the -1 it would wrap to
     r"F refers to vertex 18446744073709551615, beyond any mesh's vertices .* first at face 0"),
    (TRI_V, np.array([[0, 1, 1]]), r"1 degenerate face repeats a vertex; first at face 0: \[0, 1, 1\]"),
    (np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), TRI_F, r"1 degenerate face has zero area"),
])
def test_validator_messages(V, F, message):
    with pytest.raises(MeshError, match=message):
        validate_mesh(V, F)


def test_non_manifold_edge_named():
    # three triangles share the edge (0, 1)
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match=r"1 non-manifold edge .* first: edge \(0, 1\) in 3 faces$"):
        validate_mesh(V, F)
    # a face given twice (its corners in another order): said, and a Mesh says what takes it
    twice = np.vstack([F[:2], F[1, ::-1]])
    with pytest.raises(MeshError, match=r"1 non-manifold edge is shared by more than two faces \(1 face repeats "
                                        r"another face's corners\); first: .*; Mesh\(V, F, tolerant=True\) takes them"):
        Mesh(V, twice)
    assert Mesh(V, twice, tolerant=True).n_faces == 3
    with pytest.raises(MeshError, match=r"degenerate face repeats a vertex; first at face 0: \[0, 1, 1\]; "
                                        r"Mesh\(V, F, tolerant=True\) takes them"):
        Mesh(V, np.array([[0, 1, 1], [0, 1, 2]]))


def test_source_prefixes_message():
    with pytest.raises(MeshError, match=r"^head\.obj: mesh has no faces"):
        validate_mesh(TRI_V, np.zeros((0, 3), dtype=int), source="head.obj")


def test_mesh_constructor_validates():
    with pytest.raises(MeshError, match="repeats? a vertex"):
        Mesh(TRI_V, [[0, 0, 1]])


def test_last_mesh_memo_builds_once_per_mesh_and_keeps_none_alive(grid):
    import gc
    import weakref

    from facexfer.mesh import Mesh, _LastMeshMemo

    built = []
    memo = _LastMeshMemo(lambda m: built.append(m.n_vertices) or len(built))
    assert memo(grid) == 1 and memo(grid) == 1 and built == [grid.n_vertices]
    other = Mesh(grid.V * 2.0, grid.F)  # equal topology, another mesh: built again
    assert memo(other) == 2 and memo(grid) == 3
    ref = weakref.ref(other)
    del other
    gc.collect()
    assert ref() is None  # the memo does not keep a target alive


def test_projection_onto_vertex_planes_hand_computed():
    from facexfer.geometry import onto_vertex_planes

    V = np.array([[0.0, 0, 1], [5.0, 5, 5]])
    N = np.array([[0.0, 0, 1], [1.0, 0, 0]])
    C = onto_vertex_planes(np.array([[2.0, 3, 4], [1.0, 2, 3]]), V, N, np.array([0, 1]))
    assert np.allclose(C, [[2, 3, 1], [5, 2, 3]])  # onto z = 1, and onto x = 5


def test_closest_points_on_triangles_match_libigl():
    import igl
    from facexfer.geometry import closest_on_triangles

    rng = np.random.default_rng(5)
    A, B, C = (rng.normal(size=(300, 3)) for _ in range(3))
    P = 1.5 * rng.normal(size=(300, 3))
    Q = closest_on_triangles(P, A, B, C)
    for i in range(300):
        _, _, ref = igl.point_mesh_squared_distance(P[i:i + 1], np.array([A[i], B[i], C[i]]), np.array([[0, 1, 2]]))
        assert np.allclose(Q[i], ref[0], atol=1e-12)
    # hand-computed: above the interior, beyond an edge, beyond a corner
    T = [np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])]
    for p, q in [([0.2, 0.2, 5.0], [0.2, 0.2, 0]), ([0.5, -1.0, 0.0], [0.5, 0, 0]), ([2.0, -1.0, 1.0], [1.0, 0, 0])]:
        assert np.allclose(closest_on_triangles(np.array([p]), *T), [q])


def test_closest_on_segments_by_hand():
    from facexfer.geometry import closest_on_segments

    A, B = np.array([0.0, 0, 0]), np.array([2.0, 0, 0])
    P = np.array([[0.5, 1, 0], [-1, 1, 0], [3, 0, 1], [1, -2, 5]])
    assert np.allclose(closest_on_segments(P, A, B), [[0.5, 0, 0], [0, 0, 0], [2, 0, 0], [1, 0, 0]])
    assert np.allclose(closest_on_segments(P, A, A), 0.0)  # a point segment is its point
    # broadcasting: every point against two segments at once
    Q = closest_on_segments(P[:, None], np.array([A, A + [0, 0, 1]])[None], np.array([B, B + [0, 0, 1]])[None])
    assert Q.shape == (4, 2, 3) and np.allclose(Q[:, 1], closest_on_segments(P, A, B) + [0, 0, 1])


def _flat_grid(n=40):
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    V = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    F = [[j * n + i, j * n + i + 1, (j + 1) * n + i + 1] for j in range(n - 1) for i in range(n - 1)]
    F += [[j * n + i, (j + 1) * n + i + 1, (j + 1) * n + i] for j in range(n - 1) for i in range(n - 1)]
    return V, np.array(F, dtype=np.int64)


def _sphere(subdivisions=4):
    import igl

    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    V, F = igl.upsample(V, F, subdivisions)
    return V / np.linalg.norm(V, axis=1, keepdims=True), F.astype(np.int64)


def test_surface_noise_reads_the_noise_in_edge_lengths_not_the_curvature():
    from facexfer.mesh import surface_noise

    V, F = _flat_grid()  # edge length 1 (the diagonals are longer, the median is 1)
    assert surface_noise(V, F) == 0.0
    rng = np.random.default_rng(0)
    noise = rng.standard_normal(len(V))
    readings = [surface_noise(V + np.c_[0 * noise, 0 * noise, s * noise], F) for s in (0.02, 0.04, 0.08)]
    assert np.allclose(np.array(readings) / readings[0], [1, 2, 4], rtol=0.05)  # linear in the noise
    assert 0.5 * 0.04 < readings[1] < 1.5 * 0.04  # and about sigma / edge
    S, G = _sphere()  # curved but clean: far below a noisy reading, and the same at any size
    assert surface_noise(S, G) < 0.002
    assert surface_noise(1000.0 * S, G) == pytest.approx(surface_noise(S, G), rel=1e-9)
    # the order in which a face lists its corners does not matter
    noisy = V + np.c_[0 * noise, 0 * noise, 0.04 * noise]
    assert surface_noise(noisy, np.roll(F, 1, axis=1)) == pytest.approx(readings[1], rel=1e-12)
    assert surface_noise(noisy, F[:, ::-1]) == pytest.approx(readings[1], rel=1e-12)


def test_smoothed_normals_zero_rings_are_the_vertex_normals_and_more_rings_undo_noise():
    from facexfer.mesh import smoothed_vertex_normals, vertex_normals

    S, F = _sphere()
    np.testing.assert_array_equal(smoothed_vertex_normals(S, F, 0), vertex_normals(S, F))
    noisy = S * (1 + 0.01 * np.random.default_rng(1).standard_normal((len(S), 1)))
    angle = lambda N: np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", N, S), -1, 1)))  # S: true normals
    plain, smoothed = angle(vertex_normals(noisy, F)), angle(smoothed_vertex_normals(noisy, F, 2))
    assert np.median(smoothed) < 0.5 * np.median(plain)
    assert np.allclose(np.linalg.norm(smoothed_vertex_normals(noisy, F, 2), axis=1), 1.0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="rings must be an integer of at least 0"):
            smoothed_vertex_normals(S, F, bad)


def test_matching_normals_are_the_vertex_normals_unless_the_mesh_is_noisy():
    from facexfer.mesh import NOISY, NOISY_RINGS, smoothed_vertex_normals

    S, F = _sphere()
    clean = Mesh(S, F)
    assert clean.surface_noise() < NOISY
    assert clean.matching_normals() is clean.vertex_normals() and not clean.is_noisy()
    edge = np.linalg.norm(S[F[0, 0]] - S[F[0, 1]])
    noisy = Mesh(S * (1 + 0.3 * edge * np.random.default_rng(2).standard_normal((len(S), 1))), F)
    assert noisy.surface_noise() > NOISY and noisy.is_noisy()
    np.testing.assert_allclose(noisy.matching_normals(), smoothed_vertex_normals(noisy.V, F, NOISY_RINGS))
    assert not noisy.matching_normals().flags.writeable


def test_surface_problem_names_a_triangle_soup_and_an_inside_out_mesh(ict_generic):
    from facexfer.mesh import surface_problem

    V, F = ict_generic.neutral.V, ict_generic.neutral.F
    assert surface_problem(V, F) is None
    # every triangle with corners of its own, as unwelded exporters write: same shape, no shared vertex
    soup = surface_problem(V[F].reshape(-1, 3), np.arange(3 * len(F)).reshape(-1, 3))
    assert soup is not None and "triangle soup" in soup and f"{3 * len(F)} of its {3 * len(F)} edges" in soup
    inside_out = surface_problem(V, F[:, ::-1])
    assert inside_out is not None and "inside out" in inside_out
    # one triangle is far too small to be a face before it is a soup: that is what the pipeline says
    assert surface_problem(np.eye(3), np.array([[0, 1, 2]])) is None
    with pytest.raises(facexfer.FacexferError, match="only 3 vertices: far too few"):
        facexfer.transfer(ict_generic, Mesh(np.eye(3), np.array([[0, 1, 2]])))
    # a flat sheet has no inside: either winding is fine; a closed ball is checked by hand
    gV, gF = grid_mesh(8, 8)
    gV[:, 2] = 0.0
    assert surface_problem(gV, gF) is None and surface_problem(gV, gF[:, ::-1]) is None
    ball = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    bF = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    assert surface_problem(ball, bF) is None and "inside out" in surface_problem(ball, bF[:, ::-1])
    flipped = Mesh(V, F[:, ::-1])
    assert flipped.surface_problem() == inside_out and flipped.surface_problem() is flipped.surface_problem()
    # a floor three head sizes below, facing up, half the head's area: no part of it, so it does not make
    # the head read inside out (read on the whole scene, it would: the floor faces the scene's middle)
    half = 0.5 * np.sqrt(0.5 * 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1).sum())
    c, size = V.mean(axis=0), np.ptp(V, axis=0).max()
    floor = np.array([[-half, 0, -half], [half, 0, -half], [half, 0, half], [-half, 0, half]]) + \
        [c[0], V[:, 1].min() - 3 * size, c[2]]
    quad = np.array([[0, 2, 1], [0, 3, 2]]) + len(V)
    assert np.cross(floor[2] - floor[0], floor[1] - floor[0])[1] > 0  # wound to face up, away from the head
    assert surface_problem(np.vstack([V, floor]), np.vstack([F, quad])) is None


def test_cached_edges_and_boundary_are_the_functions_and_frozen(grid):
    from facexfer.mesh import boundary_vertices, edge_counts

    E, counts = grid.edges()
    E0, counts0 = edge_counts(grid.F)
    assert np.array_equal(E, E0) and np.array_equal(counts, counts0) and grid.edges()[0] is E
    assert np.array_equal(grid.boundary_mask(), boundary_vertices(grid.F, grid.n_vertices))
    # a 6 x 5 grid: its 18 outer vertices are on the boundary, its 12 inner ones not
    assert grid.boundary_mask().sum() == 18
    for a in (E, counts, grid.boundary_mask()):
        with pytest.raises(ValueError):
            a[0] = 0


def test_merge_identical_groups_as_numpy_unique_in_the_order_of_first_copies():
    from facexfer.mesh import merge_identical

    P = np.array([[1.0, 2, 3], [0, 0, 0], [1, 2, 3], [-0.0, 0, 0], [5, 5, 5], [0, 0, 0]])
    points, index = merge_identical(P)  # by hand: (1,2,3) first, then the origin (-0.0 is 0.0), then (5,5,5)
    assert points.tolist() == [[1, 2, 3], [0, 0, 0], [5, 5, 5]] and index.tolist() == [0, 1, 0, 1, 2, 1]
    rng = np.random.default_rng(5)
    Q = rng.integers(-3, 4, size=(5000, 3)).astype(np.float64) * 0.5  # many repeats, some -0.0
    Q[rng.random(5000) < 0.1, 0] *= -1.0
    points, index = merge_identical(Q)
    _, first, inverse = np.unique(Q, axis=0, return_index=True, return_inverse=True)
    assert len(points) == len(first) and np.array_equal(np.sort(first), np.sort(np.unique(index, return_index=True)[1]))
    assert np.array_equal(points[index], Q)  # every point is its group's position
    firsts = np.unique(index, return_index=True)[1]
    assert np.all(np.diff(firsts) > 0)  # groups numbered in the order of their first copies
    assert np.array_equal(inverse.ravel()[firsts][index], inverse.ravel())  # the same groups as numpy's
    assert merge_identical(np.zeros((0, 3)))[0].shape == (0, 3)
