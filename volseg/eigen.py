"""The k smallest eigenpairs of ``M f = λ C f`` (paper eq. 11).

M is symmetric positive semi-definite with the constants in its kernel, C symmetric
positive definite.  All solvers return C-orthonormal eigenvectors (``FᵀCF = I``,
``FᵀMF = diag(λ)``, eq. 12), eigenvalues ascending, and check the backward errors
``‖M f − λ C f‖ / ((‖M‖ + |λ| ‖C‖) ‖f‖)`` (:func:`residuals`).

Solvers (``EigenParams.solver``), measured in ``benchmarks/bench_eigen.py``:

``arpack-pardiso`` (the default, ``auto``, up to ~300k unknowns; ``arpack-cholmod`` without MKL)
    ARPACK shift-invert (``eigsh(..., sigma=-s)``) with one MKL PARDISO factor of the
    shifted operator (``pypardiso``).
``lobpcg-pardiso``, ``lobpcg-cholmod``
    Block LOBPCG whose preconditioner is an exact solve with the shifted operator
    ``K = M + s C`` (``s`` a small positive shift so K is positive definite),
    factorised once by CHOLMOD (``cholespy``).  With that preconditioner LOBPCG is a
    block shift-invert iteration with Rayleigh–Ritz acceleration: every iteration
    solves for the whole block at once, so the factor is reused for many right-hand
    sides instead of ARPACK's one-vector-at-a-time solves.
``lobpcg-amg``
    LOBPCG preconditioned by a smoothed-aggregation AMG hierarchy (``pyamg``) of K;
    no factor, so it fits where a direct factor does not.  The constant vector is
    deflated (passed as a constraint) since it is known exactly.
``scipy``
    ARPACK shift-invert with SuperLU — scipy only, always available, slow.
"""

from __future__ import annotations

import ctypes
import logging
import os
import time
from functools import lru_cache
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .errors import NumericalError
from .params import EigenParams

log = logging.getLogger(__name__)

#: Unknowns up to which 'auto' uses the CHOLMOD factor (beyond: AMG-preconditioned LOBPCG).
DIRECT_LIMIT = 300_000


def _shift(stiffness: sp.csr_matrix, mass: sp.csr_matrix) -> float:
    """A positive shift far below the smallest non-zero eigenvalue yet safe for Cholesky."""
    ratio = np.median(stiffness.diagonal() / mass.diagonal())
    return 1e-6 * float(ratio)


@lru_cache(maxsize=1)
def _pardiso_library():
    """pypardiso's handle on MKL's ``pardiso``, made once per process.

    pypardiso looks for ``mkl_rt`` with ``ctypes.util.find_library`` and, failing that (as in
    a venv), with a recursive glob over ``sys.prefix`` (0.3–0.5 s); the ``mkl`` wheel puts it in
    ``sys.prefix/lib``, so we look there first and hand it over in ``PYPARDISO_MKL_RT``.
    """
    import glob
    import sys

    if "PYPARDISO_MKL_RT" not in os.environ:
        found = sorted(glob.glob(os.path.join(sys.prefix, "lib", "libmkl_rt.so*")), key=len)
        if found:
            os.environ["PYPARDISO_MKL_RT"] = found[0]
    _reproducible_mkl(os.environ.get("PYPARDISO_MKL_RT"))
    import pypardiso

    return pypardiso.PyPardisoSolver(mtype=PardisoSolver._MTYPE)


def _reproducible_mkl(path: str | None) -> None:
    """MKL's conditional numerical reproducibility (``MKL_CBWR_Set(MKL_CBWR_AUTO)``), before any MKL call.

    With several threads PARDISO's solves were not bitwise repeatable (2 of 30 right-hand
    sides differed), ARPACK turned that into eigenvectors differing at 1e-13, and near-ties in
    the hierarchy of splits into segmentations that moved between runs of the benchmark (up
    to 0.005 on its averages).  Costs no measurable time (``benchmarks/bench_eigen.py``).
    """
    if not path or os.environ.get("MKL_CBWR"):  # MKL reads a user's MKL_CBWR itself
        return
    try:
        cbwr_set = ctypes.CDLL(path).MKL_CBWR_Set  # the C interface (mkl_cbwr_set is Fortran's)
    except (OSError, AttributeError) as exc:
        log.warning("MKL reproducible mode not set (%s)", exc)
        return
    cbwr_set.argtypes, cbwr_set.restype = [ctypes.c_int], ctypes.c_int
    status = cbwr_set(2)  # MKL_CBWR_AUTO
    if status != 0:
        log.warning("MKL refused reproducible mode (MKL_CBWR_Set returned %d)", status)


