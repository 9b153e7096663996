"""Sparse symmetric positive-definite solves: CHOLMOD when present, SciPy otherwise.

Every factorisation in facexfer goes through :class:`CholeskySolver`, so the
backend is chosen, checked and named in one place. The symbolic analysis (fill
reducing ordering) is done once per sparsity pattern; :meth:`CholeskySolver.refactor`
redoes only the numeric part for a new matrix with the same pattern, which is
what the annealed fit and the per-individual transfer need.
"""

from __future__ import annotations

import functools
import os
import warnings

import numpy as np
import scipy.sparse as sp

from .errors import NotPositiveDefiniteError, SolverError

__all__ = ["CholeskySolver", "solve_spd", "default_backend", "cholmod_blas", "supernodal_pays", "BACKENDS"]

BACKENDS = ("cholmod", "scipy")
_warned_fallback = False
#: Names in the file of a BLAS that does dense blocks fast (threaded or not): with one, CHOLMOD's supernodal
#: factorisation beats its simplicial one on the fit's large systems (docs/method.md).
FAST_BLAS = ("openblas", "mkl", "blis")


def _cholmod():
    """The ``sksparse.cholmod`` module, or None if it cannot be imported."""
    try:
        # `import sksparse` alone does not load the cholmod extension.
        import sksparse.cholmod as cholmod
    except ImportError:
        return None
    return cholmod


def default_backend() -> str:
    """``"cholmod"`` if scikit-sparse's CHOLMOD imports, else ``"scipy"``."""
    return "cholmod" if _cholmod() is not None else "scipy"


def cholmod_blas() -> str | None:
    """The file of the BLAS library in this process beside CHOLMOD (the system's ``libblas.so.3`` as the
    loader resolved it), or None where that cannot be read (not Linux, or no CHOLMOD)."""
    if _cholmod() is None:
        return None
    try:
        with open("/proc/self/maps") as f:
            return _blas_file(f)
    except OSError:
        return None


def _blas_file(maps) -> str | None:
    """The system BLAS among the lines of a ``/proc/<pid>/maps``, leaving out the one NumPy's and SciPy's wheels
    carry for themselves (in a ``*.libs`` folder), which CHOLMOD does not use."""
    paths = {line.split(maxsplit=5)[-1].strip() for line in maps if "/" in line}
    for path in sorted(paths):
        folder, name = os.path.split(path)
        if not folder.endswith(".libs") and name.startswith(("libblas", "libopenblas", "libmkl_rt", "libblis")):
            return path
    return None


@functools.cache  # the process's libraries do not change
def supernodal_pays() -> bool:
    """True when CHOLMOD's BLAS is one of :data:`FAST_BLAS`: then a large system with much fill (the fit's
    bending systems) factors faster supernodal; with the reference BLAS, or one that cannot be told, simplicial
    is (docs/method.md)."""
    path = cholmod_blas()
    return path is not None and any(k in path.lower() for k in FAST_BLAS)


def _resolve_backend(backend: str) -> str:
    global _warned_fallback
    if backend not in ("auto",) + BACKENDS:
        raise SolverError(f"backend must be one of 'auto', 'cholmod', 'scipy'; got {backend!r}")
    if backend == "cholmod" and _cholmod() is None:
        raise SolverError("backend 'cholmod' asked for, but sksparse.cholmod cannot be imported; "
                          "install scikit-sparse (needs SuiteSparse, e.g. apt install libsuitesparse-dev)")
    if backend == "auto":
        backend = default_backend()
        if backend == "scipy" and not _warned_fallback:
            _warned_fallback = True
            warnings.warn("sksparse.cholmod is not available; facexfer falls back to SciPy's SuperLU, "
                          "which is several times slower. Install scikit-sparse for CHOLMOD.",
                          RuntimeWarning, stacklevel=3)
    return backend


#: CHOLMOD's fill-reducing orderings (sksparse's ``ordering_method``).
ORDERINGS = ("default", "natural", "amd", "metis", "nesdis", "colamd", "best")


