import os
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

import facexfer.solver as solver
from facexfer import CholeskySolver, NotPositiveDefiniteError, SolverError, solve_spd


def laplacian_plus_identity(n=60, seed=0):
    """A random graph Laplacian + I: symmetric positive definite, sparse."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, 4 * n)
    j = rng.integers(0, n, 4 * n)
    W = sp.coo_matrix((rng.random(4 * n), (i, j)), shape=(n, n)).tocsr()
    W = W + W.T
    W.setdiag(0)
    W.eliminate_zeros()
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W + sp.identity(n)).tocsc()


def test_ci_uses_cholmod():
    # scikit-sparse is a hard dependency: a missing CHOLMOD is a broken install, never a silent fallback
    assert solver.default_backend() == "cholmod"
    assert CholeskySolver(sp.identity(3, format="csc")).backend == "cholmod"


@pytest.mark.parametrize("backend", ["cholmod", "scipy"])
def test_hand_computed_2x2(backend):
    A = sp.csc_matrix([[4.0, 1.0], [1.0, 3.0]])
    x = CholeskySolver(A, backend=backend).solve([1.0, 2.0])
    assert np.allclose(x, [1 / 11, 7 / 11], rtol=0, atol=1e-15)


@pytest.mark.parametrize("backend", ["cholmod", "scipy"])
def test_multi_column_matches_dense(backend):
    A = laplacian_plus_identity()
    B = np.random.default_rng(1).standard_normal((A.shape[0], 5))
    X = CholeskySolver(A, backend=backend).solve(B)
    assert X.shape == B.shape
    assert np.allclose(X, np.linalg.solve(A.toarray(), B), rtol=0, atol=1e-10)


def test_backends_agree():
    A = laplacian_plus_identity(200, seed=3)
    b = np.arange(200.0)
    assert np.allclose(solve_spd(A, b, backend="cholmod"), solve_spd(A, b, backend="scipy"), atol=1e-11)


@pytest.mark.parametrize("backend", ["cholmod", "scipy"])
def test_refactor_reuses_analysis(backend):
    A = laplacian_plus_identity()
    s = CholeskySolver(A, backend=backend)
    analysed = s._factor if backend == "cholmod" else None
    A2 = A.copy()
    A2.data = A2.data * 2.0  # same pattern, new values
    b = np.ones(A.shape[0])
    x = s.refactor(A2).solve(b)
    assert np.allclose(A2 @ x, b, atol=1e-10)
    if backend == "cholmod":
        assert s._factor is analysed  # numeric refactorisation of the same symbolic factor
    with pytest.raises(SolverError, match="same sparsity pattern"):
        s.refactor(A + sp.eye(A.shape[0], k=5, format="csc") + sp.eye(A.shape[0], k=-5, format="csc"))


@pytest.mark.parametrize("backend", ["cholmod", "scipy"])
@pytest.mark.parametrize("M", [[[1.0, 2.0], [2.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]], [[-1.0, 0.0], [0.0, 2.0]]])
def test_not_positive_definite(backend, M):
    with pytest.raises(NotPositiveDefiniteError, match=r"matrix \(2x2\) is not positive definite"):
        CholeskySolver(sp.csc_matrix(M), backend=backend)


@pytest.mark.parametrize("mode", ["simplicial", "supernodal", "auto"])
def test_cholmod_modes_solve_refactor_and_refuse_alike(mode):
    A = laplacian_plus_identity(300, seed=4)
    B = np.random.default_rng(2).standard_normal((300, 3))
    s = CholeskySolver(A, mode=mode)
    assert s.mode == mode
    assert np.allclose(s.solve(B), np.linalg.solve(A.toarray(), B), rtol=0, atol=1e-10)
    A2 = A.copy()
    A2.data *= 3.0
    assert np.allclose(s.refactor(A2).solve(B), np.linalg.solve(A2.toarray(), B), rtol=0, atol=1e-10)
    indefinite = (A - 2.0 * A.diagonal().max() * sp.identity(300)).tocsc()
    with pytest.raises(NotPositiveDefiniteError, match=r"matrix \(300x300\) is not positive definite"):
        s.refactor(indefinite)
    # CHOLMOD refactored in place: it would now solve the refused matrix; it refuses until a refactor succeeds
    with pytest.raises(SolverError, match="the last refactor was refused .*; refactor with a positive definite"):
        s.solve(B)
    assert np.allclose(s.refactor(A2).solve(B), np.linalg.solve(A2.toarray(), B), rtol=0, atol=1e-10)
    with pytest.raises(SolverError, match="mode must be 'simplicial', 'supernodal' or 'auto'; got 'dense'"):
        CholeskySolver(A, mode="dense")


def _maps(*paths):
    return [f"7f00-7f10 r-xp 00000000 08:01 1234    {p}\n" for p in paths] + ["7f20-7f30 rw-p 00000000 00:00 0\n"]


@pytest.mark.parametrize("paths, blas, fast", [
    # Debian's reference BLAS beside NumPy's own OpenBLAS (which CHOLMOD does not use)
    (("/venv/site-packages/numpy.libs/libscipy_openblas64_-32a4.so",
      "/usr/lib/x86_64-linux-gnu/blas/libblas.so.3.11.0", "/usr/lib/x86_64-linux-gnu/libcholmod.so.3.0.14"),
     "/usr/lib/x86_64-linux-gnu/blas/libblas.so.3.11.0", False),
    (("/usr/lib/x86_64-linux-gnu/openblas-serial/libopenblas-r0.3.21.so",),
     "/usr/lib/x86_64-linux-gnu/openblas-serial/libopenblas-r0.3.21.so", True),
    (("/opt/conda/lib/libmkl_rt.so.2",), "/opt/conda/lib/libmkl_rt.so.2", True),
    (("/venv/site-packages/scipy.libs/libscipy_openblas-c128ec02.so",), None, False),
])
def test_the_blas_beside_cholmod_is_read_off_the_process_maps(monkeypatch, paths, blas, fast):
    assert solver._blas_file(_maps(*paths)) == blas
    monkeypatch.setattr(solver, "cholmod_blas", lambda: blas)
    solver.supernodal_pays.cache_clear()
    try:
        assert solver.supernodal_pays() is fast
    finally:
        solver.supernodal_pays.cache_clear()


def test_ci_has_a_fast_blas_for_cholmod():
    # ./run.sh installs OpenBLAS where the system's BLAS is the reference one: the fit's large systems are
    # then factored supernodal (docs/method.md)
    path = solver.cholmod_blas()
    if not os.environ.get("CI") and path is None:
        pytest.skip("the BLAS beside CHOLMOD cannot be read here (not Linux)")
    assert path is not None and os.path.exists(path)
    if os.environ.get("CI"):
        assert solver.supernodal_pays(), f"CHOLMOD's BLAS is {path}: ./run.sh should have installed OpenBLAS"


def test_input_errors():
    A = sp.csc_matrix([[2.0, 0.0], [0.0, 2.0]])
    with pytest.raises(SolverError, match="must be a scipy.sparse matrix; got ndarray"):
        CholeskySolver(np.eye(2))
    with pytest.raises(SolverError, match=r"must be square and non-empty; got shape \(2, 3\)"):
        CholeskySolver(sp.csc_matrix(np.ones((2, 3))))
    with pytest.raises(SolverError, match=r"must be symmetric; max \|A - A\^T\| = 1"):
        CholeskySolver(sp.csc_matrix([[2.0, 1.0], [0.0, 2.0]]))
    with pytest.raises(SolverError, match="NaN or inf entries"):
        CholeskySolver(sp.csc_matrix([[np.nan, 0.0], [0.0, 2.0]]))
    with pytest.raises(SolverError, match="backend must be one of"):
        CholeskySolver(A, backend="umfpack")
    s = CholeskySolver(A)
    with pytest.raises(SolverError, match=r"right-hand side must have shape \(2,\) or \(2, k\); got \(3,\)"):
        s.solve(np.ones(3))
    with pytest.raises(SolverError, match="right-hand side has NaN"):
        s.solve([np.inf, 0])


def test_fallback_warns_once(monkeypatch):
    monkeypatch.setattr(solver, "_cholmod", lambda: None)
    monkeypatch.setattr(solver, "_warned_fallback", False)
    A = sp.csc_matrix([[4.0, 1.0], [1.0, 3.0]])
    with pytest.warns(RuntimeWarning, match="falls back to SciPy's SuperLU"):
        s = CholeskySolver(A)
    assert s.backend == "scipy" and repr(s) == "CholeskySolver(n=2, backend='scipy')"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CholeskySolver(A)  # second time: silent
    with pytest.raises(SolverError, match="backend 'cholmod' asked for, but sksparse.cholmod cannot be imported"):
        CholeskySolver(A, backend="cholmod")
