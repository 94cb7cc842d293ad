"""Receding-horizon multi-frame LQT (the MPC of the paper, run in a loop).

At each replan the controller takes the current state ``zeta_now`` (``[x; xd]``, [m], [m/s]) and the
task's time index ``t_index`` (in steps of ``dt``), solves the multi-frame LQT of
:mod:`teleassist.control.lqt` over the next ``horizon`` steps and returns an
:class:`~teleassist.control.lqt.LQTPlan` (mean controls, covariances, feedback gains).

Targets come either from whole-task arrays given once (:meth:`MPC.set_targets`, e.g. the output of
a TP-GMM's ``targets(frames, s)``: ``mu (P, N, d)``, ``Q (P, N, d, d)``), from a provider callable
``targets(t_index, T) -> (mu (P, T, d), Q (P, T, d, d))`` (frames moving during the task), or
explicitly per call. Near the end of the task the window is clipped: by default the last target is
held (``end="hold"``), or the horizon shrinks (``end="shrink"``).

Work reused between replans: the system's augmented matrices and per-step buffers (allocated once
per horizon length), whole-task targets validated and fused over frames once, and the backward
Riccati pass, which depends only on the targets in the window and not on the state: replanning from
a new state with the same window (e.g. after the end of the task, or several replans within one
target step) costs only the forward pass.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..errors import InputError
from .lifted import _check_system, double_integrator
from .lqt import LQTPlan, MultiFrameLQT, _as_control_precision, _as_state, _resolve_backend, fuse_frames, warmup

__all__ = ["MPC"]

TargetProvider = Callable[[int, int], tuple[np.ndarray, np.ndarray]]


class MPC:
    """Receding-horizon multi-frame LQT controller.

    Args:
        A, B: discrete system ``(d, d)``, ``(d, D)``; or give ``D`` and ``dt`` [s] for the double
            integrator of :func:`~teleassist.control.lifted.double_integrator`.
        R: control precision (scalar, ``(D, D)``), constant over the task.
        horizon: number of states ``T`` in each plan (``T - 1`` controls), >= 2.
        targets: optional provider ``(t_index, T) -> (mu, Q)`` of world targets and precisions
            for the window starting at ``t_index``.
        method: ``"recursive"`` (default) or ``"batch"``.
        end: ``"hold"`` (window past the task's end repeats the last target) or ``"shrink"``.
        check_inputs: validate every target precision (symmetric PSD) when it enters.
        backend: ``"auto"``, ``"numpy"`` or ``"numba"`` (see :func:`~teleassist.control.lqt.solve_lqt`).
    """

    def __init__(self, A=None, B=None, R=None, horizon: int | None = None, *, D: int | None = None,
                 dt: float | None = None, targets: TargetProvider | None = None, method: str = "recursive",
                 end: str = "hold", check_inputs: bool = True, backend: str = "auto") -> None:
        if A is None and B is None:
            if D is None or dt is None:
                raise InputError("MPC: give the system as A, B or as D and dt (double integrator)")
            A, B = double_integrator(D, dt)
        elif A is None or B is None:
            raise InputError("MPC: give both A and B (or neither, with D and dt)")
        self.A, self.B = _check_system(A, B)
        self.d, self.D = self.B.shape
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise InputError(f"horizon: expected an integer number of steps >= 2, got {horizon!r}")
        self.horizon = int(horizon)
        if R is None:
            raise InputError("R: the control precision is required")
        self._R = _as_control_precision(R, self.D, self.horizon)
        if method not in ("recursive", "batch"):
            raise InputError(f"method: expected 'recursive' or 'batch', got {method!r}")
        if end not in ("hold", "shrink"):
            raise InputError(f"end: expected 'hold' or 'shrink', got {end!r}")
        if targets is not None and not callable(targets):
            raise InputError("targets: expected a callable (t_index, T) -> (mu, Q)")
        self.method, self.end, self.check_inputs = method, end, check_inputs
        self.backend = _resolve_backend(backend)
        if self.backend == "numba":
            warmup()  # compile (or load) the kernels now rather than in the first replan
        self._provider = targets
        self._solvers: dict[int, MultiFrameLQT] = {}
        self._task: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._task_version = 0
        self._cache_key: object = None
        self._cache_fused: tuple | None = None
        self._cache_backward: tuple | None = None
        self._last_window: tuple[np.ndarray, np.ndarray] | None = None
        self._provider_version = 0
        self.last_plan: LQTPlan | None = None
        self.last_t_index: int | None = None
        self.stats = {"plans": 0, "backward_reused": 0}

    # -- targets --------------------------------------------------------------------------------

    def set_targets(self, mu, Q) -> None:
        """Whole-task targets ``mu (P, N, d)`` and precisions ``Q (P, N, d, d)`` (or without ``P``).

        Validated and fused over frames once; each replan then takes its window from them.
        """
        Qs, q, c = fuse_frames(mu, Q, self.d, check=self.check_inputs, backend=self.backend)
        self._task = (Qs, q, c)
        self._task_version += 1
        self._cache_key = None

    @property
    def task_length(self) -> int | None:
        """Number of steps ``N`` of the whole-task targets, if set."""
        return None if self._task is None else self._task[0].shape[0]

    def window(self, t_index: int, N: int) -> np.ndarray:
        """Indices into a task of ``N`` steps of the window that starts at ``t_index``.

        ``end="hold"``: ``min(t_index + k, N - 1)`` for ``k < horizon``; ``end="shrink"``: the
        remaining steps ``t_index .. N - 1`` (at least 2, holding the last target).
        """
        t_index = int(t_index)
        if self.end == "shrink":
            T = max(2, min(self.horizon, N - t_index))
        else:
            T = self.horizon
        return np.minimum(t_index + np.arange(T), N - 1)

    def _solver(self, T: int) -> MultiFrameLQT:
        solver = self._solvers.get(T)
        if solver is None:
            solver = self._solvers[T] = MultiFrameLQT(self.A, self.B, T, backend=self.backend)
        return solver

    def _fused_window(self, t_index: int, mu, Q):
        """Fused targets of the window and a key identifying them (for reusing the backward pass)."""
        if mu is not None or Q is not None:
            if mu is None or Q is None:
                raise InputError("plan: give both mu and Q (or neither)")
            return fuse_frames(mu, Q, self.d, check=self.check_inputs, backend=self.backend), None
        if self._provider is not None:
            mu, Q = self._provider(t_index, self.horizon)
            mu, Q = np.asarray(mu, dtype=float), np.asarray(Q, dtype=float)
            last = self._last_window
            if last is not None and last[0].shape == mu.shape and last[1].shape == Q.shape \
                    and np.array_equal(last[0], mu) and np.array_equal(last[1], Q) and self._cache_fused is not None:
                return self._cache_fused, self._cache_key
            self._last_window = (mu.copy(), Q.copy())
            self._provider_version += 1
            return fuse_frames(mu, Q, self.d, check=self.check_inputs, backend=self.backend), ("provider", self._provider_version)
        if self._task is None:
            raise InputError("plan: no targets (call set_targets, pass a targets provider, or give mu and Q)")
        Qs, q, c = self._task
        idx = self.window(t_index, Qs.shape[0])
        key = ("task", self._task_version, idx[0], idx[-1], idx.shape[0])
        if key == self._cache_key and self._cache_fused is not None:
            return self._cache_fused, key
        return (Qs[idx], q[idx], c[idx]), key

    # -- planning -------------------------------------------------------------------------------

    def plan(self, zeta_now, t_index: int = 0, mu=None, Q=None, full_covariance: bool = False) -> LQTPlan:
        """Replan from the measured state ``zeta_now (d,)`` at task step ``t_index``.

        Args:
            zeta_now: current state ``[x; xd]`` ([m], [m/s]), the plan's ``zeta[0]``.
            t_index: task time index in steps of ``dt`` (used to pick the targets' window).
            mu, Q: explicit window targets ``(P, T, d)``, ``(P, T, d, d)`` (``T <= horizon``
                allowed), overriding the stored ones.
            full_covariance: also compute the lifted covariances.

        Returns:
            The :class:`~teleassist.control.lqt.LQTPlan` for the window (also kept as ``last_plan``).
        """
        if isinstance(t_index, bool) or not isinstance(t_index, (int, np.integer)) or t_index < 0:
            raise InputError(f"t_index: expected a non-negative integer step index, got {t_index!r}")
        zeta_now = _as_state(zeta_now, self.d, "zeta_now")
        (Qs, q, c), key = self._fused_window(int(t_index), mu, Q)
        T = Qs.shape[0]
        if T > self.horizon:
            raise InputError(f"mu: window of {T} steps is longer than the horizon ({self.horizon})")
        solver = self._solver(T)
        R = self._R[: T - 1]
        if self.method == "batch" or full_covariance:
            plan = solver.solve_fused(Qs, q, c, R, zeta_now, self.method, full_covariance)
            self._cache_backward = None  # not computed for this window
        else:
            if key is not None and key == self._cache_key and self._cache_backward is not None:
                X, H_inv = self._cache_backward
                self.stats["backward_reused"] += 1
            else:
                X, H_inv = solver.backward(Qs, q, c, R)
                self._cache_backward = (X, H_inv)
            u, zeta, Sigma_u, Sigma_zeta = solver.forward(X, H_inv, zeta_now)
            plan = LQTPlan(u=u, zeta=zeta, Sigma_u=Sigma_u, Sigma_zeta=Sigma_zeta, gains=X[:, :, : self.d],
                           innovation_cov=H_inv, A=self.A, B=self.B, method="recursive")
        self._cache_key = key
        self._cache_fused = (Qs, q, c)
        self.last_plan, self.last_t_index = plan, int(t_index)
        self.stats["plans"] += 1
        return plan

    def control(self, zeta, t_index: int) -> np.ndarray:
        """Feedback control [m/s^2] at task step ``t_index`` from the last plan (between replans).

        Uses step ``k = t_index - last_t_index`` of the last plan (clipped to its last step):
        ``u = u[k] + gains[k] @ (zeta[k] - zeta)``.
        """
        if self.last_plan is None:
            raise InputError("control: no plan yet (call plan first)")
        k = int(np.clip(int(t_index) - self.last_t_index, 0, self.last_plan.u.shape[0] - 1))
        return self.last_plan.control(k, _as_state(zeta, self.d, "zeta"))