def _check_matrix(A, name: str) -> sp.csc_matrix:
    if not sp.issparse(A):
        raise SolverError(f"{name} must be a scipy.sparse matrix; got {type(A).__name__}")
    if np.iscomplexobj(A.data):
        raise SolverError(f"{name} must be real; got {A.dtype} entries")
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise SolverError(f"{name} must be square and non-empty; got shape {A.shape}")
    A = sp.csc_matrix(A, dtype=np.float64)
    A.sum_duplicates()
    A.sort_indices()
    if not np.isfinite(A.data).all():
        raise SolverError(f"{name} has NaN or inf entries")
    asym = abs(A - A.T)
    scale = abs(A).max() if A.nnz else 0.0
    if asym.nnz and asym.max() > 1e-10 * scale:
        raise SolverError(f"{name} must be symmetric; max |A - A^T| = {asym.max():.3g} "
                          f"(max |A| = {scale:.3g})")
    return A


class CholeskySolver:
    """Factor a sparse symmetric positive-definite matrix once; solve many right-hand sides.

    Parameters
    ----------
    A : (n, n) scipy.sparse matrix
        Symmetric positive definite.
    backend : {"auto", "cholmod", "scipy"}
        ``"auto"`` uses CHOLMOD when ``sksparse.cholmod`` imports and otherwise
        SciPy's SuperLU with a one-time warning.
    ordering : str
        CHOLMOD's fill-reducing ordering (``"default"``, ``"nesdis"``, ``"metis"``,
        ``"amd"``...); ``"nesdis"`` factors the fit's 2-ring systems about 40% faster.
    mode : {"simplicial", "supernodal", "auto"}
        CHOLMOD's factorisation kind. Simplicial LDL' is the default: fastest on facexfer's
        systems but the fit's large bending ones, which factor faster supernodal where
        CHOLMOD has a fast BLAS (:func:`supernodal_pays`; the fit's 11k-vertex system in
        45 ms against 80 ms with OpenBLAS, 93 against 81 ms with the reference BLAS).
        Positive definiteness is checked on the pivots either way.

    Attributes
    ----------
    backend : str
        The backend in use, ``"cholmod"`` or ``"scipy"``.
    mode : str
        CHOLMOD's factorisation kind asked for (``mode``), or ``"lu"`` for SciPy's SuperLU.
    n : int
        Size of the system.

    Raises
    ------
    SolverError
        ``A`` is not a square, finite, symmetric sparse matrix.
    NotPositiveDefiniteError
        ``A`` is symmetric but not positive definite.
    """

    def __init__(self, A, backend: str = "auto", ordering: str = "default", mode: str = "simplicial"):
        if ordering not in ORDERINGS:
            raise SolverError(f"ordering must be one of {', '.join(ORDERINGS)}; got {ordering!r}")
        if mode not in ("simplicial", "supernodal", "auto"):
            raise SolverError(f"mode must be 'simplicial', 'supernodal' or 'auto'; got {mode!r}")
        self.backend = _resolve_backend(backend)
        self.mode = mode if self.backend == "cholmod" else "lu"
        A = _check_matrix(A, "A")
        self.n = A.shape[0]
        self._pattern = (A.indptr.copy(), A.indices.copy())
        self._factor = None
        self._refused = None  # why the last refactor failed: the factor is then of no matrix the caller has
        if self.backend == "cholmod":
            self._factor = _cholmod().analyze(A, mode=mode, ordering_method=ordering)
        self._factorize(A)

    def __repr__(self) -> str:
        return f"CholeskySolver(n={self.n}, backend={self.backend!r})"

    def _factorize(self, A: sp.csc_matrix) -> None:
        if self.backend == "cholmod":
            cholmod = _cholmod()
            try:
                self._factor.cholesky_inplace(A)
            except cholmod.CholmodNotPositiveDefiniteError as exc:
                raise NotPositiveDefiniteError(f"matrix ({self.n}x{self.n}) is not positive definite "
                                               f"(CHOLMOD: {exc})") from None
            # a simplicial LDL' factorisation succeeds on an indefinite matrix: check its pivots
            pivots = self._factor.D()
            if not (pivots > 0).all():
                raise NotPositiveDefiniteError(f"matrix ({self.n}x{self.n}) is not positive definite "
                                               f"(CHOLMOD pivot {pivots.min():.3g} <= 0)")
        else:
            from scipy.sparse.linalg import splu

            # symmetric mode, no pivoting: U's diagonal holds the pivots of
            # symmetric elimination, all positive exactly when A is SPD
            try:
                lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True})
            except RuntimeError as exc:  # exactly singular
                raise NotPositiveDefiniteError(f"matrix ({self.n}x{self.n}) is not positive definite "
                                               f"(SuperLU: {exc})") from None
            pivots = lu.U.diagonal()
            if not (pivots > 0).all():
                raise NotPositiveDefiniteError(f"matrix ({self.n}x{self.n}) is not positive definite "
                                               f"(SuperLU pivot {pivots.min():.3g} <= 0)")
            self._factor = lu

    def refactor(self, A, check: bool = True) -> "CholeskySolver":
        """Numeric refactorisation for a new matrix with the same sparsity pattern.

        Reuses the symbolic analysis. Returns ``self``. ``check=False`` skips the
        symmetry and finiteness checks, for callers that build ``A`` symmetric
        in canonical CSC form by construction (positive definiteness is always checked).
        """
        A = _check_matrix(A, "A") if check or getattr(A, "format", None) != "csc" else A
        indptr, indices = self._pattern
        if A.shape[0] != self.n or not (np.array_equal(A.indptr, indptr) and np.array_equal(A.indices, indices)):
            raise SolverError("refactor needs a matrix with the same sparsity pattern as the one analysed; "
                              "build a new CholeskySolver for a new pattern")
        # CHOLMOD refactors in place: a refused matrix leaves its factor behind, so solve refuses until a refactor
        # succeeds (SuperLU's would keep the old one; the two backends behave alike)
        self._refused = None
        try:
            self._factorize(A)
        except BaseException as exc:  # refused, or stopped halfway (CHOLMOD's own error, Ctrl-C): no usable factor
            self._refused = str(exc) or type(exc).__name__
            raise
        return self

    def solve(self, b) -> np.ndarray:
        """Solve ``A x = b`` for ``b`` of shape (n,) or (n, k); returns the same shape.

        Raises
        ------
        SolverError
            ``b`` is not real, finite and of shape (n,) or (n, k), or the last :meth:`refactor` failed.
        """
        if self._refused is not None:
            raise SolverError(f"the last refactor was refused ({self._refused}); refactor with a positive definite "
                              f"matrix before solving")
        if np.iscomplexobj(b):
            raise SolverError("right-hand side must be real; got complex entries")
        try:
            b = np.asarray(b, dtype=np.float64)
        except (TypeError, ValueError):
            raise SolverError(f"right-hand side must be an array of numbers; got {type(b).__name__}") from None
        if b.ndim not in (1, 2) or b.shape[0] != self.n:
            raise SolverError(f"right-hand side must have shape ({self.n},) or ({self.n}, k); got {b.shape}")
        if not np.isfinite(b).all():
            raise SolverError("right-hand side has NaN or inf entries")
        if self.backend == "cholmod":
            return np.asarray(self._factor(b)).reshape(b.shape)
        return self._factor.solve(np.ascontiguousarray(b)).reshape(b.shape)


def solve_spd(A, b, backend: str = "auto") -> np.ndarray:
    """One-off solve of ``A x = b`` with ``A`` sparse symmetric positive definite.

    Parameters
    ----------
    A : (n, n) scipy.sparse matrix
        Symmetric positive definite.
    b : (n,) or (n, k) array_like
        One right-hand side, or k of them as columns.
    backend : str
        As for :class:`CholeskySolver` ("auto": CHOLMOD when scikit-sparse is installed).

    Returns
    -------
    (n,) or (n, k) ndarray of float64
        ``x``, shaped as ``b``.

    Raises
    ------
    See :class:`CholeskySolver`.
    """
    return CholeskySolver(A, backend=backend).solve(b)