class PardisoSolver:
    """``K⁻¹ B`` through one MKL PARDISO factor of K (real SPD, upper triangle).

    MKL's ``pardiso`` is called directly through the library handle that ``pypardiso``
    opens, with the parameters set explicitly (``iparm[0] = 1``): METIS ordering, no
    iterative refinement, no weighted matching.  pypardiso's own call leaves all
    parameters to MKL's defaults and rebuilds the 1-based index arrays on every call;
    that made a single solve 5× slower on our matrices (0.105 s against 0.020 s at 47k
    unknowns, ``benchmarks/bench_eigen.py``), and ARPACK makes ~40 of them.
    """

    #: 1-based iparm entries we set (MKL PARDISO reference, "pardiso iparm parameter").
    _IPARM = {
        1: 1,  # use the values below, not MKL's defaults
        2: 3,  # nested dissection ordering (METIS, OpenMP-parallel: 0.8 s instead of 1.3 s at 47k)
        8: 0,  # no iterative refinement (K is SPD; the residual is checked afterwards)
        10: 8,  # pivot perturbation 1e-8 (unused for SPD, set for completeness)
        13: 0,  # no weighted matching (symmetric positive definite)
        35: 0,  # 1-based ia/ja
    }
    _MTYPE = 2  # real symmetric positive definite

    def __init__(self, matrix: sp.csr_matrix):
        upper = sp.triu(matrix, format="csr")
        upper.sort_indices()
        self.n = upper.shape[0]
        self._data = np.ascontiguousarray(upper.data, dtype=np.float64)
        self._ia = (upper.indptr + 1).astype(np.int32)
        self._ja = (upper.indices + 1).astype(np.int32)
        self._lib = _pardiso_library()
        self._pt = np.zeros(64, dtype=np.int64)
        self._iparm = np.zeros(64, dtype=np.int32)
        for k, v in self._IPARM.items():
            self._iparm[k - 1] = v
        self._perm = np.zeros(0, dtype=np.int32)
        self._call(12, np.zeros((self.n, 1), order="F"))  # analysis + numerical factorisation

    def _call(self, phase: int, rhs: np.ndarray) -> np.ndarray:
        ct = ctypes
        i32, f64 = ct.POINTER(ct.c_int32), ct.POINTER(ct.c_double)
        x = np.zeros_like(rhs, order="F")
        error = ct.c_int32(0)
        self._lib._mkl_pardiso(
            self._pt.ctypes.data_as(ct.POINTER(ct.c_int64)),
            ct.byref(ct.c_int32(1)), ct.byref(ct.c_int32(1)),  # maxfct, mnum
            ct.byref(ct.c_int32(self._MTYPE)), ct.byref(ct.c_int32(phase)), ct.byref(ct.c_int32(self.n)),
            self._data.ctypes.data_as(f64), self._ia.ctypes.data_as(i32), self._ja.ctypes.data_as(i32),
            self._perm.ctypes.data_as(i32), ct.byref(ct.c_int32(rhs.shape[1])),
            self._iparm.ctypes.data_as(i32), ct.byref(ct.c_int32(0)),  # msglvl
            rhs.ctypes.data_as(f64), x.ctypes.data_as(f64), ct.byref(error),
        )
        if error.value != 0:
            raise NumericalError(f"PARDISO error {error.value} (phase {phase}; -4: zero pivot, -2: out of memory)")
        return x

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = np.asfortranarray(rhs, dtype=np.float64)
        one = b.ndim == 1
        x = self._call(33, b.reshape(self.n, -1, order="F"))
        return x[:, 0] if one else np.ascontiguousarray(x)

    def __del__(self):  # release MKL's memory for the factor
        try:
            self._call(-1, np.zeros((self.n, 1), order="F"))
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def direct_backends() -> list[str]:
    """Direct factorisations importable here, fastest first."""
    out = []
    for name, module in (("pardiso", "pypardiso"), ("cholmod", "cholespy")):
        try:
            __import__(module)
            out.append(name)
        except ImportError:  # pragma: no cover - depends on the installation
            pass
    return out


class CholmodSolver:
    """``K⁻¹ B`` for a block ``B`` through one CHOLMOD factor of K (cholespy)."""

    def __init__(self, matrix: sp.csr_matrix):
        from cholespy import CholeskySolverD, MatrixType

        coo = sp.tril(matrix).tocoo()
        self.n = matrix.shape[0]
        self._solver = CholeskySolverD(
            self.n,
            np.ascontiguousarray(coo.row, dtype=np.int32),
            np.ascontiguousarray(coo.col, dtype=np.int32),
            np.ascontiguousarray(coo.data, dtype=np.float64),
            MatrixType.COO,
        )

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(rhs, dtype=np.float64)
        x = np.empty_like(b)
        self._solver.solve(b, x)
        return x


