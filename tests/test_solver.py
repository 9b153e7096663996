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
