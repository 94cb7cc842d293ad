"""Compiled (numba) pieces of :meth:`teleassist.sim.world.World.step`: the elementwise arithmetic
between its Pinocchio calls, in one call each instead of ~15 numpy calls on vectors of ~25 entries.

Every kernel performs the floating-point operations of the numpy code it replaces, element by
element and in the same order (one IEEE multiplication and one IEEE addition or subtraction where
numpy makes a temporary of the product), so it returns the same numbers bit for bit: compiled
without ``fastmath``, so LLVM neither reassociates nor contracts a product and a sum into a fused
multiply-add (no ``vfmadd`` in the generated code: tests/test_fast_paths.py checks the assembly and
compares with the numpy code on random inputs). Without numba :class:`World` runs the numpy code.
"""

from __future__ import annotations

import math

from .._numba import HAVE_NUMBA, njit  # numba or its stand-in (TELEASSIST_NUMBA=0: off)

__all__ = ["HAVE_NUMBA", "generalized_forces", "advance_velocity", "feet_within"]


@njit(cache=True, nogil=True)
def generalized_forces(tau_r, v, joint_damping, has_damping, valve_v, valve_damping, tau_full):  # pragma: no cover - compiled
    """``tau_full`` (nv,) ← the robot's torques ``tau_r`` (nv_r,) on the leading entries, minus the
    viscous joint damping ``joint_damping ⊙ v[:nv_r]`` when ``has_damping``, zero elsewhere, minus each
    valve's damping ``valve_damping[k] * v[valve_v[k]]`` on its dof: numpy's ``tau_full[:nv_r] =
    tau_r; tau_full[:nv_r] -= joint_damping * v[:nv_r]; tau_full[iv] -= damping * v[iv]``."""
    n_r = tau_r.shape[0]
    for j in range(tau_full.shape[0]):
        tau_full[j] = 0.0
    for j in range(n_r):
        tau_full[j] = tau_r[j]
    if has_damping:
        for j in range(n_r):
            d = joint_damping[j] * v[j]
            tau_full[j] = tau_full[j] - d
    for k in range(valve_v.shape[0]):
        iv = valve_v[k]
        d = valve_damping[k] * v[iv]
        tau_full[iv] = tau_full[iv] - d


@njit(cache=True, nogil=True)
def advance_velocity(v, a, dt, stopped, n_stopped, q, stop_q, stop_v, stop_lo, stop_hi, v_next, dq, q_next, add_q):  # pragma: no cover - compiled
    """The explicit step's velocity: ``v_next`` ← v + dt a (``dt * a`` rounded, then the sum), the
    first ``n_stopped`` dofs of ``stopped`` exactly 0 (held by stiction), ``dq`` ← v_next dt, and when
    ``add_q`` (every joint of the model a vector space: ``pinocchio.integrate`` is q + dq) ``q_next`` ←
    q + dq. Returns (v_next finite, q_next finite (True when not ``add_q``), an end stop acts): whether
    a joint ``stop_v[k]`` would pass a limit within the step, q_free = q[stop_q[k]] + dt v_next[stop_v[k]]
    above ``stop_hi[k]`` or below ``stop_lo[k]`` (the world then applies the stops with numpy and
    recomputes ``dq`` and ``q_next``)."""
    finite = True
    for j in range(v.shape[0]):
        s = dt * a[j]
        x = v[j] + s
        v_next[j] = x
    for k in range(n_stopped):
        v_next[stopped[k]] = 0.0
    for j in range(v.shape[0]):
        x = v_next[j]
        if not math.isfinite(x):
            finite = False
        dq[j] = x * dt
    finite_q = True
    if add_q:
        for j in range(q.shape[0]):
            x = q[j] + dq[j]
            if not math.isfinite(x):
                finite_q = False
            q_next[j] = x
    hits = False
    for k in range(stop_q.shape[0]):
        s = dt * v_next[stop_v[k]]
        q_free = q[stop_q[k]] + s
        if q_free > stop_hi[k] or q_free < stop_lo[k]:
            hits = True
    return finite, finite_q, hits


@njit(cache=True, nogil=True)
def feet_within(lam, rows, bounds, wrenches):  # pragma: no cover - compiled
    """Whether every foot in contact is *certainly* within the unilateral, friction, twist and
    centre-of-pressure tests of :meth:`teleassist.sim.feet.StandingWorld._violation` for the
    constraint forces ``lam``; also ``wrenches[k]`` ← ``lam[rows[k]:rows[k] + 6]`` (zeros where
    ``rows[k] < 0``: a foot without a contact). ``bounds[k]`` = (μ/m, μ_z/m, −l_x⁻/m − 1e-9,
    l_x⁺/m + 1e-9, l_y/m + 1e-9), m the friction margin: the numbers ``_violation`` computes.

    The f_z, twist and CoP tests are ``_violation``'s expressions, operation for operation (IEEE, no
    fused multiply-add). The friction cone's ‖f_xy‖ is ``math.hypot`` there (CPython's own algorithm,
    within 1 ulp), √(f_x² + f_y²) here (within a few ulp of it), so a foot counts as inside only with
    the bound undercut by a relative 1e-12: True implies ``_violation`` returns "" for every foot;
    False (a foot at or beyond a bound, or a non-finite wrench) means "ask ``_violation``"."""
    ok = True
    for k in range(rows.shape[0]):
        r = rows[k]
        if r < 0:
            for j in range(6):
                wrenches[k, j] = 0.0
            continue
        for j in range(6):
            wrenches[k, j] = lam[r + j]
        fx, fy, fz, tx, ty, tz = lam[r], lam[r + 1], lam[r + 2], lam[r + 3], lam[r + 4], lam[r + 5]
        mu, mu_z, x_lo, x_hi, y_hi = bounds[k, 0], bounds[k, 1], bounds[k, 2], bounds[k, 3], bounds[k, 4]
        if not fz > 0.0:  # fz < 0 is a release; fz == 0 (or NaN) is left to _violation
            ok = False
            continue
        cone = mu * fz * (1 + 1e-6) + 1e-9
        if not math.sqrt(fx * fx + fy * fy) <= cone * (1.0 - 1e-12):
            ok = False
            continue
        if abs(tz) > mu_z * fz * (1 + 1e-6) + 1e-9:
            ok = False
            continue
        px, py = -ty / fz, tx / fz
        if not (x_lo <= px <= x_hi) or abs(py) > y_hi:
            ok = False
    return ok