def _constant_vector(mass: sp.csr_matrix) -> np.ndarray:
    one = np.ones(mass.shape[0])
    return one / np.sqrt(one @ (mass @ one))


def _start_block(n: int, size: int, rng) -> np.ndarray:
    return rng.standard_normal((n, size))


def _finalise(stiffness, mass, vals, vecs, k):
    order = np.argsort(vals)[:k]
    vals, vecs = vals[order], vecs[:, order]
    # C-orthonormalise (LOBPCG/ARPACK are close already) and Rayleigh–Ritz once more
    gram = vecs.T @ (mass @ vecs)
    chol = np.linalg.cholesky(0.5 * (gram + gram.T))
    vecs = np.linalg.solve(chol, vecs.T).T
    small = vecs.T @ (stiffness @ vecs)
    theta, rot = np.linalg.eigh(0.5 * (small + small.T))
    vecs = vecs @ rot
    # a sign convention makes results reproducible: largest |entry| positive
    idx = np.argmax(np.abs(vecs), axis=0)
    vecs *= np.sign(vecs[idx, np.arange(vecs.shape[1])])
    return theta, vecs


def canonical_null_space(
    stiffness: sp.spmatrix, mass: sp.spmatrix, vals: np.ndarray, vecs: np.ndarray, tol: float = 1e-9
) -> tuple[np.ndarray, np.ndarray, int]:
    """Eigenvectors of a multiple zero eigenvalue in a basis fixed by the shape, not by the solver.

    A shape in ``c`` pieces (unconnected parts of the stiffness matrix's graph) has a
    ``c``-fold zero eigenvalue whose eigenspace holds the functions constant on each
    piece.  A solver returns *some* orthonormal basis of it, and which one turns on
    round-off: a change in the last bit of the input, the library version or the
    order of the unknowns rotates it, and the segmentation (which scales every mode
    to unit RMS on its own) moves with it — a PSB bearing's Cut Discrepancy went from
    0.48 to 0.56 between two runs of the same points.  This replaces the ``z``
    leading eigenvectors whose |λ| is below ``tol`` × the median diagonal ratio of
    the matrices by the constant, then the indicator of each piece, largest mass
    first (ties: the piece holding the lowest unknown), mass-orthonormalised in that
    order by Gram–Schmidt — the same functions on every run.

    Parameters
    ----------
    stiffness : (n, n) sparse, symmetric positive semi-definite
    mass : (n, n) sparse, symmetric positive definite
    vals : (k,) float64, ascending
    vecs : (n, k) float64, mass-orthonormal

    Returns
    -------
    vals, vecs
        Copies with the ``z`` zero modes replaced (their eigenvalues set to 0).
    replaced : int
        ``z``; 0 when fewer than two eigenvalues are zero, or when the stiffness has fewer
        pieces than zero eigenvalues (a kernel not made of the pieces' constants: left
        as the solver gave it, with a warning).
    """
    from scipy.sparse.csgraph import connected_components

    vals = np.asarray(vals, dtype=np.float64)
    ratio = float(np.median(stiffness.diagonal() / mass.diagonal()))
    zero = np.abs(vals) <= tol * ratio
    z = int(np.argmin(zero)) if not zero.all() else int(zero.size)
    if z < 2:
        return vals, vecs, 0
    # the pieces of the matrix's graph (a stored zero counts as an edge: at worst two pieces
    # count as one, and the kernel is then left alone below)
    count, piece = connected_components(stiffness, directed=False)
    if count < z:
        # (pieces of Ω a grid spacing apart are one piece of the B-splines' graph, their supports overlap,
        # and the segmentation stage, which counts Ω's own pieces, may report more)
        log.warning("%d eigenvalues are zero, but the matrices' graph has only %d connected pieces (pieces of Ω "
                    "that the B-splines' supports join, coupled weakly): the kernel is left as the solver gave it",
                    z, count)
        return vals, vecs, 0
    unit_mass = np.asarray(mass @ np.ones(mass.shape[0])).ravel()
    piece_mass = np.bincount(piece, weights=unit_mass, minlength=count)
    order = np.argsort(-piece_mass, kind="stable")  # pieces are numbered by their lowest unknown
    basis = [_constant_vector(mass)]
    for p in order[: z - 1]:
        e = (piece == p).astype(np.float64)
        for _ in range(2):  # Gram–Schmidt twice: orthogonal to round-off
            for b in basis:
                e -= (b @ (mass @ e)) * b
        basis.append(e / np.sqrt(e @ (mass @ e)))
    vals, vecs = vals.copy(), np.array(vecs, dtype=np.float64, copy=True)
    vecs[:, :z] = np.column_stack(basis)
    vals[:z] = 0.0
    return vals, vecs, z


