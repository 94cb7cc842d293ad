"""QP back-ends of the inverse-dynamics layer: one small class per solver, same call.

Every back-end solves the dense problem of :mod:`teleassist.robot.qpid` (n = nv variables q̈)::

    minimize    ½ q̈ᵀ P q̈ + cᵀ q̈
    subject to  lb ≤ q̈ ≤ ub                   (joint position / velocity limits over a horizon)
                τ_lo − h ≤ M q̈ ≤ τ_hi − h      (torque limits, τ = M q̈ + h eliminated)

and returns ``(x, ok, message)`` with ``x`` a fresh array (not a solver buffer). The native back-ends ("daqp", "proxqp", "quadprog", "osqp") call
each solver's own API with preallocated workspaces and warm starts; ``"qpsolvers:<name>"`` goes
through ``qpsolvers.solve_problem`` (the generic path, rebuilt at every call) and serves as baseline.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping

import numpy as np

from ..errors import InputError

__all__ = ["make_backend", "NATIVE_SOLVERS", "available_solvers"]

_BIG = 1e9  # stands in for an infinite bound where a solver does not accept inf


class _Backend:
    name = "?"

    def __init__(self, n: int, settings: Mapping[str, Any]):
        self.n = n
        self.settings = dict(settings)

    def solve(self, P, c, lb, ub, M, lo, hi):  # pragma: no cover - interface
        raise NotImplementedError


class DAQPBackend(_Backend):
    """DAQP (dual active set, dense) through its ``daqp.Model`` workspace; warm-started by the
    working set it keeps between calls."""

    name = "daqp"

    def __init__(self, n, settings):
        super().__init__(n, settings)
        import daqp

        self._daqp = daqp
        self._model = None
        self._bu = np.empty(3 * n)  # n simple bounds, then the n rows of M (double-sided)
        self._bl = np.empty(3 * n)
        self._sense = np.zeros(2 * n, dtype=np.int32)

    def solve(self, P, c, lb, ub, M, lo, hi):
        n = self.n
        bu, bl = self._bu[: 2 * n], self._bl[: 2 * n]
        bu[:n], bu[n:] = ub, hi
        bl[:n], bl[n:] = lb, lo
        if self._model is None:
            self._model = self._daqp.Model()
            self._model.setup(P, c, M, bu, bl, self._sense)
            s = self._model.settings
            for k, val in self.settings.items():
                s[k] = val
            self._model.settings = s
        else:
            self._model.update(P, c, M, bu, bl)  # (H, f, A, bupper, blower): positional, no keyword parsing
        x, _, exitflag, _ = self._model.solve()
        if exitflag != 1:
            self._model = None  # rebuild next time: a failed workspace is not reused
            return None, False, f"daqp exitflag {exitflag}"
        return x, True, ""


class ProxQPBackend(_Backend):
    """ProxQP dense with box constraints, warm-started with the previous result."""

    name = "proxqp"

    def __init__(self, n, settings):
        super().__init__(n, settings)
        from proxsuite import proxqp

        self._proxqp = proxqp
        self._qp = None

    def solve(self, P, c, lb, ub, M, lo, hi):
        proxqp = self._proxqp
        if self._qp is None:
            qp = proxqp.dense.QP(self.n, 0, self.n, True)
            qp.settings.eps_abs = self.settings.get("eps_abs", 1e-9)
            qp.settings.eps_rel = self.settings.get("eps_rel", 0.0)
            qp.settings.verbose = False
            qp.init(P, c, None, None, M, lo, hi, lb, ub)
            qp.solve()
            # warm start only once a result exists (pin-pointed here: setting it before the first
            # solve segfaults proxsuite 0.8)
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp = qp
        else:
            self._qp.update(P, c, None, None, M, lo, hi, lb, ub)
            self._qp.solve()
        status = self._qp.results.info.status
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            self._qp = None
            return None, False, f"proxqp status {status}"
        return self._qp.results.x.copy(), True, ""  # results.x is proxsuite's buffer: copy


class QuadprogBackend(_Backend):
    """quadprog (Goldfarb–Idnani dual active set, dense); no warm start."""

    name = "quadprog"

    def __init__(self, n, settings):
        super().__init__(n, settings)
        import quadprog

        self._solve = quadprog.solve_qp
        eye = np.eye(n)
        self._C = np.zeros((n, 4 * n))  # constraints Cᵀ x ≥ b
        self._C[:, :n] = eye
        self._C[:, n : 2 * n] = -eye
        self._b = np.zeros(4 * n)
        self._a = np.zeros(n)

    def solve(self, P, c, lb, ub, M, lo, hi):
        n = self.n
        C, b = self._C, self._b
        C[:, 2 * n : 3 * n] = M  # M symmetric: columns = rows
        np.negative(M, out=C[:, 3 * n :])
        b[:n] = lb
        np.negative(ub, out=b[n : 2 * n])
        b[2 * n : 3 * n] = lo
        np.negative(hi, out=b[3 * n :])
        np.clip(b, -_BIG, _BIG, out=b)
        np.negative(c, out=self._a)
        try:
            x = self._solve(P, self._a, C, b, 0)[0]
        except ValueError as e:  # "constraints are inconsistent", "matrix G is not positive definite"
            return None, False, f"quadprog: {e}"
        return x, True, ""


class OSQPBackend(_Backend):
    """OSQP (ADMM, sparse) with the dense pattern set up once, then ``update`` + warm start.

    Needs tight tolerances and polishing: at its defaults (eps 1e-3) torques were seen off by
    several N·m and beyond their bounds.
    """

    name = "osqp"

    def __init__(self, n, settings):
        super().__init__(n, settings)
        import osqp
        from scipy import sparse

        self._osqp, self._sparse = osqp, sparse
        self._solver = None
        iu = np.triu_indices(n)
        # CSC of an upper-triangular dense matrix lists column by column, rows 0..j
        order = np.lexsort((iu[0], iu[1]))
        self._p_rows, self._p_cols = iu[0][order], iu[1][order]
        self._A = np.zeros((2 * n, n))
        self._A[:n] = np.eye(n)
        self._l = np.empty(2 * n)
        self._u = np.empty(2 * n)
        self.settings = {
            "eps_abs": 1e-8,
            "eps_rel": 1e-8,
            "polishing": True,
            "max_iter": 20000,
            "verbose": False,
            "warm_starting": True,
            **self.settings,
        }

    def solve(self, P, c, lb, ub, M, lo, hi):
        n = self.n
        A, l, u = self._A, self._l, self._u
        A[n:] = M
        l[:n], l[n:] = lb, lo
        u[:n], u[n:] = ub, hi
        Px = P[self._p_rows, self._p_cols]
        Ax = A.T.ravel()  # dense CSC: column-major values
        if self._solver is None:
            sp = self._sparse
            Pcsc = sp.csc_matrix((Px, (self._p_rows, self._p_cols)), shape=(n, n))
            Acsc = sp.csc_matrix(np.ones_like(A))
            Acsc.data[:] = Ax
            self._solver = self._osqp.OSQP()
            self._solver.setup(Pcsc, c, Acsc, l, u, **self.settings)
        else:
            self._solver.update(q=c, l=l, u=u, Px=Px, Ax=Ax)
        res = self._solver.solve(raise_error=False)  # failures go through the status
        status = res.info.status
        if status not in ("solved",):
            self._solver = None
            return None, False, f"osqp status {status!r}"
        return res.x, True, ""


class QpsolversBackend(_Backend):
    """The generic path: ``qpsolvers.solve_problem(Problem(P, c, G, h, lb=lb, ub=ub), solver)``."""

    def __init__(self, n, settings, solver: str):
        super().__init__(n, settings)
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise InputError(f"solver: qpsolvers has no solver {solver!r} here (available: {qpsolvers.available_solvers})")
        self._qpsolvers = qpsolvers
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        if solver == "osqp":
            self.settings = {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True, "max_iter": 20000, "verbose": False, **self.settings}
        if solver == "proxqp":
            self.settings = {"eps_abs": 1e-9, "eps_rel": 0.0, **self.settings}

    def solve(self, P, c, lb, ub, M, lo, hi):
        qs = self._qpsolvers
        G = np.vstack([M, -M])
        h = np.concatenate([hi, -lo])
        problem = qs.Problem(P, c, G, h, lb=lb, ub=ub)
        try:
            with warnings.catch_warnings():  # dense → sparse conversion notices of the generic path
                warnings.simplefilter("ignore")
                sol = qs.solve_problem(problem, solver=self.solver, **self.settings)
        except Exception as e:  # solver-specific exceptions: report, the caller falls back
            return None, False, f"{self.name}: {type(e).__name__}: {e}"
        if sol.x is None or not sol.found:
            return None, False, f"{self.name}: no solution found"
        return sol.x, True, ""


NATIVE_SOLVERS = {"daqp": DAQPBackend, "proxqp": ProxQPBackend, "quadprog": QuadprogBackend, "osqp": OSQPBackend}


def available_solvers() -> list[str]:
    """Native back-end names usable here (their Python package imports)."""
    import importlib

    mods = {"daqp": "daqp", "proxqp": "proxsuite", "quadprog": "quadprog", "osqp": "osqp"}
    out = []
    for name, mod in mods.items():
        try:
            importlib.import_module(mod)
            out.append(name)
        except ImportError:
            pass
    return out


def make_backend(solver: str, n: int, settings: Mapping[str, Any] | None = None) -> _Backend:
    """A back-end for ``solver``: a native name or ``"qpsolvers:<name>"``."""
    settings = settings or {}
    if not isinstance(solver, str):
        raise InputError(f"solver: expected a string, got {solver!r}")
    if solver.startswith("qpsolvers:"):
        return QpsolversBackend(n, settings, solver.split(":", 1)[1])
    if solver not in NATIVE_SOLVERS:
        raise InputError(f"solver: unknown solver {solver!r}; choose one of {sorted(NATIVE_SOLVERS)} or 'qpsolvers:<name>'")
    return NATIVE_SOLVERS[solver](n, settings)