def _norm_inf(matrix: sp.spmatrix) -> float:
    return float(abs(matrix).sum(axis=1).max())


def residuals(stiffness, mass, vals, vecs) -> np.ndarray:
    """Backward errors ``‖M f − λ C f‖ / ((‖M‖ + |λ| ‖C‖) ‖f‖)`` (∞-norms of the matrices).

    Scaled by the matrices, not by ``‖M f‖ + ‖λ C f‖``: for the (near-)zero eigenvalues of a
    shape with several parts (one per part) both of those are round-off, and their ratio is
    meaningless (it came out as 1 on a 14-part PSB model whose pairs were exact).
    """
    mv = stiffness @ vecs
    cv = (mass @ vecs) * vals
    num = np.linalg.norm(mv - cv, axis=0)
    den = (_norm_inf(stiffness) + np.abs(vals) * _norm_inf(mass)) * np.linalg.norm(vecs, axis=0)
    return num / np.maximum(den, 1e-300)


#: Below this many unknowns per block vector scipy's LOBPCG switches to a dense solver that
#: refuses constraints; we solve such small problems densely ourselves.
_LOBPCG_MIN_RATIO = 5


def _dense_smallest(stiffness, mass, k):
    """The k smallest pairs of a small problem by dense ``eigh`` (exact; n is a few hundred)."""
    import scipy.linalg

    return scipy.linalg.eigh(stiffness.toarray(), mass.toarray(), subset_by_index=[0, k - 1])


def _lobpcg(stiffness, mass, k, precondition, tol, progress, constraint=None, max_iter=200):
    n = stiffness.shape[0]
    rng = np.random.default_rng(0)
    size = min(n - 1, k + max(4, k // 2))  # a few guard vectors speed convergence
    if n < _LOBPCG_MIN_RATIO * (size + (0 if constraint is None else constraint.shape[1])):
        if constraint is None:
            vals, vecs = _dense_smallest(stiffness, mass, k)
        else:  # the constraint is the constant, the smallest pair: skip it
            vals, vecs = _dense_smallest(stiffness, mass, k + 1)
            vals, vecs = vals[1:], vecs[:, 1:]
        return vals, vecs, 0
    x = _start_block(n, size, rng)
    op = sla.LinearOperator((n, n), matvec=precondition, matmat=precondition, dtype=np.float64)
    vals, vecs, hist = sla.lobpcg(
        stiffness,
        x,
        B=mass,
        M=op,
        Y=constraint,
        tol=tol,
        maxiter=max_iter,
        largest=False,
        retResidualNormsHistory=True,
    )
    return vals, vecs, len(hist)


def _lobpcg_deflated(stiffness, mass, k, precondition, tol, progress, max_iter=200):
    """LOBPCG for the k − 1 smallest non-constant pairs, the known constant pair prepended.

    The constant is exactly in the kernel when the basis reproduces constants; passing
    it as a constraint keeps LOBPCG's Rayleigh–Ritz away from a near-singular Gram
    matrix.  For the 'paper' basis λ0 is not 0, and deflation would be wrong: there
    the constant is not an eigenvector, so we do not deflate.
    """
    const = _constant_vector(mass)[:, None]
    if np.abs(stiffness @ const).max() > 1e-8 * abs(stiffness.diagonal()).max():
        return _lobpcg(stiffness, mass, k, precondition, tol, progress, max_iter=max_iter)
    vals, vecs, iterations = _lobpcg(stiffness, mass, k - 1, precondition, tol, progress, const, max_iter)
    return np.concatenate([[0.0], vals]), np.concatenate([const, vecs], axis=1), iterations


def _start_vector(n: int) -> np.ndarray:
    """ARPACK's start vector, the same on every call (ARPACK's own comes from a generator whose
    state depends on the calls made before in the process)."""
    return np.random.default_rng(0).standard_normal(n)


def solve_eigenpairs(
    stiffness: sp.csr_matrix,
    mass: sp.csr_matrix,
    params: EigenParams = EigenParams(),
    progress: Callable[[float, str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The ``params.k`` smallest eigenpairs of ``stiffness f = λ mass f``.

    Parameters
    ----------
    stiffness : (n, n) sparse, symmetric positive semi-definite (M)
    mass : (n, n) sparse, symmetric positive definite (C)
    params : EigenParams
        ``k``, ``solver`` and ``tol`` are used.

    Returns
    -------
    eigenvalues : (k,) float64, ascending
    eigenvectors : (n, k) float64, C-orthonormal
    info : dict
        solver, iterations, seconds of factorisation and iteration, max residual.
    """
    progress = progress or (lambda f, m: None)
    n = stiffness.shape[0]
    k = min(params.k, n - 1)
    if k < 2:
        raise NumericalError(f"only {n} unknowns: too few for {params.k} eigenpairs", where="grid")
    if params.solver != "auto":
        return _solve_with(params.solver, stiffness, mass, params, k, progress)
    # 'auto': the fastest sound candidate; if it fails (a factorisation refused, no
    # convergence), the next one — a job should not fail because one backend did.
    candidates = [f"arpack-{b}" for b in direct_backends()] if n <= DIRECT_LIMIT else []
    candidates += ["lobpcg-amg", "scipy"] if n > DIRECT_LIMIT else ["scipy"]
    failures = []
    for solver in candidates:
        try:
            vals, vecs, info = _solve_with(solver, stiffness, mass, params, k, progress)
        except Exception as exc:  # noqa: BLE001 - any backend failure moves on to the next
            log.warning("eigensolver %s failed (%s); trying the next one", solver, exc)
            failures.append(f"{solver}: {exc}")
            continue
        info["fallbacks"] = failures
        return vals, vecs, info
    raise NumericalError("every eigensolver failed: " + "; ".join(failures))


def _solve_with(solver, stiffness, mass, params, k, progress):
    """One named solver (see module doc); raises on failure."""
    n = stiffness.shape[0]
    shift = _shift(stiffness, mass)
    shifted = (stiffness + shift * mass).tocsr()
    t0 = time.perf_counter()
    info: dict = {"solver": solver, "shift": shift}
    iterations = 0
    method, _, backend = solver.partition("-")
    if backend in ("cholmod", "pardiso"):
        factor = (PardisoSolver if backend == "pardiso" else CholmodSolver)(shifted)
        t1 = time.perf_counter()
        progress(0.2, "factorised")
        if method == "lobpcg":
            vals, vecs, iterations = _lobpcg_deflated(stiffness, mass, k, factor.solve, params.tol, progress)
        else:
            op = sla.LinearOperator((n, n), matvec=factor.solve, dtype=np.float64)
            vals, vecs = sla.eigsh(stiffness, k=k, M=mass, sigma=-shift, which="LM", OPinv=op, tol=params.tol,
                                   v0=_start_vector(n))
    elif solver == "lobpcg-amg":
        import pyamg

        ml = pyamg.smoothed_aggregation_solver(shifted, symmetry="symmetric", max_coarse=2000)
        amg = ml.aspreconditioner(cycle="V")
        t1 = time.perf_counter()

        def precondition(block):
            block = np.atleast_2d(block.T).T if block.ndim == 1 else block
            out = np.column_stack([amg @ block[:, j] for j in range(block.shape[1])])
            return out

        vals, vecs, iterations = _lobpcg_deflated(stiffness, mass, k, precondition, params.tol, progress, 500)
    elif solver == "scipy":
        t1 = time.perf_counter()
        vals, vecs = sla.eigsh(stiffness.tocsc(), k=k, M=mass.tocsc(), sigma=-shift, which="LM", tol=params.tol * 1e-2,
                               v0=_start_vector(n))
    else:  # pragma: no cover - validated by the params model
        raise ValueError(solver)
    t2 = time.perf_counter()
    vals, vecs = _finalise(stiffness, mass, np.asarray(vals), np.asarray(vecs), k)
    vals, vecs, canonical = canonical_null_space(stiffness, mass, vals, vecs)
    res = residuals(stiffness, mass, vals, vecs)
    info.update(
        {
            "iterations": int(iterations),
            "seconds_factor": t1 - t0,
            "seconds_iterate": t2 - t1,
            "max_residual": float(res[1:].max()),
            "canonical_zero_modes": int(canonical),
        }
    )
    worst = float(res[1:].max()) if k > 1 else 0.0
    if not np.isfinite(vals).all() or worst > max(1e3 * params.tol, 1e-4):
        raise NumericalError(f"eigensolver {solver} did not converge (max relative residual {worst:.2e})")
    log.info("eigenpairs: %s", info)
    return vals, vecs, info
